"""Checks and profile handling for the Hydra configs in ``conf/``.

Precedence of a value, lowest first: the group defaults (``planner/``, ``model/``, ...), the
task's Table 1 values (``task/<name>.yaml``), the profile (``profile/<name>.yaml``, a mapping
of dotted keys), and the command line. Hydra appends ``+task=...`` after the other defaults, so
the profile cannot be a plain config group over the task; :func:`apply_profile` applies it
after composition instead, skipping every key the command line set.
"""

from __future__ import annotations

import inspect
import math
import pathlib
import re
from collections.abc import Mapping, Sequence

from omegaconf import DictConfig, OmegaConf, open_dict
from torchrl.data import Bounded

from pddm_torchrl.loop import ENV_BATCHES, PLANNERS, compute_dtype, make_augmentation, make_frame
from pddm_torchrl.policies import RandomWalkPolicy
from pddm_torchrl.validation import check_choice, check_in_interval, check_positive_int

CONF_DIR = pathlib.Path(__file__).resolve().parents[1] / "conf"
#: Values of ``logger.backend`` (torchrl's ``get_logger``, as train.py calls it).
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard")


def cpu_has_native_bf16(cpuinfo: str | pathlib.Path = "/proc/cpuinfo") -> bool:
    """Whether the CPU computes bf16 dot products natively: Intel's AMX tiles (``amx_bf16``)
    or the AVX-512 bf16 instructions (``avx512_bf16``: AMD Zen 4 and later, Intel Cooper Lake),
    flags of Linux's ``cpuinfo``.

    Where it does, bf16 products are faster than float32 (``docs/results.md``, "bf16 on
    AVX512-BF16": planning 2.0-2.6x and fitting 2.2x on a 2-core AMD EPYC; "Planners on the
    Sapphire Rapids machine": 2-4x with AMX); elsewhere oneDNN emulates bf16 and it is slower.
    ``False`` where ``cpuinfo`` cannot be read. The config resolver ``${bf16_if_native:}``
    gives ``bfloat16`` on such a CPU, else ``null`` (float32), for ``planner.model_dtype`` and
    ``model.fit_dtype`` (``conf/profile/demo.yaml``).

    Examples:
        >>> import pathlib, tempfile
        >>> info = pathlib.Path(tempfile.mkdtemp()) / "cpuinfo"
        >>> _ = info.write_text("flags : fpu avx512f amx_bf16 amx_tile")
        >>> cpu_has_native_bf16(info), cpu_has_native_bf16(info.with_name("missing"))
        (True, False)
        >>> _ = info.write_text("flags : fpu avx2 avx512f avx512_bf16")
        >>> cpu_has_native_bf16(info)
        True
        >>> _ = info.write_text("flags : fpu avx2 avx512f avx512_vnni")
        >>> cpu_has_native_bf16(info)
        False
    """
    try:
        text = pathlib.Path(cpuinfo).read_text()
    except OSError:
        return False
    return re.search(r"\b(amx_bf16|avx512_bf16)\b", text) is not None


OmegaConf.register_new_resolver(
    "bf16_if_native", lambda: "bfloat16" if cpu_has_native_bf16() else None, replace=True
)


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
    """Apply ``cfg.profile.overrides`` in place, except for keys set on the command line and
    keys the composed config does not have (``model.hidden_sizes`` with ``model=simulator``)."""
    skip = overridden_keys(command_line)
    absent = object()
    with open_dict(cfg):
        for key, value in cfg.profile.overrides.items():
            if key not in skip and OmegaConf.select(cfg, key, default=absent) is not absent:
                OmegaConf.update(cfg, key, value, merge=False)


def _integer(cfg: DictConfig, key: str, *, allow_zero: bool = False) -> int:
    return check_positive_int(key, OmegaConf.select(cfg, key), allow_zero=allow_zero)


def _boolean(cfg: DictConfig, key: str) -> None:
    value = OmegaConf.select(cfg, key)
    if not isinstance(value, bool):
        raise ValueError(f"{key} must be true or false, got {value!r}.")


def _path(cfg: DictConfig, key: str) -> None:
    value = OmegaConf.select(cfg, key)
    if not isinstance(value, str) or not value:
        raise ValueError(f"{key} must be a non-empty path, got {value!r}.")


def keyword_arguments(cls: type) -> set[str]:
    """The keyword-only arguments of ``cls.__init__``.

    The keyword-only arguments of the base classes count too, as far as each ``__init__``
    passes ``**kwargs`` on.

    Examples:
        >>> from pddm_torchrl.policies import RandomWalkPolicy
        >>> sorted(keyword_arguments(RandomWalkPolicy))
        ['action_key', 'generator', 'hold', 'is_init_key', 'speed_max', 'speed_min']
    """
    keys = set()
    for base in cls.__mro__:
        parameters = inspect.signature(base.__init__).parameters.values()
        keys |= {p.name for p in parameters if p.kind is inspect.Parameter.KEYWORD_ONLY}
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
            break
    return keys


