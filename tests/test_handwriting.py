"""The handwriting task: scene, grasp, observation layout, strokes, reward, drops, variants."""

import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from pddm_torchrl.envs import dm_control_env, make_env
from pddm_torchrl.rewards import HANDWRITING_LAYOUT, HandwritingReward
from pddm_torchrl.tasks import handwriting, handwriting_scene
from pddm_torchrl.tasks.adroit import HAND_JOINTS

LAYOUT = HANDWRITING_LAYOUT
REST_AXIS = (-0.433, 0.25, 0.866)  # 30 degrees from vertical, away from `forward`


@pytest.fixture(scope="module")
def fixed_env():
    return handwriting.load(trajectory="fixed", random=0)


@pytest.fixture(scope="module")
def random_env():
    return handwriting.load(trajectory="random", random=0)


def flat(observation) -> np.ndarray:
    return np.concatenate([np.ravel(v) for v in observation.values()])


def observation_at(physics, task) -> np.ndarray:
    """The task's observation of the current physics state (after forward kinematics)."""
    physics.forward()
    return task.flat_observation(physics)


def pencil_pose(physics, position, axis_angle_about_y=0.0):
    """Put the pencil's tip (body origin) at ``position`` (world), tilted about world ``y``."""
    half = axis_angle_about_y / 2
    physics.named.data.qpos["pencil"] = [*position, math.cos(half), 0.0, math.sin(half), 0.0]
    physics.named.data.qvel["pencil"] = 0.0


def observations(**fields) -> torch.Tensor:
    """A batch of one observation: the resting pencil with the given fields overwritten."""
    observation = torch.zeros(1, LAYOUT.dim)
    observation[:, LAYOUT.slice("pencil_axis")] = torch.tensor(REST_AXIS)
    for name, value in fields.items():
        observation[:, LAYOUT.slice(name)] = torch.tensor(value, dtype=torch.float32)
    return observation


# ---- scene and grasp ----


def test_dimensions_and_camera(fixed_env):
    physics = fixed_env.physics
    assert LAYOUT.dim == 48 and physics.model.nu == 24
    assert fixed_env.control_timestep() == pytest.approx(0.1)
    assert physics.model.id2name(0, "camera") == handwriting_scene.CAMERA
    assert physics.model.ptr.body("forearm").dofnum == 0  # the hand's base is fixed


def test_zero_action_holds_the_grasp_targets(fixed_env):
    fixed_env.reset()
    fixed_env.step(np.zeros(24))
    targets = [handwriting_scene.GRASP_TARGETS[joint] for joint in HAND_JOINTS]
    np.testing.assert_allclose(fixed_env.physics.data.ctrl, targets, atol=1e-12)
    low, high = fixed_env.physics.model.actuator_ctrlrange.T
    np.testing.assert_allclose(high - low, 2 * handwriting_scene.CONTROL_HALF_RANGE)


def test_rest_state_is_a_grasp_with_the_tip_on_the_paper(fixed_env):
    observation = flat(fixed_env.reset().observation)
    tip = observation[LAYOUT.slice("tip_position")]
    axis = observation[LAYOUT.slice("pencil_axis")]
    assert abs(tip[2]) < 0.002  # touching the paper
    assert np.abs(tip[:2]).max() < 0.03  # near the paper's centre
    # GRASP_LEAN 30 degrees; the wrist (kp 5, the original code's) sags to about 35
    assert math.degrees(math.acos(axis[2])) == pytest.approx(30.0, abs=6.0)
    model, data = fixed_env.physics.model.ptr, fixed_env.physics.data.ptr
    touching = set()
    for contact in data.contact[: data.ncon]:
        bodies = {model.body(model.geom_bodyid[g]).name for g in (contact.geom1, contact.geom2)}
        if "pencil" in bodies:
            touching |= bodies - {"pencil"}
    assert {"thdistal", "ffdistal", "paper"} <= touching


