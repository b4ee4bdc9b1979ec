"""Shared base of the sampling-based MPC planners (paper, "Online Planning for Closed-Loop
Control").

A planner is a :class:`~tensordict.nn.TensorDictModuleBase` that, at every control step,
scores candidate action sequences with a world model and a reward module, and writes the first
action of the optimized sequence. The optimized sequence is also written to the tensordict
(under ``("next", plan_key)``) so that the next step warm-starts from it: the state lives in
the data, which makes the planners work for any batch of environments, ``ParallelEnv`` and
every collector backend.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs import Compose, TensorDictPrimer, Transform

from pddm_torchrl.validation import check_in_interval, check_positive_int

#: The returns ``[*B, N]`` of candidate sequences ``[*B, N, H, A]`` (:meth:`PlannerBase.returns`
#: with the observation and the world model bound).
Score = Callable[[torch.Tensor], torch.Tensor]


def _next(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


def all_failed(returns: torch.Tensor) -> torch.Tensor:
    """Where every candidate failed (no finite return), bool ``[*B]``, from the returns
    ``[*B, N]`` of :meth:`PlannerBase.returns`.

    Examples:
        >>> all_failed(torch.tensor([[-1.0, -math.inf], [-math.inf, -math.inf]]))
        tensor([False,  True])
    """
    return ~torch.isfinite(returns).any(dim=-1)


def _box_bounds(
    action_spec: TensorSpec, action_key: NestedKey
) -> tuple[torch.Tensor, torch.Tensor]:
    """The per-dimension bounds ``(low, high)``, each of shape ``[A]``, of a bounded action spec.

    Batched specs (shape ``[*B, A]``, as ``ParallelEnv`` has) are accepted when every
    environment has the same bounds.
    """
    if isinstance(action_spec, Composite):
        action_spec = action_spec[action_key]
    if not isinstance(action_spec, Bounded):
        raise TypeError(
            f"action_spec must be a Bounded spec (or a Composite holding one under {action_key!r}),"
            f" got {type(action_spec).__name__}: the planners sample inside the action box."
        )
    action_dim = action_spec.shape[-1]
    low = action_spec.space.low.expand(action_spec.shape).reshape(-1, action_dim)
    high = action_spec.space.high.expand(action_spec.shape).reshape(-1, action_dim)
    if not (bool((low == low[0]).all()) and bool((high == high[0]).all())):
        raise ValueError("action_spec must have the same bounds for every environment.")
    if not bool(torch.isfinite(low[0]).all() and torch.isfinite(high[0]).all()):
        raise ValueError("action_spec must have finite bounds.")
    return low[0].clone(), high[0].clone()


class PlannerBase(TensorDictModuleBase):
    """Base of the planners: sequence scoring, warm start, keys and the tensordict interface.

    At each call the planner reads the observation ``[*B, D]``, the previous plan
    ``[*B, H, A]`` (private key ``plan_key``, created by :meth:`make_tensordict_primer`) and
    ``is_init`` ``[*B, 1]``. The previous plan is shifted by one step (its last row repeated)
    and reset to the centre of the action box wherever ``is_init`` is true or the plan holds a
    NaN or inf; the subclass optimizes it; the planner writes the plan's first action under
    ``action_key`` and the plan under ``("next", plan_key)``. Without ``is_init`` no
    environment is reset (add :class:`~torchrl.envs.InitTracker` to the env); without a
    previous plan every environment starts from the centre of the box, and the first such call
    of a planner warns (the env lacks :meth:`make_tensordict_primer`, so the planner never
    warm-starts).

    A subclass is a pure optimizer: :meth:`_optimize` gets a score function (the candidates'
    :meth:`returns`, the observation and the world model bound), the warm-started plan, the
    action executed at the previous step and the call's noise (:meth:`sample_noise`, of the
    subclass's ``noise_shape``); it never sees the world model.

    Sequences are scored by :meth:`returns`: the sum over the horizon of the predicted rewards
    (no discount), averaged over the ensemble members when the world model has a member
    dimension. Once a member predicts a terminal transition (e.g. a drop) for a sequence, that
    step and every later step of the sequence score ``terminal_reward`` instead of the
    predicted reward, as in the paper's code (a fixed cost of 500 a step). Sequences whose
    return is not finite (the model produced NaN or inf) get the worst score, so the output is
    always finite and inside the action spec. The environment steps in which every candidate
    failed are counted in ``failed_steps``. Each call plans with :meth:`inference_model`: a
    world model that has a ``frozen()`` method (as
    :class:`~pddm_torchrl.models.EnsembleDynamics` has) is planned with the snapshot it
    returns, built once a call from the current weights.

    Randomness: each call draws its noise from ``generator`` (or the global RNG), outside the
    (possibly compiled) planning step, and every environment of the batch draws its own
    (:meth:`sample_noise` returns ``[*B, ...]``), as the separate rollouts of the original code
    did. Two environments with the same observation thus get different candidates and
    actions, and a batch of ``B`` environments plans like ``B`` separate calls in distribution,
    not bit for bit. The same generator seed and batch shape give the same actions, so seeded
    runs are reproducible. Copies of a planner (collector workers) carry a copy of the
    generator's state and so draw the same noise as each other; with the global RNG
    (``generator=None``) each process draws from its own RNG.

    Args:
        world_model (TensorDictModuleBase): reads ``observation_key`` ``[*B, D]`` and
            ``action_key`` ``[*B, A]``, writes ``("next", observation_key)``: ``[*B, D]``, or
            ``[E, *B, D]`` for an ensemble of ``E`` members. An ensemble follows the rank rule:
            given an observation ``[E, *B, D]`` (one more dim than the action), member ``e``
            advances from its own state.
        reward (TensorDictModuleBase): reads ``action_key`` and ``("next", observation_key)``,
            writes ``("next", reward_key)`` ``[*B, 1]`` and, optionally,
            ``("next", terminated_key)`` ``[*B, 1]``.
        action_spec (Bounded): the action box, shape ``[A]`` or ``[*B, A]``, or a
            :class:`~torchrl.data.Composite` holding it under ``action_key``.

    Keyword Args:
        horizon (int): the planning horizon ``H``. Defaults to ``7`` (Table 1).
        num_samples (int): the number ``N`` of candidate sequences a call scores (an
            iteration, for CEM). Defaults to ``700`` (Table 1, hand tasks).
        terminal_reward (float): reward of each step from a predicted termination on.
            Defaults to ``-500.0``.
        model_dtype (torch.dtype, optional): ``torch.bfloat16`` runs the world model itself
            (not its ``frozen()`` snapshot) under :func:`torch.autocast` (weights kept in
            float32, states accumulated in the observation's dtype). Defaults to ``None`` (the
            model's own dtype).
        compile (bool or dict): compile the planning step with :func:`torch.compile` (a dict
            is passed to it as keyword arguments). Defaults to ``False``.
        generator (torch.Generator, optional): the random generator of the noise, on the
            device of the action spec. Defaults to the global RNG.
        observation_key (NestedKey): defaults to ``"observation"``.
        action_key (NestedKey): defaults to ``"action"``.
        reward_key (NestedKey): read under ``"next"``. Defaults to ``"reward"``.
        terminated_key (NestedKey): read under ``"next"``. Defaults to ``"terminated"``.
        is_init_key (NestedKey): defaults to ``"is_init"``.
        plan_key (NestedKey): the private warm-start entry, its last part starting with
            ``"_"`` (collectors drop such entries from their output). Defaults to ``"_plan"``.
        model_state_key (NestedKey, optional): an entry ``[*B, S]`` of the input that the world
            model needs besides the observation (the physics state of
            :class:`~pddm_torchrl.models.SimulatorDynamics`): it is expanded along the
            candidates like the observation, given to the world model at every horizon step
            (under the same key) and replaced by the model's ``("next", model_state_key)``.
            The world model's ``make_env_transform()`` (the env transform writing the entry) is
            then part of :meth:`make_tensordict_primer`. Defaults to ``None`` (the world model
            reads the observation only).

    Attributes:
        failed_steps (Tensor): a long buffer of shape ``[]`` on the planner's device: the number
            of environment steps, summed over the calls since construction or the last
            ``failed_steps.zero_()``, in which every candidate failed (the world model
            predicted NaN or inf for all of them), accumulated without host synchronization.
            It is not in the ``state_dict``, and each process's copy of the planner counts its
            own calls.
        uniform_noise (bool): the noise is uniform in ``[0, 1)`` (else standard normal).
    """

    uniform_noise = False

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        reward: TensorDictModuleBase,
        action_spec: TensorSpec,
        *,
        horizon: int = 7,
        num_samples: int = 700,
        terminal_reward: float = -500.0,
        model_dtype: torch.dtype | None = None,
        compile: bool | dict = False,
        generator: torch.Generator | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        terminated_key: NestedKey = "terminated",
        is_init_key: NestedKey = "is_init",
        plan_key: NestedKey = "_plan",
        model_state_key: NestedKey | None = None,
    ):
        super().__init__()
        self.horizon = check_positive_int("horizon", horizon)
        self.num_samples = check_positive_int("num_samples", num_samples)
        self.terminal_reward = check_in_interval(
            "terminal_reward", terminal_reward, -math.inf, math.inf, expected="finite"
        )
        if model_dtype not in (None, torch.bfloat16, torch.float16):
            raise ValueError(
                f"model_dtype must be None, torch.bfloat16 or torch.float16, got {model_dtype!r}."
            )
        self.model_dtype = model_dtype
        self.compile_options = {} if compile is True else compile
        self.generator = generator
        self.world_model = world_model
        self.reward = reward
        plan_leaf = unravel_key(plan_key)
        plan_leaf = plan_leaf[-1] if isinstance(plan_leaf, tuple) else plan_leaf
        if not plan_leaf.startswith("_"):
            raise ValueError(
                f"plan_key must be private (last part starting with '_'), got {plan_key!r}."
            )
        self.observation_key = unravel_key(observation_key)
        self.action_key = unravel_key(action_key)
        self.next_observation_key = _next(observation_key)
        self.next_reward_key = _next(reward_key)
        self.next_terminated_key = _next(terminated_key)
        self.is_init_key = unravel_key(is_init_key)
        self.plan_key = unravel_key(plan_key)
        self.in_keys = [self.observation_key, self.is_init_key, self.plan_key]
        self.model_state_key = None if model_state_key is None else unravel_key(model_state_key)
        #: The entries of the state a model step advances: the observation, the model state.
        self.state_keys = [self.observation_key]
        if self.model_state_key is not None:
            self.in_keys.append(self.model_state_key)
            self.state_keys.append(self.model_state_key)
        self.out_keys = [self.action_key, _next(plan_key)]
        low, high = _box_bounds(action_spec, self.action_key)
        self.action_dim = low.numel()
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.register_buffer("failed_steps", torch.zeros((), dtype=torch.long), persistent=False)
        self._compiled_step = None
        self._warned_no_primer = False

    # ---- the action box ----

    @property
    def action_center(self) -> torch.Tensor:
        """Centre of the action box, shape ``[A]``: the plan of a freshly reset env."""
        return (self.action_low + self.action_high) / 2

    @property
    def action_half_range(self) -> torch.Tensor:
        """Half-width of the action box, shape ``[A]``: the unit of the noise scales."""
        return (self.action_high - self.action_low) / 2

    def clip_to_box(self, actions: torch.Tensor) -> torch.Tensor:
        """``actions`` (shape ``[..., A]``) clipped into the action box."""
        return torch.maximum(torch.minimum(actions, self.action_high), self.action_low)

    # ---- scoring ----

    def inference_model(self) -> TensorDictModuleBase:
        """The world model a call plans with: the world model's ``frozen()`` snapshot when it
        has that method and runs in its own dtype (no ``model_dtype``), else the world model.
        """
        frozen = getattr(self.world_model, "frozen", None)
        if frozen is None or self.model_dtype is not None:
            return self.world_model
        return frozen()

    def _as_state(self, observation: torch.Tensor | TensorDictBase) -> TensorDictBase:
        """The state a model step advances, a TensorDict of batch size ``[]``: ``observation``
        itself when it is a TensorDict (holding the observation and the model state), else
        the observation tensor under ``observation_key``."""
        if isinstance(observation, TensorDictBase):
            return observation
        return TensorDict(batch_size=[]).set(self.observation_key, observation)

    def _model_step(
        self, world_model: TensorDictModuleBase, state: TensorDictBase, action: torch.Tensor
    ) -> TensorDictBase:
        """One step of ``world_model`` from ``state`` (see :meth:`_as_state`): the next state,
        its observation in the dtype of the state's."""
        data = state.copy().set(self.action_key, action)
        if self.model_dtype is None:
            data = world_model(data)
        else:
            with torch.autocast(action.device.type, dtype=self.model_dtype):
                data = world_model(data)
        next_state = data.get("next").select(*self.state_keys)
        next_observation = next_state.get(self.observation_key)
        dtype = state.get(self.observation_key).dtype
        return next_state.set(self.observation_key, next_observation.to(dtype))

    def predict(
        self, observation: torch.Tensor | TensorDictBase, action: torch.Tensor
    ) -> torch.Tensor | TensorDictBase:
        """One step of the world model itself through its TensorDict interface.

        Args:
            observation (Tensor or TensorDictBase): shape ``[*B, D]`` or ``[E, *B, D]``; with
                ``model_state_key``, a TensorDict holding the observation and the model state.
            action (Tensor): shape ``[*B, A]``.

        Returns:
            Tensor: the next observation, ``[*B, D]`` or ``[E, *B, D]``, in the dtype of
            ``observation``; with ``model_state_key``, a TensorDict holding the next
            observation and the next model state.
        """
        next_state = self._model_step(self.world_model, self._as_state(observation), action)
        if isinstance(observation, TensorDictBase):
            return next_state
        return next_state.get(self.observation_key)

    def step_reward(
        self, action: torch.Tensor, next_observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Reward and termination of a batch of predicted transitions.

        Args:
            action (Tensor): shape ``[*B, A]``.
            next_observation (Tensor): shape ``[*S, D]``, ``*S`` being ``*B`` or ``[E, *B]``.

        Returns:
            reward (Tensor, shape ``[*S]``) and terminated (bool Tensor, shape ``[*S]``, or
            ``None`` when the reward module writes no termination).
        """
        batch_shape = next_observation.shape[:-1]
        data = TensorDict(batch_size=[])
        data.set(self.action_key, action.expand(*batch_shape, action.shape[-1]))
        data.set(self.next_observation_key, next_observation)
        data = self.reward(data)
        reward = data.get(self.next_reward_key)
        expected = (*batch_shape, 1)
        if reward.shape != expected:
            raise ValueError(
                f"The reward module must write {self.next_reward_key!r} of shape {expected} "
                f"(the next observation's batch shape plus a trailing 1), "
                f"got {tuple(reward.shape)}."
            )
        terminated = data.get(self.next_terminated_key, None)
        if terminated is not None:
            terminated = terminated.reshape(batch_shape).to(torch.bool)
        return reward.squeeze(-1), terminated

    def returns(
        self,
        observation: torch.Tensor | TensorDictBase,
        actions: torch.Tensor,
        world_model: TensorDictModuleBase | None = None,
    ) -> torch.Tensor:
        """Predicted return ``R_k`` of each candidate sequence (paper, "Combining with Ensembles").

        ``R_k`` is the undiscounted sum over the horizon of the predicted rewards, averaged
        over the ensemble members; from a predicted termination on, each step scores
        ``terminal_reward``. Non-finite returns are replaced by ``-inf`` (the worst score).

        Args:
            observation (Tensor or TensorDictBase): the current observations, shape
                ``[*B, D]``; with ``model_state_key``, a TensorDict holding them and the model
                state ``[*B, S]``.
            actions (Tensor): the candidates, shape ``[*B, N, H, A]``.
            world_model (TensorDictModuleBase, optional): the model to roll out. Defaults to
                the world model itself.

        Returns:
            Tensor: shape ``[*B, N]``.
        """
        world_model = self.world_model if world_model is None else world_model
        start, candidates = self._as_state(observation), actions.shape[:-2]
        state = TensorDict(batch_size=[])
        for key in self.state_keys:
            value = start.get(key)
            state.set(key, value.unsqueeze(-2).expand(*candidates, value.shape[-1]))
        total = terminated = None
        for t in range(actions.shape[-2]):
            action = actions[..., t, :]
            state = self._model_step(world_model, state, action)
            reward, step_terminated = self.step_reward(action, state.get(self.observation_key))
            if step_terminated is not None:
                terminated = step_terminated if terminated is None else terminated | step_terminated
            if terminated is not None:
                reward = torch.where(terminated, self.terminal_reward, reward)
            total = reward if total is None else total + reward
        if total.ndim > actions.ndim - 2:
            total = total.mean(0)
        return torch.where(torch.isfinite(total), total, -math.inf)

    # ---- the control step ----

    def warm_start(
        self, previous_plan: torch.Tensor, is_init: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The previous plan shifted by one step (last row repeated) and the action executed
        at the previous step (the previous plan's first row), both reset to the centre of the
        action box where ``is_init`` or where the previous plan holds a NaN or inf.

        Args:
            previous_plan (Tensor): shape ``[*B, H, A]``.
            is_init (Tensor): bool, shape ``[*B, 1]`` (or ``[*B]``).

        Returns:
            plan (Tensor, shape ``[*B, H, A]``) and last action (Tensor, shape ``[*B, A]``).
        """
        reset = is_init.reshape(*previous_plan.shape[:-2], 1, 1)
        reset = reset | ~torch.isfinite(previous_plan).all(dim=(-2, -1), keepdim=True)
        previous_plan = torch.where(reset, self.action_center, previous_plan)
        shifted = torch.cat([previous_plan[..., 1:, :], previous_plan[..., -1:, :]], dim=-2)
        return shifted, previous_plan[..., 0, :]

    @property
    def noise_shape(self) -> tuple[int, ...]:
        """The shape of a call's noise after the batch dims: ``(N, H, A)`` unless the
        subclass draws another."""
        return (self.num_samples, self.horizon, self.action_dim)

    def sample_noise(self, batch_shape: torch.Size) -> torch.Tensor:
        """The random draws of one call, ``[*B, *noise_shape]``, from ``generator``, on the
        device of the action box: standard normal, or uniform in ``[0, 1)`` if
        ``uniform_noise``. Each environment of the batch draws its own.

        Examples:
            >>> import torch
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl.data import Bounded
            >>> from pddm_torchrl.planners import FilteredMPPIPlanner
            >>> unused = TensorDictModule(lambda x: x, ["observation"], ["observation"])
            >>> planner = FilteredMPPIPlanner(
            ...     unused, unused, Bounded(-1.0, 1.0, shape=(2,)), horizon=5, num_samples=8,
            ...     generator=torch.Generator().manual_seed(0),
            ... )
            >>> noise = planner.sample_noise(torch.Size([3]))
            >>> noise.shape  # [*B, N, H, A]
            torch.Size([3, 8, 5, 2])
            >>> bool((noise[0] != noise[1]).all())  # each environment draws its own
            True
        """
        sample = torch.rand if self.uniform_noise else torch.randn
        shape = (*batch_shape, *self.noise_shape)
        return sample(shape, generator=self.generator, device=self.action_low.device)

    def _optimize(
        self, score: Score, plan: torch.Tensor, last_action: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The optimized plan ``[*B, H, A]`` and where every candidate failed, bool ``[*B]``
        (:func:`all_failed`).

        Args:
            score (callable): the returns ``[*B, N]`` of candidates ``[*B, N, H, A]``.
            plan (Tensor): the warm start, ``[*B, H, A]`` (see :meth:`warm_start`).
            last_action (Tensor): the action executed at the previous step, ``[*B, A]``.
            noise (Tensor): the draws of :meth:`sample_noise`, ``[*B, *noise_shape]``.
        """
        raise NotImplementedError

    def plan_step(
        self,
        observation: torch.Tensor | TensorDictBase,
        previous_plan: torch.Tensor,
        is_init: torch.Tensor,
        noise: torch.Tensor,
        world_model: TensorDictModuleBase | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One control step on tensors: warm start, optimize, take the first action.

        Args:
            observation (Tensor or TensorDictBase): shape ``[*B, D]``; with
                ``model_state_key``, a TensorDict holding it and the model state ``[*B, S]``.
            previous_plan (Tensor): shape ``[*B, H, A]``.
            is_init (Tensor): bool, shape ``[*B, 1]``.
            noise (Tensor): the draws of :meth:`sample_noise`, shape ``[*B, *noise_shape]``.
            world_model (TensorDictModuleBase, optional): the model to plan with. Defaults to
                :meth:`inference_model`.

        Returns:
            action (Tensor, shape ``[*B, A]``), plan (Tensor, shape ``[*B, H, A]``) and the
            number of environments whose candidates all failed (long Tensor, shape ``[]``).
        """
        world_model = self.inference_model() if world_model is None else world_model
        score = functools.partial(self.returns, observation, world_model=world_model)
        plan, last_action = self.warm_start(previous_plan, is_init)
        plan, failed = self._optimize(score, plan, last_action, noise)
        plan = self.clip_to_box(plan)
        return plan[..., 0, :], plan, failed.sum()

    def _plan_step_fn(self):
        if self.compile_options is False:
            return self.plan_step
        if self._compiled_step is None:
            self._compiled_step = torch.compile(self.plan_step, **self.compile_options)
        return self._compiled_step

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        batch_shape = observation.shape[:-1]
        previous_plan = tensordict.get(self.plan_key, None)
        if previous_plan is None:
            if not self._warned_no_primer:
                self._warned_no_primer = True
                warnings.warn(
                    f"The planner's input has no previous plan {self.plan_key!r}, so it plans "
                    "from the centre of the action box without warm start: append "
                    "make_tensordict_primer() to the env. Warned once a planner.",
                    stacklevel=2,
                )
            previous_plan = self.action_center.expand(*batch_shape, self.horizon, self.action_dim)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is None:
            is_init = torch.zeros((*batch_shape, 1), dtype=torch.bool, device=observation.device)
        if self.model_state_key is not None:
            model_state = tensordict.get(self.model_state_key, None)
            if model_state is None:
                raise KeyError(
                    f"The planner's world model needs {self.model_state_key!r} "
                    "(model_state_key) in the input: append make_tensordict_primer() to the env."
                )
            observation = self._as_state(observation).set(self.model_state_key, model_state)
        noise = self.sample_noise(batch_shape)
        plan_step = self._plan_step_fn()
        action, plan, failed = plan_step(
            observation, previous_plan, is_init, noise, self.inference_model()
        )
        self.failed_steps += failed
        tensordict.set(self.action_key, action)
        tensordict.set(_next(self.plan_key), plan)
        return tensordict

    def make_tensordict_primer(self) -> Transform:
        """A :class:`~torchrl.envs.TensorDictPrimer` declaring the warm-start entry.

        Append it to the environment (``env.append_transform(planner.make_tensordict_primer())``)
        so that the plan ``[*B, H, A]`` is carried from step to step by the env and collectors.
        With ``model_state_key`` it is a :class:`~torchrl.envs.Compose` of the primer and the
        world model's ``make_env_transform()``, which writes the model state: append it to each
        single env (inside the factory of a batched env).
        """
        primer = TensorDictPrimer(
            {self.plan_key: Unbounded(shape=(self.horizon, self.action_dim))},
            expand_specs=True,
        )
        if self.model_state_key is None:
            return primer
        return Compose(primer, self.world_model.make_env_transform())

    def __getstate__(self):
        # The compiled step is rebuilt on first use; the generator travels as its state bytes
        # (torch.multiprocessing cannot share a torch.Generator with worker processes).
        state = dict(super().__getstate__())
        state["_compiled_step"] = None
        if self.generator is not None:
            generator_state = self.generator.get_state().numpy().tobytes()
            state["generator"] = (str(self.generator.device), generator_state)
        return state

    def __setstate__(self, state):
        if isinstance(state.get("generator"), tuple):
            device, generator_state = state["generator"]
            generator = torch.Generator(device)
            generator.set_state(torch.frombuffer(bytearray(generator_state), dtype=torch.uint8))
            state["generator"] = generator
        super().__setstate__(state)
