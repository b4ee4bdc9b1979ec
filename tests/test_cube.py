"""Cube reorientation: observation layout, angles, reward values, drops, goals and resets."""

import math

import mujoco
import numpy as np
import pytest
import torch

from pddm_torchrl.envs import dm_control_env, make_env
from pddm_torchrl.models import EnsembleDynamics
from pddm_torchrl.rewards import CUBE_LAYOUT, CubeReward, quaternion_to_rpy
from pddm_torchrl.tasks import cube
from pddm_torchrl.tasks.adroit import HAND_JOINTS

REST_HEIGHT = 0.24  # the cube centre's height (m) at rest in the palm, as documented


@pytest.fixture(scope="module")
def env():
    return cube.load(num_goals=8, random=0)


def euler_quaternion(rpy) -> np.ndarray:
    """MuJoCo's quaternion of extrinsic rotations about x, y, z (an independent conversion)."""
    quaternion = np.empty(4)
    mujoco.mju_euler2Quat(quaternion, np.asarray(rpy, dtype=np.float64), "XYZ")
    return quaternion


def cube_observation(rpy=(0.0, 0.0, 0.0), goal=(0.0, 0.0, 0.0), height=REST_HEIGHT):
    """A cube observation with the given cube angles, goal angles and cube height."""
    observation = torch.zeros(CUBE_LAYOUT.dim, dtype=torch.float64)
    observation[CUBE_LAYOUT.slice("cube_rpy")] = torch.tensor(rpy, dtype=torch.float64)
    observation[CUBE_LAYOUT.slice("goal_rpy")] = torch.tensor(goal, dtype=torch.float64)
    observation[CUBE_LAYOUT.slice("cube_position")] = torch.tensor([0.0, -0.19, height])
    return observation


def test_layout_fields_and_dimension():
    # docs/tasks.md's cube table, in order: name and size of each slice
    documented = "hand_qpos 24 cube_position 3 cube_rpy 3 cube_quaternion 4 "
    documented += "cube_linear_velocity 3 cube_angular_velocity 3 goal_rpy 3"
    assert " ".join(f"{name} {size}" for name, size in CUBE_LAYOUT.fields) == documented
    assert CUBE_LAYOUT.dim == 43


def test_observation_slices_hold_the_physics_state(env):
    env.reset()
    physics = env.physics
    low, high = physics.model.actuator_ctrlrange.T
    hand = low + np.linspace(0.1, 0.9, 24) * (high - low)
    quarter_turn_z = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    physics.named.data.qpos[list(HAND_JOINTS)] = hand
    physics.named.data.qpos["cube"] = [0.01, -0.2, 0.25, *quarter_turn_z]
    physics.named.data.qvel["cube"] = [0.1, -0.2, 0.3, 1.0, 0.0, 0.0]  # spin about its own x
    physics.forward()
    observation = torch.as_tensor(env.task.flat_observation(physics))

    def field(name):
        return CUBE_LAYOUT.get(observation, name).numpy()

    np.testing.assert_allclose(field("hand_qpos"), hand)
    np.testing.assert_allclose(field("cube_position"), [0.01, -0.2, 0.25])
    np.testing.assert_allclose(field("cube_rpy"), [0.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(field("cube_quaternion"), quarter_turn_z)
    np.testing.assert_allclose(field("cube_linear_velocity"), [0.1, -0.2, 0.3])
    # The cube's own x axis points along world y after a quarter turn about z.
    np.testing.assert_allclose(field("cube_angular_velocity"), [0.0, 1.0, 0.0], atol=1e-12)
    world_velocity = np.empty(6)  # MuJoCo's (angular, linear) velocity in the world frame
    mujoco.mj_objectVelocity(
        physics.model.ptr, physics.data.ptr, mujoco.mjtObj.mjOBJ_BODY,
        physics.model.name2id("cube", "body"), world_velocity, 0,
    )  # fmt: skip
    np.testing.assert_allclose(field("cube_angular_velocity"), world_velocity[:3], atol=1e-12)
    np.testing.assert_allclose(field("goal_rpy"), cube.CUBE_GOALS[env.task.goal_name])


def test_quaternion_to_rpy_inverts_mujoco_euler_angles():
    rng = np.random.default_rng(0)
    rpy = rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1], size=(6, 3))
    quaternions = torch.as_tensor(np.stack([euler_quaternion(angles) for angles in rpy]))
    torch.testing.assert_close(quaternion_to_rpy(quaternions), torch.as_tensor(rpy))
    torch.testing.assert_close(quaternion_to_rpy(-quaternions), torch.as_tensor(rpy))
    assert quaternion_to_rpy(quaternions.reshape(2, 3, 4)).shape == (2, 3, 3)


