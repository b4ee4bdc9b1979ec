"""Diagnose a trained PDDM run: where its learned model goes wrong, and how MPPI's weights
concentrate.

    python recipes/diagnose.py run_dir=runs/baoding/<run> episodes=1 episode_length=100
    python recipes/diagnose.py run_dir=runs/baoding/<run> +planner.model_dtype=bfloat16
    python recipes/diagnose.py run_dir=runs/cube/<run> +task_options.goals=right_90

The run's planner, with the ensemble of its checkpoint, plans ``episodes`` episodes on a fresh
env of its task (``task.eval_options``, with ``task_options`` merged over them as in
``recipes/evaluate.py``: one goal of the cube, baoding's other direction) that also carries the
true physics state (:class:`~pddm_torchrl.models.PhysicsState`). At every control step the plan
the planner executes (``("next", "_plan")``, ``[H, A]``) is rolled open loop from the true state
through every member of the ensemble (the planner's own ``predict``, so ``model_dtype`` applies)
and through the task's simulator (:class:`~pddm_torchrl.models.SimulatorDynamics`, the ground
truth): :func:`~pddm_torchrl.diagnostics.block_errors` gives the error of the members' mean and
their disagreement per observation block and horizon step. With MPPI, the effective sample size
``1 / sum_k w_k^2`` of each step's weights is read from the weights the planner computed for its
candidates (:func:`~pddm_torchrl.diagnostics.recorded_weights`).

Writes into ``<run_dir>/diagnostics/``, under
``<task>_<options>_T<length>_E<episodes>_seed<seed>`` (the task's options and the planner's
changes, as evaluate.py names its files):

- ``..._error.csv``: ``block, horizon_step, error, disagreement``, one row per block and step
  ``1..H``, each the mean over all control steps of all episodes;
- ``..._ess.csv``: ``episode, step, ess`` (and ``num_samples``), one row per control step
  (MPPI only);
- ``..._drops.csv``: ``episode, step, true_drop_step, members_predicting_drop,
  first_predicted_drop_step``, one row per control step: the horizon step (``1..H``, ``0``
  for none) at which the simulator's rollout of the executed plan drops the object, how many
  members' rollouts of it drop the object within ``H`` steps, and the first step at which one
  does (the task reward's termination; :func:`~pddm_torchrl.diagnostics.first_drop_step});
- ``....png``: error and disagreement against the horizon step (log scale, one line per
  block) and the ESS over each episode.

and prints the error of each block at horizon steps 1 and H, the ESS, and how many of the plans
that the simulator drops within H steps the ensemble saw dropping (a drop the ensemble did
not see is the model's error; one it saw is the planner's choice).
"""

from __future__ import annotations

import contextlib
import csv
import functools
import pathlib

import hydra
import matplotlib
import torch
from omegaconf import DictConfig, OmegaConf

from pddm_torchrl import config as configuration
from pddm_torchrl.checkpoint import find_checkpoint, load_weights
from pddm_torchrl.diagnostics import (
    block_errors,
    effective_sample_size,
    first_drop_step,
    open_loop,
    recorded_weights,
    simulator_step,
)
from pddm_torchrl.envs import make_env
from pddm_torchrl.loop import make_agent
from pddm_torchrl.models import EnsembleDynamics, SimulatorDynamics, with_physics_state
from pddm_torchrl.planners import FilteredMPPIPlanner
from pddm_torchrl.report import evaluation_name

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot(path: pathlib.Path, names, error, disagreement, ess, num_samples) -> None:
    """Error and disagreement ``[H, F]`` against the horizon step, the ESS of each episode
    (``ess``: one list a episode, empty when the planner is not MPPI)."""
    figure, (error_axis, spread_axis, ess_axis) = plt.subplots(1, 3, figsize=(16, 4.2))
    steps = range(1, error.shape[0] + 1)
    for axis, values, label in (
        (error_axis, error, "RMSE of the ensemble mean"),
        (spread_axis, disagreement, "ensemble disagreement (std)"),
    ):
        for field, name in enumerate(names):
            axis.plot(steps, values[:, field], marker="o", label=name)
        axis.set(xlabel="horizon step", ylabel=label, yscale="log")
        axis.grid(alpha=0.3)
    error_axis.legend(fontsize="small")
    if ess:
        for episode, values in enumerate(ess):
            ess_axis.plot(values, label=f"episode {episode}")
        ess_axis.axhline(num_samples, color="grey", linestyle="--", label="N")
        ess_axis.set(xlabel="control step", ylabel="MPPI effective sample size", yscale="log")
        ess_axis.legend(fontsize="small")
        ess_axis.grid(alpha=0.3)
    else:
        ess_axis.text(0.5, 0.5, "no ESS: the planner is not MPPI", ha="center")
        ess_axis.set_axis_off()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


