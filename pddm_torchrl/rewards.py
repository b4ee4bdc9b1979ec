"""Per-task reward modules (paper, Table 2), shared by the environments and the planners.

Each reward is a :class:`~tensordict.nn.TensorDictModuleBase` over any leading batch shape:
it reads ``"action"`` and ``("next", "observation")`` and writes ``("next", "reward")`` and
``("next", "terminated")`` (a drop ends the episode). Goals live inside the observation, so a
reward is a function of the action and the next observation only. The planners call the tensor
method :meth:`TaskReward.compute` directly in their hot loop; the dm_control tasks call the
very same method after every physics step, so the env reward *is* this module's output.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pddm_torchrl.observation import ObservationLayout


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", *((key,) if isinstance(key, str) else tuple(key)))


class TaskReward(TensorDictModuleBase):
    """Base class of the task rewards.

    Subclasses set the class attribute :attr:`layout` (their observation layout),
    :attr:`action_dim`, and implement :meth:`_compute` and :meth:`success`.

    Args:
        observation_key (NestedKey): the observation entry (read under ``"next"``).
            Defaults to ``"observation"``.
        action_key (NestedKey): the action entry. Defaults to ``"action"``.
        reward_key (NestedKey): the reward entry (written under ``"next"``).
            Defaults to ``"reward"``.
        terminated_key (NestedKey): the termination entry (written under ``"next"``).
            Defaults to ``"terminated"``.
    """

    layout: ObservationLayout
    action_dim: int

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        terminated_key: NestedKey = "terminated",
    ):
        super().__init__()
        self.in_keys = [action_key, _next(observation_key)]
        self.out_keys = [_next(reward_key), _next(terminated_key)]

    def compute(
        self, next_observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reward and termination of transitions landing in ``next_observation``.

        Args:
            next_observation (Tensor): shape ``[*B, layout.dim]``.
            action (Tensor): shape ``[*B, action_dim]`` (broadcastable).

        Returns:
            reward (Tensor, float, shape ``[*B]``) and terminated (Tensor, bool, shape ``[*B]``).
        """
        self.layout.check(next_observation, "next observation")
        if action.ndim == 0 or action.shape[-1] != self.action_dim:
            raise ValueError(
                f"Expected action with last dimension {self.action_dim}, "
                f"got shape {tuple(action.shape)}."
            )
        return self._compute(next_observation, action)

    def _compute(
        self, next_observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def success(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Per-step success criterion (``docs/tasks.md``), bool of shape ``[*B]``."""
        raise NotImplementedError

    def episode_success(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> torch.Tensor:
        """Whether each episode succeeded, as defined in ``docs/tasks.md``.

        The default rule: the episode did not terminate (no drop) and the per-step criterion
        holds at its last step. Tasks may override it.

        Args:
            next_observations (Tensor): shape ``[*B, T, layout.dim]``.
            terminated (Tensor): bool, shape ``[*B, T]`` or ``[*B, T, 1]``.

        Returns:
            Tensor: bool, shape ``[*B]``.
        """
        if terminated.shape != next_observations.shape[:-1]:
            terminated = terminated.squeeze(-1)
        return self.success(next_observations[..., -1, :]) & ~terminated.any(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.in_keys[0])
        next_observation = tensordict.get(self.in_keys[1])
        reward, terminated = self.compute(next_observation, action)
        tensordict.set(self.out_keys[0], reward.unsqueeze(-1))
        tensordict.set(self.out_keys[1], terminated.unsqueeze(-1))
        return tensordict


# ---- task rewards: one section a task, each beside its observation layout ----
