"""The ensemble deep dynamics model of PDDM: ``s' = s + f_theta_e(s, a)`` for ``E`` members.

Two forwards, chosen by the caller and never by grad mode, autocast or an open context:
:class:`EnsembleDynamics` itself (training, and any inference that needs autograd, autocast or
the live weights) and the snapshot :meth:`EnsembleDynamics.frozen` builds, a
:class:`FrozenEnsembleDynamics` with the normalizers and biases folded into the weights, for
float32 inference with fixed weights (a planner builds one a control step).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from pddm_torchrl.models.normalizer import Normalizer
from pddm_torchrl.validation import check_positive_int


class EnsembleLinear(nn.Module):
    """``E`` independent affine layers applied as one batched matrix product.

    Member ``e`` computes ``x[e] @ weight[e] + bias[e]``, which is ``nn.Linear`` with weight
    ``weight[e].T`` and bias ``bias[e, 0]``. All members run in one ``torch.baddbmm``, in the
    forward and in the backward pass (:class:`EnsembleMLP` may also split the rows, see there).

    Args:
        ensemble_size (int): the number of members ``E``.
        in_features (int): input width ``K``.
        out_features (int): output width ``H``.

    Examples:
        >>> import torch
        >>> layer = EnsembleLinear(3, 4, 2)
        >>> layer(torch.randn(3, 10, 4)).shape
        torch.Size([3, 10, 2])
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Draw every member's weight and bias from ``U(-1/sqrt(K), 1/sqrt(K))``, the default
        initialization of ``nn.Linear``, independently per member."""
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        self.weight.uniform_(-bound, bound)
        self.bias.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Shape ``[E, N, K]`` (or ``[1, N, K]``, shared by all members) to ``[E, N, H]``."""
        return torch.baddbmm(self.bias, x.expand(self.weight.shape[0], -1, -1), self.weight)

    def extra_repr(self) -> str:
        ensemble_size, in_features, out_features = self.weight.shape
        return (
            f"ensemble_size={ensemble_size}, in_features={in_features}, out_features={out_features}"
        )


@torch.compiler.assume_constant_result
def intra_op_threads() -> int:
    """``torch.get_num_threads()``, read as a constant by ``torch.compile`` (no graph break)."""
    return torch.get_num_threads()


#: The fewest rows a chunk of :func:`balanced_row_chunks` may hold.
MIN_CHUNK_ROWS = 64


def row_split(ensemble_size: int, threads: int) -> int:
    """The chunks per member that make ``ensemble_size * chunks`` batched GEMMs a multiple of
    ``threads``: ``threads / gcd(E, threads)``, and ``1`` for one member (a single GEMM is
    threaded by itself).

    Examples:
        >>> row_split(3, threads=2), row_split(4, threads=2), row_split(1, threads=2)
        (2, 1, 1)
    """
    return 1 if ensemble_size == 1 else threads // math.gcd(ensemble_size, threads)


def balanced_row_chunks(ensemble_size: int, rows: int, threads: int) -> int:
    """Into how many chunks to split ``rows``: the :func:`row_split`, or ``1`` (no split) when
    it does not divide ``rows`` or would leave chunks of fewer than :data:`MIN_CHUNK_ROWS`.

    Examples:
        >>> balanced_row_chunks(3, 700, threads=2), balanced_row_chunks(4, 700, threads=2)
        (2, 1)
        >>> balanced_row_chunks(3, 701, threads=2), balanced_row_chunks(3, 100, threads=2)
        (1, 1)
    """
    chunks = row_split(ensemble_size, threads)
    return chunks if rows % chunks == 0 and rows // chunks >= MIN_CHUNK_ROWS else 1


def repeat_members(tensor: torch.Tensor, chunks: int) -> torch.Tensor:
    """``[E, ...]`` to the row split's ``[E * chunks, ...]``, member ``e``'s entry repeated
    ``chunks`` times (``tensor`` itself for one chunk).

    Examples:
        >>> repeat_members(torch.tensor([[1], [2]]), 2).flatten()
        tensor([1, 1, 2, 2])
    """
    if chunks == 1:
        return tensor
    return tensor.unsqueeze(1).expand(-1, chunks, *tensor.shape[1:]).flatten(0, 1)


