"""Named slices of a flat observation vector."""

from __future__ import annotations

from collections.abc import Sequence

import torch


class ObservationLayout:
    """Ordered, named, contiguous slices of a flat observation vector.

    Every task documents its observation as such a layout (see ``docs/tasks.md``); the task
    writes its observation pieces in this order and the reward module reads them back by name.

    Args:
        fields (sequence of (str, int)): the name and width of each slice, in order.

    Examples:
        >>> import torch
        >>> layout = ObservationLayout([("qpos", 3), ("goal", 1)])
        >>> layout.dim
        4
        >>> obs = torch.arange(8.0).reshape(2, 4)
        >>> layout.get(obs, "goal")
        tensor([[3.],
                [7.]])
    """

    def __init__(self, fields: Sequence[tuple[str, int]]):
        self.fields = tuple((str(name), int(size)) for name, size in fields)
        names = [name for name, _ in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"Observation field names must be unique, got {names}.")
        if any(size <= 0 for _, size in self.fields):
            raise ValueError(f"Observation field sizes must be positive, got {self.fields}.")
        self._slices = {}
        start = 0
        for name, size in self.fields:
            self._slices[name] = slice(start, start + size)
            start += size
        self.dim = start

    @property
    def names(self) -> list[str]:
        """The field names, in order."""
        return [name for name, _ in self.fields]

    def slice(self, name: str) -> slice:
        """The slice of field ``name`` in the flat vector."""
        try:
            return self._slices[name]
        except KeyError:
            raise KeyError(
                f"Unknown observation field {name!r}; the fields are {self.names}."
            ) from None

    def get(self, observation: torch.Tensor, name: str) -> torch.Tensor:
        """Field ``name`` of ``observation`` (shape ``[*B, dim]``), shape ``[*B, size]``."""
        self.check(observation)
        return observation[..., self.slice(name)]

    def check(self, observation: torch.Tensor, what: str = "observation") -> None:
        """Raise a ``ValueError`` naming both sizes if the last dimension is not ``dim``."""
        if observation.ndim == 0 or observation.shape[-1] != self.dim:
            raise ValueError(
                f"Expected {what} with last dimension {self.dim} (fields {self.names}), "
                f"got shape {tuple(observation.shape)}."
            )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({list(self.fields)})"
