"""Wall-clock split of one PDDM iteration at the baoding settings, and the projected cost of
the paper-scale baoding run (100k transitions).

Measured in one run, on a sample of each phase:

- planning: ms per control step of the planner (N 700, H 7, E 3, 2 x 500) for ``num_envs``
  batched envs (one call plans them all);
- simulation: ms per control step of ``num_envs`` envs with random actions (TorchRL stack);
- fitting: seconds per epoch per 1k transitions (batch 500, 3 members);
- logging and checkpointing: seconds to write a checkpoint with the measured buffer size.

The projection sums, over the iterations needed to reach ``--total`` transitions with
``R * T`` new transitions per iteration, the collection cost (planning + simulation per
step) and the fit cost (``epochs`` passes over the data gathered so far).

Usage::

    python benchmarks/iteration.py [--num-envs 6] [--steps 20] [--total 100000]
        [--model-dtype bfloat16] [--system-malloc]

Like the recipes, it first calls :func:`pddm_torchrl.memory.retain_freed_memory`;
``--system-malloc`` skips it (the A/B of that setting, `benchmarks/allocator.py`).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from allocator import add_system_malloc_flag, apply_allocator
from omegaconf import OmegaConf

from pddm_torchrl.checkpoint import save_checkpoint
from pddm_torchrl.envs import make_reward
from pddm_torchrl.loop import (
    make_batched_env,
    make_buffer,
    make_model,
    make_planner,
    make_random_collector,
)
from pddm_torchrl.models import fit

BAODING = {"R": 30, "T": 100, "N": 700, "H": 7, "gamma": 20.0, "beta": 0.7, "E": 3, "epochs": 40}


def seconds(fn, repeats: int = 1) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=6)
    parser.add_argument("--steps", type=int, default=20, help="control steps sampled per phase")
    parser.add_argument("--fit-rows", type=int, default=10_000)
    parser.add_argument("--total", type=int, default=100_000)
    parser.add_argument("--random-rollouts", type=int, default=20)
    parser.add_argument("--model-dtype", choices=["float32", "bfloat16"], default="float32")
    add_system_malloc_flag(parser)
    args = parser.parse_args()
    allocator = apply_allocator(args)
    torch.set_num_threads(2)

    env = make_batched_env("baoding", {"direction": "ccw"}, args.num_envs, BAODING["T"])
    reward = make_reward("baoding")
    model_cfg = OmegaConf.create(
        {"ensemble_size": BAODING["E"], "hidden_sizes": [500, 500], "learn_variance": False}
    )
    model = make_model(model_cfg, "baoding", 40, 24)
    planner_cfg = OmegaConf.create(
        {
            "name": "mppi",
            "horizon": BAODING["H"],
            "num_samples": BAODING["N"],
            "gamma": BAODING["gamma"],
            "beta": BAODING["beta"],
            "model_dtype": args.model_dtype,
        }
    )
    planner = make_planner(planner_cfg, model, reward, env.action_spec)

    frames = max(args.fit_rows, args.steps * args.num_envs)
    random_walk = {"speed_min": 0.05, "speed_max": 0.15, "hold": 2}  # the task's seed policy
    seed_collector = make_random_collector(
        "baoding",
        {"direction": "ccw"},
        random_walk,
        -(-frames // BAODING["T"]),
        BAODING["T"],
        num_envs=args.num_envs,
    )
    data = next(iter(seed_collector)).reshape(-1)
    seed_collector.shutdown()
    simulation_td = env.reset()

    def simulate():
        nonlocal simulation_td
        simulation_td = env.rand_step(simulation_td)["next"]

    sim_ms = 1000 * seconds(simulate, args.steps)
    plan_td = data[: args.num_envs].select("observation", "is_init").clone()
    planner(plan_td.clone())  # warm-up
    plan_ms = 1000 * seconds(lambda: planner(plan_td.clone()), args.steps)
    rows = data[: args.fit_rows]
    fit_epoch_s = seconds(lambda: fit(model, rows, epochs=1, progress=False))
    fit_s_per_krow_epoch = fit_epoch_s / (len(rows) / 1000)
    buffer = make_buffer(len(rows))
    buffer.extend(rows)
    with tempfile.TemporaryDirectory() as folder:
        checkpoint_s = seconds(
            lambda: save_checkpoint(
                folder,
                model=model,
                buffer=buffer,
                state={"iteration": 0},
                config=OmegaConf.create({}),
            )
        )
    per_iteration = BAODING["R"] * BAODING["T"]
    steps_per_env = per_iteration / args.num_envs
    collect_s = steps_per_env * (plan_ms + sim_ms) / 1000
    data_size = args.random_rollouts * BAODING["T"]
    total_s, iterations = 0.0, 0
    while data_size < args.total:
        iterations += 1
        fit_s = BAODING["epochs"] * fit_s_per_krow_epoch * data_size / 1000
        total_s += fit_s + collect_s + checkpoint_s * data_size / len(rows)
        data_size += per_iteration

    print(
        f"num_envs {args.num_envs}, planner model dtype {args.model_dtype}, "
        f"torch threads {torch.get_num_threads()}, "
        f"{allocator}"
    )
    rows_50k = 50_000 / 1000
    table = [
        ("planning", f"{plan_ms:.1f} ms / step", steps_per_env * plan_ms / 1000),
        ("simulation", f"{sim_ms:.1f} ms / step", steps_per_env * sim_ms / 1000),
        (
            "fitting",
            f"{fit_s_per_krow_epoch:.3f} s / epoch / 1k rows",
            BAODING["epochs"] * fit_s_per_krow_epoch * rows_50k,
        ),
        (
            "checkpoint",
            f"{checkpoint_s:.2f} s / {len(rows)} rows",
            checkpoint_s * 50_000 / len(rows),
        ),
    ]
    print("| phase | measured | per iteration at 50k transitions (s) |")
    print("|---|---|---|")
    for phase, measured, per_iteration_s in table:
        print(f"| {phase} | {measured} | {per_iteration_s:.1f} |")
    print(
        f"projected paper-scale run: {iterations} iterations to {args.total} transitions, "
        f"{total_s / 3600:.2f} h"
    )


if __name__ == "__main__":
    main()
