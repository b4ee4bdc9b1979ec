"""Diagnostics of a planner's world model: open-loop prediction error per observation block
and the effective sample size of MPPI's weights (``recipes/diagnose.py``).

The plan a planner executes (``[H, A]``) is rolled open loop from the env's true state through
the learned ensemble (every member) and through
:class:`~pddm_torchrl.models.SimulatorDynamics` (the ground truth); :func:`block_errors`
reduces the two predictions to one error and one ensemble disagreement per observation block
(the fields of the task's :class:`~pddm_torchrl.observation.ObservationLayout`) and horizon
step, and :func:`first_drop_step` says at which horizon step each prediction first drops
the object (the task reward's termination). :func:`recorded_weights` exposes the weights MPPI
computed for its candidates.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import torch
from tensordict import TensorDictBase

from pddm_torchrl.models.simulator import SimulatorDynamics
from pddm_torchrl.observation import ObservationLayout
from pddm_torchrl.planners.mppi import FilteredMPPIPlanner

State = TypeVar("State", torch.Tensor, TensorDictBase)


def open_loop(
    predict: Callable[[State, torch.Tensor], State], start: State, plan: torch.Tensor
) -> State:
    """The states a world model predicts along ``plan``, applied open loop from ``start``.

    Args:
        predict (callable): one model step, ``predict(state, action) -> next state`` (e.g. a
            planner's :meth:`~pddm_torchrl.planners.base.PlannerBase.predict`, or
            :func:`simulator_step` with its model bound).
        start (Tensor or TensorDictBase): the state the plan starts from, ``[*S]`` (for a
            tensor, ``*S`` ends with the observation size ``D``).
        plan (Tensor): the actions, ``[*B, H, A]``.

    Returns:
        Tensor or TensorDictBase: the states after steps ``1..H``, stacked first: ``[H, *S']``
        (``S'`` the shape the model returns, e.g. ``[E, D]`` for an ensemble of ``E``).

    Examples:
        >>> import torch
        >>> states = open_loop(lambda s, a: s + a, torch.zeros(2), torch.ones(3, 2))
        >>> states
        tensor([[1., 1.],
                [2., 2.],
                [3., 3.]])
    """
    states, state = [], start
    for action in plan.unbind(-2):
        state = predict(state, action)
        states.append(state)
    return torch.stack(states)


def simulator_step(
    simulator: SimulatorDynamics, state: TensorDictBase, action: torch.Tensor
) -> TensorDictBase:
    """One control step of ``simulator`` on a state held in a TensorDict (for :func:`open_loop`).

    Args:
        simulator (SimulatorDynamics): the ground-truth model.
        state (TensorDictBase): ``[*B]``, holding the observation ``[*B, D]`` and the physics
            state ``[*B, S]`` under the simulator's keys; it is not modified.
        action (Tensor): ``[*B, A]``.

    Returns:
        TensorDictBase: ``[*B]``, the next observation and physics state under the same keys.

    Examples:
        >>> import torch
        >>> from pddm_torchrl.envs import make_env
        >>> from pddm_torchrl.models import SimulatorDynamics, with_physics_state
        >>> data = with_physics_state(make_env("valve", seed=0)).reset()
        >>> start = data.select("observation", "_physics_state")
        >>> simulator_step(SimulatorDynamics("valve"), start, torch.zeros(9))["observation"].shape
        torch.Size([21])
    """
    return simulator(state.clone(False).set(simulator.action_key, action)).get("next")


def block_errors(
    layout: ObservationLayout, predicted: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Prediction error and ensemble disagreement of each observation block (layout field).

    The error of a block is the RMSE, over the block's values, of the members' mean
    prediction; the disagreement is the standard deviation across the members (population,
    so ``0`` for one member), averaged over the block's values. Both in observation units.

    Args:
        layout (ObservationLayout): the task's observation layout, ``F`` fields of total size
            ``D``.
        predicted (Tensor): the members' predictions, ``[*S, E, D]``.
        target (Tensor): the true observations, ``[*S, D]``.

    Returns:
        error (Tensor, ``[*S, F]``) and disagreement (Tensor, ``[*S, F]``), the fields in the
        layout's order.

    Examples:
        >>> import torch
        >>> from pddm_torchrl.observation import ObservationLayout
        >>> layout = ObservationLayout([("qpos", 2), ("goal", 1)])
        >>> predicted = torch.tensor([[[1.0, 3.0, 0.0], [1.0, 3.0, 2.0]]])  # [1, E=2, D=3]
        >>> block_errors(layout, predicted, torch.zeros(1, 3))
        (tensor([[2.2361, 1.0000]]), tensor([[0., 1.]]))
    """
    layout.check(target, "target")
    sizes = torch.tensor([size for _, size in layout.fields], device=target.device)
    fields = torch.repeat_interleave(torch.arange(len(sizes), device=target.device), sizes)

    def block_mean(values: torch.Tensor) -> torch.Tensor:  # [*S, D] -> [*S, F]
        total = values.new_zeros(*values.shape[:-1], len(sizes))
        return total.index_add_(-1, fields, values) / sizes

    squared_error = (predicted.mean(-2) - target).square()
    spread = predicted.std(-2, correction=0)
    return block_mean(squared_error).sqrt(), block_mean(spread)


def first_drop_step(terminated: torch.Tensor) -> torch.Tensor:
    """The first horizon step ``1..H`` at which a rolled-out plan terminates (drops the
    object), ``0`` where it never does.

    Args:
        terminated (Tensor): bool, ``[H, *S]``: the task reward's termination of each
            predicted state (e.g. ``[H, E]`` for the ``E`` members of an ensemble).

    Returns:
        Tensor: int64, ``[*S]``.

    Examples:
        >>> import torch
        >>> terminated = torch.tensor([[False, False], [True, False], [True, False]])  # [H=3, 2]
        >>> first_drop_step(terminated)
        tensor([2, 0])
    """
    first = terminated.int().argmax(0) + 1  # argmax returns the first of equal maxima
    return torch.where(terminated.any(0), first, 0)


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """Kish's effective sample size ``1 / sum_k w_k^2`` of normalized weights ``[*B, N]``:
    ``N`` for uniform weights, ``1`` when one candidate takes all the weight; shape ``[*B]``.

    Examples:
        >>> import torch
        >>> effective_sample_size(torch.tensor([[0.25, 0.25, 0.25, 0.25], [1.0, 0.0, 0.0, 0.0]]))
        tensor([4., 1.])
    """
    return weights.square().sum(-1).reciprocal()


@contextmanager
def recorded_weights(planner: FilteredMPPIPlanner) -> Iterator[list[torch.Tensor]]:
    """A block in which every call of ``planner.weights`` also appends the weights it returns
    to the yielded list.

    MPPI calls :meth:`~pddm_torchrl.planners.FilteredMPPIPlanner.weights` once a control step,
    on the :meth:`~pddm_torchrl.planners.base.PlannerBase.returns` of that step's candidates,
    so after each planner call the list's last entry (``[*B, N]``) is exactly the weights of
    the executed plan: nothing is recomputed and the planner's output is unchanged. The
    method is shadowed by an instance attribute for the block and restored after it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> model = TensorDictModule(
        ...     lambda s, a: s + a, ["observation", "action"], [("next", "observation")]
        ... )
        >>> reward = TensorDictModule(
        ...     lambda s: -s.norm(dim=-1, keepdim=True), [("next", "observation")],
        ...     [("next", "reward")],
        ... )
        >>> planner = FilteredMPPIPlanner(
        ...     model, reward, Bounded(-1.0, 1.0, shape=(2,)), horizon=3, num_samples=16
        ... )
        >>> with recorded_weights(planner) as weights:
        ...     _ = planner(TensorDict(observation=torch.ones(2), batch_size=[]))
        >>> weights[-1].shape, "weights" in vars(planner)
        (torch.Size([16]), False)
    """
    record: list[torch.Tensor] = []
    weights = planner.weights

    def recording(returns: torch.Tensor) -> torch.Tensor:
        result = weights(returns)
        record.append(result)
        return result

    planner.weights = recording
    try:
        yield record
    finally:
        del planner.weights
