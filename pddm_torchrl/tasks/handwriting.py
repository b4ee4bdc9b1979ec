"""Handwriting (paper, Section 5 and Table 2): the 24-DoF Adroit hand writes with a pencil.

The paper gives no model for this task (the original code has none): this scene is designed
from the paper's text, and every choice is documented in ``docs/tasks.md``. The Adroit hand
(:func:`~pddm_torchrl.tasks.adroit.hand_scene_spec`) is turned palm down and fixed above a
sheet of paper; the forearm does not move, so writing is done by the wrist and the fingers,
all 24 actuators stay. A pencil is pinched between the thumb and the index finger, its tip on
the paper, and the tip must follow a target stroke across the paper, one stroke point per
control step. The reward is :class:`~pddm_torchrl.rewards.HandwritingReward`; dropping the
pencil ends the episode.

World frame: ``x`` across the hand (the thumb is on the ``-x`` side), ``y`` along the fingers,
``z`` up. The observation's positions are in the *paper frame*: world axes, origin at the
centre of the paper's top surface (:data:`PAPER_CENTRE`, :data:`PAPER_TOP`).

The grasp is pre-shaped: the finger and thumb angles :data:`GRASP_PRESHAPE` and
:data:`GRASP_TARGETS` were found offline (the thumb's by a least-squares fit that puts the
thumb's and the index finger's distal pads a pencil's width apart) and are hard-coded here;
:func:`settled_state` then closes the fingers on the pencil and lets the grasp settle in
simulation when the environment is built. The actuators' control ranges are centred on
:data:`GRASP_TARGETS`, so the zero action holds the pencil.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from dm_control.rl import control

from pddm_torchrl.rewards import HandwritingReward
from pddm_torchrl.tasks.adroit import HAND_JOINTS, MAX_JOINT_SPEED, hand_scene_spec
from pddm_torchrl.tasks.base import PDDMTask, make_control_environment, physics_from_spec

#: Control timestep (s) of Table 2.
CONTROL_TIMESTEP = 0.1
#: Position (m, world) of the forearm's base: the pen scene's, lowered so that the pinched
#: pencil's tip reaches the paper.
FOREARM_POS = (0.0, -0.7, 0.104)
#: Orientation (unit quaternion ``w, x, y, z``) of the forearm: fingers along world ``+y``,
#: palm facing down (the pen scene's palm-up hand turned half a turn about its long axis).
FOREARM_QUAT = (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5))

#: Centre (m, world ``x, y``) of the paper, half its side (m), and the height (m) of its top
#: surface: a 1 cm pad of paper on the table.
PAPER_CENTRE = (-0.02, -0.15)
PAPER_HALF_SIDE = HandwritingReward.paper_half_side
PAPER_TOP = 0.01
#: Sliding friction of the paper and of the pencil's lead: graphite glides on paper.
PAPER_FRICTION = 0.2
#: Contact time constant (s) and damping ratio of the paper and the lead: stiffer than MuJoCo's
#: default (0.02 s), so that the grasp's downward push does not sink the light pencil's tip
#: into the paper.
PAPER_SOLREF = (0.004, 1.0)

#: Pencil: shaft radius and length (m), lead (the cone's stand-in: a thin capsule) radius and
#: length (m), wood density (kg/m^3). The body's origin is the centre of the lead's round
#: end, its ``z`` axis runs from the tip to the top.
SHAFT_RADIUS, SHAFT_LENGTH = 0.005, 0.078
LEAD_RADIUS, LEAD_LENGTH = 0.0015, 0.012
PENCIL_DENSITY = 700.0
#: Angle (rad) of the pencil's axis from vertical in the grasp. The top leans away from
#: :attr:`~pddm_torchrl.rewards.HandwritingReward.forward_direction`: towards world ``-x``
#: (the thumb's side) and ``+y`` (the fingertips), onto the index finger.
GRASP_LEAN = math.radians(30.0)

#: The hand's joint angles (rad) of the pre-shaped grasp: index and thumb open by a pencil's
#: width, middle finger beside the index, ring and little fingers curled out of the way. The
#: thumb's angles come from the least-squares fit described in ``docs/tasks.md``.
GRASP_PRESHAPE = {
    "WRJ1": 0.0, "WRJ0": 0.0,
    "FFJ3": 0.0, "FFJ2": 0.8, "FFJ1": 0.4, "FFJ0": 0.4,
    "MFJ3": 0.0, "MFJ2": 0.8, "MFJ1": 0.5, "MFJ0": 0.5,
    "RFJ3": 0.0, "RFJ2": 1.5, "RFJ1": 1.5, "RFJ0": 1.5,
    "LFJ4": 0.1, "LFJ3": 0.0, "LFJ2": 1.5, "LFJ1": 1.5, "LFJ0": 1.5,
    "THJ4": 0.845, "THJ3": 0.937, "THJ2": 0.0, "THJ1": 0.088, "THJ0": -0.2,
}  # fmt: skip
#: The position targets (rad) that hold the pencil, the centres of the control ranges (the
#: zero action): the pre-shape with the index finger curled 0.2 rad more in each joint and
#: the thumb pressed further towards it, so that both squeeze the 10 mm pencil (tuned by hand
#: for the grasp to survive random actions, see ``docs/tasks.md``).
GRASP_TARGETS = {
    **GRASP_PRESHAPE,
    "FFJ2": 1.0, "FFJ1": 0.6, "FFJ0": 0.6,
    "THJ4": 1.15, "THJ3": 0.8, "THJ1": 0.084,
}  # fmt: skip
#: Half-width (rad) of each actuator's control range around its grasp target. A target past a
#: joint's limit presses the joint against that limit.
CONTROL_HALF_RANGE = 0.25

#: Seconds during which the pencil is held in place while the fingers close on it, then
#: seconds of free settling, when the environment is built (:func:`settled_state`).
CLOSING_TIME, SETTLE_TIME = 0.5, 1.0

#: Control steps per stroke: the stroke is periodic, one period per 100-step episode (Table 1).
STROKE_STEPS = 100
#: Target points shown after the current one in the observation (``upcoming_targets``).
PREVIEW_STEPS = HandwritingReward.preview_steps
#: The fixed stroke: a figure of eight (lemniscate of Gerono) of these half-widths (m) across
#: (``x``) and along (``y``) the hand, drawn once per period from the pencil's rest point.
FIGURE_EIGHT_HALF_WIDTHS = (0.015, 0.01)
#: Random strokes: harmonics of the period used, and the largest distance (m) from the start
#: point, drawn per episode from ``U(RANDOM_MIN_RADIUS, RANDOM_MAX_RADIUS)``.
RANDOM_HARMONICS = 3
RANDOM_MIN_RADIUS, RANDOM_MAX_RADIUS = 0.01, 0.02
#: The ``trajectory`` option's values.
TRAJECTORIES = ("fixed", "random")

#: The camera that shows the task (camera 0: behind the hand on the thumb's side, aimed at the
#: paper's centre; it shows the pinch, the tip and the target) and one looking straight down on
#: the paper.
CAMERA, TOP_CAMERA = "handwriting", "paper_top"
_CAMERA_POS = (-0.15, -0.3, 0.2)
_TOP_CAMERA_POS = (*PAPER_CENTRE, 0.35)
_MARKER_RADIUS = 0.003


def figure_eight(steps: np.ndarray) -> np.ndarray:
    """The fixed stroke's offsets (m, paper ``x, y``) from its start, shape ``[*steps.shape, 2]``.

    A lemniscate of Gerono, one loop per :data:`STROKE_STEPS` steps, starting (and ending) at
    the crossing point: ``(a sin(phi), b sin(2 phi))`` with ``phi = 2 pi step / 100`` and the
    half-widths ``(a, b)`` of :data:`FIGURE_EIGHT_HALF_WIDTHS`.

    Examples:
        >>> figure_eight(np.array([0, 25, 100])).round(3)
        array([[ 0.   ,  0.   ],
               [ 0.015,  0.   ],
               [-0.   , -0.   ]])
    """
    phase = 2.0 * math.pi * np.asarray(steps, dtype=np.float64) / STROKE_STEPS
    half_x, half_y = FIGURE_EIGHT_HALF_WIDTHS
    return np.stack([half_x * np.sin(phase), half_y * np.sin(2.0 * phase)], axis=-1)


def random_stroke_coefficients(random: np.random.RandomState) -> np.ndarray:
    """Fourier coefficients of a random smooth closed stroke, shape ``[RANDOM_HARMONICS, 2, 2]``.

    Harmonic ``h`` (1-based) gets cosine and sine coefficient vectors drawn from
    ``N(0, 1 / h^2)`` (higher harmonics are weaker, so strokes are smooth); the stroke is then
    scaled so that its farthest point lies ``U(0.01, 0.02)`` m from its start. Row ``[h - 1]``
    holds ``[cosine_xy, sine_xy]``; see :func:`fourier_stroke`.
    """
    scales = 1.0 / np.arange(1, RANDOM_HARMONICS + 1)
    coefficients = random.normal(size=(RANDOM_HARMONICS, 2, 2)) * scales[:, None, None]
    farthest = np.linalg.norm(fourier_stroke(coefficients, np.arange(STROKE_STEPS)), axis=-1).max()
    radius = random.uniform(RANDOM_MIN_RADIUS, RANDOM_MAX_RADIUS)
    return coefficients * (radius / max(farthest, 1e-9))


def fourier_stroke(coefficients: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """A closed stroke's offsets (m) from its start, shape ``[*steps.shape, 2]``.

    ``sum_h c_h (cos(h phi) - 1) + s_h sin(h phi)`` with ``phi = 2 pi step / 100``: periodic
    in the step with period :data:`STROKE_STEPS`, and ``0`` at step 0.

    Args:
        coefficients (np.ndarray): ``[H, 2, 2]``, row ``h - 1`` holding ``[c_h, s_h]``.
        steps (np.ndarray): integer control steps, any shape.

    Examples:
        >>> coefficients = np.zeros((1, 2, 2))
        >>> coefficients[0, 1] = (0.01, 0.0)  # one sine along x
        >>> fourier_stroke(coefficients, np.array([0, 25])).round(3)
        array([[0.  , 0.  ],
               [0.01, 0.  ]])
    """
    harmonics = np.arange(1, coefficients.shape[0] + 1)
    phase = 2.0 * math.pi * np.asarray(steps, dtype=np.float64)[..., None] / STROKE_STEPS
    cosines = np.cos(harmonics * phase)[..., None] - 1.0
    sines = np.sin(harmonics * phase)[..., None]
    return (cosines * coefficients[:, 0] + sines * coefficients[:, 1]).sum(-2)


def check_trajectory(trajectory: str) -> None:
    """Raise a ``ValueError`` naming the accepted values if ``trajectory`` is not one."""
    if trajectory not in TRAJECTORIES:
        raise ValueError(
            f"Unknown trajectory {trajectory!r}; accepted values are {list(TRAJECTORIES)}."
        )


def _set_forearm_pose(spec: mujoco.MjSpec) -> None:
    forearm = spec.body("forearm")
    forearm.pos = list(FOREARM_POS)
    forearm.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    forearm.quat = list(FOREARM_QUAT)


def _centre_control_ranges(spec: mujoco.MjSpec) -> None:
    """Set each actuator's range to its grasp target +- :data:`CONTROL_HALF_RANGE`."""
    for joint in HAND_JOINTS:
        centre = GRASP_TARGETS[joint]
        spec.actuator(f"A_{joint}").ctrlrange = [
            centre - CONTROL_HALF_RANGE,
            centre + CONTROL_HALF_RANGE,
        ]


