"""The valve task: D'Claw model, observation layout, Table 2 reward, resets, solvability."""

import math

import mujoco
import numpy as np
import pytest
import torch

from pddm_torchrl.envs import dm_control_env, make_env
from pddm_torchrl.rewards import VALVE_LAYOUT, ValveReward, wrapped_angle_difference
from pddm_torchrl.tasks import dclaw
from pddm_torchrl.tasks.valve import (
    GOAL_MAGNITUDE_RANGE,
    RESET_FINGER_POSE,
    START_ANGLE_RANGE,
    load,
)

# joint targets (abduction, flexion 1, flexion 2) in rad, per finger, as normalized actions
JOINT_SCALE = np.array([dclaw.ABDUCTION_CTRLRANGE[1], *[dclaw.FLEXION_CTRLRANGE[1]] * 2])


def claw_action(targets) -> np.ndarray:
    """The action whose position targets are ``targets`` (3 joint angles) on every finger."""
    return np.tile(np.asarray(targets) / JOINT_SCALE, 3)


def valve_angle(env) -> float:
    return float(env.physics.named.data.qpos[dclaw.VALVE_JOINT][0])


def observation_with(valve: float, goal: float) -> torch.Tensor:
    observation = torch.zeros(VALVE_LAYOUT.dim)
    observation[VALVE_LAYOUT.slice("valve_angle")] = valve
    observation[VALVE_LAYOUT.slice("goal_angle")] = goal
    return observation


@pytest.fixture(scope="module")
def env():
    return load(random=0)


# ---- model ----


def test_model_sizes_and_actuators():
    model = dclaw.claw_valve_spec().compile()
    assert (model.nq, model.nv, model.nu) == (10, 10, 9)
    assert model.opt.timestep == dclaw.TIMESTEP
    names = [model.joint(i).name for i in range(model.njnt)]
    assert names == [*dclaw.CLAW_JOINTS, dclaw.VALVE_JOINT]
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], 2.0)
    np.testing.assert_allclose(model.actuator_biasprm[:, 1], -2.0)
    np.testing.assert_allclose(
        model.actuator_ctrlrange, np.tile([[-0.48, 0.48], *[[-1.57, 1.57]] * 2], (3, 1))
    )
    # ranges are radians (MJCF's default unit would turn them into degrees)
    np.testing.assert_allclose(model.jnt_range[:3], [[-0.45, 1.35], [-2.0, 2.0], [-2.0, 2.0]])
    valve_dof = model.jnt_dofadr[model.joint(dclaw.VALVE_JOINT).id]
    assert model.dof_damping[valve_dof] == pytest.approx(0.1)
    np.testing.assert_allclose(model.dof_damping[:9], 0.1)
    np.testing.assert_allclose(model.dof_armature[:9], 0.001)


def test_fingers_hang_120_degrees_apart_over_the_spokes():
    model = dclaw.claw_valve_spec().compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    tips = np.stack([data.site(f"F{finger}_tip").xpos for finger in range(3)])
    np.testing.assert_allclose(np.hypot(tips[:, 0], tips[:, 1]), 0.06, atol=1e-3)
    azimuths = np.degrees(np.arctan2(tips[:, 1], tips[:, 0]))
    np.testing.assert_allclose(np.sort(azimuths), [-60.0, 60.0, 180.0], atol=0.5)
    # straight fingers end inside the height band of the spokes
    spoke_axis = dclaw.VALVE_HEIGHT + dclaw.SPOKE_HEIGHT
    assert np.all(np.abs(tips[:, 2] - spoke_axis) < dclaw.SPOKE_RADIUS)


def test_positive_flexion_curls_the_fingertip_towards_the_valve():
    model = dclaw.claw_valve_spec().compile()
    data = mujoco.MjData(model)
    data.qpos[1] = 0.3  # F0J1
    mujoco.mj_forward(model, data)
    assert np.hypot(*data.site("F0_tip").xpos[:2]) < 0.06 - 0.02


# ---- observation ----