def planner_keys(planner: type) -> set[str]:
    """The config keys a planner class accepts: ``name`` and its keyword-only arguments."""
    return {"name"} | keyword_arguments(planner)


def accepted_keys(
    group: str | None = None, option: str | None = None, conf_dir=CONF_DIR
) -> set[str]:
    """The config keys ``conf/`` defines, as a set.

    ``group=None``: the top-level keys (those of ``config.yaml`` and the group names);
    otherwise the keys of ``conf/<group>/<option>.yaml``, or of every option of the group
    when ``option`` is ``None``. The task group also accepts every ``task.<key>`` that another
    config reads (e.g. ``${oc.select:task.noise_std,0.9}``).

    Examples:
        >>> {"seed", "planner", "task"} <= accepted_keys()
        True
        >>> sorted(accepted_keys("collector", "multi_sync"))
        ['env_batch', 'name', 'num_workers']
    """
    if group is None:
        groups = {path.name for path in conf_dir.iterdir() if path.is_dir()}
        return set(OmegaConf.load(conf_dir / "config.yaml")) - {"defaults", "hydra"} | groups
    names = [option] if option is not None else accepted_choices(group, conf_dir)
    keys = set().union(*(OmegaConf.load(conf_dir / group / f"{name}.yaml") for name in names))
    if group == "task":
        for path in conf_dir.rglob("*.yaml"):
            keys |= set(re.findall(r"\btask\.(\w+)", path.read_text()))
    return keys


def _reject_unknown(what: str, keys, accepted: set[str], owner: str = "") -> None:
    unknown = sorted(set(keys) - accepted)
    if unknown:
        raise ValueError(
            f"unknown {what} key(s) {unknown}{owner}; accepted keys: {sorted(accepted)}."
        )


def validate(cfg: DictConfig) -> None:
    """Fail fast, naming the key, on values the run cannot use and on unknown keys.

    Every top-level key of ``conf/config.yaml`` is checked for its type and range, and so are
    the keys of the ``model``, ``collector`` and ``logger`` groups where given (their config
    files give them all). ``random_policy`` is checked by building the policy; the planner's
    values and the task options are checked by the planner and the env, which ``make_agent``
    builds before a run writes anything. A key that no config defines, added with ``+``
    (``+foo=1``, ``+planner.gama=5``), raises an error listing the accepted keys.

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> with initialize_config_dir(str(CONF_DIR), version_base=None):
        ...     cfg = compose("config", ["+task=valve", "+foo=1"])
        >>> validate(cfg)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown top-level key(s) ['foo']; accepted keys: [...].
    """
    _reject_unknown("top-level", cfg, accepted_keys())
    for key in ("random_rollouts", "random_rollout_length", "num_envs", "buffer_size"):
        _integer(cfg, key)
    if _integer(cfg, "seed", allow_zero=True) >= 2**32:  # numpy and MuJoCo take 32-bit seeds
        raise ValueError(f"seed must be below 2**32, got {cfg.seed}.")
    for key in ("iterations", "eval_episodes", "random_rollouts_per_iteration"):
        _integer(cfg, key, allow_zero=True)
    for key in ("video", "final_video", "retain_freed_memory"):
        _boolean(cfg, key)
    for key in ("runs_root", "run_dir"):
        if not OmegaConf.is_interpolation(cfg, key):  # run_dir: Hydra's, unset outside a run
            _path(cfg, key)
    if not isinstance(cfg.resume, bool) and not (isinstance(cfg.resume, str) and cfg.resume):
        raise ValueError(f"resume must be true, false or a run directory, got {cfg.resume!r}.")
    _validate_random_policy(cfg.random_policy)

    _reject_unknown("task", cfg.task, accepted_keys("task"))
    for key in ("task.rollouts_per_iteration", "task.rollout_length", "planner.horizon"):
        _integer(cfg, key)
    _integer(cfg, "planner.num_samples")
    if cfg.planner.name in PLANNERS:  # an unknown name: make_agent lists the planners
        accepted = planner_keys(PLANNERS[cfg.planner.name])
        _reject_unknown("planner", cfg.planner, accepted, f" for planner {cfg.planner.name!r}")
    _validate_model(cfg)
    _reject_unknown("profile", cfg.profile, accepted_keys("profile"))

    collector = cfg.collector.name
    check_choice("collector.name", collector, sorted(accepted_choices("collector")))
    accepted = accepted_keys("collector", collector)
    _reject_unknown("collector", cfg.collector, accepted, f" for collector {collector!r}")
    if "env_batch" in cfg.collector:
        check_choice("collector.env_batch", cfg.collector.env_batch, list(ENV_BATCHES))
    if "num_workers" in cfg.collector:
        _integer(cfg, "collector.num_workers")
    backend = cfg.logger.backend
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {list(LOGGER_BACKENDS)}, got {backend!r}.")
    accepted = accepted_keys("logger", backend)
    _reject_unknown("logger", cfg.logger, accepted, f" for logger backend {backend!r}")

    if cfg.task.rollouts_per_iteration % cfg.num_envs:
        raise ValueError(
            f"task.rollouts_per_iteration ({cfg.task.rollouts_per_iteration}) must be a multiple "
            f"of num_envs ({cfg.num_envs}): each env runs whole rollouts."
        )
    if "num_workers" in cfg.collector and cfg.num_envs % cfg.collector.num_workers:
        raise ValueError(
            f"num_envs ({cfg.num_envs}) must be a multiple of collector.num_workers "
            f"({cfg.collector.num_workers})."
        )


