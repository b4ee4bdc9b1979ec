"""Cross-entropy method planner (paper eq. 1)."""

from __future__ import annotations

import math

import torch

from pddm_torchrl.planners.base import PlannerBase, Score, all_failed
from pddm_torchrl.validation import check_in_interval, check_positive_int


class CEMPlanner(PlannerBase):
    """The cross-entropy method of the paper (eq. 1), warm-started from the previous mean.

    Each call starts from the previous mean shifted by one step (see
    :class:`~pddm_torchrl.planners.base.PlannerBase`) and the initial variance
    ``noise_std^2``, then runs ``iterations`` rounds: sample ``N`` Gaussian sequences, clip
    them to the action box, score them, keep the ``num_elites`` best and refit
    ``mu <- alpha mean(elites) + (1 - alpha) mu`` and
    ``Sigma <- alpha var(elites) + (1 - alpha) Sigma`` per step and action dimension. The
    executed action is the first step of the final mean. The paper's code used
    ``alpha = 1`` (no smoothing), 3 iterations and 20 elites, and stopped early once the
    variance fell below 0.001; here every call runs all iterations (no host synchronization).
    An environment counts in ``failed_steps`` when every candidate of one of its iterations
    failed.

    ``noise_std`` is in units of the half-width of the action box.

    Args:
        *args: ``world_model``, ``reward`` and ``action_spec``, see
            :class:`~pddm_torchrl.planners.base.PlannerBase`.

    Keyword Args:
        num_elites (int): ``J``, at most ``num_samples``. Defaults to ``20``.
        iterations (int): ``M``. Defaults to ``3``.
        alpha (float): the smoothing factor of eq. 1, in ``(0, 1]``. Defaults to ``1.0``.
        noise_std (float): the initial standard deviation. Defaults to ``0.5``.
        **kwargs: the options of :class:`~pddm_torchrl.planners.base.PlannerBase`
            (``horizon``, ``num_samples`` per iteration, ``model_dtype``...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from pddm_torchrl.models import EnsembleDynamics
        >>> from pddm_torchrl.rewards import ValveReward
        >>> planner = CEMPlanner(
        ...     EnsembleDynamics(observation_dim=21, action_dim=9, hidden_sizes=(32, 32)),
        ...     ValveReward(),
        ...     Bounded(-1.0, 1.0, shape=(9,)),
        ...     num_samples=64,
        ...     num_elites=8,
        ...     iterations=2,
        ... )
        >>> action = planner(TensorDict(observation=torch.zeros(4, 21), batch_size=[4]))["action"]
        >>> action.shape, bool((action.abs() <= 1).all())
        (torch.Size([4, 9]), True)
    """

    def __init__(
        self,
        *args,
        num_elites: int = 20,
        iterations: int = 3,
        alpha: float = 1.0,
        noise_std: float = 0.5,
        **kwargs,
    ):
        super().__init__(*args, **kwargs)
        self.num_elites = check_positive_int("num_elites", num_elites)
        if num_elites > self.num_samples:
            raise ValueError(
                f"num_elites must be at most num_samples ({self.num_samples}), got {num_elites}."
            )
        self.iterations = check_positive_int("iterations", iterations)
        self.alpha = check_in_interval("alpha", alpha, 0.0, 1.0, open_low=True)
        self.noise_std = check_in_interval("noise_std", noise_std, 0.0, math.inf, open_low=True)

    @property
    def noise_shape(self) -> tuple[int, ...]:
        """``(M, N, H, A)``: the draws of every iteration."""
        return (self.iterations, self.num_samples, self.horizon, self.action_dim)

    def elites(self, candidates: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
        """The ``J`` candidates ``[*B, N, H, A]`` of highest ``returns`` ``[*B, N]``, shape
        ``[*B, J, H, A]``."""
        best = returns.topk(self.num_elites, dim=-1).indices
        return torch.take_along_dim(candidates, best[..., None, None], dim=-3)

    def refit(
        self, mean: torch.Tensor, var: torch.Tensor, elites: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Paper eq. 1: the alpha-smoothed mean and variance ``[*B, H, A]`` of the elites."""
        elite_var, elite_mean = torch.var_mean(elites, dim=-3, correction=0)
        return (
            self.alpha * elite_mean + (1 - self.alpha) * mean,
            self.alpha * elite_var + (1 - self.alpha) * var,
        )

    def _optimize(
        self, score: Score, plan: torch.Tensor, last_action: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mean = plan
        var = (self.noise_std * self.action_half_range).square().expand_as(plan)
        failed = torch.zeros(plan.shape[:-2], dtype=torch.bool, device=plan.device)
        for draws in noise.unbind(-4):  # [*B, N, H, A] per iteration
            candidates = self.clip_to_box(mean.unsqueeze(-3) + var.sqrt().unsqueeze(-3) * draws)
            returns = score(candidates)
            failed = failed | all_failed(returns)
            mean, var = self.refit(mean, var, self.elites(candidates, returns))
        return mean, failed
