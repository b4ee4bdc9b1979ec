"""Planners on a point mass with exact dynamics (with and without an ensemble dimension)."""

from __future__ import annotations

import math
import pathlib
import warnings

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, ParallelEnv, TransformedEnv
from torchrl.weight_update import SharedMemWeightSyncScheme

from pddm_torchrl.loop import make_planner as make_planner_from_config
from pddm_torchrl.planners import (
    CEMPlanner,
    FilteredMPPIPlanner,
    RandomShootingPlanner,
    filter_matrix,
)

DT = 0.1
DIM = 2
PLANNERS = {
    "random_shooting": (RandomShootingPlanner, {"num_samples": 256}),
    "cem": (CEMPlanner, {"num_samples": 64, "num_elites": 8, "iterations": 3}),
    "mppi": (FilteredMPPIPlanner, {"num_samples": 128, "gamma": 10.0, "beta": 0.7}),
}


class PointMass(nn.Module):
    """Exact dynamics ``s' = s + gain * DT * a`` of a 2-D point mass, the step a linear layer.

    With ``gains`` (one per member) it is an ensemble obeying the rank rule: an observation
    with as many dims as the action is shared by the members, one with one more dim holds a
    state per member; the output is ``[E, *B, DIM]``.
    """

    def __init__(self, gains: list[float] | None = None):
        super().__init__()
        self.step = nn.Linear(DIM, DIM, bias=False)
        with torch.no_grad():
            self.step.weight.copy_(DT * torch.eye(DIM))
        self.register_buffer("gains", None if gains is None else torch.tensor(gains))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        delta = self.step(action)
        if self.gains is None:
            return observation + delta
        return observation + self.gains.reshape(-1, *[1] * action.ndim) * delta


def make_model(ensemble: bool) -> TensorDictModule:
    dynamics = PointMass([0.8, 1.0, 1.2] if ensemble else None)
    return TensorDictModule(dynamics, ["observation", "action"], [("next", "observation")])


def distance_reward(next_observation: torch.Tensor) -> torch.Tensor:
    return -next_observation.norm(dim=-1, keepdim=True)


def make_reward() -> TensorDictModule:
    return TensorDictModule(distance_reward, [("next", "observation")], [("next", "reward")])


def make_planner(name: str, ensemble: bool = False, seed: int = 0, **options):
    planner_class, defaults = PLANNERS[name]
    return planner_class(
        make_model(ensemble),
        make_reward(),
        Bounded(-1.0, 1.0, shape=(DIM,)),
        generator=torch.Generator().manual_seed(seed),
        **{"horizon": 5, **defaults, **options},
    )


