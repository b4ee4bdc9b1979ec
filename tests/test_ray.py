"""collector=ray and parallel sweeps, on local Ray clusters of 2 CPUs.

Every Ray cluster runs in a subprocess whose environment carries a marker; the processes that
carry it (the driver, Ray's GCS and raylet, the workers) are looked up in /proc, so a test
sees only its own cluster's leftovers.
"""

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import torch
from recipe_runs import ROOT, read_metrics, train, train_then_sigkill

from pddm_torchrl.checkpoint import find_checkpoint

pytest.importorskip("ray")
pytest.importorskip("hydra_plugins.hydra_joblib_launcher")

RAY = ["collector=ray", "collector.num_cpus=2"]  # a local cluster, 2 CPUs, 2 workers
MARKER = "PDDM_RAY_TEST"

# A driver that fits the model once, pushes the weights, reads every worker's planner back,
# collects a batch twice from the same seed and then fails without shutting anything down.
WEIGHTS_THEN_FAIL = """
import functools, json
from omegaconf import OmegaConf
from tensordict import TensorDict
from pddm_torchrl.loop import (CollectionProgress, make_agent, make_batched_env, make_buffer,
                               make_collector, make_random_collector)
from pddm_torchrl.models import fit

cfg = OmegaConf.create({
    "model": {"ensemble_size": 3, "hidden_sizes": [16, 16], "learn_variance": False},
    "planner": {"name": "mppi", "horizon": 3, "num_samples": 16},
    "collector": OmegaConf.load("conf/collector/ray.yaml"),
})
cfg.collector.num_cpus = 2
reward, model, planner = make_agent(cfg, "valve", {})
policy = CollectionProgress(planner)
env_fn = functools.partial(make_batched_env, "valve", {}, 1, 5, "serial",
                           planner.make_tensordict_primer)
collector = make_collector(cfg.collector, env_fn, policy, frames_per_batch=10)
seed = make_random_collector("valve", {}, OmegaConf.create({}), rollouts=4, length=5, num_envs=2)
buffer = make_buffer(1000)
buffer.extend(next(iter(seed)).reshape(-1))
seed.shutdown()
before = collector.worker_weights()
fit(model, buffer, epochs=2, batch_size=8, progress=False)
collector.update_policy_weights_()
driver = TensorDict.from_module(policy).data
keys = sorted(".".join(key) for key in driver.keys(True, True))
collector.set_seed(7)
batch = next(iter(collector))
collector.set_seed(7)
again = next(iter(collector))
print(json.dumps({
    "keys": keys,
    "workers": len(before),
    "equal_after": [sorted(".".join(k) for k in driver.keys(True, True)
                           if bool((w[k] == driver[k]).all())) for w in collector.worker_weights()],
    "changed_by_fit": sorted(".".join(k) for k in driver.keys(True, True)
                             if not bool((before[0][k] == driver[k]).all())),
    "batch_size": list(batch.batch_size),
    "trajectories": len(batch["collector", "traj_ids"].unique()),
    "reseeded": bool((batch["action"] == again["action"]).all()),
    "workers_differ": bool((batch["action"][0] != batch["action"][1]).any()),
}))
raise RuntimeError("deliberate failure with the collector running")
"""


def marked_env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", **{MARKER: uuid.uuid4().hex})


def marked_processes(env: dict) -> list[str]:
    """The live processes whose environment carries ``env``'s marker (command lines)."""
    needle = f"{MARKER}={env[MARKER]}".encode()
    found = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and needle in (proc / "environ").read_bytes().split(b"\0"):
                found.append((proc / "cmdline").read_bytes().replace(b"\0", b" ").decode())
        except OSError:  # gone, or a zombie
            continue
    return found


def assert_no_ray_left(env: dict, timeout: float = 20.0, allowed: tuple[str, ...] = ()) -> None:
    """Wait up to ``timeout`` s until no marked process is left but those whose command line
    starts with one of ``allowed``."""
    deadline = time.monotonic() + timeout
    while True:
        left = [cmd for cmd in marked_processes(env) if not cmd.startswith(allowed)]
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.25)
    assert not left, f"processes left behind: {left}"


