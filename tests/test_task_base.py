"""The shared task base: action mapping, observation layout, reward-driven termination."""

import mujoco
import numpy as np
import pytest
import torch

from pddm_torchrl.observation import ObservationLayout
from pddm_torchrl.rewards import TaskReward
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


def make_toy_env(seed=0):
    return make_control_environment(toy_physics(), FallingBallTask(HeightReward(), seed), 0.1)


@pytest.mark.parametrize(("action", "ctrl"), [(-1.0, -0.3), (1.0, 0.7), (0.0, 0.2), (3.0, 0.7)])
def test_action_maps_affinely_onto_ctrlrange_and_clips(action, ctrl):
    env = make_toy_env()
    env.reset()
    env.step(np.array([action]))
    np.testing.assert_allclose(env.physics.data.ctrl, [ctrl], atol=1e-12)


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
