"""The shared base of the PDDM dm_control tasks.

A :class:`PDDMTask` keeps dm_control's split between physics and task. It adds what every
task of the paper shares:

- actions in ``[-1, 1]^A`` (values outside are clipped), mapped affinely and monotonically
  onto each actuator's ``ctrlrange`` (position targets);
- a flat observation whose named pieces follow the reward module's
  :class:`~pddm_torchrl.observation.ObservationLayout`;
- reward and termination (drops) computed by the task's
  :class:`~pddm_torchrl.rewards.TaskReward` on the float32 observation, so the env reward
  equals the reward module's output on the recorded transition.
"""

from __future__ import annotations

import collections

import mujoco
import numpy as np
import torch
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco.wrapper import MjModel
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from pddm_torchrl.rewards import TaskReward


def physics_from_spec(spec) -> dm_mujoco.Physics:
    """Compile a ``mujoco.MjSpec`` into a dm_control ``Physics``."""
    return dm_mujoco.Physics.from_model(MjModel(spec.compile()))


def look_at_quaternion(position, target) -> np.ndarray:
    """The quaternion ``(w, x, y, z)`` of a level camera at ``position`` looking at ``target``.

    A MuJoCo camera looks along its ``-z`` axis with ``+y`` up; "level" keeps its ``x`` axis
    horizontal, so the view direction must not be vertical. ``position`` and ``target`` are
    world points of shape ``[3]``.

    Examples:
        >>> look_at_quaternion((0.0, -1.0, 0.0), (0.0, 0.0, 0.0)).round(3)  # along world +y
        array([0.707, 0.707, 0.   , 0.   ])
    """
    backward = np.subtract(position, target, dtype=np.float64)
    backward /= np.linalg.norm(backward)
    right = np.cross([0.0, 0.0, 1.0], backward)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(
            f"A level camera cannot look straight up or down (from {position} to {target})."
        )
    right /= np.linalg.norm(right)
    up = np.cross(backward, right)
    quaternion = np.empty(4)
    mujoco.mju_mat2Quat(quaternion, np.stack([right, up, backward], axis=1).reshape(-1))
    return quaternion


class PDDMTask(base.Task):
    """Base class of the paper's tasks.

    Subclasses implement :meth:`sample_episode` (set the initial state and goal from
    ``self.random``) and :meth:`observation_pieces` (one array per field of the reward's
    layout, in order).

    Args:
        reward (TaskReward): the task's reward module.
        random (int, np.random.RandomState or None): seed or random state of the episodes.
    """

    def __init__(self, reward: TaskReward, random=None):
        super().__init__(random=random)
        self.reward_module = reward
        self.layout = reward.layout
        self._last_action = np.zeros(reward.action_dim)
        #: Control steps taken in the current episode (time-varying goals are indexed by it).
        self.step_count = 0
        self._reward = 0.0
        self._terminated = False

    # ---- actions ----
    def action_spec(self, physics) -> specs.BoundedArray:
        return specs.BoundedArray(
            shape=(physics.model.nu,), dtype=np.float64, minimum=-1.0, maximum=1.0, name="action"
        )

    def before_step(self, action, physics) -> None:
        """Clip the action to ``[-1, 1]``, map it affinely onto the actuators' ranges, count the
        step and advance a time-varying goal (:meth:`update_goal`)."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        low, high = physics.model.actuator_ctrlrange.T
        physics.set_control(low + 0.5 * (action + 1.0) * (high - low))
        self._last_action = action
        self.step_count += 1
        self.update_goal(physics)

    # ---- episodes ----
    def initialize_episode(self, physics) -> None:
        self._last_action = np.zeros(self.reward_module.action_dim)
        self.step_count = 0
        self.sample_episode(physics)
        self.update_goal(physics)
        super().initialize_episode(physics)

    def sample_episode(self, physics) -> None:
        """Set the initial state and the goal of a new episode, drawing from ``self.random``."""
        raise NotImplementedError

    def update_goal(self, physics) -> None:
        """Move a time-varying goal (and its marker) to step :attr:`step_count`.

        Called after :meth:`sample_episode` and before every physics step, so the observation
        after a step, and so the reward of the transition, carry the new goal, and rendered
        frames show it. Tasks with a fixed goal leave it as it is (a no-op).
        """

    # ---- observations ----
    def observation_pieces(self, physics) -> list[np.ndarray]:
        """One array per field of ``self.layout``, in the layout's order."""
        raise NotImplementedError

    def get_observation(self, physics) -> collections.OrderedDict:
        pieces = self.observation_pieces(physics)
        observation = collections.OrderedDict()
        for (name, size), piece in zip(self.layout.fields, pieces, strict=True):
            piece = np.array(piece, dtype=np.float64).reshape(-1)  # a copy, not a physics view
            if piece.shape != (size,):
                raise RuntimeError(
                    f"Observation field {name!r} has {piece.size} values, not {size}."
                )
            observation[name] = piece
        return observation

    def flat_observation(self, physics) -> np.ndarray:
        """The observation as one float64 vector in layout order, shape ``[layout.dim]``."""
        return np.concatenate(list(self.get_observation(physics).values()))

    # ---- reward and termination, from the reward module ----
    def after_step(self, physics) -> None:
        observation = torch.as_tensor(self.flat_observation(physics), dtype=torch.float32)
        action = torch.as_tensor(self._last_action, dtype=torch.float32)
        with torch.no_grad():
            reward, terminated = self.reward_module.compute(observation, action)
        self._reward = float(reward)
        self._terminated = bool(terminated)

    def get_reward(self, physics) -> float:
        return self._reward

    def get_termination(self, physics):
        """Discount 0 (a terminal state) after a drop, else ``None`` (the episode goes on)."""
        return 0.0 if self._terminated else None


def make_control_environment(
    physics: dm_mujoco.Physics, task: PDDMTask, control_timestep: float
) -> control.Environment:
    """A dm_control ``Environment`` with no time limit (TorchRL's ``StepCounter`` truncates).

    ``control_timestep`` must be a whole multiple of the physics timestep.
    """
    n_sub_steps = control_timestep / physics.timestep()
    if abs(n_sub_steps - round(n_sub_steps)) > 1e-6:
        raise ValueError(
            f"control_timestep {control_timestep} is not a multiple of the physics timestep "
            f"{physics.timestep()}."
        )
    return control.Environment(
        physics, task, time_limit=float("inf"), n_sub_steps=int(round(n_sub_steps))
    )
