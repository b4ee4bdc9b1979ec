"""Algorithm 1 glue used by ``recipes/train.py``: builders for the envs, the ensemble, the
planner, the collectors and the replay buffer, and the per-iteration metrics.

Each builder reads one config group (``conf/``) and returns a TorchRL object; the recipe reads
top to bottom as the paper's Algorithm 1.
"""

from __future__ import annotations

import functools
import math
import random
import time

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.collectors.utils import split_trajectories
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from tqdm import tqdm

from pddm_torchrl.envs import control_timestep, make_env, make_reward
from pddm_torchrl.models import EnsembleDynamics, SimulatorDynamics, SymmetryAugmentation
from pddm_torchrl.planners import (
    CEMPlanner,
    FilteredMPPIPlanner,
    PlannerBase,
    RandomShootingPlanner,
)
from pddm_torchrl.policies import RandomWalkPolicy
from pddm_torchrl.rewards import TaskReward

PLANNERS: dict[str, type[PlannerBase]] = {
    "mppi": FilteredMPPIPlanner,
    "cem": CEMPlanner,
    "random_shooting": RandomShootingPlanner,
}
#: Config names of the compute precisions (planner.model_dtype, model.fit_dtype).
COMPUTE_DTYPES = {None: None, "float32": None, "bfloat16": torch.bfloat16, "float16": torch.float16}
ENV_BATCHES = {"serial": SerialEnv, "parallel": ParallelEnv}


def make_batched_env(
    task: str,
    options: dict,
    num_envs: int,
    rollout_length: int,
    env_batch: str = "serial",
    env_transform=None,
) -> EnvBase:
    """``num_envs`` copies of ``make_env(task, max_episode_steps=rollout_length, **options)``
    batched into one env of batch size ``[num_envs]`` (so the planner plans them in one call).

    ``env_transform`` (a callable returning a transform, optional) is appended to each copy,
    e.g. the planner's ``make_tensordict_primer`` (with the simulator model it also writes
    each env's physics state, which only a single env can do).
    """
    if env_batch not in ENV_BATCHES:
        raise ValueError(
            f"collector.env_batch must be one of {sorted(ENV_BATCHES)}, got {env_batch!r}."
        )
    make_one = functools.partial(
        _make_one_env, task, options, rollout_length, env_transform=env_transform
    )
    return ENV_BATCHES[env_batch](num_envs, make_one)


def _make_one_env(task: str, options: dict, rollout_length: int, env_transform=None) -> EnvBase:
    env = make_env(task, max_episode_steps=rollout_length, **options)
    return env if env_transform is None else env.append_transform(env_transform())


def make_model(
    cfg: DictConfig, task: str, observation_dim: int, action_dim: int
) -> EnsembleDynamics:
    """The ensemble of ``cfg.model`` for ``task`` and the given sizes."""
    return EnsembleDynamics(
        observation_dim,
        action_dim,
        ensemble_size=cfg.ensemble_size,
        hidden_sizes=tuple(cfg.hidden_sizes),
        learn_variance=cfg.learn_variance,
        frame=make_frame(cfg.get("frame"), task),
    )


#: The frames ``model.frame`` may name, with the task each belongs to.
FRAMES = {"cube_faces": "cube"}


def make_frame(name: str | None, task: str):
    """The :class:`~pddm_torchrl.models.ensemble.ObservationFrame` named in ``model.frame`` for
    ``task``: ``None``, or ``"cube_faces"`` (cube): every state written in the frame of the
    cube's nearest face (:class:`~pddm_torchrl.tasks.cube.CubeFaceFrame`).

    Raises:
        ValueError: for another name, or one that belongs to another task; the message lists
            the accepted names.

    Examples:
        >>> type(make_frame("cube_faces", "cube")).__name__
        'CubeFaceFrame'
    """
    if name is None:
        return None
    check_task_choice("model.frame", name, task, FRAMES)
    from pddm_torchrl.tasks import cube

    return cube.CubeFaceFrame()


