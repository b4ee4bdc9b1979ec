"""In-hand cube reorientation (paper, Section 5 and Table 2) with the 24-DoF Adroit hand.

A free cube (half size 0.029 m, mass 0.05 kg, as in the original code) rests in the upturned
palm of the Adroit hand (:func:`~pddm_torchrl.tasks.adroit.hand_scene_spec`); the hand must
turn it to a goal orientation drawn at the start of each episode. The reward is
:class:`~pddm_torchrl.rewards.CubeReward`; the cube falling out of the hand ends the episode.

The hand is fixed in the world with its fingers along world ``+y`` and its palm facing world
``+z``; the goals are rotations about world axes, as seen by someone behind the wrist looking
along the fingers: *left* / *right* turn the cube about the vertical ``z`` axis (its
fingertip-facing side swings towards ``-x`` / ``+x``), *up* / *down* turn it about the ``x``
axis across the palm (its fingertip-facing side tips up / down).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from dm_control.rl import control

from pddm_torchrl.rewards import CUBE_GOALS, CUBE_LAYOUT, CubeReward, quaternion_to_rpy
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
#: Cube half size (m) and mass (kg) of the original code.
CUBE_HALF_SIZE = 0.029
CUBE_MASS = 0.05
#: The cube's free joint (and body).
CUBE = "cube"
#: Where (m, world frame) the cube is put in at reset before it settles: over the middle of
#: the palm near the finger roots, 5 mm above its height at rest.
DROP_IN_POSITION = (-0.01, -0.185, 0.245)
#: Half-widths of the uniform offsets drawn at reset: of the drop-in ``x`` and ``y`` (m) and of
#: the cube's initial yaw (rad).
POSITION_JITTER = 0.004
YAW_JITTER = 0.1
#: Seconds of simulation with the zero action that let the cube settle at reset.
SETTLE_TIME = 1.0
#: The zero action's joint targets (rad): the hand pose of the original code's cube keyframe
#: (fingers curled round the cube, thumb across). Its THJ2 -0.262 and THJ1 -0.524 lie just
#: past their actuators' ranges and act as -0.26 and -0.52 (as MuJoCo clamped them there).
ZERO_ACTION_POSE = dict(
    zip(
        HAND_JOINTS,
        (
            0.0, 0.0,
            0.31828, 0.212085, 1.06828, 0.45559,
            0.16132, 0.1571, 0.699095, 0.61269,
            -0.03052, 0.10997, 0.91118, 0.56556,
            0.09074, -0.22236, 0.10997, 0.746225, 0.589125,
            -0.71196, 0.477785, -0.262, -0.524, -0.80121,
        ),
        strict=True,
    )
)  # fmt: skip

#: The goals of each value of the ``num_goals`` option, drawn uniformly at every reset.
GOAL_SETS = {2: ("left_90", "right_90"), 8: tuple(CUBE_GOALS)}
#: The camera that shows the task (camera 0): in front of the thumb, above the palm.
CAMERA = "cube"
_CAMERA_POS = (0.15, -0.36, 0.37)
_CAMERA_TARGET = (0.0, -0.19, 0.235)

#: Colour of the cube, then of the marks on its faces ``+x, -x, +y, -y, +z, -z`` (its frame).
_CUBE_COLOUR = (0.25, 0.25, 0.25, 1.0)
_FACE_COLOURS = (
    (0.85, 0.15, 0.1, 1.0),
    (0.95, 0.55, 0.1, 1.0),
    (0.15, 0.7, 0.2, 1.0),
    (0.15, 0.35, 0.85, 1.0),
    (0.95, 0.95, 0.95, 1.0),
    (0.95, 0.85, 0.1, 1.0),
)
_MARK_HALF_SIZE, _MARK_HALF_THICKNESS = 0.022, 0.0005


def goal_names(num_goals: int, goals: str | Sequence[str] | None = None) -> tuple[str, ...]:
    """The goals an episode is drawn from: ``goals`` when given (one name of :data:`CUBE_GOALS`
    or a list of them), else the set of ``num_goals`` (2 or 8). Unknown values raise a
    ``ValueError``.

    Examples:
        >>> goal_names(2)
        ('left_90', 'right_90')
        >>> goal_names(8, goals="right_90")
        ('right_90',)
    """
    check_choice("num_goals", num_goals, sorted(GOAL_SETS))
    if goals is None:
        return GOAL_SETS[num_goals]
    names = (goals,) if isinstance(goals, str) else tuple(goals)
    if not names:
        raise ValueError(f"goals is empty; name one or more of {list(CUBE_GOALS)}.")
    return tuple(check_choice("goal", name, list(CUBE_GOALS)) for name in names)


def _add_cube(spec: mujoco.MjSpec) -> None:
    """A free cube with a coloured mark on each face (marks are visual only and massless)."""
    body = spec.worldbody.add_body(name=CUBE, pos=list(DROP_IN_POSITION))
    body.add_freejoint(name=CUBE)
    body.add_geom(
        name=CUBE,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[CUBE_HALF_SIZE] * 3,
        mass=CUBE_MASS,
        rgba=list(_CUBE_COLOUR),
    )
    for face, colour in enumerate(_FACE_COLOURS):
        axis, sign = divmod(face, 2)
        centre, size = np.zeros(3), np.full(3, _MARK_HALF_SIZE)
        centre[axis] = (1.0 - 2.0 * sign) * CUBE_HALF_SIZE
        size[axis] = _MARK_HALF_THICKNESS
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=centre.tolist(),
            size=size.tolist(),
            rgba=list(colour),
            contype=0,
            conaffinity=0,
            density=0.0,
        )


def cube_scene_spec() -> mujoco.MjSpec:
    """The Adroit hand scene with the cube, and its camera 0 aimed at the palm.

    Camera 0 (the scene's ``"fixed"`` camera, the default of ``make_env(..., from_pixels=True)``)
    is moved and renamed :data:`CAMERA`; the scene's other cameras are kept.

    Examples:
        >>> model = cube_scene_spec().compile()
        >>> model.nq, model.nv, model.nu, model.camera(0).name
        (31, 30, 24, 'cube')
    """
    spec = hand_scene_spec()
    _add_cube(spec)
    aim_first_camera(spec, CAMERA, _CAMERA_POS, _CAMERA_TARGET)
    return spec


def yaw_quaternion(yaw: float) -> np.ndarray:
    """The quaternion ``(w, x, y, z)`` of a rotation by ``yaw`` rad about world ``z``.

    Examples:
        >>> yaw_quaternion(math.pi).round(3)
        array([0., 0., 0., 1.])
    """
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def quaternion_product(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """The Hamilton product ``first (x) second`` of quaternions ``(w, x, y, z)``, broadcast.

    Examples:
        >>> import torch
        >>> quarter = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
        >>> quaternion_product(quarter, quarter).round(decimals=4)  # a half turn about z
        tensor([0., 0., 0., 1.])
    """
    w1, v1 = first[..., :1], first[..., 1:]
    w2, v2 = second[..., :1], second[..., 1:]
    w = w1 * w2 - (v1 * v2).sum(-1, keepdim=True)
    v1, v2 = torch.broadcast_tensors(v1, v2)
    v = w1 * v2 + w2 * v1 + torch.linalg.cross(v1, v2)
    return torch.cat([w, v], dim=-1)


_HALF_SQRT2 = math.sqrt(0.5)
#: The quarter turns of the cube's own frame about its ``z`` axis and about its ``x`` axis
#: (unit quaternions ``(w, x, y, z)``), by name.
QUARTER_TURNS = {
    "z+90": torch.tensor([_HALF_SQRT2, 0.0, 0.0, _HALF_SQRT2]),
    "z-90": torch.tensor([_HALF_SQRT2, 0.0, 0.0, -_HALF_SQRT2]),
    "x+90": torch.tensor([_HALF_SQRT2, _HALF_SQRT2, 0.0, 0.0]),
    "x-90": torch.tensor([_HALF_SQRT2, -_HALF_SQRT2, 0.0, 0.0]),
}


def turn_cube_frame(observation: torch.Tensor, turn: torch.Tensor) -> torch.Tensor:
    """Relabel the cube's faces: the same physical state with the cube's frame turned by ``turn``.

    The cube is a uniform box, so a rotation of its own frame that maps the box onto itself (a
    quarter turn about one of its axes, :data:`QUARTER_TURNS`) changes how the state is
    written, not what happens next: applied to both observations of a transition, it gives an
    equally valid transition. The quaternion ``q`` becomes ``q (x) turn`` and the ``rpy``
    angles are recomputed from it; the hand, the cube's centre, its world-frame velocities and
    the goal are unchanged. A cube resting near the identity orientation so reads as one
    resting near the goals a quarter turn away: every episode's start becomes data for the
    poses the goals need (``docs/tasks.md``, "Augmentation").

    Args:
        observation (Tensor): cube observations, shape ``[*B, 43]``.
        turn (Tensor): a unit quaternion, shape ``[4]`` or ``[*B, 4]``.

    Returns:
        Tensor: shape ``[*B, 43]``.

    Examples:
        >>> import torch
        >>> from pddm_torchrl.rewards import CUBE_LAYOUT
        >>> observation = torch.zeros(43)
        >>> observation[CUBE_LAYOUT.slice("cube_quaternion")] = torch.tensor([1.0, 0.0, 0.0, 0.0])
        >>> turned = turn_cube_frame(observation, QUARTER_TURNS["z+90"])
        >>> turned[CUBE_LAYOUT.slice("cube_rpy")]  # reads as turned left by 90 degrees
        tensor([0.0000, 0.0000, 1.5708])
    """
    CUBE_LAYOUT.check(observation)
    quaternion = quaternion_product(CUBE_LAYOUT.get(observation, "cube_quaternion"), turn)
    turned = observation.clone()
    turned[..., CUBE_LAYOUT.slice("cube_quaternion")] = quaternion
    turned[..., CUBE_LAYOUT.slice("cube_rpy")] = quaternion_to_rpy(quaternion)
    return turned


def _rotation_group() -> torch.Tensor:
    """The 24 rotations that map the cube onto itself, the closure of the quarter turns about
    ``z`` and ``x``: unit quaternions ``[24, 4]`` (float64), the identity first, one of ``q``
    and ``-q`` each."""
    group = [torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)]
    generators = [torch.tensor([1.0, 0.0, 0.0, 1.0]), torch.tensor([1.0, 1.0, 0.0, 0.0])]
    for element in group:  # the list grows while it is read: a breadth-first closure
        for generator in generators:  # quarter turns about z and x, in float64
            product = quaternion_product(element, generator.double() / math.sqrt(2.0))
            if all(abs(float(product @ known)) < 1 - 1e-6 for known in group):
                group.append(product)
    return torch.stack(group)


#: The cube's rotation group: the 24 turns of its own frame that map the box onto itself.
CUBE_ROTATIONS = _rotation_group()


def conjugate(quaternion: torch.Tensor) -> torch.Tensor:
    """The conjugate ``(w, -x, -y, -z)``: the inverse of a unit quaternion, shape kept.

    Examples:
        >>> conjugate(QUARTER_TURNS["z+90"]).round(decimals=4)
        tensor([ 0.7071, -0.0000, -0.0000, -0.7071])
    """
    return quaternion * quaternion.new_tensor([1.0, -1.0, -1.0, -1.0])


#: The conjugates of :data:`CUBE_ROTATIONS`, which :meth:`CubeFaceFrame.canonicalize` scores.
_CONJUGATE_ROTATIONS = conjugate(CUBE_ROTATIONS)


class CubeFaceFrame:
    """Write every cube state in the frame of the cube's nearest face: a world model's frame
    in which the cube's own symmetry holds by construction.

    A turn of the cube's frame that maps the box onto itself (:data:`CUBE_ROTATIONS`) does not
    change the dynamics (:func:`turn_cube_frame`), so of the 24 ways to write a state, one is
    enough: :meth:`canonicalize` picks the turn ``g`` that brings the cube's quaternion ``q``
    nearest the identity (the largest ``|w|`` of ``q (x) g``, its sign folded into ``g`` so that
    ``w >= 0``), which leaves the cube within 62.8 degrees of the identity. A model that
    predicts the next state in that frame and turns it back with :meth:`restore` sees one
    cube resting in the palm where a plain model sees 24 (``docs/tasks.md``,
    "Canonical frame"). The hand, the cube's centre, its world-frame velocities and the goal
    are unchanged.

    Examples:
        >>> import torch
        >>> from pddm_torchrl.rewards import CUBE_LAYOUT
        >>> resting = torch.zeros(43)
        >>> resting[CUBE_LAYOUT.slice("cube_quaternion")] = torch.tensor([1.0, 0.0, 0.0, 0.0])
        >>> observation = turn_cube_frame(resting, QUARTER_TURNS["z+90"])  # turned left 90 deg
        >>> canonical, turn = CubeFaceFrame().canonicalize(observation)
        >>> canonical[CUBE_LAYOUT.slice("cube_rpy")].abs().max() < 1e-6  # reads as the identity
        tensor(True)
        >>> restored = CubeFaceFrame().restore(canonical, turn)
        >>> torch.allclose(restored, observation, atol=1e-6)
        True
    """

    def canonicalize(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The observation in its nearest face's frame, and the turn ``g`` that writes it so.

        Args:
            observation (Tensor): cube observations, shape ``[*B, 43]``.

        Returns:
            the canonical observation ``[*B, 43]`` and the turn, unit quaternions ``[*B, 4]``.
        """
        CUBE_LAYOUT.check(observation)
        quaternion = CUBE_LAYOUT.get(observation, "cube_quaternion")
        # w of q (x) g for every g: q . conjugate(g), written elementwise (not a matmul, which
        # autocast would take to bfloat16)
        scalar = (quaternion.unsqueeze(-2) * _CONJUGATE_ROTATIONS.to(quaternion)).sum(-1)
        nearest = scalar.abs().argmax(dim=-1, keepdim=True)
        sign = torch.where(scalar.gather(-1, nearest) < 0, -1.0, 1.0)
        turn = CUBE_ROTATIONS.to(quaternion)[nearest.squeeze(-1)] * sign
        return turn_cube_frame(observation, turn), turn

    def apply(self, observation: torch.Tensor, turn: torch.Tensor) -> torch.Tensor:
        """``observation`` ``[*B, 43]`` written with the cube's frame turned by ``turn``
        (``[*B, 4]``, broadcast): :func:`turn_cube_frame`."""
        return turn_cube_frame(observation, turn)

    def restore(self, observation: torch.Tensor, turn: torch.Tensor) -> torch.Tensor:
        """Canonical observations ``[*B, 43]`` written back in the cube's own frame, with the
        inverse of ``turn`` (``[*B, 4]``, broadcast). The quaternion is renormalized first (a
        model's prediction need not be a unit quaternion) and the ``rpy`` angles are
        recomputed from it."""
        norm = CUBE_LAYOUT.get(observation, "cube_quaternion").norm(dim=-1, keepdim=True)
        # the product is linear in each factor: q (x) (g* / |q|) is (q / |q|) (x) g*
        return turn_cube_frame(observation, conjugate(turn) / norm)


class CubeReorientation(PDDMTask):
    """Turn a cube in the palm of the Adroit hand to a goal orientation (observation 43, action 24).

    The zero action holds the hand at :data:`ZERO_ACTION_POSE`; actions of ``-1`` and ``+1``
    reach the ends of each actuator's range, as in the original code (see
    :meth:`~pddm_torchrl.tasks.base.PDDMTask.control_from_action`).

    At every reset the goal is drawn uniformly from :data:`GOAL_SETS` ``[num_goals]`` (or from
    ``goals``), the hand is put at the zero action's targets, the cube is put in at
    :data:`DROP_IN_POSITION` with its ``x, y`` offset by ``U(-4 mm, 4 mm)`` and its yaw by
    ``U(-0.1, 0.1)`` rad, and :data:`SETTLE_TIME` seconds are simulated with the zero action
    (mapped as every step maps it, :meth:`~pddm_torchrl.tasks.base.PDDMTask.hold_zero_action`)
    so that the first observation shows the cube at rest (the simulation clock is then set
    back to 0).

    Args:
        num_goals (int): 2 (left or right 90 degrees) or 8 (90 and 45 degrees left, right, up,
            down). Defaults to 2.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Keyword Args:
        goals (str, sequence of str or None): a name of :data:`CUBE_GOALS` or a list of them,
            drawn from instead of ``num_goals``' set (``"right_90"``: every episode turns
            right). Defaults to ``None``.
        max_joint_speed (float or None): the targets' rate limit (rad/s, see
            :class:`~pddm_torchrl.tasks.base.PDDMTask`); ``None`` (the default) sets none.

    Examples:
        >>> env = load(num_goals=8, random=0)
        >>> observation = env.reset().observation
        >>> bool((observation["goal_rpy"] == env.task.goal_rpy).all())
        True
        >>> env.task.goal_name in GOAL_SETS[8]
        True
    """

    zero_action_pose = ZERO_ACTION_POSE
    episode_goal_fields = ("goal_rpy",)

    def __init__(
        self,
        num_goals: int = 2,
        random=None,
        *,
        goals: str | Sequence[str] | None = None,
        max_joint_speed: float | None = None,
    ):
        self.goal_options = goal_names(num_goals, goals)
        super().__init__(CubeReward(), random=random, max_joint_speed=max_joint_speed)
        self.goal_name = self.goal_options[0]

    @property
    def goal_rpy(self) -> np.ndarray:
        """The current goal's roll, pitch, yaw (rad), shape ``[3]``."""
        return np.array(CUBE_GOALS[self.goal_name])

    def sample_episode(self, physics) -> None:
        """Draw the goal, put the hand and the cube in place and let the cube settle."""
        self.goal_name = self.goal_options[self.random.randint(len(self.goal_options))]
        physics.data.qpos[self.actuator_qpos_indices] = self.zero_action_targets
        offset = self.random.uniform(-POSITION_JITTER, POSITION_JITTER, size=2)
        yaw = self.random.uniform(-YAW_JITTER, YAW_JITTER)
        position = np.asarray(DROP_IN_POSITION) + np.array([*offset, 0.0])
        physics.named.data.qpos[CUBE] = np.concatenate([position, yaw_quaternion(yaw)])
        self.hold_zero_action(physics, SETTLE_TIME)
        physics.data.time = 0.0

    def observation_pieces(self, physics) -> list[np.ndarray]:
        """Hand qpos, cube centre, rpy, quaternion, linear and angular velocity, goal rpy.

        The cube's free joint has 7 ``qpos`` entries (centre, quaternion) and 6 ``qvel`` entries
        (linear velocity in the world frame, angular velocity in the cube's frame): the angular
        velocity is rotated into the world frame.
        """
        qpos, qvel = physics.named.data.qpos, physics.named.data.qvel
        quaternion = qpos[CUBE][3:]
        rpy = quaternion_to_rpy(torch.as_tensor(quaternion)).numpy()
        angular_velocity = np.empty(3)
        mujoco.mju_rotVecQuat(angular_velocity, qvel[CUBE][3:], quaternion)
        return [
            qpos[list(HAND_JOINTS)],
            qpos[CUBE][:3],
            rpy,
            quaternion,
            qvel[CUBE][:3],
            angular_velocity,
            self.goal_rpy,
        ]


def load(
    *,
    num_goals: int = 2,
    goals: str | Sequence[str] | None = None,
    max_joint_speed: float | None = MAX_JOINT_SPEED,
    random=None,
) -> control.Environment:
    """The cube-reorientation dm_control environment (control timestep 0.1 s, Table 2).

    Keyword Args:
        num_goals (int): 2 (left or right 90 degrees) or 8 (90 and 45 degrees left, right,
            up, down). Defaults to 2.
        goals (str, sequence of str or None): a name of :data:`CUBE_GOALS` or a list of them,
            drawn from instead of ``num_goals``' set (``"right_90"``: every episode turns
            right). Defaults to ``None``.
        max_joint_speed (float or None): the position targets' rate limit (rad/s, see
            :class:`~pddm_torchrl.tasks.base.PDDMTask`). Defaults to 3 (0.3 rad a control
            step), the original code's; ``None``: no limit.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Examples:
        >>> env = load(num_goals=8, random=0)
        >>> len(env.task.goal_options), env.control_timestep()
        (8, 0.1)
        >>> env.reset().observation["cube_quaternion"].shape
        (4,)
    """
    task = CubeReorientation(
        num_goals=num_goals, random=random, goals=goals, max_joint_speed=max_joint_speed
    )
    return make_control_environment(physics_from_spec(cube_scene_spec()), task, CONTROL_TIMESTEP)


#: The reward module of this task.
REWARD = CubeReward