def test_zero_action_keeps_the_pencil_still(fixed_env):
    rest = flat(fixed_env.reset().observation)
    for _ in range(30):
        step = fixed_env.step(np.zeros(24))
    now = flat(step.observation)
    assert step.discount == 1.0
    tip = LAYOUT.slice("tip_position")
    np.testing.assert_allclose(now[tip], rest[tip], atol=0.003)
    axis, rest_axis = now[LAYOUT.slice("pencil_axis")], rest[LAYOUT.slice("pencil_axis")]
    assert math.degrees(math.acos(np.clip(axis @ rest_axis, -1, 1))) < 5.0


def test_small_random_actions_do_not_drop_the_pencil(fixed_env):
    fixed_env.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        step = fixed_env.step(rng.uniform(-0.2, 0.2, size=24))
        assert step.discount == 1.0
    assert abs(step.observation["tip_position"][2]) < 0.005


# ---- observation layout ----


def test_hand_qpos_slice_holds_the_joint_angles(fixed_env):
    fixed_env.reset()
    physics, task = fixed_env.physics, fixed_env.task
    physics.named.data.qpos["WRJ1"] = 0.123
    physics.named.data.qpos["THJ0"] = -0.456
    hand = observation_at(physics, task)[LAYOUT.slice("hand_qpos")]
    assert hand[HAND_JOINTS.index("WRJ1")] == pytest.approx(0.123)
    assert hand[HAND_JOINTS.index("THJ0")] == pytest.approx(-0.456)


def test_tip_and_axis_slices(fixed_env):
    fixed_env.reset()
    physics, task = fixed_env.physics, fixed_env.task
    paper_x, paper_y = handwriting_scene.PAPER_CENTRE
    tip_height = (
        handwriting_scene.PAPER_TOP + handwriting_scene.LEAD_RADIUS + 0.02
    )  # 2 cm above the paper
    pencil_pose(physics, [paper_x + 0.03, paper_y - 0.01, tip_height], math.radians(40.0))
    observation = observation_at(physics, task)
    np.testing.assert_allclose(
        observation[LAYOUT.slice("tip_position")], [0.03, -0.01, 0.02], atol=1e-9
    )
    np.testing.assert_allclose(
        observation[LAYOUT.slice("pencil_axis")],
        [math.sin(math.radians(40.0)), 0.0, math.cos(math.radians(40.0))],
        atol=1e-9,
    )


