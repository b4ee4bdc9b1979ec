"""The MuJoCo simulator as a world model: the ground truth that bounds every task from above.

:class:`SimulatorDynamics` plays the learned ensemble's part in the planners
(:class:`~pddm_torchrl.planners.base.PlannerBase`, with ``model_state_key``) but advances the
candidates through the task's own MuJoCo model with :func:`mujoco.rollout`, so planning with
it measures what the planner, the reward and the task allow when the model is perfect.

Design:

- **State.** An observation does not determine the physics (contacts, free-body quaternions,
  actuator states), so the env carries the full state in a private entry, written by the
  :class:`PhysicsState` transform at reset and after every step: ``mj_getState`` with
  ``mjSTATE_INTEGRATION`` (time, ``qpos``, ``qvel``, activations, warm start, controls,
  applied forces, mocap poses, ...) followed by the task's step count (which indexes the
  time-varying goals), one float64 vector ``[S]``.
- **One control step.** The targets are the task's own mapping,
  :meth:`~pddm_torchrl.tasks.base.PDDMTask.control_from_action`, at each row's joint
  positions at the start of the step (the rate limit included); the goal markers move as the
  task's :meth:`~pddm_torchrl.tasks.base.PDDMTask.update_goal` sets them for the next step;
  all rows are then rolled through the task's physics substeps by one
  :meth:`mujoco.rollout.Rollout.rollout` call (its thread pool, one ``MjData`` a thread),
  the controls held, exactly as ``dm_control`` steps the env. A call of the model is one
  control step, so the planner recomputes the targets from each new state, as the env does.
- **Observation.** Each row's next state is loaded into a scratch copy of the task's physics
  and observed by the task's own :meth:`~pddm_torchrl.tasks.base.PDDMTask.flat_observation`
  at the next step count (so baoding's targets and the handwriting stroke advance). A goal
  drawn once per episode (the valve's angle, the cube's orientation) is not physics: it is
  copied from the current observation (the task's ``episode_goal_fields``).
- **Warm start.** ``mujoco.rollout`` does not return the constraint solver's warm start, so
  a predicted state keeps the one it started from. A step from an env's state is thus the
  env's step (the tests: next observations equal to ``1e-6``); the later steps of a plan
  start the solver from a stale guess, which moves their states by about ``1e-6``.

Rewards and terminations come from the task's reward module, in the planner, as for the
learned model.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from mujoco import rollout as mujoco_rollout
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, Transform
from torchrl.envs.libs.dm_control import DMControlWrapper

from pddm_torchrl.envs import dm_control_env, task_module
from pddm_torchrl.tasks.base import PDDMTask
from pddm_torchrl.validation import check_positive_int

#: The MuJoCo state components carried by :class:`PhysicsState` (before the step count).
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION.value
#: The components ``mujoco.rollout`` takes as its initial state and returns.
_PHYSICS_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
#: The components ``mujoco.rollout`` takes as controls (held over the substeps).
_CONTROL_SPEC = mujoco.mjtState.mjSTATE_USER.value
_WARMSTART_SPEC = mujoco.mjtState.mjSTATE_WARMSTART.value
#: The default private key of the physics state.
PHYSICS_STATE_KEY = "_physics_state"


def state_indices(model: mujoco.MjModel, spec: int) -> np.ndarray:
    """Positions, in a ``mjSTATE_INTEGRATION`` state vector, of the components in ``spec``.

    ``mj_getState`` lays the components out in the order of their bits, so these positions
    are fixed by the model's sizes.

    Examples:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string(
        ...     "<mujoco><worldbody><body><freejoint/><geom size='1'/></body></worldbody>"
        ...     "</mujoco>"
        ... )
        >>> state_indices(model, mujoco.mjtState.mjSTATE_QPOS.value)  # after the time
        array([1, 2, 3, 4, 5, 6, 7])
    """
    indices, offset = [], 0
    for bit in range(mujoco.mjtState.mjNSTATE.value):
        component = 1 << bit
        size = mujoco.mj_stateSize(model, component) if component & STATE_SPEC else 0
        if component & spec:
            indices.append(np.arange(offset, offset + size))
        offset += size
    return np.concatenate(indices)


def physics_state(environment) -> np.ndarray:
    """The state of a PDDM dm_control environment that :class:`SimulatorDynamics` advances.

    Args:
        environment (dm_control.rl.control.Environment): a task's environment (``load()``).

    Returns:
        np.ndarray: float64, shape ``[S]``: ``mj_getState(mjSTATE_INTEGRATION)`` then the
        task's step count.
    """
    physics = environment.physics
    model, data = physics.model.ptr, physics.data.ptr
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC) + 1)
    mujoco.mj_getState(model, data, state[:-1], STATE_SPEC)
    state[-1] = environment.task.step_count
    return state


class PhysicsState(Transform):
    """Writes the physics state of the wrapped PDDM task under a private key, ``[S]`` float64.

    Append it to an env of :func:`~pddm_torchrl.envs.make_env` (a
    :class:`~torchrl.envs.TransformedEnv` over a
    :class:`~torchrl.envs.libs.dm_control.DMControlWrapper`); in a
    :class:`~torchrl.envs.SerialEnv` or :class:`~torchrl.envs.ParallelEnv`, append it to each
    sub-env (:func:`with_physics_state`). At reset and after every step it writes
    :func:`physics_state`, read by :class:`SimulatorDynamics`.

    Args:
        out_key (NestedKey): the entry, its last part starting with ``"_"`` (collectors drop
            private entries). Defaults to ``"_physics_state"``.

    Examples:
        >>> from pddm_torchrl.envs import make_env
        >>> env = make_env("valve", seed=0).append_transform(PhysicsState())
        >>> env.reset()["_physics_state"].dtype
        torch.float64
    """

    def __init__(self, out_key: NestedKey = PHYSICS_STATE_KEY):
        super().__init__(in_keys=[], out_keys=[unravel_key(out_key)])

    def _environment(self):
        base = None if self.parent is None else self.parent.base_env
        environment = dm_control_env(self.parent) if isinstance(base, DMControlWrapper) else None
        if environment is None or not isinstance(environment.task, PDDMTask):
            raise TypeError(
                "PhysicsState must be appended to a single env of make_env (a DMControlWrapper "
                f"of a PDDM task), got a parent over {type(base).__name__}; in a batched env, "
                "append it to each sub-env (with_physics_state)."
            )
        return environment

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = torch.as_tensor(physics_state(self._environment()), device=tensordict.device)
        return tensordict.set(self.out_keys[0], state)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        size = physics_state(self._environment()).shape
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, *size),
            dtype=torch.float64,
            device=observation_spec.device,
        )
        return observation_spec


def with_physics_state(env: EnvBase, out_key: NestedKey = PHYSICS_STATE_KEY) -> EnvBase:
    """``env`` (one env of :func:`~pddm_torchrl.envs.make_env`) with :class:`PhysicsState`
    appended; use it in the env factory of a batched env so every sub-env carries its state."""
    return env.append_transform(PhysicsState(out_key))


class SimulatorDynamics(TensorDictModuleBase):
    """The task's MuJoCo simulator as a world model: one control step per call, batched.

    Reads ``observation_key`` ``[*B, D]`` (float32), ``action_key`` ``[*B, A]`` and the physics
    state ``state_key`` ``[*B, S]`` (float64, written by :class:`PhysicsState`); writes
    ``("next", observation_key)`` ``[*B, D]`` (float32, the env's layout) and
    ``("next", state_key)`` ``[*B, S]``. All ``prod(B)`` rows go through one
    ``mujoco.rollout`` call (see the module's docstring for the design). Planners use it with
    ``model_state_key=state_key``. It has no parameters: there is nothing to fit.

    Args:
        task (str): one of :data:`~pddm_torchrl.envs.TASKS`.
        options (dict, optional): the task's options (as for
            :func:`~pddm_torchrl.envs.make_env`): they must be those of the planned env.

    Keyword Args:
        nthread (int): threads of the rollout pool (``0``: the calling thread). Defaults to
            ``1``.
        observation_key (NestedKey): defaults to ``"observation"``.
        action_key (NestedKey): defaults to ``"action"``.
        state_key (NestedKey): defaults to ``"_physics_state"``.

    Examples:
        >>> import torch
        >>> from pddm_torchrl.envs import make_env
        >>> env = with_physics_state(make_env("valve", seed=0))
        >>> data = env.reset()
        >>> data["action"] = torch.zeros(9)
        >>> model = SimulatorDynamics("valve")
        >>> predicted = model(data.clone())["next", "observation"]
        >>> bool(torch.allclose(predicted, env.step(data)["next", "observation"], atol=1e-6))
        True
    """

    def __init__(
        self,
        task: str,
        options: dict | None = None,
        *,
        nthread: int = 1,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        state_key: NestedKey = PHYSICS_STATE_KEY,
    ):
        super().__init__()
        module = task_module(task)
        self.task_name = task
        self.options = dict(options or {})
        if task == "handwriting" and self.options.get("trajectory", "fixed") != "fixed":
            raise ValueError(
                "SimulatorDynamics cannot model handwriting with trajectory="
                f"{self.options['trajectory']!r}: its stroke is drawn per episode and the "
                "observation holds only the next points of it."
            )
        self.nthread = check_positive_int("nthread", nthread, allow_zero=True)
        self.observation_key = unravel_key(observation_key)
        self.action_key = unravel_key(action_key)
        self.state_key = unravel_key(state_key)
        self.in_keys = [self.observation_key, self.action_key, self.state_key]
        self.out_keys = [
            unravel_key(("next", self.observation_key)),
            unravel_key(("next", self.state_key)),
        ]
        self._environment = module.load(**self.options)
        self._environment.reset()
        physics, scratch = self._environment.physics, self._environment.task
        self._model = physics.model.ptr
        self._n_sub_steps = self._environment._n_sub_steps
        layout = scratch.layout
        self._goal_columns = np.concatenate(
            [np.arange(layout.dim)[layout.slice(name)] for name in scratch.episode_goal_fields]
            + [np.zeros(0, dtype=int)]
        )
        self._moving_goal = type(scratch).update_goal is not PDDMTask.update_goal
        self._physics_columns = state_indices(self._model, _PHYSICS_SPEC)
        self._control_columns = state_indices(self._model, _CONTROL_SPEC)
        self._warmstart_columns = state_indices(self._model, _WARMSTART_SPEC)
        qpos = state_indices(self._model, mujoco.mjtState.mjSTATE_QPOS.value)
        self._joint_columns = qpos[scratch.actuator_qpos_indices]
        mocap = mujoco.mjtState.mjSTATE_MOCAP_POS.value | mujoco.mjtState.mjSTATE_MOCAP_QUAT.value
        self._mocap_columns = state_indices(self._model, mocap)
        self.state_dim = mujoco.mj_stateSize(self._model, STATE_SPEC) + 1
        self._pool = None

    def make_env_transform(self) -> PhysicsState:
        """The env transform that writes the state this model reads (append it to each env)."""
        return PhysicsState(self.state_key)

    def _rollout_pool(self):
        # Built on first use: a thread pool does not pickle (collector workers rebuild it).
        if self._pool is None:
            data = [mujoco.MjData(self._model) for _ in range(max(self.nthread, 1))]
            self._pool = (mujoco_rollout.Rollout(nthread=self.nthread), data)
        return self._pool

    def __getstate__(self):
        return {**super().__getstate__(), "_pool": None}

    def _goal_markers(self, states: np.ndarray) -> np.ndarray:
        """The mocap poses ``[R, M]`` of each state row ``[R, S]`` once :meth:`update_goal` has
        moved the goal markers to the row's next step (rows of one step share the poses)."""
        physics, scratch = self._environment.physics, self._environment.task
        markers = states[:, self._mocap_columns]
        positions = physics.data.mocap_pos.size
        for step in np.unique(states[:, -1]):
            rows = states[:, -1] == step
            pose = markers[rows][0]
            physics.data.mocap_pos[:] = pose[:positions].reshape(-1, 3)
            physics.data.mocap_quat[:] = pose[positions:].reshape(-1, 4)
            scratch.step_count = int(step) + 1
            scratch.update_goal(physics)
            markers[rows] = np.concatenate(
                [physics.data.mocap_pos.ravel(), physics.data.mocap_quat.ravel()]
            )
        return markers

    def _observe(self, states: np.ndarray) -> np.ndarray:
        """The task's observation ``[R, D]`` (float64) of each state row ``[R, S]``."""
        physics, scratch = self._environment.physics, self._environment.task
        model, data = physics.model.ptr, physics.data.ptr
        observations = np.empty((len(states), scratch.layout.dim))
        for row, state in enumerate(states):
            mujoco.mj_setState(model, data, state[:-1], STATE_SPEC)
            mujoco.mj_forward(model, data)
            scratch.step_count = int(state[-1])
            observations[row] = scratch.flat_observation(physics)
        return observations

    def step(
        self, observations: np.ndarray, actions: np.ndarray, states: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One control step of ``R`` rows on arrays.

        Args:
            observations (np.ndarray): the current observations, ``[R, D]``.
            actions (np.ndarray): ``[R, A]``.
            states (np.ndarray): float64 physics states, ``[R, S]``.

        Returns:
            next observations (float64, ``[R, D]``) and next states (``[R, S]``).
        """
        scratch = self._environment.task
        targets = scratch.control_from_action(actions, states[:, self._joint_columns])
        next_states = states.copy()
        next_states[:, -1] += 1
        if self._moving_goal:
            next_states[:, self._mocap_columns] = self._goal_markers(states)
        controls = next_states[:, self._control_columns]
        controls[:, : targets.shape[-1]] = targets  # ctrl leads the mjSTATE_USER components
        pool, data = self._rollout_pool()
        trajectory, _ = pool.rollout(
            self._model,
            data,
            states[:, self._physics_columns],
            controls[:, None, :],
            control_spec=_CONTROL_SPEC,
            nstep=self._n_sub_steps,
            initial_warmstart=states[:, self._warmstart_columns],
        )
        next_states[:, self._physics_columns] = trajectory[:, -1]
        next_states[:, self._control_columns] = controls
        next_observations = self._observe(next_states)
        next_observations[:, self._goal_columns] = observations[:, self._goal_columns]
        return next_observations, next_states

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.state_key, None)
        if state is None:
            raise KeyError(
                f"SimulatorDynamics needs the physics state under {self.state_key!r}: append "
                "PhysicsState to the env (with_physics_state) and give the planner "
                f"model_state_key={self.state_key!r}."
            )
        observation = tensordict.get(self.observation_key)
        action = tensordict.get(self.action_key)
        batch = action.shape[:-1]
        if state.shape != (*batch, self.state_dim):
            raise ValueError(
                f"The physics state {self.state_key!r} must have shape "
                f"{(*batch, self.state_dim)} (the action's batch, then the state size of task "
                f"{self.task_name!r}), got {tuple(state.shape)}."
            )
        observations = observation.expand(*batch, observation.shape[-1]).reshape(
            -1, observation.shape[-1]
        )
        next_observations, next_states = self.step(
            observations.cpu().double().numpy(),
            action.reshape(-1, action.shape[-1]).cpu().double().numpy(),
            state.reshape(-1, self.state_dim).cpu().numpy(),
        )
        device = action.device
        tensordict.set(
            self.out_keys[0],
            torch.as_tensor(next_observations, dtype=observation.dtype, device=device).reshape(
                *batch, -1
            ),
        )
        tensordict.set(
            self.out_keys[1],
            torch.as_tensor(next_states, device=device).reshape(*batch, self.state_dim),
        )
        return tensordict
