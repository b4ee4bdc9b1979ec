"""Per-task reward modules (paper, Table 2), shared by the environments and the planners.

Each reward is a :class:`~tensordict.nn.TensorDictModuleBase` over any leading batch shape:
it reads ``"action"`` and ``("next", "observation")`` and writes ``("next", "reward")`` and
``("next", "terminated")`` (a drop ends the episode). Goals live inside the observation, so a
reward is a function of the action and the next observation only. The planners call the tensor
method :meth:`TaskReward.compute` directly in their hot loop; the dm_control tasks call the
very same method after every physics step, so the env reward *is* this module's output.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pddm_torchrl.observation import ObservationLayout
from pddm_torchrl.validation import check_in_interval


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
    #: The original code's score is averaged over this many last steps of an episode.
    score_steps = 5

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        terminated_key: NestedKey = "terminated",
    ):
        super().__init__()
        self.in_keys = [action_key, unravel_key(("next", observation_key))]
        self.out_keys = [unravel_key(("next", key)) for key in (reward_key, terminated_key)]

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

    def score(self, next_observation: torch.Tensor) -> torch.Tensor | None:
        """The original code's (google-research/pddm) per-step score, shape ``[*B]``.

        ``None`` for a task the original code does not have (the base class).

        Args:
            next_observation (Tensor): shape ``[*B, layout.dim]``.
        """
        return None

    def episode_measures(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> dict[str, float]:
        """The paper's and the original code's measures of one complete episode.

        The base measure, present when the task has a :meth:`score`, is ``"original_score"``:
        the mean of :meth:`score` over the episode's last :attr:`score_steps` observations (all
        of them in a shorter episode, the drop's included), as the original code reported it.
        Tasks add their own measures (``docs/tasks.md``).

        Args:
            next_observations (Tensor): the episode's next observations, shape
                ``[T, layout.dim]`` with ``T >= 1``.
            terminated (Tensor): bool, shape ``[T]`` or ``[T, 1]``.

        Returns:
            dict[str, float]: the measures by name; empty for a task without a score.

        Examples:
            >>> import torch
            >>> observations = torch.zeros(6, 21)
            >>> observations[:, 18] = torch.tensor([9.0, 0.1, 0.2, 0.3, 0.4, 0.5])  # valve angle
            >>> measures = ValveReward().episode_measures(observations, torch.zeros(6, dtype=bool))
            >>> round(measures["original_score"], 4)  # -|d| over the last 5 steps
            -0.3
        """
        self._episode_terminated(next_observations, terminated)
        score = self.score(next_observations[-self.score_steps :])
        return {} if score is None else {"original_score": float(score.mean())}

    def episode_goal(self, next_observations: torch.Tensor) -> str | None:
        """The name of the goal one episode pursued, for a task that draws one of a set of
        named goals per episode (the cube's); ``None`` for the others (the base class).

        :func:`~pddm_torchrl.loop.episode_metrics` splits success and drops by it.

        Args:
            next_observations (Tensor): the episode's next observations, shape
                ``[T, layout.dim]`` with ``T >= 1``.
        """
        return None

    def episode_drop(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> dict | None:
        """Where one episode ended in a drop: ``None`` for an episode without one, else
        ``{"step": k}`` with ``k`` the index of the first terminated observation (``k >= 1`` for
        the observations of :func:`~pddm_torchrl.loop.episode_outcomes`, which start with the
        reset's). Tasks add what their drop looks like (:class:`BaodingReward`: which ball fell).

        Args:
            next_observations (Tensor): the episode's observations, shape ``[T, layout.dim]``
                with ``T >= 1``.
            terminated (Tensor): bool, shape ``[T]`` or ``[T, 1]``.

        Examples:
            >>> import torch
            >>> terminated = torch.tensor([False, False, True])
            >>> ValveReward().episode_drop(torch.zeros(3, 21), terminated)
            {'step': 2}
            >>> ValveReward().episode_drop(torch.zeros(3, 21), torch.zeros(3, dtype=torch.bool))
        """
        terminated = self._episode_terminated(next_observations, terminated)
        if not terminated.any():
            return None
        return {"step": int(terminated.int().argmax())}

    def _episode_terminated(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> torch.Tensor:
        """Check one episode's inputs (see :meth:`episode_measures`); ``terminated`` as ``[T]``."""
        self.layout.check(next_observations, "next observations")
        if next_observations.ndim != 2 or len(next_observations) == 0:
            raise ValueError(
                "Expected the next observations of one episode, shape [T, D] with T >= 1, "
                f"got shape {tuple(next_observations.shape)}."
            )
        return terminated.reshape(len(next_observations)).bool()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict[self.in_keys[0]]  # indexing raises KeyError; .get returns None
        next_observation = tensordict[self.in_keys[1]]
        reward, terminated = self.compute(next_observation, action)
        tensordict.set(self.out_keys[0], reward.unsqueeze(-1))
        tensordict.set(self.out_keys[1], terminated.unsqueeze(-1))
        return tensordict


# ---- task rewards: one section a task, each beside its observation layout ----


# ---- valve ----

#: Observation of the valve task (21 values, ``docs/tasks.md``): the claw's joint angles (rad)
#: and velocities (rad/s) in ``CLAW_JOINTS`` order, the valve angle (rad, not wrapped), its
#: angular velocity (rad/s) and the goal angle (rad, in ``[-pi, pi]``).
VALVE_LAYOUT = ObservationLayout(
    [
        ("claw_qpos", 9),
        ("claw_qvel", 9),
        ("valve_angle", 1),
        ("valve_velocity", 1),
        ("goal_angle", 1),
    ]
)


def wrapped_angle_difference(angle: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``angle - reference`` wrapped to ``(-pi, pi]`` with ``atan2`` (the valve's ``d``).

    Args:
        angle (Tensor): any shape.
        reference (Tensor): broadcastable with ``angle``.

    Returns:
        Tensor: the broadcast shape of the inputs.

    Examples:
        >>> import torch
        >>> wrapped_angle_difference(torch.tensor([3.0]), torch.tensor([-3.0]))
        tensor([-0.2832])
    """
    difference = angle - reference
    return torch.atan2(torch.sin(difference), torch.cos(difference))


class ValveReward(TaskReward):
    """Valve turning reward (paper, Table 2), with no drops.

    With ``d`` the valve angle minus the goal angle, wrapped to ``(-pi, pi]``:

    ``r = -10 |d| + 1(|d| < 0.25) + 10 * 1(|d| < 0.1)``

    and ``terminated`` is always ``False``. A step succeeds when ``|d| < 0.1`` rad (the large
    bonus's threshold); an episode succeeds when its last step does (the default rule).

    Keyword Args:
        observation_key, action_key, reward_key, terminated_key (NestedKey): as in
            :class:`TaskReward`.

    Examples:
        >>> import torch
        >>> reward = ValveReward()
        >>> observation = torch.zeros(2, 21)
        >>> observation[:, VALVE_LAYOUT.slice("valve_angle")] = torch.tensor([[0.05], [1.0]])
        >>> r, terminated = reward.compute(observation, torch.zeros(2, 9))
        >>> r
        tensor([ 10.5000, -10.0000])
        >>> terminated
        tensor([False, False])
        >>> reward.success(observation)
        tensor([ True, False])
    """

    layout = VALVE_LAYOUT
    action_dim = 9
    #: Weight of ``|d|`` (rad) in the reward.
    error_weight = 10.0
    #: The small bonus and its threshold on ``|d|`` (rad).
    near_bonus, near_threshold = 1.0, 0.25
    #: The large bonus and its threshold on ``|d|`` (rad), also the success threshold.
    goal_bonus, goal_threshold = 10.0, 0.1

    def angle_error(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``|d|``, the wrapped valve-to-goal angle error (rad), shape ``[*B]``."""
        angle = self.layout.get(next_observation, "valve_angle").squeeze(-1)
        goal = self.layout.get(next_observation, "goal_angle").squeeze(-1)
        return wrapped_angle_difference(angle, goal).abs()

    def _compute(
        self, next_observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Table 2's valve reward of ``next_observation`` ``[*B, 21]``; never terminated."""
        error = self.angle_error(next_observation)
        near = (error < self.near_threshold).to(error.dtype)
        at_goal = (error < self.goal_threshold).to(error.dtype)
        reward = -self.error_weight * error + self.near_bonus * near + self.goal_bonus * at_goal
        return reward, torch.zeros_like(error, dtype=torch.bool)

    def success(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``|d| < 0.1`` rad, bool of shape ``[*B]``."""
        return self.angle_error(next_observation) < self.goal_threshold

    def score(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The original code's score ``-|d|`` (rad), shape ``[*B]``."""
        return -self.angle_error(next_observation)


# ---- baoding ----

#: Observation of the baoding task (40 values, ``docs/tasks.md``): the hand's joint angles (rad)
#: in ``HAND_JOINTS`` order, then per ball its centre (m) and linear velocity (m/s), both in
#: the world frame, then each ball's target centre in the horizontal plane (m, world x and y).
BAODING_LAYOUT = ObservationLayout(
    [
        ("hand_qpos", 24),
        ("ball1_position", 3),
        ("ball1_velocity", 3),
        ("ball2_position", 3),
        ("ball2_velocity", 3),
        ("target1_xy", 2),
        ("target2_xy", 2),
    ]
)


class BaodingReward(TaskReward):
    """Baoding balls reward (paper, Table 2): both balls track their rotating targets.

    With ``p_i`` the centre of ball ``i`` and ``g_i`` its observed target ``x, y``, the
    original code's reading of Table 2's ``-5 ||objects_xyz - targets_xyz||`` (distances in the
    palm plane, world ``x, y``; the targets have no height):

    ``r = -5 (||p_1,xy - g_1|| + ||p_2,xy - g_2||) - 500 * 1(drop)``

    where a drop is a ball centre below :attr:`drop_height`; a drop sets ``terminated``. A step
    succeeds when both balls are within :attr:`success_distance` of their targets placed at
    :attr:`target_height` (3-D distances); an episode succeeds when no ball dropped and at
    least :attr:`success_fraction` of its steps succeed.

    Keyword Args:
        observation_key, action_key, reward_key, terminated_key (NestedKey): as in
            :class:`TaskReward`.

    Examples:
        >>> import torch
        >>> reward = BaodingReward()
        >>> observation = torch.zeros(2, 40)
        >>> observation[:, [26, 32]] = 0.167  # both balls at the targets' height
        >>> observation[:, 30] = 0.01  # ball 2 is 1 cm from its target (0, 0, 0.167)
        >>> observation[1, 26] = 0.035  # ball 1 fell 0.132 m below its target
        >>> r, terminated = reward.compute(observation, torch.zeros(2, 24))
        >>> r[0], r[1]  # ball 1's fall is not a horizontal distance: only the drop costs
        (tensor(-0.0500), tensor(-500.0500))
        >>> terminated
        tensor([False,  True])
        >>> reward.success(observation)
        tensor([ True, False])
    """

    layout = BAODING_LAYOUT
    action_dim = 24
    #: Weight of the summed ball-to-target distances (m) in the reward.
    distance_weight = 5.0
    #: Penalty of a drop.
    drop_penalty = 500.0
    #: Height (m, world z) of the targets in the success rule: the height of the ball centres
    #: at rest against the hooked fingers of the zero-action pose (0.1666-0.1670).
    target_height = 0.167
    #: A ball whose centre is below this height (m, world z; 6.7 cm below rest) has dropped: a
    #: ball that falls from the hand lands on the table at z 0.029.
    drop_height = 0.10
    #: A step succeeds when both balls are closer than this (m) to their targets.
    success_distance = 0.02
    #: An episode succeeds when at least this fraction of its steps succeed (and none dropped).
    success_fraction = 0.5

    def ball_positions(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The two ball centres, shape ``[*B, 2, 3]``."""
        return torch.stack(
            [
                self.layout.get(next_observation, "ball1_position"),
                self.layout.get(next_observation, "ball2_position"),
            ],
            dim=-2,
        )

    def targets_xy(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The two targets' ``x, y`` (m, world frame), shape ``[*B, 2, 2]``."""
        return torch.stack(
            [
                self.layout.get(next_observation, "target1_xy"),
                self.layout.get(next_observation, "target2_xy"),
            ],
            dim=-2,
        )

    def horizontal_distances(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``||p_i,xy - g_i||`` (m) of each ball in the palm plane (world ``x, y``), shape
        ``[*B, 2]``."""
        offsets = self.ball_positions(next_observation)[..., :2] - self.targets_xy(next_observation)
        return torch.linalg.vector_norm(offsets, dim=-1)

    def target_distances(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``||p_i - (g_i, target_height)||`` (m) of each ball (3-D, the success rule's),
        shape ``[*B, 2]``."""
        targets_xy = self.targets_xy(next_observation)
        heights = torch.full_like(targets_xy[..., :1], self.target_height)
        targets = torch.cat([targets_xy, heights], dim=-1)
        return torch.linalg.vector_norm(self.ball_positions(next_observation) - targets, dim=-1)

    def balls_dropped(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Whether each ball's centre is below :attr:`drop_height`, bool of shape ``[*B, 2]``."""
        return self.ball_positions(next_observation)[..., 2] < self.drop_height

    def dropped(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Whether a ball's centre is below :attr:`drop_height`, bool of shape ``[*B]``."""
        return self.balls_dropped(next_observation).any(-1)

    def _compute(
        self, next_observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Table 2's baoding reward of ``next_observation`` ``[*B, 40]``; a drop terminates."""
        distance = self.horizontal_distances(next_observation).sum(-1)
        dropped = self.dropped(next_observation)
        reward = -self.distance_weight * distance - self.drop_penalty * dropped.to(distance.dtype)
        return reward, dropped

    def success(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Both balls within :attr:`success_distance` of their targets, bool of shape ``[*B]``."""
        return (self.target_distances(next_observation) < self.success_distance).all(-1)

    def episode_success(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> torch.Tensor:
        """No drop and at least :attr:`success_fraction` of the steps succeed.

        Args:
            next_observations (Tensor): shape ``[*B, T, 40]``.
            terminated (Tensor): bool, shape ``[*B, T]`` or ``[*B, T, 1]``.

        Returns:
            Tensor: bool, shape ``[*B]``.
        """
        terminated = terminated.reshape(next_observations.shape[:-1])
        fraction = self.success(next_observations).to(next_observations.dtype).mean(-1)
        return (fraction >= self.success_fraction) & ~terminated.any(-1)

    def score(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The original code's score ``-(d_1 + d_2)`` (m), shape ``[*B]``.

        ``d_i`` is ball ``i``'s :meth:`horizontal_distances` to its target.
        """
        return -self.horizontal_distances(next_observation).sum(-1)

    @staticmethod
    def _pair_angle_changes(points_xy: torch.Tensor) -> torch.Tensor:
        """Step-to-step changes (rad, in ``(-pi, pi]``) of the angle of the vector from point 1
        to point 2, from world ``x`` towards ``y`` (counter-clockwise seen from above).

        Args:
            points_xy (Tensor): shape ``[*B, T, 2, 2]`` (points 1 and 2, then ``x, y``).

        Returns:
            Tensor: shape ``[*B, T - 1]``.
        """
        vector = points_xy[..., 1, :] - points_xy[..., 0, :]
        angle = torch.atan2(vector[..., 1], vector[..., 0])
        return wrapped_angle_difference(angle[..., 1:], angle[..., :-1])

    def commanded_direction(self, next_observations: torch.Tensor) -> torch.Tensor:
        """The targets' rotation sign: ``+1`` counter-clockwise seen from above, ``-1`` clockwise.

        The sign of the accumulated turn of the target-1 -> target-2 vector over the
        observations; ``+1`` (the training task's ``"ccw"``) when it does not turn, as in a
        one-step episode.

        Args:
            next_observations (Tensor): shape ``[*B, T, 40]``.

        Returns:
            Tensor: shape ``[*B]``, of the observations' dtype.
        """
        turn = self._pair_angle_changes(self.targets_xy(next_observations)).sum(-1)
        return torch.where(turn < 0, -1.0, 1.0).to(next_observations.dtype)

    def rotation(self, next_observations: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
        """Running rotation (degrees) of the ball pair in the commanded direction, up to a drop.

        At observation ``t``: the sum of the step-to-step changes, each wrapped to
        ``(-pi, pi]``, of the angle of the ball-1 -> ball-2 vector in the palm plane (world
        ``x, y``) from observation 0 to ``t``, times :meth:`commanded_direction` (positive: the
        balls turned the way the targets do). Only observations before the first ``terminated``
        one count: with the first drop at observation ``k``, the rotation stays at its value of
        observation ``k - 1`` (a dropped ball's position says nothing about the rotation).

        Args:
            next_observations (Tensor): shape ``[*B, T, 40]``.
            terminated (Tensor): bool, shape ``[*B, T]``.

        Returns:
            Tensor: shape ``[*B, T]``, 0 at observation 0.

        Examples:
            >>> import torch
            >>> angles = torch.deg2rad(torch.tensor([170.0, 180.0, -170.0, -160.0]))
            >>> observations = torch.zeros(4, 40)
            >>> observations[:, 30] = 0.03 * torch.cos(angles)  # ball 2 around ball 1
            >>> observations[:, 31] = 0.03 * torch.sin(angles)
            >>> observations[:, 38] = torch.cos(angles)  # ccw targets
            >>> observations[:, 39] = torch.sin(angles)
            >>> BaodingReward().rotation(observations, torch.zeros(4, dtype=bool)).round()
            tensor([ 0., 10., 20., 30.])
        """
        held = terminated.cumsum(-1) == 0
        changes = self._pair_angle_changes(self.ball_positions(next_observations)[..., :2])
        changes = torch.where(held[..., 1:], changes, torch.zeros_like(changes))
        running = torch.cat([changes.new_zeros(*changes.shape[:-1], 1), changes.cumsum(-1)], -1)
        sign = self.commanded_direction(next_observations).unsqueeze(-1)
        return torch.rad2deg(sign * running)

    def episode_measures(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> dict[str, float]:
        """``original_score`` (see :class:`TaskReward`) and the paper's rotation measures.

        - ``"rotation"``: the ball pair's rotation in the commanded direction up to the drop
          (degrees; :meth:`rotation` at the last observation);
        - ``"turn90"``, ``"turn180"``: ``1.0`` if the running rotation reached 90 (180) degrees
          before any drop (the paper's real-robot successes, "90 and 180 degree turns" without
          dropping the balls), else ``0.0``. Reaching counts: turning back afterwards keeps it.

        Args:
            next_observations (Tensor): shape ``[T, 40]``, ``T >= 1``.
            terminated (Tensor): bool, shape ``[T]`` or ``[T, 1]``.

        Returns:
            dict[str, float]: ``original_score``, ``rotation``, ``turn90``, ``turn180``.
        """
        terminated = self._episode_terminated(next_observations, terminated)
        running = self.rotation(next_observations, terminated)
        reached = running.max()
        return {
            **super().episode_measures(next_observations, terminated),
            "rotation": float(running[-1]),
            "turn90": float(reached >= 90.0),
            "turn180": float(reached >= 180.0),
        }

    def episode_drop(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> dict | None:
        """The base record (``"step"``, :meth:`TaskReward.episode_drop`) and what fell.

        - ``"balls"``: the balls below :attr:`drop_height` at the drop (``[1]``, ``[2]`` or
          ``[1, 2]``);
        - ``"held_positions"``, ``"drop_positions"``: both balls' centres (m, world frame;
          rows ball 1 and ball 2), at the last observation before the drop (the drop's own
          if it is the first) and at the drop: the step between them is the way a ball left.

        Examples:
            >>> import torch
            >>> observations = torch.zeros(2, 40)
            >>> observations[:, [26, 32]] = 0.17  # both balls held ...
            >>> observations[1, 32] = 0.05  # ... then ball 2 falls
            >>> record = BaodingReward().episode_drop(observations, torch.tensor([False, True]))
            >>> record["step"], record["balls"]
            (1, [2])
        """
        record = super().episode_drop(next_observations, terminated)
        if record is None:
            return None
        step = record["step"]
        positions = self.ball_positions(next_observations[[max(step - 1, 0), step]])
        fallen = self.balls_dropped(next_observations[step])
        return {
            **record,
            "balls": [ball + 1 for ball in torch.nonzero(fallen).flatten().tolist()],
            "held_positions": positions[0].tolist(),
            "drop_positions": positions[1].tolist(),
        }


# ---- cube ----

#: Observation of the cube task (43 values, ``docs/tasks.md``): the hand's joint angles (rad) in
#: ``HAND_JOINTS`` order, the cube centre (m), its roll-pitch-yaw angles (rad, see
#: :func:`quaternion_to_rpy`), its unit quaternion ``(w, x, y, z)``, its linear (m/s) and angular
#: (rad/s) velocities, then the goal's roll-pitch-yaw angles (rad); all in the world frame.
CUBE_LAYOUT = ObservationLayout(
    [
        ("hand_qpos", 24),
        ("cube_position", 3),
        ("cube_rpy", 3),
        ("cube_quaternion", 4),
        ("cube_linear_velocity", 3),
        ("cube_angular_velocity", 3),
        ("goal_rpy", 3),
    ]
)


def quaternion_to_rpy(quaternion: torch.Tensor) -> torch.Tensor:
    """Roll, pitch, yaw of unit quaternions ``(w, x, y, z)``: the cube's ``rpy`` of Table 2.

    The angles are extrinsic rotations about the world ``x``, ``y`` and ``z`` axes, in that
    order (``R = Rz(yaw) Ry(pitch) Rx(roll)``); roll and yaw lie in ``(-pi, pi]``, pitch in
    ``[-pi/2, pi/2]``. The representation is singular at ``pitch = +-pi/2`` (a quarter turn about
    ``y``, the axis along the fingers), which no goal of the task comes near.

    Args:
        quaternion (Tensor): shape ``[*B, 4]``, ``q`` and ``-q`` give the same angles.

    Returns:
        Tensor: shape ``[*B, 3]``.

    Examples:
        >>> import math, torch
        >>> half = math.pi / 4  # a quarter turn about z
        >>> quaternion_to_rpy(torch.tensor([math.cos(half), 0.0, 0.0, math.sin(half)]))
        tensor([0.0000, 0.0000, 1.5708])
    """
    w, x, y, z = quaternion.unbind(-1)
    roll = torch.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = torch.asin((2.0 * (w * y - x * z)).clamp(-1.0, 1.0))
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return torch.stack([roll, pitch, yaw], dim=-1)


_QUARTER, _EIGHTH = math.pi / 2, math.pi / 4
#: The cube's goal orientations (roll, pitch, yaw in rad, see :func:`quaternion_to_rpy`) by
#: name, as seen from behind the wrist looking along the fingers
#: (:mod:`pddm_torchrl.tasks.cube` draws them, ``docs/tasks.md`` shows them).
CUBE_GOALS = {
    "left_90": (0.0, 0.0, _QUARTER),
    "right_90": (0.0, 0.0, -_QUARTER),
    "left_45": (0.0, 0.0, _EIGHTH),
    "right_45": (0.0, 0.0, -_EIGHTH),
    "up_90": (_QUARTER, 0.0, 0.0),
    "down_90": (-_QUARTER, 0.0, 0.0),
    "up_45": (_EIGHTH, 0.0, 0.0),
    "down_45": (-_EIGHTH, 0.0, 0.0),
}


class CubeReward(TaskReward):
    """In-hand cube reorientation reward (paper, Table 2).

    With ``e`` the cube's roll-pitch-yaw angles minus the goal's, each wrapped to ``(-pi, pi]``
    (so that a yaw of ``pi - 0.01`` is ``0.02`` rad from a yaw of ``-pi + 0.01``):

    ``r = -7 ||e|| - 1000 * 1(drop)``

    where a drop is the cube centre below :attr:`drop_height`; a drop sets ``terminated``. A
    step succeeds when the cube has not dropped and ``||e|| <`` :attr:`success_threshold`; an
    episode succeeds when it has no drop and its last step succeeds (the default rule).

    Keyword Args:
        success_threshold (float): the orientation error ``||e||`` (rad) under which a step
            succeeds. Defaults to ``0.25`` (about 14 degrees).
        observation_key, action_key, reward_key, terminated_key (NestedKey): as in
            :class:`TaskReward`.

    Examples:
        >>> import torch
        >>> reward = CubeReward()
        >>> observation = torch.zeros(3, 43)
        >>> observation[:, 26] = 0.24  # the cube centre's height at rest
        >>> observation[:, 40:43] = torch.tensor([0.0, 0.0, 1.0])  # goal: yaw 1 rad
        >>> observation[0, 29] = 1.0  # cube yaw 1 rad: at the goal
        >>> observation[2, 26] = 0.03  # cube on the table
        >>> r, terminated = reward.compute(observation, torch.zeros(3, 24))
        >>> torch.allclose(r, torch.tensor([0.0, -7.0, -1007.0]))
        True
        >>> terminated
        tensor([False, False,  True])
        >>> reward.success(observation)
        tensor([ True, False, False])
    """

    layout = CUBE_LAYOUT
    action_dim = 24
    #: Weight of the orientation error ``||e||`` (rad) in the reward.
    orientation_weight = 7.0
    #: Penalty of a drop.
    drop_penalty = 1000.0
    #: A cube whose centre is below this height (m, world z) has dropped: 0.1 m below the
    #: centre's height at rest in the palm (0.24 m).
    drop_height = 0.14

    def __init__(self, *, success_threshold: float = 0.25, **keys):
        super().__init__(**keys)
        self.success_threshold = check_in_interval(
            "success_threshold",
            success_threshold,
            0.0,
            math.inf,
            open_low=True,
            expected="a positive angle (rad)",
        )

    def orientation_error(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``||e||``, the wrapped roll-pitch-yaw error to the goal (rad), shape ``[*B]``."""
        rpy = self.layout.get(next_observation, "cube_rpy")
        goal = self.layout.get(next_observation, "goal_rpy")
        return torch.linalg.vector_norm(wrapped_angle_difference(rpy, goal), dim=-1)

    def dropped(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Whether the cube centre is below :attr:`drop_height`, bool of shape ``[*B]``."""
        return self.layout.get(next_observation, "cube_position")[..., 2] < self.drop_height

    def _compute(
        self, next_observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Table 2's cube reward of ``next_observation`` ``[*B, 43]``; a drop terminates."""
        error = self.orientation_error(next_observation)
        dropped = self.dropped(next_observation)
        reward = -self.orientation_weight * error - self.drop_penalty * dropped.to(error.dtype)
        return reward, dropped

    def success(self, next_observation: torch.Tensor) -> torch.Tensor:
        """No drop and ``||e|| <`` :attr:`success_threshold`, bool of shape ``[*B]``."""
        error = self.orientation_error(next_observation)
        return (error < self.success_threshold) & ~self.dropped(next_observation)

    def episode_measures(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> dict[str, float]:
        """``original_score`` (see :class:`TaskReward`) and whether the goal was ever reached.

        - ``"goal_reached"``: ``1.0`` if any observation of the episode met the per-step
          :meth:`success` rule (within the band, before any drop), else ``0.0``. An episode
          that reached its goal and then lost it (a drop, or a cube turned on past the band)
          counts here but not in the episode's success, which asks for the last step.

        Args:
            next_observations (Tensor): shape ``[T, 43]``, ``T >= 1``.
            terminated (Tensor): bool, shape ``[T]`` or ``[T, 1]``.

        Returns:
            dict[str, float]: ``original_score`` and ``goal_reached``.

        Examples:
            >>> import torch
            >>> observations = torch.zeros(3, 43)
            >>> observations[:, 26] = torch.tensor([0.24, 0.24, 0.03])  # dropped at the end
            >>> observations[:, 42] = 1.0  # the goal: yaw 1 rad,
            >>> observations[:, 29] = torch.tensor([0.0, 1.0, 1.0])  # reached at step 2
            >>> terminated = torch.tensor([False, False, True])
            >>> CubeReward().episode_measures(observations, terminated)["goal_reached"]
            1.0
        """
        return {
            **super().episode_measures(next_observations, terminated),  # checks the inputs
            "goal_reached": float(self.success(next_observations).any()),
        }

    def episode_goal(self, next_observations: torch.Tensor) -> str:
        """The name in :data:`CUBE_GOALS` of the episode's ``goal_rpy`` (its first step's);
        a goal not among them is named by its angles in degrees, e.g. ``"rpy(30,0,0)"``.

        Examples:
            >>> import math, torch
            >>> observations = torch.zeros(4, 43)
            >>> observations[:, 40] = math.pi / 4  # goal roll 45 degrees
            >>> CubeReward().episode_goal(observations)
            'up_45'
            >>> observations[:, 40] = math.pi / 6
            >>> CubeReward().episode_goal(observations)
            'rpy(30,0,0)'
        """
        goal = self.layout.get(next_observations[0], "goal_rpy")
        for name, angles in CUBE_GOALS.items():
            if torch.allclose(goal, goal.new_tensor(angles), atol=1e-4):
                return name
        return "rpy({})".format(",".join(f"{math.degrees(a):.0f}" for a in goal.tolist()))

    def score(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The original code's score ``-||e||`` (rad), shape ``[*B]``.

        The original code did not wrap ``e`` (nor did its reward); here ``e`` is wrapped as in
        the reward, so that a cube at its goal scores 0 whichever way its angles were reached.
        """
        return -self.orientation_error(next_observation)


# ---- handwriting ----

#: Observation of the handwriting task (48 values, ``docs/tasks.md``): the hand's joint angles
#: (rad) in ``HAND_JOINTS`` order; the pencil tip's writing point (m, paper frame: ``x, y`` from
#: the paper's centre, ``z`` its height above the paper's surface); the pencil's axis (unit
#: vector from tip to top, world frame); the tip's linear velocity (m/s) and the pencil's
#: angular velocity (rad/s), world frame; the target (m, paper ``x, y``) the reward compares
#: the tip with; the next 5 stroke points (m, paper ``x, y``, flattened in order).
HANDWRITING_LAYOUT = ObservationLayout(
    [
        ("hand_qpos", 24),
        ("tip_position", 3),
        ("pencil_axis", 3),
        ("tip_velocity", 3),
        ("pencil_angular_velocity", 3),
        ("target", 2),
        ("upcoming_targets", 10),
    ]
)


class HandwritingReward(TaskReward):
    """Handwriting reward (paper, Table 2): the pencil tip follows the stroke on the paper.

    With ``p`` the tip's writing point (paper frame, ``p_z`` its height above the paper), ``g``
    the target and ``u`` the pencil's axis (unit, tip to top):

    ``r = -100 ||p_xy - g|| - 20 |p_z| - 10 * 1(forward tipping > 0)``

    where the forward tipping is ``u . f`` with ``f`` = :attr:`forward_direction`, a horizontal unit
    vector: the pencil rests leaning 30 degrees towards ``-f`` (world ``-x`` and ``+y``, onto
    the index finger), and tips forward when its axis passes vertical towards ``f``, away from
    the finger that supports it. The pencil has dropped (it left the
    grasp) when its axis is more than 60 degrees from vertical (``u_z <`` :attr:`drop_axis_z`),
    its tip is off the
    paper (``|p_x|`` or ``|p_y|`` over :attr:`paper_half_side`) or more than
    :attr:`drop_height` above it; a drop sets ``terminated`` (Table 2 has no drop penalty).
    A step succeeds when ``||p_xy - g|| <`` :attr:`success_distance` and the tip touches the
    paper (``|p_z| <`` :attr:`success_height`); an episode succeeds when it has no drop, its
    mean tracking error is below :attr:`success_distance` and its mean ``|p_z|`` below
    :attr:`success_height`. The original code has no handwriting task, so there is no
    :meth:`score`; :meth:`episode_measures` reports the two means the episode rule compares.

    Keyword Args:
        observation_key, action_key, reward_key, terminated_key (NestedKey): as in
            :class:`TaskReward`.

    Examples:
        >>> import torch
        >>> reward = HandwritingReward()
        >>> tip, axis = (reward.layout.slice(name) for name in ("tip_position", "pencil_axis"))
        >>> observation = torch.zeros(3, reward.layout.dim)
        >>> observation[:, axis] = torch.tensor([-0.433, 0.25, 0.866])  # the resting lean
        >>> observation[0, tip] = torch.tensor([0.0, 0.0, 0.001])  # 1 mm above the paper
        >>> observation[1, tip] = torch.tensor([0.01, 0.0, 0.0])  # 1 cm from the target
        >>> observation[2, axis] = torch.tensor([0.433, -0.25, 0.866])  # tipped forward
        >>> r, terminated = reward.compute(observation, torch.zeros(3, reward.action_dim))
        >>> r
        tensor([ -0.0200,  -1.0000, -10.0000])
        >>> terminated
        tensor([False, False, False])
        >>> reward.success(observation)
        tensor([ True, False,  True])
    """

    layout = HANDWRITING_LAYOUT
    action_dim = 24
    #: Weight of the tip-to-target distance (m) in the reward.
    distance_weight = 100.0
    #: Weight of the tip's height above the paper (m) in the reward.
    height_weight = 20.0
    #: Penalty of a forward-tipping pencil.
    tipping_penalty = 10.0
    #: The horizontal unit vector (world frame) of forward tipping, ``(cos, sin)(-30 deg)``: the
    #: opposite of the pencil's resting lean, which is towards the thumb (``-x``) and the
    #: fingertips (``+y``).
    forward_direction = (0.8660254037844386, -0.5, 0.0)
    #: A pencil whose axis has a vertical component under this (60 degrees from vertical) has
    #: dropped.
    drop_axis_z = 0.5
    #: Half the side (m) of the square paper: a tip outside it has dropped.
    paper_half_side = 0.1
    #: A tip more than this far above the paper (m) has dropped.
    drop_height = 0.05
    #: Tracking distance (m) under which a step succeeds (and the episode's mean must lie).
    success_distance = 0.01
    #: Tip height (m) under which the tip touches the paper.
    success_height = 0.003
    #: Number of stroke points after the target in the observation.
    preview_steps = 5

    def tracking_error(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``||p_xy - g||`` (m), shape ``[*B]``."""
        tip_xy = self.layout.get(next_observation, "tip_position")[..., :2]
        target = self.layout.get(next_observation, "target")
        return torch.linalg.vector_norm(tip_xy - target, dim=-1)

    def tip_height(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``|p_z|``, the tip's distance from the paper's surface (m), shape ``[*B]``."""
        return self.layout.get(next_observation, "tip_position")[..., 2].abs()

    def forward_tipping(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``u . f``, the pencil axis' lean towards :attr:`forward_direction`, shape ``[*B]``."""
        axis = self.layout.get(next_observation, "pencil_axis")
        forward_x, forward_y, forward_z = self.forward_direction
        return axis[..., 0] * forward_x + axis[..., 1] * forward_y + axis[..., 2] * forward_z

    def dropped(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Whether the pencil left the grasp (see the class docstring), bool of shape ``[*B]``."""
        axis = self.layout.get(next_observation, "pencil_axis")
        tip = self.layout.get(next_observation, "tip_position")
        fallen = axis[..., 2] < self.drop_axis_z
        off_paper = (tip[..., :2].abs() > self.paper_half_side).any(-1)
        lifted = tip[..., 2] > self.drop_height
        return fallen | off_paper | lifted

    def _compute(
        self, next_observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Table 2's handwriting reward of ``next_observation`` ``[*B, 48]``; a drop terminates."""
        error = self.tracking_error(next_observation)
        tipping = (self.forward_tipping(next_observation) > 0).to(error.dtype)
        reward = (
            -self.distance_weight * error
            - self.height_weight * self.tip_height(next_observation)
            - self.tipping_penalty * tipping
        )
        return reward, self.dropped(next_observation)

    def success(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Tip within :attr:`success_distance` of the target and touching the paper, ``[*B]``."""
        on_paper = self.tip_height(next_observation) < self.success_height
        return (self.tracking_error(next_observation) < self.success_distance) & on_paper

    def episode_success(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> torch.Tensor:
        """No drop, mean tracking error under :attr:`success_distance` and mean ``|p_z|`` under
        :attr:`success_height`: the tip followed the stroke on the paper.

        Args:
            next_observations (Tensor): shape ``[*B, T, 48]``.
            terminated (Tensor): bool, shape ``[*B, T]`` or ``[*B, T, 1]``.

        Returns:
            Tensor: bool, shape ``[*B]``.
        """
        terminated = terminated.reshape(next_observations.shape[:-1])
        tracking_error, tip_height = self.episode_means(next_observations)
        followed = tracking_error < self.success_distance
        on_paper = tip_height < self.success_height
        return followed & on_paper & ~terminated.any(-1)

    def episode_means(self, next_observations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Means over the steps of :meth:`tracking_error` and :meth:`tip_height` (m), each
        ``[*B]`` for ``next_observations`` ``[*B, T, 48]``.

        Examples:
            >>> import torch
            >>> reward = HandwritingReward()
            >>> observations = torch.zeros(3, 2, reward.layout.dim)
            >>> tip = reward.layout.slice("tip_position")
            >>> observations[..., tip] = torch.tensor([0.0, 0.0, 0.004])  # 4 mm over the paper
            >>> tracking_error, tip_height = reward.episode_means(observations)
            >>> tip_height
            tensor([0.0040, 0.0040, 0.0040])
        """
        return (
            self.tracking_error(next_observations).mean(-1),
            self.tip_height(next_observations).mean(-1),
        )

    def episode_measures(
        self, next_observations: torch.Tensor, terminated: torch.Tensor
    ) -> dict[str, float]:
        """The means that :meth:`episode_success` compares with its thresholds, in metres.

        - ``"tracking_error"``: the mean of :meth:`tracking_error` over the observations;
        - ``"tip_height"``: the mean of :meth:`tip_height` over them.

        Holding the pencil still at its rest point gives a tracking error of about 1.19 cm on
        the fixed stroke (``docs/tasks.md``). The training loop passes the reset observation
        too (its target is the rest point): in a 100-step episode it is one row of 101.

        Args:
            next_observations (Tensor): shape ``[T, 48]`` with ``T >= 1``.
            terminated (Tensor): bool, shape ``[T]`` or ``[T, 1]``.

        Returns:
            dict[str, float]: ``tracking_error`` and ``tip_height`` (m).

        Examples:
            >>> import torch
            >>> reward = HandwritingReward()
            >>> observations = torch.zeros(2, reward.layout.dim)
            >>> observations[:, reward.layout.slice("tip_position")] = torch.tensor(
            ...     [[0.01, 0.0, 0.002], [0.03, 0.0, 0.0]]
            ... )
            >>> measures = reward.episode_measures(observations, torch.zeros(2, dtype=bool))
            >>> {name: round(value, 4) for name, value in measures.items()}
            {'tracking_error': 0.02, 'tip_height': 0.001}
        """
        self._episode_terminated(next_observations, terminated)
        tracking_error, tip_height = self.episode_means(next_observations)
        return {"tracking_error": float(tracking_error), "tip_height": float(tip_height)}
