"""The MuJoCo simulator as a world model: it reproduces ``env.step`` and lets MPPI solve a task."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv

from pddm_torchrl.envs import make_env, make_reward
from pddm_torchrl.models import SimulatorDynamics, physics_state, with_physics_state
from pddm_torchrl.models.simulator import state_indices
from pddm_torchrl.planners import FilteredMPPIPlanner

NUM_ENVS = 2
NUM_CANDIDATES = 2
STEPS = 3


@functools.cache
def simulator(task: str) -> SimulatorDynamics:
    return SimulatorDynamics(task)


def make_batch(task: str) -> SerialEnv:
    env = SerialEnv(NUM_ENVS, lambda: with_physics_state(make_env(task)))
    env.set_seed(0)
    return env


def test_state_columns_follow_mj_get_state():
    environment = simulator("valve")._environment
    physics = environment.physics
    model, data = physics.model.ptr, physics.data.ptr
    for spec in (mujoco.mjtState.mjSTATE_FULLPHYSICS, mujoco.mjtState.mjSTATE_USER):
        expected = np.empty(mujoco.mj_stateSize(model, spec.value))
        mujoco.mj_getState(model, data, expected, spec.value)
        columns = state_indices(model, spec.value)
        np.testing.assert_array_equal(physics_state(environment)[columns], expected)


@pytest.mark.parametrize("task", ["valve", "baoding"])
def test_reproduces_env_step_batched_over_envs_and_candidates(task):
    """Predictions ``[B, N]`` from the env's states equal its next observations to 1e-6.

    Each step, every candidate is predicted from the env's state (batched ``[B, N]``); the
    open-loop predictions of whole sequences ``[B, N, T]`` (whose states carry a stale solver
    warm start, see the module) agree to 1e-4. Valve exercises the rate limit and a
    per-episode goal (different in the two envs), baoding the moving targets.
    """
    model = simulator(task)
    env = make_batch(task)
    start = env.reset()
    generator = torch.Generator().manual_seed(0)
    shape = (NUM_ENVS, NUM_CANDIDATES, STEPS, env.action_spec.shape[-1])
    # Small random actions: large ones drop baoding's balls, and dm_control restarts an
    # episode after a terminal step.
    actions = 0.1 * (2 * torch.rand(shape, generator=generator) - 1)

    def candidates(data: TensorDict, t: int) -> TensorDict:
        data = data.select("observation", "_physics_state").unsqueeze(1)
        return data.expand(NUM_ENVS, NUM_CANDIDATES).clone().set("action", actions[:, :, t])

    open_loop, predicted = [], start
    for t in range(STEPS):
        predicted = model(
            candidates(predicted, t) if t == 0 else predicted.set("action", actions[:, :, t])
        )["next"]
        open_loop.append(predicted["observation"])
    open_loop = torch.stack(open_loop, dim=2)  # [B, N, T, D]
    assert open_loop.dtype == torch.float32
    for candidate in range(NUM_CANDIDATES):
        env.set_seed(0)
        data = env.reset()
        for t in range(STEPS):
            one_step = model(candidates(data, t))["next", "observation"][:, candidate]
            data["action"] = actions[:, candidate, t]
            data = env.step(data)
            assert not data["next", "terminated"].any()
            expected = data["next", "observation"]
            torch.testing.assert_close(one_step, expected, rtol=0, atol=1e-6)
            torch.testing.assert_close(open_loop[:, candidate, t], expected, rtol=0, atol=1e-4)
            data = data["next"]
    env.close()


def test_missing_physics_state_names_the_key():
    model = simulator("valve")
    data = TensorDict(observation=torch.zeros(21), action=torch.zeros(9))
    with pytest.raises(KeyError, match="_physics_state"):
        model(data)
    data["_physics_state"] = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="shape"):
        model(data)


def test_unknown_task_and_unmodelled_options():
    with pytest.raises(ValueError, match="Unknown task"):
        SimulatorDynamics("pendulum")
    with pytest.raises(ValueError, match="trajectory"):
        SimulatorDynamics("handwriting", {"trajectory": "random"})


def test_mppi_with_the_simulator_turns_the_valve_to_its_goal():
    model = simulator("valve")
    reward = make_reward("valve")
    env = make_env("valve", seed=1, max_episode_steps=20)
    planner = FilteredMPPIPlanner(
        model,
        reward,
        env.action_spec,
        horizon=7,
        num_samples=64,
        gamma=10.0,
        beta=0.6,
        noise_std=0.3,
        generator=torch.Generator().manual_seed(0),
        model_state_key=model.state_key,
    )
    assert model.state_key in planner.in_keys
    env.append_transform(planner.make_tensordict_primer())
    rollout = env.rollout(20, planner)
    assert bool(
        reward.episode_success(rollout["next", "observation"], rollout["next", "terminated"])
    )