class EnsembleMLP(nn.Sequential):
    """An ensemble of ReLU MLPs: :class:`EnsembleLinear` layers with ``nn.ReLU`` between them.

    Maps ``[E, N, in_features]`` (or ``[1, N, in_features]``, shared by the members) to
    ``[E, N, out_features]``; no activation after the last layer. ``nn.ReLU`` runs in place on
    the layer output (which the backward pass does not need), saving a memory pass and an
    allocation per hidden layer.

    **Row split.** PyTorch's CPU batched GEMM shares its batch out among the threads, so ``E``
    members on ``T`` threads keep them all busy only when ``T`` divides ``E``. Otherwise the
    rows are split into :func:`balanced_row_chunks` chunks and every layer runs on the batch
    ``E * chunks`` (each member's weight repeated ``chunks`` times, :func:`repeat_members`), a
    multiple of ``T``; the activations stay in that layout from the first layer to the last.
    3 members on 2 threads: a training epoch 9% faster (``docs/results.md``). Not under
    autocast: oneDNN threads its reduced-precision GEMMs itself.

    Args:
        ensemble_size (int): the number of members ``E``.
        in_features (int): input width.
        hidden_sizes (sequence of int): hidden widths.
        out_features (int): output width.

    Examples:
        >>> import torch
        >>> mlp = EnsembleMLP(3, 4, (32, 32), 2)
        >>> mlp(torch.randn(1, 10, 4)).shape
        torch.Size([3, 10, 2])
    """

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        hidden_sizes: Sequence[int],
        out_features: int,
    ):
        widths = [in_features, *hidden_sizes, out_features]
        layers: list[nn.Module] = []
        for width_in, width_out in zip(widths[:-1], widths[1:], strict=True):
            layers += [EnsembleLinear(ensemble_size, width_in, width_out), nn.ReLU(inplace=True)]
        super().__init__(*layers[:-1])
        self.ensemble_size = ensemble_size

    @property
    def linears(self) -> list[EnsembleLinear]:
        """The :class:`EnsembleLinear` layers, first to last."""
        return list(self)[::2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Shape ``[E or 1, N, in_features]`` to ``[E, N, out_features]``."""
        ensemble_size, rows = self.ensemble_size, x.shape[-2]
        chunks = 1
        if not torch.is_autocast_enabled(x.device.type):
            chunks = balanced_row_chunks(ensemble_size, rows, intra_op_threads())
        split_shape = (ensemble_size * chunks, rows // chunks, x.shape[-1])
        x = x.expand(ensemble_size, -1, -1).reshape(split_shape)
        for module in self:
            if isinstance(module, EnsembleLinear):
                bias, weight = (repeat_members(p, chunks) for p in (module.bias, module.weight))
                x = torch.baddbmm(bias, x, weight)
            else:
                x = module(x)
        return x.view(ensemble_size, rows, x.shape[-1])


def _shape(tensor: torch.Tensor) -> tuple[int, ...]:
    return tuple(tensor.shape)


class ObservationFrame(Protocol):
    """How an :class:`EnsembleDynamics` may write its states: a frame chosen from each state in
    which a symmetry of the dynamics holds by construction (e.g.
    :class:`~pddm_torchrl.tasks.cube.CubeFaceFrame`). ``frame`` is whatever identifies the
    chosen frame of each state (the cube's turn, ``[*B, 4]``); it broadcasts over a leading
    member dimension."""

    def canonicalize(self, observation: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """``[*B, D]`` -> the observation in its own canonical frame ``[*B, D]``, the frame."""

    def apply(self, observation: torch.Tensor, frame: Any) -> torch.Tensor:
        """``[*B, D]`` written in ``frame`` (a next observation in the frame of its state)."""

    def restore(self, observation: torch.Tensor, frame: Any) -> torch.Tensor:
        """``[*B, D]`` written in ``frame`` -> the same observation in the world's terms."""


class _EnsembleInterface(TensorDictModuleBase):
    """What :class:`EnsembleDynamics` and its :class:`FrozenEnsembleDynamics` share: the rank
    rule of :meth:`predict`, the shape checks and the TensorDict :meth:`forward`. Subclasses set
    ``ensemble_size``, ``observation_dim``, ``action_dim``, ``in_keys`` and ``out_keys`` and
    implement ``_predict``; ``frame`` (an :class:`ObservationFrame` or ``None``) wraps it."""

    ensemble_size: int
    observation_dim: int
    action_dim: int
    frame: ObservationFrame | None

    def predict(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next observation of every member, ``s' = s + unnormalize(f_e(norm(s), norm(a)))``.

        Args:
            observation (Tensor): ``[*B, D]`` (shared start) or ``[E, *B, D]`` (per member).
            action (Tensor): ``[*B, A]``, shared by all members.

        Returns:
            Tensor: the next observation, shape ``[E, *B, D]``.
        """
        return self._in_model_frame(self._predict_members, observation, action)

    def _in_model_frame(
        self,
        step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        observation: torch.Tensor,
        action: torch.Tensor,
    ) -> torch.Tensor:
        """``step(observation, action)`` taken in the frame each state chooses and its
        prediction restored (``step`` itself without a ``frame``)."""
        if self.frame is None:
            return step(observation, action)
        canonical, frame = self.frame.canonicalize(observation)
        return self.frame.restore(step(canonical, action), frame)

    def _predict_members(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """:meth:`predict` in the frame the observation is written in: the rank rule."""
        if observation.ndim == action.ndim:
            return self._predict(observation.unsqueeze(0), action.unsqueeze(0))
        if observation.ndim == action.ndim + 1:
            if observation.shape[0] != self.ensemble_size:
                raise ValueError(
                    f"Expected observation with a leading member dimension of size "
                    f"{self.ensemble_size} ([E, *B, ...]), got shape {_shape(observation)}."
                )
            return self._predict(observation, action.unsqueeze(0))
        raise ValueError(
            f"Expected observation [*B, {self.observation_dim}] with action "
            f"[*B, {self.action_dim}], or observation [{self.ensemble_size}, *B, "
            f"{self.observation_dim}] with action [*B, {self.action_dim}]; got observation "
            f"{_shape(observation)} and action {_shape(action)}."
        )

    def _predict(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """:meth:`predict` of observation ``[E or 1, *B, D]`` and action ``[1, *B, A]``."""
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the next observation ``[E, *B, D]`` under ``next_observation_key``.

        The entries follow the rank rule of :meth:`predict`. In the shared-start case a
        tensordict with a non-empty batch size ``[*B]`` cannot hold the member dimension, so it
        is expanded to ``[E, *B]`` (as :class:`tensordict.nn.EnsembleModule` does) and the
        expanded tensordict is returned; otherwise the tensordict is written in place.
        """
        observation, action = (_entry(tensordict, key) for key in self.in_keys)
        next_observation = self.predict(observation, action)
        if observation.ndim == action.ndim and tensordict.batch_dims > 0:
            tensordict = tensordict.expand(self.ensemble_size, *tensordict.batch_size)
        tensordict.set(self.out_keys[0], next_observation)
        return tensordict

    def _check_last_dim(self, tensor: torch.Tensor, size: int, name: str) -> None:
        if tensor.ndim == 0 or tensor.shape[-1] != size:
            raise ValueError(
                f"Expected {name} with last dimension {size}, got shape {_shape(tensor)}."
            )

    def _input_batch_shape(self, observation: torch.Tensor, action: torch.Tensor) -> list[int]:
        """The broadcast batch shape ``[E or 1, *B]`` of the network's inputs, checked."""
        self._check_last_dim(observation, self.observation_dim, "observation")
        self._check_last_dim(action, self.action_dim, "action")
        batch_shape = self._broadcast_batch(observation, action)
        if batch_shape[0] not in (1, self.ensemble_size):
            raise ValueError(
                f"Expected observation and action with a leading member dimension of size 1 or "
                f"{self.ensemble_size}, got shapes {_shape(observation)} and {_shape(action)}."
            )
        return batch_shape

    def _broadcast_batch(self, observation: torch.Tensor, action: torch.Tensor) -> list[int]:
        # The rule of torch.broadcast_shapes, written out: that function's own cost shows in
        # a planner's per-step overhead.
        shapes = (observation.shape[:-1], action.shape[:-1])
        rank = max(map(len, shapes))
        padded = ((1,) * (rank - len(shape)) + tuple(shape) for shape in shapes)
        pairs = list(zip(*padded, strict=True))
        if any(size not in (1, other) and other != 1 for size, other in pairs):
            raise ValueError(
                f"The batch shapes of observation {_shape(observation)} and action "
                f"{_shape(action)} do not broadcast."
            )
        return [other if size == 1 else size for size, other in pairs]


class FrozenEnsembleDynamics(_EnsembleInterface):
    """A float32 inference snapshot of an :class:`EnsembleDynamics`, built by
    :meth:`EnsembleDynamics.frozen`: the same :meth:`predict` (rank rule, shapes, keys) and the
    same function up to float rounding, with the normalizers and biases folded into the
    weights once, when it is built.

    With ``c_1 = b_1`` and ``c_k = b_k + c_{k-1} @ W_k``, ``relu(z + b) = max(z, -b) + b`` turns
    the MLP into hidden layers ``h_k = max(h_{k-1} @ W_k, -c_k)`` and the output
    ``h_L @ W_L + c_L``: each layer is one plain batched product and one clamp, without the pass
    that writes the bias into the output before the product adds to it. The normalizations fold
    into the first and last layers: ``norm(s) @ W_1 = (s - loc) @ (W_1 / scale)``, and the
    delta's scale and shift and the residual ``s + delta`` into ``W_L`` and ``c_L``. A step is
    thus the centred inputs, written straight into the network's input, the products, and
    ``s + c_L`` into which the last product accumulates. The centring stays explicit, so no
    cancellation is introduced. The layers are kept in the row split layout of the thread count
    at build time (:class:`EnsembleMLP`); with ``learn_variance`` only the mean is computed.

    The snapshot never tracks gradients and is valid while the model's weights and statistics
    are unchanged (it may share their memory): build a new one after ``fit``,
    ``load_state_dict`` or a weight sync.

    Args:
        model (EnsembleDynamics): the ensemble to snapshot.

    Attributes:
        weights (list of Tensor): ``W_k`` of every layer, the normalizer scales folded into the
            first and last, each ``[E * chunks, width_{k-1}, width_k]``.
        floors (list of Tensor): ``-c_k`` of every hidden layer, each ``[E * chunks, 1, width_k]``.
        output_bias (Tensor): ``c_L`` scaled and shifted to a delta, ``[E, 1, D]``.
        observation_loc (Tensor): the observation's centre, ``[D]``.
        action_loc (Tensor): the action's centre, ``[A]``.
        chunks (int): the row split of the layers' layout (:func:`row_split`).
        threads (int): the thread count it is built for.

    Examples:
        >>> import torch
        >>> model = EnsembleDynamics(observation_dim=4, action_dim=2, hidden_sizes=(32, 32))
        >>> frozen = model.frozen()
        >>> state = torch.zeros(128, 4)
        >>> for _ in range(7):  # a planner's rollout: member e advances from its own state
        ...     state = frozen.predict(state, torch.zeros(128, 2))
        >>> state.shape
        torch.Size([3, 128, 4])
        >>> action = torch.ones(128, 2)
        >>> torch.allclose(frozen.predict(state, action), model.predict(state, action), atol=1e-5)
        True
    """

    @torch.no_grad()
    def __init__(self, model: EnsembleDynamics):
        super().__init__()
        self.ensemble_size = model.ensemble_size
        self.observation_dim = dim = model.observation_dim
        self.action_dim = model.action_dim
        self.in_keys, self.out_keys = list(model.in_keys), list(model.out_keys)
        self.frame = model.frame
        scales = [model.observation_normalizer.scale, model.action_normalizer.scale]
        delta = model.delta_normalizer
        linears = model.network.linears
        weights = [layer.weight.detach() for layer in linears]
        biases = [linears[0].bias.detach()]
        for layer, weight in zip(linears[1:], weights[1:], strict=True):
            biases.append(torch.baddbmm(layer.bias, biases[-1], weight))
        weights[0] = weights[0] / torch.cat(scales).unsqueeze(-1)
        weights[-1] = weights[-1][..., :dim] * delta.unnormalize_scale
        self.threads = intra_op_threads()
        self.chunks = row_split(self.ensemble_size, self.threads)
        self.weights = [repeat_members(weight, self.chunks) for weight in weights]
        self.floors = [repeat_members(bias.neg(), self.chunks) for bias in biases[:-1]]
        self.output_bias = biases[-1][..., :dim] * delta.unnormalize_scale + delta.loc
        self.observation_loc = model.observation_normalizer.loc
        self.action_loc = model.action_normalizer.loc

    def _predict(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        batch_shape = self._input_batch_shape(observation, action)
        members, rows = self.ensemble_size, math.prod(batch_shape[1:])
        chunks = balanced_row_chunks(members, rows, self.threads)
        weights, floors = self.weights, self.floors
        if chunks != self.chunks:  # no split: each member's first copy
            weights, floors = ([t[:: self.chunks] for t in ts] for ts in (weights, floors))
        shape, split_shape = (members, *batch_shape[1:]), (members * chunks, rows // chunks)
        state_dim, action_dim = self.observation_dim, self.action_dim
        inputs = observation.new_empty(*shape, state_dim + action_dim)
        state_part, action_part = inputs[..., :state_dim], inputs[..., state_dim:]
        state_part.copy_(observation.expand_as(state_part)).sub_(self.observation_loc)
        action_part.copy_(action.expand_as(action_part)).sub_(self.action_loc)
        hidden = inputs.view(*split_shape, inputs.shape[-1])
        for weight, floor in zip(weights[:-1], floors, strict=True):
            hidden = torch.bmm(hidden, weight).clamp_min_(floor)
        next_observation = observation.new_empty(*shape, state_dim)
        output_bias = self.output_bias.view(members, *[1] * (len(shape) - 1), state_dim)
        torch.add(observation.expand(*shape, state_dim), output_bias, out=next_observation)
        next_observation.view(*split_shape, state_dim).baddbmm_(hidden, weights[-1])
        return next_observation


class EnsembleDynamics(_EnsembleInterface):
    """An ensemble of ``E`` MLPs predicting the next observation (PDDM, "Learning the Dynamics").

    Member ``e`` predicts ``s' = s + f_e(s, a)`` where ``f_e`` maps the normalized observation
    and normalized action to the normalized state delta (the paper's
    ``p(s'|s, a) = N(f(s, a), Sigma)``, fitted with a mean squared error). The members differ
    only by their initialization and by their minibatches (see :func:`~pddm_torchrl.models.fit`).
    All members run as one batched computation (:class:`EnsembleMLP`), with no Python loop
    over members; the hot path is tensor-only and ``torch.compile``-able. The three
    :class:`~pddm_torchrl.models.Normalizer` statistics (observation, action, delta) are
    registered buffers.

    Rank rule of :meth:`predict` and :meth:`forward` (``*B`` is any batch shape; the two batch
    shapes broadcast against each other):

    - shared start, ``observation.ndim == action.ndim``: observation ``[*B, D]``, action
      ``[*B, A]`` -> next observation ``[E, *B, D]``, every member starting from the same state;
    - per member, ``observation.ndim == action.ndim + 1``: observation ``[E, *B, D]`` (member
      ``e`` follows its own trajectory), action ``[*B, A]`` shared by the members ->
      ``[E, *B, D]``.

    This module's forward is the training one, and serves any inference too (under
    ``torch.autocast("cpu", dtype=torch.bfloat16)`` the matrix products run in bfloat16 on the
    float32 weights while the normalization and the residual ``s + delta`` stay in float32, so
    the prediction is float32). For float32 inference with fixed weights, :meth:`frozen` builds
    a faster snapshot, :class:`FrozenEnsembleDynamics`.

    Args:
        observation_dim (int): ``D``.
        action_dim (int): ``A``.
        ensemble_size (int): ``E``. Defaults to 3 (paper, Table 1).
        hidden_sizes (sequence of int): hidden widths of the ReLU MLPs. Defaults to
            ``(500, 500)`` (paper, appendix).

    Keyword Args:
        learn_variance (bool): also learn a diagonal Gaussian covariance of the normalized
            delta, fitted by Gaussian negative log-likelihood (the paper mentions it and finds it
            unnecessary). Predictions stay the mean. Defaults to ``False``.
        observation_key (NestedKey): input observation entry. Defaults to ``"observation"``.
        action_key (NestedKey): input action entry. Defaults to ``"action"``.
        next_observation_key (NestedKey): output entry. Defaults to ``("next", "observation")``.
        frame (ObservationFrame, optional): fit and predict every transition in the frame
            its state chooses (:class:`ObservationFrame`; the cube:
            :class:`~pddm_torchrl.tasks.cube.CubeFaceFrame`), so that a symmetry of the
            dynamics holds by construction: :meth:`predict` canonicalizes each state, predicts
            there and restores the prediction; :meth:`loss` and :meth:`update_normalizers_` write
            each next observation in its state's frame. Defaults to ``None`` (the
            observation as it is).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = EnsembleDynamics(observation_dim=4, action_dim=2, hidden_sizes=(32, 32))
        >>> model.predict(torch.zeros(10, 4), torch.zeros(10, 2)).shape
        torch.Size([3, 10, 4])
        >>> model.predict(torch.zeros(3, 10, 4), torch.zeros(10, 2)).shape
        torch.Size([3, 10, 4])
        >>> td = TensorDict({"observation": torch.zeros(10, 4), "action": torch.zeros(10, 2)}, [10])
        >>> model(td)["next", "observation"].shape
        torch.Size([3, 10, 4])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        ensemble_size: int = 3,
        hidden_sizes: Sequence[int] = (500, 500),
        *,
        learn_variance: bool = False,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_observation_key: NestedKey = ("next", "observation"),
        frame: ObservationFrame | None = None,
    ):
        super().__init__()
        self.frame = frame
        self.observation_dim = check_positive_int("observation_dim", observation_dim)
        self.action_dim = check_positive_int("action_dim", action_dim)
        self.ensemble_size = check_positive_int("ensemble_size", ensemble_size)
        hidden_sizes = tuple(check_positive_int("each hidden size", size) for size in hidden_sizes)
        self.learn_variance = learn_variance
        self.in_keys = [observation_key, action_key]
        self.out_keys = [next_observation_key]
        self.observation_normalizer = Normalizer(observation_dim)
        self.action_normalizer = Normalizer(action_dim)
        self.delta_normalizer = Normalizer(observation_dim)
        outputs_per_dim = 2 if learn_variance else 1
        self.network = EnsembleMLP(
            ensemble_size,
            observation_dim + action_dim,
            hidden_sizes,
            outputs_per_dim * observation_dim,
        )
        if learn_variance:
            self.max_log_variance = nn.Parameter(torch.empty(ensemble_size, observation_dim))
            self.min_log_variance = nn.Parameter(torch.empty(ensemble_size, observation_dim))
            self._reset_log_variance_bounds()

    # ---- parameters and statistics ----

    @torch.no_grad()
    def _reset_log_variance_bounds(self) -> None:
        self.max_log_variance.fill_(0.5)
        self.min_log_variance.fill_(-10.0)

    def reset_parameters(self) -> None:
        """Re-draw every member's weights (the normalizer statistics are kept)."""
        for layer in self.network.linears:
            layer.reset_parameters()
        if self.learn_variance:
            self._reset_log_variance_bounds()

    def update_normalizers_(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        next_observation: torch.Tensor,
    ) -> None:
        """Refresh the observation, action and delta statistics from transitions.

        Args:
            observation (Tensor): shape ``[N, D]``.
            action (Tensor): shape ``[N, A]``.
            next_observation (Tensor): shape ``[N, D]``.
        """
        observation, next_observation = self.in_frame(observation, next_observation)
        self.observation_normalizer.update_(observation)
        self.action_normalizer.update_(action)
        self.delta_normalizer.update_(next_observation - observation)

    def in_frame(
        self, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Transitions ``[*B, D]`` written in the frame of their state (as they are without a
        ``frame``): what :meth:`loss` and :meth:`update_normalizers_` fit."""
        if self.frame is None:
            return observation, next_observation
        canonical, frame = self.frame.canonicalize(observation)
        return canonical, self.frame.apply(next_observation, frame)

    def frozen(self) -> FrozenEnsembleDynamics:
        """A float32 inference snapshot of the current weights and statistics, with the
        normalizers and biases folded in (:class:`FrozenEnsembleDynamics`)."""
        return FrozenEnsembleDynamics(self)

    # ---- the forward ----

    def normalized_delta(
        self, observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The network output: normalized delta mean and, if learned, its log-variance.

        Args:
            observation (Tensor): shape ``[E or 1, *B, D]``.
            action (Tensor): shape ``[E or 1, *B, A]``; ``*B`` broadcasts with the observation's.

        Returns:
            the mean ``[E, *B, D]`` and the log-variance ``[E, *B, D]`` (``None`` unless
            ``learn_variance``), both in normalized delta units.
        """
        batch_shape = self._input_batch_shape(observation, action)
        inputs = torch.cat(
            [
                self.observation_normalizer.normalize(observation).expand(
                    *batch_shape, self.observation_dim
                ),
                self.action_normalizer.normalize(action).expand(*batch_shape, self.action_dim),
            ],
            dim=-1,
        )
        output = self.network(inputs.reshape(batch_shape[0], -1, inputs.shape[-1]))
        output = output.reshape(self.ensemble_size, *batch_shape[1:], output.shape[-1])
        if not self.learn_variance:
            return output, None
        mean, raw_log_variance = output.chunk(2, dim=-1)
        return mean, self._bounded_log_variance(raw_log_variance)

    def _predict(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        delta, _ = self.normalized_delta(observation, action)
        return observation + self.delta_normalizer.unnormalize(delta)

    def _bounded_log_variance(self, raw: torch.Tensor) -> torch.Tensor:
        """Softly bound the log-variance between the learned ``min_log_variance`` and
        ``max_log_variance`` (as in PETS, Chua et al. 2018)."""
        member_shape = (self.ensemble_size, *([1] * (raw.ndim - 2)), self.observation_dim)
        high = self.max_log_variance.reshape(member_shape)
        low = self.min_log_variance.reshape(member_shape)
        bounded = high - nn.functional.softplus(high - raw)
        return low + nn.functional.softplus(bounded - low)

    # ---- training objective ----

    def loss(
        self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """Per-member training loss on normalized delta targets.

        The mean squared error between ``f_e(norm(s), norm(a))`` and ``norm(s' - s)`` (paper,
        appendix: MSE), or with ``learn_variance`` the Gaussian negative log-likelihood
        ``mean((mu - y)^2 exp(-log var) + log var)`` (constant dropped) plus ``0.01`` times the
        gap between the log-variance bounds.

        Args:
            observation (Tensor): shape ``[E or 1, *B, D]``.
            action (Tensor): shape ``[E or 1, *B, A]``.
            next_observation (Tensor): shape ``[E or 1, *B, D]``.

        Returns:
            Tensor: shape ``[E]``, one loss per member.
        """
        observation, next_observation = self.in_frame(observation, next_observation)
        target = self.delta_normalizer.normalize(next_observation - observation)
        mean, log_variance = self.normalized_delta(observation, action)
        squared_error = (mean - target).pow(2).flatten(1)
        if log_variance is None:
            return squared_error.mean(1)
        log_variance = log_variance.flatten(1)
        nll = (squared_error * torch.exp(-log_variance) + log_variance).mean(1)
        bound_gap = (self.max_log_variance - self.min_log_variance).sum(1)
        return nll + 0.01 * bound_gap

    def rollout_loss(
        self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """Per-member multi-step loss along windows of ``K`` consecutive transitions (not in
        the paper, which fits one step).

        Each member starts from the window's first true state and follows its own predictions
        with the recorded actions; step ``k`` scores :meth:`loss` of the member's predicted
        state ``s_hat_k`` (``s_hat_0 = s_0``) against the true ``s_{k+1}``, so the target is the
        delta that brings the member's own drifted state back to the data. The loss is the mean
        over the ``K`` steps, and gradients flow through the rollout.

        Args:
            observation (Tensor): the window's states ``s_0..s_{K-1}``, ``[E or 1, *B, K, D]``
                (only ``s_0`` is read).
            action (Tensor): ``a_0..a_{K-1}``, ``[E or 1, *B, K, A]``.
            next_observation (Tensor): ``s_1..s_K``, ``[E or 1, *B, K, D]``.

        Returns:
            Tensor: shape ``[E]``, one loss per member; with ``K = 1`` it is :meth:`loss`.
        """
        state = observation[..., 0, :]
        losses = []
        for step_action, step_next in zip(
            action.unbind(-2), next_observation.unbind(-2), strict=True
        ):
            losses.append(self.loss(state, step_action, step_next))
            state = self._in_model_frame(self._predict, state, step_action)
        return torch.stack(losses).mean(0)


def _entry(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"EnsembleDynamics reads the entry {key!r}, which the tensordict lacks; its keys "
            f"are {sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))}."
        )
    return value
