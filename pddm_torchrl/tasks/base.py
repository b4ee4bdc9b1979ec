"""The shared base of the PDDM dm_control tasks.

A :class:`PDDMTask` keeps dm_control's split between physics and task. It adds what every
task of the paper shares:

- actions in ``[-1, 1]^A`` (values outside are clipped), mapped piecewise linearly and
  monotonically onto each actuator's ``ctrlrange`` (position targets), the zero action onto a
  task pose, every target kept within ``max_joint_speed * control_timestep`` of its joint's
  position at the control step (:meth:`PDDMTask.control_from_action`);
- a flat observation whose named pieces follow the reward module's
  :class:`~pddm_torchrl.observation.ObservationLayout`;
- reward and termination (drops) computed by the task's
  :class:`~pddm_torchrl.rewards.TaskReward` on the float32 observation, so the env reward
  equals the reward module's output on the recorded transition.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping

import mujoco
import numpy as np
import torch
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco.wrapper import MjModel
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from pddm_torchrl.rewards import TaskReward
from pddm_torchrl.validation import check_in_interval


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


def check_max_joint_speed(max_joint_speed) -> float | None:
    """Return ``max_joint_speed`` (rad/s) if it is ``None`` or a positive finite number.

    Anything else (zero, negative, infinite, NaN, a boolean, not a number) raises a
    ``ValueError`` naming the option and its accepted values.

    Examples:
        >>> check_max_joint_speed(3), check_max_joint_speed(None)
        (3.0, None)
    """
    if max_joint_speed is None:
        return None
    expected = "a positive finite number (rad/s) or None (no rate limit)"
    return check_in_interval(
        "max_joint_speed", max_joint_speed, 0.0, math.inf, open_low=True, expected=expected
    )


def actuator_qpos_indices(model) -> np.ndarray:
    """The ``qpos`` address of each actuator's joint, shape ``[nu]`` (integers).

    Every actuator of these tasks drives one hinge or slide joint, so ``qpos[..., indices]``
    holds the joint positions that :meth:`PDDMTask.control_from_action` limits the targets
    around.
    """
    return model.jnt_qposadr[model.actuator_trnid[:, 0]].copy()


def zero_action_targets(model, pose: Mapping[str, float] | None) -> np.ndarray:
    """The zero action's position targets, shape ``[nu]``, inside each ``ctrlrange``.

    ``pose`` maps the name of every actuator's joint to its target (rad); each target is
    clipped into its actuator's ``ctrlrange`` (MuJoCo clamps a control outside it anyway).
    ``None`` gives the middle of every ``ctrlrange``.
    """
    low, high = model.actuator_ctrlrange.T
    if pose is None:
        return 0.5 * (low + high)
    joints = [model.id2name(joint, "joint") for joint in model.actuator_trnid[:, 0]]
    return np.clip([pose[joint] for joint in joints], low, high)


class PDDMTask(base.Task):
    """Base class of the paper's tasks.

    Subclasses implement :meth:`sample_episode` (set the initial state and goal from
    ``self.random``) and :meth:`observation_pieces` (one array per field of the reward's
    layout, in order), and may set :attr:`zero_action_pose` and :attr:`action_reach`.
    :func:`make_control_environment` binds the task to its physics and control timestep
    (:meth:`configure_actuators`) before the first episode.

    Args:
        reward (TaskReward): the task's reward module.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Keyword Args:
        max_joint_speed (float or None): the fastest a position target may lead its joint
            (rad/s): every control step clips each target to the joint's position at that step
            ``+- max_joint_speed * control_timestep``. ``None`` (the default) sets no limit;
            anything but ``None`` or a positive finite number raises a ``ValueError``.
    """

    #: The zero action's position target of each actuator, by the name of its joint (rad), or
    #: ``None`` for the middle of every ``ctrlrange`` (see :func:`zero_action_targets`).
    zero_action_pose: Mapping[str, float] | None = None
    #: The fraction of the way from the zero action's target to each end of ``ctrlrange``
    #: that an action of ``-1`` or ``+1`` reaches.
    action_reach: float = 1.0
    #: Observation fields holding a goal drawn once per episode (not carried by the physics):
    #: a model of the physics copies them from the current observation.
    episode_goal_fields: tuple[str, ...] = ()

    def __init__(self, reward: TaskReward, random=None, *, max_joint_speed: float | None = None):
        super().__init__(random=random)
        self.max_joint_speed = check_max_joint_speed(max_joint_speed)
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

    def configure_actuators(self, physics, control_timestep: float) -> None:
        """Bind the action mapping to ``physics``'s actuators and the control timestep (s).

        Sets :attr:`control_timestep`, :attr:`actuator_qpos_indices` (``[A]``, see
        :func:`actuator_qpos_indices`), :attr:`control_range` (``[A, 2]``, the actuators'
        ``ctrlrange``), :attr:`zero_action_targets` (``[A]``, from :attr:`zero_action_pose`)
        and :attr:`max_target_step` (rad, ``max_joint_speed * control_timestep``, or ``None``).
        """
        model = physics.model
        self.control_timestep = control_timestep
        self.actuator_qpos_indices = actuator_qpos_indices(model)
        self.control_range = model.actuator_ctrlrange.copy()
        self.zero_action_targets = zero_action_targets(model, self.zero_action_pose)
        self.max_target_step = (
            None if self.max_joint_speed is None else self.max_joint_speed * control_timestep
        )

    def control_from_action(self, action, joint_positions) -> np.ndarray:
        """The position targets (``ctrl``) that ``action`` commands, batched over leading dims.

        A pure function of its arguments (after :meth:`configure_actuators`), used by
        :meth:`before_step`, so that a model of the environment can map batches of actions
        exactly as the environment does:

        1. the action is clipped to ``[-1, 1]``;
        2. per actuator, ``a`` in ``[0, 1]`` maps linearly from the zero action's target ``z``
           to ``z + action_reach * (high - z)``, and ``a`` in ``[-1, 0]`` to
           ``z - action_reach * (z - low)`` (continuous and monotone; affine over the whole
           ``ctrlrange`` when ``z`` is its middle and the reach is 1);
        3. with a rate limit, the target is clipped to ``q +- max_target_step``, ``q`` the
           joint's position at the control step;
        4. the target is clipped into ``ctrlrange`` (so it can be farther than
           ``max_target_step`` from ``q`` only when ``q`` itself lies outside ``ctrlrange``).

        Args:
            action (np.ndarray): actions, shape ``[..., A]``.
            joint_positions (np.ndarray): each actuator's joint position at the control step,
                ``qpos[..., actuator_qpos_indices]``, shape ``[..., A]`` (unused without a rate
                limit).

        Returns:
            np.ndarray: float64 targets, shape ``[..., A]`` (broadcast of both inputs).

        Examples:
            >>> import numpy as np
            >>> from pddm_torchrl.tasks import valve
            >>> task = valve.load(random=0).task  # D'Claw: 5 rad/s over 0.15 s steps
            >>> task.max_target_step
            0.75
            >>> float(task.control_from_action(np.zeros(9), np.zeros(9))[1])  # mid-range
            0.0
            >>> task.control_from_action(np.ones((2, 9)), np.zeros((2, 9)))[:, :3]
            array([[0.48, 0.75, 0.75],
                   [0.48, 0.75, 0.75]])
        """
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        low, high = self.control_range.T
        zero = self.zero_action_targets
        span = np.where(action > 0.0, high - zero, zero - low)
        target = zero + self.action_reach * action * span
        if self.max_target_step is not None:
            position = np.asarray(joint_positions, dtype=np.float64)
            target = np.clip(
                target, position - self.max_target_step, position + self.max_target_step
            )
        return np.clip(target, low, high)

    def hold_zero_action(self, physics, duration: float) -> None:
        """Simulate ``duration`` seconds (rounded to whole control steps) with the zero action,
        its targets set by :meth:`control_from_action` at every control step, as
        :meth:`before_step` sets them (rest states are then at rest under zero actions)."""
        action = np.zeros(len(self.zero_action_targets))
        n_sub_steps = int(round(self.control_timestep / physics.timestep()))
        for _ in range(int(round(duration / self.control_timestep))):
            joint_positions = physics.data.qpos[self.actuator_qpos_indices]
            physics.set_control(self.control_from_action(action, joint_positions))
            physics.step(n_sub_steps)

    def before_step(self, action, physics) -> None:
        """Clip the action to ``[-1, 1]``, set the targets of :meth:`control_from_action` at the
        current joint positions (held for the physics substeps), count the step and advance a
        time-varying goal (:meth:`update_goal`)."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        joint_positions = physics.data.qpos[self.actuator_qpos_indices]
        physics.set_control(self.control_from_action(action, joint_positions))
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

    ``control_timestep`` must be a whole multiple of the physics timestep; ``task`` is bound
    to ``physics`` and ``control_timestep`` (:meth:`PDDMTask.configure_actuators`).
    """
    n_sub_steps = control_timestep / physics.timestep()
    if abs(n_sub_steps - round(n_sub_steps)) > 1e-6:
        raise ValueError(
            f"control_timestep {control_timestep} is not a multiple of the physics timestep "
            f"{physics.timestep()}."
        )
    task.configure_actuators(physics, control_timestep)
    return control.Environment(
        physics, task, time_limit=float("inf"), n_sub_steps=int(round(n_sub_steps))
    )
