"""Baoding balls: observation layout, rest state, rotating targets, reward, drops, swap, camera."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from pddm_torchrl.envs import dm_control_env, make_env
from pddm_torchrl.rewards import BAODING_LAYOUT, BaodingReward
from pddm_torchrl.tasks import baoding
from pddm_torchrl.tasks.adroit import HAND_JOINTS, hand_scene_spec

#: The index ranges documented in docs/tasks.md (section baoding).
DOCUMENTED_SLICES = {
    "hand_qpos": (0, 24),
    "ball1_position": (24, 27),
    "ball1_velocity": (27, 30),
    "ball2_position": (30, 33),
    "ball2_velocity": (33, 36),
    "target1_xy": (36, 38),
    "target2_xy": (38, 40),
}
TARGET_HEIGHT = 0.167  # documented target height (m): the balls at rest
DROP_HEIGHT = 0.10  # documented drop height (m)


@pytest.fixture(scope="module")
def env():
    return baoding.load(random=0)


def observation_with_balls(ball1, ball2, target1=(0.0, 0.0), target2=(0.0, 0.0)):
    """A ``[40]`` observation with the given ball centres and target ``xy`` (hand at zero)."""
    observation = torch.zeros(40)
    observation[24:27] = torch.tensor(ball1)
    observation[30:33] = torch.tensor(ball2)
    observation[36:38] = torch.tensor(target1)
    observation[38:40] = torch.tensor(target2)
    return observation


def ball_positions(observation):
    return observation["ball1_position"].copy(), observation["ball2_position"].copy()


# ---- observation layout ----


def test_layout_matches_the_documented_indices():
    assert BAODING_LAYOUT.dim == 40
    for name, (start, stop) in DOCUMENTED_SLICES.items():
        assert BAODING_LAYOUT.slice(name) == slice(start, stop)


def test_each_slice_reads_the_physical_state(env):
    env.reset()
    physics = env.physics
    physics.named.data.qpos["FFJ2"] = 0.4
    physics.named.data.qpos["THJ0"] = -0.5
    physics.named.data.qpos["ball1"] = [0.01, -0.2, 0.3, 1.0, 0.0, 0.0, 0.0]
    physics.named.data.qpos["ball2"][:3] = [-0.02, -0.18, 0.26]
    # distinct linear (first three) and angular (last three) velocities
    physics.named.data.qvel["ball1"] = [0.1, -0.2, 0.3, 4.0, 5.0, 6.0]
    physics.named.data.qvel["ball2"] = [-0.7, 0.8, -0.9, 1.0, 2.0, 3.0]
    physics.forward()
    observation = env.task.flat_observation(physics)

    def documented(name):
        start, stop = DOCUMENTED_SLICES[name]
        return observation[start:stop]

    assert documented("hand_qpos")[HAND_JOINTS.index("FFJ2")] == pytest.approx(0.4)
    assert documented("hand_qpos")[HAND_JOINTS.index("THJ0")] == pytest.approx(-0.5)
    np.testing.assert_allclose(documented("hand_qpos"), physics.named.data.qpos[list(HAND_JOINTS)])
    np.testing.assert_allclose(documented("ball1_position"), [0.01, -0.2, 0.3])
    np.testing.assert_allclose(documented("ball2_position"), [-0.02, -0.18, 0.26])
    np.testing.assert_allclose(documented("ball1_velocity"), [0.1, -0.2, 0.3])
    np.testing.assert_allclose(documented("ball2_velocity"), [-0.7, 0.8, -0.9])
    np.testing.assert_allclose(documented("ball1_position"), physics.named.data.xpos["ball1"])
    targets = baoding.target_positions(env.task.step_count)
    np.testing.assert_allclose(documented("target1_xy"), targets[0])
    np.testing.assert_allclose(documented("target2_xy"), targets[1])


def test_torchrl_observation_is_the_layout_order():
    env = make_env("baoding", seed=0)
    observation = env.reset()["observation"]
    task, physics = dm_control_env(env).task, dm_control_env(env).physics
    expected = torch.as_tensor(task.flat_observation(physics), dtype=torch.float32)
    torch.testing.assert_close(observation, expected, rtol=0, atol=0)


# ---- rest state and reset distribution ----


@pytest.mark.parametrize("seed", [0, 1])
def test_balls_rest_in_the_palm_under_the_zero_action(seed):
    env = baoding.load(random=seed)
    start = ball_positions(env.reset().observation)
    for ball in start:  # against the hooked fingers, above the drop height
        assert 0.16 < ball[2] < 0.18 and ball[1] > -0.145
    for _ in range(100):  # ten seconds, at the 3 rad/s rate limit
        step = env.step(np.zeros(24))
        assert step.discount == 1.0
    for before, after in zip(start, ball_positions(step.observation), strict=True):
        assert np.linalg.norm(after - before) < 0.003
    for ball in ("ball1_velocity", "ball2_velocity"):
        assert np.linalg.norm(step.observation[ball]) < 0.02


def test_small_random_actions_keep_the_balls(env):
    env.reset()
    random = np.random.RandomState(0)
    for _ in range(20):
        step = env.step(random.uniform(-0.1, 0.1, size=24))
        assert step.discount == 1.0
    for ball in ball_positions(step.observation):
        assert ball[2] > 0.16


def test_reset_is_seeded_and_jitters_the_balls_only():
    first, again, other = (baoding.load(random=seed) for seed in (3, 3, 4))
    a, b, c = (environment.reset().observation for environment in (first, again, other))
    for name in BAODING_LAYOUT.names:
        np.testing.assert_array_equal(a[name], b[name])
    np.testing.assert_array_equal(a["hand_qpos"], c["hand_qpos"])
    assert not np.array_equal(a["ball1_position"], c["ball1_position"])
    rest = first.task.rest_qpos
    for name, address in (("ball1_position", 24), ("ball2_position", 31)):
        offset = a[name] - rest[address : address + 3]
        assert np.all(np.abs(offset[:2]) <= baoding.START_JITTER) and offset[2] == 0.0


def test_first_observation_carries_the_new_episode_targets(env):
    env.reset()
    for _ in range(7):
        env.step(np.zeros(24))
    observation = env.reset().observation
    np.testing.assert_allclose(observation["target1_xy"], baoding.target_positions(0)[0])
    np.testing.assert_allclose(observation["target2_xy"], baoding.target_positions(0)[1])


# ---- rotating targets ----


@pytest.mark.parametrize(("direction", "sign"), [("ccw", 1.0), ("cw", -1.0)])
def test_targets_turn_once_in_60_steps_half_a_turn_apart(direction, sign):
    centre = np.asarray(baoding.ELLIPSE_CENTRE)
    ellipse = np.asarray(baoding.ELLIPSE_SEMI_AXES)
    angles = []
    for step in range(61):
        targets = baoding.target_positions(step, direction)
        np.testing.assert_allclose(targets[0] - centre, centre - targets[1], atol=1e-12)
        unit = (targets[0] - centre) / ellipse
        assert np.linalg.norm(unit) == pytest.approx(1.0)  # on the ellipse
        angles.append(math.atan2(unit[1], unit[0]))
    turned = np.diff(np.unwrap(angles))
    np.testing.assert_allclose(turned, sign * 2 * math.pi / 60)  # seen from above (+z)
    np.testing.assert_allclose(baoding.target_positions(60, direction), baoding.target_positions(0))


@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_env_targets_markers_and_reward_use_the_post_step_phase(direction):
    env = baoding.load(direction=direction, random=0)
    env.reset()
    for step in range(1, 4):
        timestep = env.step(np.zeros(24))
        targets = baoding.target_positions(step, direction)
        np.testing.assert_allclose(timestep.observation["target1_xy"], targets[0])
        np.testing.assert_allclose(timestep.observation["target2_xy"], targets[1])
        for marker, target in zip(baoding.TARGET_MARKERS, targets, strict=True):
            np.testing.assert_allclose(
                env.physics.named.data.xpos[marker], [*target, TARGET_HEIGHT]
            )
        distance = sum(  # horizontal distances, as the original code's reward
            np.linalg.norm(timestep.observation[ball][:2] - target)
            for ball, target in zip(("ball1_position", "ball2_position"), targets, strict=True)
        )
        assert timestep.reward == pytest.approx(-5.0 * distance, abs=1e-5)


# ---- reward ----


def test_reward_at_constructed_states():
    reward = BaodingReward()
    action = torch.zeros(24)
    at_targets = observation_with_balls(
        (0.01, -0.2, TARGET_HEIGHT), (-0.03, -0.19, TARGET_HEIGHT), (0.01, -0.2), (-0.03, -0.19)
    )
    # ball 1: 3-4-0 triangle in xy (5 cm); ball 2: 1.2 cm above its target, which the
    # horizontal distances of the reward ignore
    offset = observation_with_balls(
        (0.04, -0.16, TARGET_HEIGHT), (-0.03, -0.19, TARGET_HEIGHT + 0.012), (0.01, -0.2),
        (-0.03, -0.19),
    )  # fmt: skip
    r, terminated = reward.compute(torch.stack([at_targets, offset]), action)
    torch.testing.assert_close(r, torch.tensor([0.0, -5.0 * 0.05]))
    assert not terminated.any()


def test_drop_threshold_terminates_and_costs_500():
    reward = BaodingReward()
    below = observation_with_balls((0.0, 0.0, TARGET_HEIGHT), (0.0, 0.0, DROP_HEIGHT - 0.001))
    above = observation_with_balls((0.0, 0.0, DROP_HEIGHT + 0.001), (0.0, 0.0, TARGET_HEIGHT))
    r, terminated = reward.compute(torch.stack([below, above]), torch.zeros(24))
    assert terminated.tolist() == [True, False]
    torch.testing.assert_close(r, torch.tensor([-500.0, 0.0]))  # heights cost nothing else


def test_per_step_success_needs_both_balls_within_2cm():
    reward = BaodingReward()
    near = observation_with_balls((0.019, 0.0, TARGET_HEIGHT), (0.0, 0.0, TARGET_HEIGHT - 0.019))
    one_far = observation_with_balls((0.021, 0.0, TARGET_HEIGHT), (0.0, 0.0, TARGET_HEIGHT))
    assert reward.success(torch.stack([near, one_far])).tolist() == [True, False]


def test_episode_success_is_half_the_steps_on_target_without_drop():
    reward = BaodingReward()
    on = observation_with_balls((0.0, 0.0, TARGET_HEIGHT), (0.0, 0.0, TARGET_HEIGHT))
    off = observation_with_balls((0.05, 0.0, TARGET_HEIGHT), (0.0, 0.0, TARGET_HEIGHT))
    half = torch.stack([on, off] * 5)  # 5 of 10 steps
    fewer = torch.stack([on, off, off, on, off, off, on, off, off, on])  # 4 of 10 steps
    episodes = torch.stack([half, fewer, half])
    terminated = torch.zeros(3, 10, 1, dtype=torch.bool)
    terminated[2, -1] = True  # all on target, but it ends in a drop
    assert reward.episode_success(episodes, terminated).tolist() == [True, False, False]
    assert reward.episode_success(episodes, terminated.squeeze(-1)).tolist() == [True, False, False]


def test_staying_still_is_not_a_successful_episode(env):
    # balls held at rest while the targets turn: the episode rule must reject it
    env.reset()
    start = torch.as_tensor(env.task.flat_observation(env.physics), dtype=torch.float32)
    rest = start.repeat(100, 1)
    rest[:, 36:40] = torch.as_tensor(
        np.stack([baoding.target_positions(step).reshape(-1) for step in range(1, 101)])
    )
    for first, target in zip((24, 30), baoding.target_positions(1), strict=True):
        rest[:, first : first + 3] = torch.tensor([*target, TARGET_HEIGHT])  # balls on target
    reward = BaodingReward()
    assert reward.success(rest[:1]).all()  # on target at the start
    assert not reward.episode_success(rest, torch.zeros(100, dtype=torch.bool))


def test_drop_ends_the_torchrl_episode():
    env = make_env("baoding", seed=0, max_episode_steps=60)
    generator = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(60):
        td["action"] = torch.rand(24, generator=generator) * 2 - 1
        td = env.step(td)
        if td["next", "done"]:
            break
        td = step_mdp(td)
    assert td["next", "terminated"].item() and not td["next", "truncated"].item()
    heights = td["next", "observation"][[26, 32]]
    assert heights.min() < DROP_HEIGHT
    assert td["next", "reward"].item() < -500.0


# ---- symmetry augmentation ----


def test_swap_balls_exchanges_balls_and_targets_and_is_an_involution():
    observation = torch.randn(3, 5, 40)
    swapped = baoding.swap_balls(observation)
    assert swapped.shape == observation.shape
    torch.testing.assert_close(swapped[..., :24], observation[..., :24])
    torch.testing.assert_close(swapped[..., 24:30], observation[..., 30:36])
    torch.testing.assert_close(swapped[..., 30:36], observation[..., 24:30])
    torch.testing.assert_close(swapped[..., 36:38], observation[..., 38:40])
    torch.testing.assert_close(swapped[..., 38:40], observation[..., 36:38])
    torch.testing.assert_close(baoding.swap_balls(swapped), observation, rtol=0, atol=0)
    with pytest.raises(ValueError, match="40"):
        baoding.swap_balls(torch.zeros(3, 39))


def test_reward_is_invariant_to_swapping_the_balls():
    reward = BaodingReward()
    observation = torch.rand(4, 6, 40) * 0.3  # some balls above, some below the drop height
    action = torch.rand(4, 6, 24) * 2 - 1
    r, terminated = reward.compute(observation, action)
    r_swapped, terminated_swapped = reward.compute(baoding.swap_balls(observation), action)
    torch.testing.assert_close(r_swapped, r)
    assert torch.equal(terminated_swapped, terminated) and terminated.any() and not terminated.all()


# ---- options, model and camera ----


def test_unknown_direction_is_rejected_with_the_accepted_values():
    with pytest.raises(ValueError, match=r"direction.*\['ccw', 'cw'\]"):
        baoding.load(direction="clockwise")
    with pytest.raises(ValueError, match="direction"):
        make_env("baoding", direction="up")


def test_model_sizes_and_balls(env):
    model = env.physics.model
    assert (model.nq, model.nv, model.nu) == (38, 36, 24)
    for ball in baoding.BALLS:
        geom = model.body(ball).geomadr[0]
        assert model.geom_size[geom][0] == pytest.approx(0.028)
        assert model.body(ball).mass[0] == pytest.approx(0.043)
    assert env.control_timestep() == pytest.approx(0.1)


def test_camera_zero_shows_both_balls_and_scene_cameras_are_kept(env):
    model = env.physics.model
    assert model.camera(0).name == baoding.CAMERA
    scene = hand_scene_spec().compile()
    for index in range(1, scene.ncam):  # camera 0 became the task camera
        kept = model.camera(scene.camera(index).name)
        np.testing.assert_allclose(kept.pos, scene.cam_pos[index], atol=1e-9)
        np.testing.assert_allclose(kept.quat, scene.cam_quat[index], atol=1e-6)
    env.reset()
    frame = env.physics.render(120, 160, camera_id=0).astype(int)
    red, green, blue = frame[..., 0], frame[..., 1], frame[..., 2]
    assert ((red > 150) & (green < 100) & (blue < 100)).sum() > 100  # ball 1 (red)
    assert ((blue > 150) & (red < 100) & (green < 150)).sum() > 100  # ball 2 (blue)