def _add_paper(spec: mujoco.MjSpec) -> None:
    paper = spec.worldbody.add_body(name="paper", pos=[*PAPER_CENTRE, PAPER_TOP / 2])
    paper.add_geom(
        name="paper",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[PAPER_HALF_SIDE, PAPER_HALF_SIDE, PAPER_TOP / 2],
        rgba=[0.97, 0.97, 0.94, 1.0],
        friction=[PAPER_FRICTION, 0.005, 0.0001],
        solref=list(PAPER_SOLREF),
    )
    marker = spec.worldbody.add_body(name="target", pos=[*PAPER_CENTRE, PAPER_TOP], mocap=True)
    marker.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[_MARKER_RADIUS, 0.0005, 0.0],
        rgba=[0.9, 0.1, 0.1, 1.0],
        contype=0,
        conaffinity=0,
    )


def _add_pencil(spec: mujoco.MjSpec) -> None:
    pencil = spec.worldbody.add_body(name="pencil")
    pencil.add_freejoint(name="pencil")
    shaft_bottom = LEAD_LENGTH + SHAFT_RADIUS
    pencil.add_geom(
        name="pencil_shaft",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0.0, 0.0, shaft_bottom, 0.0, 0.0, LEAD_LENGTH + SHAFT_LENGTH - SHAFT_RADIUS],
        size=[SHAFT_RADIUS, 0.0, 0.0],
        density=PENCIL_DENSITY,
        condim=4,
        rgba=[0.95, 0.75, 0.1, 1.0],
    )
    pencil.add_geom(
        name="pencil_lead",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0.0, 0.0, 0.0, 0.0, 0.0, shaft_bottom],
        size=[LEAD_RADIUS, 0.0, 0.0],
        density=PENCIL_DENSITY,
        friction=[PAPER_FRICTION, 0.005, 0.0001],
        solref=list(PAPER_SOLREF),
        rgba=[0.2, 0.2, 0.2, 1.0],
    )
    pencil.add_site(name="pencil_tip", pos=[0.0, 0.0, 0.0], size=[LEAD_RADIUS, 0.0, 0.0])


