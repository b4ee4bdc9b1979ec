"""Contract tests shared by every task: specs, seeding, rewards, clipping, rendering, errors."""

import inspect

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from pddm_torchrl.envs import TASKS, make_env, make_reward, task_options

VARIANTS = [
    ("valve", {}),
    ("cube", {"num_goals": 2}),
    ("cube", {"num_goals": 8}),
    ("handwriting", {"trajectory": "fixed"}),
    ("handwriting", {"trajectory": "random"}),
    ("baoding", {"direction": "ccw"}),
    ("baoding", {"direction": "cw"}),
]
IDS = [task + "".join(f"-{v}" for v in options.values()) for task, options in VARIANTS]
TABLE2_DIMS = {"valve": (21, 9), "cube": (46, 24), "handwriting": (48, 24), "baoding": (40, 24)}


def scripted_actions(env, steps: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    shape = (steps, *env.action_spec.shape)
    return torch.rand(shape, generator=generator) * 1.6 - 0.8


def play(env, actions: torch.Tensor):
    """Reset and step ``env`` through ``actions``; stops at the first done."""
    td = env.reset()
    steps = []
    for action in actions:
        td["action"] = action
        td = env.step(td)
        steps.append(td.clone())
        if td["next", "done"].any():
            break
        td = step_mdp(td)
    return torch.stack(steps)


def test_registry_covers_the_paper_tasks():
    assert set(TASKS) == {"valve", "cube", "handwriting", "baoding"}
    assert {task for task, _ in VARIANTS} == set(TASKS)


def test_unknown_task_lists_the_known_tasks():
    with pytest.raises(ValueError, match="valve.*|.*baoding"):
        make_env("pen")


def test_unknown_option_is_named():
    with pytest.raises(TypeError, match="colour"):
        make_env("valve", colour="red")


@pytest.mark.parametrize(("task", "options"), VARIANTS, ids=IDS)
def test_specs_and_dimensions(task, options):
    env = make_env(task, seed=0, max_episode_steps=4, **options)
    check_env_specs(env)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    layout = make_reward(task).layout
    assert obs_dim == layout.dim
    assert act_dim == TABLE2_DIMS[task][1]
    assert env.observation_spec["observation"].dtype == torch.float32
    assert (env.action_spec.space.low == -1).all() and (env.action_spec.space.high == 1).all()


@pytest.mark.parametrize(("task", "options"), VARIANTS, ids=IDS)
def test_same_seed_same_episode(task, options):
    first = make_env(task, seed=7, **options)
    second = make_env(task, seed=7, **options)
    actions = scripted_actions(first, 6)
    a, b = play(first, actions), play(second, actions)
    torch.testing.assert_close(a["observation"], b["observation"], rtol=0, atol=0)
    torch.testing.assert_close(a["next", "reward"], b["next", "reward"], rtol=0, atol=0)


@pytest.mark.parametrize(("task", "options"), VARIANTS, ids=IDS)
def test_env_reward_is_the_reward_module(task, options):
    env = make_env(task, seed=1, **options)
    rollout = play(env, scripted_actions(env, 12, seed=1))
    reward = make_reward(task)
    scored = reward(rollout.select("action", ("next", "observation")).clone())
    torch.testing.assert_close(scored["next", "reward"], rollout["next", "reward"])
    assert torch.equal(scored["next", "terminated"], rollout["next", "terminated"])

    # batched and one-by-one calls agree, also with an extra leading dim
    one_by_one = torch.stack(
        [reward.compute(step["next", "observation"], step["action"])[0] for step in rollout]
    )
    batched, _ = reward.compute(rollout["next", "observation"], rollout["action"])
    torch.testing.assert_close(batched, one_by_one)
    doubled = torch.stack([rollout["next", "observation"]] * 2)
    rewards_2d, terminated_2d = reward.compute(doubled, torch.stack([rollout["action"]] * 2))
    assert rewards_2d.shape == terminated_2d.shape == (2, len(rollout))
    torch.testing.assert_close(rewards_2d[1], batched)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_reward_rejects_wrong_shapes(task):
    reward = make_reward(task)
    dim, act = reward.layout.dim, reward.action_dim
    with pytest.raises(ValueError, match=str(dim)):
        reward.compute(torch.zeros(5, dim + 1), torch.zeros(5, act))
    with pytest.raises(ValueError, match=str(act)):
        reward.compute(torch.zeros(5, dim), torch.zeros(5, act + 2))
    with pytest.raises(KeyError):
        reward(TensorDict({"action": torch.zeros(5, act)}, batch_size=[5]))


@pytest.mark.parametrize("task", sorted(TASKS))
def test_out_of_range_actions_are_clipped(task):
    env_clipped, env_large = make_env(task, seed=3), make_env(task, seed=3)
    actions = scripted_actions(env_clipped, 3, seed=3).sign()
    a = play(env_clipped, actions)
    b = play(env_large, actions * 5.0)
    torch.testing.assert_close(a["next", "observation"], b["next", "observation"])


@pytest.mark.parametrize("task", sorted(TASKS))
def test_rendered_frame_is_not_blank(task):
    env = make_env(task, seed=0, from_pixels=True, render_kwargs={"height": 64, "width": 80})
    td = env.reset()
    pixels = td["pixels"]
    assert pixels.shape == (64, 80, 3) and pixels.dtype == torch.uint8
    assert pixels.float().std() > 5.0  # a real scene, not one flat colour


@pytest.mark.parametrize("task", sorted(TASKS))
def test_options_have_defaults(task):
    # every task option has a default, so make_env(task) works with no options
    assert all(default is not inspect.Parameter.empty for default in task_options(task).values())