def accepted_choices(group: str, conf_dir=CONF_DIR) -> set[str]:
    """The options of a config group: the names of ``conf/<group>/*.yaml``."""
    return {path.stem for path in (conf_dir / group).glob("*.yaml")}


def _validate_random_policy(options: DictConfig) -> None:
    """Check ``random_policy`` by building the policy it configures on a one-dim action box."""
    _reject_unknown("random_policy", options, keyword_arguments(RandomWalkPolicy))
    try:
        RandomWalkPolicy(Bounded(-1.0, 1.0, shape=(1,)), **options)
    except (TypeError, ValueError) as error:
        raise ValueError(f"random_policy.{error}") from None


def _validate_model(cfg: DictConfig) -> None:
    """Check the keys of the ``model`` group that are given (``conf/model/<name>.yaml``)."""
    model = cfg.model
    name = check_choice(
        "model.name", model.get("name", "ensemble"), sorted(accepted_choices("model"))
    )
    _reject_unknown("model", model, accepted_keys("model", name), f" for model {name!r}")
    for key in ("fit", "learn_variance", "warm_start"):
        if key in model:
            _boolean(cfg, f"model.{key}")
    if "ensemble_size" in model:
        _integer(cfg, "model.ensemble_size")
    if "rollout_steps" in model:
        _integer(cfg, "model.rollout_steps")
    if "rollout_epochs" in model:
        _integer(cfg, "model.rollout_epochs", allow_zero=True)
    if "nthread" in model:
        _integer(cfg, "model.nthread", allow_zero=True)
    if "hidden_sizes" in model and not (
        isinstance(model.hidden_sizes, Sequence)
        and len(model.hidden_sizes) > 0
        and all(type(size) is int and size > 0 for size in model.hidden_sizes)
    ):
        raise ValueError(
            f"model.hidden_sizes must be a list of positive integers, got {model.hidden_sizes}."
        )
    if "lr" in model:
        check_in_interval("model.lr", model.lr, 0.0, math.inf, open_low=True)
    if "validation_fraction" in model:
        check_in_interval(
            "model.validation_fraction", model.validation_fraction, 0.0, 1.0, open_high=True
        )
    if "fit_dtype" in model:
        compute_dtype("model.fit_dtype", model.fit_dtype)
    if "augment" in model:
        make_augmentation(model.augment, cfg.task.name)
    if "frame" in model:
        make_frame(model.frame, cfg.task.name)
        if model.frame is not None and model.get("augment") is not None:
            raise ValueError(
                f"model.augment={model.augment} adds nothing to model.frame={model.frame}: in "
                "the cube's face frame every quarter turn of a state is the state itself. Set "
                "model.augment=null, or model.frame=null to fit the turned rows in the plain "
                "frame."
            )
    if model.get("fit", True):  # the simulator fits nothing
        _integer(cfg, "model.epochs")
        _integer(cfg, "model.batch_size")
        if cfg.buffer_size < model.batch_size:
            raise ValueError(
                f"buffer_size ({cfg.buffer_size}) must be at least model.batch_size "
                f"({model.batch_size}): the model is fitted on batches of the buffer."
            )


def validate_evaluation(cfg: DictConfig) -> None:
    """Fail fast, naming the key, on ``conf/evaluate.yaml`` values evaluate.py cannot use."""
    _integer(cfg, "episodes")
    if cfg.episode_length is not None:
        _integer(cfg, "episode_length")


def evaluation_options(run: DictConfig, task_options: Mapping[str, object]) -> dict:
    """The task options of an evaluation or a diagnosis of a training run: the run's
    ``task.eval_options`` with ``task_options`` (the recipe's ``+task_options.<key>=``)
    merged over them.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> run = OmegaConf.create({"task": {"options": {"num_goals": 2},
        ...                                  "eval_options": "${.options}"}})
        >>> evaluation_options(run, {"goals": "right_90"})
        {'num_goals': 2, 'goals': 'right_90'}
    """
    return {**OmegaConf.to_container(run.task.eval_options, resolve=True), **task_options}
