"""Planning with the simulator against the learned ensemble, and the rollout's thread scaling.

    python benchmarks/simulator.py [--task baoding] [--num-samples 700] [--horizon 7]

Times one MPPI control step (ms) at the task's state after reset with three world models:
the learned ensemble (:class:`~pddm_torchrl.models.EnsembleDynamics`, 2x500 hidden, 3
members, random weights: the cost does not depend on them) and
:class:`~pddm_torchrl.models.SimulatorDynamics` with a ``mujoco.rollout`` pool of 1 and 2
threads, interleaved (:func:`timing.interleaved_best`), and prints the ratios measured in the
same run. The baoding size of Table 1 is N 700, H 7.
"""

from __future__ import annotations

import argparse

import torch
from timing import interleaved_best

from pddm_torchrl.envs import make_env, make_reward
from pddm_torchrl.models import EnsembleDynamics, SimulatorDynamics
from pddm_torchrl.planners import FilteredMPPIPlanner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="baoding")
    parser.add_argument("--num-samples", type=int, default=700)
    parser.add_argument("--horizon", type=int, default=7)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = make_env(args.task, seed=0)
    reward = make_reward(args.task)
    observation_dim = env.observation_spec["observation"].shape[-1]
    action_dim = env.action_spec.shape[-1]
    models = {
        "ensemble": EnsembleDynamics(observation_dim, action_dim, ensemble_size=3),
        **{f"simulator x{n}": SimulatorDynamics(args.task, nthread=n) for n in (1, 2)},
    }
    cases = {}
    for name, model in models.items():
        state_key = model.state_key if isinstance(model, SimulatorDynamics) else None
        planner = FilteredMPPIPlanner(
            model,
            reward,
            env.action_spec,
            horizon=args.horizon,
            num_samples=args.num_samples,
            model_state_key=state_key,
        )
        probe = make_env(args.task, seed=0).append_transform(planner.make_tensordict_primer())
        data = probe.reset()
        cases[name] = lambda planner=planner, data=data: planner(data.clone())
    best = interleaved_best(cases, rounds=args.rounds)
    print(f"{args.task}: N {args.num_samples}, H {args.horizon}, one MPPI control step")
    for name, seconds in best.items():
        print(f"  {name:<14} {1000 * seconds:10.1f} ms")
    print(f"  simulator x1 / ensemble: {best['simulator x1'] / best['ensemble']:.1f}x")
    print(f"  rollout scaling, 1 -> 2 threads: {best['simulator x1'] / best['simulator x2']:.2f}x")


if __name__ == "__main__":
    main()
