"""PDDM's planner: MPPI with filtered (temporally smooth) samples, paper eq. 2-4."""

from __future__ import annotations

import math

import torch

from pddm_torchrl.planners.base import PlannerBase, Score, all_failed
from pddm_torchrl.validation import check_in_interval


def filter_matrix(horizon: int, beta: float) -> torch.Tensor:
    """The linear filter of paper eq. 3-4 as a lower-triangular matrix ``[H, H]``.

    ``n_t = beta * u_t + (1 - beta) * n_{t-1}`` with ``n_{-1} = 0`` unrolls to
    ``n_t = sum_{k <= t} beta * (1 - beta)^(t - k) * u_k``, i.e. ``n = L @ u`` with
    ``L[t, k] = beta * (1 - beta)^(t - k)`` for ``k <= t``.

    Examples:
        >>> filter_matrix(3, 0.5)
        tensor([[0.5000, 0.0000, 0.0000],
                [0.2500, 0.5000, 0.0000],
                [0.1250, 0.2500, 0.5000]])
    """
    steps = torch.arange(horizon)
    lag = steps.unsqueeze(1) - steps.unsqueeze(0)
    return torch.where(lag >= 0, beta * (1 - beta) ** lag.clamp(min=0).double(), 0.0).float()


class FilteredMPPIPlanner(PlannerBase):
    """Filtered MPPI, the optimizer of PDDM (paper eq. 2-4), one update per control step.

    Each call shifts the previous mean by one step (the warm start, see
    :class:`~pddm_torchrl.planners.base.PlannerBase`), samples ``N`` sequences smoothed in
    time (:meth:`candidates`), clips them to the action box, scores them
    (:meth:`~pddm_torchrl.planners.base.PlannerBase.returns`) and replaces the mean by their
    reward-weighted average (eq. 2) with weights ``exp(gamma * (R_k - max_j R_j))``. The
    executed action is the first step of the new mean.

    Two filters in time are offered. ``filter="noise"`` (the default) follows the paper: the
    noise is filtered (eq. 3-4: ``n_t = beta u_t + (1 - beta) n_{t-1}``,
    ``u_t ~ N(0, noise_std^2)``) and added to the mean, ``a_t = mu_t + n_t``, which leaves the
    mean itself unfiltered. ``filter="action"`` is the original code's: the noised actions are
    filtered, starting from the last executed action ``a_{-1}`` (the centre of the box after a
    reset), ``a_t = beta (mu_t + u_t) + (1 - beta) a_{t-1}``; it smooths the mean too and ties
    every candidate's start to the action just executed.

    ``noise_std`` is in units of the half-width of the action box (the paper's normalized
    actions in ``[-1, 1]``). The original code drew the last 10% of the samples at 0.3 times
    the noise scale; ``narrow_fraction`` and ``narrow_scale`` reproduce that
    (``conf/planner/mppi.yaml`` sets ``narrow_fraction: 0.1``), the default (``0``) follows the
    paper's equations.

    Args:
        *args: ``world_model``, ``reward`` and ``action_spec``, see
            :class:`~pddm_torchrl.planners.base.PlannerBase`.

    Keyword Args:
        gamma (float): the reward-weighting factor, ``> 0``. Defaults to ``20.0`` (baoding).
        beta (float): the filtering coefficient in ``(0, 1]`` (``1``: white noise).
            Defaults to ``0.7`` (Table 1, baoding).
        noise_std (float): the standard deviation of ``u_t``. Defaults to ``0.9``.
        narrow_fraction (float): fraction of the samples drawn with the narrow scale, in
            ``[0, 1]``. Defaults to ``0.0``.
        narrow_scale (float): the narrow samples' noise, as a multiple of ``noise_std``.
            Defaults to ``0.3``.
        filter (str): ``"noise"`` (paper eq. 3-4) or ``"action"`` (the original code's
            filter on the actions). Defaults to ``"noise"``.
        **kwargs: the options of :class:`~pddm_torchrl.planners.base.PlannerBase`
            (``horizon``, ``num_samples``, ``model_dtype``, ``compile``, ``generator``...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> def point_mass(position, push):
        ...     return position + 0.1 * push
        >>> def closeness_to_origin(position):
        ...     return -position.norm(dim=-1, keepdim=True)
        >>> dynamics = TensorDictModule(
        ...     point_mass, in_keys=["observation", "action"], out_keys=[("next", "observation")]
        ... )
        >>> score = TensorDictModule(closeness_to_origin, dynamics.out_keys, [("next", "reward")])
        >>> for filter in ("noise", "action"):  # the paper's filter, the original code's
        ...     planner = FilteredMPPIPlanner(
        ...         dynamics, score, Bounded(-1.0, 1.0, shape=(2,)), horizon=5, num_samples=256,
        ...         gamma=10.0, filter=filter, generator=torch.Generator().manual_seed(0),
        ...     )
        ...     data = planner(TensorDict(observation=torch.ones(3, 2), batch_size=[3]))
        ...     print(tuple(data["next", "_plan"].shape), bool((data["action"] < 0).all()))
        (3, 5, 2) True
        (3, 5, 2) True
    """

    def __init__(
        self,
        *args,
        gamma: float = 20.0,
        beta: float = 0.7,
        noise_std: float = 0.9,
        narrow_fraction: float = 0.0,
        narrow_scale: float = 0.3,
        filter: str = "noise",
        **kwargs,
    ):
        super().__init__(*args, **kwargs)
        self.gamma = check_in_interval("gamma", gamma, 0.0, math.inf, open_low=True)
        self.beta = check_in_interval("beta", beta, 0.0, 1.0, open_low=True)
        self.noise_std = check_in_interval("noise_std", noise_std, 0.0, math.inf, open_low=True)
        if filter not in ("noise", "action"):
            raise ValueError(f"filter must be 'noise' or 'action', got {filter!r}.")
        narrow_fraction = check_in_interval("narrow_fraction", narrow_fraction, 0.0, 1.0)
        narrow_scale = check_in_interval("narrow_scale", narrow_scale, 0.0, math.inf)
        sample_std = torch.full((self.num_samples, 1, 1), self.noise_std)
        num_narrow = int(narrow_fraction * self.num_samples)
        sample_std[self.num_samples - num_narrow :] *= narrow_scale
        self.register_buffer("sample_std", sample_std)
        self.register_buffer("time_filter", filter_matrix(self.horizon, self.beta))
        self.filter = filter

    def filtered_noise(self, noise: torch.Tensor) -> torch.Tensor:
        """Paper eq. 3-4: the filtered noise ``n`` ``[*B, N, H, A]`` from the call's
        standard-normal draws ``[*B, N, H, A]``, scaled here to ``u`` (by ``noise_std``,
        ``narrow_scale`` for the narrow samples and the half-width of the action box)."""
        scaled = noise * self.sample_std * self.action_half_range
        return torch.einsum("tk,...nka->...nta", self.time_filter, scaled)

    def filtered_mean(self, plan: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        """The original code's action filter applied to the mean ``mu``, shape ``[*B, H, A]``.

        ``m_0 = beta mu_0 + (1 - beta) a_{-1}`` and ``m_t = beta mu_t + (1 - beta) m_{t-1}``
        unroll to ``m = L @ mu + (1 - beta)^(t + 1) a_{-1}``, ``L`` being the
        :func:`filter_matrix` (its row ``t`` sums to ``1 - (1 - beta)^(t + 1)``). The filter
        being linear, the original code's candidates
        ``a_t = beta (mu_t + u_t) + (1 - beta) a_{t-1}`` are ``m`` plus :meth:`filtered_noise`.

        Args:
            plan (Tensor): the mean ``mu``, shape ``[*B, H, A]``.
            last_action (Tensor): the last executed action ``a_{-1}``, shape ``[*B, A]``.
        """
        carried = 1 - self.time_filter.sum(-1, keepdim=True)  # (1 - beta)^(t + 1), [H, 1]
        smoothed = torch.einsum("tk,...ka->...ta", self.time_filter, plan)
        return smoothed + carried * last_action.unsqueeze(-2)

    def candidates(
        self, plan: torch.Tensor, last_action: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """The ``N`` candidate sequences ``[*B, N, H, A]``, clipped to the action box.

        ``filter="noise"``: ``mu + n`` (eq. 3-4); ``filter="action"``: the original code's
        filter, clipped after the recursion as there (:meth:`filtered_mean`).

        Args:
            plan (Tensor): the mean ``mu``, shape ``[*B, H, A]``.
            last_action (Tensor): the last executed action, shape ``[*B, A]``.
            noise (Tensor): the draws of :meth:`sample_noise`, shape ``[*B, N, H, A]``.
        """
        centre = plan if self.filter == "noise" else self.filtered_mean(plan, last_action)
        return self.clip_to_box(centre.unsqueeze(-3) + self.filtered_noise(noise))

    def weights(self, returns: torch.Tensor) -> torch.Tensor:
        """Paper eq. 2: the normalized weights ``exp(gamma (R_k - max R)) / sum``, ``[*B, N]``.

        A row without any finite return (every candidate failed) gets uniform weights.
        """
        weights = torch.softmax(self.gamma * returns, dim=-1)
        return torch.where(all_failed(returns).unsqueeze(-1), 1.0 / returns.shape[-1], weights)

    def _optimize(
        self, score: Score, plan: torch.Tensor, last_action: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        candidates = self.candidates(plan, last_action, noise)
        returns = score(candidates)
        plan = torch.einsum("...n,...nha->...ha", self.weights(returns), candidates)
        return plan, all_failed(returns)
