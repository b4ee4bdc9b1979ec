"""Unit tests of the Algorithm 1 glue: config profiles and checks, episode metrics, checkpoints."""

import pathlib

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

from pddm_torchrl.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
from pddm_torchrl.config import apply_profile, known_tasks, overridden_keys, validate
from pddm_torchrl.loop import (
    episode_metrics,
    episode_outcomes,
    make_agent,
    make_buffer,
    summarize_episodes,
)
from pddm_torchrl.models import EnsembleDynamics
from pddm_torchrl.rewards import CUBE_GOALS, CUBE_LAYOUT, VALVE_LAYOUT, CubeReward, ValveReward

CONF_DIR = pathlib.Path(__file__).resolve().parents[1] / "conf"


def base_config(**task):
    return OmegaConf.create(
        {
            "seed": 0,
            "iterations": 3,
            "buffer_size": 1000,
            "random_rollouts": 2,
            "random_rollout_length": 5,
            "random_rollouts_per_iteration": 1,
            "num_envs": 2,
            "eval_episodes": 0,
            "video": False,
            "final_video": False,
            "retain_freed_memory": True,
            "resume": False,
            "runs_root": "runs",
            "run_dir": "runs/valve/x",
            "random_policy": {"speed_min": 0.4, "speed_max": 0.5, "hold": 3},
            "task": {"rollouts_per_iteration": 4, "rollout_length": 10, **task},
            "planner": {"name": "mppi", "horizon": 7, "num_samples": 10},
            "model": {"epochs": 2, "batch_size": 500},
            "collector": {"name": "single"},
            "logger": {"backend": "csv"},
            "profile": {"overrides": {"task.rollout_length": 3, "planner.num_samples": 5}},
        }
    )


def test_every_paper_task_has_a_config():
    assert {"valve", "cube", "cube8", "handwriting", "handwriting_arbitrary", "baoding"} <= set(
        known_tasks()
    )


@pytest.mark.parametrize(
    ("task", "noise_std"), [("valve", 0.3), ("baoding", 0.3), ("cube", 0.3), ("handwriting", 0.9)]
)
def test_mppi_noise_std_comes_from_the_task_or_the_default(task, noise_std):
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        cfg = compose("config", [f"+task={task}"])
    assert cfg.planner.noise_std == noise_std


@pytest.mark.parametrize(
    ("task", "frame"), [("cube", "CubeFaceFrame"), ("cube8", "CubeFaceFrame"), ("valve", None)]
)
def test_the_cube_tasks_fit_their_model_in_the_face_frame_by_default(task, frame):
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        cfg = compose("config", [f"+task={task}"])
    _, model, _ = make_agent(cfg, cfg.task.name, dict(cfg.task.options))
    assert (type(model.frame).__name__ if model.frame is not None else None) == frame