def check_task_choice(key: str, name: str, task: str, owners: dict[str, str]) -> None:
    """Raise a ``ValueError`` naming ``key`` and the accepted values unless ``name`` is one of
    ``owners`` (value name -> the task it belongs to) that belongs to ``task``."""
    accepted = sorted(entry for entry, owner in owners.items() if owner == task)
    if name not in accepted:
        choices = f"null or one of {accepted}" if accepted else "null"
        raise ValueError(f"{key} must be {choices} for task {task!r}, got {name!r}.")


def make_planner(
    cfg: DictConfig, world_model: EnsembleDynamics, reward: TaskReward, action_spec
) -> PlannerBase:
    """The planner named by ``cfg.name`` (mppi, cem, random_shooting) with the other keys of
    ``cfg`` as its arguments."""
    if cfg.name not in PLANNERS:
        raise ValueError(f"planner.name must be one of {sorted(PLANNERS)}, got {cfg.name!r}.")
    options = OmegaConf.to_container(cfg, resolve=True)
    options.pop("name")
    dtype = compute_dtype("planner.model_dtype", options.pop("model_dtype", None))
    return PLANNERS[cfg.name](world_model, reward, action_spec, model_dtype=dtype, **options)


def compute_dtype(key: str, name: str | None) -> torch.dtype | None:
    """The torch dtype of a config's compute precision ``name`` (``None`` means float32)."""
    if name not in COMPUTE_DTYPES:
        raise ValueError(f"{key} must be one of {list(COMPUTE_DTYPES)}, got {name!r}.")
    return COMPUTE_DTYPES[name]


def make_agent(
    cfg: DictConfig, task: str, options: dict
) -> tuple[TaskReward, EnsembleDynamics | SimulatorDynamics, PlannerBase]:
    """The reward, the world model and the planner of a run.

    ``cfg`` holds the run's ``model`` and ``planner`` groups; ``options`` are the task options.
    The world model is the ensemble of ``cfg.model`` (sized from the task's specs), or, with
    ``model.name: simulator`` (``conf/model/simulator.yaml``), the task's MuJoCo simulator
    (:class:`~pddm_torchrl.models.SimulatorDynamics`, nothing to fit), planned with its
    physics state (the planner's primer then also writes it into the env).
    """
    probe = make_env(task, **options)
    reward = make_reward(task)
    planner_cfg = cfg.planner
    if OmegaConf.select(cfg, "model.name", default="ensemble") == "simulator":
        model = SimulatorDynamics(task, options, nthread=cfg.model.nthread)
        planner_cfg = OmegaConf.create(
            {
                **OmegaConf.to_container(cfg.planner, resolve=True),
                "model_state_key": model.state_key,
            }
        )
    else:
        observation_dim = probe.observation_spec["observation"].shape[-1]
        model = make_model(cfg.model, task, observation_dim, probe.action_spec.shape[-1])
    planner = make_planner(planner_cfg, model, reward, probe.action_spec)
    probe.close()
    return reward, model, planner


#: The fit-time augmentations ``model.augment`` may name: the task each belongs to and the
#: symmetries it draws from (baoding's ball swap; :data:`~pddm_torchrl.tasks.cube.QUARTER_TURNS`).
AUGMENTATIONS = {
    "swap_balls": ("baoding", ("swap_balls",)),
    "cube_turns_z": ("cube", ("z+90", "z-90")),
    "cube_turns_zx": ("cube", ("z+90", "z-90", "x+90", "x-90")),
}


