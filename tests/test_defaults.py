"""What a user types: every task's default config, and the README's training commands as written."""

from __future__ import annotations

import pathlib
import re
import shlex
import subprocess
import sys
import time

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pddm_torchrl.config import CONF_DIR, apply_profile, cpu_has_native_bf16, known_tasks, validate
from pddm_torchrl.loop import make_agent, make_batched_env, make_random_collector

ROOT = pathlib.Path(__file__).resolve().parents[1]


def default_config(task: str):
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        cfg = compose("config", [f"+task={task}"])
    apply_profile(cfg, [f"+task={task}"])
    return cfg


@pytest.mark.parametrize("task", known_tasks())
def test_default_config_validates_and_plans_a_batch(task):
    cfg = default_config(task)
    validate(cfg)
    assert cfg.task.rollouts_per_iteration % cfg.num_envs == 0
    options = dict(cfg.task.options)
    reward, model, planner = make_agent(cfg, cfg.task.name, options)
    env = make_batched_env(cfg.task.name, options, cfg.num_envs, cfg.task.rollout_length)
    data = env.reset()
    data = planner(data)
    assert data["action"].shape == (cfg.num_envs, env.action_spec.shape[-1])
    assert torch.isfinite(data["action"]).all()
    assert not torch.equal(data["action"][0], data["action"][1])  # each env its own noise
    env.close()


@pytest.mark.parametrize("task", ["valve", "baoding"])
def test_default_seed_data_collects_whole_random_walk_batches(task):
    cfg = default_config(task)
    collector = make_random_collector(
        cfg.task.name, dict(cfg.task.options), cfg.random_policy, 2, 6, num_envs=cfg.num_envs
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 2 * 6
    actions = batch["action"].reshape(-1, 6, batch["action"].shape[-1])
    same_episode = ~batch["is_init"].reshape(-1, 6)[:, 1:]
    steps = (actions[:, 1:] - actions[:, :-1]).abs().amax(-1)[same_episode]
    # A random walk: within an episode no component moves by more than speed_max a step.
    assert len(steps) > 0 and steps.max() <= cfg.random_policy.speed_max + 1e-5


def test_make_run_trains_the_demo_profile_in_the_precision_of_the_cpu():
    makefile = (ROOT / "Makefile").read_text()
    (recipe,) = re.findall(r"^run:.*\n\t(.*)", makefile, flags=re.M)
    assert recipe == "$(PY) recipes/train.py +task=valve profile=demo"
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        cfg = compose("config", ["+task=valve", "profile=demo"])
    apply_profile(cfg, ["+task=valve", "profile=demo"])
    validate(cfg)
    assert cfg.final_video and cfg.planner.gamma == 5 and cfg.model.warm_start
    dtype = "bfloat16" if cpu_has_native_bf16() else None
    assert cfg.planner.model_dtype == dtype and cfg.model.fit_dtype == dtype


@pytest.mark.parametrize(
    "profile", sorted(path.stem for path in (CONF_DIR / "profile").glob("*.yaml"))
)
def test_every_profile_key_names_a_key_of_the_config(profile):
    # apply_profile skips keys the composed config lacks (model.hidden_sizes under
    # model=simulator): with the default groups, a key that is absent is a typo.
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        cfg = compose("config", ["+task=valve", f"profile={profile}"])
    missing = object()
    absent = [
        key
        for key in cfg.profile.overrides
        if OmegaConf.select(cfg, key, default=missing, throw_on_missing=False) is missing
    ]
    assert not absent, f"profile {profile} sets keys the config does not have: {absent}"


def readme_training_commands() -> list[list[str]]:
    """The README's `recipes/train.py` command lines that need no placeholder."""
    text = (ROOT / "README.md").read_text()
    commands = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if "recipes/train.py" in line and "<" not in line:
            commands.append(shlex.split(line)[1:])
    return commands


def test_the_readme_names_the_documented_commands():
    commands = [" ".join(command) for command in readme_training_commands()]
    assert "recipes/train.py +task=valve" in commands
    assert any("resume=true" in command for command in commands)


@pytest.mark.parametrize(
    "arguments", readme_training_commands(), ids=lambda arguments: " ".join(arguments[1:])
)
def test_readme_training_command_runs_as_written(arguments, tmp_path):
    """Each command, with only ``runs_root`` added, gets through its config, builds its run
    and writes a complete checkpoint (the seed data; a resumed run: it says it resumes)."""
    resume = "resume=true" in arguments
    if resume:  # resume needs a run to continue: make one with the same task
        task = next(argument for argument in arguments if argument.startswith("+task="))
        subprocess.run(
            [sys.executable, "recipes/train.py", task, "profile=tiny", "iterations=1",
             f"runs_root={tmp_path}"],
            cwd=ROOT, check=True, capture_output=True, timeout=600,
        )  # fmt: skip
    log = tmp_path / "log.txt"
    with open(log, "w") as output:
        process = subprocess.Popen(
            [sys.executable, *arguments, f"runs_root={tmp_path}"],
            cwd=ROOT,
            stdout=output,
            stderr=subprocess.STDOUT,
        )
        started = time.time()
        deadline = started + 300
        ready = False
        while time.time() < deadline and process.poll() is None and not ready:
            time.sleep(0.5)
            if resume:
                ready = re.search(r"\] resuming ", log.read_text()) is not None
            else:
                ready = any(
                    path.stat().st_mtime >= started
                    for path in tmp_path.rglob("checkpoint/COMPLETE")
                )
        finished = process.poll()
        process.kill()
        process.wait()
    assert ready or finished == 0, log.read_text()[-3000:]
