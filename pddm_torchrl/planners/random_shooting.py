"""Random-shooting planner: the best of N uniformly random sequences."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.data import TensorSpec

from pddm_torchrl.planners.base import PlannerBase, all_failed


class RandomShootingPlanner(PlannerBase):
    """Random shooting: ``i* = argmax_i sum_t r(s_t, a_t^i)`` (paper, "Random Shooting").

    Each call scores the previous best sequence shifted by one step (the warm start, see
    :class:`~pddm_torchrl.planners.base.PlannerBase`; the centre of the action box after a
    reset) together with ``N - 1`` sequences drawn uniformly in the action box, and executes
    the first action of the best one.

    Args:
        world_model (TensorDictModuleBase): the dynamics, see
            :class:`~pddm_torchrl.planners.base.PlannerBase`.
        reward (TensorDictModuleBase): the reward module.
        action_spec (Bounded): the action box.

    Keyword Args:
        horizon (int): ``H``. Defaults to ``7``.
        num_samples (int): ``N``, the warm start included. Defaults to ``700``.
        **kwargs: the other options of :class:`~pddm_torchrl.planners.base.PlannerBase`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> model = TensorDictModule(
        ...     lambda s, a: s + 0.1 * a, ["observation", "action"], [("next", "observation")]
        ... )
        >>> reward = TensorDictModule(
        ...     lambda s: -s.norm(dim=-1, keepdim=True), [("next", "observation")],
        ...     [("next", "reward")],
        ... )
        >>> planner = RandomShootingPlanner(
        ...     model, reward, Bounded(-1.0, 1.0, shape=(2,)), horizon=5, num_samples=256,
        ...     generator=torch.Generator().manual_seed(0),
        ... )
        >>> data = planner(TensorDict(observation=torch.ones(3, 2), batch_size=[3]))
        >>> bool((data["action"] < 0).all())  # towards the origin
        True
    """

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        reward: TensorDictModuleBase,
        action_spec: TensorSpec,
        *,
        horizon: int = 7,
        num_samples: int = 700,
        **kwargs,
    ):
        super().__init__(
            world_model, reward, action_spec, horizon=horizon, num_samples=num_samples, **kwargs
        )

    def sample_noise(self, batch_shape: torch.Size) -> torch.Tensor:
        """Uniform draws in ``[0, 1)`` of one call, shape ``[*B, N - 1, H, A]``."""
        return self.random_draws(
            batch_shape, self.num_samples - 1, self.horizon, self.action_dim, uniform=True
        )

    def _optimize(
        self,
        observation: torch.Tensor,
        plan: torch.Tensor,
        last_action: torch.Tensor,
        noise: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        uniform = self.action_low + (self.action_high - self.action_low) * noise
        candidates = torch.cat([plan.unsqueeze(-3), uniform], dim=-3)  # [*B, N, H, A]
        returns = self.returns(observation, candidates)
        best = returns.argmax(dim=-1)
        plan = torch.take_along_dim(candidates, best[..., None, None, None], dim=-3).squeeze(-3)
        return plan, all_failed(returns)