def _replace_cameras(spec: mujoco.MjSpec) -> None:
    """Drop the pen scene's cameras (they frame the palm-up hand) and add this task's two."""
    for camera in list(spec.worldbody.cameras):
        spec.delete(camera)
    camera = spec.worldbody.add_camera(name=CAMERA, pos=list(_CAMERA_POS))
    camera.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
    camera.targetbody = "paper"
    spec.worldbody.add_camera(name=TOP_CAMERA, pos=list(_TOP_CAMERA_POS), quat=[1, 0, 0, 0])


def handwriting_scene_spec() -> mujoco.MjSpec:
    """The palm-down Adroit hand above the paper, with the pencil, the target marker (a red
    disc on the paper, visual only) and the task's cameras; control ranges centred on the
    grasp."""
    spec = hand_scene_spec()
    _set_forearm_pose(spec)
    _centre_control_ranges(spec)
    _add_paper(spec)
    _add_pencil(spec)
    _replace_cameras(spec)
    return spec


def _set_hand(physics, angles: dict[str, float]) -> None:
    physics.named.data.qpos[list(angles)] = list(angles.values())


def _pinched_pencil_pose(physics) -> tuple[np.ndarray, np.ndarray]:
    """The pencil's pose (position, quaternion) between thumb and index at the pre-shape.

    Its axis passes through the midpoint of the closest points of the thumb's and the index
    finger's distal capsules, leans :data:`GRASP_LEAN` from vertical away from the reward's
    forward direction, and its tip touches the paper. ``physics`` must be at the pre-shape.
    """
    model, data = physics.model.ptr, physics.data.ptr
    points = np.zeros(6)
    mujoco.mj_geomDistance(
        model, data, model.geom("C_thdistal").id, model.geom("C_ffdistal").id, 0.1, points
    )
    pinch = 0.5 * (points[:3] + points[3:])
    backward = -np.asarray(HandwritingReward.forward_direction)
    axis = math.sin(GRASP_LEAN) * backward + math.cos(GRASP_LEAN) * np.array([0.0, 0.0, 1.0])
    tip_height = PAPER_TOP + LEAD_RADIUS
    tip = pinch - (pinch[2] - tip_height) / axis[2] * axis
    quaternion = np.zeros(4)
    mujoco.mju_quatZ2Vec(quaternion, axis)
    return tip, quaternion