def test_observation_slices_hold_what_they_say(env):
    env.reset()
    physics = env.physics
    qpos = np.linspace(0.1, 0.9, 9)
    qvel = np.linspace(-0.4, 0.4, 9)
    with physics.reset_context():
        physics.named.data.qpos[list(dclaw.CLAW_JOINTS)] = qpos
        physics.named.data.qvel[list(dclaw.CLAW_JOINTS)] = qvel
        physics.named.data.qpos[dclaw.VALVE_JOINT] = 2.5
        physics.named.data.qvel[dclaw.VALVE_JOINT] = -0.7
    observation = env.task.flat_observation(physics)
    assert observation.shape == (21,)
    np.testing.assert_allclose(observation[VALVE_LAYOUT.slice("claw_qpos")], qpos)
    np.testing.assert_allclose(observation[VALVE_LAYOUT.slice("claw_qvel")], qvel)
    assert observation[VALVE_LAYOUT.slice("valve_angle")] == pytest.approx([2.5])
    assert observation[VALVE_LAYOUT.slice("valve_velocity")] == pytest.approx([-0.7])
    assert observation[VALVE_LAYOUT.slice("goal_angle")] == pytest.approx([env.task.goal_angle])
    # the layout documented in docs/tasks.md
    assert [(n, VALVE_LAYOUT.slice(n).start) for n in VALVE_LAYOUT.names] == [
        ("claw_qpos", 0),
        ("claw_qvel", 9),
        ("valve_angle", 18),
        ("valve_velocity", 19),
        ("goal_angle", 20),
    ]


def test_valve_angle_is_not_wrapped(env):
    env.reset()
    with env.physics.reset_context():
        env.physics.named.data.qpos[dclaw.VALVE_JOINT] = 4.0
    assert env.task.flat_observation(env.physics)[18] == pytest.approx(4.0)


def test_first_observation_carries_the_new_goal():
    torch_env = make_env("valve", seed=5, max_episode_steps=3)
    task = dm_control_env(torch_env).task
    goals = []
    for _ in range(3):
        td = torch_env.reset()
        goals.append(td["observation"][20].item())
        assert goals[-1] == pytest.approx(task.goal_angle, abs=1e-6)
    assert len(set(goals)) == 3


# ---- reward ----


@pytest.mark.parametrize(
    ("valve", "goal", "expected"),
    [
        (1.0, 1.0, 11.0),  # at the goal: both bonuses
        (1.09, 1.0, -0.9 + 11.0),  # inside 0.1
        (1.11, 1.0, -1.1 + 1.0),  # past 0.1, inside 0.25: small bonus only
        (0.76, 1.0, -2.4 + 1.0),
        (0.74, 1.0, -2.6),  # past 0.25: no bonus
        (3.1, -3.1, -10 * (2 * math.pi - 6.2) + 11.0),  # wraps through pi
        (-0.2 + 2 * math.pi, 0.0, -2.0 + 1.0),  # a full turn away is the same angle
        (0.0, math.pi - 0.5, -10 * (math.pi - 0.5)),
        (-2.0, 2.0, -10 * (2 * math.pi - 4.0)),  # the short way round
    ],
)
def test_reward_matches_table2_by_hand(valve, goal, expected):
    reward, terminated = ValveReward().compute(observation_with(valve, goal), torch.zeros(9))
    assert reward.item() == pytest.approx(expected, abs=1e-4)
    assert not terminated.item()


def test_wrapped_difference_lies_in_minus_pi_pi():
    angles = torch.linspace(-20.0, 20.0, 1001)
    wrapped = wrapped_angle_difference(angles, torch.tensor(0.3))
    assert wrapped.abs().max() <= math.pi + 1e-6
    torch.testing.assert_close(torch.cos(wrapped), torch.cos(angles - 0.3), atol=1e-5, rtol=0)


def test_reward_on_a_planner_sized_batch():
    generator = torch.Generator().manual_seed(0)
    observations = torch.randn(3, 700, 7, 21, generator=generator) * 3
    reward, terminated = ValveReward().compute(observations, torch.zeros(3, 700, 7, 9))
    assert reward.shape == terminated.shape == (3, 700, 7)
    assert not terminated.any()
    flat, _ = ValveReward().compute(observations.reshape(-1, 21), torch.zeros(1, 9))
    torch.testing.assert_close(reward.reshape(-1), flat)


def test_success_is_within_a_tenth_of_a_radian():
    reward = ValveReward()
    observations = torch.stack(
        [observation_with(v, 1.0) for v in (0.5, 0.95, 1.05, 1.2, 1.0 + 2 * math.pi)]
    )
    assert reward.success(observations).tolist() == [False, True, True, False, True]
    # an episode counts its last step only
    episode = torch.stack([observation_with(1.0, 1.0), observation_with(0.5, 1.0)])
    no_drop = torch.zeros(2, dtype=torch.bool)
    assert not reward.episode_success(episode, no_drop).item()
    assert reward.episode_success(episode.flip(0), no_drop).item()


# ---- episodes ----


