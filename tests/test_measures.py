"""Episode measures: the paper's baoding rotation and turns, the original code's scores."""

import math

import pytest
import torch

from pddm_torchrl.envs import make_env
from pddm_torchrl.rewards import BaodingReward, CubeReward, HandwritingReward, ValveReward

CENTRE = (-0.015, -0.206)  # the targets' ellipse centre (m), docs/tasks.md
HEIGHT = 0.167  # the target height (m)


def baoding_episode(ball_degrees, target_step_degrees=6.0, radius=0.028):
    """``[T, 40]`` observations: the ball pair at the given angles (degrees, ball 1 -> ball 2
    from world +x), the targets turning by ``target_step_degrees`` per step from -120 degrees."""
    ball_angles = torch.deg2rad(torch.as_tensor(ball_degrees, dtype=torch.float32))
    steps = torch.arange(len(ball_angles), dtype=torch.float32)
    target_angles = torch.deg2rad(-120.0 + target_step_degrees * steps)
    centre = torch.tensor(CENTRE)
    balls = radius * torch.stack([torch.cos(ball_angles), torch.sin(ball_angles)], -1)
    targets = torch.stack([0.03 * torch.cos(target_angles), 0.04 * torch.sin(target_angles)], -1)
    observations = torch.zeros(len(ball_angles), 40)
    observations[:, 24:26], observations[:, 30:32] = centre - balls, centre + balls
    observations[:, 36:38], observations[:, 38:40] = centre - targets, centre + targets
    observations[:, [26, 32]] = HEIGHT
    return observations


def no_drop(length):
    return torch.zeros(length, dtype=torch.bool)


def test_ccw_rotation_of_200_degrees_turns_90_and_180():
    observations = baoding_episode(torch.linspace(-120.0, 80.0, 41))
    measures = BaodingReward().episode_measures(observations, no_drop(41))
    assert measures["rotation"] == pytest.approx(200.0, abs=1e-3)
    assert measures["turn90"] == measures["turn180"] == 1.0
    assert set(measures) == {"original_score", "rotation", "turn90", "turn180"}


def test_cw_rotation_with_cw_targets_is_positive():
    observations = baoding_episode(torch.linspace(-120.0, -320.0, 41), target_step_degrees=-6.0)
    reward = BaodingReward()
    assert float(reward.commanded_direction(observations)) == -1.0
    measures = reward.episode_measures(observations, no_drop(41))
    assert measures["rotation"] == pytest.approx(200.0, abs=1e-3)
    assert measures["turn180"] == 1.0


def test_rotation_unwraps_through_180_degrees():
    # 150 -> 250 degrees: atan2 jumps from +180 to -180 halfway
    observations = baoding_episode(torch.linspace(150.0, 250.0, 21))
    running = BaodingReward().rotation(observations, no_drop(21))
    torch.testing.assert_close(running, torch.linspace(0.0, 100.0, 21), atol=1e-3, rtol=0)
    measures = BaodingReward().episode_measures(observations, no_drop(21))
    assert (measures["turn90"], measures["turn180"]) == (1.0, 0.0)


def test_a_drop_stops_counting():
    # 5 degrees a step; the drop at observation 21 keeps observations 0..20, i.e. 100 degrees
    observations = baoding_episode(torch.linspace(-120.0, 80.0, 41))
    terminated = no_drop(41)
    terminated[21] = True
    measures = BaodingReward().episode_measures(observations, terminated.unsqueeze(-1))
    assert measures["rotation"] == pytest.approx(100.0, abs=1e-3)
    assert (measures["turn90"], measures["turn180"]) == (1.0, 0.0)
    # the same turn ending at the drop, as an env episode does
    measures = BaodingReward().episode_measures(observations[:22], terminated[:22])
    assert measures["rotation"] == pytest.approx(100.0, abs=1e-3)


def test_a_turn_reached_before_the_drop_counts():
    observations = baoding_episode(torch.linspace(-120.0, 80.0, 41))
    terminated = no_drop(41)
    terminated[-1] = True
    measures = BaodingReward().episode_measures(observations, terminated)
    assert measures["rotation"] == pytest.approx(195.0, abs=1e-3)
    assert measures["turn180"] == 1.0


def test_rotation_against_the_commanded_direction_is_negative():
    observations = baoding_episode(torch.linspace(-120.0, -220.0, 21))  # cw balls, ccw targets
    measures = BaodingReward().episode_measures(observations, no_drop(21))
    assert measures["rotation"] == pytest.approx(-100.0, abs=1e-3)
    assert measures["turn90"] == measures["turn180"] == 0.0


def test_a_turn_reached_then_undone_counts_as_reached():
    degrees = torch.cat([torch.linspace(0.0, 100.0, 21), torch.linspace(95.0, 50.0, 10)])
    measures = BaodingReward().episode_measures(baoding_episode(degrees), no_drop(31))
    assert measures["rotation"] == pytest.approx(50.0, abs=1e-3)
    assert (measures["turn90"], measures["turn180"]) == (1.0, 0.0)


def test_one_step_episode():
    reward = BaodingReward()
    observations = baoding_episode([30.0], target_step_degrees=-6.0)
    assert float(reward.commanded_direction(observations)) == 1.0  # no turn seen: ccw
    assert reward.episode_measures(observations, no_drop(1))["rotation"] == 0.0


