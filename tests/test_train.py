"""End-to-end runs of recipes/train.py and recipes/evaluate.py in tiny configurations."""

import fcntl
import json
import os
import pty
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from recipe_runs import ROOT, evaluate, read_metrics, train, train_then_sigkill

from pddm_torchrl.checkpoint import find_checkpoint
from pddm_torchrl.loop import make_agent
from pddm_torchrl.training_run import _add_newer_keys

TINY_TASKS = ["valve", "cube", "cube8", "handwriting", "handwriting_arbitrary", "baoding"]


def only_run(root: Path, task: str) -> Path:
    (run_dir,) = (root / task).iterdir()
    return run_dir


@pytest.mark.parametrize("task", TINY_TASKS)
def test_tiny_training_run_writes_checkpoint_and_metrics(task, tmp_path):
    extra = ["video=true", "final_video=true"] if task == "valve" else []
    result = train(f"+task={task}", "profile=tiny", f"runs_root={tmp_path}", *extra)
    run_dir = only_run(tmp_path, task)  # runs/<the +task= choice>/, cube8 beside cube
    rows = read_metrics(run_dir)
    assert [int(row["iteration"]) for row in rows] == [1, 2]
    assert int(rows[-1]["env_steps"]) > int(rows[0]["env_steps"])
    assert all(row["train_loss"] not in ("", "nan") for row in rows)
    goals = {key.split("/")[1] for key in rows[0] if key.startswith("success_rate/")}
    assert bool(goals) == task.startswith("cube")  # the cube's goals are named
    assert {key.split("/")[1] for key in rows[0] if key.startswith("goal_reached/")} == goals
    if goals:  # the README's by-goal plot of a cube run
        panels = ["success_rate_by_goal", "goal_reached_by_goal", "drop_rate_by_goal"]
        out = tmp_path / "by_goal.png"
        plot = [sys.executable, "recipes/plot.py", str(run_dir), "--panels", *panels]
        subprocess.run([*plot, "--out", str(out)], cwd=ROOT, check=True, timeout=120)
        assert out.read_bytes()[:4] == b"\x89PNG"
    state = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=False)
    assert state["iteration"] == 2
    assert (run_dir / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    # Not a terminal: plain lines, one per iteration, no bars; then the summary.
    output = result.stdout + result.stderr
    assert "\r" not in output and "fit:" not in output and "collect:" not in output
    assert re.search(rf"\[{task}\] iteration 2/2: success \d\.\d\d, .* env steps", output)
    assert f"+task={task} resume=" in output and f"{run_dir}/learning_curve.png" in output
    if extra:
        videos = sorted((run_dir / "videos").glob("*.mp4"))
        assert len(videos) == 2 and all(video.stat().st_size > 0 for video in videos)
        assert (run_dir / "final_policy.mp4").stat().st_size > 0


def test_a_terminal_gets_nested_progress_bars(tmp_path):
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # 24 x 120
    process = subprocess.Popen(
        [sys.executable, "recipes/train.py", "+task=valve", "profile=tiny", "iterations=1"]
        + [f"runs_root={tmp_path}"],
        cwd=ROOT,
        stdout=follower,
        stderr=follower,
    )
    os.close(follower)
    output = b""
    while True:
        try:
            chunk = os.read(leader, 1 << 16)
        except OSError:  # the terminal closed with the process
            break
        if not chunk:
            break
        output += chunk
    os.close(leader)
    assert process.wait(timeout=600) == 0, output[-2000:]
    text = output.decode(errors="replace")
    # the bar of the iterations (\x1b[A: the cursor goes up to it from the fit's and the
    # collection's bars under it), and the line of the iteration above them
    assert "valve:" in text and "fit:" in text and "collect:" in text and "\x1b[A" in text
    assert "[valve] iteration 1/1: success" in text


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
    run_dir = train_then_sigkill(*overrides, runs=tmp_path / "valve", iterations=3)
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


#: metrics.csv columns that time the run: the only ones a resumed run may change.
TIMINGS = {"planner_ms_per_step", "fit_seconds", "collect_seconds", "wall_clock"}


def test_a_resumed_run_repeats_the_metrics_of_an_uninterrupted_one(tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    train("+task=valve", "profile=tiny", f"runs_root={whole}")
    train("+task=valve", "profile=tiny", "iterations=1", f"runs_root={split}")
    train("+task=valve", "iterations=2", "resume=true", f"runs_root={split}")

    def untimed(run_root):
        rows = read_metrics(only_run(run_root, "valve"))
        return [{key: value for key, value in row.items() if key not in TIMINGS} for row in rows]

    assert [row["iteration"] for row in untimed(split)] == ["1", "2"]
    assert untimed(split) == untimed(whole)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["+task=valve", "planner.horizon=-1"], "planner.horizon must be a positive integer"),
        (["+task=valve", "planner=annealing"], "annealing"),
        (["+task=valve", "model.fit_dtype=int8"], "model.fit_dtype must be one of"),
        (["+task=valve", "model.augment=cube_turns_z"], "model.augment must be null for task"),
        (["+task=cube", "model.augment=swap_balls"], r"null or one of \['cube_turns_z', 'cube_t"),
        (["+task=baoding", "model.frame=cube_faces"], "model.frame must be null for task"),
        (
            ["+task=cube", "model.frame=faces"],
            r"model.frame must be null or one of \['cube_faces'\]",
        ),
        (
            ["+task=cube", "model.frame=cube_faces", "model.augment=cube_turns_z"],
            "adds nothing to model.frame=cube_faces",
        ),
        (["+task=pen"], "pen"),
        ([], "No task selected: add \\+task=<name>"),
        (["+task=valve", "num_envs=3"], "multiple of num_envs"),
        (["+task=valve", "resume=/nonexistent/run"], "/nonexistent/run"),
        (["+task=baoding", "task.options.max_joint_speed=-1"], "max_joint_speed"),
        (["+task=valve", "planner.filter=median"], "filter must be 'noise' or 'action'"),
        (["+task=cube", "task.random_policy.hold=0"], "hold must be a positive integer"),
        (["+task=valve", "buffer_size=5"], r"buffer_size \(5\) must be at least model.batch_size"),
        (["+task=valve", "buffer_size=0"], "buffer_size must be a positive integer"),
        (["+task=valve", "seed=-1"], "seed must be a non-negative integer"),
        (["+task=valve", "logger.backend=foo"], "logger.backend must be one of"),
        (["+task=valve", "+planner.gama=5"], r"unknown planner key\(s\) \['gama'\].*'gamma'"),
        (["+task=valve", "+foo=1"], r"unknown top-level key\(s\) \['foo'\]; accepted keys: \["),
        (["+task=valve", "+model.hiden=3"], r"unknown model key\(s\) \['hiden'\].*'hidden_sizes'"),
        (["+task=valve", "resume=5"], "resume must be true, false or a run directory, got 5"),
    ],
)
def test_bad_configs_fail_fast_naming_the_key(overrides, message, tmp_path):
    result = train(*overrides, f"runs_root={tmp_path}", check=False, timeout=120)
    assert result.returncode != 0
    assert re.search(message, result.stderr + result.stdout)
    written = list(tmp_path.rglob("*"))
    assert not written, f"files or folders made before the config was valid: {written}"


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
    result = evaluate(
        f"run_dir={run_dir}",
        "episodes=2",
        "episode_length=12",
        "+task_options.direction=cw",
        "+planner.model_dtype=bfloat16",
        "video=true",
    )
    assert "success rate" in result.stdout
    (video,) = (run_dir / "evaluation").glob("*.mp4")
    assert video.stat().st_size > 0
    assert video.name == "baoding_direction-cw_model_dtype-bfloat16_T12_E2_seed12345.mp4"
    metrics = json.loads(video.with_suffix(".json").read_text())
    episodes = metrics["per_episode"]
    assert len(episodes) == metrics["episodes"] == 2
    assert all({"reward", "length", "success", "dropped", "turn90"} <= set(e) for e in episodes)
    assert all(("drop" in e) == e["dropped"] for e in episodes)  # a drop record for each drop
    assert metrics["episode_length"] == sum(e["length"] for e in episodes) / 2
    assert metrics["drop_rate"] == sum(e["dropped"] for e in episodes) / 2


