"""Planned collection on a Ray cluster (``collector=ray``).

:func:`make_ray_collector` joins a running Ray cluster (``address: auto`` or
``ray://<head>:10001``) or starts a local one, and returns a :class:`RayPlannerCollector`:
torchrl's :class:`~torchrl.collectors.distributed.RayCollector` with one
:class:`~torchrl.collectors.Collector` per Ray actor, synchronous (each batch holds one
sub-batch of every worker), whose :meth:`~RayPlannerCollector.update_policy_weights_` puts
the driver planner's parameters *and* buffers (the normalizer statistics) into the object
store once and has every worker copy them. torchrl's default weight sync for Ray
(``RayWeightSyncScheme``, a gloo process group with a fixed 60 s timeout on an address taken
from the host name) is not used.
"""

from __future__ import annotations

import functools
import random
import sys

import numpy as np
import ray
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.collectors.distributed import RayCollector
from torchrl.weight_update import NoWeightSyncScheme

#: ``total_frames`` of an endless collector: torchrl 0.15's RayCollector yields nothing for
#: ``-1`` (its loop runs while ``collected_frames < total_frames``).
ENDLESS = sys.maxsize


class WorkerCollector(Collector):
    """The :class:`~torchrl.collectors.Collector` each Ray actor runs.

    :meth:`set_seed` also seeds the actor's global RNGs, which the planner's noise draws
    from, as :class:`~torchrl.collectors.MultiSyncCollector` does in its workers (a plain
    ``Collector`` seeds its envs only). Its repr is one line: Ray prefixes every line a worker
    logs with it (the Collector's own spans its envs and policy, dozens of lines).
    """

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed ``torch``, ``numpy`` and ``random`` with ``seed``, then the envs; return the
        envs' last seed."""
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)
        return super().set_seed(seed, static_seed=static_seed)

    def __repr__(self) -> str:
        return f"WorkerCollector(worker={self.worker_idx})"


def merge_workers(batch: TensorDictBase, num_workers: int) -> TensorDictBase:
    """Join the stacked per-worker sub-batches ``[W, E, ...]`` of a synchronous batch into
    ``[W * E, ...]``, the layout of one collector over all envs, and make the trajectory ids
    unique across workers (``id * W + worker``: each worker numbers its own from 0).

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({("collector", "traj_ids"): torch.tensor([[[0, 0]], [[0, 0]]])},
        ...                    batch_size=[2, 1, 2])
        >>> merged = merge_workers(batch, 2)
        >>> merged.batch_size, merged["collector", "traj_ids"].tolist()
        (torch.Size([2, 2]), [[0, 0], [1, 1]])
    """
    ids = batch["collector", "traj_ids"]
    worker = torch.arange(num_workers).view(num_workers, *(1,) * (ids.ndim - 1))
    batch["collector", "traj_ids"] = ids * num_workers + worker
    return batch.flatten(0, 1)


class RayPlannerCollector(RayCollector):
    """An endless, synchronous :class:`~torchrl.collectors.distributed.RayCollector` of
    ``num_workers`` remote :class:`~torchrl.collectors.Collector` actors, each running its
    own copy of ``policy`` on its own ``create_env_fn()``.

    A batch of ``frames_per_batch`` transitions joins ``frames_per_batch // num_workers`` from
    every worker (:func:`merge_workers`). The workers start with the weights ``policy`` had
    when pickled; :meth:`update_policy_weights_` pushes the driver
    policy's parameters and buffers to every worker through the object store;
    :meth:`worker_weights` reads the workers' copies back. ``set_seed(seed)`` seeds the
    workers in turn, each its envs and its RNGs (:class:`WorkerCollector`) from its own seed.
    :meth:`shutdown` kills the actors and, when ``owns_ray``, shuts down the Ray runtime this
    process started.

    Args:
        create_env_fn (callable): builds one worker's (batched) env, in the worker.
        policy (TensorDictModuleBase): the driver's policy; pickled into every worker.
        num_workers (int): remote collectors (Ray actors).
        frames_per_batch (int): transitions per batch, a multiple of ``num_workers``.
        remote_config (dict): Ray actor options of each worker (``num_cpus``, ``num_gpus``,
            ``memory``, ``resources``, ``runtime_env``...).
        owns_ray (bool): whether :meth:`shutdown` also shuts Ray down.
        **kwargs: other :class:`~torchrl.collectors.distributed.RayCollector` arguments
            (``reset_at_each_iter``, ``collector_kwargs`` for the workers' collectors...).

    Examples:
        >>> import functools
        >>> from omegaconf import OmegaConf
        >>> from pddm_torchrl.loop import make_agent, make_batched_env
        >>> cfg = OmegaConf.create({"model": {"ensemble_size": 3, "hidden_sizes": [16, 16],
        ...                                   "learn_variance": False},
        ...                         "planner": {"name": "mppi", "horizon": 3, "num_samples": 16}})
        >>> _, model, planner = make_agent(cfg, "valve", {})  # doctest: +SKIP
        >>> # one env per worker, each with the planner's warm start
        >>> env_fn = functools.partial(  # doctest: +SKIP
        ...     make_batched_env, "valve", {}, 1, 5, "serial", planner.make_tensordict_primer)
        >>> owns_ray = start_ray(num_cpus=2)  # doctest: +SKIP
        >>> collector = RayPlannerCollector(  # doctest: +SKIP
        ...     env_fn, planner, num_workers=2, frames_per_batch=10,
        ...     remote_config={"num_cpus": 1}, owns_ray=owns_ray, reset_at_each_iter=True,
        ...     collector_kwargs={"auto_register_policy_transforms": False})
        >>> collector.update_policy_weights_()  # after every fit of model  # doctest: +SKIP
        >>> next(iter(collector)).batch_size  # doctest: +SKIP
        torch.Size([2, 5])
        >>> collector.shutdown()  # and Ray, which start_ray started  # doctest: +SKIP
    """

    def __init__(
        self,
        create_env_fn,
        policy: TensorDictModuleBase,
        *,
        num_workers: int,
        frames_per_batch: int,
        remote_config: dict,
        owns_ray: bool,
        **kwargs,
    ):
        self.owns_ray = owns_ray
        super().__init__(
            create_env_fn,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=ENDLESS,
            collector_class=WorkerCollector,
            num_collectors=num_workers,
            sync=True,
            remote_configs=dict(remote_config),
            weight_sync_schemes={"policy": NoWeightSyncScheme()},
            postproc=functools.partial(merge_workers, num_workers=num_workers),
            **kwargs,
        )
        self._weight_sync_initialized = True  # the pickled policy: nothing to connect

    def update_policy_weights_(self, policy_or_weights=None, **kwargs) -> None:
        """Copy the driver policy's parameters and buffers (or the given module's or
        tensordict's) into every worker's policy: one ``ray.put``, then one call per worker,
        all awaited. Extra keyword arguments are refused (no per-worker or per-model
        updates)."""
        if kwargs:
            raise TypeError(f"unsupported arguments: {sorted(kwargs)}")
        source = self.policy if policy_or_weights is None else policy_or_weights
        weights = source if isinstance(source, TensorDictBase) else TensorDict.from_module(source)
        reference = ray.put(weights.data)
        self.map_fn("update_policy_weights_", [(reference,)] * self.num_collectors)

    def worker_weights(self) -> list[TensorDictBase]:
        """The parameters and buffers of the policy each worker collects with, read back from
        the workers (the keys of ``TensorDict.from_module(policy)`` on the driver)."""
        policies = self.get_distant_attr("_wrapped_policy")
        return [TensorDict.from_module(policy).data for policy in policies]

    def shutdown(self, timeout: float | None = None, shutdown_ray: bool | None = None) -> None:
        """Kill the workers; shut Ray down too if this process started it (or if
        ``shutdown_ray``)."""
        super().shutdown(timeout=timeout, shutdown_ray=False)
        if self.owns_ray if shutdown_ray is None else shutdown_ray:
            ray.shutdown()


