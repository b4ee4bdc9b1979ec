"""Ensemble dynamics model: shapes, vectorization, normalization, fitting, checkpoints."""

import copy
import math
import sys
import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import CatTensors, Compose, DMControlEnv, DoubleToFloat, TransformedEnv

from pddm_torchrl.models import (
    EnsembleDynamics,
    EnsembleLinear,
    EnsembleMLP,
    Normalizer,
    SymmetryAugmentation,
    fit,
    rollout_windows,
)
from pddm_torchrl.models.ensemble import MIN_CHUNK_ROWS, balanced_row_chunks

D, A, E = 5, 3, 3
HIDDEN = (16, 16)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These small models run fastest, and least disturbed by a busy machine, on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_model(**kwargs) -> EnsembleDynamics:
    options = {"ensemble_size": E, "hidden_sizes": HIDDEN, **kwargs}
    return EnsembleDynamics(D, A, **options)


def with_random_statistics(model: EnsembleDynamics) -> EnsembleDynamics:
    """Give every normalizer non-trivial statistics so that tests exercise them."""
    for normalizer in (
        model.observation_normalizer,
        model.action_normalizer,
        model.delta_normalizer,
    ):
        normalizer.loc.normal_()
        normalizer.scale.uniform_(0.5, 2.0)
    return model


def transitions(step, num_rows: int, scale: float = 1.0, seed: int = 0) -> TensorDict:
    """Rows ``(s, a, step(s, a))`` with ``s ~ N(0, scale^2)`` and ``a ~ U(-1, 1)``."""
    generator = torch.Generator().manual_seed(seed)
    observation = scale * torch.randn(num_rows, D, generator=generator)
    action = 2 * torch.rand(num_rows, A, generator=generator) - 1
    return TensorDict(
        {
            "observation": observation,
            "action": action,
            ("next", "observation"): step(observation, action),
        },
        batch_size=[num_rows],
    )