@hydra.main(config_path="../conf", config_name="diagnose", version_base=None)
def main(cfg: DictConfig) -> None:
    run_dir = pathlib.Path(cfg.run_dir)
    checkpoint = find_checkpoint(run_dir)
    run = OmegaConf.load(checkpoint / "config.yaml")
    run.planner = OmegaConf.merge(run.planner, cfg.planner)
    task = run.task.name
    options = configuration.evaluation_options(run, cfg.task_options)
    reward, model, planner = make_agent(run, task, options)
    if not isinstance(model, EnsembleDynamics):
        raise ValueError(f"{run_dir} plans with the simulator: there is no learned model.")
    model.load_state_dict(load_weights(checkpoint / "model.pt"))
    simulator = SimulatorDynamics(task, options, nthread=0)
    truth = functools.partial(simulator_step, simulator)
    layout = reward.layout
    length = cfg.episode_length or run.task.rollout_length
    mppi = isinstance(planner, FilteredMPPIPlanner)

    errors, spreads, ess, drops = [], [], [], []
    torch.manual_seed(cfg.seed)
    env = with_physics_state(
        make_env(task, seed=cfg.seed, max_episode_steps=length, **options).append_transform(
            planner.make_tensordict_primer()
        )
    )
    recording = recorded_weights(planner) if mppi else contextlib.nullcontext()
    with torch.no_grad(), recording as weights:

        def diagnosed_planner(tensordict):
            tensordict = planner(tensordict)
            plan = tensordict.get(("next", planner.plan_key))
            start = tensordict.select(simulator.observation_key, simulator.state_key)
            target = open_loop(truth, start, plan).get(simulator.observation_key)
            predicted = open_loop(planner.predict, start.get(simulator.observation_key), plan)
            error, spread = block_errors(layout, predicted, target)
            errors.append(error)
            spreads.append(spread)
            _, true_drop = reward.compute(target, plan)  # [H]
            _, predicted_drop = reward.compute(predicted, plan.unsqueeze(-2))  # [H, E]
            member_steps = first_drop_step(predicted_drop)  # [E]
            dropping = member_steps[member_steps > 0]
            drops[-1].append(
                (
                    int(first_drop_step(true_drop)),
                    len(dropping),
                    int(dropping.min()) if len(dropping) else 0,
                )
            )
            if mppi:
                ess[-1].append(float(effective_sample_size(weights.pop())))
            return tensordict

        for _ in range(cfg.episodes):
            drops.append([])
            if mppi:
                ess.append([])
            env.rollout(length, diagnosed_planner, break_when_any_done=True, trust_policy=True)
    env.close()
    error = torch.stack(errors).mean(0)  # [H, F]
    disagreement = torch.stack(spreads).mean(0)

    name = evaluation_name(task, options, cfg.planner, length, cfg.episodes, cfg.seed)
    out_dir = run_dir / "diagnostics"
    out_dir.mkdir(exist_ok=True)
    with open(out_dir / f"{name}_error.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["block", "horizon_step", "error", "disagreement"])
        for field, block in enumerate(layout.names):
            for step in range(error.shape[0]):
                writer.writerow(
                    [block, step + 1, float(error[step, field]), float(disagreement[step, field])]
                )
    if mppi:
        with open(out_dir / f"{name}_ess.csv", "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(["episode", "step", "ess", "num_samples"])
            for episode, values in enumerate(ess):
                writer.writerows(
                    [episode, step, value, planner.num_samples] for step, value in enumerate(values)
                )
    with open(out_dir / f"{name}_drops.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(
            [
                "episode",
                "step",
                "true_drop_step",
                "members_predicting_drop",
                "first_predicted_drop_step",
            ]
        )
        for episode, values in enumerate(drops):
            writer.writerows([episode, step, *value] for step, value in enumerate(values))
    plot(out_dir / f"{name}.png", layout.names, error, disagreement, ess, planner.num_samples)

    horizon = error.shape[0]
    print(f"{name}: {len(errors)} control steps, open-loop error of the ensemble mean")
    print(f"{'block':<24}{'error@1':>12}{f'error@{horizon}':>12}{f'spread@{horizon}':>12}")
    for field, block in enumerate(layout.names):
        print(
            f"{block:<24}{float(error[0, field]):>12.3g}{float(error[-1, field]):>12.3g}"
            f"{float(disagreement[-1, field]):>12.3g}"
        )
    if mppi:
        steps = [value for values in ess for value in values]
        mean, least = sum(steps) / len(steps), min(steps)
        print(f"MPPI ESS: mean {mean:.1f}, min {least:.1f} of N={planner.num_samples}")
    plans = [row for rows in drops for row in rows]  # (true step, members dropping, first)
    seen_by = [members for true_step, members, _ in plans if true_step]  # the simulator's drops
    false_alarms = sum(1 for true_step, members, _ in plans if members and not true_step)
    print(
        f"Drops within H of the executed plan: the simulator drops {len(seen_by)} of "
        f"{len(plans)}; the ensemble saw {sum(1 for members in seen_by if members)} of them "
        f"(any member), {sum(1 for members in seen_by if 2 * members > model.ensemble_size)} "
        "(a majority); "
        f"it predicted a drop the simulator did not make on {false_alarms} steps"
    )
    print(f"written to {out_dir}/{name}_*")


if __name__ == "__main__":
    main()