def start_ray(address: str | None = None, num_cpus: int | None = None, **init_kwargs) -> bool:
    """Connect this process to Ray; return whether it started the runtime (and so should
    shut it down).

    Nothing is done when Ray is already initialized (a Hydra ray-launcher job, a caller's
    own ``ray.init``). ``address=None`` starts a local cluster of ``num_cpus`` CPUs (all
    when ``None``); ``"auto"`` joins the cluster that ``ray start`` runs on this machine;
    ``"ray://<head>:10001"`` connects through Ray Client. ``init_kwargs`` go to
    :func:`ray.init` (``runtime_env``, ``namespace``...).

    Examples:
        >>> owns = start_ray(num_cpus=2)  # doctest: +SKIP
        >>> ray.cluster_resources()["CPU"]  # doctest: +SKIP
        2.0
        >>> ray.shutdown() if owns else None  # doctest: +SKIP
    """
    if ray.is_initialized():
        return False
    if address is None:
        init_kwargs["num_cpus"] = num_cpus
    elif num_cpus is not None:
        raise ValueError(
            f"collector.num_cpus ({num_cpus}) sizes a local cluster only: set it to null "
            f"with collector.address={address!r} (the cluster's nodes bring their own CPUs)."
        )
    ray.init(address=address, include_dashboard=False, **init_kwargs)
    return True


def make_ray_collector(
    cfg: DictConfig, env_fn, policy, frames_per_batch: int, **kwargs
) -> RayPlannerCollector:
    """The :class:`RayPlannerCollector` of ``conf/collector/ray.yaml``.

    ``cfg`` holds ``num_workers``, ``address``, ``num_cpus``, ``init`` (more
    :func:`ray.init` arguments) and ``remote_config`` (each worker's Ray actor options);
    ``env_fn`` builds one worker's envs; ``kwargs`` go to the collector. Ray is started (or
    joined) here, after the sizes are checked.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.create({"num_workers": 2, "address": None, "num_cpus": 2,
        ...                         "init": {}, "remote_config": {"num_cpus": 1}})
        >>> make_ray_collector(cfg, None, None, frames_per_batch=15)
        Traceback (most recent call last):
        ...
        ValueError: frames per batch (15) must be a multiple of collector.num_workers (2).
    """
    if frames_per_batch % cfg.num_workers:
        raise ValueError(
            f"frames per batch ({frames_per_batch}) must be a multiple of "
            f"collector.num_workers ({cfg.num_workers})."
        )
    init = OmegaConf.to_container(cfg.init, resolve=True) if cfg.init else {}
    owns_ray = start_ray(cfg.address, cfg.num_cpus, **init)
    try:
        return RayPlannerCollector(
            env_fn,
            policy,
            num_workers=cfg.num_workers,
            frames_per_batch=frames_per_batch,
            remote_config=OmegaConf.to_container(cfg.remote_config, resolve=True),
            owns_ray=owns_ray,
            **kwargs,
        )
    except BaseException:
        if owns_ray:
            ray.shutdown()
        raise
