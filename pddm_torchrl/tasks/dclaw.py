"""The 9-DoF D'Claw (three fingers, three joints each) over a 3-spoke valve, built with MjSpec.

No installable package ships a D'Claw that loads in current MuJoCo, so the model is authored
here. Its numbers (metres, radians, kilograms) follow ROBEL's published D'Claw model (Ahn et
al., 2019): a round plate hung upside down above the station, three fingers on a 0.06 m circle
120 degrees apart, each with an abduction joint and two flexion joints driven by position
actuators (kp 2), and a valve on a damped vertical hinge. Links are Dynamixel-sized boxes and
the fingertips are capsules; ``docs/tasks.md`` (section ``valve``) lists every number.

Each finger has its own frame: ``z`` up, ``y`` pointing radially inward (towards the valve
axis) and ``x`` tangential. The abduction joint turns about ``y`` (the finger swings
sideways, tangentially) and the flexion joints turn about ``x``; positive flexion curls the
fingertip inward, towards the valve axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco

from pddm_torchrl.tasks.base import look_at_quaternion

#: Physics timestep (s) of the D'Claw model.
TIMESTEP = 0.0025

#: Height of the underside of the claw's base plate above the station floor.
PLATE_HEIGHT = 0.335
PLATE_RADIUS = 0.075
PLATE_HALF_THICKNESS = 0.005

#: Finger base positions (x, y) on the plate, on a 0.06 m circle at -60, 60 and 180 degrees.
FINGER_BASES = ((0.03, -0.052), (0.03, 0.052), (-0.06, 0.0))

#: Distance of joint 0 below the plate, link lengths joint 0 -> 1 and joint 1 -> 2.
JOINT0_DEPTH = 0.014
LINK0_LENGTH = 0.0675
LINK1_LENGTH = 0.068
#: Fingertip capsule (radius, half-length, centre past joint 2) and the tip site past joint 2.
FINGERTIP_RADIUS = 0.011
FINGERTIP_HALF_LENGTH = 0.02
FINGERTIP_CENTRE = 0.053
TIP_SITE_DEPTH = 0.076
#: Dynamixel motor segment: box size (tangential, radial, along the finger) and mass.
MOTOR_SIZE = (0.035, 0.03, 0.048)
MOTOR_MASS = 0.093

#: Joint ranges: abduction (joint 0) and flexion (joints 1 and 2).
ABDUCTION_RANGE = (-0.45, 1.35)
FLEXION_RANGE = (-2.0, 2.0)
JOINT_DAMPING = 0.1
JOINT_ARMATURE = 0.001
#: Position actuators: gain and control ranges (abduction, flexion).
ACTUATOR_KP = 2.0
#: The fastest (rad/s) a joint's position target may lead the joint: the original PDDM code's
#: D'Claw velocity bound (the valve's ``max_joint_speed`` default).
MAX_JOINT_SPEED = 5.0
ABDUCTION_CTRLRANGE = (-0.48, 0.48)
FLEXION_CTRLRANGE = (-1.57, 1.57)

#: Contact softness (MuJoCo solref: time constant s, damping ratio) of every geom: stiffer
#: than MuJoCo's default 0.02 s, for hard plastic parts (fingertips sink about 3 mm into a
#: spoke instead of 7 mm).
CONTACT_SOLREF = (0.01, 1.0)

#: Valve: hinge height above the floor, hinge damping, hub and spoke geometry.
VALVE_HEIGHT = 0.048
VALVE_DAMPING = 0.1
HUB_RADIUS = 0.02
SPOKE_RADIUS = 0.021
SPOKE_HALF_LENGTH = 0.035
SPOKE_CENTRE = 0.038
SPOKE_HEIGHT = 0.054
SPOKE_ANGLES = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)

#: The claw's nine joints in model order: finger ``i`` has ``F{i}J0`` (abduction),
#: ``F{i}J1`` and ``F{i}J2`` (flexion); actuator ``A_<joint>`` drives joint ``<joint>``.
CLAW_JOINTS = tuple(f"F{finger}J{joint}" for finger in range(3) for joint in range(3))
VALVE_JOINT = "valve_hinge"
#: The mocap body whose orientation shows the goal angle (visual only).
GOAL_MARKER = "goal_marker"
#: The camera that shows the task (camera 0): from the side, a little above the valve,
#: framing the whole claw. Eye and target points in world coordinates.
CAMERA = "oblique"
CAMERA_EYE = (0.42, -0.42, 0.36)
CAMERA_TARGET = (0.0, 0.0, 0.19)

# Collision filtering (contype, conaffinity): finger geoms touch valve geoms, not each other.
_FINGER_COLLISION, _VALVE_COLLISION, _NO_COLLISION = (1, 0), (0, 1), (0, 0)

_METAL = (0.25, 0.25, 0.28, 1.0)
_FINGERTIP = (0.9, 0.9, 0.85, 1.0)
_VALVE = (0.85, 0.45, 0.15, 1.0)
_MARKED_SPOKE = (0.15, 0.35, 0.85, 1.0)
_GOAL = (0.1, 0.8, 0.2, 0.6)


def z_rotation(angle: float) -> list[float]:
    """The quaternion ``[w, x, y, z]`` of a rotation by ``angle`` radians about ``z``."""
    return [math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0)]


def _set_collision(geoms: Sequence[mujoco.MjsGeom], bits: tuple[int, int]) -> None:
    for geom in geoms:
        geom.contype, geom.conaffinity = bits


def _add_station(spec: mujoco.MjSpec) -> None:
    """Floor, lights, the plate's post (all visual only) and the task camera."""
    world = spec.worldbody
    textures = (
        ("sky", "SKYBOX", "GRADIENT", [0.6, 0.7, 0.8], [0.1, 0.1, 0.15]),
        ("grid", "2D", "CHECKER", [0.55, 0.6, 0.65], [0.45, 0.5, 0.55]),
    )
    for name, kind, pattern, rgb1, rgb2 in textures:
        spec.add_texture(
            name=name,
            type=getattr(mujoco.mjtTexture, f"mjTEXTURE_{kind}"),
            builtin=getattr(mujoco.mjtBuiltin, f"mjBUILTIN_{pattern}"),
            rgb1=rgb1,
            rgb2=rgb2,
            width=256,
            height=256,
        )
    material = spec.add_material(name="grid", texrepeat=[8, 8])
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    floor = world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01], material="grid"
    )
    post = world.add_geom(
        name="post",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.01, 0.01, (PLATE_HEIGHT + 2 * PLATE_HALF_THICKNESS) / 2],
        pos=[-0.16, 0.0, (PLATE_HEIGHT + 2 * PLATE_HALF_THICKNESS) / 2],
        rgba=_METAL,
    )
    arm = world.add_geom(
        name="arm",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.05, 0.01, PLATE_HALF_THICKNESS],
        pos=[-0.11, 0.0, PLATE_HEIGHT + PLATE_HALF_THICKNESS],
        rgba=_METAL,
    )
    _set_collision([floor, post, arm], _NO_COLLISION)
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    world.add_light(pos=[0.3, -0.3, 0.8], dir=[-0.3, 0.3, -0.8], diffuse=[0.5, 0.5, 0.5])
    world.add_camera(
        name=CAMERA,
        pos=CAMERA_EYE,
        quat=look_at_quaternion(CAMERA_EYE, CAMERA_TARGET).tolist(),
        fovy=45.0,
    )


