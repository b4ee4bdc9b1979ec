"""The 24-DoF Adroit hand (Shadow Hand kinematics, V. Kumar) from gymnasium-robotics.

The model files are read from the installed ``gymnasium-robotics`` package (located without
importing it, which would register Gymnasium environments), never copied into this project.
Task scenes start from the package's ``adroit_pen.xml`` scene with its pen (``Object``),
its goal pen (``target``) and their site removed, and add their own bodies with
``mujoco.MjSpec``. The two wrist actuators get the original PDDM code's position gain
(:data:`WRIST_KP`); the fingers' gain 1 is the same in both models.
"""

from __future__ import annotations

import importlib.util
import pathlib

import mujoco

from pddm_torchrl.tasks.base import look_at_quaternion

#: The hand's 24 joints in model order; each has a position actuator named ``A_<joint>``.
HAND_JOINTS = (
    "WRJ1", "WRJ0",
    "FFJ3", "FFJ2", "FFJ1", "FFJ0",
    "MFJ3", "MFJ2", "MFJ1", "MFJ0",
    "RFJ3", "RFJ2", "RFJ1", "RFJ0",
    "LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0",
    "THJ4", "THJ3", "THJ2", "THJ1", "THJ0",
)  # fmt: skip


#: The wrist actuators and their position gain (N m / rad) in the original PDDM code's hand
#: model (gymnasium-robotics' Adroit uses 10).
WRIST_ACTUATORS = ("A_WRJ1", "A_WRJ0")
WRIST_KP = 5.0
#: The fastest (rad/s) a hand joint's position target may lead the joint: the original code's
#: velocity bound of the cube and Baoding tasks (the ``max_joint_speed`` default).
MAX_JOINT_SPEED = 3.0


def adroit_asset_dir() -> pathlib.Path:
    """The ``adroit_hand`` asset folder of the installed gymnasium-robotics package."""
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or not found.submodule_search_locations:
        raise ImportError(
            "gymnasium-robotics is not installed; it provides the Adroit hand model "
            "(pip install gymnasium-robotics)."
        )
    folder = pathlib.Path(found.submodule_search_locations[0]) / "envs/assets/adroit_hand"
    if not (folder / "adroit_pen.xml").is_file():
        raise FileNotFoundError(f"No adroit_pen.xml in {folder}: unexpected gymnasium-robotics.")
    return folder


def hand_scene_spec() -> mujoco.MjSpec:
    """The Adroit hand on its forearm with the table, lights and cameras, and no object.

    The palm faces up; the pen scene placed its object at about ``(0, -0.2, 0.25)`` (world
    frame), just above the palm. The wrist actuators' gain is :data:`WRIST_KP`. Compile it
    after adding task bodies.

    Examples:
        >>> model = hand_scene_spec().compile()
        >>> model.actuator("A_WRJ0").gainprm[0], model.actuator("A_WRJ0").biasprm[1]
        (np.float64(5.0), np.float64(-5.0))
    """
    spec = mujoco.MjSpec.from_file(str(adroit_asset_dir() / "adroit_pen.xml"))
    for name in ("Object", "target"):
        spec.delete(spec.body(name))
    spec.delete(spec.site("eps_ball"))
    for name in WRIST_ACTUATORS:
        actuator = spec.actuator(name)
        actuator.gainprm[0] = WRIST_KP
        actuator.biasprm[1] = -WRIST_KP
    return spec


def aim_first_camera(spec: mujoco.MjSpec, name: str, position, target) -> None:
    """Turn the scene's camera 0 (its ``"fixed"`` camera) into the task camera ``name``.

    Camera 0 is what ``make_env(..., from_pixels=True)`` renders by default; it is moved to
    ``position`` and aimed (level) at ``target``. The scene's other cameras are kept.
    """
    camera = spec.worldbody.cameras[0]
    camera.name = name
    camera.pos = list(position)
    camera.quat = look_at_quaternion(position, target).tolist()
