"""Env steps per second of each task through the TorchRL wrapper, against raw ``mj_step``.

For each task, the same compiled MuJoCo model is stepped two ways in the same run:

- raw: ``mujoco.mj_step`` on a bare ``MjData`` (``n_sub_steps`` calls make one control step);
- wrapped: ``make_env(task).rollout(...)`` with random actions (dm_control task, reward
  module, DMControlWrapper, CatTensors, DoubleToFloat, InitTracker, StepCounter, RewardSum).

The ratio ``wrapped / raw`` (control steps per second) is the share of raw physics throughput
that survives the whole stack.

Usage::

    python benchmarks/env_step.py [--steps 300] [--tasks valve cube ...]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch

from pddm_torchrl.envs import TASKS, make_env


def raw_control_steps_per_second(model: mujoco.MjModel, n_sub_steps: int, steps: int) -> float:
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    low, high = model.actuator_ctrlrange.T
    start = time.perf_counter()
    for _ in range(steps):
        data.ctrl[:] = rng.uniform(low, high)
        for _ in range(n_sub_steps):
            mujoco.mj_step(model, data)
    return steps / (time.perf_counter() - start)


def wrapped_control_steps_per_second(env, steps: int) -> float:
    env.rollout(5, break_when_any_done=False)  # warm-up
    start = time.perf_counter()
    rollout = env.rollout(steps, break_when_any_done=False)
    elapsed = time.perf_counter() - start
    return rollout.numel() / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    torch.set_num_threads(1)

    print("| task | substeps | raw mj_step control steps/s | TorchRL env steps/s | ratio |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        env = make_env(task, seed=0)
        dm_env = env.base_env._env
        n_sub_steps = dm_env._n_sub_steps
        model = dm_env.physics.model.ptr
        wrapped = wrapped_control_steps_per_second(env, args.steps)
        raw = raw_control_steps_per_second(model, n_sub_steps, args.steps)
        print(f"| {task} | {n_sub_steps} | {raw:.0f} | {wrapped:.0f} | {wrapped / raw:.2f} |")


if __name__ == "__main__":
    main()