def _motor(body: mujoco.MjsBody, name: str, centre_depth: float) -> None:
    """A Dynamixel-sized motor box hanging ``centre_depth`` below ``body``'s origin."""
    half = [size / 2 for size in MOTOR_SIZE]
    geom = body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=half,
        pos=[0.0, 0.0, -centre_depth],
        mass=MOTOR_MASS,
        rgba=_METAL,
    )
    _set_collision([geom], _FINGER_COLLISION)


def _hinge(body: mujoco.MjsBody, name: str, axis: list[float], limits: tuple[float, float]) -> None:
    body.add_joint(
        name=name,
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=axis,
        range=list(limits),
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=JOINT_DAMPING,
        armature=JOINT_ARMATURE,
    )


def _add_finger(plate: mujoco.MjsBody, finger: int) -> None:
    """Finger ``finger``: a fixed base motor, three hinged links and a capsule fingertip."""
    x, y = FINGER_BASES[finger]
    # rotate the finger frame so that its y axis points from the base towards the valve axis
    base = plate.add_body(
        name=f"F{finger}_base", pos=[x, y, 0.0], quat=z_rotation(math.atan2(y, x) + math.pi / 2)
    )
    _motor(base, f"F{finger}_motor0", JOINT0_DEPTH)
    link0 = base.add_body(name=f"F{finger}_link0", pos=[0.0, 0.0, -JOINT0_DEPTH])
    _hinge(link0, f"F{finger}J0", [0.0, 1.0, 0.0], ABDUCTION_RANGE)
    _motor(link0, f"F{finger}_motor1", LINK0_LENGTH / 2)
    link1 = link0.add_body(name=f"F{finger}_link1", pos=[0.0, 0.0, -LINK0_LENGTH])
    _hinge(link1, f"F{finger}J1", [1.0, 0.0, 0.0], FLEXION_RANGE)
    _motor(link1, f"F{finger}_motor2", LINK1_LENGTH / 2)
    link2 = link1.add_body(name=f"F{finger}_link2", pos=[0.0, 0.0, -LINK1_LENGTH])
    _hinge(link2, f"F{finger}J2", [1.0, 0.0, 0.0], FLEXION_RANGE)
    # a thinner bracket joins joint 2 to the fingertip capsule
    bracket_length = FINGERTIP_CENTRE - FINGERTIP_HALF_LENGTH
    bracket = link2.add_geom(
        name=f"F{finger}_bracket",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0.0, 0.0, 0.0, 0.0, 0.0, -bracket_length],
        size=[0.8 * FINGERTIP_RADIUS, 0.0, 0.0],
        rgba=_METAL,
    )
    tip = link2.add_geom(
        name=f"F{finger}_fingertip",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0, 0, -bracket_length, 0, 0, -(FINGERTIP_CENTRE + FINGERTIP_HALF_LENGTH)],
        size=[FINGERTIP_RADIUS, 0.0, 0.0],
        rgba=_FINGERTIP,
    )
    _set_collision([bracket, tip], _FINGER_COLLISION)
    link2.add_site(name=f"F{finger}_tip", pos=[0.0, 0.0, -TIP_SITE_DEPTH], size=[0.004, 0, 0])