def test_a_cube_run_in_the_face_frame_evaluates_in_it(tmp_path):
    train(
        "+task=cube",
        "profile=tiny",
        "iterations=1",
        "model.frame=cube_faces",
        f"runs_root={tmp_path}",
    )
    run_dir = only_run(tmp_path, "cube")
    config = OmegaConf.load(find_checkpoint(run_dir) / "config.yaml")
    _, model, _ = make_agent(config, "cube", dict(config.task.eval_options))  # as evaluate.py
    assert type(model.frame).__name__ == "CubeFaceFrame"
    result = evaluate(f"run_dir={run_dir}", "episodes=1", "episode_length=5", "video=false")
    assert "success rate" in result.stdout
    (evaluation,) = (run_dir / "evaluation").glob("*.json")
    (episode,) = json.loads(evaluation.read_text())["per_episode"]
    assert episode["goal"] in ("left_90", "right_90")  # the 2-goal set


def test_resume_keeps_the_saved_iterations_and_refuses_a_run_in_use(tmp_path):
    train("+task=valve", "profile=tiny", f"runs_root={tmp_path}")
    run_dir = only_run(tmp_path, "valve")
    checkpoint = find_checkpoint(run_dir)
    size = sum(path.stat().st_size for path in checkpoint.rglob("*") if path.is_file())
    assert size < 5_000_000, f"a tiny run's checkpoint takes {size} bytes"

    with open(run_dir / ".lock", "a") as lock:  # another process training this run
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        busy = train("+task=valve", f"runs_root={tmp_path}", "resume=true", check=False)
    assert busy.returncode != 0 and "is in use by another process" in busy.stderr

    # Without the tiny profile (30 iterations) and without iterations=: the run's own 2.
    train("+task=valve", f"runs_root={tmp_path}", "resume=true", timeout=120)
    assert [int(row["iteration"]) for row in read_metrics(run_dir)] == [1, 2]
    state = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=True)
    assert state["iteration"] == 2