class PointMassEnv(EnvBase):
    """The real system: the point mass starting in ``[0.5, 1]^2``, the goal at the origin."""

    def __init__(self, batch_size=(), seed: int = 0):
        super().__init__(batch_size=torch.Size(batch_size))
        shape = (*self.batch_size, DIM)
        self.observation_spec = Composite(observation=Unbounded(shape=shape), shape=self.batch_size)
        self.action_spec = Bounded(-1.0, 1.0, shape=shape)
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1))
        self.rng = torch.Generator().manual_seed(seed)

    def _reset(self, tensordict):
        start = 0.5 + 0.5 * torch.rand((*self.batch_size, DIM), generator=self.rng)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool)
        return TensorDict(
            observation=start, done=done, terminated=done.clone(), batch_size=self.batch_size
        )

    def _step(self, tensordict):
        position = tensordict["observation"] + DT * tensordict["action"].clamp(-1, 1)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool)
        return TensorDict(
            observation=position,
            reward=distance_reward(position),
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        self.rng.manual_seed(seed if seed is not None else 0)


def make_env(planner, batch_size=(), seed: int = 0) -> TransformedEnv:
    env = TransformedEnv(PointMassEnv(batch_size, seed), InitTracker())
    env.append_transform(planner.make_tensordict_primer())
    return env


def make_mppi_env() -> TransformedEnv:
    return make_env(make_planner("mppi"))


# ---- closed loop ----


@pytest.mark.parametrize("ensemble", [False, True], ids=["single", "ensemble"])
@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_planner_drives_point_mass_to_goal(name, ensemble):
    planner = make_planner(name, ensemble)
    env = make_env(planner, batch_size=(4,))
    rollout = env.rollout(25, planner)
    final_distance = rollout["next", "observation"][:, -1].norm(dim=-1)
    start_distance = rollout["observation"][:, 0].norm(dim=-1)
    assert (start_distance > 0.7).all()
    assert (final_distance < 0.1).all(), final_distance


def test_mppi_bfloat16_model_reaches_goal():
    planner = make_planner("mppi", ensemble=True, model_dtype=torch.bfloat16)
    rollout = make_env(planner, batch_size=(4,)).rollout(25, planner)
    assert (rollout["next", "observation"][:, -1].norm(dim=-1) < 0.1).all()


def test_mppi_more_samples_not_worse():
    def episode_return(num_samples):
        planner = make_planner("mppi", num_samples=num_samples, beta=0.3, noise_std=0.3)
        rollout = make_env(planner, batch_size=(16,), seed=1).rollout(12, planner)
        return rollout["next", "reward"].sum(-2).mean()

    assert episode_return(256) >= episode_return(4)


# ---- sampling ----


def test_filtered_noise_has_the_covariance_of_eq_3_4():
    beta, noise_std = 0.6, 0.9
    planner = make_planner("mppi", num_samples=20000, beta=beta, noise_std=noise_std, horizon=7)
    noise = planner.filtered_noise(planner.sample_noise(torch.Size()))  # [N, H, A]
    samples = noise.permute(0, 2, 1).reshape(-1, 7)
    empirical = samples.T @ samples / samples.shape[0]
    # Unrolling n_t = beta u_t + (1 - beta) n_{t-1} step by step gives the covariance.
    state = torch.zeros(7)  # coefficients of n_t on u_0..u_6
    rows = []
    for t in range(7):
        state = (1 - beta) * state
        state[t] += beta
        rows.append(state.clone())
    coefficients = torch.stack(rows)
    expected = noise_std**2 * coefficients @ coefficients.T
    assert torch.allclose(empirical, expected, atol=0.02)
    lag_one = torch.diagonal(empirical, 1) / torch.diagonal(empirical)[:-1]
    assert (lag_one > 0.3).all()  # smooth in time, unlike white noise


def test_filter_matrix_is_the_unrolled_recursion():
    beta = 0.7
    matrix = filter_matrix(4, beta)
    u = torch.randn(4)
    n, previous = [], 0.0
    for t in range(4):
        previous = beta * u[t] + (1 - beta) * previous
        n.append(previous)
    assert torch.allclose(matrix @ u, torch.stack(n), atol=1e-6)


def test_narrow_fraction_scales_the_last_samples():
    planner = make_planner("mppi", num_samples=1000, narrow_fraction=0.1, narrow_scale=0.3)
    noise = planner.filtered_noise(planner.sample_noise(torch.Size()))
    wide, narrow = noise[:900].std(), noise[900:].std()
    assert torch.isclose(narrow / wide, torch.tensor(0.3), rtol=0.15)


def one_dim_mppi(**options) -> FilteredMPPIPlanner:
    """MPPI on the line ``s' = s + a`` (reward ``s'``) whose noise is the raw draws."""
    model = TensorDictModule(Line(), ["observation", "action"], [("next", "observation")])
    reward = TensorDictModule(lambda s: s, [("next", "observation")], [("next", "reward")])
    options = {"action_spec": Bounded(-1.0, 1.0, shape=(1,)), "noise_std": 1.0, **options}
    return FilteredMPPIPlanner(model, reward, filter="action", horizon=3, num_samples=2, **options)


def test_action_filter_without_noise_holds_the_last_action():
    planner = make_planner("mppi", filter="action", beta=0.3)
    last_action = torch.tensor([[0.4, -0.7], [0.1, 0.9]])  # [B, A]
    plan = last_action.unsqueeze(-2).expand(2, 5, DIM)
    candidates = planner.candidates(plan, last_action, torch.zeros(2, 128, 5, DIM))
    assert torch.allclose(candidates, last_action[:, None, None, :].expand_as(candidates))


def test_action_filter_follows_the_original_recurrence_then_clips():
    planner = one_dim_mppi(beta=0.5)
    plan = torch.tensor([[0.2], [0.4], [-0.2]])  # mu [H, A]
    noise = torch.tensor([[[0.1], [-0.2], [0.3]], [[2.0], [0.0], [0.0]]])  # [N, H, A]
    candidates = planner.candidates(plan, torch.tensor([0.6]), noise)
    # a_0 = 0.5 (mu_0 + u_0) + 0.5 a_prev, a_t = 0.5 (mu_t + u_t) + 0.5 a_{t-1}; the clip into
    # [-1, 1] comes after the recursion (a_0 = 1.4 of the second sample still feeds a_1)
    expected = torch.tensor([[[0.45], [0.325], [0.2125]], [[1.0], [0.9], [0.35]]])
    assert torch.allclose(candidates, expected)


def test_action_filter_starts_from_the_box_centre_after_a_reset():
    planner = one_dim_mppi(beta=0.5, action_spec=Bounded(0.0, 1.0, shape=(1,)))
    previous_plan = torch.tensor([0.9, 0.2, 0.2]).reshape(1, 3, 1).expand(2, 3, 1)
    is_init = torch.tensor([[True], [False]])
    _, plan, _ = planner.plan_step(
        torch.zeros(2, 1), previous_plan, is_init, torch.zeros(2, 2, 3, 1)
    )
    # without noise every candidate is the filtered mean: from the centre 0.5 after the reset,
    # else from the executed 0.9 over the shifted mean (0.2, 0.2, 0.2)
    assert torch.allclose(plan[0], torch.full((3, 1), 0.5))
    assert torch.allclose(plan[1], torch.tensor([[0.55], [0.375], [0.2875]]))


# ---- warm start and batching ----


def test_warm_start_shifts_by_one_and_resets_flagged_envs():
    planner = make_planner("mppi")
    previous = torch.randn(3, 5, DIM)
    is_init = torch.tensor([[False], [True], [False]])
    warm, last_action = planner.warm_start(previous, is_init)
    for env in (0, 2):
        assert torch.equal(warm[env, :-1], previous[env, 1:])
        assert torch.equal(warm[env, -1], previous[env, -1])
        assert torch.equal(last_action[env], previous[env, 0])
    assert torch.equal(warm[1], torch.zeros(5, DIM))
    assert torch.equal(last_action[1], torch.zeros(DIM))


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_is_init_resets_exactly_the_reset_envs(name):
    observation = torch.full((4, DIM), 0.5)
    is_init = torch.tensor([[True], [False], [True], [False]])

    def plan_from(previous):
        planner = make_planner(name)
        data = TensorDict(observation=observation, is_init=is_init, _plan=previous, batch_size=[4])
        return planner(data)["next", "_plan"]

    # the best plan from (0.5, 0.5) (full speed to the goal) and the worst one
    first, second = plan_from(-torch.ones(4, 5, DIM)), plan_from(torch.ones(4, 5, DIM))
    reset = is_init.squeeze(-1)
    assert torch.equal(first[reset], second[reset])
    assert not torch.isclose(first[~reset], second[~reset]).all(dim=(-1, -2)).any()


@pytest.mark.parametrize("bad", [math.nan, math.inf], ids=["nan", "inf"])
@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_non_finite_previous_plan_plans_like_a_reset(name, bad):
    observation = torch.full((3, DIM), 0.5)
    previous = torch.rand(3, 5, DIM, generator=torch.Generator().manual_seed(1)) * 2 - 1
    corrupted = previous.clone()
    corrupted[1, 2, 0] = bad

    def plan_from(previous_plan, is_init):
        planner = make_planner(name)
        data = TensorDict(
            observation=observation, is_init=is_init, _plan=previous_plan, batch_size=[3]
        )
        return planner(data)

    planned = plan_from(corrupted, torch.zeros(3, 1, dtype=torch.bool))
    expected = plan_from(previous, torch.tensor([[False], [True], [False]]))
    assert torch.isfinite(planned["action"]).all()
    torch.testing.assert_close(planned["action"], expected["action"], rtol=0, atol=0)
    torch.testing.assert_close(planned["next", "_plan"], expected["next", "_plan"], rtol=0, atol=0)


def test_planner_without_primer_warns_once_per_planner():
    data = TensorDict(observation=torch.ones(2, DIM), batch_size=[2])

    def primer_warnings(planner, calls):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for _ in range(calls):
                planner(data.clone())
        return [w for w in caught if "make_tensordict_primer()" in str(w.message)]

    planner = make_planner("mppi")
    assert len(primer_warnings(planner, 3)) == 1
    assert not primer_warnings(planner, 1)
    assert len(primer_warnings(make_planner("mppi"), 1)) == 1
    primed = make_planner("mppi")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make_env(primed, batch_size=(2,)).rollout(3, primed)
    assert not [w for w in caught if "make_tensordict_primer()" in str(w.message)]


def nan_where_first_coordinate_is_positive(observation, action):
    """Point mass whose every prediction is NaN from a state with a positive first coordinate."""
    step = observation + DT * action
    return torch.where(observation[..., :1] > 0, torch.nan, step)


@pytest.mark.parametrize(
    "compile", [False, {"backend": "eager", "fullgraph": True}], ids=["eager", "compiled"]
)
@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_steps_whose_candidates_all_fail_are_counted(name, compile):
    planner_class, options = PLANNERS[name]
    model = TensorDictModule(
        nan_where_first_coordinate_is_positive,
        ["observation", "action"],
        [("next", "observation")],
    )
    planner = planner_class(
        model,
        make_reward(),
        Bounded(-1.0, 1.0, shape=(DIM,)),
        horizon=3,
        compile=compile,
        **options,
    )
    assert "failed_steps" not in planner.state_dict()
    observation = torch.tensor([[1.0, 0.5], [-1.0, 0.5], [0.5, -1.0]])
    for _ in range(2):
        data = planner(TensorDict(observation=observation, batch_size=[3]))
        assert torch.isfinite(data["action"]).all()
    assert planner.failed_steps.dtype == torch.long
    assert planner.failed_steps.item() == 4  # envs 0 and 2, twice
    planner.failed_steps.zero_()
    planner(TensorDict(observation=-observation.abs(), batch_size=[3]))
    assert planner.failed_steps.item() == 0


class RecordingPointMass(PointMass):
    """The point mass, keeping the candidate actions ``[*B, N, A]`` of each predicted step."""

    def __init__(self):
        super().__init__()
        self.actions = []

    def forward(self, observation, action):
        self.actions.append(action)
        return super().forward(observation, action)


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_identical_observations_in_a_batch_draw_their_own_candidates(name):
    planner_class, options = PLANNERS[name]
    dynamics = RecordingPointMass()
    model = TensorDictModule(dynamics, ["observation", "action"], [("next", "observation")])
    planner = planner_class(
        model,
        make_reward(),
        Bounded(-1.0, 1.0, shape=(DIM,)),
        horizon=5,
        generator=torch.Generator().manual_seed(0),
        **options,
    )
    data = planner(TensorDict(observation=torch.full((2, DIM), 0.5), batch_size=[2]))
    first_candidates = dynamics.actions[0]  # [2, N, A]: the first step of each candidate
    differs = (first_candidates[0] != first_candidates[1]).any(-1)
    assert differs.float().mean() > 0.9  # all but random shooting's shared warm start
    assert not torch.equal(data["action"][0], data["action"][1])


def quadratic_reward(next_observation: torch.Tensor) -> torch.Tensor:
    return -next_observation.square().sum(-1, keepdim=True)


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_a_batch_plans_like_separate_calls_in_distribution(name):
    """Over many seeds, each env of a batch gets the first-action mean and spread of planning
    it alone, and two envs with the same observation are uncorrelated (shared noise: 1)."""
    planner_class, options = PLANNERS[name]
    model = TensorDictModule(PointMass(), ["observation", "action"], [("next", "observation")])
    reward = TensorDictModule(quadratic_reward, [("next", "observation")], [("next", "reward")])
    planner = planner_class(
        model,
        reward,
        Bounded(-1.0, 1.0, shape=(DIM,)),
        horizon=5,
        generator=torch.Generator(),
        **{**options, "num_samples": 32, "num_elites": 4} if name == "cem" else options,
    )
    distinct = torch.tensor([[0.5, -0.3], [-0.2, 0.8]])
    batch = distinct[[0, 1, 0]]  # envs 0 and 2 are identical

    def first_action(observation, seed):
        planner.generator.manual_seed(seed)
        data = TensorDict(observation=observation, batch_size=observation.shape[:-1])
        return planner(data)["action"]

    seeds = range(300)
    batched = torch.stack([first_action(batch, seed) for seed in seeds])  # [S, 3, A]
    single = torch.stack(
        [torch.stack([first_action(o, 1000 + seed) for o in distinct]) for seed in seeds]
    )  # [S, 2, A]
    single = single[:, [0, 1, 0]]
    single_std = single.std(0)
    assert (single_std > 0.01).all()  # the statistics below are not degenerate
    assert ((batched.mean(0) - single.mean(0)).abs() < 0.4 * single_std).all()
    assert ((batched.std(0) / single_std - 1).abs() < 0.25).all()
    same_observation = torch.stack([batched[:, 0], batched[:, 2]], dim=-1)  # [S, A, 2]
    correlation = [torch.corrcoef(pair.T)[0, 1] for pair in same_observation.unbind(1)]
    assert (torch.stack(correlation).abs() < 0.3).all(), correlation


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_the_generator_seed_reproduces_the_actions(name):
    def actions(seed):
        planner = make_planner(name, seed=seed)
        return make_env(planner, batch_size=(3,)).rollout(4, planner)["action"]

    assert torch.equal(actions(7), actions(7))
    assert not torch.equal(actions(7), actions(8))


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_compiled_step_matches_eager(name):
    data = TensorDict(observation=torch.rand(3, DIM), batch_size=[3])
    eager = make_planner(name, ensemble=True)(data.clone())
    compiled = make_planner(name, ensemble=True, compile={"backend": "eager", "fullgraph": True})
    assert torch.allclose(compiled(data.clone())["action"], eager["action"], atol=1e-5)


# ---- scoring ----


class Line(nn.Module):
    """1-D dynamics ``s' = s + a``; reward ``s'``; terminated once ``s' > 1.5``."""

    def forward(self, observation, action):
        return observation + action


def test_returns_sum_rewards_and_score_termination_on_every_remaining_step():
    model = TensorDictModule(Line(), ["observation", "action"], [("next", "observation")])
    reward = TensorDictModule(
        lambda s: (s, s > 1.5),
        [("next", "observation")],
        [("next", "reward"), ("next", "terminated")],
    )
    planner = FilteredMPPIPlanner(
        model, reward, Bounded(-1.0, 1.0, shape=(1,)), horizon=3, num_samples=2
    )
    actions = torch.tensor([[[1.0], [1.0], [-1.0]], [[0.5], [0.5], [0.5]]])  # [N, H, A]
    returns = planner.returns(torch.zeros(1), actions)
    safe = 0.5 + 1.0 + 1.5
    assert torch.allclose(returns, torch.tensor([1.0 - 500.0 - 500.0, safe]))


def test_returns_average_the_ensemble_members():
    planner = make_planner("mppi", ensemble=True)
    actions = torch.ones(1, 1, DIM)  # one sequence, horizon 1
    returns = planner.returns(torch.zeros(DIM), actions)
    member_returns = torch.tensor([-gain * DT * 2**0.5 for gain in (0.8, 1.0, 1.2)])
    assert torch.allclose(returns, member_returns.mean())


class Explodes(nn.Module):
    """Point mass whose prediction is NaN for a[0] > 0.3 and inf for a[0] < -0.3."""

    def forward(self, observation, action):
        step = observation + DT * action
        first = action[..., :1]
        step = torch.where(first > 0.3, torch.nan, step)
        return torch.where(first < -0.3, torch.inf, step)


@pytest.mark.parametrize("everything_fails", [False, True])
@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_non_finite_predictions_get_the_worst_score(name, everything_fails):
    planner_class, options = PLANNERS[name]
    model = TensorDictModule(
        (lambda s, a: torch.full_like(s, torch.nan)) if everything_fails else Explodes(),
        ["observation", "action"],
        [("next", "observation")],
    )
    planner = planner_class(
        model, make_reward(), Bounded(-1.0, 1.0, shape=(DIM,)), horizon=3, **options
    )
    data = planner(TensorDict(observation=torch.ones(4, DIM), batch_size=[4]))
    action, plan = data["action"], data["next", "_plan"]
    assert torch.isfinite(plan).all() and (plan.abs() <= 1).all()
    assert (action.abs() <= 1).all()
    if not everything_fails:
        # the chosen sequences avoid the exploding region at their first step
        assert (action[:, 0].abs() <= 0.3 + 1e-6).all()


def test_reward_of_wrong_shape_raises_naming_the_expected_shape():
    reward = TensorDictModule(
        lambda s: -s.norm(dim=-1), [("next", "observation")], [("next", "reward")]
    )
    planner = FilteredMPPIPlanner(
        make_model(False), reward, Bounded(-1.0, 1.0, shape=(DIM,)), horizon=3, num_samples=8
    )
    with pytest.raises(ValueError, match=r"shape \(2, 8, 1\)"):
        planner(TensorDict(observation=torch.ones(2, DIM), batch_size=[2]))


def test_custom_keys_are_honoured():
    model = TensorDictModule(PointMass(), ["pos", "force"], [("next", "pos")])
    reward = TensorDictModule(distance_reward, [("next", "pos")], [("next", "task", "score")])
    spec = Composite(force=Bounded(-1.0, 1.0, shape=(DIM,)))
    planner = FilteredMPPIPlanner(
        model,
        reward,
        spec,
        horizon=3,
        num_samples=64,
        observation_key="pos",
        action_key="force",
        reward_key=("task", "score"),
        is_init_key="first",
        plan_key=("planner", "_mean"),
    )
    assert planner.in_keys == ["pos", "first", ("planner", "_mean")]
    data = planner(TensorDict(pos=torch.ones(2, DIM), batch_size=[2]))
    assert (data["force"] < 0).all()
    assert data["next", "planner", "_mean"].shape == (2, 3, DIM)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"horizon": 0}, "horizon must be a positive integer"),
        ({"num_samples": 2.5}, "num_samples must be a positive integer"),
        ({"gamma": 0.0}, r"gamma must be a finite number in \(0.0, inf\)"),
        ({"beta": 1.5}, r"beta must be a finite number in \(0.0, 1.0\]"),
        ({"filter": "actions"}, "filter must be 'noise' or 'action', got 'actions'"),
        ({"model_dtype": torch.float64}, "model_dtype must be None, torch.bfloat16"),
        ({"plan_key": "plan"}, "plan_key must be private"),
    ],
)
def test_bad_options_raise_clear_errors(options, message):
    with pytest.raises(ValueError, match=message):
        make_planner("mppi", **options)


