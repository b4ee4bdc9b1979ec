"""recipes/diagnose.py on a tiny training run, and its error function against the simulator."""

import csv
import functools
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from pddm_torchrl.diagnostics import block_errors, first_drop_step, open_loop, simulator_step
from pddm_torchrl.envs import make_env, make_reward
from pddm_torchrl.models import SimulatorDynamics, with_physics_state

ROOT = Path(__file__).resolve().parents[1]
EPISODE_LENGTH = 3


def run(script, *overrides, check=True):
    return subprocess.run(
        [sys.executable, script, *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=check,
        timeout=300,
    )


def read_csv(path: Path) -> list[dict]:
    with open(path) as file:
        return list(csv.DictReader(file))


@pytest.fixture(scope="module")
def diagnosed_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    run("recipes/train.py", "+task=valve", "profile=tiny", f"runs_root={root}", "iterations=1")
    (run_dir,) = (root / "valve").iterdir()
    result = run(
        "recipes/diagnose.py",
        f"run_dir={run_dir}",
        "episodes=1",
        f"episode_length={EPISODE_LENGTH}",
    )
    return run_dir, result.stdout


def test_diagnose_writes_errors_per_block_and_horizon_step(diagnosed_run):
    run_dir, stdout = diagnosed_run
    planner = OmegaConf.load(run_dir / "checkpoint" / "config.yaml").planner
    out_dir = run_dir / "diagnostics"
    name = f"valve_T{EPISODE_LENGTH}_E1_seed12345"  # conf/diagnose.yaml's seed
    assert (out_dir / f"{name}.png").stat().st_size > 0
    rows = read_csv(out_dir / f"{name}_error.csv")
    blocks = make_reward("valve").layout.names
    assert [(row["block"], int(row["horizon_step"])) for row in rows] == [
        (block, step) for block in blocks for step in range(1, planner.horizon + 1)
    ]
    assert all(math.isfinite(float(row[key])) for row in rows for key in ("error", "disagreement"))
    ess = read_csv(out_dir / f"{name}_ess.csv")
    assert [int(row["step"]) for row in ess] == list(range(EPISODE_LENGTH))
    assert all(1 - 1e-4 <= float(row["ess"]) <= planner.num_samples + 1e-3 for row in ess)
    assert all(block in stdout for block in blocks) and "MPPI ESS" in stdout
    drops = read_csv(out_dir / f"{name}_drops.csv")
    assert [int(row["step"]) for row in drops] == list(range(EPISODE_LENGTH))
    ensemble_size = OmegaConf.load(run_dir / "checkpoint" / "config.yaml").model.ensemble_size
    assert all(0 <= int(row["members_predicting_drop"]) <= ensemble_size for row in drops)
    assert all(int(row["true_drop_step"]) == 0 for row in drops)  # the valve cannot drop
    assert "the simulator drops 0 of 3" in stdout


def test_task_options_are_merged_and_name_the_files(diagnosed_run):
    run_dir, _ = diagnosed_run
    option = "+task_options.max_joint_speed=2.5"
    result = run(
        "recipes/diagnose.py", f"run_dir={run_dir}", option, f"episode_length={EPISODE_LENGTH}"
    )
    name = f"valve_max_joint_speed-2.5_T{EPISODE_LENGTH}_E1_seed12345"
    assert f"{name}: {EPISODE_LENGTH} control steps" in result.stdout
    assert (run_dir / "diagnostics" / f"{name}_error.csv").stat().st_size > 0


def test_an_unknown_task_option_fails_before_writing(diagnosed_run):
    run_dir, _ = diagnosed_run
    before = sorted((run_dir / "diagnostics").iterdir())
    result = run("recipes/diagnose.py", f"run_dir={run_dir}", "+task_options.speed=1", check=False)
    assert result.returncode != 0
    assert "Unknown option(s) ['speed'] for task 'valve'" in result.stderr
    assert "max_joint_speed" in result.stderr  # the accepted options are listed
    assert sorted((run_dir / "diagnostics").iterdir()) == before


def test_diagnose_of_a_missing_run_fails_before_writing(tmp_path):
    missing = tmp_path / "no_run"
    result = run("recipes/diagnose.py", f"run_dir={missing}", check=False)
    assert result.returncode != 0
    assert f"Run directory {missing} does not exist" in result.stderr
    assert not list(tmp_path.iterdir())


def test_the_simulator_predicts_itself_with_no_error():
    """Two simulators open loop along the same plan, from 2 states of an episode: error ~0."""
    env = with_physics_state(make_env("valve", seed=0))
    layout = make_reward("valve").layout
    model = functools.partial(simulator_step, SimulatorDynamics("valve"))
    truth = functools.partial(simulator_step, SimulatorDynamics("valve"))  # a second instance
    plan = 0.3 * torch.randn(4, 9, generator=torch.Generator().manual_seed(0))
    data = env.reset()
    for action in plan[:2]:
        start = data.select("observation", "_physics_state")
        predicted = open_loop(model, start, plan)
        target = open_loop(truth, start, plan)["observation"]
        error, disagreement = block_errors(layout, predicted["observation"].unsqueeze(-2), target)
        assert error.shape == disagreement.shape == (len(plan), len(layout.names))
        assert float(error.max()) < 1e-5 and float(disagreement.max()) == 0.0
        moved = target.clone()
        moved[:, layout.slice("valve_angle")] += 0.5  # the error is per block
        error, _ = block_errors(layout, moved.unsqueeze(-2), target)
        assert torch.allclose(error[:, layout.names.index("valve_angle")], torch.tensor(0.5))
        assert float(error.sum()) == pytest.approx(0.5 * len(plan))
        data = env.step(data.set("action", action))["next"]


def test_first_drop_step_of_a_dropping_plan_matches_the_env():
    """Wrist down and fingers open drop the cube: the open-loop rollout of the plan through the
    simulator drops it at the step where the env, stepped with the same plan, terminates."""
    env = with_physics_state(make_env("cube", seed=0))
    reward = make_reward("cube")
    simulator = functools.partial(simulator_step, SimulatorDynamics("cube"))
    plan = torch.zeros(7, 24)
    plan[:, 1] = -1.0  # WRJ0: the wrist flexes down
    plan[:, 2:] = -1.0  # the fingers and the thumb open
    data = env.reset()
    start = data.select("observation", "_physics_state")
    _, terminated = reward.compute(open_loop(simulator, start, plan)["observation"], plan)
    predicted = first_drop_step(terminated)
    assert 1 <= int(predicted) <= len(plan)
    terminated_at = 0
    for step, action in enumerate(plan, start=1):
        data = env.step(data.set("action", action))
        if data["next", "terminated"].item():
            terminated_at = step
            break
        data = data["next"]
    assert terminated_at == int(predicted)