def test_a_resumed_run_takes_the_settings_newer_than_it_of_the_same_choices_only():
    saved = OmegaConf.create(
        {"seed": 3, "model": {"name": "ensemble", "epochs": 40}, "planner": {"name": "mppi"}}
    )
    current = OmegaConf.create(
        {
            "seed": 0,
            "video": False,
            "model": {"name": "ensemble", "epochs": 5, "rollout_steps": 1},
            "planner": {"name": "cem", "num_elites": 20},
        }
    )
    _add_newer_keys(saved, current)
    assert OmegaConf.to_container(saved) == {
        "seed": 3,
        "model": {"name": "ensemble", "epochs": 40, "rollout_steps": 1},
        "planner": {"name": "mppi"},  # another planner: none of cem's keys
        "video": False,
    }


def test_resume_never_takes_a_run_of_another_variant_of_the_task(tmp_path):
    """cube8 shares cube's ``task.name``: its runs live in runs/cube8 and cube never resumes
    them, neither by ``resume=true`` nor by their path."""
    train("+task=cube8", "profile=tiny", "iterations=1", f"runs_root={tmp_path}")
    cube8_run = only_run(tmp_path, "cube8")
    newest = train("+task=cube", f"runs_root={tmp_path}", "resume=true", check=False)
    assert newest.returncode != 0
    assert f"no run of +task=cube with a checkpoint in {tmp_path / 'cube'}" in newest.stderr
    by_path = train("+task=cube", f"runs_root={tmp_path}", f"resume={cube8_run}", check=False)
    assert by_path.returncode != 0
    assert "with options {'num_goals': 8}, not +task=cube ('cube' with options" in by_path.stderr
    train("+task=cube8", f"runs_root={tmp_path}", "resume=true", timeout=120)
    assert [int(row["iteration"]) for row in read_metrics(cube8_run)] == [1]


FULL_DISK_AT_THIRD_CHECKPOINT = """
import errno, runpy, sys
from pddm_torchrl import checkpoint
write = checkpoint._write
def full_disk(path, data):  # the seed data and iteration 1 fit, iteration 2 does not
    if (path.parent.parent / "checkpoint.prev").exists():
        raise OSError(errno.ENOSPC, "No space left on device")
    write(path, data)
checkpoint._write = full_disk
sys.argv = ["recipes/train.py", *sys.argv[1:]]
runpy.run_path("recipes/train.py", run_name="__main__")
"""


def test_a_full_disk_stops_the_run_with_metrics_no_ahead_of_the_checkpoint(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", FULL_DISK_AT_THIRD_CHECKPOINT, "+task=valve", "profile=tiny"]
        + [f"runs_root={tmp_path}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode != 0
    assert re.search(r"checkpoint\.tmp .*No space left on device.*needs \d+ bytes", result.stderr)
    run_dir = only_run(tmp_path, "valve")
    assert not (run_dir / "checkpoint.tmp").exists()
    state = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=True)
    assert state["iteration"] == 1
    assert [int(row["iteration"]) for row in read_metrics(run_dir)] == [1]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ([], "Run directory .*typo does not exist"),
        (["episodes=0"], "episodes must be a positive integer, got 0"),
        (["episode_length=0"], "episode_length must be a positive integer, got 0"),
    ],
)
def test_evaluate_reports_bad_arguments_and_creates_nothing(tmp_path, overrides, message):
    result = subprocess.run(
        [sys.executable, "recipes/evaluate.py", f"run_dir={tmp_path / 'typo'}", *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0 and re.search(message, result.stderr)
    assert not list(tmp_path.iterdir()), "evaluate.py created files for a missing run"


def test_evaluate_the_simulator_without_a_run(tmp_path):
    run_dir = tmp_path / "simulator"
    subprocess.run(
        [sys.executable, "recipes/evaluate.py", "model=simulator", "+task=valve", "episodes=1"]
        + ["episode_length=3", "video=false", f"run_dir={run_dir}", "+planner.num_samples=8"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=300,
    )
    assert list((run_dir / "evaluation").glob("valve_*T3_E1_seed12345.json"))