def test_reset_distribution():
    env = load(random=123)
    starts, goals = [], []
    for _ in range(200):
        observation = env.reset().observation
        starts.append(observation["valve_angle"][0])
        goals.append(observation["goal_angle"][0])
        np.testing.assert_allclose(observation["claw_qpos"], np.tile(RESET_FINGER_POSE, 3))
        np.testing.assert_allclose(observation["claw_qvel"], 0.0)
    starts, goals = np.array(starts), np.array(goals)
    assert START_ANGLE_RANGE[0] <= starts.min() and starts.max() <= START_ANGLE_RANGE[1]
    assert starts.min() < -0.6 and starts.max() > 0.6  # spread over the range
    magnitudes = np.abs(goals)
    assert (
        GOAL_MAGNITUDE_RANGE[0] <= magnitudes.min() and magnitudes.max() <= GOAL_MAGNITUDE_RANGE[1]
    )
    assert 60 < (goals > 0).sum() < 140  # both directions
    # every episode needs a turn of at least pi/4
    to_turn = np.abs(np.angle(np.exp(1j * (goals - starts))))
    assert to_turn.min() >= math.pi / 4 - 1e-9


def test_episodes_never_terminate():
    torch_env = make_env("valve", seed=2, max_episode_steps=15)
    rollout = torch_env.rollout(15)  # random actions
    assert not rollout["next", "terminated"].any()
    assert rollout["next", "truncated"][-1].item()


def test_reset_pose_is_at_rest(env):
    env.reset()
    start = valve_angle(env)
    for _ in range(5):
        env.step(claw_action(RESET_FINGER_POSE))
    assert valve_angle(env) == pytest.approx(start, abs=1e-6)
    # position servos (kp 2) hold the raised pose against gravity to within a few centiradians
    np.testing.assert_allclose(env.physics.data.qpos[:9], np.tile(RESET_FINGER_POSE, 3), atol=0.05)
    assert np.abs(env.physics.data.qvel).max() < 1e-3


def test_small_random_actions_stay_physical(env):
    env.reset()
    rng = np.random.RandomState(0)
    for _ in range(10):
        env.step(rng.uniform(-0.3, 0.3, 9))
    assert np.isfinite(env.physics.data.qpos).all()
    assert np.abs(env.physics.data.qvel).max() < 20.0
    # fingers stay within their joint limits (up to MuJoCo's soft constraint)
    limits = env.physics.model.jnt_range[:9]
    assert np.all(env.physics.data.qpos[:9] >= limits[:, 0] - 0.05)
    assert np.all(env.physics.data.qpos[:9] <= limits[:, 1] + 0.05)


def ratchet(direction: float) -> list[np.ndarray]:
    """A scripted gait of 5 control steps, turning the valve towards ``direction`` (+-1).

    Lift the fingers and swing them to one side, lower them with the tips curled in, sweep
    them across the spokes to the other side, lift them.
    """
    side = direction * dclaw.ABDUCTION_CTRLRANGE[1]
    lifted, curled_in = (-1.0, 1.0), (0.3, -0.3)
    return [
        claw_action((side, *lifted)),
        claw_action((side, *curled_in)),
        claw_action((0.0, *curled_in)),
        claw_action((-side, *curled_in)),
        claw_action((-side, *lifted)),
    ]


@pytest.mark.parametrize("start", [-0.6, 0.0, 0.6])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_scripted_fingers_turn_the_valve(env, start, direction):
    env.reset()
    with env.physics.reset_context():
        env.physics.named.data.qpos[dclaw.VALVE_JOINT] = start
    gait = ratchet(direction)
    for step in range(15):
        env.step(gait[step % len(gait)])
    # the fingers reach the spokes and turn the valve the commanded way, by over a radian in
    # 2.25 s (about 2 rad or more from these starts)
    assert direction * (valve_angle(env) - start) > 1.0


# ---- options ----


def test_control_timestep_option():
    assert load().control_timestep() == pytest.approx(0.15)
    env = load(control_timestep=0.1)
    assert env.control_timestep() == pytest.approx(0.1)


@pytest.mark.parametrize("bad", [0.0, -0.15, 0.151])
def test_bad_control_timestep_is_named(bad):
    with pytest.raises(ValueError, match="control_timestep"):
        load(control_timestep=bad)


def test_rate_limit_is_5_rad_per_s_over_the_control_step():
    assert load(random=0).task.max_target_step == pytest.approx(0.75)
    assert load(control_timestep=0.1, random=0).task.max_target_step == pytest.approx(0.5)
    assert load(max_joint_speed=None, random=0).task.max_target_step is None
    with pytest.raises(ValueError, match="max_joint_speed"):
        load(max_joint_speed=-5.0)
