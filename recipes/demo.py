"""Scripted rollout of every task, each written to an mp4 (``make demo``): a look at the scenes.

Each task runs one short episode with smooth random actions (a slow sine per actuator) around
its zero-action pose and is rendered from camera 0; the videos land in ``--out``
(``videos/``). The D'Claw's actions swing over +-0.6; the hand's over +-0.15, small enough
that the cube, the pencil and the balls stay in the hand for the default 40 steps (at +-0.6
the balls fell after 9 steps).

Usage::

    python recipes/demo.py [--steps 40] [--out videos] [--tasks valve baoding ...]
"""

from __future__ import annotations

import argparse
import math

import torch

from pddm_torchrl.envs import TASKS, control_timestep, make_env
from pddm_torchrl.video import write_mp4

#: Half-width of each task's scripted actions (normalized units).
AMPLITUDE = {"valve": 0.6, "cube": 0.15, "handwriting": 0.15, "baoding": 0.15}


def smooth_actions(steps: int, action_dim: int, seed: int, amplitude: float) -> torch.Tensor:
    """Slow sinusoids in ``[-amplitude, amplitude]``, a random frequency and phase per
    actuator: ``[steps, action_dim]``."""
    generator = torch.Generator().manual_seed(seed)
    frequency = 0.05 + 0.1 * torch.rand(action_dim, generator=generator)
    phase = 2 * math.pi * torch.rand(action_dim, generator=generator)
    time = torch.arange(steps, dtype=torch.float32).unsqueeze(-1)
    return amplitude * torch.sin(2 * math.pi * frequency * time + phase)


def replay(actions: torch.Tensor):
    """A policy playing ``actions[t]`` at step ``t`` (read from ``"step_count"``)."""

    def policy(td):
        return td.set("action", actions[td["step_count"].squeeze(-1)])

    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--out", default="videos")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    for task in args.tasks:
        env = make_env(task, seed=0, from_pixels=True, render_kwargs={"height": 240, "width": 320})
        action_dim = env.action_spec.shape[-1]
        actions = smooth_actions(args.steps, action_dim, seed=0, amplitude=AMPLITUDE[task])

        rollout = env.rollout(args.steps, replay(actions))
        frames = torch.cat([rollout["pixels"][:1], rollout["next", "pixels"]])
        total_reward = rollout["next", "reward"].sum().item()
        path = write_mp4(frames, f"{args.out}/{task}.mp4", fps=1 / control_timestep(env))
        print(f"{task}: {len(rollout)} steps, return {total_reward:.1f}, video {path}")


if __name__ == "__main__":
    main()
