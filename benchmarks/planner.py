"""Planner timing at the paper's Table 1 settings (issue 4): ms per control step.

For each task's dimensions (valve: s 21, a 9, N 200; baoding: s 40, a 24, N 700), the project's
``EnsembleDynamics`` (E 3, 2 x 500 hidden, random weights) and H 7, this times one control
step of the three planners for 1 and 20 batched envs, in float32 and bfloat16 (autocast), eager
and compiled. Every time is reported as a ratio to baselines measured in the same run:

- ``x peak``: the time the same model FLOPs take at this machine's GEMM peak (a 2048^3 matmul
  in the same dtype, measured in this run);
- ``x loop``: a bare tensor loop over the horizon calling the model as the planner does (its
  ``frozen()`` snapshot, built once a call, in fp32; the model under autocast in bf16) and the
  reward on the same number of candidates (what the planner adds on top of the model);
- ``x torchrl``: torchrl's ``CEMPlanner`` over a ``ModelBasedEnvBase`` wrapping the same
  ensemble, with the same number of model evaluations (same N, H, iterations), float32 eager.

With 20 envs only filtered MPPI (PDDM's planner) is timed, to keep the run to a few minutes.
Every case (the GEMM peaks, the baselines and the planners) is built first, then timed in
``--rounds`` interleaved rounds; each case keeps its best time over the rounds, the peaks
included. Run ``python benchmarks/planner.py`` or ``--quick`` (baoding, 1 env).
"""

from __future__ import annotations

import argparse

import torch
from allocator import add_system_malloc_flag, apply_allocator
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from timing import PEAK_SIZE, gemm, interleaved_best
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

from pddm_torchrl.models import EnsembleDynamics
from pddm_torchrl.planners import CEMPlanner, FilteredMPPIPlanner, RandomShootingPlanner

TASKS = {
    "valve": {"observation_dim": 21, "action_dim": 9, "num_samples": 200},
    "baoding": {"observation_dim": 40, "action_dim": 24, "num_samples": 700},
}
HORIZON = 7
ENSEMBLE_SIZE = 3
HIDDEN = 500
CEM_ITERATIONS = 3
CEM_ELITES = 20
PLANNERS = {
    "random shooting": (RandomShootingPlanner, {}),
    "cem": (CEMPlanner, {"num_elites": CEM_ELITES, "iterations": CEM_ITERATIONS}),
    "mppi": (FilteredMPPIPlanner, {"gamma": 20.0, "beta": 0.7}),
}
DTYPES = {"fp32": None, "bf16": torch.bfloat16}


def model_flops(task: dict, batch: int, iterations: int) -> float:
    """Multiply-add FLOPs of the ensemble evaluations of one control step."""
    inputs = task["observation_dim"] + task["action_dim"]
    per_sample = inputs * HIDDEN + HIDDEN * HIDDEN + HIDDEN * task["observation_dim"]
    evaluations = ENSEMBLE_SIZE * task["num_samples"] * HORIZON * iterations * batch
    return 2 * per_sample * evaluations


def quadratic_reward(next_observation: torch.Tensor) -> torch.Tensor:
    return -next_observation.square().sum(-1, keepdim=True)


def make_reward() -> TensorDictModule:
    return TensorDictModule(quadratic_reward, [("next", "observation")], [("next", "reward")])


def make_planner(name, task, model, model_dtype, compiled: bool):
    planner_class, options = PLANNERS[name]
    spec = Bounded(-1.0, 1.0, shape=(task["action_dim"],))
    return planner_class(
        model,
        make_reward(),
        spec,
        horizon=HORIZON,
        num_samples=task["num_samples"],
        model_dtype=model_dtype,
        compile=compiled,
        **options,
    )


def bare_loop(model: EnsembleDynamics, task: dict, batch: int, iterations: int, model_dtype):
    """A tensor-only horizon loop over the model's ``predict`` and the reward, nothing else."""
    shape = (batch, task["num_samples"])
    observation = torch.randn(*shape, task["observation_dim"])
    actions = torch.rand(*shape, HORIZON, task["action_dim"]) * 2 - 1

    @torch.no_grad()
    def run():
        for _ in range(iterations):
            predict = model.predict if model_dtype is not None else model.frozen().predict
            state, total = observation, 0.0
            for t in range(HORIZON):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=model_dtype is not None):
                    state = predict(state, actions[..., t, :]).float()
                total = total + quadratic_reward(state)
            total.mean(0)

    return run


class EnsembleWorld(TensorDictModuleBase):
    """torchrl-side world model: member states ``[*B, E, D]`` advanced by the ensemble's
    ``frozen()`` snapshot, built at every model call (an env step knows no control step)."""

    def __init__(self, model: EnsembleDynamics):
        super().__init__()
        self.model = model
        self.in_keys = ["observation", "action"]
        self.out_keys = ["observation", "reward"]

    def forward(self, tensordict):
        members = tensordict["observation"].movedim(-2, 0)
        next_members = self.model.frozen().predict(members, tensordict["action"])
        reward = quadratic_reward(next_members).mean(0)
        tensordict.set("observation", next_members.movedim(0, -2))
        tensordict.set("reward", reward)
        return tensordict