def settled_state(physics) -> np.ndarray:
    """The rest state: the pencil pinched between thumb and index, its tip on the paper.

    The hand is set to :data:`GRASP_PRESHAPE` and the pencil placed by
    :func:`_pinched_pencil_pose`; with the targets :data:`GRASP_TARGETS` (the zero action),
    the pencil is held in place for :data:`CLOSING_TIME` seconds while the fingers close on
    it, then released for :data:`SETTLE_TIME` seconds. Returns ``qpos`` (shape ``[nq]``);
    ``physics`` is left in that state.
    """
    with physics.reset_context():
        _set_hand(physics, GRASP_PRESHAPE)
    held = np.concatenate(_pinched_pencil_pose(physics))
    physics.set_control(physics.model.actuator_ctrlrange.mean(axis=1))
    for _ in range(int(round(CLOSING_TIME / physics.timestep()))):
        _place_pencil(physics, held)
        physics.step()
    _place_pencil(physics, held)
    for _ in range(int(round(SETTLE_TIME / physics.timestep()))):
        physics.step()
    return physics.data.qpos.copy()


def _place_pencil(physics, pose: np.ndarray) -> None:
    """Put the pencil at ``pose`` (position and quaternion, shape ``[7]``), at rest."""
    physics.named.data.qpos["pencil"] = pose
    physics.named.data.qvel["pencil"] = 0.0


