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

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from pddm_torchrl import config as configuration
from pddm_torchrl.loop import (
    CollectionProgress,
    compute_dtype,
    evaluate_episodes,
    make_agent,
    make_augmentation,
    make_batched_env,
    make_buffer,
    make_collector,
    make_random_collector,
    seed_iteration,
    summarize_episodes,
)
from pddm_torchrl.memory import retain_freed_memory
from pddm_torchrl.models import fit, make_optimizer
from pddm_torchrl.training_run import TrainingRun, iteration_metrics, timed


@hydra.main(config_path="../conf", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    command_line = list(HydraConfig.get().overrides.task)
    hydra_dir = pathlib.Path(cfg.run_dir)  # made by Hydra before the config is read
    runs_root = pathlib.Path(cfg.runs_root).resolve()
    try:  # Everything is checked before anything is written: a bad config stops here.
        configuration.require_task(cfg)
        task_choice = HydraConfig.get().runtime.choices["task"]  # cube8: task.name is cube
        configuration.apply_profile(cfg, command_line)
        configuration.validate(cfg)
        run = TrainingRun.from_config(cfg, command_line, task_choice)
        cfg = run.config
        task, options, T = cfg.task.name, dict(cfg.task.options), cfg.task.rollout_length
        learned = OmegaConf.select(cfg, "model.fit", default=True)  # false: the simulator
        # Algorithm 1, line 1: randomly initialize the ensemble {f_theta_1..M} (seeded from
        # (seed, 0)), with the reward r and PDDM's MPC planner that plans on it.
        seed_iteration(cfg.seed, 0)
        reward, model, planner = make_agent(cfg, task, options)
        random_collector = functools.partial(
            make_random_collector, task, options, cfg.random_policy, num_envs=cfg.num_envs
        )
        K = cfg.random_rollouts_per_iteration if learned else 0
        extra_random = random_collector(K, T) if K else None
    finally:  # Hydra's run folder, if unused, and the folders it made for it under runs_root
        made = hydra_dir.resolve()
        for folder in (made, *made.parents):
            if folder == runs_root or not folder.is_relative_to(runs_root):
                break
            if not folder.is_dir() or any(folder.iterdir()):
                break
            folder.rmdir()
    if cfg.retain_freed_memory:
        retain_freed_memory()
    optimizer = None
    if learned:  # line 12, "train the models for E epochs each", with the config's settings
        optimizer = make_optimizer(model, cfg.model.lr)
        train_models = functools.partial(
            fit,
            model,
            epochs=cfg.model.epochs,
            batch_size=cfg.model.batch_size,
            warm_start=cfg.model.warm_start,
            optimizer=optimizer,
            validation_fraction=cfg.model.validation_fraction,
            augment=make_augmentation(cfg.model.augment, task),
            compute_dtype=compute_dtype("model.fit_dtype", cfg.model.fit_dtype),
            rollout_steps=cfg.model.rollout_steps,
            rollout_epochs=cfg.model.rollout_epochs,
        )
    # line 2: initialize an empty dataset D.
    dataset = make_buffer(capacity=cfg.buffer_size)

    run.open(model, dataset, optimizer)
    if run.resuming:
        run.restore()
    elif learned:  # (a perfect model, the simulator, needs no data)
        # Not in Algorithm 1: the original code starts D with random-walk rollouts (its
        # numbers of rollouts and steps, per task), which the first training (line 12) uses.
        seed_collector = random_collector(cfg.random_rollouts, cfg.random_rollout_length)
        seed_iteration(cfg.seed, 0, [seed_collector])
        seed_data = next(iter(seed_collector))
        seed_collector.shutdown()
        dataset.extend(seed_data.reshape(-1))
        run.record_seed_data(seed_data, reward)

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
    policy = CollectionProgress(planner)  # a progress bar of env steps; times the planner
    collector = make_collector(cfg.collector, env_fn, policy, frames_per_batch=R * T)
    batches = iter(collector)
    collectors = [collector] if extra_random is None else [collector, extra_random]
    random_batches = iter(extra_random) if extra_random is not None else None

    # line 3: for iter in range(I)
    for iteration in run.iterations():
        seed_iteration(cfg.seed, iteration, collectors)
        timings, losses, random_batch, evaluation = {}, None, None, None
        with timed(timings, "fit_seconds"):
            if learned:
                # line 12 of the previous iteration (before the first: on the seed data):
                # use D to train the models for E epochs each; the collector gets the weights.
                losses = train_models(dataset)
                collector.update_policy_weights_()
        with timed(timings, "collect_seconds"):
            # lines 4-8: R rollouts from a reset env of T steps each, every action
            # a <- PDDM_MPC(s_t, {f_theta}, H, N, r, gamma, beta) taken in the env;
            planner.failed_steps.zero_()  # env steps whose candidates all failed (this process)
            policy.start(total=R * T)
            batch = next(batches)
            timings["planner_ms_per_step"] = policy.close()
            if cfg.collector.name == "single":  # worker processes count in their own copies
                timings["planner_failed_steps"] = int(planner.failed_steps)
            # line 9: D <- (s_t, a_t, s_t+1).
            dataset.extend(batch.reshape(-1))
        if random_batches is not None:  # the original code's addition: K random rollouts
            random_batch = next(random_batches)
            dataset.extend(random_batch.reshape(-1))
        if cfg.eval_episodes or cfg.video:
            evaluation = summarize_episodes(
                evaluate_episodes(
                    planner,
                    task,
                    dict(cfg.task.eval_options),
                    episodes=max(cfg.eval_episodes, 1),
                    episode_length=T,
                    seed=cfg.seed + iteration,
                    reward=reward,
                    video_path=run.run_dir / "videos" / f"iteration_{iteration:03d}.mp4"
                    if cfg.video
                    else None,
                )
            )
        metrics = iteration_metrics(
            batch,
            reward,
            random_batch=random_batch,
            losses=losses,
            evaluation=evaluation,
            **timings,
        )
        run.record(metrics)
    for each in collectors:
        each.shutdown()

    files = {}
    if cfg.final_video:
        files["final policy"] = run.run_dir / "final_policy.mp4"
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
    run.report(files)


if __name__ == "__main__":
    main()
