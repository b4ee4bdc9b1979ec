"""The bookkeeping of a training run: its directory, resume, checkpoints, logging and metrics.

``recipes/train.py`` keeps the steps of Algorithm 1; :class:`TrainingRun` keeps the rest: which
run directory a config trains in (a new one, or a checkpointed one to resume), the lock and the
logger, one verified checkpoint and ``metrics.csv`` after every iteration, the progress lines
and the closing report.
"""

from __future__ import annotations

import contextlib
import pathlib
import sys
import time
from collections.abc import Iterator

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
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
from pddm_torchrl.loop import episode_metrics, write_metrics_csv
from pddm_torchrl.report import DEFAULT_PANELS, duration, plot_runs, run_summary
from pddm_torchrl.rewards import TaskReward


def say(line: str) -> None:
    """Print ``line`` above the progress bars, at once (a log file gets it when it happens).

    Examples:
        >>> say("[valve] iteration 1/15: success 0.00")
        [valve] iteration 1/15: success 0.00
    """
    tqdm.write(line)
    sys.stdout.flush()


@contextlib.contextmanager
def timed(into: dict, key: str) -> Iterator[None]:
    """Store the wall-clock seconds of the block in ``into[key]``.

    Examples:
        >>> timings = {}
        >>> with timed(timings, "fit_seconds"):
        ...     pass
        >>> timings["fit_seconds"] >= 0
        True
    """
    start = time.perf_counter()
    try:
        yield
    finally:
        into[key] = time.perf_counter() - start


def iteration_metrics(
    batch: TensorDictBase,
    reward: TaskReward,
    *,
    random_batch: TensorDictBase | None = None,
    losses: TensorDictBase | None = None,
    evaluation: dict[str, float] | None = None,
    **timings: float,
) -> dict[str, float]:
    """One iteration's row of ``metrics.csv`` (``docs/tasks.md`` lists the columns).

    Args:
        batch (TensorDictBase): the iteration's planner rollouts.
        reward (TaskReward): the task's reward (its success rule and measures).

    Keyword Args:
        random_batch (TensorDictBase, optional): the iteration's extra random rollouts.
        losses (TensorDictBase, optional): the result of the iteration's ``fit``.
        evaluation (dict, optional): the metrics of extra evaluation episodes, logged with an
            ``eval_`` prefix.
        **timings (float): more columns, e.g. ``planner_ms_per_step`` and ``fit_seconds``.
    """
    metrics = episode_metrics(batch, reward)
    if random_batch is not None:
        metrics["random_episode_length"] = episode_metrics(random_batch, reward)["episode_length"]
    metrics.update({f"eval_{key}": value for key, value in (evaluation or {}).items()})
    if losses is not None:
        metrics["train_loss"] = float(losses["train_loss"][-1].mean())
        metrics["validation_loss"] = float(losses["validation_loss"][-1].mean())
        metrics["fit_dropped_rows"] = losses["dropped_rows"]  # non-finite transitions
    metrics.update(timings)
    return metrics


def _add_newer_keys(saved: DictConfig, current: DictConfig) -> None:
    """Give ``saved`` (a run's config) every key of ``current`` it lacks, in place: the
    top-level settings and the keys of each group made of the same choice (same ``name``, e.g.
    ``model.rollout_steps`` for a run of ``model=ensemble`` saved before the key existed)."""
    for key in current.keys():
        if key not in saved:
            saved[key] = current[key]
        elif (
            isinstance(saved[key], DictConfig)
            and isinstance(current[key], DictConfig)
            and "name" in current[key]
            and saved[key].get("name") == current[key].name
        ):
            _add_newer_keys(saved[key], current[key])