@pytest.mark.parametrize(
    ("name", "key", "value"),
    [
        ("mppi", "gamma", math.inf),
        ("mppi", "noise_std", math.inf),
        ("mppi", "noise_std", math.nan),
        ("cem", "noise_std", math.inf),
    ],
)
def test_non_finite_settings_are_rejected(name, key, value):
    with pytest.raises(ValueError, match=f"{key} must be a finite number"):
        make_planner(name, **{key: value})


@pytest.mark.parametrize("name", ["mppi", "cem", "random_shooting"])
def test_every_planner_config_builds_its_planner(name):
    conf = pathlib.Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(str(conf), version_base=None):
        cfg = compose("config", ["+task=valve", f"planner={name}"])
    spec = Bounded(-1.0, 1.0, shape=(DIM,))
    planner = make_planner_from_config(cfg.planner, make_model(False), make_reward(), spec)
    assert isinstance(planner, PLANNERS[name][0])
    if name == "mppi":
        assert planner.filter == "noise"
        num_narrow = int((planner.sample_std < planner.noise_std).sum())
        assert num_narrow == int(0.1 * cfg.task.num_samples)


def test_unbounded_action_spec_is_rejected():
    with pytest.raises(TypeError, match="action_spec must be a Bounded spec"):
        FilteredMPPIPlanner(make_model(False), make_reward(), Unbounded(shape=(DIM,)))