def test_velocity_slices(fixed_env):
    fixed_env.reset()
    physics, task = fixed_env.physics, fixed_env.task
    pencil_pose(physics, [0.0, -0.15, 0.1])  # upright: body and world axes coincide
    physics.named.data.qvel["pencil"] = [0.1, -0.2, 0.3, 0.0, 0.0, 0.0]
    observation = observation_at(physics, task)
    np.testing.assert_allclose(observation[LAYOUT.slice("tip_velocity")], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(observation[LAYOUT.slice("pencil_angular_velocity")], 0.0)
    physics.named.data.qvel["pencil"] = [0.0, 0.0, 0.0, 0.0, 0.0, 2.0]  # spin about the axis
    observation = observation_at(physics, task)
    np.testing.assert_allclose(observation[LAYOUT.slice("pencil_angular_velocity")], [0, 0, 2])
    np.testing.assert_allclose(observation[LAYOUT.slice("tip_velocity")], 0.0, atol=1e-12)


def test_target_slices_follow_the_stroke_one_point_a_step(fixed_env):
    task = fixed_env.task
    observation = fixed_env.reset().observation
    for step in range(1, 4):
        observation = fixed_env.step(np.zeros(24)).observation
        np.testing.assert_allclose(observation["target"], task.stroke[step])
        upcoming = observation["upcoming_targets"].reshape(handwriting.PREVIEW_STEPS, 2)
        np.testing.assert_allclose(upcoming, task.stroke[step + 1 : step + 6])
    np.testing.assert_allclose(task.stroke_points(99, 3), task.stroke[[99, 0, 1]])  # periodic


def test_marker_shows_the_target(fixed_env):
    fixed_env.reset()
    observation = fixed_env.step(np.zeros(24)).observation
    marker = fixed_env.physics.named.data.mocap_pos["target"]
    np.testing.assert_allclose(marker[:2] - handwriting_scene.PAPER_CENTRE, observation["target"])


# ---- strokes and variants ----


def test_fixed_stroke_is_the_figure_of_eight_from_the_rest_point(fixed_env):
    rest_tip = fixed_env.reset().observation["tip_position"][:2]
    stroke = fixed_env.task.stroke
    np.testing.assert_allclose(stroke[0], rest_tip, atol=1e-6)
    offsets = stroke - stroke[0]
    half_widths = np.abs(offsets).max(0)
    np.testing.assert_allclose(half_widths, handwriting.FIGURE_EIGHT_HALF_WIDTHS, atol=1e-4)
    fixed_env.reset()
    np.testing.assert_array_equal(fixed_env.task.stroke, stroke)  # the same every episode


def test_random_strokes_are_smooth_bounded_new_each_episode_and_seeded(random_env):
    strokes = []
    for _ in range(3):
        observation = random_env.reset().observation
        stroke = random_env.task.stroke.copy()
        upcoming = observation["upcoming_targets"].reshape(handwriting.PREVIEW_STEPS, 2)
        np.testing.assert_allclose(upcoming, stroke[1:6])  # this episode's stroke at once
        radius = np.linalg.norm(stroke - stroke[0], axis=-1).max()
        assert handwriting.RANDOM_MIN_RADIUS - 1e-9 <= radius <= handwriting.RANDOM_MAX_RADIUS
        step_lengths = np.linalg.norm(np.diff(stroke, axis=0, append=stroke[:1]), axis=-1)
        assert step_lengths.max() < 0.1 * radius * 2 * math.pi  # smooth: no jumps
        strokes.append(stroke)
    assert not np.allclose(strokes[0], strokes[1])
    replay = handwriting.load(trajectory="random", random=0)
    replay.reset()
    np.testing.assert_array_equal(replay.task.stroke, strokes[0])


def test_fourier_stroke_is_closed_and_starts_at_zero():
    coefficients = handwriting.random_stroke_coefficients(np.random.RandomState(3))
    stroke = handwriting.fourier_stroke(coefficients, np.arange(handwriting.STROKE_STEPS + 1))
    np.testing.assert_allclose(stroke[0], 0.0)
    np.testing.assert_allclose(stroke[-1], 0.0, atol=1e-12)


@pytest.mark.parametrize("bad", ["circle", "Fixed", ""])
def test_unknown_trajectory_is_rejected_with_the_accepted_values(bad):
    with pytest.raises(ValueError, match="trajectory.*'fixed'.*'random'"):
        handwriting.load(trajectory=bad)
    with pytest.raises(ValueError, match="trajectory"):
        make_env("handwriting", trajectory=bad)


# ---- reward ----


@pytest.mark.parametrize(
    ("fields", "expected"),
    [
        ({}, 0.0),  # on the target, on the paper, resting lean
        ({"tip_position": [0.03, -0.04, 0.0]}, -100 * 0.05),  # 5 cm off (3-4-5)
        ({"tip_position": [0.01, 0.0, 0.0], "target": [0.01, 0.0]}, 0.0),
        ({"tip_position": [0.0, 0.0, 0.004]}, -20 * 0.004),  # lifted 4 mm
        ({"tip_position": [0.0, 0.0, -0.001]}, -20 * 0.001),  # pressed 1 mm into the paper
        ({"pencil_axis": [0.0, 0.0, 1.0]}, 0.0),  # exactly vertical: not tipping
        ({"pencil_axis": [0.1, -0.05, 0.99]}, -10.0),  # past vertical, forward
        ({"pencil_axis": [-0.5, -0.3, 0.81]}, 0.0),  # leaning sideways, backwards
        ({"tip_position": [0.02, 0.0, 0.01], "pencil_axis": [0.43, -0.25, 0.87]}, -12.2),
    ],
)
def test_reward_values(fields, expected):
    reward, terminated = HandwritingReward().compute(observations(**fields), torch.zeros(24))
    assert reward.item() == pytest.approx(expected, abs=1e-5)
    assert not terminated.item()


@pytest.mark.parametrize(
    "fields",
    [
        {"pencil_axis": [0.0, -0.94, 0.34]},  # 70 degrees from vertical: fallen
        {"tip_position": [0.11, 0.0, 0.0]},  # off the paper
        {"tip_position": [0.0, -0.12, 0.0]},
        {"tip_position": [0.0, 0.0, 0.06]},  # lifted 6 cm: out of the grasp
    ],
)
def test_drops_terminate(fields):
    reward_module = HandwritingReward()
    _, terminated = reward_module.compute(observations(**fields), torch.zeros(24))
    assert terminated.item()


def test_reward_is_batched_over_the_planners_shape():
    reward_module = HandwritingReward()
    imagined = torch.randn(700, 7, 3, LAYOUT.dim, generator=torch.Generator().manual_seed(0))
    reward, terminated = reward_module.compute(imagined, torch.zeros(24))
    assert reward.shape == terminated.shape == (700, 7, 3)
    flat_reward, flat_terminated = reward_module.compute(
        imagined.reshape(-1, LAYOUT.dim), torch.zeros(24)
    )
    torch.testing.assert_close(reward.reshape(-1), flat_reward)
    assert torch.equal(terminated.reshape(-1), flat_terminated)
    assert terminated.any() and not terminated.all()  # random states: some drops, not all


def test_success_thresholds():
    reward_module = HandwritingReward()
    assert reward_module.success(observations(tip_position=[0.009, 0.0, 0.002])).item()
    assert not reward_module.success(observations(tip_position=[0.011, 0.0, 0.0])).item()
    assert not reward_module.success(observations(tip_position=[0.0, 0.0, 0.004])).item()


def test_episode_success_needs_tracking_contact_and_no_drop():
    reward_module = HandwritingReward()
    steps = observations().expand(10, -1).clone()
    good = steps.clone()
    good[:, 24] = 0.005  # 5 mm behind the target all along
    off_track = good.clone()
    off_track[5:, 24] = 0.03  # then 3 cm off for half the episode: mean 1.75 cm
    in_the_air = good.clone()
    in_the_air[:, 26] = 0.004
    episodes = torch.stack([good, off_track, in_the_air, good])
    terminated = torch.zeros(4, 10, 1, dtype=torch.bool)
    terminated[3, -1] = True
    success = reward_module.episode_success(episodes, terminated)
    assert success.tolist() == [True, False, False, False]


# ---- the TorchRL environment ----


def test_drop_terminates_the_torchrl_episode():
    env = make_env("handwriting", seed=0)
    td = env.reset()
    physics = dm_control_env(env).physics
    paper_x, paper_y = handwriting_scene.PAPER_CENTRE
    lying = handwriting_scene.PAPER_TOP + handwriting_scene.SHAFT_RADIUS + 0.001
    pencil_pose(physics, [paper_x + 0.05, paper_y + 0.05, lying], math.pi / 2)
    td["action"] = torch.zeros(24)
    td = env.step(td)
    assert td["next", "terminated"].item() and td["next", "done"].item()


def test_torchrl_rollout_with_zero_actions_tracks_the_stroke_targets():
    env = make_env("handwriting", seed=0, max_episode_steps=5)
    td = env.reset()
    first_target = td["observation"][LAYOUT.slice("target")]
    task = dm_control_env(env).task
    torch.testing.assert_close(first_target, torch.tensor(task.stroke[0], dtype=torch.float32))
    for step in range(1, 6):
        td["action"] = torch.zeros(24)
        td = env.step(td)
        target = td["next", "observation"][LAYOUT.slice("target")]
        expected = torch.tensor(task.stroke[step], dtype=torch.float32)
        torch.testing.assert_close(target, expected)
        td = step_mdp(td)
    assert td["truncated"].item() and not td["terminated"].item()


def test_rendered_frame_shows_the_scene(fixed_env):
    fixed_env.reset()
    frame = fixed_env.physics.render(60, 80, camera_id=0)
    top = fixed_env.physics.render(60, 80, camera_id=handwriting_scene.TOP_CAMERA)
    assert frame.std() > 5.0 and top.std() > 5.0
    assert mujoco.mjtCamLight(fixed_env.physics.model.cam_mode[0]).name.endswith("TARGETBODY")
