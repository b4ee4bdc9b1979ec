"""Task registry and :func:`make_env`: the paper's tasks as TorchRL environments."""

from __future__ import annotations

import importlib
import inspect
from types import ModuleType

from dm_control.rl import control
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlWrapper

from pddm_torchrl.rewards import TaskReward

#: Task name -> module holding ``load(**options) -> dm_control Environment`` and ``REWARD``.
TASKS: dict[str, str] = {
    "valve": "pddm_torchrl.tasks.valve",
    "cube": "pddm_torchrl.tasks.cube",
    "handwriting": "pddm_torchrl.tasks.handwriting",
    "baoding": "pddm_torchrl.tasks.baoding",
}


def task_module(task: str) -> ModuleType:
    """The module implementing ``task``; an unknown name raises an error listing the tasks."""
    if task not in TASKS:
        raise ValueError(f"Unknown task {task!r}; the known tasks are {sorted(TASKS)}.")
    return importlib.import_module(TASKS[task])


def task_options(task: str) -> dict[str, object]:
    """The options ``task`` accepts (keyword arguments of its ``load``) and their defaults."""
    signature = inspect.signature(task_module(task).load)
    return {name: p.default for name, p in signature.parameters.items()}


def make_reward(task: str, **keys) -> TaskReward:
    """The reward module of ``task`` (``keys``: the module's key-name arguments)."""
    return task_module(task).REWARD(**keys)


def make_env(
    task: str,
    *,
    seed: int | None = None,
    max_episode_steps: int | None = None,
    from_pixels: bool = False,
    render_kwargs: dict | None = None,
    camera_id: int | str = 0,
    device="cpu",
    **overrides,
) -> TransformedEnv:
    """A TorchRL environment for one of the paper's tasks.

    The dm_control environment built by the task's ``load(**overrides)`` is wrapped in
    :class:`~torchrl.envs.libs.dm_control.DMControlWrapper`, its observation pieces are joined
    into one float32 ``"observation"`` (layout in ``docs/tasks.md``), and
    :class:`~torchrl.envs.InitTracker`, :class:`~torchrl.envs.StepCounter` and
    :class:`~torchrl.envs.RewardSum` are appended.

    Args:
        task (str): one of :data:`TASKS`.

    Keyword Args:
        seed (int, optional): seed of the episodes (goal and initial state sampling).
        max_episode_steps (int, optional): truncate episodes after this many steps.
        from_pixels (bool): also return rendered frames under ``"pixels"`` (``MUJOCO_GL=egl``
            renders without a display). Defaults to ``False``.
        render_kwargs (dict, optional): ``height``, ``width`` of the frames.
        camera_id (int or str): the camera rendered when ``from_pixels``.
        device: the device of the output tensordicts.
        **overrides: task options (see :func:`task_options`); an unknown one raises an error
            that names it and lists the accepted options.

    Examples:
        >>> from pddm_torchrl.envs import make_env
        >>> env = make_env("valve", seed=0, max_episode_steps=5)
        >>> rollout = env.rollout(5)
        >>> rollout["observation"].shape
        torch.Size([5, 21])
    """
    accepted = task_options(task)
    unknown = sorted(set(overrides) - set(accepted))
    if unknown:
        raise TypeError(
            f"Unknown option(s) {unknown} for task {task!r}; accepted options are "
            f"{sorted(accepted)} (plus seed, max_episode_steps, from_pixels, render_kwargs, "
            f"camera_id, device)."
        )
    dm_env = task_module(task).load(**overrides)
    base_env = DMControlWrapper(
        dm_env,
        from_pixels=from_pixels,
        pixels_only=False,
        render_kwargs=render_kwargs,
        camera_id=camera_id,
        device=device,
    )
    layout = dm_env.task.layout
    env = TransformedEnv(
        base_env,
        Compose(
            CatTensors(in_keys=layout.names, out_key="observation", del_keys=True, sort=False),
            DoubleToFloat(),
            InitTracker(),
            StepCounter(max_steps=max_episode_steps),
            RewardSum(),
        ),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


def dm_control_env(env: EnvBase) -> control.Environment:
    """The dm_control environment under an env of :func:`make_env` (its ``task``, ``physics``
    and ``control_timestep()``), through any transforms appended to it.

    Examples:
        >>> env = make_env("valve", seed=0)
        >>> type(dm_control_env(env).task).__name__
        'ValveTurning'
    """
    base = env.base_env
    if not isinstance(base, DMControlWrapper):
        raise TypeError(
            f"Expected an env of make_env (over a DMControlWrapper), got one over "
            f"{type(base).__name__}."
        )
    return base._env


def control_timestep(env: EnvBase) -> float:
    """Seconds per control step of an env of :func:`make_env`: ``1 / control_timestep(env)``
    frames per second play its rollouts in real time.

    Examples:
        >>> control_timestep(make_env("valve"))
        0.15
    """
    return dm_control_env(env).control_timestep()