def test_too_many_elites_are_rejected():
    with pytest.raises(ValueError, match="num_elites must be at most num_samples"):
        make_planner("cem", num_samples=8, num_elites=9)


# ---- TorchRL pipelines ----


def test_collector_over_parallel_env():
    planner = make_planner("mppi")
    env = ParallelEnv(2, make_mppi_env, mp_start_method="spawn")
    collector = Collector(env, planner, frames_per_batch=20, total_frames=20)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()  # closes the env too
    assert batch["action"].shape == (2, 10, DIM)
    assert "_plan" not in batch.keys()
    distance = batch["next", "observation"].norm(dim=-1)
    assert (distance[:, -1] < distance[:, 0]).all()


def test_multisync_collector_workers_plan_with_updated_weights():
    planner = make_planner("mppi")
    collector = MultiSyncCollector(
        [make_mppi_env, make_mppi_env],
        planner,
        frames_per_batch=16,
        total_frames=-1,
        # workers keep private weights: only update_policy_weights_() brings the new ones
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )
    try:
        batches = iter(collector)
        before = next(batches)["action"]
        with torch.no_grad():
            planner.world_model.module.step.weight.neg_()  # the model now says "push away"
        collector.update_policy_weights_()
        after = next(batches)["action"]
    finally:
        collector.shutdown()
    # [workers, steps, DIM]; the warm start needs a few steps to turn around
    assert before.shape == after.shape == (2, 8, DIM)
    assert (before[:, -4:] < 0).all()
    assert (after[:, -4:] > 0).all()