def test_after_a_fit_every_worker_plans_with_the_drivers_weights_and_normalizers():
    env = marked_env()
    result = subprocess.run(
        [sys.executable, "-c", WEIGHTS_THEN_FAIL],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert "deliberate failure" in result.stderr, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["workers"] == 2
    assert report["equal_after"] == [report["keys"], report["keys"]]  # read back, all equal
    normalizers = {
        f"policy.world_model.{name}_normalizer.{stat}"
        for name in ("observation", "action", "delta")
        for stat in ("loc", "scale")
    }
    assert normalizers <= set(report["changed_by_fit"])
    assert any(key.endswith("weight") for key in report["changed_by_fit"])
    # one batch: 2 workers x 1 env x 5 steps, joined into the layout of one collector
    assert report["batch_size"] == [2, 5] and report["trajectories"] == 2
    # set_seed seeds every worker's envs and planner noise, each from its own seed
    assert report["reseeded"] and report["workers_differ"]
    assert_no_ray_left(env)  # an error exit stops the local cluster


def test_a_killed_ray_run_resumes_its_iterations_and_buffer_and_leaves_no_workers(tmp_path):
    env = marked_env()
    overrides = ["+task=valve", "profile=tiny", *RAY, f"runs_root={tmp_path}"]
    run_dir = train_then_sigkill(*overrides, runs=tmp_path / "valve", iterations=2, env=env)
    # The cluster and its workers share the driver's fate; Ray's two node agents see their
    # raylet die but leave only after aiohttp's 60 s graceful shutdown.
    assert_no_ray_left(env, allowed=("ray::DashboardAgent", "ray::RuntimeEnvAgent"))
    done = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=False)["iteration"]
    assert 2 <= done < 50

    # Two more iterations on the run's saved config (tiny profile, collector=ray).
    env = marked_env()
    train("+task=valve", f"runs_root={tmp_path}", f"iterations={done + 2}", "resume=true", env=env)
    rows = read_metrics(run_dir)
    assert [int(row["iteration"]) for row in rows] == list(range(1, done + 3))
    assert all(row["train_loss"] not in ("", "nan") for row in rows)
    steps = [int(row["env_steps"]) for row in rows]  # the buffer's size after each iteration
    per_iteration = (2 + 1) * 5  # R planner rollouts and 1 random rollout (tiny) of T steps
    assert steps == [steps[0] + per_iteration * i for i in range(len(steps))]
    state = torch.load(find_checkpoint(run_dir) / "state.pt", weights_only=False)
    assert state["iteration"] == done + 2
    assert_no_ray_left(env)  # a normal end stops the local cluster


def test_a_joblib_multirun_runs_its_jobs_in_parallel(tmp_path):
    train(
        "-m",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        "+task=valve",
        "profile=tiny",
        f"runs_root={tmp_path}",
        "seed=0,1",
        # Long enough (about 5 s a job) that the workers' start-up skew (about 1 s on CI's
        # 2 cores) cannot let one worker finish a job before the other starts: with 2
        # iterations a job took 0.9 s and a CI run saw them one after the other.
        "iterations=20",
        env=marked_env(),
    )
    (sweep,) = (tmp_path / "multirun").iterdir()
    jobs = sorted(path for path in sweep.iterdir() if path.is_dir())
    assert [path.name for path in jobs] == ["0", "1"]
    for job in jobs:
        assert [int(row["iteration"]) for row in read_metrics(job)] == list(range(1, 21))
    # Each job writes its config when it starts and its metrics when it ends: they overlap.
    starts = [(job / "config.yaml").stat().st_mtime for job in jobs]
    ends = [(job / "metrics.csv").stat().st_mtime for job in jobs]
    assert max(starts) < min(ends)
