"""Handwriting (paper, Section 5 and Table 2): the 24-DoF Adroit hand writes with a pencil.

The scene (:mod:`~pddm_torchrl.tasks.handwriting_scene`) holds the palm-down Adroit hand
pinching a pencil above a sheet of paper; the pencil's tip must follow a target stroke across
the paper, one stroke point per control step. The reward is
:class:`~pddm_torchrl.rewards.HandwritingReward`; dropping the pencil ends the episode. The
observation's positions are in the scene's paper frame.
"""

from __future__ import annotations

import math

import numpy as np
from dm_control.rl import control

from pddm_torchrl.rewards import HandwritingReward
from pddm_torchrl.tasks.adroit import HAND_JOINTS, MAX_JOINT_SPEED
from pddm_torchrl.tasks.base import PDDMTask, make_control_environment, physics_from_spec
from pddm_torchrl.tasks.handwriting_scene import (
    PAPER_CENTRE,
    PAPER_TOP,
    handwriting_scene_spec,
    settled_state,
    tip_position,
    tip_velocities,
)
from pddm_torchrl.validation import check_choice

#: Control timestep (s) of Table 2.
CONTROL_TIMESTEP = 0.1
#: Control steps per stroke: the stroke is periodic, one period per 100-step episode (Table 1).
STROKE_STEPS = 100
#: Target points shown after the current one in the observation (``upcoming_targets``).
PREVIEW_STEPS = HandwritingReward.preview_steps
#: The fixed stroke: a figure of eight (lemniscate of Gerono) of these half-widths (m) across
#: (``x``) and along (``y``) the hand, drawn once per period from the pencil's rest point.
FIGURE_EIGHT_HALF_WIDTHS = (0.015, 0.01)
#: Random strokes: harmonics of the period used, and the largest distance (m) from the start
#: point, drawn per episode from ``U(RANDOM_MIN_RADIUS, RANDOM_MAX_RADIUS)``.
RANDOM_HARMONICS = 3
RANDOM_MIN_RADIUS, RANDOM_MAX_RADIUS = 0.01, 0.02
#: The ``trajectory`` option's values.
TRAJECTORIES = ("fixed", "random")


def figure_eight(steps: np.ndarray) -> np.ndarray:
    """The fixed stroke's offsets (m, paper ``x, y``) from its start, shape ``[*steps.shape, 2]``.

    A lemniscate of Gerono, one loop per :data:`STROKE_STEPS` steps, starting (and ending) at
    the crossing point: ``(a sin(phi), b sin(2 phi))`` with ``phi = 2 pi step / 100`` and the
    half-widths ``(a, b)`` of :data:`FIGURE_EIGHT_HALF_WIDTHS`.

    Examples:
        >>> figure_eight(np.array([0, 25, 100])).round(3)
        array([[ 0.   ,  0.   ],
               [ 0.015,  0.   ],
               [-0.   , -0.   ]])
    """
    phase = 2.0 * math.pi * np.asarray(steps, dtype=np.float64) / STROKE_STEPS
    half_x, half_y = FIGURE_EIGHT_HALF_WIDTHS
    return np.stack([half_x * np.sin(phase), half_y * np.sin(2.0 * phase)], axis=-1)


def random_stroke_coefficients(random: np.random.RandomState) -> np.ndarray:
    """Fourier coefficients of a random smooth closed stroke, shape ``[RANDOM_HARMONICS, 2, 2]``.

    Harmonic ``h`` (1-based) gets cosine and sine coefficient vectors drawn from
    ``N(0, 1 / h^2)`` (higher harmonics are weaker, so strokes are smooth); the stroke is then
    scaled so that its farthest point lies ``U(0.01, 0.02)`` m from its start. Row ``[h - 1]``
    holds ``[cosine_xy, sine_xy]``; see :func:`fourier_stroke`.
    """
    scales = 1.0 / np.arange(1, RANDOM_HARMONICS + 1)
    coefficients = random.normal(size=(RANDOM_HARMONICS, 2, 2)) * scales[:, None, None]
    farthest = np.linalg.norm(fourier_stroke(coefficients, np.arange(STROKE_STEPS)), axis=-1).max()
    radius = random.uniform(RANDOM_MIN_RADIUS, RANDOM_MAX_RADIUS)
    return coefficients * (radius / max(farthest, 1e-9))