def linear_system(seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    state_matrix = 0.3 * torch.randn(D, D, generator=generator) / math.sqrt(D)
    input_matrix = torch.randn(A, D, generator=generator)
    return lambda s, a: s + s @ state_matrix + a @ input_matrix


def nonlinear_system(s, a):
    """A pendulum-like system: each coordinate pair turns by a state- and action-driven step."""
    drive = torch.sin(s.roll(1, dims=-1)) + a.sum(-1, keepdim=True) * torch.tanh(s)
    return s + 0.1 * drive


def member_as_sequential(model: EnsembleDynamics, member: int) -> nn.Sequential:
    """A plain ``nn.Sequential`` holding member ``member``'s weights."""
    layers = []
    for module in model.network:
        if isinstance(module, EnsembleLinear):
            linear = nn.Linear(module.weight.shape[1], module.weight.shape[2])
            linear.weight.data.copy_(module.weight[member].T)
            linear.bias.data.copy_(module.bias[member, 0])
            layers.append(linear)
        else:
            layers.append(copy.deepcopy(module))
    return nn.Sequential(*layers)


def looped_prediction(model: EnsembleDynamics, observation, action, member: int):
    """Member ``member``'s prediction, computed step by step with plain modules."""
    obs_n = (observation - model.observation_normalizer.loc) / model.observation_normalizer.scale
    act_n = (action - model.action_normalizer.loc) / model.action_normalizer.scale
    delta_n = member_as_sequential(model, member)(torch.cat([obs_n, act_n], -1))
    return observation + delta_n * model.delta_normalizer.scale + model.delta_normalizer.loc


# ---- shapes and the rank rule ----


@pytest.mark.parametrize("batch", [(), (7,), (2, 4)])
def test_shared_start_shapes(batch):
    model = make_model()
    out = model.predict(torch.randn(*batch, D), torch.randn(*batch, A))
    assert out.shape == (E, *batch, D)
    assert out.dtype == torch.float32


@pytest.mark.parametrize("batch", [(), (7,), (2, 4)])
def test_per_member_shapes(batch):
    model = make_model()
    observation = torch.randn(E, *batch, D)
    assert model.predict(observation, torch.randn(*batch, A)).shape == (E, *batch, D)


def test_shared_start_gives_every_member_the_same_state():
    model = with_random_statistics(make_model())
    observation, action = torch.randn(6, D), torch.randn(6, A)
    shared = model.predict(observation, action)
    per_member = model.predict(observation.expand(E, 6, D), action)
    torch.testing.assert_close(shared, per_member)


def test_batch_shapes_broadcast():
    model = make_model()
    out = model.predict(torch.randn(1, D), torch.randn(9, A))
    assert out.shape == (E, 9, D)


@pytest.mark.parametrize(
    "observation_shape, action_shape, match",
    [
        ((4, D + 1), (4, A), "last dimension 5"),
        ((4, D), (4, A + 1), "last dimension 3"),
        ((E + 1, 4, D), (4, A), "leading member dimension of size 3"),
        ((2, 3, 4, D), (4, A), r"got observation \(2, 3, 4, 5\) and action \(4, 3\)"),
        ((4, D), (5, A), "do not broadcast"),
    ],
)
def test_wrong_shapes_name_expected_and_received(observation_shape, action_shape, match):
    model = make_model()
    with pytest.raises(ValueError, match=match):
        model.predict(torch.randn(observation_shape), torch.randn(action_shape))


def test_normalized_delta_rejects_other_member_counts():
    model = make_model()
    with pytest.raises(ValueError, match="leading member dimension of size 1 or 3"):
        model.normalized_delta(torch.randn(2, 4, D), torch.randn(2, 4, A))


def test_forward_writes_next_observation():
    model = make_model()
    observation, action = torch.randn(6, D), torch.randn(6, A)
    td = TensorDict({"observation": observation, "action": action}, batch_size=[6])
    out = model(td)
    assert out.batch_size == (E, 6)
    torch.testing.assert_close(out["next", "observation"], model.predict(observation, action))
    per_member = TensorDict({"observation": torch.randn(E, 6, D), "action": action}, [])
    assert model(per_member) is per_member
    assert per_member["next", "observation"].shape == (E, 6, D)


def test_forward_uses_custom_keys():
    model = make_model(
        observation_key="state", action_key=("agent", "act"), next_observation_key="predicted"
    )
    assert model.in_keys == ["state", ("agent", "act")]
    assert model.out_keys == ["predicted"]
    td = TensorDict({"state": torch.randn(D), ("agent", "act"): torch.randn(A)}, [])
    assert model(td)["predicted"].shape == (E, D)


def test_forward_missing_key_names_it():
    model = make_model()
    with pytest.raises(KeyError, match="'action'"):
        model(TensorDict({"observation": torch.randn(4, D)}, [4]))


@pytest.mark.parametrize(
    "kwargs", [{"ensemble_size": 0}, {"hidden_sizes": (16, -1)}, {"ensemble_size": 1.5}]
)
def test_bad_constructor_arguments(kwargs):
    with pytest.raises(ValueError, match="positive integer"):
        make_model(**kwargs)


# ---- vectorized computation ----


def test_vectorized_equals_looped():
    model = with_random_statistics(make_model())
    observation, action = torch.randn(E, 11, D), torch.randn(11, A)
    vectorized = model.predict(observation, action)
    for member in range(E):
        expected = looped_prediction(model, observation[member], action, member)
        torch.testing.assert_close(vectorized[member], expected, atol=1e-5, rtol=1e-5)


def per_member_mlp(mlp: EnsembleMLP, x: torch.Tensor) -> torch.Tensor:
    """Each member of ``mlp`` on its rows (``x[0]`` if shared), one plain product a layer."""
    outputs = []
    for member in range(mlp.ensemble_size):
        h = x[0 if x.shape[0] == 1 else member]
        for module in mlp:
            is_linear = isinstance(module, EnsembleLinear)
            h = h @ module.weight[member] + module.bias[member] if is_linear else h.relu()
        outputs.append(h)
    return torch.stack(outputs)


@pytest.mark.parametrize("shared_input", [False, True])
def test_row_split_equals_the_per_member_products(shared_input, two_threads):
    """3 members on 2 threads split the rows in 2 chunks, with and without autograd; outputs
    and gradients are those of the members computed one by one."""
    mlp = EnsembleMLP(3, D + A, (16, 16), D)
    x = torch.randn(1 if shared_input else 3, 2 * MIN_CHUNK_ROWS, D + A)
    expected = per_member_mlp(mlp, x)
    expected.square().sum().backward()
    expected_grads = [parameter.grad.clone() for parameter in mlp.parameters()]
    mlp.zero_grad()
    assert balanced_row_chunks(3, x.shape[1], torch.get_num_threads()) == 2
    with torch.no_grad():
        inferred = mlp(x)
    trained = mlp(x)
    trained.square().sum().backward()
    torch.testing.assert_close(inferred, expected.detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(trained, expected, atol=1e-5, rtol=1e-5)
    for parameter, grad in zip(mlp.parameters(), expected_grads, strict=True):
        torch.testing.assert_close(parameter.grad, grad, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("ensemble_size", [1, 2, 3])
@pytest.mark.parametrize("learn_variance", [False, True])
@pytest.mark.parametrize(
    "observation_shape, action_shape",
    [
        ((2 * MIN_CHUNK_ROWS, D), (2 * MIN_CHUNK_ROWS, A)),  # shared start, row split
        (("E", 2 * MIN_CHUNK_ROWS, D), (2 * MIN_CHUNK_ROWS, A)),  # per member, row split
        ((1, 9, D), (4, 9, A)),  # the observation broadcast over the action batch, no split
        (("E", 0, D), (0, A)),  # no rows
    ],
)
def test_frozen_snapshot_equals_the_training_forward(
    ensemble_size, learn_variance, observation_shape, action_shape, two_threads
):
    """The snapshot folds the normalizers and biases into the weights (and, 3 members on 2
    threads, keeps the row split's layout); its prediction is the training forward's, member
    by member, and a snapshot built after the weights or statistics change sees them."""
    model = with_random_statistics(
        make_model(ensemble_size=ensemble_size, learn_variance=learn_variance)
    )
    observation_shape = [ensemble_size if size == "E" else size for size in observation_shape]
    observation, action = torch.randn(observation_shape), torch.randn(action_shape)
    expected = model.predict(observation, action).detach()
    if not learn_variance and observation.ndim == action.ndim + 1 and observation.shape[1]:
        looped = [looped_prediction(model, observation[e], action, e) for e in range(ensemble_size)]
        torch.testing.assert_close(expected, torch.stack(looped).detach(), atol=1e-5, rtol=1e-5)
    frozen = model.frozen()
    assert frozen.chunks == (2 if ensemble_size == 3 else 1)
    prediction = frozen.predict(observation, action)
    assert not prediction.requires_grad
    torch.testing.assert_close(prediction, expected, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        model.delta_normalizer.loc.add_(1.0)
        model.network[2].bias.add_(0.5)
    changed = model.predict(observation, action).detach()
    torch.testing.assert_close(model.frozen().predict(observation, action), changed)
    if observation.shape[-2]:
        assert not torch.allclose(changed, expected)


def test_frozen_snapshot_keeps_the_keys_and_the_rank_rule():
    model = make_model(observation_key="state", next_observation_key="predicted")
    frozen = model.frozen()
    assert frozen.in_keys == model.in_keys and frozen.out_keys == model.out_keys
    td = TensorDict({"state": torch.randn(6, D), "action": torch.randn(6, A)}, [6])
    torch.testing.assert_close(frozen(td.clone())["predicted"], model(td.clone())["predicted"])
    with pytest.raises(ValueError, match="leading member dimension of size 3"):
        frozen.predict(torch.randn(E + 1, 4, D), torch.randn(4, A))


def test_members_get_independent_gradients():
    model = make_model()
    batch = transitions(linear_system(), 8)
    losses = model.loss(
        *(batch[key][None] for key in ("observation", "action", ("next", "observation")))
    )
    losses[1].backward()
    for layer in model.network:
        if isinstance(layer, EnsembleLinear):
            assert layer.weight.grad[1].abs().sum() > 0
            assert layer.weight.grad[[0, 2]].abs().sum() == 0


@pytest.mark.parametrize("grad", [True, False], ids=["autograd", "inference"])
def test_compiles_without_graph_breaks(grad):
    model = make_model()
    compiled = torch.compile(model.predict, fullgraph=True, backend="eager")
    observation, action = torch.randn(E, 4, D), torch.randn(4, A)
    with torch.set_grad_enabled(grad):
        torch.testing.assert_close(
            compiled(observation, action), model.predict(observation, action)
        )


def test_compiled_rollout_reads_a_new_snapshot_without_recompiling(two_threads):
    """A snapshot passed to a compiled rollout is one of its inputs: its layout (the row
    split's repeated weights) is built outside the graph, and a new snapshot of changed weights
    runs the same graph."""
    model = make_model()
    graphs = []

    def record(graph_module, example_inputs):
        graphs.append(graph_module)
        return graph_module.forward

    def rollout(frozen, observation, actions):
        for action in actions:
            observation = frozen.predict(observation, action)
        return observation

    observation, actions = torch.randn(2 * MIN_CHUNK_ROWS, D), torch.randn(4, 2 * MIN_CHUNK_ROWS, A)
    compiled = torch.compile(rollout, backend=record, fullgraph=True, dynamic=False)
    for _ in range(2):
        frozen = model.frozen()
        torch.testing.assert_close(
            compiled(frozen, observation, actions), rollout(frozen, observation, actions)
        )
        with torch.no_grad():
            model.network[0].weight.add_(0.1)
    assert len(graphs) == 1
    assert not any(node.target == "flatten" for node in graphs[0].graph.nodes)


def test_bfloat16_autocast_returns_float32_close_to_float32():
    model = with_random_statistics(make_model())
    observation, action = torch.randn(E, 32, D), torch.randn(32, A)
    reference = model.predict(observation, action)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low_precision = model.predict(observation, action)
    assert low_precision.dtype == torch.float32
    delta_scale = (reference - observation).abs().max()
    assert (low_precision - reference).abs().max() < 0.05 * delta_scale


# ---- normalization ----


def test_normalizer_constant_columns_are_safe():
    normalizer = Normalizer(3)
    data = torch.stack([torch.randn(50), torch.full((50,), 4.0), torch.zeros(50)], -1)
    normalizer.update_(data)
    assert normalizer.scale[1:].tolist() == [1.0, 1.0]
    normalized = normalizer.normalize(torch.randn(10, 3) * 100)
    assert torch.isfinite(normalized).all()
    torch.testing.assert_close(normalizer.normalize(data)[:, 1:], torch.zeros(50, 2))
    assert normalizer.constant.tolist() == [False, True, True]
    unnormalized = normalizer.unnormalize(torch.randn(10, 3))
    torch.testing.assert_close(unnormalized[:, 1:], torch.tensor([[4.0, 0.0]]).expand(10, 2))


def test_normalizer_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"\[N >= 1, 3\].*\(10, 4\)"):
        Normalizer(3).update_(torch.randn(10, 4))


def test_normalizer_statistics_are_buffers():
    model = make_model()
    buffer_names = {name for name, _ in model.named_buffers()}
    assert {
        f"{name}_normalizer.{stat}"
        for name in ("observation", "action", "delta")
        for stat in ("loc", "scale", "constant")
    } == buffer_names
    assert not any("normalizer" in name for name, _ in model.named_parameters())


def test_predictions_invariant_to_rescaling_input_columns():
    rows = transitions(nonlinear_system, 400)
    model = make_model()
    fit(model, rows, epochs=2, batch_size=100, progress=False)
    column_scale = torch.ones(D)
    column_scale[2] = 1000.0
    action_scale = torch.ones(A)
    action_scale[0] = 0.001
    rescaled = rows.clone()
    rescaled["observation"] = rows["observation"] * column_scale
    rescaled["next", "observation"] = rows["next", "observation"] * column_scale
    rescaled["action"] = rows["action"] * action_scale
    model.update_normalizers_(rows["observation"], rows["action"], rows["next", "observation"])
    twin = copy.deepcopy(model)
    twin.update_normalizers_(
        rescaled["observation"], rescaled["action"], rescaled["next", "observation"]
    )
    original = model.predict(rows["observation"][:20], rows["action"][:20])
    prediction = twin.predict(rescaled["observation"][:20], rescaled["action"][:20])
    torch.testing.assert_close(prediction / column_scale, original, rtol=1e-4, atol=1e-4)


def test_constant_columns_fit_without_nan():
    rows = transitions(linear_system(), 300)
    rows["observation"][:, 0] = 2.0
    rows["next", "observation"][:, 0] = 2.0
    rows["action"][:, 1] = 0.0
    model = make_model()
    losses = fit(model, rows, epochs=2, batch_size=100, progress=False)
    assert torch.isfinite(losses["train_loss"]).all()
    assert torch.isfinite(losses["validation_loss"]).all()
    prediction = model.predict(10 * torch.randn(8, D), 10 * torch.randn(8, A))
    assert torch.isfinite(prediction).all()


def test_a_column_that_never_moved_in_the_data_is_predicted_unchanged():
    """A goal drawn per episode and held within it: it varies over the rows, its delta never
    does, so both forwards carry it over exactly, off the data as on it."""
    step = linear_system()
    rows = transitions(lambda s, a: step(s, a).index_copy(-1, torch.tensor([2]), s[:, 2:3]), 300)
    model = make_model()
    fit(model, rows, epochs=2, batch_size=100, progress=False)
    assert model.delta_normalizer.constant.tolist() == [False, False, True, False, False]
    observation, action = 10 * torch.randn(E, 8, D), 10 * torch.randn(8, A)
    for forward in (model, model.frozen()):
        prediction = forward.predict(observation, action)
        torch.testing.assert_close(prediction[..., 2], observation[..., 2], rtol=0, atol=0)
        assert (prediction[..., [0, 1, 3, 4]] != observation[..., [0, 1, 3, 4]]).all()


# ---- fitting ----


@pytest.mark.parametrize(
    "system, num_rows, epochs, threshold",
    [(linear_system(), 2000, 15, 0.01), (nonlinear_system, 3000, 30, 0.08)],
    ids=["linear", "nonlinear"],
)
def test_learns_known_dynamics(system, num_rows, epochs, threshold):
    model = make_model(hidden_sizes=(64, 64))
    rows = transitions(system, num_rows)
    losses = fit(model, rows, epochs=epochs, batch_size=50, progress=False)
    # Normalized delta units: predicting the mean delta scores 1.
    assert losses["validation_loss"][-1].max() < threshold
    assert (losses["train_loss"][-1] < losses["train_loss"][0]).all()
    test_rows = transitions(system, 200, seed=7)
    prediction = model.predict(test_rows["observation"], test_rows["action"])
    delta = test_rows["next", "observation"] - test_rows["observation"]
    error = (prediction - test_rows["next", "observation"]).pow(2).mean()
    assert error < threshold * delta.var(0).mean() * 2


def test_bfloat16_fit_learns_as_well_as_float32():
    rows = transitions(linear_system(), 2000)
    final = {}
    for dtype in (None, torch.bfloat16):
        torch.manual_seed(0)
        model = make_model(hidden_sizes=(64, 64))
        losses = fit(model, rows, epochs=15, batch_size=50, progress=False, compute_dtype=dtype)
        assert all(parameter.dtype == torch.float32 for parameter in model.parameters())
        final[dtype] = losses["validation_loss"][-1].max()
    assert final[torch.bfloat16] < 0.01
    assert final[torch.bfloat16] < 1.5 * final[None]


def test_members_disagree_more_off_data():
    system = linear_system()
    model = make_model(hidden_sizes=(64, 64))
    fit(model, transitions(system, 2000), epochs=10, batch_size=50, progress=False)
    on_data = transitions(system, 200, seed=3)
    off_data = transitions(system, 200, scale=10.0, seed=3)
    disagreement = [
        model.predict(rows["observation"], rows["action"]).std(0).mean()
        for rows in (on_data, off_data)
    ]
    assert 0 < disagreement[0] < disagreement[1]


def test_members_see_different_minibatches():
    model = make_model()
    for layer in model.network:
        if isinstance(layer, EnsembleLinear):
            layer.weight.data[:] = layer.weight.data[0]
            layer.bias.data[:] = layer.bias.data[0]
    rows = transitions(linear_system(), 200)
    identical = model.predict(rows["observation"], rows["action"])
    torch.testing.assert_close(identical[1], identical[0])
    fit(model, rows, epochs=1, batch_size=20, warm_start=True, progress=False)
    after = model.predict(rows["observation"], rows["action"])
    assert not torch.allclose(after[1], after[0])
    assert not torch.allclose(after[2], after[0])


def test_fit_result_and_warm_start_options():
    rows = transitions(linear_system(), 300)
    model = make_model()
    losses = fit(model, rows, epochs=3, batch_size=100, progress=False)
    assert losses.batch_size == (3,)
    assert losses["train_loss"].shape == losses["validation_loss"].shape == (3, E)
    before = copy.deepcopy(model.state_dict())
    fit(model, rows, epochs=1, lr=0.0, warm_start=True, progress=False)
    torch.testing.assert_close(model.network[0].weight, before["network.0.weight"])
    fit(model, rows, epochs=1, lr=0.0, warm_start=False, progress=False)
    assert not torch.allclose(model.network[0].weight, before["network.0.weight"])


def test_fit_keeps_a_given_optimizer():
    rows = transitions(linear_system(), 300)
    model = make_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    fit(model, rows, epochs=1, optimizer=optimizer, progress=False)
    assert len(optimizer.state) == len(list(model.parameters()))
    step = optimizer.state[model.network[0].weight]["step"].item()
    fit(model, rows, epochs=1, optimizer=optimizer, warm_start=True, progress=False)
    assert optimizer.state[model.network[0].weight]["step"].item() > step


def test_fit_without_validation_reports_nan():
    model = make_model()
    losses = fit(
        model, transitions(linear_system(), 100), epochs=1, validation_fraction=0.0, progress=False
    )
    assert torch.isnan(losses["validation_loss"]).all()
    assert torch.isfinite(losses["train_loss"]).all()


@pytest.fixture
def fit_warns_again(monkeypatch):
    """fit warns about dropped rows once a process: re-armed for the test."""
    monkeypatch.setattr(sys.modules["pddm_torchrl.models.fit"], "_warned_non_finite", False)


def test_fit_drops_non_finite_rows_and_warns_once(fit_warns_again):
    rows = transitions(linear_system(), 300)
    rows["action"][10, 2] = torch.nan
    rows["next", "observation"][20, 0] = -torch.inf
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(300))
    buffer.extend(rows)
    model = make_model()
    message = r"dropped 2 of 300 .*'action': 1, \('next', 'observation'\): 1"
    with pytest.warns(UserWarning, match=message):
        losses = fit(model, buffer, epochs=2, batch_size=100, progress=False)
    assert losses["dropped_rows"] == 2
    assert all(torch.isfinite(tensor).all() for tensor in model.state_dict().values())
    assert torch.isfinite(losses["train_loss"]).all()
    assert torch.isfinite(losses["validation_loss"]).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once a process
        assert fit(model, buffer, epochs=1, progress=False)["dropped_rows"] == 2


def test_fit_rejects_data_without_a_finite_row():
    rows = transitions(linear_system(), 10)
    rows["observation"][:, 0] = torch.nan
    with pytest.raises(ValueError, match="Every one of the 10 transitions"):
        fit(make_model(), rows, epochs=1, progress=False)


@pytest.mark.parametrize(
    "corrupt, epoch", [(False, r"\d"), (True, "1")], ids=["huge_lr", "inf_weight"]
)
def test_diverging_fit_raises_naming_the_epoch(corrupt, epoch):
    model = make_model()
    if corrupt:
        model.network[0].weight.data[0, 0, 0] = torch.inf  # kept by the warm start
    with pytest.raises(RuntimeError, match=f"diverged in epoch {epoch} of 3"):
        fit(
            model,
            transitions(linear_system(), 300),
            epochs=3,
            lr=1e-3 if corrupt else 1e10,
            warm_start=corrupt,
            progress=False,
        )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"epochs": 0}, "epochs"),
        ({"epochs": 1, "batch_size": 0}, "batch_size"),
        ({"epochs": 1, "validation_fraction": 1.0}, r"\[0.0, 1.0\)"),
        ({"epochs": 1, "rollout_steps": 0}, "rollout_steps must be a positive integer"),
        ({"epochs": 1, "rollout_epochs": -1}, "rollout_epochs must be a non-negative integer"),
    ],
)
def test_fit_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit(make_model(), transitions(linear_system(), 50), progress=False, **kwargs)


