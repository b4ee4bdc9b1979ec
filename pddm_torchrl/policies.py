"""The seed-data policy of PDDM's original code: a smooth random walk in the action box.

Algorithm 1 starts the dataset D with rollouts of a random policy. I.i.d. uniform actions
throw a position-controlled hand's target across its whole range at every step; the original
code (google-research/pddm, ``policy_random.py``) sampled a random walk of the targets instead,
which explores smoothly and keeps the object in the hand for longer.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, TensorSpec, Unbounded
from torchrl.envs import TensorDictPrimer

from pddm_torchrl.validation import check_in_interval, check_positive_int


class RandomWalkPolicy(TensorDictModuleBase):
    """A random walk in the action box: the original PDDM code's random policy.

    At the first step of an episode (``is_init``) the action is uniform in the box. From then
    on it moves by a velocity each step, ``a_t = clip(a_{t-1} + v_t)``; every ``hold`` steps
    of the episode each component of ``v`` is redrawn, its magnitude uniform in
    ``[speed_min, speed_max]`` (in units of the box's half-width per step) and its sign random,
    except that a component whose action lies on a bound of the box turns back inwards. The
    original values: hand tasks 0.05-0.15 held 2 steps, D'Claw 0.4-0.5 held 3 steps.

    The walk's state (last action ``[*B, A]``, velocity ``[*B, A]`` and steps since the reset
    ``[*B, 1]``) lives in the tensordict under private keys, declared by
    :meth:`make_tensordict_primer`, so any batch of envs and every collector works.

    Args:
        action_spec (Bounded): the action box, shape ``[A]`` (or ``[*B, A]`` with the same
            bounds for every env).

    Keyword Args:
        speed_min (float): the smallest step of a component, ``> 0``. Defaults to ``0.05``.
        speed_max (float): the largest step, ``>= speed_min``. Defaults to ``0.15``.
        hold (int): steps between two draws of the velocity. Defaults to ``2``.
        generator (torch.Generator, optional): the random generator. Defaults to the global RNG.
        action_key (NestedKey): defaults to ``"action"``.
        is_init_key (NestedKey): defaults to ``"is_init"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> policy = RandomWalkPolicy(
        ...     Bounded(-1.0, 1.0, shape=(3,)), generator=torch.Generator().manual_seed(0)
        ... )
        >>> first = policy(TensorDict(is_init=torch.ones(2, 1, dtype=torch.bool), batch_size=[2]))
        >>> carried = first["next"].set("is_init", torch.zeros(2, 1, dtype=torch.bool))
        >>> second = policy(carried)
        >>> bool(((second["action"] - first["action"]).abs() <= 0.15 + 1e-6).all())  # a small step
        True
    """

    def __init__(
        self,
        action_spec: TensorSpec,
        *,
        speed_min: float = 0.05,
        speed_max: float = 0.15,
        hold: int = 2,
        generator: torch.Generator | None = None,
        action_key: NestedKey = "action",
        is_init_key: NestedKey = "is_init",
    ):
        super().__init__()
        if not isinstance(action_spec, Bounded):
            raise TypeError(
                f"action_spec must be a Bounded spec, got {type(action_spec).__name__}."
            )
        self.speed_min = check_in_interval("speed_min", speed_min, 0.0, float("inf"), open_low=True)
        self.speed_max = check_in_interval("speed_max", speed_max, self.speed_min, float("inf"))
        self.hold = check_positive_int("hold", hold)
        self.generator = generator
        action_dim = action_spec.shape[-1]
        self.register_buffer("action_low", action_spec.space.low.reshape(-1, action_dim)[0])
        self.register_buffer("action_high", action_spec.space.high.reshape(-1, action_dim)[0])
        self.action_key = unravel_key(action_key)
        self.is_init_key = unravel_key(is_init_key)
        self.state_keys = ("_walk_action", "_walk_velocity", "_walk_steps")
        self.in_keys = [self.is_init_key, *self.state_keys]
        self.out_keys = [self.action_key, *(("next", key) for key in self.state_keys)]

    def _uniform(self, shape: torch.Size) -> torch.Tensor:
        return torch.rand(shape, generator=self.generator, device=self.action_low.device)

    def step(
        self,
        previous: torch.Tensor,
        velocity: torch.Tensor,
        steps: torch.Tensor,
        is_init: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of the walk on tensors.

        Args:
            previous (Tensor): the last action, shape ``[*B, A]``.
            velocity (Tensor): the current velocity, shape ``[*B, A]``.
            steps (Tensor): steps taken since the reset, integer, shape ``[*B, 1]``.
            is_init (Tensor): bool, shape ``[*B, 1]``: a new episode starts.

        Returns:
            the action ``[*B, A]``, the velocity ``[*B, A]`` and the new step count ``[*B, 1]``.
        """
        low, high = self.action_low, self.action_high
        half_range = (high - low) / 2
        steps = torch.where(is_init, 0, steps)
        speed = self.speed_min + (self.speed_max - self.speed_min) * self._uniform(velocity.shape)
        drawn = torch.where(self._uniform(velocity.shape) < 0.5, -speed, speed) * half_range
        drawn = torch.where(previous <= low, drawn.abs(), drawn)
        drawn = torch.where(previous >= high, -drawn.abs(), drawn)
        velocity = torch.where(steps % self.hold == 0, drawn, velocity)
        start = low + (high - low) * self._uniform(previous.shape)
        walked = torch.maximum(torch.minimum(previous + velocity, high), low)
        action = torch.where(is_init, start, walked)
        return action, velocity, steps + 1

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get(self.is_init_key).to(torch.bool)
        batch_shape = is_init.shape[:-1]
        action_dim = self.action_low.numel()
        missing = [key for key in self.state_keys if key not in tensordict.keys()]
        if missing:  # no carried state: every env starts a walk
            zeros = self.action_low.new_zeros((*batch_shape, action_dim))
            previous, velocity = zeros, zeros
            steps = torch.zeros((*batch_shape, 1), dtype=torch.long, device=zeros.device)
            is_init = torch.ones_like(is_init)
        else:
            previous, velocity, steps = (tensordict.get(key) for key in self.state_keys)
        action, velocity, steps = self.step(previous, velocity, steps.long(), is_init)
        tensordict.set(self.action_key, action)
        for key, value in zip(self.state_keys, (action, velocity, steps), strict=True):
            tensordict.set(("next", key), value)
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A :class:`~torchrl.envs.TensorDictPrimer` declaring the walk's carried state."""
        action_dim = self.action_low.numel()
        return TensorDictPrimer(
            {
                "_walk_action": Unbounded(shape=(action_dim,)),
                "_walk_velocity": Unbounded(shape=(action_dim,)),
                "_walk_steps": Unbounded(shape=(1,), dtype=torch.long),
            },
            expand_specs=True,
        )