@pytest.mark.parametrize(
    ("goal", "face_normal"),
    [
        ("left_90", (-1.0, 0.0, 0.0)),
        ("right_90", (1.0, 0.0, 0.0)),
        ("up_90", (0.0, 0.0, 1.0)),
        ("down_90", (0.0, 0.0, -1.0)),
        ("left_45", (-math.sqrt(0.5), math.sqrt(0.5), 0.0)),
        ("down_45", (0.0, math.sqrt(0.5), -math.sqrt(0.5))),
    ],
)
def test_goals_turn_the_fingertip_face_as_named(goal, face_normal):
    # The face looking along the fingers (world +y) at the identity orientation.
    turned = np.empty(3)
    goal_quaternion = euler_quaternion(cube.CUBE_GOALS[goal])
    mujoco.mju_rotVecQuat(turned, np.array([0.0, 1.0, 0.0]), goal_quaternion)
    np.testing.assert_allclose(turned, face_normal, atol=1e-12)


def test_reward_hand_computed_values():
    reward = CubeReward()
    goal = (0.0, 0.0, math.pi / 2)
    observations = torch.stack(
        [
            cube_observation(rpy=goal, goal=goal),  # at the goal
            cube_observation(rpy=(0.1, -0.2, math.pi / 2 + 0.2), goal=goal),  # ||e|| = 0.3
            cube_observation(rpy=(0.0, 0.0, 3.1), goal=(0.0, 0.0, -3.1)),  # wraps: 2 pi - 6.2
            cube_observation(rpy=goal, goal=goal, height=0.139),  # dropped, at the goal
            cube_observation(rpy=(0.3, 0.0, 0.0), height=0.139),  # dropped, ||e|| = 0.3
            cube_observation(height=0.141),  # low, but not dropped
        ]
    )
    r, terminated = reward.compute(observations, torch.zeros(6, 24, dtype=torch.float64))
    wrapped = 2.0 * math.pi - 6.2
    expected = [0.0, -2.1, -7.0 * wrapped, -1000.0, -1002.1, 0.0]
    torch.testing.assert_close(r, torch.tensor(expected, dtype=torch.float64))
    assert terminated.tolist() == [False, False, False, True, True, False]
    assert reward.success(observations).tolist() == [True, False, True, False, False, True]


def test_success_threshold_bounds_the_orientation_error():
    observations = torch.stack(
        [cube_observation(rpy=(error, 0.0, 0.0)) for error in (0.19, 0.21, 0.24, 0.26)]
    )
    assert CubeReward().success(observations).tolist() == [True, True, True, False]
    assert CubeReward(success_threshold=0.2).success(observations).tolist() == [
        True, False, False, False,
    ]  # fmt: skip
    with pytest.raises(ValueError, match="success_threshold"):
        CubeReward(success_threshold=0.0)


def test_reward_is_batched_over_the_planner_shape():
    observations = torch.randn(700, 7, 3, CUBE_LAYOUT.dim)
    reward, terminated = CubeReward().compute(observations, torch.zeros(24))
    assert reward.shape == terminated.shape == (700, 7, 3)
    row_reward, row_terminated = CubeReward().compute(observations[5, 6], torch.zeros(24))
    torch.testing.assert_close(reward[5, 6], row_reward)
    assert torch.equal(terminated[5, 6], row_terminated)


