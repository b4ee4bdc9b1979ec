"""Baoding balls (paper, Section 5 and Table 2): the 24-DoF Adroit hand rotates two balls.

Two free balls (radius 0.028 m, mass 0.043 kg) lie in the upturned palm of the Adroit hand
(:func:`~pddm_torchrl.tasks.adroit.hand_scene_spec`). Each ball follows its own target; the
two targets move on one ellipse above the palm, half a turn apart, one turn every 60 control
steps (6 s), counter-clockwise seen from above (``direction="ccw"``, the training task) or
clockwise (``direction="cw"``, for model repurposing at evaluation). Every episode starts from
the same rest state (hand at the zero action's pose, the original code's keyframe: palm tilted
towards the fingers, fingers hooked; balls settled against the hooked fingers) with the balls
nudged by a small random offset. The reward is :class:`~pddm_torchrl.rewards.BaodingReward`; a
ball falling below its drop height ends the episode.

The hand is fixed in the world with its fingers along world ``+y`` and its palm facing world
``+z``, so the palm frame used for the targets has world axes: ``x`` across the palm (towards
the thumb), ``y`` along it (towards the fingers), ``z`` up.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import torch
from dm_control.rl import control

from pddm_torchrl.rewards import BAODING_LAYOUT, BaodingReward
from pddm_torchrl.tasks.adroit import (
    HAND_JOINTS,
    MAX_JOINT_SPEED,
    aim_first_camera,
    hand_scene_spec,
)
from pddm_torchrl.tasks.base import PDDMTask, make_control_environment, physics_from_spec
from pddm_torchrl.validation import check_choice

#: Control timestep (s) of Table 2.
CONTROL_TIMESTEP = 0.1
#: Ball radius (m) and mass (kg) of the original code.
BALL_RADIUS = 0.028
BALL_MASS = 0.043
#: The balls' free joints (and bodies), in observation order.
BALLS = ("ball1", "ball2")
#: The mocap bodies that show the targets (visual only), in observation order.
TARGET_MARKERS = ("target1", "target2")
#: The zero action's joint targets (rad): the hand pose of the original code's Baoding keyframe
#: (wrist WRJ0 -0.398, the palm tilted towards the fingers; the fingers' middle joints hooked
#: at 1.11-1.25 rad). Its MFJ2 -0.136 and LFJ4 -0.022 lie past their actuators' ranges and act
#: as 0 (as MuJoCo clamped them there).
ZERO_ACTION_POSE = dict(
    zip(
        HAND_JOINTS,
        (
            0.0126, -0.398,
            0.379, 0.0564, 1.167, 0.0407,
            0.265, -0.136, 1.144, 0.045,
            0.074, 0.139, 1.112, 0.234,
            -0.022, -0.368, 0.0, 1.25, 0.152,
            -0.021, 0.374, 0.0939, -0.126, -0.536,
        ),
        strict=True,
    )
)  # fmt: skip
#: The fraction of the way from the zero action's target to each end of the actuator's range
#: that an action of +-1 reaches (the original code's 0.9).
ACTION_REACH = 0.9
#: Control steps per turn of the targets.
PERIOD_STEPS = 60
#: Centre (m, world x and y) of the targets' ellipse, and its semi-axes across the palm (world
#: x) and along it (world y): the original code's palm-frame ellipse (centre 0.005 m across
#: and 0.055 m along the palm, 0.07 m above it; semi-axes 0.02 and 0.036 m in the palm's plane)
#: seen from above with the hand at rest, rounded to the millimetre.
ELLIPSE_CENTRE = (0.006, -0.188)
ELLIPSE_SEMI_AXES = (0.02, 0.032)
#: Angle (rad, from world +x) on the ellipse of ball 1's target at step 0, the original
#: code's: ball 1 rests on the little-finger side, so its target is the nearest one to it.
START_ANGLE = 3.0 * math.pi / 4
#: Rotation sign of each ``direction`` option, seen from above (from world ``+z``).
DIRECTIONS = {"ccw": 1.0, "cw": -1.0}
#: Seconds of simulation with the zero action that let the balls settle into the rest state.
SETTLE_TIME = 2.0
#: Half-width (m) of the uniform offset added to each ball's rest x and y at reset.
START_JITTER = 0.002
#: The camera that shows the task (camera 0): above the wrist, looking down at the palm.
CAMERA = "baoding"
_CAMERA_POS = (-0.015, -0.356, 0.49)
#: The palm point the camera looks at: 30 degrees from the vertical, towards the fingers.
_CAMERA_TARGET = (-0.015, -0.356 + 0.258 * math.tan(math.pi / 6), 0.232)

_BALL_COLOURS = ((0.85, 0.2, 0.15, 1.0), (0.15, 0.35, 0.85, 1.0))
#: Height (m, world z) at which the scene places the balls before they settle onto the hand.
_PLACEMENT_HEIGHT = 0.237
_MARKER_RADIUS = 0.008


def target_positions(step: int, direction: str = "ccw") -> np.ndarray:
    """The targets' ``(x, y)`` (m, world frame) at control step ``step``, shape ``[2, 2]``.

    Row ``i`` is ball ``i + 1``'s target; the targets lie on the ellipse of centre
    :data:`ELLIPSE_CENTRE` and semi-axes :data:`ELLIPSE_SEMI_AXES`, half a turn apart, and
    turn by ``2 pi / 60`` rad per step in ``direction`` (``"ccw"`` or ``"cw"``).

    Examples:
        >>> targets = target_positions(0)
        >>> targets.shape
        (2, 2)
        >>> bool(np.allclose(targets.mean(axis=0), ELLIPSE_CENTRE))  # half a turn apart
        True
        >>> bool(np.allclose(target_positions(60, "cw"), targets))  # one turn in 60 steps
        True
    """
    turns = (step % PERIOD_STEPS) / PERIOD_STEPS
    angle = START_ANGLE + direction_sign(direction) * 2.0 * math.pi * turns
    angles = np.array([angle, angle + math.pi])
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    return np.asarray(ELLIPSE_CENTRE) + np.asarray(ELLIPSE_SEMI_AXES) * unit


def direction_sign(direction: str) -> float:
    """``+1`` for ``"ccw"``, ``-1`` for ``"cw"``; anything else raises a ``ValueError``."""
    return DIRECTIONS[check_choice("direction", direction, sorted(DIRECTIONS))]


def swap_balls(observation: torch.Tensor) -> torch.Tensor:
    """Exchange the two balls and their targets: the original code's symmetry augmentation.

    The balls are identical, so a transition with ball 1 and ball 2 relabelled is just as
    valid; applying the swap to both observations of a transition doubles the data. The
    hand's joint angles are unchanged.

    Args:
        observation (Tensor): baoding observations, shape ``[*B, 40]``.

    Returns:
        Tensor: shape ``[*B, 40]``, with ball 1's position, velocity and target exchanged with
        ball 2's.

    Examples:
        >>> import torch
        >>> observation = torch.arange(80.0).reshape(2, 40)
        >>> swapped = swap_balls(observation)
        >>> swapped[0, 24:30]
        tensor([30., 31., 32., 33., 34., 35.])
        >>> bool(torch.equal(swap_balls(swapped), observation))
        True
    """
    BAODING_LAYOUT.check(observation)
    order = (
        "hand_qpos",
        "ball2_position",
        "ball2_velocity",
        "ball1_position",
        "ball1_velocity",
        "target2_xy",
        "target1_xy",
    )
    return torch.cat([BAODING_LAYOUT.get(observation, name) for name in order], dim=-1)


def baoding_scene_spec() -> mujoco.MjSpec:
    """The Adroit hand scene with the two balls, the target markers and the task camera.

    The balls start above their step-0 targets at :data:`_PLACEMENT_HEIGHT`, to settle onto
    the hand; the markers are small translucent spheres in the balls' colours that collide
    with nothing.
    """
    spec = hand_scene_spec()
    for ball, marker, colour, (x, y) in zip(
        BALLS, TARGET_MARKERS, _BALL_COLOURS, target_positions(0), strict=True
    ):
        body = spec.worldbody.add_body(name=ball, pos=[x, y, _PLACEMENT_HEIGHT])
        body.add_freejoint(name=ball)
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[BALL_RADIUS, 0.0, 0.0],
            mass=BALL_MASS,
            rgba=list(colour),
        )
        target = spec.worldbody.add_body(
            name=marker, pos=[x, y, BaodingReward.target_height], mocap=True
        )
        target.add_geom(
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[_MARKER_RADIUS, 0.0, 0.0],
            rgba=[*colour[:3], 0.5],
            contype=0,
            conaffinity=0,
        )
    aim_first_camera(spec, CAMERA, _CAMERA_POS, _CAMERA_TARGET)
    return spec


def settled_qpos(physics, task: PDDMTask) -> np.ndarray:
    """The rest state: the hand at the zero action's pose and the balls settled in the palm.

    Starting from the scene's initial ball positions with every hand joint at its zero-action
    target, :data:`SETTLE_TIME` seconds are simulated with the zero action, mapped as the
    environment maps it (:meth:`~pddm_torchrl.tasks.base.PDDMTask.hold_zero_action` of the
    configured ``task``). Returns ``qpos`` (shape ``[nq]``); ``physics`` is left in that state.
    """
    with physics.reset_context():
        physics.data.qpos[task.actuator_qpos_indices] = task.zero_action_targets
    task.hold_zero_action(physics, SETTLE_TIME)
    return physics.data.qpos.copy()


class BaodingBalls(PDDMTask):
    """Rotate two Baoding balls in the palm of the Adroit hand (observation 40, action 24).

    The rest state (:attr:`rest_qpos`, shape ``[nq]``) is computed by :func:`settled_qpos`
    when the task is bound to its physics (:meth:`configure_actuators`).

    Args:
        direction (str): ``"ccw"`` (counter-clockwise seen from above, the training task) or
            ``"cw"``. Defaults to ``"ccw"``.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Keyword Args:
        max_joint_speed (float or None): see :class:`~pddm_torchrl.tasks.base.PDDMTask`.

    Examples:
        >>> import numpy as np
        >>> env = load(random=0)
        >>> targets = [env.reset().observation["target1_xy"]]
        >>> targets.append(env.step(np.zeros(24)).observation["target1_xy"])
        >>> [bool(np.allclose(xy, target_positions(t)[0])) for t, xy in enumerate(targets)]
        [True, True]
    """

    zero_action_pose = ZERO_ACTION_POSE
    action_reach = ACTION_REACH

    def __init__(
        self, direction: str = "ccw", random=None, *, max_joint_speed: float | None = None
    ):
        direction_sign(direction)
        super().__init__(BaodingReward(), random=random, max_joint_speed=max_joint_speed)
        self.direction = direction

    def configure_actuators(self, physics, control_timestep: float) -> None:
        """Bind the action mapping (see the base class), then compute :attr:`rest_qpos`."""
        super().configure_actuators(physics, control_timestep)
        self.rest_qpos = settled_qpos(physics, self)

    def targets(self) -> np.ndarray:
        """The current targets' ``(x, y)``, shape ``[2, 2]`` (see :func:`target_positions`)."""
        return target_positions(self.step_count, self.direction)

    def sample_episode(self, physics) -> None:
        """The rest state, each ball's ``x, y`` offset by ``U(-2 mm, 2 mm)``; targets of step 0."""
        physics.data.qpos[:] = self.rest_qpos
        for ball in BALLS:
            physics.named.data.qpos[ball][:2] += self.random.uniform(
                -START_JITTER, START_JITTER, size=2
            )

    def update_goal(self, physics) -> None:
        """Move the target markers to the targets of step :attr:`step_count`."""
        height = BaodingReward.target_height
        for marker, (x, y) in zip(TARGET_MARKERS, self.targets(), strict=True):
            physics.named.data.mocap_pos[marker] = (x, y, height)

    def observation_pieces(self, physics) -> list[np.ndarray]:
        """Hand qpos (24), per ball its centre (3) and linear velocity (3), targets' x, y (2 + 2).

        A free joint has 7 ``qpos`` entries (position, quaternion) but 6 ``qvel`` entries
        (linear velocity in the world frame, then angular velocity): the first three of each.
        """
        qpos, qvel = physics.named.data.qpos, physics.named.data.qvel
        pieces = [qpos[list(HAND_JOINTS)]]
        for ball in BALLS:
            pieces += [qpos[ball][:3], qvel[ball][:3]]
        return [*pieces, *self.targets()]


def load(
    *, direction: str = "ccw", max_joint_speed: float | None = MAX_JOINT_SPEED, random=None
) -> control.Environment:
    """The Baoding-balls dm_control environment (control timestep 0.1 s, Table 2).

    Keyword Args:
        direction (str): the targets' rotation seen from above, ``"ccw"`` (the training task)
            or ``"cw"`` (model repurposing). Defaults to ``"ccw"``.
        max_joint_speed (float or None): every control step keeps each joint's position
            target within ``max_joint_speed * 0.1`` rad of the joint (rad/s, a positive finite
            number). Defaults to 3, the original code's bound (0.3 rad per step); ``None``
            switches the limit off.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Examples:
        >>> env = load(direction="cw", random=0)
        >>> env.control_timestep()
        0.1
        >>> env.reset().observation["hand_qpos"].shape
        (24,)
    """
    task = BaodingBalls(direction=direction, random=random, max_joint_speed=max_joint_speed)
    physics = physics_from_spec(baoding_scene_spec())
    return make_control_environment(physics, task, CONTROL_TIMESTEP)


#: The reward module of this task.
REWARD = BaodingReward