class TrainingRun:
    """A training run's directory and state, from its first checkpoint to its report.

    The state (``state``) holds the last completed ``iteration``, every iteration's ``metrics``,
    the ``wall_clock`` seconds of training over every session of the run, the ``optimizer``'s
    state and the seed data's metrics; a checkpoint stores it with the model and the dataset.

    Args:
        run_dir (path): the run directory.
        config (DictConfig): the run's validated config.
        resuming (bool): whether ``run_dir`` holds a checkpoint to continue from.
        task (str, optional): the task as the command line chose it (``+task=cube8``), which
            the progress lines, the summary and its commands name. Defaults to
            ``config.task.name``.

    Examples:
        >>> import tempfile
        >>> from omegaconf import OmegaConf
        >>> config = OmegaConf.create({"iterations": 3, "task": {"name": "valve"}, "seed": 0,
        ...                            "logger": {"backend": "csv"}})
        >>> run = TrainingRun(tempfile.mkdtemp(), config, resuming=False)
        >>> list(run.iterations())  # nothing checkpointed yet: every iteration is left
        [1, 2, 3]
    """

    def __init__(
        self,
        run_dir: str | pathlib.Path,
        config: DictConfig,
        *,
        resuming: bool,
        task: str | None = None,
    ):
        self.run_dir = pathlib.Path(run_dir)
        self.config = config
        self.resuming = resuming
        self.task = task or config.task.name
        self.state = {"iteration": 0, "metrics": [], "wall_clock": 0.0, "optimizer": None}
        self._lock = self._logger = self._bar = None
        self._model = self._dataset = self._optimizer = None
        self._iteration_start = 0.0
        self._started = time.perf_counter()

    @classmethod
    def from_config(cls, cfg: DictConfig, command_line: list[str], task: str) -> TrainingRun:
        """The run that ``cfg`` asks for: a new one in ``cfg.run_dir``, or a checkpointed one.

        ``resume=true`` picks the newest run under ``runs_root/<task>``, ``task`` being the
        command line's ``+task=`` choice (``cube8``, not its ``task.name`` ``cube``); a path
        picks that run. Either must have trained the same ``task.name`` and ``task.options``.
        A resumed run keeps its saved config (the other settings of the command line are
        ignored), except ``iterations`` where ``command_line`` sets it (a run can be extended)
        and the process setting ``retain_freed_memory``; settings newer than the run take their
        current values (:func:`_add_newer_keys`). Nothing is written.
        """
        if cfg.resume is False:
            return cls(cfg.run_dir, cfg, resuming=False, task=task)
        run_dir = (
            latest_run(cfg.runs_root, task) if cfg.resume is True else pathlib.Path(cfg.resume)
        )
        saved = OmegaConf.load(find_checkpoint(run_dir) / "config.yaml")
        trained, asked = (
            (config.task.name, OmegaConf.to_container(config.task.options, resolve=True))
            for config in (saved, cfg)
        )
        if trained != asked:
            raise ValueError(
                f"resume={cfg.resume}: the run in {run_dir} trained task {trained[0]!r} with "
                f"options {trained[1]}, not +task={task} ({asked[0]!r} with options {asked[1]})."
            )
        if "iterations" in configuration.overridden_keys(command_line):
            saved.iterations = cfg.iterations
        saved.retain_freed_memory = cfg.retain_freed_memory
        _add_newer_keys(saved, cfg)
        configuration.validate(saved)
        return cls(run_dir, saved, resuming=True, task=task)

    def open(
        self,
        model: torch.nn.Module,
        dataset: ReplayBuffer,
        optimizer: torch.optim.Optimizer | None = None,
    ) -> None:
        """Create the directory, take its lock (held until the process ends), start the
        logger and save the resolved ``config.yaml``; every checkpoint of the run saves
        ``model``, ``dataset`` and ``optimizer``'s state (none without an optimizer)."""
        self._model, self._dataset, self._optimizer = model, dataset, optimizer
        cfg = self.config
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock = lock_run(self.run_dir)
        extra = {}
        if cfg.logger.backend == "wandb":
            extra["wandb_kwargs"] = {"mode": cfg.logger.mode, "project": cfg.logger.project}
        self._logger = get_logger(
            cfg.logger.backend,
            logger_name=str(self.run_dir),
            experiment_name=f"{cfg.task.name}_seed{cfg.seed}",
            **extra,
        )
        OmegaConf.save(cfg, self.run_dir / "config.yaml", resolve=True)

    def restore(self) -> None:
        """Load the last checkpoint into the model, dataset and optimizer of :meth:`open`."""
        self.state = load_checkpoint(self.run_dir, model=self._model, buffer=self._dataset)
        if self._optimizer is not None:
            self._optimizer.load_state_dict(self.state["optimizer"])
        say(
            f"[{self.task}] resuming {self.run_dir} after iteration "
            f"{self.state['iteration']} of {self.config.iterations}"
        )

    def checkpoint(self) -> None:
        """Write a checkpoint of the run as it stands (``pddm_torchrl/checkpoint.py``)."""
        optimizer = self._optimizer
        self.state["optimizer"] = None if optimizer is None else optimizer.state_dict()
        save_checkpoint(
            self.run_dir,
            model=self._model,
            buffer=self._dataset,
            state=self.state,
            config=self.config,
        )

    def iterations(self) -> Iterator[int]:
        """The iterations left, under a progress bar; each is timed until :meth:`record`."""
        # disable=None: drawn only where stderr is a terminal (a log file gets the lines).
        self._bar = tqdm(
            total=self.config.iterations,
            initial=self.state["iteration"],
            desc=self.task,
            unit="it",
            disable=None,
        )
        try:
            for iteration in range(self.state["iteration"] + 1, self.config.iterations + 1):
                self._iteration_start = time.perf_counter()
                yield iteration
        finally:
            self._bar.close()

    def record(self, metrics: dict[str, float]) -> None:
        """End the current iteration: log ``metrics`` (with the iteration, the size of D and
        the wall clock), checkpoint, rewrite ``metrics.csv`` and print the iteration's line."""
        iteration = self.state["iteration"] + 1
        seconds = time.perf_counter() - self._iteration_start
        self.state["wall_clock"] += seconds
        metrics = {"iteration": iteration, "env_steps": len(self._dataset), **metrics}
        metrics["wall_clock"] = self.state["wall_clock"]
        for key, value in metrics.items():
            self._logger.log_scalar(key, value, step=metrics["env_steps"])
        self.state["metrics"].append(metrics)
        self.state["iteration"] = iteration
        self.checkpoint()
        # After the checkpoint: metrics.csv never lists an iteration a resume would redo.
        write_metrics_csv(self.run_dir / "metrics.csv", self.state["metrics"])
        self._bar.update()
        self._bar.set_postfix(success=f"{metrics['success_rate']:.2f}")
        left = (self.config.iterations - iteration) * seconds  # at this pace
        say(
            f"[{self.task}] iteration {iteration}/{self.config.iterations}: "
            f"success {metrics['success_rate']:.2f}, reward {metrics['episode_reward']:.1f}, "
            f"drops {metrics['drop_rate']:.2f}, {metrics['env_steps']} env steps, "
            f"{duration(self.state['wall_clock'])}" + (f", ~{duration(left)} left" if left else "")
        )

    def report(self, files: dict[str, pathlib.Path] | None = None) -> None:
        """Draw ``learning_curve.png`` (as ``recipes/plot.py`` does: episode reward, success
        rate, and success by goal for a task with named goals) and print the summary: success,
        env steps, wall clock, the ``files`` written and the next commands.

        Args:
            files (dict, optional): more files the run wrote, label to path.
        """
        files = dict(files or {})
        if self.state["metrics"]:
            title = f"{self.task}, seed {self.config.seed}"
            by_goal = any(key.startswith("success_rate/") for key in self.state["metrics"][-1])
            panels = (*DEFAULT_PANELS, "success_rate_by_goal") if by_goal else DEFAULT_PANELS
            curve = plot_runs([self.run_dir], self.run_dir / "learning_curve.png", title, panels)
            files = {"learning curve": curve, **files}
        elapsed = time.perf_counter() - self._started
        summary = run_summary(
            self.run_dir,
            self.state["metrics"],
            task=self.task,
            wall_clock=self.state["wall_clock"],
            elapsed=elapsed,
            files=files,
        )
        say(summary)

    def record_seed_data(self, seed_data: TensorDictBase, reward: TaskReward) -> None:
        """Keep the seed data's metrics (the dataset holds the seed data), checkpoint the run
        before its first iteration and print the seed data's line."""
        self.state["seed_data"] = episode_metrics(seed_data, reward)
        self.checkpoint()
        say(
            f"[{self.task}] seed data: {len(self._dataset)} random-walk steps, mean "
            f"episode length {self.state['seed_data']['episode_length']:.1f} of "
            f"{self.config.random_rollout_length}"
        )