def test_fit_names_missing_entries():
    rows = transitions(linear_system(), 50).exclude(("next", "observation"))
    with pytest.raises(KeyError, match="'next', 'observation'"):
        fit(make_model(), rows, epochs=1, progress=False)


def test_augmentation_that_drops_an_entry_is_named():
    rows = transitions(linear_system(), 50)
    with pytest.raises(KeyError, match="'action'"):
        fit(make_model(), rows, epochs=1, augment=lambda r: r.exclude("action"), progress=False)


def test_augmentation_applies_to_training_rows_only():
    rows = transitions(linear_system(), 200)
    seen = []

    def mirror(train_rows):
        seen.append(train_rows.shape[0])
        return SymmetryAugmentation(torch.neg)(train_rows)

    model = make_model()
    fit(model, rows, epochs=1, validation_fraction=0.25, augment=mirror, progress=False)
    assert seen == [150]
    # The mirrored copy makes the observation statistics symmetric about zero.
    torch.testing.assert_close(model.observation_normalizer.loc, torch.zeros(D), atol=1e-6, rtol=0)


def test_symmetry_augmentation_maps_both_observations():
    rows = transitions(linear_system(), 4)
    augmented = SymmetryAugmentation(lambda obs: obs.flip(-1))(rows)
    assert augmented.shape == (8,)
    torch.testing.assert_close(augmented["observation"][4:], rows["observation"].flip(-1))
    torch.testing.assert_close(
        augmented["next", "observation"][4:], rows["next", "observation"].flip(-1)
    )
    torch.testing.assert_close(augmented["action"][4:], rows["action"])