def test_reset_puts_the_cube_at_rest_in_the_palm_and_zero_actions_keep_it(env):
    for _ in range(3):
        first = env.reset().observation
        assert abs(first["cube_position"][2] - REST_HEIGHT) < 0.005
        assert abs(first["cube_position"][2] - 0.1 - CubeReward.drop_height) < 0.005
        assert np.abs(first["cube_linear_velocity"]).max() < 0.01
        assert np.abs(first["cube_rpy"][:2]).max() < 0.25  # lies nearly flat
        for _ in range(20):
            step = env.step(np.zeros(24))
            assert step.discount == 1.0
        moved = step.observation["cube_position"] - first["cube_position"]
        assert np.linalg.norm(moved) < 0.01


def test_small_random_actions_do_not_drop_the_cube_at_once(env):
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.reset()
        for _ in range(5):
            assert env.step(rng.normal(0.0, 0.3, size=24)).discount == 1.0


def test_drop_terminates_the_torchrl_episode():
    torchrl_env = make_env("cube", seed=0)
    tensordict = torchrl_env.reset()
    physics = dm_control_env(torchrl_env).physics
    physics.named.data.qpos["cube"] = [0.3, 0.0, 0.03, 1.0, 0.0, 0.0, 0.0]  # on the table
    tensordict["action"] = torch.zeros(24)
    tensordict = torchrl_env.step(tensordict)
    assert tensordict["next", "terminated"].item()
    assert tensordict["next", "done"].item()
    assert tensordict["next", "reward"].item() <= -1000.0


@pytest.mark.parametrize("num_goals", [2, 8])
def test_each_reset_draws_a_goal_of_its_set_before_the_first_observation(num_goals):
    env = cube.load(num_goals=num_goals, random=1)
    names = []
    for _ in range(10 if num_goals == 2 else 40):
        observation = env.reset().observation
        names.append(env.task.goal_name)
        np.testing.assert_array_equal(observation["goal_rpy"], cube.CUBE_GOALS[names[-1]])
    assert set(names) == set(cube.GOAL_SETS[num_goals])
    assert any(previous != name for previous, name in zip(names[:-1], names[1:], strict=True))


def test_bad_num_goals_raise_a_clear_error():
    with pytest.raises(ValueError, match=r"num_goals 3.*\[2, 8\]"):
        cube.load(num_goals=3)
    with pytest.raises(ValueError, match="num_goals"):
        make_env("cube", num_goals="8")


@pytest.mark.parametrize("goals", ["right_90", ["left_45", "up_90"]])
def test_the_goals_option_draws_only_the_goals_it_names(goals):
    env = cube.load(num_goals=8, goals=goals, random=1)
    names = set()
    for _ in range(12):
        observation = env.reset().observation
        names.add(env.task.goal_name)
        np.testing.assert_array_equal(observation["goal_rpy"], cube.CUBE_GOALS[env.task.goal_name])
    assert names == ({goals} if isinstance(goals, str) else set(goals))


def test_bad_goals_raise_a_clear_error():
    with pytest.raises(ValueError, match=r"Unknown goal 'up'; accepted values are \['left_90'"):
        make_env("cube", goals=["up"])
    with pytest.raises(ValueError, match="goals is empty"):
        cube.load(goals=[])


def test_camera_0_shows_the_cube(env):
    env.reset()
    segmentation = env.physics.render(64, 64, camera_id=0, segmentation=True)
    cube_geoms = np.flatnonzero(
        env.physics.model.geom_bodyid == env.physics.model.name2id("cube", "body")
    )
    on_cube = np.isin(segmentation[..., 0], cube_geoms)
    assert env.physics.model.id2name(0, "camera") == cube.CAMERA
    assert on_cube.mean() > 0.05


# ---- quarter turns of the cube's frame: a symmetry of the dynamics ----


def observe(env) -> torch.Tensor:
    return torch.as_tensor(env.task.flat_observation(env.physics))