class EnsembleWorldEnv(ModelBasedEnvBase):
    """A ``ModelBasedEnvBase`` over the ensemble, for torchrl's own planners."""

    def __init__(self, model: EnsembleDynamics, task: dict):
        super().__init__(EnsembleWorld(model))
        state = (ENSEMBLE_SIZE, task["observation_dim"])
        self.observation_spec = Composite(observation=Unbounded(shape=state))
        self.state_spec = Composite(observation=Unbounded(shape=state))
        self.action_spec = Bounded(-1.0, 1.0, shape=(task["action_dim"],))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict=None, **kwargs):
        return tensordict.clone()


def torchrl_step(model, task: dict, batch: int, iterations: int):
    """One control step of torchrl's ``CEMPlanner`` with the same model evaluations."""
    env = EnsembleWorldEnv(model, task)
    planner = TorchRLCEMPlanner(
        env,
        planning_horizon=HORIZON,
        optim_steps=iterations,
        num_candidates=task["num_samples"],
        top_k=CEM_ELITES,
    )
    members = torch.randn(batch, 1, task["observation_dim"]).expand(
        batch, ENSEMBLE_SIZE, task["observation_dim"]
    )
    data = TensorDict(observation=members.contiguous(), batch_size=[batch])
    return torch.no_grad()(lambda: planner(data.clone()))


def planner_step(planner, task: dict, batch: int):
    observation = torch.randn(batch, task["observation_dim"])
    data = TensorDict(observation=observation, batch_size=[batch])
    return lambda: planner(data.clone())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="baoding, 1 env only")
    parser.add_argument("--repeats", type=int, default=3, help="calls per case and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    parser.add_argument(
        "--fp32", action="store_true", help="float32 only (for CPUs that emulate bf16)"
    )
    add_system_malloc_flag(parser)
    args = parser.parse_args()
    apply_allocator(args)
    torch.set_num_threads(2)
    torch.manual_seed(0)
    # Every compiled planner configuration (class, dtype, sizes) is one more guarded entry of
    # the same plan_step code: keep all 16 compiled (past Dynamo's default limit of 8 entries
    # the others would run eager).
    torch._dynamo.config.recompile_limit = 64
    tasks = ["baoding"] if args.quick else list(TASKS)
    batches = {1: list(PLANNERS)} if args.quick else {1: list(PLANNERS), 20: ["mppi"]}
    dtypes = {"fp32": None} if args.fp32 else DTYPES
    cases, rows = {}, []
    for name, dtype in dtypes.items():
        cases["peak", name], peak_flops = gemm(dtype or torch.float32)
    for task_name in tasks:
        task = TASKS[task_name]
        model = EnsembleDynamics(
            task["observation_dim"], task["action_dim"], ENSEMBLE_SIZE, (HIDDEN, HIDDEN)
        ).eval()
        for batch, names in batches.items():
            for iterations in sorted({CEM_ITERATIONS if name == "cem" else 1 for name in names}):
                cases["torchrl", task_name, batch, iterations] = torchrl_step(
                    model, task, batch, iterations
                )
                for dtype_name, model_dtype in dtypes.items():
                    cases["loop", task_name, batch, iterations, dtype_name] = bare_loop(
                        model, task, batch, iterations, model_dtype
                    )
            for name in names:
                for dtype_name, model_dtype in dtypes.items():
                    for mode in ("eager", "compiled"):
                        planner = make_planner(name, task, model, model_dtype, mode == "compiled")
                        key = (task_name, batch, name, dtype_name, mode)
                        cases[key] = planner_step(planner, task, batch)
                        rows.append(key)
    for case in cases.values():
        case()  # warm-up, which also compiles the compiled planners before the timed rounds
    best = interleaved_best(cases, args.rounds, calls=args.repeats)
    peak = {name: peak_flops / best["peak", name] for name in dtypes}
    peaks = ", ".join(f"{name} {flops / 1e9:.0f} GFLOP/s" for name, flops in peak.items())
    print(f"GEMM peak ({PEAK_SIZE}^3, 2 threads, best of the rounds): {peaks}")
    print(
        "| task | envs | planner | dtype | mode | ms/step | x peak | x fp32 peak | x loop "
        "| x torchrl |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for task_name, batch, name, dtype_name, mode in rows:
        iterations = CEM_ITERATIONS if name == "cem" else 1
        flops = model_flops(TASKS[task_name], batch, iterations)
        seconds = best[task_name, batch, name, dtype_name, mode]
        loop_seconds = best["loop", task_name, batch, iterations, dtype_name]
        torchrl_seconds = best["torchrl", task_name, batch, iterations]
        print(
            f"| {task_name} | {batch} | {name} | {dtype_name} | {mode} | {seconds * 1e3:.1f} | "
            f"{seconds * peak[dtype_name] / flops:.2f} | {seconds * peak['fp32'] / flops:.2f} | "
            f"{seconds / loop_seconds:.2f} | {seconds / torchrl_seconds:.2f} |"
        )


if __name__ == "__main__":
    main()
