"""End-to-end runs of recipes/train.py and recipes/evaluate.py in tiny configurations."""

import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from pddm_torchrl.checkpoint import find_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY_TASKS = ["valve", "cube", "cube8", "handwriting", "handwriting_arbitrary", "baoding"]


def train(*overrides, check=True, timeout=600):
    return subprocess.run(
        [sys.executable, "recipes/train.py", *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=check,
        timeout=timeout,
    )


def read_metrics(run_dir: Path) -> list[dict]:
    with open(run_dir / "metrics.csv") as file:
        return list(csv.DictReader(file))


def only_run(root: Path, task: str) -> Path:
    (run_dir,) = (root / task).iterdir()
    return run_dir


@pytest.mark.parametrize("task", TINY_TASKS)
def test_tiny_training_run_writes_checkpoint_and_metrics(task, tmp_path):
    extra = ["video=true"] if task == "valve" else []
    train(f"+task={task}", "profile=tiny", f"runs_root={tmp_path}", *extra)
    env_task = task.split("8")[0].removesuffix("_arbitrary")
    run_dir = only_run(tmp_path, env_task)
    rows = read_metrics(run_dir)
    assert [int(row["iteration"]) for row in rows] == [1, 2]
    assert int(rows[-1]["env_steps"]) > int(rows[0]["env_steps"])
    assert all(row["train_loss"] not in ("", "nan") for row in rows)
    state = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=False)
    assert state["iteration"] == 2
    if extra:
        videos = sorted((run_dir / "videos").glob("*.mp4"))
        assert len(videos) == 2 and all(video.stat().st_size > 0 for video in videos)


def test_simulator_model_run_plans_with_the_physics_and_fits_nothing(tmp_path):
    train("+task=valve", "model=simulator", "profile=tiny", f"runs_root={tmp_path}")
    rows = read_metrics(only_run(tmp_path, "valve"))
    assert [int(row["iteration"]) for row in rows] == [1, 2]
    assert "train_loss" not in rows[0] and float(rows[0]["planner_ms_per_step"]) > 0
    assert int(rows[0]["env_steps"]) == 2 * 5  # no seed data, no random rollouts


def test_multi_sync_collector_run(tmp_path):
    train("+task=valve", "profile=tiny", "collector=multi_sync", f"runs_root={tmp_path}")
    rows = read_metrics(only_run(tmp_path, "valve"))
    assert [int(row["iteration"]) for row in rows] == [1, 2]


def test_resume_after_sigkill_continues_from_the_last_checkpoint(tmp_path):
    overrides = ["+task=valve", "profile=tiny", f"runs_root={tmp_path}", "task.rollout_length=8"]
    process = subprocess.Popen(
        [sys.executable, "recipes/train.py", *overrides, "iterations=50"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    run_dir = None
    while time.monotonic() < deadline:
        runs = list((tmp_path / "valve").glob("*/metrics.csv"))
        if runs and len(read_metrics(runs[0].parent)) >= 3:
            run_dir = runs[0].parent
            break
        time.sleep(0.2)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert run_dir is not None, "the run wrote no metrics in time"
    state = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=False)
    done = state["iteration"]
    assert 2 <= done < 50

    # Only the task and the new length: the run's saved config (tiny profile, T 8) is used.
    train("+task=valve", f"runs_root={tmp_path}", f"iterations={done + 2}", "resume=true")
    rows = read_metrics(run_dir)
    assert [int(row["iteration"]) for row in rows] == list(range(1, done + 3))
    steps = [int(row["env_steps"]) for row in rows]
    per_iteration = (2 + 1) * 8  # R planner rollouts and 1 random rollout (tiny) of T steps
    assert steps == [steps[0] + per_iteration * i for i in range(len(steps))]
    resumed = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=False)
    assert resumed["iteration"] == done + 2


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["+task=valve", "planner.horizon=-1"], "planner.horizon must be a positive integer"),
        (["+task=valve", "planner=annealing"], "annealing"),
        (["+task=valve", "model.fit_dtype=int8"], "model.fit_dtype must be one of"),
        (["+task=pen"], "pen"),
        ([], "No task selected: add \\+task=<name>"),
        (["+task=valve", "num_envs=3"], "multiple of num_envs"),
        (["+task=valve", "resume=/nonexistent/run"], "/nonexistent/run"),
        (["+task=baoding", "task.options.max_joint_speed=-1"], "max_joint_speed"),
        (["+task=valve", "planner.filter=median"], "filter must be 'noise' or 'action'"),
        (["+task=cube", "task.random_policy.hold=0"], "hold must be a positive integer"),
    ],
)
def test_bad_configs_fail_fast_naming_the_key(overrides, message, tmp_path):
    result = train(*overrides, f"runs_root={tmp_path}", check=False, timeout=120)
    assert result.returncode != 0
    assert re.search(message, result.stderr + result.stdout)
    written = [path for path in tmp_path.rglob("*") if path.is_file()]
    assert not written, f"files written before the config was valid: {written}"


def test_wandb_offline_run_creates_files(tmp_path):
    env = dict(os.environ, WANDB_MODE="offline", WANDB_DIR=str(tmp_path))
    subprocess.run(
        [
            sys.executable,
            "recipes/train.py",
            "+task=valve",
            "profile=tiny",
            "logger=wandb",
            f"runs_root={tmp_path}",
            "iterations=1",
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
        env=env,
        timeout=600,
    )
    assert list(tmp_path.rglob("offline-run-*")), "wandb wrote no offline run"


def test_multirun_sweeps_planner_gamma(tmp_path):
    train(
        "-m",
        "+task=valve",
        "profile=tiny",
        "iterations=1",
        "planner.gamma=1,10",
        f"runs_root={tmp_path}",
    )
    sweep_runs = sorted(tmp_path.glob("multirun/*/*/metrics.csv"))
    assert len(sweep_runs) == 2
    gammas = sorted(OmegaConf.load(run.parent / "config.yaml").planner.gamma for run in sweep_runs)
    assert gammas == [1.0, 10.0]


def test_evaluate_reloads_a_run_and_writes_a_video(tmp_path):
    train("+task=baoding", "profile=tiny", "iterations=1", f"runs_root={tmp_path}")
    run_dir = only_run(tmp_path, "baoding")
    result = subprocess.run(
        [
            sys.executable,
            "recipes/evaluate.py",
            f"run_dir={run_dir}",
            "episodes=2",
            "episode_length=12",
            "+task_options.direction=cw",
            "+planner.model_dtype=bfloat16",
            "video=true",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    assert "success rate" in result.stdout
    (video,) = (run_dir / "evaluation").glob("*.mp4")
    assert video.stat().st_size > 0
    assert video.name == "baoding_direction-cw_model_dtype-bfloat16_T12.mp4"