def make_augmentation(name: str | None, task: str):
    """The fit-time data augmentation named in ``model.augment`` for ``task``.

    ``None``: none; ``"swap_balls"`` (baoding): the ball swap; ``"cube_turns_z"`` (cube): quarter
    turns of the cube's frame about its ``z`` axis, the 2 goals' axis; ``"cube_turns_zx"``
    (cube): about ``z`` or ``x``, the 8 goals' axes. Each doubles the fitted rows
    (:class:`~pddm_torchrl.models.SymmetryAugmentation`).

    Raises:
        ValueError: for another name, or one that belongs to another task; the message lists
            the accepted names.

    Examples:
        >>> make_augmentation("cube_turns_z", "cube").observation_maps[0].keywords["turn"]
        tensor([0.7071, 0.0000, 0.0000, 0.7071])
    """
    if name is None:
        return None
    owners = {entry: owner for entry, (owner, _) in AUGMENTATIONS.items()}
    check_task_choice("model.augment", name, task, owners)
    from pddm_torchrl.tasks import baoding, cube

    symmetries = {"swap_balls": baoding.swap_balls}
    for turn, quaternion in cube.QUARTER_TURNS.items():
        symmetries[turn] = functools.partial(cube.turn_cube_frame, turn=quaternion)
    return SymmetryAugmentation(*(symmetries[symmetry] for symmetry in AUGMENTATIONS[name][1]))


def make_buffer(capacity: int) -> TensorDictReplayBuffer:
    """The dataset D of Algorithm 1: a replay buffer of transitions in TorchRL's layout."""
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=500)