def fourier_stroke(coefficients: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """A closed stroke's offsets (m) from its start, shape ``[*steps.shape, 2]``.

    ``sum_h c_h (cos(h phi) - 1) + s_h sin(h phi)`` with ``phi = 2 pi step / 100``: periodic
    in the step with period :data:`STROKE_STEPS`, and ``0`` at step 0.

    Args:
        coefficients (np.ndarray): ``[H, 2, 2]``, row ``h - 1`` holding ``[c_h, s_h]``.
        steps (np.ndarray): integer control steps, any shape.

    Examples:
        >>> coefficients = np.zeros((1, 2, 2))
        >>> coefficients[0, 1] = (0.01, 0.0)  # one sine along x
        >>> fourier_stroke(coefficients, np.array([0, 25])).round(3)
        array([[0.  , 0.  ],
               [0.01, 0.  ]])
    """
    harmonics = np.arange(1, coefficients.shape[0] + 1)
    phase = 2.0 * math.pi * np.asarray(steps, dtype=np.float64)[..., None] / STROKE_STEPS
    cosines = np.cos(harmonics * phase)[..., None] - 1.0
    sines = np.sin(harmonics * phase)[..., None]
    return (cosines * coefficients[:, 0] + sines * coefficients[:, 1]).sum(-2)


class Handwriting(PDDMTask):
    """Make the pencil's tip follow a stroke on the paper (observation 48, action 24).

    Every episode starts from the same rest state (the settled grasp, tip on the paper). The
    stroke starts at the tip's rest point and has :data:`STROKE_STEPS` points, one per control
    step, repeated periodically for longer episodes: the figure of eight of
    :func:`figure_eight` (``trajectory="fixed"``) or a random smooth closed stroke drawn from
    ``self.random`` at every reset (``trajectory="random"``, :func:`random_stroke_coefficients`).
    The observation after step ``t`` holds stroke point ``t`` (the reward's target) and the
    :data:`PREVIEW_STEPS` points after it.

    Args:
        rest_qpos (np.ndarray): the rest state of
            :func:`~pddm_torchrl.tasks.handwriting_scene.settled_state`, shape ``[nq]``.
        start_xy (np.ndarray): the tip's rest point (m, paper frame), shape ``[2]``.
        trajectory (str): ``"fixed"`` or ``"random"``. Defaults to ``"fixed"``.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Keyword Args:
        max_joint_speed (float or None): the targets' rate limit (rad/s, see
            :class:`~pddm_torchrl.tasks.base.PDDMTask`); ``None`` (the default) sets none.

    Examples:
        >>> import numpy as np
        >>> env = load(trajectory="fixed", random=0)
        >>> observation = env.reset().observation
        >>> bool(np.allclose(observation["target"], observation["tip_position"][:2], atol=1e-3))
        True
        >>> observation = env.step(np.zeros(24)).observation
        >>> bool(np.allclose(observation["target"], env.task.stroke[1]))
        True
    """

    def __init__(
        self,
        rest_qpos: np.ndarray,
        start_xy: np.ndarray,
        trajectory: str = "fixed",
        random=None,
        *,
        max_joint_speed: float | None = None,
    ):
        check_choice("trajectory", trajectory, TRAJECTORIES)
        super().__init__(HandwritingReward(), random=random, max_joint_speed=max_joint_speed)
        self.rest_qpos = np.array(rest_qpos, dtype=np.float64)
        self.start_xy = np.array(start_xy, dtype=np.float64)
        self.trajectory = trajectory
        self.stroke = self.start_xy + figure_eight(np.arange(STROKE_STEPS))

    def stroke_points(self, first: int, count: int) -> np.ndarray:
        """Stroke points ``first`` to ``first + count - 1`` (m, paper frame), ``[count, 2]``."""
        return self.stroke[np.arange(first, first + count) % STROKE_STEPS]

    def sample_episode(self, physics) -> None:
        """The rest state, and the episode's stroke (random strokes drawn from ``self.random``)."""
        physics.data.qpos[:] = self.rest_qpos
        physics.data.qvel[:] = 0.0
        if self.trajectory == "random":
            offsets = fourier_stroke(
                random_stroke_coefficients(self.random), np.arange(STROKE_STEPS)
            )
            self.stroke = self.start_xy + offsets

    def update_goal(self, physics) -> None:
        """Move the target marker to stroke point :attr:`step_count`."""
        target = self.stroke_points(self.step_count, 1)[0] + PAPER_CENTRE
        physics.named.data.mocap_pos["target"] = (*target, PAPER_TOP)

    def observation_pieces(self, physics) -> list[np.ndarray]:
        """Hand qpos (24), tip (3), pencil axis (3), tip and angular velocities (3 + 3), the
        target (2) and the next :data:`PREVIEW_STEPS` stroke points (10)."""
        tip_velocity, angular_velocity = tip_velocities(physics)
        axis = physics.named.data.xmat["pencil"].reshape(3, 3)[:, 2]
        return [
            physics.named.data.qpos[list(HAND_JOINTS)],
            tip_position(physics),
            axis,
            tip_velocity,
            angular_velocity,
            self.stroke_points(self.step_count, 1),
            self.stroke_points(self.step_count + 1, PREVIEW_STEPS),
        ]


def load(
    *, trajectory: str = "fixed", max_joint_speed: float | None = MAX_JOINT_SPEED, random=None
) -> control.Environment:
    """The handwriting dm_control environment (control timestep 0.1 s, Table 2).

    Keyword Args:
        trajectory (str): ``"fixed"`` (the figure of eight, the paper's variant (a)) or
            ``"random"`` (a new random smooth stroke every episode, variant (b)'s training
            task). Defaults to ``"fixed"``.
        max_joint_speed (float or None): every control step keeps each joint's position
            target within ``max_joint_speed * 0.1`` rad of the joint (rad/s, a positive finite
            number). Defaults to 3, the hand's bound in the original code's cube and Baoding
            tasks (0.3 rad per step); ``None`` switches the limit off.
        random (int, np.random.RandomState or None): seed or random state of the episodes.

    Examples:
        >>> env = load(trajectory="random", random=0)
        >>> env.control_timestep()
        0.1
        >>> sum(v.size for v in env.reset().observation.values())
        48
    """
    check_choice("trajectory", trajectory, TRAJECTORIES)
    physics = physics_from_spec(handwriting_scene_spec())
    rest_qpos = settled_state(physics)
    task = Handwriting(
        rest_qpos,
        tip_position(physics)[:2],
        trajectory=trajectory,
        random=random,
        max_joint_speed=max_joint_speed,
    )
    return make_control_environment(physics, task, CONTROL_TIMESTEP)


#: The reward module of this task.
REWARD = HandwritingReward
