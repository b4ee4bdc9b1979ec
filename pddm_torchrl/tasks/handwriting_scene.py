"""The handwriting scene, built with MjSpec: the 24-DoF Adroit hand, palm down above a sheet
of paper, pinching a pencil between the thumb and the index finger.

The paper gives no model for this task (the original code has none): this scene is designed
from the paper's text, and every choice is documented in ``docs/tasks.md``. The Adroit hand
(:func:`~pddm_torchrl.tasks.adroit.hand_scene_spec`) is turned palm down and fixed above the
paper; the forearm does not move, so writing is done by the wrist and the fingers, all 24
actuators stay.

World frame: ``x`` across the hand (the thumb is on the ``-x`` side), ``y`` along the fingers,
``z`` up. Positions in the *paper frame* are in world axes, origin at the centre of the paper's
top surface (:data:`PAPER_CENTRE`, :data:`PAPER_TOP`).

The grasp is pre-shaped: the finger and thumb angles :data:`GRASP_PRESHAPE` and
:data:`GRASP_TARGETS` were found offline (the thumb's by a least-squares fit that puts the
thumb's and the index finger's distal pads a pencil's width apart) and are hard-coded here;
:func:`settled_state` then closes the fingers on the pencil and lets the grasp settle in
simulation. The actuators' control ranges are centred on :data:`GRASP_TARGETS`, so the zero
action holds the pencil.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from pddm_torchrl.rewards import HandwritingReward
from pddm_torchrl.tasks.adroit import HAND_JOINTS, hand_scene_spec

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

#: The camera that shows the task (camera 0: behind the hand on the thumb's side, aimed at the
#: paper's centre; it shows the pinch, the tip and the target) and one looking straight down on
#: the paper.
CAMERA, TOP_CAMERA = "handwriting", "paper_top"
_CAMERA_POS = (-0.15, -0.3, 0.2)
_TOP_CAMERA_POS = (*PAPER_CENTRE, 0.35)
_MARKER_RADIUS = 0.003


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