def test_baoding_drop_record_names_the_fallen_ball_and_where_it_left():
    observations = baoding_episode(torch.linspace(0.0, 30.0, 6))
    observations[4, 24:27] += torch.tensor([0.01, -0.02, 0.0])  # ball 1 slips towards -y ...
    observations[5, 24:27] = torch.tensor([0.0, -0.25, 0.05])  # ... and falls off the wrist
    terminated = BaodingReward().dropped(observations)
    record = BaodingReward().episode_drop(observations, terminated)
    assert (record["step"], record["balls"]) == (5, [1])
    torch.testing.assert_close(
        torch.tensor(record["held_positions"]), observations[4, [24, 25, 26, 30, 31, 32]].view(2, 3)
    )
    assert record["drop_positions"][0] == pytest.approx([0.0, -0.25, 0.05])
    assert BaodingReward().episode_drop(observations[:5], no_drop(5)) is None


def test_baoding_original_score_is_the_xy_distances_over_the_last_5_steps():
    observations = baoding_episode(torch.full((7,), -120.0), target_step_degrees=0.0)
    observations[:, 24:26] = observations[:, 36:38]  # balls at their targets
    observations[:, 30:32] = observations[:, 38:40]
    observations[:, 24] += 0.01 * torch.arange(7.0)  # ball 1: 0, 1, ..., 6 cm off in x
    observations[:, 31] += 0.02  # ball 2: 2 cm off in y
    observations[:, 26] += 0.05  # heights do not count
    measures = BaodingReward().episode_measures(observations, no_drop(7))
    # last 5 steps: d1 = 2..6 cm (mean 4 cm), d2 = 2 cm
    assert measures["original_score"] == pytest.approx(-0.06, abs=1e-6)


def test_valve_original_score():
    observations = torch.zeros(7, 21)
    observations[:, 20] = 3.0  # goal angle
    errors = torch.tensor([2.0, 2.0, 0.1, -0.2, 0.3, -0.4, 0.5])
    observations[:, 18] = 3.0 + errors
    observations[-1, 18] -= 2 * math.pi  # the same error one turn away
    measures = ValveReward().episode_measures(observations, no_drop(7))
    assert measures == {"original_score": pytest.approx(-0.3, abs=1e-5)}


def test_cube_original_score():
    observations = torch.zeros(3, 43)
    observations[:, 26] = 0.24
    observations[:, 42] = -math.pi + 0.2  # goal yaw
    observations[:, 29] = math.pi - 0.1  # cube yaw: 0.3 rad from the goal, across +-pi
    observations[:, 27] = torch.tensor([0.4, 0.4, 0.0])  # cube roll
    # errors ||(0.4, 0, -0.3)|| = 0.5, 0.5, then 0.3; fewer than 5 steps: all of them
    measures = CubeReward().episode_measures(observations, no_drop(3))
    assert measures["original_score"] == pytest.approx(-(0.5 + 0.5 + 0.3) / 3, abs=1e-5)
    assert measures["goal_reached"] == 0.0  # 0.3 rad at best: outside the 0.25 rad band


def test_cube_goal_reached_counts_a_goal_held_once_but_not_a_drop_at_it():
    observations = torch.zeros(4, 43)
    observations[:, 26] = torch.tensor([0.24, 0.24, 0.24, 0.03])  # dropped at the last step
    observations[:, 42] = 1.0  # goal yaw
    reward = CubeReward()
    observations[:, 29] = torch.tensor([0.0, 1.0, 0.2, 1.0])  # within the band at step 2 only
    terminated = torch.tensor([False, False, False, True])
    assert reward.episode_measures(observations, terminated)["goal_reached"] == 1.0
    observations[:, 29] = torch.tensor([0.0, 0.2, 0.4, 1.0])  # at the goal only as it drops
    assert reward.episode_measures(observations, terminated)["goal_reached"] == 0.0


def test_handwriting_measures_are_the_means_of_its_success_rule():
    measures = HandwritingReward().episode_measures(torch.zeros(4, 48), no_drop(4))
    assert measures == {"tracking_error": 0.0, "tip_height": 0.0}  # and no original_score


def test_handwriting_held_still_misses_the_fixed_stroke_by_about_its_mean_radius():
    # the stroke's centre is the rest point: holding still is off by the stroke's mean radius
    env = make_env("handwriting", seed=0, max_episode_steps=100)
    rollout = env.rollout(100, lambda td: td.set("action", torch.zeros(24)))
    env.close()
    observations, terminated = rollout["next", "observation"], rollout["next", "terminated"]
    measures = HandwritingReward().episode_measures(observations, terminated)
    phase = 2 * math.pi * torch.arange(1, 101) / 100
    radius = torch.hypot(0.015 * phase.sin(), 0.01 * (2 * phase).sin()).mean()
    assert measures["tracking_error"] == pytest.approx(float(radius), abs=5e-4)
    assert measures["tip_height"] < HandwritingReward.success_height
    assert not HandwritingReward().episode_success(observations, terminated)


def test_episode_measures_reject_batches():
    with pytest.raises(ValueError, match=r"\[T, D\]"):
        BaodingReward().episode_measures(torch.zeros(2, 3, 40), torch.zeros(2, 3, dtype=bool))


def test_env_rollout_with_zero_actions():
    env = make_env("baoding", seed=0, max_episode_steps=10)
    rollout = env.rollout(10, lambda td: td.set("action", torch.zeros(24)))
    env.close()
    measures = BaodingReward().episode_measures(
        rollout["next", "observation"], rollout["next", "terminated"]
    )
    assert set(measures) == {"original_score", "rotation", "turn90", "turn180"}
    assert all(math.isfinite(value) for value in measures.values())
    assert abs(measures["rotation"]) < 10.0
    assert measures["turn90"] == 0.0
    assert -0.3 < measures["original_score"] < 0.0  # both balls within 15 cm of their targets