def make_collector(cfg: DictConfig, env_fn, policy, frames_per_batch: int) -> BaseCollector:
    """An endless collector of batches of ``frames_per_batch`` transitions.

    ``cfg.name``: ``single`` (one in-process :class:`~torchrl.collectors.Collector`),
    ``multi_sync`` (:class:`~torchrl.collectors.MultiSyncCollector` over ``cfg.num_workers``
    processes) or ``ray`` (``cfg.num_workers`` Ray actors on a local or running cluster,
    :func:`pddm_torchrl.distributed.make_ray_collector`). Environments restart at each batch,
    so a batch holds whole rollouts. The envs of ``env_fn`` carry the policy's primer
    themselves (``make_batched_env``'s ``env_transform``), so the collector adds no transform.
    ``update_policy_weights_()`` ships the policy's parameters and buffers to every worker.
    """
    common = dict(
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    if cfg.name == "single":
        return Collector(env_fn, policy, **common)
    if cfg.name == "multi_sync":
        return MultiSyncCollector([env_fn] * cfg.num_workers, policy, **common)
    if cfg.name == "ray":
        try:
            from pddm_torchrl.distributed import make_ray_collector
        except ModuleNotFoundError as error:
            if error.name != "ray":
                raise
            raise ModuleNotFoundError(
                'collector=ray needs the ray extra: pip install -e ".[ray]"', name="ray"
            ) from error
        return make_ray_collector(
            cfg,
            env_fn,
            policy,
            frames_per_batch,
            reset_at_each_iter=True,
            collector_kwargs={"auto_register_policy_transforms": False},
        )
    raise ValueError(f"collector.name must be 'single', 'multi_sync' or 'ray', got {cfg.name!r}.")


class CollectionProgress(TensorDictModuleBase):
    """A policy wrapper that advances a tqdm bar by the number of env steps of each call and
    times the calls.

    :meth:`start` opens a bar for one batch and :meth:`close` ends it, returning the mean
    wall-clock milliseconds of the batch's policy calls (one call plans every env of the batch
    for one step); outside a batch, and in the copies that worker processes of a
    multi-process collector receive (the bar is not pickled), calls are passed through
    silently and :meth:`close` returns ``nan``. The bar is drawn only where stderr is a
    terminal (the timing is kept either way) and is cleared when it ends under another bar.

    Args:
        policy (TensorDictModuleBase): the wrapped policy (its primer and weights are found by
            the collector through this module's submodules).
        desc (str): the bar's label.
    """

    def __init__(self, policy: TensorDictModuleBase, desc: str = "collect"):
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys
        self.desc = desc
        self._bar = None
        self._calls, self._seconds = 0, 0.0

    def start(self, total: int) -> None:
        # disable=None: no bar where stderr is not a terminal (a log file gets no redraws);
        # leave=None: the bar is cleared when it ends below another (the iterations' bar).
        self._bar = tqdm(total=total, desc=self.desc, unit="step", disable=None, leave=None)
        self._calls, self._seconds = 0, 0.0

    def close(self) -> float:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
        return 1000.0 * self._seconds / self._calls if self._calls else math.nan

    def __getstate__(self):
        return {**super().__getstate__(), "_bar": None}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._bar is None:
            return self.policy(tensordict)
        start = time.perf_counter()
        tensordict = self.policy(tensordict)
        self._seconds += time.perf_counter() - start
        self._calls += 1
        self._bar.update(tensordict.numel())
        return tensordict


def seed_iteration(seed: int, iteration: int, collectors=()) -> None:
    """Seed every random source of one iteration from ``(seed, iteration)`` alone.

    ``torch``'s, ``numpy``'s and ``random``'s global RNGs (the fit's initial weights, split and
    minibatch orders; the planners' and the random-walk policy's noise in this process) and the
    envs of each collector (:meth:`~torchrl.collectors.BaseCollector.set_seed`, which also
    seeds the global RNGs of a multi-process collector's workers) each get a seed drawn from
    ``numpy.random.SeedSequence([seed, iteration])``. So an iteration draws the same numbers
    whether the run went through the iterations before it in this process or resumed from a
    checkpoint: a killed-and-resumed run produces the metrics of an uninterrupted one.

    Args:
        seed (int): the run's seed (non-negative).
        iteration (int): the iteration (``0``: the seed data).
        collectors (sequence of collectors): the collectors the iteration draws from, each
            seeded from its own stream.

    Examples:
        >>> seed_iteration(0, 3)
        >>> first = torch.rand(2)
        >>> seed_iteration(0, 3)
        >>> torch.equal(first, torch.rand(2))
        True
    """
    seeds = np.random.SeedSequence([seed, iteration]).generate_state(1 + len(collectors))
    torch.manual_seed(int(seeds[0]))
    np.random.seed(int(seeds[0]))
    random.seed(int(seeds[0]))
    for collector, collector_seed in zip(collectors, seeds[1:], strict=True):
        collector.set_seed(int(collector_seed))


def make_random_collector(
    task: str, options: dict, policy_cfg: DictConfig, rollouts: int, length: int, num_envs: int
) -> Collector:
    """An endless collector of ``rollouts`` random-walk rollouts of ``length`` steps a batch.

    The rollouts run in ``gcd(rollouts, num_envs)`` batched envs (each runs whole rollouts); an
    env whose object drops restarts, so a batch always holds ``rollouts * length``
    transitions. ``policy_cfg`` holds the :class:`~pddm_torchrl.policies.RandomWalkPolicy`
    options (``speed_min``, ``speed_max``, ``hold``).
    """
    env = make_batched_env(task, options, math.gcd(rollouts, num_envs), length)
    policy = RandomWalkPolicy(env.action_spec, **policy_cfg)
    frames = rollouts * length
    return Collector(
        env,
        policy,
        frames_per_batch=frames,
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=True,
    )


def episode_outcomes(batch: TensorDictBase, reward: TaskReward) -> list[dict]:
    """One record per complete episode of a batch, in the order of its trajectories.

    An episode is complete when its last transition is ``done`` (a drop or the time limit).
    Each record holds ``"reward"`` (the return), ``"length"``, ``"success"``
    (``reward.episode_success``), ``"dropped"`` (a termination) and the task's measures
    (``reward.episode_measures``, taken over the episode's observations from its first one on,
    ``docs/tasks.md``), ``"goal"`` where ``reward.episode_goal`` names the episode's goal
    (the cube) and ``"drop"`` where the episode ended in one (``reward.episode_drop``: its step
    and, for baoding, which ball fell and where). :func:`episode_metrics` averages all but the
    goal and the drop; ``recipes/evaluate.py`` also writes them as they are, so two settings
    can be compared episode by episode on the same resets.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pddm_torchrl.rewards import ValveReward
        >>> observation = torch.zeros(3, 21)  # the valve at its goal (angle error 0)
        >>> batch = TensorDict({
        ...     "collector": {"traj_ids": torch.tensor([0, 0, 1])},
        ...     "observation": observation,
        ...     "next": {"observation": observation, "reward": torch.ones(3, 1),
        ...              "done": torch.tensor([[False], [True], [False]]),
        ...              "terminated": torch.zeros(3, 1, dtype=torch.bool)},
        ... }, batch_size=[3])
        >>> episode_outcomes(batch, ValveReward())  # the second episode is cut off: not complete
        [{'reward': 2.0, 'length': 2, 'success': True, 'dropped': False, 'original_score': 0.0}]
    """
    trajectories = split_trajectories(batch.reshape(-1) if batch.ndim > 1 else batch)
    lengths = trajectories["collector", "mask"].sum(-1)
    last = (lengths - 1).clamp_min(0)
    complete = trajectories["next", "done"].squeeze(-1)[torch.arange(len(lengths)), last]
    outcomes = []
    for index in torch.nonzero(complete & (lengths > 0)).flatten().tolist():
        episode = trajectories[index, : int(lengths[index])]
        terminated = episode["next", "terminated"].squeeze(-1)
        observations = torch.cat([episode["observation"][:1], episode["next", "observation"]])
        started = torch.cat([torch.zeros_like(terminated[:1]), terminated])
        goal = reward.episode_goal(observations)
        drop = reward.episode_drop(observations, started)
        outcomes.append(
            {
                "reward": float(episode["next", "reward"].sum()),
                "length": int(lengths[index]),
                "success": bool(reward.episode_success(episode["next", "observation"], terminated)),
                "dropped": bool(terminated.any()),
                **reward.episode_measures(observations, started),
                **({"goal": goal} if goal is not None else {}),
                **({"drop": drop} if drop is not None else {}),
            }
        )
    return outcomes


# The averages of :func:`summarize_episodes` and the record entry each is taken over.
_AVERAGES = {
    "episode_reward": "reward",
    "episode_length": "length",
    "success_rate": "success",
    "drop_rate": "dropped",
}


def summarize_episodes(outcomes: list[dict]) -> dict[str, float]:
    """Average :func:`episode_outcomes`' records: return, length, success rate, drop rate and
    each of the task's measures, then, for a task with named goals, the same split by goal.

    ``episodes/<goal>``, ``success_rate/<goal>``, ``drop_rate/<goal>`` and ``<measure>/<goal>``
    give the episodes of each goal, in goal-name order. Without an episode every average is
    ``nan``.

    Examples:
        >>> outcomes = [
        ...     {"reward": -5.0, "length": 100, "success": True, "dropped": False,
        ...      "goal": "left_90"},
        ...     {"reward": -9.0, "length": 20, "success": False, "dropped": True,
        ...      "goal": "right_90"},
        ... ]
        >>> metrics = summarize_episodes(outcomes)
        >>> metrics["success_rate"], metrics["episode_length"], metrics["drop_rate/right_90"]
        (0.5, 60.0, 1.0)
    """
    if not outcomes:
        return {"episodes": 0, **dict.fromkeys(sorted(_AVERAGES), math.nan)}
    recorded = dict.fromkeys(key for outcome in outcomes for key in outcome)
    names = [name for name in recorded if name not in {*_AVERAGES.values(), "goal", "drop"}]

    def mean(key: str, episodes: list[dict]) -> float:
        return sum(float(episode[key]) for episode in episodes) / len(episodes)

    metrics = {
        "episodes": len(outcomes),
        **{average: mean(key, outcomes) for average, key in _AVERAGES.items()},
        **{name: mean(name, outcomes) for name in names},
    }
    for goal in sorted({o["goal"] for o in outcomes if "goal" in o}):
        episodes = [o for o in outcomes if o.get("goal") == goal]
        metrics[f"episodes/{goal}"] = len(episodes)
        metrics[f"success_rate/{goal}"] = mean("success", episodes)
        metrics[f"drop_rate/{goal}"] = mean("dropped", episodes)
        for name in names:
            metrics[f"{name}/{goal}"] = mean(name, episodes)
    return metrics


def episode_metrics(batch: TensorDictBase, reward: TaskReward) -> dict[str, float]:
    """Return, length, success rate, drop rate and the task's measures of the complete
    episodes in a batch, and for a task with named goals the same split by goal: the averages
    (:func:`summarize_episodes`) of its :func:`episode_outcomes`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pddm_torchrl.rewards import CubeReward
        >>> observation = torch.zeros(4, 43)
        >>> observation[:, 26] = 0.24  # the cube at rest in the palm,
        >>> observation[:, 29] = torch.pi / 2  # turned left 90 degrees
        >>> observation[:2, 42] = torch.pi / 2  # the first episode's goal: left_90 (reached)
        >>> observation[2:, 42] = -torch.pi / 4  # the second's: right_45 (missed)
        >>> batch = TensorDict({
        ...     "collector": {"traj_ids": torch.tensor([0, 0, 1, 1])},
        ...     "observation": observation,
        ...     "next": {"observation": observation, "reward": torch.zeros(4, 1),
        ...              "done": torch.tensor([[False], [True], [False], [True]]),
        ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)},
        ... }, batch_size=[4])
        >>> metrics = episode_metrics(batch, CubeReward())
        >>> metrics["success_rate"], metrics["success_rate/left_90"], metrics["episodes/right_45"]
        (0.5, 1.0, 1)
        >>> metrics["goal_reached/left_90"], metrics["goal_reached/right_45"]
        (1.0, 0.0)
    """
    return summarize_episodes(episode_outcomes(batch, reward))


def evaluate_episodes(
    planner: PlannerBase,
    task: str,
    options: dict,
    *,
    episodes: int,
    episode_length: int,
    seed: int,
    reward: TaskReward,
    video_path=None,
) -> list[dict]:
    """Run ``episodes`` planner episodes of up to ``episode_length`` steps on a fresh env and
    return their :func:`episode_outcomes` (one record an episode, in order;
    :func:`summarize_episodes` averages them).

    With ``video_path``, the first episode is rendered and written there as an mp4.
    """
    from pddm_torchrl.video import write_mp4

    render = video_path is not None
    env = make_env(
        task,
        seed=seed,
        max_episode_steps=episode_length,
        from_pixels=render,
        render_kwargs={"height": 240, "width": 320} if render else None,
        **options,
    ).append_transform(planner.make_tensordict_primer())
    rollouts = []
    for episode in range(episodes):
        rollout = env.rollout(episode_length, planner, break_when_any_done=True)
        if render and episode == 0:
            frames = torch.cat([rollout["pixels"][:1], rollout["next", "pixels"]])
            write_mp4(frames, video_path, fps=1 / control_timestep(env))
        rollouts.append(rollout.exclude("pixels", ("next", "pixels")))
    env.close()
    batch = torch.cat(rollouts)
    batch["collector", "traj_ids"] = torch.cat(
        [torch.full((len(r),), i) for i, r in enumerate(rollouts)]
    )
    return episode_outcomes(batch, reward)


def write_metrics_csv(path, rows: list[dict]) -> None:
    """Write every iteration's metrics to one CSV file (rewritten whole: it is small).

    The columns are those of every row, in order of first appearance; a row without one (an
    iteration that met no episode of a goal, or one written before the column existed) holds
    ``nan`` there.
    """
    import csv

    columns = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=columns, restval="nan")
        writer.writeheader()
        writer.writerows(rows)
