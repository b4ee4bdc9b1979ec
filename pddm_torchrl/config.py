"""Checks and profile handling for the Hydra configs in ``conf/``.

Precedence of a value, lowest first: the group defaults (``planner/``, ``model/``, ...), the
task's Table 1 values (``task/<name>.yaml``), the profile (``profile/<name>.yaml``, a mapping
of dotted keys), and the command line. Hydra appends ``+task=...`` after the other defaults, so
the profile cannot be a plain config group over the task; :func:`apply_profile` applies it
after composition instead, skipping every key the command line set.
"""

from __future__ import annotations

import inspect
import pathlib

from omegaconf import DictConfig, OmegaConf, open_dict

from pddm_torchrl.loop import PLANNERS

CONF_DIR = pathlib.Path(__file__).resolve().parents[1] / "conf"
#: Values of ``logger.backend`` (torchrl's ``get_logger``, as train.py calls it).
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard")


def known_tasks(conf_dir: pathlib.Path = CONF_DIR) -> list[str]:
    """The task configs available to ``+task=<name>``."""
    return sorted(path.stem for path in (conf_dir / "task").glob("*.yaml"))


def require_task(cfg: DictConfig, conf_dir: pathlib.Path = CONF_DIR) -> None:
    """Raise a clear error listing the tasks when no ``+task=<name>`` was given."""
    if "task" not in cfg:
        raise ValueError(
            f"No task selected: add +task=<name> with <name> one of {known_tasks(conf_dir)}."
        )


def overridden_keys(command_line: list[str]) -> set[str]:
    """The dotted keys set on the command line (``a.b=1``, ``+a.b=1``, ``++a.b=1``)."""
    return {item.split("=", 1)[0].lstrip("+~") for item in command_line if "=" in item}


def apply_profile(cfg: DictConfig, command_line: list[str]) -> None:
    """Apply ``cfg.profile.overrides`` in place, except for keys set on the command line."""
    skip = overridden_keys(command_line)
    with open_dict(cfg):
        for key, value in cfg.profile.overrides.items():
            if key not in skip:
                OmegaConf.update(cfg, key, value, merge=False)


def _positive(cfg: DictConfig, key: str, *, allow_zero: bool = False) -> None:
    value = OmegaConf.select(cfg, key)
    minimum = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        kind = "a non-negative" if allow_zero else "a positive"
        raise ValueError(f"{key} must be {kind} integer, got {value!r}.")


def planner_keys(planner: type) -> set[str]:
    """The config keys a planner class accepts: ``name`` and its keyword-only arguments.

    The keyword-only arguments of the base classes count too, as far as each ``__init__``
    passes ``**kwargs`` on.
    """
    keys = {"name"}
    for cls in planner.__mro__:
        parameters = inspect.signature(cls.__init__).parameters.values()
        keys |= {p.name for p in parameters if p.kind is inspect.Parameter.KEYWORD_ONLY}
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
            break
    return keys


def validate(cfg: DictConfig) -> None:
    """Fail fast, naming the key, on values the run cannot use."""
    for key in ("random_rollouts", "random_rollout_length", "num_envs", "buffer_size"):
        _positive(cfg, key)
    _positive(cfg, "seed", allow_zero=True)
    for key in ("task.rollouts_per_iteration", "task.rollout_length", "planner.horizon"):
        _positive(cfg, key)
    _positive(cfg, "planner.num_samples")
    if OmegaConf.select(cfg, "model.fit", default=True):  # the simulator fits nothing
        _positive(cfg, "model.epochs")
        _positive(cfg, "model.batch_size")
        if cfg.buffer_size < cfg.model.batch_size:
            raise ValueError(
                f"buffer_size ({cfg.buffer_size}) must be at least model.batch_size "
                f"({cfg.model.batch_size}): the model is fitted on batches of the buffer."
            )
    if cfg.logger.backend not in LOGGER_BACKENDS:
        raise ValueError(
            f"logger.backend must be one of {list(LOGGER_BACKENDS)}, got {cfg.logger.backend!r}."
        )
    if cfg.planner.name in PLANNERS:  # an unknown name: make_agent lists the planners
        accepted = planner_keys(PLANNERS[cfg.planner.name])
        unknown = sorted(set(cfg.planner) - accepted)
        if unknown:
            raise ValueError(
                f"unknown planner key(s) {unknown} for planner {cfg.planner.name!r}; "
                f"accepted keys: {sorted(accepted)}."
            )
    for key in ("iterations", "eval_episodes", "random_rollouts_per_iteration"):
        _positive(cfg, key, allow_zero=True)
    if not isinstance(cfg.retain_freed_memory, bool):
        raise ValueError(
            f"retain_freed_memory must be true or false, got {cfg.retain_freed_memory!r}."
        )
    if cfg.task.rollouts_per_iteration % cfg.num_envs:
        raise ValueError(
            f"task.rollouts_per_iteration ({cfg.task.rollouts_per_iteration}) must be a multiple "
            f"of num_envs ({cfg.num_envs}): each env runs whole rollouts."
        )
    if cfg.collector.name == "multi_sync" and cfg.num_envs % cfg.collector.num_workers:
        raise ValueError(
            f"num_envs ({cfg.num_envs}) must be a multiple of collector.num_workers "
            f"({cfg.collector.num_workers})."
        )


def validate_evaluation(cfg: DictConfig) -> None:
    """Fail fast, naming the key, on ``conf/evaluate.yaml`` values evaluate.py cannot use."""
    _positive(cfg, "episodes")
    if cfg.episode_length is not None:
        _positive(cfg, "episode_length")