def test_symmetry_augmentation_gives_each_row_one_map_for_both_observations():
    rows = transitions(linear_system(), 200)
    maps = (torch.neg, lambda obs: obs.flip(-1))
    augmented = SymmetryAugmentation(*maps)(rows)
    assert augmented.shape == (400,)
    images = augmented[200:]
    chosen = []
    for row, image in zip(rows.unbind(0), images.unbind(0), strict=True):
        matches = [
            index
            for index, observation_map in enumerate(maps)
            if torch.equal(image["observation"], observation_map(row["observation"]))
            and torch.equal(
                image["next", "observation"], observation_map(row["next", "observation"])
            )
        ]
        assert len(matches) == 1
        chosen.append(matches[0])
    assert 60 < sum(chosen) < 140  # both maps are drawn, about equally often
    with pytest.raises(ValueError, match="at least one observation map"):
        SymmetryAugmentation()


def test_learned_variance():
    rows = transitions(nonlinear_system, 1000)
    rows["next", "observation"] += 0.05 * torch.randn_like(rows["observation"])
    model = make_model(learn_variance=True)
    losses = fit(model, rows, epochs=8, batch_size=100, progress=False)
    assert (losses["train_loss"][-1] < losses["train_loss"][0]).all()
    mean, log_variance = model.normalized_delta(
        rows["observation"][None, :10], rows["action"][None, :10]
    )
    assert mean.shape == log_variance.shape == (E, 10, D)
    assert (log_variance <= model.max_log_variance[:, None]).all()
    assert (log_variance >= model.min_log_variance[:, None]).all()
    assert model.predict(rows["observation"][:10], rows["action"][:10]).shape == (E, 10, D)


