"""Per-column standardization whose statistics are registered buffers."""

from __future__ import annotations

import torch
from torch import nn

from pddm_torchrl.validation import check_positive_int


class Normalizer(nn.Module):
    """Affine per-column standardization ``x_n = (x - loc) / scale``.

    The statistics are registered buffers, so they travel with ``state_dict()`` and collectors
    sync them together with the weights (``collector.update_policy_weights_()``). Before the
    first :meth:`update_` the normalizer is the identity (``loc = 0``, ``scale = 1``).

    A column whose standard deviation is at most ``min_scale`` (a constant column, such as a
    goal that never changes within the data) keeps ``scale = 1``: it is only centred, so it
    normalizes to exactly zero on the data and never to NaN or inf off it. It unnormalizes to
    its constant ``loc`` whatever the input, so a model whose output is unnormalized (the
    ensemble's state delta) never moves a column that never moved in its data: the delta of a
    goal held within each episode is predicted exactly zero.

    Args:
        dim (int): the number of columns ``D``.
        min_scale (float): standard deviations at or below this count as zero.
            Defaults to ``1e-6``.

    Examples:
        >>> import torch
        >>> normalizer = Normalizer(2)
        >>> data = torch.tensor([[1.0, 5.0], [3.0, 5.0]])
        >>> normalizer.update_(data).normalize(data)
        tensor([[-1.,  0.],
                [ 1.,  0.]])
        >>> normalizer.unnormalize(normalizer.normalize(data))
        tensor([[1., 5.],
                [3., 5.]])
        >>> normalizer.unnormalize(torch.tensor([[0.5, 0.5]]))  # the constant column stays 5
        tensor([[2.5000, 5.0000]])
    """

    loc: torch.Tensor
    scale: torch.Tensor
    constant: torch.Tensor

    def __init__(self, dim: int, min_scale: float = 1e-6):
        super().__init__()
        check_positive_int("Normalizer dim", dim)
        self.min_scale = min_scale
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("constant", torch.zeros(dim, dtype=torch.bool))

    @property
    def dim(self) -> int:
        """The number of columns ``D``."""
        return self.loc.shape[0]

    @torch.no_grad()
    def update_(self, data: torch.Tensor) -> Normalizer:
        """Set the statistics to the column mean and standard deviation of ``data``.

        Args:
            data (Tensor): shape ``[N, D]`` with ``N >= 1``.

        Returns:
            this normalizer, updated in place.
        """
        if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] != self.dim:
            raise ValueError(
                f"Expected normalizer data of shape [N >= 1, {self.dim}], "
                f"got shape {tuple(data.shape)}."
            )
        data = data.to(self.loc.dtype)
        std = data.std(0, correction=0)
        self.loc.copy_(data.mean(0))
        self.constant.copy_(std <= self.min_scale)
        self.scale.copy_(std.masked_fill(self.constant, 1.0))
        return self

    @property
    def unnormalize_scale(self) -> torch.Tensor:
        """The factor of :meth:`unnormalize`, ``[D]``: ``scale``, and ``0`` in the constant
        columns."""
        return self.scale.masked_fill(self.constant, 0.0)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - loc) / scale`` for ``x`` of shape ``[*B, D]``."""
        return (x - self.loc) / self.scale

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x * scale + loc`` for ``x`` of shape ``[*B, D]``, the inverse of :meth:`normalize` on
        the data; ``loc`` in the constant columns."""
        return torch.addcmul(self.loc, x, self.unnormalize_scale)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, min_scale={self.min_scale}"