def tip_position(physics) -> np.ndarray:
    """The pencil tip's writing point (m, paper frame), shape ``[3]``.

    The lowest point of the lead's round end: its centre's ``x, y`` relative to
    :data:`PAPER_CENTRE`, and its height above the paper's surface (``0`` when the tip
    touches the paper, whatever the pencil's tilt).
    """
    centre = physics.named.data.site_xpos["pencil_tip"]
    return np.array(
        [
            centre[0] - PAPER_CENTRE[0],
            centre[1] - PAPER_CENTRE[1],
            centre[2] - LEAD_RADIUS - PAPER_TOP,
        ]
    )


def tip_velocities(physics) -> tuple[np.ndarray, np.ndarray]:
    """The tip's linear velocity (m/s) and the pencil's angular velocity (rad/s), world frame."""
    velocity = np.zeros(6)
    mujoco.mj_objectVelocity(
        physics.model.ptr,
        physics.data.ptr,
        mujoco.mjtObj.mjOBJ_SITE,
        physics.model.name2id("pencil_tip", "site"),
        velocity,
        0,
    )
    return velocity[3:], velocity[:3]


class Handwriting(PDDMTask):
    """Make the pencil's tip follow a stroke on the paper (observation 48, action 24).

    Every episode starts from the same rest state (the settled grasp, tip on the paper). The
    stroke starts at the tip's rest point and has :data:`STROKE_STEPS` points, one per control
    step, repeated periodically for longer episodes: the figure of eight of
    :func:`figure_eight` (``trajectory="fixed"``) or a random smooth closed stroke drawn from
    ``self.random`` at every reset (``trajectory="random"``, :func:`random_stroke_coefficients`).
    The observation after step ``t`` holds stroke point ``t`` (the reward's target) and the
    :data:`PREVIEW_STEPS` points after it.

    Args:
        rest_qpos (np.ndarray): the rest state of :func:`settled_state`, shape ``[nq]``.
        start_xy (np.ndarray): the tip's rest point (m, paper frame), shape ``[2]``.
        trajectory (str): ``"fixed"`` or ``"random"``. Defaults to ``"fixed"``.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Keyword Args:
        max_joint_speed (float or None): the targets' rate limit (rad/s, see
            :class:`~pddm_torchrl.tasks.base.PDDMTask`); ``None`` (the default) sets none.

    Examples:
        >>> import numpy as np
        >>> env = load(trajectory="fixed", random=0)
        >>> observation = env.reset().observation
        >>> bool(np.allclose(observation["target"], observation["tip_position"][:2], atol=1e-3))
        True
        >>> observation = env.step(np.zeros(24)).observation
        >>> bool(np.allclose(observation["target"], env.task.stroke[1]))
        True
    """

    def __init__(
        self,
        rest_qpos: np.ndarray,
        start_xy: np.ndarray,
        trajectory: str = "fixed",
        random=None,
        *,
        max_joint_speed: float | None = None,
    ):
        check_trajectory(trajectory)
        super().__init__(HandwritingReward(), random=random, max_joint_speed=max_joint_speed)
        self.rest_qpos = np.array(rest_qpos, dtype=np.float64)
        self.start_xy = np.array(start_xy, dtype=np.float64)
        self.trajectory = trajectory
        self.stroke = self.start_xy + figure_eight(np.arange(STROKE_STEPS))

    def stroke_points(self, first: int, count: int) -> np.ndarray:
        """Stroke points ``first`` to ``first + count - 1`` (m, paper frame), ``[count, 2]``."""
        return self.stroke[np.arange(first, first + count) % STROKE_STEPS]

    def sample_episode(self, physics) -> None:
        """The rest state, and the episode's stroke (random strokes drawn from ``self.random``)."""
        physics.data.qpos[:] = self.rest_qpos
        physics.data.qvel[:] = 0.0
        if self.trajectory == "random":
            offsets = fourier_stroke(
                random_stroke_coefficients(self.random), np.arange(STROKE_STEPS)
            )
            self.stroke = self.start_xy + offsets

    def update_goal(self, physics) -> None:
        """Move the target marker to stroke point :attr:`step_count`."""
        target = self.stroke_points(self.step_count, 1)[0] + PAPER_CENTRE
        physics.named.data.mocap_pos["target"] = (*target, PAPER_TOP)

    def observation_pieces(self, physics) -> list[np.ndarray]:
        """Hand qpos (24), tip (3), pencil axis (3), tip and angular velocities (3 + 3), the
        target (2) and the next :data:`PREVIEW_STEPS` stroke points (10)."""
        tip_velocity, angular_velocity = tip_velocities(physics)
        axis = physics.named.data.xmat["pencil"].reshape(3, 3)[:, 2]
        return [
            physics.named.data.qpos[list(HAND_JOINTS)],
            tip_position(physics),
            axis,
            tip_velocity,
            angular_velocity,
            self.stroke_points(self.step_count, 1),
            self.stroke_points(self.step_count + 1, PREVIEW_STEPS),
        ]


