"""Seed data: how long random rollouts keep the object, random walk against uniform actions.

    python benchmarks/seed_data.py                       # baoding and cube, 60 rollouts each
    python benchmarks/seed_data.py --tasks valve --rollouts 20 --length 40

Each task's rollouts of ``--length`` steps (the seed-data length of the original code: 30 for
the hand tasks) are collected twice from the same seed, once with the task's
:class:`~pddm_torchrl.policies.RandomWalkPolicy` (its ``conf/task`` values) and once with
i.i.d. uniform actions (torchrl's ``RandomPolicy``, the seed policy before 2026-12-15). It
prints the mean episode length and the share of rollouts that last all ``--length`` steps.
"""

from __future__ import annotations

import argparse

import torch
from hydra import compose, initialize_config_dir
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy

from pddm_torchrl.config import CONF_DIR
from pddm_torchrl.envs import make_env, make_reward
from pddm_torchrl.loop import episode_metrics
from pddm_torchrl.policies import RandomWalkPolicy


def rollout_lengths(task: str, options: dict, policy, rollouts: int, length: int, seed: int):
    """Lengths of ``rollouts`` rollouts of up to ``length`` steps, one env after the other."""
    env = make_env(task, seed=seed, max_episode_steps=length, **options)
    torch.manual_seed(seed)
    collector = Collector(
        env,
        policy(env.action_spec),
        frames_per_batch=length,
        total_frames=rollouts * length,
        reset_at_each_iter=True,
        auto_register_policy_transforms=True,
    )
    reward = make_reward(task)
    lengths = []
    for batch in collector:
        # reset_at_each_iter: each batch starts one rollout; keep only its first episode
        first = batch[: int((~batch["next", "done"].squeeze(-1)).long().cumprod(0).sum()) + 1]
        lengths.append(episode_metrics(first, reward)["episode_length"])
    collector.shutdown()
    return torch.tensor(lengths)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["baoding", "cube"])
    parser.add_argument("--rollouts", type=int, default=60)
    parser.add_argument("--length", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for task in args.tasks:
        with initialize_config_dir(str(CONF_DIR), version_base=None):
            cfg = compose("config", [f"+task={task}"])
        walk = dict(cfg.task.random_policy)
        policies = {
            f"random walk {walk}": lambda spec, walk=walk: RandomWalkPolicy(spec, **walk),
            "uniform": RandomPolicy,
        }
        for name, policy in policies.items():
            lengths = rollout_lengths(
                cfg.task.name, dict(cfg.task.options), policy, args.rollouts, args.length, args.seed
            )
            full = float((lengths == args.length).float().mean())
            print(
                f"{task:8s} {name:55s} mean episode length {lengths.mean():5.1f} of "
                f"{args.length}, median {lengths.median():4.0f}, full length {full:.2f}"
            )


if __name__ == "__main__":
    main()
