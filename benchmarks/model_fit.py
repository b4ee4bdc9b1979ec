"""Ensemble dynamics benchmark (issue 3): fit time per epoch and forward throughput.

At the baoding sizes (observation 40, action 24, hidden 2 x 500) it measures, in one run:

- one training epoch over 100k transitions (batch 500 per member, fused Adam) for E = 1, 3, 5
  members with :func:`pddm_torchrl.models.train_epoch`, as a ratio to E = 1 and to a plain
  PyTorch loop over per-member ``nn.Sequential`` models (the same minibatches and optimizer),
  and under bfloat16 autocast (``fit(compute_dtype=torch.bfloat16)``);
- the forward throughput of the planner's ``EnsembleDynamics.frozen().predict`` at its shape
  (each member rolls 700 candidates from its own state through 7 chained steps, as one planner
  call does, the snapshot built once a rollout), as a share of the fp32 GEMM peak (a 2048^3
  matmul) timed in the same rounds, against the plain loop, and under bfloat16 autocast
  against the bf16 GEMM peak.

Training FLOPs are counted as 3x the forward FLOPs (forward, input and weight gradients).

Every timing is the fastest of ``--repeats`` runs, interleaved across the variants, because the
machine is shared: the fastest run is the least disturbed one. Run with
``python benchmarks/model_fit.py`` (a few minutes on 2 cores) or ``--quick`` for a smoke run.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
from allocator import add_system_malloc_flag, apply_allocator
from timing import gemm, interleaved_best
from torch import nn

from pddm_torchrl.models import EnsembleDynamics, make_optimizer, train_epoch

OBSERVATION_DIM, ACTION_DIM, HIDDEN = 40, 24, (500, 500)
HORIZON = 7  # chained model steps a forward timing covers (the planner's H, Table 1)


def flops_per_row(observation_dim: int, action_dim: int, hidden: tuple[int, ...]) -> int:
    """Multiply-adds x 2 of one member's forward pass on one row."""
    widths = [observation_dim + action_dim, *hidden, observation_dim]
    return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=True))


def synthetic_rows(num_rows: int) -> list[torch.Tensor]:
    observation = torch.randn(num_rows, OBSERVATION_DIM)
    action = torch.rand(num_rows, ACTION_DIM) * 2 - 1
    next_observation = observation + 0.1 * torch.tanh(observation + action.sum(-1, keepdim=True))
    return [observation, action, next_observation]


def fitted_model(ensemble_size: int, rows: list[torch.Tensor]) -> EnsembleDynamics:
    model = EnsembleDynamics(OBSERVATION_DIM, ACTION_DIM, ensemble_size, HIDDEN)
    model.update_normalizers_(*rows)
    return model


def plain_members(ensemble_size: int) -> nn.ModuleList:
    """The plain baseline: one ``nn.Sequential`` a member."""
    widths = [OBSERVATION_DIM + ACTION_DIM, *HIDDEN, OBSERVATION_DIM]
    members = nn.ModuleList()
    for _ in range(ensemble_size):
        layers = []
        for width_in, width_out in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.Linear(width_in, width_out), nn.ReLU()]
        members.append(nn.Sequential(*layers[:-1]))
    return members


def plain_inputs(model: EnsembleDynamics, observation, action) -> torch.Tensor:
    observation = model.observation_normalizer.normalize(observation)
    return torch.cat([observation, model.action_normalizer.normalize(action)], -1)


def ensemble_epoch(model: EnsembleDynamics, rows: list[torch.Tensor], batch_size: int, dtype=None):
    optimizer = make_optimizer(model)
    return lambda: train_epoch(model, optimizer, rows, batch_size, compute_dtype=dtype)


def looped_epoch(model: EnsembleDynamics, rows: list[torch.Tensor], batch_size: int):
    """The plain baseline's epoch: the same minibatch scheme, a Python loop over members."""
    members = plain_members(model.ensemble_size)
    optimizer = make_optimizer(members)
    observation, action, next_observation = rows

    def epoch():
        orders = torch.rand(model.ensemble_size, observation.shape[0]).argsort(dim=1)
        for indices in orders.split(batch_size, dim=1):
            optimizer.zero_grad(set_to_none=True)
            total = 0.0
            for member, member_indices in zip(members, indices, strict=True):
                obs, act = observation[member_indices], action[member_indices]
                target = model.delta_normalizer.normalize(next_observation[member_indices] - obs)
                prediction = member(plain_inputs(model, obs, act))
                total = total + (prediction - target).pow(2).mean()
            total.backward()
            optimizer.step()

    return epoch