def test_four_quarter_turns_of_the_cube_frame_give_back_the_orientation(env):
    env.reset()
    observation = observe(env)
    for name, turn in cube.QUARTER_TURNS.items():
        once = cube.turn_cube_frame(observation, turn.double())
        turned = observation
        for _ in range(4):
            turned = cube.turn_cube_frame(turned, turn.double())
        # four quarter turns are one full turn: the quaternion's sign flips, nothing else
        torch.testing.assert_close(turned[:30], observation[:30], atol=1e-6, rtol=0, msg=name)
        torch.testing.assert_close(turned[30:34], -observation[30:34], atol=1e-6, rtol=0)
        torch.testing.assert_close(turned[34:], observation[34:], atol=0, rtol=0)
        # one turn moves the orientation and nothing else
        assert (once[27:34] - observation[27:34]).abs().max() > 0.5, name
        torch.testing.assert_close(once[:27], observation[:27], atol=0, rtol=0)
        torch.testing.assert_close(once[34:], observation[34:], atol=0, rtol=0)


@pytest.mark.parametrize("name", ["z-90", "x+90"])
def test_a_quarter_turn_of_the_cube_frame_is_a_symmetry_of_its_dynamics(name):
    # Two copies of one episode; in the second the cube's frame is turned before the last
    # step. Its next observation is then the first copy's, turned, as the augmentation assumes.
    plain, turned = cube.load(num_goals=8, random=4), cube.load(num_goals=8, random=4)
    plain.reset(), turned.reset()
    actions = np.random.default_rng(0).uniform(-0.4, 0.4, size=(6, 24))
    for action in actions[:-1]:
        plain.step(action), turned.step(action)
    turn = cube.QUARTER_TURNS[name].double()
    physics = turned.physics
    quaternion, angular_velocity, inverse = np.empty(4), np.empty(3), np.empty(4)
    mujoco.mju_mulQuat(quaternion, physics.named.data.qpos["cube"][3:], turn.numpy())
    mujoco.mju_negQuat(inverse, turn.numpy())  # qvel's angular part is in the cube's frame
    mujoco.mju_rotVecQuat(angular_velocity, physics.named.data.qvel["cube"][3:], inverse)
    physics.named.data.qpos["cube"][3:] = quaternion
    physics.named.data.qvel["cube"][3:] = angular_velocity
    physics.forward()
    torch.testing.assert_close(
        observe(turned), cube.turn_cube_frame(observe(plain), turn), atol=1e-6, rtol=0
    )
    before = observe(plain)
    plain.step(actions[-1]), turned.step(actions[-1])
    assert (observe(plain) - before)[27:30].abs().max() > 0.01  # the cube moved
    torch.testing.assert_close(
        observe(turned), cube.turn_cube_frame(observe(plain), turn), atol=1e-6, rtol=0
    )


# ---- the frame of the cube's nearest face ----


def rotation_matrix(quaternion: torch.Tensor) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, quaternion.double().numpy())
    return matrix.reshape(3, 3)


def test_the_cube_rotations_are_its_24_self_turns():
    matrices = [rotation_matrix(q) for q in cube.CUBE_ROTATIONS]
    assert len(matrices) == 24
    for matrix in matrices:  # each maps the cube's axes onto its axes
        np.testing.assert_allclose(np.abs(matrix).round(), np.abs(matrix), atol=1e-6)
        assert np.linalg.det(matrix) == pytest.approx(1.0)
    distinct = {tuple(matrix.round().astype(int).ravel()) for matrix in matrices}
    assert len(distinct) == 24
    for first in cube.CUBE_ROTATIONS:  # closed under composition
        for second in cube.CUBE_ROTATIONS:
            product = cube.quaternion_product(first, second)
            assert (cube.CUBE_ROTATIONS @ product).abs().max() == pytest.approx(1.0, abs=1e-6)


