"""Random-shooting planner: the best of N uniformly random sequences."""

from __future__ import annotations

import torch

from pddm_torchrl.planners.base import PlannerBase, Score, all_failed


class RandomShootingPlanner(PlannerBase):
    """Random shooting: ``i* = argmax_i sum_t r(s_t, a_t^i)`` (paper, "Random Shooting").

    Each call scores the previous best sequence shifted by one step (the warm start, see
    :class:`~pddm_torchrl.planners.base.PlannerBase`; the centre of the action box after a
    reset) together with ``N - 1`` sequences drawn uniformly in the action box, and executes
    the first action of the best one.

    Its arguments are those of :class:`~pddm_torchrl.planners.base.PlannerBase`;
    ``num_samples`` counts the warm start.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> after = ("next", "observation")
        >>> model = TensorDictModule(lambda a: a, ["action"], [after])  # lands where it aims
        >>> reward = TensorDictModule(lambda s: -(s - 0.5).abs(), [after], [("next", "reward")])
        >>> planner = RandomShootingPlanner(
        ...     model, reward, Bounded(-1.0, 1.0, shape=(1,)), horizon=1, num_samples=256,
        ...     generator=torch.Generator().manual_seed(0),
        ... )
        >>> action = planner(TensorDict(observation=torch.zeros(1), batch_size=[]))["action"]
        >>> bool((action - 0.5).abs() < 0.02)  # the best of 256 uniform draws
        True
    """

    uniform_noise = True

    @property
    def noise_shape(self) -> tuple[int, ...]:
        """``(N - 1, H, A)``: the uniform draws besides the warm start."""
        return (self.num_samples - 1, self.horizon, self.action_dim)

    def _optimize(
        self, score: Score, plan: torch.Tensor, last_action: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        uniform = self.action_low + (self.action_high - self.action_low) * noise
        candidates = torch.cat([plan.unsqueeze(-3), uniform], dim=-3)  # [*B, N, H, A]
        returns = score(candidates)
        best = returns.argmax(dim=-1)
        plan = torch.take_along_dim(candidates, best[..., None, None, None], dim=-3).squeeze(-3)
        return plan, all_failed(returns)
