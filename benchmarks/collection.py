"""Planned collection throughput at the baoding size: the in-process collector against
``collector=ray`` with 1 and 2 workers on this machine, and a projection for a cluster.

Every case collects batches of ``--num-envs`` envs x ``--steps`` control steps with the
recipe's baoding planner (``conf/task/baoding.yaml``: N 700, H 7, E 3, 2 x 500 hidden, random
weights) and reports env steps per second (the best of ``--batches`` timed batches after one
warm-up batch):

- ``in-process``: one :class:`~torchrl.collectors.Collector`, the envs in one ``SerialEnv``
  planned in one call on all of this machine's cores (``collector=single``);
- ``ray x1``: one Ray worker with all the cores and all the envs;
- ``ray x2``: two Ray workers, each with half the cores and half the envs.

It also times the weight push of ``update_policy_weights_()`` (one ``ray.put`` of the
planner's parameters and buffers, one copy per worker).

Projection for ``--machines`` machines like this one, each running one worker with all its
cores (``collector.num_workers=<machines>``, ``remote_config.num_cpus=<cores>``): the R T
env steps of a baoding iteration (R 30, T 100) split into ``ceil(R / machines)`` envs per
worker; a worker's cost per env step is the one measured for ``ray x1`` (assumed to hold at
that smaller env count); every batch adds the Ray overhead measured here (``ray x1`` batch
time minus ``in-process``) and one weight push, whose transfer is assumed to run at
``--bandwidth`` GB/s between machines. The fit runs on the driver alone and is not part of
the projection.

Usage::

    python benchmarks/collection.py [--num-envs 6] [--steps 10] [--batches 3] [--machines 8]
    python benchmarks/collection.py --smoke    # seconds: tiny planner and model, 1 batch
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import time

import ray
import torch
from allocator import add_system_malloc_flag, apply_allocator
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

from pddm_torchrl.config import CONF_DIR
from pddm_torchrl.distributed import start_ray
from pddm_torchrl.loop import CollectionProgress, make_agent, make_batched_env, make_collector

SMOKE = ["task.num_samples=16", "model.hidden_sizes=[16,16]"]


def baoding_config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        return compose("config", overrides=["+task=baoding", "collector=ray", *overrides])


def steps_per_second(collector, frames: int, batches: int) -> tuple[float, float, int]:
    """Best env steps per second over ``batches`` timed batches (after a warm-up batch),
    the best batch time in seconds and a batch's size in bytes."""
    iterator = iter(collector)
    next(iterator)
    best = math.inf
    for _ in range(batches):
        start = time.perf_counter()
        batch = next(iterator)
        best = min(best, time.perf_counter() - start)
        assert batch.numel() == frames
    return frames / best, best, batch.bytes()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=6)
    parser.add_argument("--steps", type=int, default=10, help="control steps per env a batch")
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--machines", type=int, default=8)
    parser.add_argument("--bandwidth", type=float, default=1.0, help="GB/s between machines")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, 1 batch: seconds")
    add_system_malloc_flag(parser)
    args = parser.parse_args()
    if args.smoke:
        args.num_envs, args.steps, args.batches = 2, 2, 1
    allocator = apply_allocator(args)  # before Ray starts: its workers inherit the setting
    os.environ.pop("OMP_NUM_THREADS", None)  # each worker's threads: its num_cpus
    cores = os.cpu_count()
    torch.set_num_threads(cores)
    cfg = baoding_config(SMOKE if args.smoke else [])
    task, options = cfg.task.name, dict(cfg.task.options)
    _, _, planner = make_agent(cfg, task, options)
    policy = CollectionProgress(planner)
    frames = args.num_envs * args.steps

    def env_fn(num_envs: int):
        return functools.partial(
            make_batched_env,
            task,
            options,
            num_envs,
            args.steps,
            "serial",
            planner.make_tensordict_primer,
        )

    owns_ray = start_ray(num_cpus=cores)  # one local cluster for both Ray cases
    rates, batch_seconds, push_ms = {}, {}, {}
    single = make_collector(
        OmegaConf.create({"name": "single"}), env_fn(args.num_envs), policy, frames
    )
    rates["in-process"], batch_seconds["in-process"], batch_bytes = steps_per_second(
        single, frames, args.batches
    )
    single.shutdown()
    for workers in (1, 2):
        collector_cfg = cfg.collector.copy()
        collector_cfg.num_workers = workers
        collector_cfg.remote_config.num_cpus = cores // workers
        collector = make_collector(collector_cfg, env_fn(args.num_envs // workers), policy, frames)
        start = time.perf_counter()
        collector.update_policy_weights_()
        push_ms[workers] = 1000 * (time.perf_counter() - start)
        name = f"ray x{workers}"
        rates[name], batch_seconds[name], _ = steps_per_second(collector, frames, args.batches)
        collector.shutdown()
    if owns_ray:
        ray.shutdown()

    weights = TensorDict.from_module(policy).data
    megabytes = weights.bytes() / 1e6
    print(
        f"baoding collection, {args.num_envs} envs x {args.steps} steps a batch, N "
        f"{cfg.planner.num_samples}, H {cfg.planner.horizon}, hidden "
        f"{list(cfg.model.hidden_sizes)}, {cores} cores, {allocator}"
    )
    for name, rate in rates.items():
        print(
            f"  {name:11s} {rate:8.1f} env steps/s  ({batch_seconds[name]:.2f} s a batch, "
            f"{rate / rates['in-process']:.2f}x in-process)"
        )
    for workers, ms in push_ms.items():
        print(f"  weight push to {workers} worker(s): {ms:.1f} ms ({megabytes:.2f} MB)")
    print(f"  a batch: {batch_bytes / 1e3 / frames:.2f} kB a transition back to the driver")

    R, T = cfg.task.rollouts_per_iteration, cfg.task.rollout_length
    envs = math.ceil(R / args.machines)
    step_cost = 1.0 / rates["ray x1"]  # one worker, all cores: seconds per env step
    overhead = max(batch_seconds["ray x1"] - batch_seconds["in-process"], 0.0)
    push = push_ms[1] / 1000 + megabytes / 1000 / args.bandwidth
    iteration = envs * T * step_cost + overhead + push
    collected = args.machines * envs * T
    print(
        f"projection, {args.machines} machines like this one, 1 worker of {cores} cores "
        f"each, {envs} envs a worker (R {R} -> {args.machines * envs}), T {T}:\n"
        f"  {iteration:.1f} s of collection an iteration ({envs * T * step_cost:.1f} s "
        f"planning + {overhead:.2f} s Ray overhead + {push:.2f} s push at "
        f"{args.bandwidth:g} GB/s), {collected / iteration:.0f} env steps/s, "
        f"{collected / iteration / rates['in-process']:.1f}x this machine in-process "
        f"({R * T / rates['in-process']:.0f} s an iteration here)"
    )


if __name__ == "__main__":
    main()
