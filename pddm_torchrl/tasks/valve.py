"""Valve turning (paper, Section 5 and Table 2): the D'Claw turns a 3-spoke valve to a goal angle.

Each episode starts with the claw in a fixed, raised pose (fingertips above and outside the
spokes), the valve at an angle drawn from ``U(-pi/4, pi/4)`` and a goal angle drawn from
``+-U(pi/2, pi)`` (absolute, see :func:`sample_goal_angle`). The reward is
:class:`~pddm_torchrl.rewards.ValveReward`; nothing can drop, so episodes never terminate.
"""

from __future__ import annotations

import math

import numpy as np
from dm_control.rl import control

from pddm_torchrl.rewards import ValveReward
from pddm_torchrl.tasks.base import PDDMTask, make_control_environment, physics_from_spec
from pddm_torchrl.tasks.dclaw import (
    CLAW_JOINTS,
    GOAL_MARKER,
    MAX_JOINT_SPEED,
    TIMESTEP,
    VALVE_JOINT,
    claw_valve_spec,
    z_rotation,
)

#: Control timestep (s) of Table 2 (the original code stepped every task at 0.1 s).
CONTROL_TIMESTEP = 0.15
#: Claw pose at reset, per finger (abduction, flexion 1, flexion 2) in rad: link 1 leans
#: outward and the fingertip points down, 0.119 m from the valve axis and 0.012 m above the
#: top of the spokes, so that no valve angle touches a finger at reset.
RESET_FINGER_POSE = (0.0, -math.pi / 3, math.pi / 3)
#: Range of the valve's initial angle (rad).
START_ANGLE_RANGE = (-math.pi / 4, math.pi / 4)
#: Range of the goal angle's magnitude (rad); its sign is drawn uniformly.
GOAL_MAGNITUDE_RANGE = (math.pi / 2, math.pi)


def sample_goal_angle(random: np.random.RandomState) -> float:
    """An absolute goal angle ``+-U(pi/2, pi)`` (rad) with a uniform random sign.

    The goal is drawn independently of the valve's start ``U(-pi/4, pi/4)``, so the angle to
    turn, wrapped to ``(-pi, pi]``, ranges over ``pi/4 .. pi`` in magnitude (mean 2.29 rad);
    both start and goal lie in the paper's ``[-pi, pi]``.

    Examples:
        >>> import numpy as np
        >>> goal = sample_goal_angle(np.random.RandomState(0))
        >>> bool(np.pi / 2 <= abs(goal) <= np.pi)
        True
    """
    sign = random.choice((-1.0, 1.0))
    return float(sign * random.uniform(*GOAL_MAGNITUDE_RANGE))


class ValveTurning(PDDMTask):
    """Turn the valve to the goal angle with the 9-DoF D'Claw (observation 21, action 9).

    The zero action is the middle of every actuator's range (all joints at 0), as in the
    original code.

    Args:
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Keyword Args:
        max_joint_speed (float or None): the targets' rate limit (rad/s, see
            :class:`~pddm_torchrl.tasks.base.PDDMTask`); ``None`` (the default) sets none.

    Examples:
        >>> from pddm_torchrl.tasks.valve import load
        >>> env = load(random=0)
        >>> observation = env.reset().observation
        >>> float(observation["goal_angle"][0]) == env.task.goal_angle
        True
    """

    episode_goal_fields = ("goal_angle",)

    def __init__(self, random=None, *, max_joint_speed: float | None = None):
        super().__init__(ValveReward(), random=random, max_joint_speed=max_joint_speed)
        self.goal_angle = 0.0

    def sample_episode(self, physics) -> None:
        """Raised claw at rest, valve at ``U(-pi/4, pi/4)``, goal from :func:`sample_goal_angle`."""
        physics.named.data.qpos[list(CLAW_JOINTS)] = np.tile(RESET_FINGER_POSE, 3)
        physics.named.data.qpos[VALVE_JOINT] = self.random.uniform(*START_ANGLE_RANGE)
        self.goal_angle = sample_goal_angle(self.random)
        physics.named.data.mocap_quat[GOAL_MARKER] = z_rotation(self.goal_angle)

    def observation_pieces(self, physics) -> list[np.ndarray]:
        """Claw qpos (9), claw qvel (9), valve angle, valve velocity, goal angle."""
        qpos, qvel = physics.named.data.qpos, physics.named.data.qvel
        return [
            qpos[list(CLAW_JOINTS)],
            qvel[list(CLAW_JOINTS)],
            qpos[VALVE_JOINT],
            qvel[VALVE_JOINT],
            np.array([self.goal_angle]),
        ]


def load(
    *,
    control_timestep: float = CONTROL_TIMESTEP,
    max_joint_speed: float | None = MAX_JOINT_SPEED,
    random=None,
) -> control.Environment:
    """The valve-turning dm_control environment.

    Keyword Args:
        control_timestep (float): seconds per control step, a positive multiple of the
            physics timestep 0.0025 s. Defaults to 0.15 (Table 2); 0.1 matches the
            original code.
        max_joint_speed (float or None): every control step keeps each joint's position
            target within ``max_joint_speed * control_timestep`` rad of the joint (rad/s, a
            positive finite number). Defaults to 5, the original code's bound (0.75 rad per
            0.15 s step); ``None`` switches the limit off (the behaviour before it existed).
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Examples:
        >>> env = load(random=0)
        >>> env.control_timestep()
        0.15
    """
    if not control_timestep > 0:
        raise ValueError(
            f"control_timestep must be a positive multiple of {TIMESTEP} s (e.g. "
            f"{CONTROL_TIMESTEP}, Table 2, or 0.1, the original code), got {control_timestep}."
        )
    task = ValveTurning(random=random, max_joint_speed=max_joint_speed)
    physics = physics_from_spec(claw_valve_spec())
    return make_control_environment(physics, task, control_timestep)


#: The reward module of this task.
REWARD = ValveReward