def test_profile_applies_except_where_the_command_line_spoke():
    cfg = base_config()
    apply_profile(cfg, ["+task=valve", "planner.num_samples=64"])
    assert cfg.task.rollout_length == 3
    assert cfg.planner.num_samples == 10  # the command line's value is kept (set by Hydra)
    assert overridden_keys(["++a.b=1", "+c=2", "d"]) == {"a.b", "c"}


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("planner.horizon", -1, "planner.horizon must be a positive integer"),
        ("task.rollout_length", 0, "task.rollout_length must be a positive integer"),
        ("num_envs", 3, "multiple of num_envs"),
        ("iterations", -2, "iterations must be a non-negative integer"),
        ("random_rollout_length", 0, "random_rollout_length must be a positive integer"),
        (
            "random_rollouts_per_iteration",
            -1,
            "random_rollouts_per_iteration must be a non-negative integer",
        ),
        ("retain_freed_memory", "yes", "retain_freed_memory must be true or false"),
        ("buffer_size", 5, r"buffer_size \(5\) must be at least model.batch_size \(500\)"),
        ("buffer_size", 0, "buffer_size must be a positive integer"),
        ("buffer_size", -1, "buffer_size must be a positive integer"),
        ("seed", -1, "seed must be a non-negative integer"),
        (
            "logger.backend",
            "foo",
            r"logger.backend must be one of \['csv', 'wandb', 'tensorboard'\]",
        ),
        ("planner.gama", 5, r"unknown planner key\(s\) \['gama'\] for planner 'mppi'.*'gamma'"),
        ("foo", 1, r"unknown top-level key\(s\) \['foo'\]; accepted keys: \[.*'seed'"),
        ("seed", 2**32, r"seed must be below 2\*\*32"),
        ("seed", 1.5, "seed must be a non-negative integer"),
        ("video", "yes", "video must be true or false"),
        ("final_video", 1, "final_video must be true or false"),
        ("resume", 5, "resume must be true, false or a run directory, got 5"),
        ("runs_root", "", "runs_root must be a non-empty path"),
        ("random_policy.hold", 0, "random_policy.hold must be a positive integer"),
        ("random_policy.speed", 1, r"unknown random_policy key\(s\) \['speed'\].*'speed_max'"),
        ("task.rollouts", 3, r"unknown task key\(s\) \['rollouts'\].*'rollouts_per_iteration'"),
        ("task.noise_std", 0.3, None),  # read by the planner group: accepted for every task
        ("model.hiden_sizes", [8], r"unknown model key\(s\) \['hiden_sizes'\] for model 'ens"),
        ("model.name", "gp", r"Unknown model.name 'gp'; accepted values are \['ensemble'"),
        ("model.hidden_sizes", [64, 0], "model.hidden_sizes must be a list of positive integers"),
        ("model.lr", float("inf"), r"model.lr must be a finite number in \(0.0, inf\)"),
        ("model.validation_fraction", 1.0, r"validation_fraction must be .* in \[0.0, 1.0\)"),
        ("model.warm_start", "no", "model.warm_start must be true or false"),
        ("model.rollout_steps", 0, "model.rollout_steps must be a positive integer"),
        ("model.rollout_epochs", -1, "model.rollout_epochs must be a non-negative integer"),
        ("model.fit_dtype", "int8", "model.fit_dtype must be one of"),
        ("collector.name", "async", r"Unknown collector.name 'async'; accepted .*'multi_sync'"),
        ("collector.workers", 2, r"unknown collector key\(s\) \['workers'\] for collector"),
        ("collector.env_batch", "thread", r"Unknown collector.env_batch 'thread'"),
        ("logger.projet", "x", r"unknown logger key\(s\) \['projet'\] for logger backend 'csv'"),
        ("profile.override", {}, r"unknown profile key\(s\) \['override'\]"),
    ],
)
def test_validate_names_the_bad_key(key, value, message):
    cfg = base_config()
    OmegaConf.update(cfg, key, value, force_add=True)
    if message is None:
        validate(cfg)
        return
    with pytest.raises(ValueError, match=message):
        validate(cfg)


def valve_observation(angle_error: float) -> torch.Tensor:
    observation = torch.zeros(VALVE_LAYOUT.dim)
    observation[VALVE_LAYOUT.slice("valve_angle")] = angle_error
    return observation


def test_episode_metrics_count_complete_episodes_only():
    # trajectory 0: 3 steps ending at the goal (done); trajectory 1: 2 steps, cut off (not done)
    errors = [1.0, 0.5, 0.05, 1.0, 1.0]
    traj_ids = torch.tensor([0, 0, 0, 1, 1])
    done = torch.tensor([False, False, True, False, False]).unsqueeze(-1)
    batch = TensorDict(
        {
            "collector": {"traj_ids": traj_ids},
            "observation": torch.stack([valve_observation(e) for e in [2.0, *errors[:-1]]]),
            "next": {
                "observation": torch.stack([valve_observation(e) for e in errors]),
                "reward": torch.arange(5.0).unsqueeze(-1),
                "done": done,
                "terminated": torch.zeros(5, 1, dtype=torch.bool),
            },
        },
        batch_size=[5],
    )
    metrics = episode_metrics(batch, ValveReward())
    assert metrics.pop("original_score") == pytest.approx(-(2.0 + 1.0 + 0.5 + 0.05) / 4)
    assert metrics == {
        "episodes": 1,
        "episode_reward": 3.0,
        "episode_length": 3.0,
        "success_rate": 1.0,
        "drop_rate": 0.0,
    }


def cube_episode(goal: str, yaw: float, heights: list[float]) -> TensorDict:
    """One cube episode at a fixed yaw, one step per cube height (a drop below 0.14 m)."""
    observation = torch.zeros(len(heights), CUBE_LAYOUT.dim)
    observation[:, CUBE_LAYOUT.slice("goal_rpy")] = torch.tensor(CUBE_GOALS[goal])
    observation[:, CUBE_LAYOUT.slice("cube_rpy")] = torch.tensor([0.0, 0.0, yaw])
    observation[:, CUBE_LAYOUT.slice("cube_position")] = torch.tensor([[0, 0, h] for h in heights])
    dropped = torch.tensor(heights).unsqueeze(-1) < CubeReward.drop_height
    done = torch.zeros_like(dropped)
    done[-1] = True
    return TensorDict(
        {
            "observation": observation,
            "next": {
                "observation": observation,
                "reward": torch.zeros_like(dropped, dtype=torch.float32),
                "done": done,
                "terminated": dropped,
            },
        },
        batch_size=[len(heights)],
    )


