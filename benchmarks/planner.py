"""Planner timing at the paper's Table 1 settings (issue 4): ms per control step.

For each task's dimensions (valve: s 21, a 9, N 200; baoding: s 40, a 24, N 700), the project's
``EnsembleDynamics`` (E 3, 2 x 500 hidden, random weights) and H 7, this times one control
step of the three planners for 1 and 20 batched envs, in float32 and bfloat16 (autocast), eager
and compiled. Every time is reported as a ratio to baselines measured in the same run:

- ``x peak``: the time the same model FLOPs take at this machine's GEMM peak (a 2048^3 matmul
  in the same dtype, measured in this run);
- ``x loop``: a bare tensor loop over the horizon calling ``EnsembleDynamics.predict`` and the
  reward on the same number of candidates (what the planner adds on top of the model);
- ``x torchrl``: torchrl's ``CEMPlanner`` over a ``ModelBasedEnvBase`` wrapping the same
  ensemble, with the same number of model evaluations (same N, H, iterations), float32 eager.

With 20 envs only filtered MPPI (PDDM's planner) is timed, to keep the run to a few minutes.
Run ``python benchmarks/planner.py`` or ``--quick`` (baoding, 1 env).
"""

from __future__ import annotations

import argparse
import time

import torch
from allocator import add_system_malloc_flag, apply_allocator
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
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


def best_seconds(fn, repeats: int) -> float:
    """Best wall time of ``fn()`` over ``repeats`` calls, after one warm-up call.

    The best (not the median) time: this machine is shared, and other jobs only ever add time.
    """
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def gemm_peak_flops(dtype: torch.dtype, size: int = 2048) -> float:
    """FLOP/s of a ``size^3`` matmul in ``dtype``."""
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    return 2 * size**3 / best_seconds(lambda: a @ b, repeats=10)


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
    """A tensor-only horizon loop over ``model.predict`` and the reward, nothing else."""
    shape = (batch, task["num_samples"])
    observation = torch.randn(*shape, task["observation_dim"])
    actions = torch.rand(*shape, HORIZON, task["action_dim"]) * 2 - 1

    @torch.no_grad()
    def run():
        for _ in range(iterations):
            state, total = observation, 0.0
            for t in range(HORIZON):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=model_dtype is not None):
                    state = model.predict(state, actions[..., t, :]).float()
                total = total + quadratic_reward(state)
            total.mean(0)

    return run


class EnsembleWorld(TensorDictModuleBase):
    """torchrl-side world model: member states ``[*B, E, D]`` advanced by the ensemble."""

    def __init__(self, model: EnsembleDynamics):
        super().__init__()
        self.model = model
        self.in_keys = ["observation", "action"]
        self.out_keys = ["observation", "reward"]

    def forward(self, tensordict):
        members = tensordict["observation"].movedim(-2, 0)
        next_members = self.model.predict(members, tensordict["action"])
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
    parser.add_argument("--repeats", type=int, default=5)
    add_system_malloc_flag(parser)
    args = parser.parse_args()
    apply_allocator(args)
    torch.set_num_threads(2)
    torch.manual_seed(0)
    peak = {name: gemm_peak_flops(dtype or torch.float32) for name, dtype in DTYPES.items()}
    print(
        f"GEMM peak (2048^3, 2 threads): fp32 {peak['fp32'] / 1e9:.0f} GFLOP/s, "
        f"bf16 {peak['bf16'] / 1e9:.0f} GFLOP/s"
    )
    tasks = ["baoding"] if args.quick else list(TASKS)
    batches = {1: list(PLANNERS)} if args.quick else {1: list(PLANNERS), 20: ["mppi"]}
    print(
        "| task | envs | planner | dtype | mode | ms/step | x peak | x fp32 peak | x loop "
        "| x torchrl |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for task_name in tasks:
        task = TASKS[task_name]
        model = EnsembleDynamics(
            task["observation_dim"], task["action_dim"], ENSEMBLE_SIZE, (HIDDEN, HIDDEN)
        ).eval()
        for batch, names in batches.items():
            torchrl_seconds = {
                iterations: best_seconds(torchrl_step(model, task, batch, iterations), args.repeats)
                for iterations in sorted({CEM_ITERATIONS if name == "cem" else 1 for name in names})
            }
            for name in names:
                iterations = CEM_ITERATIONS if name == "cem" else 1
                flops = model_flops(task, batch, iterations)
                for dtype_name, model_dtype in DTYPES.items():
                    loop_seconds = best_seconds(
                        bare_loop(model, task, batch, iterations, model_dtype), args.repeats
                    )
                    for compiled in (False, True):
                        torch._dynamo.reset()
                        planner = make_planner(name, task, model, model_dtype, compiled)
                        seconds = best_seconds(planner_step(planner, task, batch), args.repeats)
                        print(
                            f"| {task_name} | {batch} | {name} | {dtype_name} | "
                            f"{'compiled' if compiled else 'eager'} | {seconds * 1e3:.1f} | "
                            f"{seconds * peak[dtype_name] / flops:.2f} | "
                            f"{seconds * peak['fp32'] / flops:.2f} | "
                            f"{seconds / loop_seconds:.2f} | "
                            f"{seconds / torchrl_seconds[iterations]:.2f} |",
                            flush=True,
                        )


if __name__ == "__main__":
    main()