# ---- multi-step fitting ----


def trajectories(step, num_trajectories: int, length: int, seed: int = 0) -> TensorDict:
    """Rows of ``num_trajectories`` rollouts of ``length`` steps each, stored one after the
    other as a collector writes them: starts ``s_0 ~ N(0, 1)``, actions ``U(-1, 1)``."""
    generator = torch.Generator().manual_seed(seed)
    observations, actions, next_observations = [], [], []
    for _ in range(num_trajectories):
        state = torch.randn(D, generator=generator)
        for _ in range(length):
            action = 2 * torch.rand(A, generator=generator) - 1
            next_state = step(state, action)
            observations.append(state)
            actions.append(action)
            next_observations.append(next_state)
            state = next_state
    return TensorDict(
        {
            "observation": torch.stack(observations),
            "action": torch.stack(actions),
            ("next", "observation"): torch.stack(next_observations),
        },
        batch_size=[len(observations)],
    )


def open_loop_error(model: EnsembleDynamics, rows: TensorDict, steps: int) -> float:
    """RMSE of the members' mean after ``steps`` open-loop steps along every window."""
    windows = rollout_windows(rows["observation"], rows["next", "observation"], steps)
    state = rows["observation"][windows[:, 0]]
    with torch.no_grad():
        for k in range(steps):
            action = rows["action"][windows[:, k]]
            state = model.predict(state, action)
    truth = rows["next", "observation"][windows[:, -1]]
    return float((state.mean(0) - truth).pow(2).mean().sqrt())


