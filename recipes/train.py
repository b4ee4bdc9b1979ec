"""PDDM training: Algorithm 1 of the paper, composed from TorchRL parts.

    python recipes/train.py +task=valve                       # the paper's valve settings
    python recipes/train.py +task=baoding profile=quick       # a few minutes on 2 cores
    python recipes/train.py -m +task=valve profile=quick planner.gamma=1,10   # Hydra sweep
    python recipes/train.py +task=valve resume=true           # continue the newest valve run

Every run directory holds the resolved config, ``metrics.csv`` (rewritten after each
checkpoint), a verified atomic checkpoint (``pddm_torchrl/checkpoint.py``) written after every
iteration, and ``.lock``, held by the process training the run. When the run ends it also holds
``learning_curve.png`` (``pddm_torchrl/report.py``, as ``recipes/plot.py`` draws it) and, with
``final_video=true``, ``final_policy.mp4``, one episode of the final planner; the last lines
printed sum the run up and give the commands to evaluate, resume and plot it.

Every random draw of iteration ``i`` is seeded from ``(seed, i)`` (``loop.seed_iteration``), so
a resumed run repeats the metrics of an uninterrupted one. Progress: one line per iteration
(success, time left); where stderr is a terminal, bars of the iterations, the fit's epochs and
the collection's env steps as well.
"""

from __future__ import annotations

import functools
import pathlib
import sys
import time

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from pddm_torchrl import config as configuration
from pddm_torchrl.checkpoint import (
    find_checkpoint,
    latest_run,
    load_checkpoint,
    lock_run,
    save_checkpoint,
)
from pddm_torchrl.loop import (
    CollectionProgress,
    compute_dtype,
    episode_metrics,
    evaluate_episodes,
    make_agent,
    make_augmentation,
    make_batched_env,
    make_buffer,
    make_collector,
    make_random_collector,
    seed_iteration,
    write_metrics_csv,
)
from pddm_torchrl.memory import retain_freed_memory
from pddm_torchrl.models import fit, make_optimizer
from pddm_torchrl.report import duration, plot_runs, run_summary


def say(line: str) -> None:
    """Print ``line`` above the progress bars, at once (a log file gets it when it happens)."""
    tqdm.write(line)
    sys.stdout.flush()


def resolve_run(cfg: DictConfig, command_line: list[str]) -> tuple[pathlib.Path, DictConfig, bool]:
    """The run directory, its config and whether it resumes a checkpointed run.

    ``resume=true`` picks the newest run of the task under ``runs_root``; a path picks that
    run. A resumed run keeps its saved config (the other settings of the command line are
    ignored), except ``iterations`` where ``command_line`` sets it (a run can be extended) and
    the process setting ``retain_freed_memory``; top-level settings newer than the run take
    their current values.
    """
    if cfg.resume is False:
        return pathlib.Path(cfg.run_dir), cfg, False
    run_dir = (
        latest_run(cfg.runs_root, cfg.task.name) if cfg.resume is True else pathlib.Path(cfg.resume)
    )
    saved = OmegaConf.load(find_checkpoint(run_dir) / "config.yaml")
    if saved.task.name != cfg.task.name:
        raise ValueError(
            f"resume={cfg.resume}: the run in {run_dir} trained task {saved.task.name!r}, "
            f"not {cfg.task.name!r}."
        )
    if "iterations" in configuration.overridden_keys(command_line):
        saved.iterations = cfg.iterations
    saved.retain_freed_memory = cfg.retain_freed_memory
    for key in cfg.keys() - saved.keys():
        saved[key] = cfg[key]
    return run_dir, saved, True