def test_episode_metrics_split_success_drops_and_measures_by_goal():
    episodes = [
        cube_episode("left_90", yaw=torch.pi / 2, heights=[0.24, 0.24]),  # reached and held
        cube_episode("left_90", yaw=torch.pi / 2, heights=[0.24, 0.10]),  # reached, then dropped
        cube_episode("down_45", yaw=0.0, heights=[0.24, 0.24, 0.24]),  # missed, pi/4 away
    ]
    batch = torch.cat(episodes)
    batch["collector", "traj_ids"] = torch.tensor([0, 0, 1, 1, 2, 2, 2])
    metrics = episode_metrics(batch, CubeReward())
    assert metrics["success_rate"] == pytest.approx(1 / 3)
    goal_columns = {key: value for key, value in metrics.items() if "/" in key}
    assert goal_columns == {
        "episodes/down_45": 1,
        "success_rate/down_45": 0.0,
        "drop_rate/down_45": 0.0,
        "episodes/left_90": 2,
        "success_rate/left_90": 0.5,
        "drop_rate/left_90": 0.5,
        "goal_reached/down_45": 0.0,
        "goal_reached/left_90": 1.0,
        "original_score/down_45": pytest.approx(-torch.pi / 4),
        "original_score/left_90": 0.0,
    }
    assert metrics["goal_reached"] == pytest.approx(2 / 3)


def test_episode_outcomes_hold_one_record_per_episode_in_order():
    episodes = [
        cube_episode("left_90", yaw=torch.pi / 2, heights=[0.24, 0.10]),  # reached, then dropped
        cube_episode("down_45", yaw=0.0, heights=[0.24, 0.24, 0.24]),  # missed, pi/4 away
    ]
    batch = torch.cat(episodes)
    batch["collector", "traj_ids"] = torch.tensor([0, 0, 1, 1, 1])
    outcomes = episode_outcomes(batch, CubeReward())
    assert [(o["goal"], o["length"], o["success"], o["dropped"]) for o in outcomes] == [
        ("left_90", 2, False, True),
        ("down_45", 3, False, False),
    ]
    assert [o["goal_reached"] for o in outcomes] == [1.0, 0.0]
    # the reset's observation is step 0: the drop came with the second transition
    assert [o.get("drop") for o in outcomes] == [{"step": 2}, None]
    assert summarize_episodes(outcomes) == episode_metrics(batch, CubeReward())
    assert summarize_episodes([])["episodes"] == 0


def test_checkpoint_round_trip_and_errors(tmp_path):
    model = EnsembleDynamics(4, 2, hidden_sizes=(8,))
    buffer = make_buffer(16)
    buffer.extend(TensorDict({"observation": torch.randn(5, 4)}, batch_size=[5]))
    config = OmegaConf.create({"seed": 3})
    save_checkpoint(tmp_path, model=model, buffer=buffer, state={"iteration": 4}, config=config)
    save_checkpoint(tmp_path, model=model, buffer=buffer, state={"iteration": 5}, config=config)
    assert find_checkpoint(tmp_path).name == "checkpoint"
    assert not (tmp_path / "checkpoint.tmp").exists() and not (tmp_path / "checkpoint.old").exists()
    assert (tmp_path / "checkpoint.prev" / "COMPLETE").is_file()  # the fallback

    restored_model, restored_buffer = EnsembleDynamics(4, 2, hidden_sizes=(8,)), make_buffer(16)
    state = load_checkpoint(tmp_path, model=restored_model, buffer=restored_buffer)
    assert state["iteration"] == 5 and len(restored_buffer) == 5
    torch.testing.assert_close(restored_buffer[:]["observation"], buffer[:]["observation"])
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(restored_model.state_dict()[name], tensor)

    with pytest.raises(FileNotFoundError, match="No complete checkpoint"):
        find_checkpoint(tmp_path / "checkpoint")
    with pytest.raises(RuntimeError, match="size mismatch for observation_normalizer"):
        load_checkpoint(tmp_path, model=EnsembleDynamics(6, 2, hidden_sizes=(8,)), buffer=buffer)
    for folder in ("checkpoint", "checkpoint.prev"):  # both damaged: nothing to fall back to
        (tmp_path / folder / "state.pt").write_bytes(b"not a checkpoint")
    with pytest.warns(UserWarning, match="using the previous checkpoint"):
        with pytest.raises(RuntimeError, match="corrupt checkpoint: .*state.pt: size"):
            load_checkpoint(tmp_path, model=restored_model, buffer=restored_buffer)


def test_validate_accepts_the_planner_groups_and_a_small_simulator_buffer():
    for planner in ("mppi", "cem", "random_shooting"):
        with initialize_config_dir(str(CONF_DIR), version_base=None):
            cfg = compose("config", ["+task=valve", f"planner={planner}"])
        validate(cfg)
    cfg = base_config()
    cfg.model, cfg.buffer_size = {"fit": False}, 10  # nothing is fitted: no batch size
    validate(cfg)