def test_rollout_windows_chain_the_rows_of_each_trajectory():
    rows = trajectories(linear_system(), num_trajectories=4, length=6)
    observation, next_observation = rows["observation"], rows["next", "observation"]
    windows = rollout_windows(observation, next_observation, 3)
    assert windows.shape == (4 * (6 - 2), 3)  # none across the 3 resets
    torch.testing.assert_close(observation[windows[:, 1:]], next_observation[windows[:, :-1]])
    assert rollout_windows(observation, next_observation, 1).shape == (24, 1)
    assert rollout_windows(observation, next_observation, 7).shape == (0, 7)
    assert rollout_windows(observation[:3], next_observation[:3], 7).shape == (0, 7)


def test_rollout_loss_of_one_step_is_the_loss():
    model = with_random_statistics(make_model())
    rows = transitions(nonlinear_system, 40)
    one_step = [rows["observation"], rows["action"], rows["next", "observation"]]
    torch.testing.assert_close(
        model.rollout_loss(*(tensor[None, :, None] for tensor in one_step)),
        model.loss(*(tensor[None] for tensor in one_step)),
    )


def test_rollout_loss_scores_each_members_own_prediction():
    model = with_random_statistics(make_model())
    rows = trajectories(nonlinear_system, num_trajectories=5, length=4)
    windows = rollout_windows(rows["observation"], rows["next", "observation"], 3)
    observation, action, next_observation = (
        rows[key][windows][None] for key in ("observation", "action", ("next", "observation"))
    )
    expected = []
    for member in range(E):
        state, total = observation[0, :, 0], 0.0
        for k in range(3):
            total = (
                total
                + model.loss(
                    state[None].expand(E, -1, -1), action[:, :, k], next_observation[:, :, k]
                )[member]
            )
            state = looped_prediction(model, state, action[0, :, k], member)
        expected.append(total / 3)
    torch.testing.assert_close(
        model.rollout_loss(observation, action, next_observation), torch.stack(expected)
    )


