"""The shared task base: action mapping, observation layout, reward-driven termination."""

import mujoco
import numpy as np
import pytest
import torch

from pddm_torchrl.observation import ObservationLayout
from pddm_torchrl.rewards import TaskReward
from pddm_torchrl.tasks import baoding, cube
from pddm_torchrl.tasks.adroit import HAND_JOINTS
from pddm_torchrl.tasks.base import (
    PDDMTask,
    look_at_quaternion,
    make_control_environment,
    physics_from_spec,
)


class HeightReward(TaskReward):
    layout = ObservationLayout([("slider", 1), ("height", 1)])
    action_dim = 1

    def _compute(self, next_observation, action):
        height = self.layout.get(next_observation, "height")[..., 0]
        return -(height - 0.5).abs(), height < 0.0


class FallingBallTask(PDDMTask):
    def sample_episode(self, physics):
        physics.named.data.qpos["ball"][:3] = [0.0, 0.0, 0.2 + 0.1 * self.random.rand()]

    def observation_pieces(self, physics):
        return [physics.named.data.qpos["slide"], physics.named.data.xpos["ball"][2:]]


def toy_physics():
    spec = mujoco.MjSpec()
    slider = spec.worldbody.add_body(name="slider")
    slider.add_joint(name="slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    slider.add_geom(size=[0.02, 0, 0], contype=0, conaffinity=0)
    actuator = spec.add_actuator(name="move", target="slide")
    actuator.trntype = mujoco.mjtTrn.mjTRN_JOINT
    actuator.set_to_position(kp=10.0)
    actuator.ctrlrange = [-0.3, 0.7]
    ball = spec.worldbody.add_body(name="ball", pos=[0, 0, 0.2])
    ball.add_freejoint(name="ball")
    ball.add_geom(size=[0.02, 0, 0], contype=0, conaffinity=0)
    return physics_from_spec(spec)


def make_toy_env(seed=0, task_class=None, max_joint_speed=None):
    task = (task_class or FallingBallTask)(HeightReward(), seed, max_joint_speed=max_joint_speed)
    return make_control_environment(toy_physics(), task, 0.1)


class KeyedTask(FallingBallTask):
    zero_action_pose = {"slide": 0.5}
    action_reach = 0.9


@pytest.mark.parametrize(("action", "ctrl"), [(-1.0, -0.3), (1.0, 0.7), (0.0, 0.2), (3.0, 0.7)])
def test_action_maps_affinely_onto_ctrlrange_and_clips(action, ctrl):
    env = make_toy_env()
    env.reset()
    env.step(np.array([action]))
    np.testing.assert_allclose(env.physics.data.ctrl, [ctrl], atol=1e-12)


@pytest.mark.parametrize(
    ("action", "ctrl"), [(-1.0, 0.5 - 0.9 * 0.8), (-0.5, 0.5 - 0.45 * 0.8), (0.0, 0.5), (1.0, 0.68)]
)
def test_keyed_zero_action_maps_piecewise_onto_each_side(action, ctrl):
    env = make_toy_env(task_class=KeyedTask)
    env.reset()
    env.step(np.array([action]))
    np.testing.assert_allclose(env.physics.data.ctrl, [ctrl], atol=1e-12)


@pytest.mark.parametrize("task_class", [FallingBallTask, KeyedTask])
def test_mapping_is_monotone_inside_ctrlrange_and_batched(task_class):
    task = make_toy_env(task_class=task_class, max_joint_speed=2.0).task
    actions = np.linspace(-1.5, 1.5, 301)[:, None]
    positions = np.random.RandomState(0).uniform(-0.6, 1.0, size=(7, 1, 1))
    ctrl = task.control_from_action(actions, positions)  # broadcast to [7, 301, 1]
    assert ctrl.shape == (7, 301, 1)
    assert (np.diff(ctrl, axis=1) >= 0).all()
    assert (ctrl >= -0.3).all() and (ctrl <= 0.7).all()
    for row in range(7):
        for column in (0, 150, 300):
            np.testing.assert_array_equal(
                ctrl[row, column], task.control_from_action(actions[column], positions[row, 0])
            )


def test_a_step_moves_no_target_more_than_the_rate_limit_from_its_joint():
    env = make_toy_env(max_joint_speed=1.5)  # 0.15 per 0.1 s step
    free = make_toy_env(max_joint_speed=None)
    env.reset()
    random = np.random.RandomState(0)
    for _ in range(30):
        position = env.physics.named.data.qpos["slide"].copy()
        action = random.choice([-1.0, 1.0], size=1)
        if env.step(action).first():  # the ball fell: dm_control reset the episode
            continue
        target = env.physics.data.ctrl
        if -0.3 <= position[0] <= 0.7:  # a joint outside ctrlrange gets the nearest end
            assert (np.abs(target - position) <= 0.15 + 1e-12).all()
        affine = free.task.control_from_action(action, position)
        limited = np.clip(affine, position - 0.15, position + 0.15)
        np.testing.assert_allclose(target, np.clip(limited, -0.3, 0.7))
    free.reset()
    free.step(np.ones(1))  # no limit: the whole range in one step
    np.testing.assert_allclose(free.physics.data.ctrl, [0.7])


@pytest.mark.parametrize("bad", [0, -1.0, float("inf"), float("nan"), True, "3"])
def test_bad_max_joint_speed_is_named(bad):
    with pytest.raises(ValueError, match="max_joint_speed.*positive finite number.*None"):
        FallingBallTask(HeightReward(), max_joint_speed=bad)


def test_action_spec_is_unit_box():
    spec = make_toy_env().action_spec()
    assert spec.shape == (1,) and (spec.minimum == -1).all() and (spec.maximum == 1).all()


def test_observation_follows_layout_and_reward_terminates():
    env = make_toy_env(seed=4)
    first = env.reset()
    assert list(first.observation) == ["slider", "height"]
    assert 0.2 <= first.observation["height"][0] <= 0.3
    steps = 0
    while True:
        timestep = env.step(np.zeros(1))
        steps += 1
        if timestep.last():
            break
    # the free ball falls through z = 0 (no floor): the reward module's flag ends the episode
    assert timestep.discount == 0.0 and timestep.observation["height"][0] < 0.0
    expected, _ = HeightReward().compute(
        torch.tensor(
            [timestep.observation["slider"][0], timestep.observation["height"][0]],
            dtype=torch.float32,
        ),
        torch.zeros(1),
    )
    assert timestep.reward == pytest.approx(float(expected))
    assert steps > 1


def test_same_seed_same_reset():
    a, b = make_toy_env(seed=11).reset(), make_toy_env(seed=11).reset()
    assert a.observation["height"] == b.observation["height"]


def test_layout_slices_and_errors():
    layout = ObservationLayout([("a", 2), ("b", 3)])
    assert layout.dim == 5 and layout.slice("b") == slice(2, 5)
    obs = torch.arange(10.0).reshape(2, 5)
    assert torch.equal(layout.get(obs, "b"), obs[:, 2:])
    with pytest.raises(KeyError, match="fields are"):
        layout.slice("c")
    with pytest.raises(ValueError, match="last dimension 5"):
        layout.get(torch.zeros(2, 4), "a")
    with pytest.raises(ValueError, match="unique"):
        ObservationLayout([("a", 1), ("a", 2)])


def test_control_timestep_must_be_a_multiple_of_the_physics_timestep():
    with pytest.raises(ValueError, match="multiple"):
        make_control_environment(toy_physics(), FallingBallTask(HeightReward()), 0.0105)


def test_look_at_aims_the_camera_and_rejects_a_vertical_view():
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, look_at_quaternion((1.0, 2.0, 3.0), (1.0, 5.0, 3.0)))
    view_direction = -rotation.reshape(3, 3)[:, 2]  # a camera looks along its -z axis
    np.testing.assert_allclose(view_direction, [0.0, 1.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="straight up or down"):
        look_at_quaternion((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize(("module", "reach"), [(baoding, 0.9), (cube, 1.0)])
def test_zero_action_targets_the_original_keyframe_and_wrist_gain_is_5(module, reach):
    env = module.load(random=0)
    env.reset()
    joints = env.physics.data.qpos[env.task.actuator_qpos_indices].copy()
    env.step(np.zeros(24))
    model = env.physics.model
    low, high = model.actuator_ctrlrange.T
    key = np.clip([module.ZERO_ACTION_POSE[joint] for joint in HAND_JOINTS], low, high)
    np.testing.assert_allclose(env.task.zero_action_targets, key)
    np.testing.assert_allclose(env.physics.data.ctrl, np.clip(key, joints - 0.3, joints + 0.3))
    assert env.task.action_reach == reach
    for name in ("A_WRJ1", "A_WRJ0"):
        assert model.actuator(name).gainprm[0] == 5.0 and model.actuator(name).biasprm[1] == -5.0
    assert (model.actuator_gainprm[2:, 0] == 1.0).all()


@pytest.mark.parametrize(("module", "reach"), [(baoding, 0.9), (cube, 1.0)])
def test_unlimited_actions_follow_the_keyframe_map(module, reach):
    env = module.load(random=0, max_joint_speed=None)
    env.reset()
    low, high = env.physics.model.actuator_ctrlrange.T
    key = env.task.zero_action_targets
    for action, end in ((1.0, high), (-1.0, low)):
        env.step(np.full(24, action))
        np.testing.assert_allclose(env.physics.data.ctrl, key + reach * (end - key))
