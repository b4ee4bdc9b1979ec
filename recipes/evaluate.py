"""Evaluate a trained PDDM run: reload its checkpoint, plan N episodes of any length.

    python recipes/evaluate.py run_dir=runs/baoding/<run> episodes=5 episode_length=1000
    python recipes/evaluate.py run_dir=runs/baoding/<run> +task_options.direction=cw  # repurposing
    python recipes/evaluate.py run_dir=runs/valve/<run> +planner.model_dtype=bfloat16  # in bf16
    python recipes/evaluate.py run_dir=runs/cube/<run> +task_options.goals=right_90  # one goal
    python recipes/evaluate.py model=simulator +task=valve episodes=10  # the ground truth

``model=simulator`` needs no training run: the planner of the training config
(``conf/config.yaml`` with the same ``+task`` and ``model=simulator``) plans with the task's MuJoCo
simulator (:class:`~pddm_torchrl.models.SimulatorDynamics`), the upper bound of the task;
``run_dir`` then defaults to ``runs/simulator/<task>``.

The model trained on the run's task is reused as is; ``task_options`` change the task at run
time (baoding ``direction=cw`` turns the targets clockwise), so the same model is repurposed
without training; ``planner`` entries replace the run's planner settings (precision, samples,
noise). Prints the success rate and writes the metrics to
``<run_dir>/evaluation/<task>_<options>_T<length>_E<episodes>_seed<seed>.json`` (the averages,
then under ``"per_episode"`` each episode's return, length, success, drop, measures, goal and, after
a drop, where it happened (``"drop"``: its step; baoding: which ball fell and the balls' centres),
in order: an evaluation seed fixes the resets, so two settings compare episode by episode) and,
with ``video=true``, an mp4 of the first episode beside it.
"""

from __future__ import annotations

import json
import pathlib

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from pddm_torchrl import config as configuration
from pddm_torchrl.checkpoint import find_checkpoint, load_weights
from pddm_torchrl.loop import evaluate_episodes, make_agent, summarize_episodes
from pddm_torchrl.memory import retain_freed_memory
from pddm_torchrl.report import evaluation_name


@hydra.main(config_path="../conf", config_name="evaluate", version_base=None)
def main(cfg: DictConfig) -> None:
    configuration.validate_evaluation(cfg)
    if cfg.retain_freed_memory:
        retain_freed_memory()
    run_dir = pathlib.Path(cfg.run_dir)
    simulator = "model" in cfg
    if simulator:
        if "task" not in cfg:
            raise ValueError("model=simulator needs +task=<name> (see conf/task/).")
        task_choice = HydraConfig.get().runtime.choices["task"]
        run = hydra.compose("config", overrides=[f"+task={task_choice}", "model=simulator"])
        run.task, run.model = cfg.task, cfg.model
    else:
        checkpoint = find_checkpoint(run_dir)
        run = OmegaConf.load(checkpoint / "config.yaml")
    run.planner = OmegaConf.merge(run.planner, cfg.planner)
    task = run.task.name
    options = configuration.evaluation_options(run, cfg.task_options)
    reward, model, planner = make_agent(run, task, options)
    if not simulator:
        model.load_state_dict(load_weights(checkpoint / "model.pt"))
    length = cfg.episode_length or run.task.rollout_length
    name = evaluation_name(task, options, cfg.planner, length, cfg.episodes, cfg.seed)
    out_dir = run_dir / "evaluation"
    torch.manual_seed(cfg.seed)
    outcomes = evaluate_episodes(
        planner,
        task,
        options,
        episodes=cfg.episodes,
        episode_length=length,
        seed=cfg.seed,
        reward=reward,
        video_path=out_dir / f"{name}.mp4" if cfg.video else None,
    )
    metrics = {**summarize_episodes(outcomes), "per_episode": outcomes}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(metrics, indent=2))
    print(
        f"{name}: {metrics['episodes']} episodes, success rate {metrics['success_rate']:.2f}, "
        f"drop rate {metrics['drop_rate']:.2f}, mean return {metrics['episode_reward']:.1f}"
    )


if __name__ == "__main__":
    main()