def test_multistep_epochs_lower_the_open_loop_error():
    rows = trajectories(nonlinear_system, num_trajectories=60, length=20)
    held_out = trajectories(nonlinear_system, num_trajectories=20, length=20, seed=1)
    model = make_model(hidden_sizes=(64, 64))
    fit(model, rows, epochs=5, batch_size=100, progress=False)
    before = open_loop_error(model, held_out, 5)
    losses = fit(
        model,
        rows,
        epochs=1,
        batch_size=100,
        warm_start=True,
        progress=False,
        rollout_steps=5,
        rollout_epochs=10,
    )
    assert losses["train_loss"].shape == losses["validation_loss"].shape == (11, E)
    assert torch.isfinite(losses["validation_loss"]).all()
    assert (losses["train_loss"][-1] < losses["train_loss"][1]).all()  # the 5-step loss fell
    assert open_loop_error(model, held_out, 5) < before


def test_multistep_epochs_need_consecutive_transitions():
    rows = trajectories(linear_system(), num_trajectories=10, length=10)
    shuffled = rows[torch.randperm(rows.shape[0])]
    with pytest.raises(ValueError, match="rollout_steps=3 consecutive training transitions"):
        fit(make_model(), shuffled, epochs=1, rollout_steps=3, rollout_epochs=1, progress=False)