def load(
    *, trajectory: str = "fixed", max_joint_speed: float | None = MAX_JOINT_SPEED, random=None
) -> control.Environment:
    """The handwriting dm_control environment (control timestep 0.1 s, Table 2).

    Keyword Args:
        trajectory (str): ``"fixed"`` (the figure of eight, the paper's variant (a)) or
            ``"random"`` (a new random smooth stroke every episode, variant (b)'s training
            task). Defaults to ``"fixed"``.
        max_joint_speed (float or None): every control step keeps each joint's position
            target within ``max_joint_speed * 0.1`` rad of the joint (rad/s, a positive finite
            number). Defaults to 3, the hand's bound in the original code's cube and Baoding
            tasks (0.3 rad per step); ``None`` switches the limit off.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Examples:
        >>> env = load(trajectory="random", random=0)
        >>> env.control_timestep()
        0.1
        >>> sum(v.size for v in env.reset().observation.values())
        48
    """
    check_trajectory(trajectory)
    physics = physics_from_spec(handwriting_scene_spec())
    rest_qpos = settled_state(physics)
    task = Handwriting(
        rest_qpos,
        tip_position(physics)[:2],
        trajectory=trajectory,
        random=random,
        max_joint_speed=max_joint_speed,
    )
    return make_control_environment(physics, task, CONTROL_TIMESTEP)


#: The reward module of this task.
REWARD = HandwritingReward
