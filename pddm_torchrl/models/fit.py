"""Fitting an :class:`~pddm_torchrl.models.EnsembleDynamics` to transitions (Algorithm 1)."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import ReplayBuffer
from tqdm.auto import tqdm

from pddm_torchrl.models.ensemble import EnsembleDynamics
from pddm_torchrl.validation import check_in_interval, check_positive_int

# fit warns about dropped transitions once a process, at the first drop
_warned_non_finite = False


class SymmetryAugmentation:
    """An ``augment`` hook for :func:`fit` that adds a symmetric image of every transition.

    Returns the rows followed by their images: each row's observation and next observation
    mapped by one of ``observation_maps`` (the same map for both; actions unchanged), the maps
    taken in turn over the rows, which :func:`fit` passes in random order, so the data
    doubles and no random number is drawn. Each map must be a symmetry of the dynamics: the
    baoding task's ball swap (two identical balls relabelled), or a quarter turn of the cube's
    own frame (:func:`~pddm_torchrl.tasks.cube.turn_cube_frame`).

    Args:
        *observation_maps (callable): ``[*B, D] -> [*B, D]``, symmetries of the dynamics; at
            least one.

    Keyword Args:
        observation_key (NestedKey): defaults to ``"observation"``.
        next_observation_key (NestedKey): defaults to ``("next", "observation")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict(
        ...     {"observation": torch.tensor([[1.0, 2.0]]), "action": torch.zeros(1, 1),
        ...      ("next", "observation"): torch.tensor([[3.0, 4.0]])}, [1])
        >>> augmented = SymmetryAugmentation(lambda obs: obs.flip(-1))(rows)
        >>> augmented["observation"]
        tensor([[1., 2.],
                [2., 1.]])
    """

    def __init__(
        self,
        *observation_maps: Callable[[torch.Tensor], torch.Tensor],
        observation_key: NestedKey = "observation",
        next_observation_key: NestedKey = ("next", "observation"),
    ):
        if not observation_maps:
            raise ValueError("SymmetryAugmentation needs at least one observation map.")
        self.observation_maps = observation_maps
        self.keys = (observation_key, next_observation_key)

    def __call__(self, rows: TensorDictBase) -> TensorDictBase:
        images = rows.clone(recurse=False)
        choice = torch.arange(rows.shape[0]) % len(self.observation_maps)
        for key in self.keys:
            value = rows.get(key)
            image = value.clone()
            for index, observation_map in enumerate(self.observation_maps):
                chosen = choice == index
                image[chosen] = observation_map(value[chosen])
            images.set(key, image)
        return torch.cat([rows, images], dim=0)


def make_optimizer(module: nn.Module, lr: float = 1e-3) -> torch.optim.Adam:
    """Adam over ``module``'s parameters (paper, appendix: learning rate ``1e-3``), with
    PyTorch's fused kernel: one pass over each parameter per step instead of one per update
    term (an E = 1 or 3 epoch 6-10% faster here, ``docs/results.md``).

    Examples:
        >>> model = EnsembleDynamics(observation_dim=4, action_dim=2, hidden_sizes=(32, 32))
        >>> make_optimizer(model).defaults["fused"]
        True
    """
    return torch.optim.Adam(module.parameters(), lr=lr, fused=True)


def fit(
    model: EnsembleDynamics,
    data: ReplayBuffer | TensorDictBase,
    epochs: int,
    batch_size: int = 500,
    lr: float = 1e-3,
    *,
    warm_start: bool = False,
    optimizer: torch.optim.Optimizer | None = None,
    validation_fraction: float = 0.1,
    augment: Callable[[TensorDictBase], TensorDictBase] | None = None,
    update_normalizers: bool = True,
    generator: torch.Generator | None = None,
    progress: bool = True,
    compute_dtype: torch.dtype | None = None,
    rollout_steps: int = 1,
    rollout_epochs: int = 0,
) -> TensorDictBase:
    """Fit every member of ``model`` to the transitions in ``data`` (paper, Algorithm 1 and
    appendix: MSE on normalized deltas, Adam with learning rate ``1e-3``, batches of 500).

    The rows (``model.in_keys`` and ``model.out_keys``, i.e. ``"observation"``, ``"action"``
    and ``("next", "observation")`` in TorchRL's layout) are read from a replay buffer or a
    tensordict; rows with a NaN or infinite entry are dropped (counted in the result; the first
    drop of the process warns) and the others split at random into a training and a validation
    set. ``augment`` is applied to the training rows, the normalizer statistics are refreshed
    from them, and the weights are re-initialized unless ``warm_start``. Each epoch is one pass
    over the training rows in which every member follows its own random order, so the members
    see different minibatches (the paper's ensemble); all members take each gradient step in one
    vectorized computation. After each epoch the training loss and the weights are checked to
    be finite (one host synchronization an epoch).

    ``rollout_epochs`` more epochs (not in the paper) then fit the multi-step loss
    :meth:`~pddm_torchrl.models.EnsembleDynamics.rollout_loss` over windows of
    ``rollout_steps`` consecutive training transitions (:func:`rollout_windows`: rows stored
    one after the other where each starts at the state the one before ends in, as a collector
    writes a trajectory), each member rolling its own predictions along the recorded actions.
    ``augment`` maps every state of a window alike.

    Args:
        model (EnsembleDynamics): the ensemble, fitted in place.
        data (ReplayBuffer or TensorDictBase): the transitions, any batch shape.
        epochs (int): passes over the training rows (Table 1 of the paper: 40).
        batch_size (int): rows per member per gradient step. Defaults to 500.
        lr (float): learning rate of the optimizer built when ``optimizer`` is ``None``
            (:func:`make_optimizer`). Defaults to ``1e-3``.

    Keyword Args:
        warm_start (bool): keep the current weights instead of drawing new ones (the paper's
            ablation finds little difference). Defaults to ``False``.
        optimizer (torch.optim.Optimizer, optional): an optimizer over ``model.parameters()``
            to keep across calls; its state is cleared when the weights are re-initialized.
        validation_fraction (float): share of rows held out, in ``[0, 1)``. Defaults to 0.1.
        augment (callable, optional): ``TensorDict[N] -> TensorDict[N']`` applied to the
            training rows, e.g. :class:`SymmetryAugmentation`.
        update_normalizers (bool): refresh the normalizer statistics from the training rows.
            Defaults to ``True``.
        generator (torch.Generator, optional): the source of the split and minibatch order.
        progress (bool): show a tqdm progress bar of the epochs where stderr is a terminal
            or in a notebook (none in a log file). Defaults to ``True``.
        compute_dtype (torch.dtype, optional): run the training steps' matrix products under
            ``torch.autocast`` in this dtype (``torch.bfloat16``: about 2x faster on CPUs with
            AMX or AVX512-BF16); the weights, the optimizer state and the validation loss stay
            in float32.
            Defaults to ``None`` (float32 throughout).
        rollout_steps (int): ``K``, the transitions of a window of the multi-step epochs,
            ``>= 1``. Defaults to ``1``.
        rollout_epochs (int): passes of the multi-step loss over the windows after the
            ``epochs``, ``>= 0``. Defaults to ``0`` (the paper's one-step fit only).

    Returns:
        TensorDict of batch size ``[epochs + rollout_epochs]``: ``"train_loss"`` and
        ``"validation_loss"``, each ``[epochs + rollout_epochs, E]`` (one loss per member, in
        normalized delta units; the multi-step epochs' training loss is the ``K``-step one, every
        validation loss the one-step loss on the held-out rows, NaN when
        ``validation_fraction`` is 0), and ``"dropped_rows"`` (int, non-tensor): the number of
        transitions dropped for a NaN or infinite entry.

    Raises:
        ValueError: if no transition is finite, or if ``rollout_epochs`` is positive and no
            window of ``rollout_steps`` consecutive training transitions exists.
        RuntimeError: if the training loss or a weight is not finite after an epoch (the fit
            diverged, e.g. for a learning rate too high); the message names the epoch.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> observation, action = torch.randn(1000, 3), torch.randn(1000, 2)
        >>> rows = TensorDict({"observation": observation, "action": action,
        ...     ("next", "observation"): observation + 0.1 * action.sum(-1, keepdim=True)}, [1000])
        >>> model = EnsembleDynamics(3, 2, hidden_sizes=(32, 32))
        >>> losses = fit(model, rows, epochs=2, batch_size=100, progress=False)
        >>> losses["train_loss"].shape
        torch.Size([2, 3])
        >>> losses["dropped_rows"]
        0
    """
    check_positive_int("epochs", epochs)
    check_positive_int("batch_size", batch_size)
    check_in_interval("validation_fraction", validation_fraction, 0.0, 1.0, open_high=True)
    check_positive_int("rollout_steps", rollout_steps)
    check_positive_int("rollout_epochs", rollout_epochs, allow_zero=True)
    keys = (*model.in_keys, *model.out_keys)
    device = next(model.parameters()).device
    rows, dropped_rows = _finite_rows(_transitions(data, keys).to(device))
    train_rows, validation_rows, is_train = _split(rows, validation_fraction, generator)
    windows = None
    if rollout_epochs:
        windows = _training_windows(rows, is_train, rollout_steps, keys)
        if augment is not None:
            windows = augment(windows)
        windows = [windows.get(key) for key in keys]
    if augment is not None:
        train_rows = _transitions(augment(train_rows), keys)
    train = [train_rows.get(key) for key in keys]
    validation = [validation_rows.get(key) for key in keys]
    if update_normalizers:
        model.update_normalizers_(*train)
    if optimizer is None:
        optimizer = make_optimizer(model, lr)
    if not warm_start:
        model.reset_parameters()
        optimizer.state.clear()
    total_epochs = epochs + rollout_epochs
    losses = TensorDict(
        {
            "train_loss": torch.empty(total_epochs, model.ensemble_size),
            "validation_loss": torch.empty(total_epochs, model.ensemble_size),
        },
        batch_size=[total_epochs],
    )
    losses.set_non_tensor("dropped_rows", dropped_rows)
    # disable=None: no bar where stderr is not a terminal (no redraws in a log file);
    # leave=None: cleared when it ends under another bar (train.py's iterations).
    bar = tqdm(range(total_epochs), desc="fit", disable=None if progress else True, leave=None)
    for epoch in bar:
        one_step = epoch < epochs
        train_loss = train_epoch(
            model,
            optimizer,
            train if one_step else windows,
            batch_size,
            generator,
            compute_dtype,
            loss=model.loss if one_step else model.rollout_loss,
        )
        if not _all_finite([train_loss, *model.parameters()]):
            raise RuntimeError(
                f"fit diverged in epoch {epoch + 1} of {total_epochs}: the training loss or a "
                "weight of the model is not finite (try a lower learning rate)."
            )
        losses["train_loss"][epoch] = train_loss
        losses["validation_loss"][epoch] = evaluate(model, validation, batch_size)
        if not bar.disable:
            bar.set_postfix(
                train=f"{losses['train_loss'][epoch].mean():.4g}",
                validation=f"{losses['validation_loss'][epoch].mean():.4g}",
            )
    return losses


def train_epoch(
    model: EnsembleDynamics,
    optimizer: torch.optim.Optimizer,
    rows: list[torch.Tensor],
    batch_size: int,
    generator: torch.Generator | None = None,
    compute_dtype: torch.dtype | None = None,
    loss: Callable[..., torch.Tensor] | None = None,
) -> torch.Tensor:
    """One pass over ``rows`` in which each member draws its own random minibatches.

    Args:
        model (EnsembleDynamics): the ensemble.
        optimizer (torch.optim.Optimizer): steps all members at once.
        rows (list of Tensor): observation ``[N, D]``, action ``[N, A]``, next observation
            ``[N, D]``; or windows ``[N, K, D]``, ``[N, K, A]``, ``[N, K, D]`` for
            ``loss=model.rollout_loss``.
        batch_size (int): rows per member per step (the last step takes the remainder).
        generator (torch.Generator, optional): the source of the orders.
        compute_dtype (torch.dtype, optional): the autocast dtype of the forward pass
            (``None``: float32).
        loss (callable, optional): the per-member loss of a minibatch, ``[E]``. Defaults to
            ``model.loss``.

    Returns:
        Tensor: shape ``[E]``, each member's loss averaged over the epoch's rows.
    """
    num_rows, device = rows[0].shape[0], rows[0].device
    noise = torch.rand(model.ensemble_size, num_rows, generator=generator)
    orders = noise.argsort(dim=1).to(device)
    total = torch.zeros(model.ensemble_size, device=device)
    loss = model.loss if loss is None else loss
    for indices in orders.split(batch_size, dim=1):
        with torch.autocast(device.type, dtype=compute_dtype, enabled=compute_dtype is not None):
            batch_loss = loss(*(tensor[indices] for tensor in rows))
        optimizer.zero_grad(set_to_none=True)
        batch_loss.sum().backward()
        optimizer.step()
        total += batch_loss.detach() * indices.shape[1]
    return total / num_rows


@torch.no_grad()
def evaluate(model: EnsembleDynamics, rows: list[torch.Tensor], batch_size: int) -> torch.Tensor:
    """Every member's loss on all of ``rows`` (observation, action, next observation), ``[E]``;
    NaN for no rows."""
    num_rows = rows[0].shape[0]
    total = torch.zeros(model.ensemble_size, device=rows[0].device)
    for chunk in zip(*(tensor.split(batch_size) for tensor in rows), strict=True):
        total += model.loss(*(tensor.unsqueeze(0) for tensor in chunk)) * chunk[0].shape[0]
    return total / num_rows


def _transitions(data: ReplayBuffer | TensorDictBase, keys: tuple[NestedKey, ...]) -> TensorDict:
    """The rows of ``data`` as a flat ``TensorDict[N]`` holding only ``keys``."""
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("Cannot fit a dynamics model to an empty replay buffer.")
        data = data[:]
    if not isinstance(data, TensorDictBase):
        raise TypeError(
            f"fit reads a TensorDictReplayBuffer or a TensorDict, got {type(data).__name__}."
        )
    missing = [key for key in keys if key not in data.keys(include_nested=True)]
    if missing:
        raise KeyError(
            f"The transitions lack the entries {missing}; fit needs {list(keys)} "
            f"(TorchRL layout: observation, action, ('next', observation))."
        )
    return data.select(*keys).reshape(-1).to_tensordict()


def _finite_rows(rows: TensorDict) -> tuple[TensorDict, int]:
    """The rows ``[N]`` of ``rows`` whose every entry is finite, and the number of the others.

    The first drop of the process warns, naming the number of rows and the offending keys.
    """
    non_finite = {
        key: ~torch.isfinite(value).reshape(rows.shape[0], -1).all(-1)
        for key, value in rows.items(include_nested=True, leaves_only=True)
    }
    dropped = torch.stack(list(non_finite.values())).any(0)
    num_dropped = int(dropped.sum())
    if num_dropped == 0:
        return rows, 0
    if num_dropped == rows.shape[0]:
        raise ValueError(f"Every one of the {num_dropped} transitions has a non-finite entry.")
    global _warned_non_finite
    if not _warned_non_finite:
        _warned_non_finite = True
        counts = ", ".join(
            f"{key!r}: {int(mask.sum())}" for key, mask in non_finite.items() if mask.any()
        )
        warnings.warn(
            f"fit dropped {num_dropped} of {rows.shape[0]} transitions holding NaN or inf "
            f"(rows per entry: {counts}); later drops in this process are not reported but "
            "counted in fit's 'dropped_rows'.",
            stacklevel=3,
        )
    return rows[~dropped], num_dropped


def _all_finite(tensors: Iterable[torch.Tensor]) -> bool:
    """Whether every element of ``tensors`` is finite, at one host synchronization."""
    return bool(torch.stack([torch.isfinite(tensor).all() for tensor in tensors]).all())


def _split(
    rows: TensorDict, validation_fraction: float, generator: torch.Generator | None
) -> tuple[TensorDict, TensorDict, torch.Tensor]:
    """A random split into training and validation rows (at least one training row), and the
    mask ``[N]`` of the training rows."""
    num_validation = min(int(round(validation_fraction * rows.shape[0])), rows.shape[0] - 1)
    order = torch.randperm(rows.shape[0], generator=generator).to(rows.device)
    is_train = torch.ones(rows.shape[0], dtype=torch.bool, device=rows.device)
    is_train[order[:num_validation]] = False
    return rows[order[num_validation:]], rows[order[:num_validation]], is_train


def rollout_windows(
    observation: torch.Tensor, next_observation: torch.Tensor, steps: int
) -> torch.Tensor:
    """The windows of ``steps`` consecutive transitions among rows stored in order, as row
    indices ``[W, steps]``: row ``i + 1`` continues row ``i`` when its observation is row
    ``i``'s next observation (a reset, or another trajectory, starts elsewhere).

    Args:
        observation (Tensor): ``[N, D]``.
        next_observation (Tensor): ``[N, D]``.
        steps (int): transitions per window, ``>= 1``.

    Examples:
        >>> import torch
        >>> observation = torch.tensor([[0.0], [1.0], [5.0], [6.0], [7.0]])  # a reset at row 2
        >>> next_observation = observation + 1
        >>> rollout_windows(observation, next_observation, 2)  # none across rows 1-2
        tensor([[0, 1],
                [2, 3],
                [3, 4]])
    """
    continues = (observation[1:] == next_observation[:-1]).all(-1)
    breaks = torch.cat([continues.new_zeros(1, dtype=torch.long), (~continues).long().cumsum(0)])
    starts = torch.arange(max(observation.shape[0] - steps + 1, 0), device=observation.device)
    chained = breaks[starts + steps - 1] == breaks[starts]
    return starts[chained].unsqueeze(1) + torch.arange(steps, device=observation.device)


def _training_windows(
    rows: TensorDict, is_train: torch.Tensor, steps: int, keys: tuple[NestedKey, ...]
) -> TensorDict:
    """The :func:`rollout_windows` of ``rows`` made of training rows only, ``TensorDict[W]``
    whose entries are ``[W, steps, ...]``."""
    observation_key, _, next_observation_key = keys
    windows = rollout_windows(rows.get(observation_key), rows.get(next_observation_key), steps)
    windows = windows[is_train[windows].all(-1)]
    if windows.shape[0] == 0:
        raise ValueError(
            f"rollout_epochs needs windows of rollout_steps={steps} consecutive training "
            f"transitions (each starting where the one before ends); the {rows.shape[0]} rows "
            "hold none. Fit on trajectories stored in order, or use a smaller rollout_steps."
        )
    return TensorDict({key: rows.get(key)[windows] for key in keys}, batch_size=windows.shape[:1])