def forward_variants(model: EnsembleDynamics, candidates: int) -> dict[str, Callable]:
    """The planner's rollout (each member advances ``candidates`` from its own state for
    ``HORIZON`` chained steps) as the planners run it: the ensemble's ``frozen()`` snapshot
    built once a rollout in fp32, the model itself under bf16 autocast; and looped over plain
    members."""
    members = plain_members(model.ensemble_size)
    observation = torch.randn(model.ensemble_size, candidates, OBSERVATION_DIM)
    actions = torch.rand(HORIZON, candidates, ACTION_DIM) * 2 - 1

    def looped_step(state, action):
        return torch.stack(
            [
                obs + model.delta_normalizer.unnormalize(member(plain_inputs(model, obs, action)))
                for member, obs in zip(members, state, strict=True)
            ]
        )

    def rollout(make_step, dtype=None):
        def run():
            state, step = observation, make_step()
            with torch.autocast("cpu", dtype, enabled=dtype is not None):
                for action in actions:
                    state = step(state, action)
            return state

        return run

    return {
        "ensemble": rollout(lambda: model.frozen().predict),
        "loop": rollout(lambda: looped_step),
        "bf16": rollout(lambda: model.predict, torch.bfloat16),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: 5k rows")
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=2, help="epochs timed per variant")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--fp32", action="store_true", help="float32 only (for CPUs that emulate bf16)"
    )
    add_system_malloc_flag(parser)
    args = parser.parse_args()
    apply_allocator(args)
    if args.quick:
        args.rows = 5_000
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = synthetic_rows(args.rows)
    sizes = (1, 3, 5)
    models = {size: fitted_model(size, rows) for size in sizes}
    row_flops = flops_per_row(OBSERVATION_DIM, ACTION_DIM, HIDDEN)
    candidates = 700

    # Forward: every variant interleaved with the fp32 / bf16 GEMMs it is compared to.
    functions, flops = {}, {}
    dtypes = (torch.float32,) if args.fp32 else (torch.float32, torch.bfloat16)
    for dtype in dtypes:
        functions[f"gemm {dtype}"], flops[f"gemm {dtype}"] = gemm(dtype)
    for size, model in models.items():
        for name, function in forward_variants(model, candidates).items():
            if name == "bf16" and args.fp32:
                continue
            functions[f"{name} E={size}"] = function
            flops[f"{name} E={size}"] = HORIZON * size * candidates * row_flops
    with torch.no_grad():
        seconds = interleaved_best(functions, rounds=10 if args.quick else 50)
    speed = {name: flops[name] / seconds[name] / 1e9 for name in functions}
    nan = float("nan")  # the bf16 cases of an --fp32 run
    peak32, peak16 = speed["gemm torch.float32"], speed.get("gemm torch.bfloat16", nan)

    # Fit: one epoch a variant, interleaved, with the fp32 GEMM timed in the same rounds.
    epochs = {"gemm": gemm(torch.float32)[0]}
    for size, model in models.items():
        epochs[f"ensemble E={size}"] = ensemble_epoch(model, rows, 500)
        epochs[f"loop E={size}"] = looped_epoch(model, rows, 500)
        if not args.fp32:
            epochs[f"bf16 E={size}"] = ensemble_epoch(model, rows, 500, torch.bfloat16)
    epoch_seconds = interleaved_best(epochs, args.repeats)
    fit_peak = flops["gemm torch.float32"] / epoch_seconds["gemm"] / 1e9

    print(
        f"torch {torch.__version__}, {args.threads} threads, observation {OBSERVATION_DIM}, "
        f"action {ACTION_DIM}, hidden {HIDDEN}, fastest of the interleaved repeats"
    )
    print(
        f"\nForward, {candidates} candidates a member, {HORIZON} chained steps (fp32 GEMM peak "
        f"{peak32:.0f} GFLOP/s, "
        f"bf16 {peak16:.0f}, same rounds):"
    )
    print(
        "| E | ensemble GFLOP/s | % fp32 peak | plain loop GFLOP/s | ensemble / loop speed |"
        " bf16 autocast GFLOP/s | % bf16 peak |"
    )
    print("|---|---|---|---|---|---|---|")
    for size in sizes:
        ensemble, loop, bf16 = (
            speed.get(f"{name} E={size}", nan) for name in ("ensemble", "loop", "bf16")
        )
        print(
            f"| {size} | {ensemble:.0f} | {ensemble / peak32:.0%} | {loop:.0f} | "
            f"{ensemble / loop:.2f} | {bf16:.0f} | {bf16 / peak16:.0%} |"
        )
    print(
        f"\nFit, one epoch over {args.rows} transitions, batch 500 a member, fused Adam "
        f"(fp32 GEMM peak {fit_peak:.0f} GFLOP/s, same rounds):"
    )
    print(
        "| E | ensemble epoch (s) | ratio to E=1 | % fp32 peak | plain loop epoch (s) |"
        " ensemble / loop time | bf16 autocast epoch (s) | fp32 / bf16 time |"
    )
    print("|---|---|---|---|---|---|---|---|")
    single = epoch_seconds["ensemble E=1"]
    for size in sizes:
        ensemble, loop, bf16 = (
            epoch_seconds.get(f"{name} E={size}", nan) for name in ("ensemble", "loop", "bf16")
        )
        efficiency = 3 * size * args.rows * row_flops / ensemble / 1e9 / fit_peak
        print(
            f"| {size} | {ensemble:.2f} | {ensemble / single:.2f} | {efficiency:.0%} | "
            f"{loop:.2f} | {ensemble / loop:.2f} | {bf16:.2f} | {ensemble / bf16:.2f} |"
        )


if __name__ == "__main__":
    main()