def random_cube_observations(count: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    observation = torch.randn(count, CUBE_LAYOUT.dim, generator=generator, dtype=torch.float64)
    quaternion = torch.randn(count, 4, generator=generator, dtype=torch.float64)
    quaternion = quaternion / quaternion.norm(dim=-1, keepdim=True)
    observation[:, CUBE_LAYOUT.slice("cube_quaternion")] = quaternion
    observation[:, CUBE_LAYOUT.slice("cube_rpy")] = quaternion_to_rpy(quaternion)
    return observation


def test_the_face_frame_brings_the_cube_near_the_identity_and_restores_it():
    observation = random_cube_observations(2000)
    frame = cube.CubeFaceFrame()
    canonical, turn = frame.canonicalize(observation)
    w = CUBE_LAYOUT.get(canonical, "cube_quaternion")[:, 0]
    # within 62.8 degrees of the identity (the cube's farthest point from every self-turn)
    assert w.min() >= math.cos(math.radians(62.8) / 2)
    assert (w < math.cos(math.radians(45) / 2)).any()  # and not always within 45 degrees
    torch.testing.assert_close(canonical[:, :27], observation[:, :27], atol=0, rtol=0)
    torch.testing.assert_close(canonical[:, 34:], observation[:, 34:], atol=0, rtol=0)
    torch.testing.assert_close(frame.restore(canonical, turn), observation)


def test_every_self_turn_of_a_state_has_the_same_face_frame():
    observation = random_cube_observations(500, seed=1)
    frame = cube.CubeFaceFrame()
    canonical, _ = frame.canonicalize(observation)
    for rotation in cube.CUBE_ROTATIONS[1:]:
        turned = cube.turn_cube_frame(observation, rotation.double())
        assert (turned[:, 27:34] - observation[:, 27:34]).abs().max() > 0.5
        torch.testing.assert_close(frame.canonicalize(turned)[0], canonical)


def test_a_model_in_the_face_frame_is_equivariant_to_the_cube_self_turns():
    torch.manual_seed(0)
    observation = random_cube_observations(300, seed=2).float()
    action = torch.rand(300, 24) * 2 - 1
    plain = EnsembleDynamics(CUBE_LAYOUT.dim, 24, hidden_sizes=(32, 32))
    framed = EnsembleDynamics(
        CUBE_LAYOUT.dim, 24, hidden_sizes=(32, 32), frame=cube.CubeFaceFrame()
    )
    framed.load_state_dict(plain.state_dict())
    turn = cube.CUBE_ROTATIONS[5].float()
    for model in (framed, framed.frozen()):
        turned_prediction = model.predict(cube.turn_cube_frame(observation, turn), action)
        torch.testing.assert_close(
            turned_prediction, cube.turn_cube_frame(model.predict(observation, action), turn)
        )
    turned_prediction = plain.predict(cube.turn_cube_frame(observation, turn), action)
    wrong = turned_prediction - cube.turn_cube_frame(plain.predict(observation, action), turn)
    assert wrong[..., 27:34].abs().max() > 0.1  # the plain model is not
    # per-member states (the planner's rollouts) too
    members = framed.predict(observation, action)
    torch.testing.assert_close(
        framed.predict(cube.turn_cube_frame(members, turn), action),
        cube.turn_cube_frame(framed.predict(members, action), turn),
    )


def test_a_model_in_the_face_frame_fits_every_self_turn_as_one_transition():
    observation = random_cube_observations(64, seed=3).float()
    small_turn = torch.tensor([1.0, 0.05, 0.02, -0.03])
    next_observation = cube.turn_cube_frame(observation, small_turn / small_turn.norm())
    next_observation[:, :27] += 0.01
    action = torch.zeros(64, 24)
    model = EnsembleDynamics(CUBE_LAYOUT.dim, 24, hidden_sizes=(32, 32), frame=cube.CubeFaceFrame())
    model.update_normalizers_(observation, action, next_observation)
    statistics = [model.observation_normalizer.loc.clone(), model.delta_normalizer.loc.clone()]
    loss = model.loss(observation[None], action[None], next_observation[None])
    turn = cube.CUBE_ROTATIONS[9].float()
    turned = [cube.turn_cube_frame(value, turn) for value in (observation, next_observation)]
    model.update_normalizers_(turned[0], action, turned[1])
    torch.testing.assert_close(model.observation_normalizer.loc, statistics[0])
    torch.testing.assert_close(model.delta_normalizer.loc, statistics[1])
    torch.testing.assert_close(model.loss(turned[0][None], action[None], turned[1][None]), loss)