def _add_claw(spec: mujoco.MjSpec) -> None:
    """The base plate (its underside ``PLATE_HEIGHT`` above the floor) and three fingers."""
    plate = spec.worldbody.add_body(name="plate", pos=[0.0, 0.0, PLATE_HEIGHT])
    geom = plate.add_geom(
        name="plate",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[PLATE_RADIUS, PLATE_HALF_THICKNESS, 0.0],
        pos=[0.0, 0.0, PLATE_HALF_THICKNESS],
        rgba=_METAL,
    )
    _set_collision([geom], _NO_COLLISION)
    for finger in range(len(FINGER_BASES)):
        _add_finger(plate, finger)


def _add_actuators(spec: mujoco.MjSpec) -> None:
    """One position actuator (kp 2) per claw joint, in :data:`CLAW_JOINTS` order."""
    for joint in CLAW_JOINTS:
        actuator = spec.add_actuator(
            name=f"A_{joint}",
            target=joint,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrlrange=list(ABDUCTION_CTRLRANGE if joint.endswith("J0") else FLEXION_CTRLRANGE),
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
        actuator.set_to_position(kp=ACTUATOR_KP)


def _add_valve(spec: mujoco.MjSpec) -> None:
    """The valve (hub and three spokes on a damped vertical hinge) and the goal marker."""
    valve = spec.worldbody.add_body(name="valve", pos=[0.0, 0.0, VALVE_HEIGHT])
    valve.add_joint(
        name=VALVE_JOINT, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], damping=VALVE_DAMPING
    )
    top = SPOKE_HEIGHT + SPOKE_RADIUS
    inner, outer = SPOKE_CENTRE - SPOKE_HALF_LENGTH, SPOKE_CENTRE + SPOKE_HALF_LENGTH
    geoms = [
        valve.add_geom(
            name="valve_hub",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[HUB_RADIUS, top / 2, 0.0],
            pos=[0.0, 0.0, top / 2],
            rgba=_VALVE,
        )
    ]
    for index, angle in enumerate(SPOKE_ANGLES):
        c, s = math.cos(angle), math.sin(angle)
        geoms.append(
            valve.add_geom(
                name=f"valve_spoke{index}",
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[inner * c, inner * s, SPOKE_HEIGHT, outer * c, outer * s, SPOKE_HEIGHT],
                size=[SPOKE_RADIUS, 0.0, 0.0],
                rgba=_MARKED_SPOKE if index == 0 else _VALVE,
            )
        )
    _set_collision(geoms, _VALVE_COLLISION)
    stand = spec.worldbody.add_geom(
        name="valve_stand",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[1.5 * HUB_RADIUS, VALVE_HEIGHT / 2, 0.0],
        pos=[0.0, 0.0, VALVE_HEIGHT / 2],
        rgba=_METAL,
    )
    # the goal arrow lies just above the spokes, from the valve axis outward
    marker_height = top + 0.008
    marker = spec.worldbody.add_body(name=GOAL_MARKER, pos=[0.0, 0.0, VALVE_HEIGHT], mocap=True)
    arrow = marker.add_geom(
        name="goal_arrow",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0.0, 0.0, marker_height, outer + 0.03, 0.0, marker_height],
        size=[0.006, 0.0, 0.0],
        rgba=_GOAL,
    )
    _set_collision([stand, arrow], _NO_COLLISION)


def claw_valve_spec() -> mujoco.MjSpec:
    """The D'Claw over a 3-spoke valve, ready to compile.

    The model has 10 joints (:data:`CLAW_JOINTS`, then :data:`VALVE_JOINT`): ``nq = nv = 10``,
    and 9 position actuators ``A_<joint>`` in :data:`CLAW_JOINTS` order. The valve's spoke 0
    (blue) lies along world ``+x`` at valve angle 0; the mocap body :data:`GOAL_MARKER` (green
    arrow) shows the goal angle; camera 0 (:data:`CAMERA`) frames the task.

    Examples:
        >>> model = claw_valve_spec().compile()
        >>> model.nq, model.nu
        (10, 9)
    """
    spec = mujoco.MjSpec()
    spec.modelname = "dclaw_valve"
    spec.option.timestep = TIMESTEP
    spec.compiler.degree = False  # every angle here is in radians
    spec.default.geom.solref = list(CONTACT_SOLREF)
    _add_station(spec)
    _add_claw(spec)
    _add_valve(spec)
    _add_actuators(spec)
    return spec