@pytest.mark.parametrize(
    "compile", [False, {"backend": "eager", "fullgraph": True}], ids=["eager", "compiled"]
)
def test_planner_reads_ensemble_weights_changed_between_calls(compile, two_threads):
    """Weights written behind autograd's back between calls (as a collector's shared-memory
    sync does) are read by the next call: each call plans with a new frozen() snapshot of the
    ensemble, compiled as an input of the step."""
    from pddm_torchrl.models import EnsembleDynamics

    def make(model, compile=False):
        # MPPI's weighted mean moves with the predictions (an argmax may pick the same sample)
        return FilteredMPPIPlanner(
            model,
            make_reward(),
            Bounded(-1.0, 1.0, shape=(DIM,)),
            horizon=3,
            num_samples=128,  # 3 members on 2 threads, 128 rows: the row-split layout
            gamma=1.0,
            compile=compile,
            generator=torch.Generator(),
        )

    def plan(planner):
        planner.generator.manual_seed(0)
        return planner(TensorDict(observation=torch.ones(DIM), batch_size=[]))["action"]

    model, other = (EnsembleDynamics(DIM, DIM, hidden_sizes=(16, 16)) for _ in range(2))
    planner = make(model, compile)
    before = plan(planner)
    torch.testing.assert_close(before, plan(make(model)))
    with torch.no_grad():
        for mine, theirs in zip(model.parameters(), other.parameters(), strict=True):
            mine.data.copy_(theirs.data)  # no version-counter bump
    after = plan(planner)
    torch.testing.assert_close(after, plan(make(other)))
    assert not torch.equal(before, after)


@pytest.mark.parametrize("model_dtype", [None, torch.bfloat16], ids=["fp32", "bf16"])
def test_project_ensemble_and_task_reward_plug_in(model_dtype):
    from pddm_torchrl.models import EnsembleDynamics
    from pddm_torchrl.rewards import BaodingReward

    model = EnsembleDynamics(observation_dim=40, action_dim=24, hidden_sizes=(16, 16))
    planner = FilteredMPPIPlanner(
        model,
        BaodingReward(),
        Bounded(-1.0, 1.0, shape=(24,)),
        num_samples=32,
        model_dtype=model_dtype,
    )
    observation = torch.randn(2, 40)
    assert planner.returns(observation, torch.zeros(2, 32, 7, 24)).shape == (2, 32)
    data = planner(TensorDict(observation=observation, batch_size=[2]))
    assert data["action"].shape == (2, 24) and data["action"].dtype == torch.float32
    assert torch.isfinite(data["action"]).all() and (data["action"].abs() <= 1).all()