# ---- checkpoints and TorchRL data ----


def test_state_dict_round_trip():
    model = with_random_statistics(make_model())
    restored = make_model()
    restored.load_state_dict(model.state_dict())
    observation, action = torch.randn(5, D), torch.randn(5, A)
    torch.testing.assert_close(
        restored.predict(observation, action), model.predict(observation, action)
    )


@pytest.mark.parametrize("observation_dim, action_dim", [(D + 1, A), (D, A + 2)])
def test_loading_other_sizes_names_both_shapes(observation_dim, action_dim):
    other = EnsembleDynamics(observation_dim, action_dim, ensemble_size=E, hidden_sizes=HIDDEN)
    with pytest.raises(RuntimeError, match="size mismatch") as error:
        make_model().load_state_dict(other.state_dict())
    message = str(error.value)
    assert (
        f"torch.Size([{E}, {observation_dim + action_dim}, {HIDDEN[0]}]) from checkpoint" in message
    )
    assert f"the shape in current model is torch.Size([{E}, {D + A}, {HIDDEN[0]}])" in message


def test_fit_from_replay_buffer_of_env_rollout():
    env = TransformedEnv(
        DMControlEnv("cartpole", "balance"),
        Compose(CatTensors(["position", "velocity"], "observation"), DoubleToFloat()),
    )
    env.set_seed(0)
    rollout = env.rollout(300, break_when_any_done=False)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    buffer.extend(rollout)
    model = EnsembleDynamics(5, 1, ensemble_size=2, hidden_sizes=(32, 32))
    losses = fit(model, buffer, epochs=15, batch_size=50, progress=False)
    assert losses["validation_loss"][-1].max() < 0.5 * losses["validation_loss"][0].min()
    torch.testing.assert_close(
        model.observation_normalizer.loc, rollout["observation"].mean(0), atol=0.2, rtol=0.1
    )
    prediction = model(rollout[:10].clone())
    assert prediction["next", "observation"].shape == (2, 10, 5)