@hydra.main(config_path="../conf", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    started = time.perf_counter()
    configuration.require_task(cfg)
    command_line = list(HydraConfig.get().overrides.task)
    task_choice = HydraConfig.get().runtime.choices["task"]  # cube8: task.name is cube
    configuration.apply_profile(cfg, command_line)
    hydra_dir = pathlib.Path(cfg.run_dir)  # made by Hydra before the config is read
    try:
        configuration.validate(cfg)
        run_dir, cfg, resuming = resolve_run(cfg, command_line)
        if resuming:
            configuration.validate(cfg)
        seed_iteration(cfg.seed, 0)  # the initial weights
        task, options, T = cfg.task.name, dict(cfg.task.options), cfg.task.rollout_length
        learned = OmegaConf.select(cfg, "model.fit", default=True)  # false: the simulator
        # Built before anything is written: bad task options or planner settings stop here.
        reward, model, planner = make_agent(cfg, task, options)
        random_collector = functools.partial(
            make_random_collector, task, options, cfg.random_policy, num_envs=cfg.num_envs
        )
        K = cfg.random_rollouts_per_iteration if learned else 0
        extra_random = random_collector(K, T) if K else None
    finally:
        if hydra_dir.is_dir() and not any(hydra_dir.iterdir()):
            hydra_dir.rmdir()
    if cfg.retain_freed_memory:
        retain_freed_memory()

    R = cfg.task.rollouts_per_iteration
    env_fn = functools.partial(
        make_batched_env,
        task,
        options,
        cfg.num_envs // cfg.collector.get("num_workers", 1),
        T,
        cfg.collector.env_batch,
        planner.make_tensordict_primer,  # the warm start (and the simulator's state) per env
    )
    if learned:
        optimizer = make_optimizer(model, cfg.model.lr)
        augment = make_augmentation(cfg.model.augment)
        fit_dtype = compute_dtype("model.fit_dtype", cfg.model.fit_dtype)
    dataset = make_buffer(capacity=cfg.buffer_size)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = lock_run(run_dir)  # noqa: F841 - held until the process ends
    logger = get_logger(
        cfg.logger.backend,
        logger_name=str(run_dir),
        experiment_name=f"{task}_seed{cfg.seed}",
        **(
            {"wandb_kwargs": {"mode": cfg.logger.mode, "project": cfg.logger.project}}
            if cfg.logger.backend == "wandb"
            else {}
        ),
    )
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)

    # Algorithm 1, line 1: the dataset D starts with rollouts of a random policy (the original
    # code's random walk of the joint targets, and its numbers of rollouts and steps).
    if resuming:
        state = load_checkpoint(run_dir, model=model, buffer=dataset)
        if learned:
            optimizer.load_state_dict(state["optimizer"])
        say(f"[{task}] resuming {run_dir} after iteration {state['iteration']} of {cfg.iterations}")
    elif not learned:  # a perfect model needs no data
        state = {"iteration": 0, "metrics": [], "wall_clock": 0.0, "optimizer": None}
    else:
        seed_collector = random_collector(cfg.random_rollouts, cfg.random_rollout_length)
        seed_iteration(cfg.seed, 0, [seed_collector])
        seed_data = next(iter(seed_collector))
        seed_collector.shutdown()
        dataset.extend(seed_data.reshape(-1))
        state = {"iteration": 0, "metrics": [], "wall_clock": 0.0}
        state["seed_data"] = episode_metrics(seed_data, reward)
        state["optimizer"] = optimizer.state_dict()
        save_checkpoint(run_dir, model=model, buffer=dataset, state=state, config=cfg)
        say(
            f"[{task}] seed data: {len(dataset)} random-walk steps, mean episode length "
            f"{state['seed_data']['episode_length']:.1f} of {cfg.random_rollout_length}"
        )

    policy = CollectionProgress(planner)  # a progress bar of env steps (in this process)
    collector = make_collector(cfg.collector, env_fn, policy, frames_per_batch=R * T)
    batches = iter(collector)
    collectors = [collector]
    if extra_random is not None:
        collectors.append(extra_random)
        random_batches = iter(extra_random)
    # disable=None: drawn only where stderr is a terminal (a log file gets the lines of say).
    bar = tqdm(total=cfg.iterations, initial=state["iteration"], desc=task, unit="it", disable=None)
    for iteration in range(state["iteration"] + 1, cfg.iterations + 1):
        start = time.perf_counter()
        seed_iteration(cfg.seed, iteration, collectors)
        # line 3: train the ensemble f_theta on D (normalizers refreshed from D).
        if learned:
            losses = fit(
                model,
                dataset,
                cfg.model.epochs,
                cfg.model.batch_size,
                cfg.model.lr,
                warm_start=cfg.model.warm_start,
                optimizer=optimizer,
                validation_fraction=cfg.model.validation_fraction,
                augment=augment,
                compute_dtype=fit_dtype,
            )
            collector.update_policy_weights_()
        fitted = time.perf_counter()
        # lines 4-9: R rollouts of T steps, planning with MPC on the model at every step;
        # line 10: append them to D.
        planner.failed_steps.zero_()  # env steps whose candidates all failed (this process)
        policy.start(total=R * T)
        batch = next(batches)
        planner_ms = policy.close()
        failed_steps = int(planner.failed_steps)
        dataset.extend(batch.reshape(-1))
        collected = time.perf_counter()
        # The original code's addition: K more random rollouts every iteration.
        if extra_random is not None:
            random_batch = next(random_batches)
            dataset.extend(random_batch.reshape(-1))

        metrics = {"iteration": iteration, "env_steps": len(dataset)}
        metrics.update(episode_metrics(batch, reward))
        if extra_random is not None:
            metrics["random_episode_length"] = episode_metrics(random_batch, reward)[
                "episode_length"
            ]
        if cfg.eval_episodes or cfg.video:
            evaluation = evaluate_episodes(
                planner,
                task,
                dict(cfg.task.eval_options),
                episodes=max(cfg.eval_episodes, 1),
                episode_length=T,
                seed=cfg.seed + iteration,
                reward=reward,
                video_path=run_dir / "videos" / f"iteration_{iteration:03d}.mp4"
                if cfg.video
                else None,
            )
            metrics.update({f"eval_{key}": value for key, value in evaluation.items()})
        if learned:
            metrics["train_loss"] = float(losses["train_loss"][-1].mean())
            metrics["validation_loss"] = float(losses["validation_loss"][-1].mean())
            metrics["fit_dropped_rows"] = losses["dropped_rows"]  # non-finite transitions
        metrics["planner_ms_per_step"] = planner_ms
        if cfg.collector.name == "single":  # worker processes count in their own copies
            metrics["planner_failed_steps"] = failed_steps
        metrics["fit_seconds"] = fitted - start
        metrics["collect_seconds"] = collected - fitted
        state["wall_clock"] += time.perf_counter() - start
        metrics["wall_clock"] = state["wall_clock"]
        for key, value in metrics.items():
            logger.log_scalar(key, value, step=metrics["env_steps"])
        state["metrics"].append(metrics)
        state.update(iteration=iteration, optimizer=optimizer.state_dict() if learned else None)
        save_checkpoint(run_dir, model=model, buffer=dataset, state=state, config=cfg)
        # After the checkpoint: metrics.csv never lists an iteration a resume would redo.
        write_metrics_csv(run_dir / "metrics.csv", state["metrics"])
        bar.update()
        bar.set_postfix(success=f"{metrics['success_rate']:.2f}")
        left = (cfg.iterations - iteration) * (time.perf_counter() - start)  # at this pace
        say(
            f"[{task}] iteration {iteration}/{cfg.iterations}: "
            f"success {metrics['success_rate']:.2f}, reward {metrics['episode_reward']:.1f}, "
            f"drops {metrics['drop_rate']:.2f}, {metrics['env_steps']} env steps, "
            f"{duration(state['wall_clock'])}" + (f", ~{duration(left)} left" if left else "")
        )
    bar.close()
    collector.shutdown()
    if extra_random is not None:
        extra_random.shutdown()

    files = {}
    if state["metrics"]:
        title = f"{task_choice}, seed {cfg.seed}"
        files["learning curve"] = plot_runs([run_dir], run_dir / "learning_curve.png", title)
    if cfg.final_video:
        files["final policy"] = run_dir / "final_policy.mp4"
        evaluate_episodes(
            planner,
            task,
            dict(cfg.task.eval_options),
            episodes=1,
            episode_length=T,
            seed=cfg.seed + cfg.iterations + 1,
            reward=reward,
            video_path=files["final policy"],
        )
    elapsed = time.perf_counter() - started
    say(run_summary(run_dir, state["metrics"], task=task_choice, wall_clock=state["wall_clock"],
                    elapsed=elapsed, files=files))  # fmt: skip


if __name__ == "__main__":
    main()
