"""Where the training envs step: TorchRL's collectors, in this process, in worker processes or on Ray actors.

``collector.kind`` picks one of TorchRL's own collectors (evrl writes no scheduler of its own):

- ``single``: :class:`~torchrl.collectors.Collector`, the envs in this process. The only kind a checkpoint can
  resume exactly (its envs' mid-episode state is saved, :mod:`evrl.rl.env_state`).
- ``multi_sync`` / ``multi_async``: :class:`~torchrl.collectors.MultiSyncCollector` /
  :class:`~torchrl.collectors.MultiAsyncCollector`, ``collector.workers`` processes started with the *spawn*
  method (each opens its own EGL context; a forked MuJoCo renderer is not safe).
- ``ray``: :class:`~torchrl.collectors.distributed.RayCollector`, ``collector.workers`` Ray actors of one
  :class:`~torchrl.collectors.Collector` each, on a local Ray instance or on the cluster at
  ``collector.ray_address`` (``pip install -e ".[ray]"``).

Each worker builds its ``env.num_envs`` courses with the whole observation pipeline (camera, event simulator,
corruption, encoder), so what crosses a process or the network per env step is the observation (25 floats for
BRP), the action and the reward, and per rollout the policy's weights (``update_policy_weights_``, TorchRL's
weight-sync schemes). Worker ``i`` seeds its envs and its torch RNG with ``seed + 1000 * i``
(:class:`WorkerEnv`), so ``single`` and ``multi_sync`` give the same result for the same seed on one machine;
``multi_async`` and an unsynchronised Ray collection depend on which worker is ready first.

Examples:
    >>> from evrl.rl.collectors import check_collector_batch
    >>> from evrl.rl.config import CollectorConfig
    >>> check_collector_batch(CollectorConfig(kind="multi_sync", workers=2), frames_per_batch=2048, num_envs=8)
    1024
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import torch
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

from evrl.rl.config import CollectorConfig, value

WORKER_SEED_STRIDE = 1000  # worker i's envs and RNG: seed + 1000 * i (seeds 0..999 of runs never collide)


@dataclasses.dataclass
class WorkerEnv:
    """A picklable env constructor for one collector worker: seeds the worker's torch RNG and threads, then builds.

    It runs where the env lives (a spawned process, a Ray actor), so the policy's action sampling there draws
    from ``torch.manual_seed(seed)`` and the worker uses ``threads`` intra-op threads, not the machine's count.

    Args:
        make: the env factory (``functools.partial(EnvFactory.make, "train")`` or any ``(seed, num_envs) -> env``).
        seed: the worker's seed (its envs' and its RNG's).
        num_envs: courses the worker steps together.
        threads: the worker's intra-op threads.
    """

    make: Callable
    seed: int
    num_envs: int
    threads: int = 1

    def __call__(self):
        torch.set_num_threads(self.threads)
        torch.manual_seed(self.seed)
        return self.make(seed=self.seed, num_envs=self.num_envs)


def check_collector_batch(cfg: CollectorConfig, frames_per_batch: int, num_envs: int) -> int:
    """The frames each worker collects per rollout; a ``ValueError`` naming the keys when they do not divide.

    ``multi_sync`` and a synchronised Ray collector split ``ppo.frames_per_batch`` evenly over the workers, and
    each worker's share must be whole steps of its ``env.num_envs`` courses (TorchRL would round it silently).
    """
    kind = value(cfg.kind)
    split = kind == "multi_sync" or (kind == "ray" and cfg.ray_sync)
    share = frames_per_batch // cfg.workers if split else frames_per_batch
    if (split and frames_per_batch % cfg.workers) or share % num_envs:
        raise ValueError(f"ppo.frames_per_batch={frames_per_batch} must split into collector.workers={cfg.workers} "
                         f"{'equal shares ' if split else ''}of whole steps of env.num_envs={num_envs} courses "
                         f"(a multiple of {(cfg.workers if split else 1) * num_envs}).")
    return share


def make_collector(cfg: CollectorConfig, make_env: Callable, policy, *, seed: int, num_envs: int,
                   frames_per_batch: int, total_frames: int, device: str = "cpu"):
    """The training collector ``cfg`` names, over envs ``make_env(seed=..., num_envs=...)``.

    Args:
        cfg: ``collector`` keys (:class:`~evrl.rl.config.CollectorConfig`).
        make_env: a picklable env factory taking ``seed`` and ``num_envs`` (e.g.
            ``functools.partial(EnvFactory.make, "train")``).
        policy: the actor (its weights are copied to the workers and synced by ``update_policy_weights_()``).
        seed: the run's seed (worker ``i``: ``seed + 1000 * i``).
        num_envs: courses per worker.
        frames_per_batch: env steps per rollout, over all workers.
        total_frames: env steps to collect.
        device: where the policy runs and the data is stored.
    """
    kind = value(cfg.kind)
    if kind == "single":  # the envs here; torch's RNG is the run's own (exactly resumable, evrl.rl.env_state)
        return Collector(lambda: make_env(seed=seed, num_envs=num_envs), policy, frames_per_batch=frames_per_batch,
                         total_frames=total_frames, device=device)
    check_collector_batch(cfg, frames_per_batch, num_envs)
    env_fns = [WorkerEnv(make_env, seed + WORKER_SEED_STRIDE * i, num_envs, cfg.worker_threads)
               for i in range(cfg.workers)]
    if kind in ("multi_sync", "multi_async"):
        cls = MultiSyncCollector if kind == "multi_sync" else MultiAsyncCollector
        # spawn, TorchRL's default: every worker opens its own EGL context (a forked renderer is not safe)
        method = torch.multiprocessing.get_start_method(allow_none=True)
        if method not in (None, "spawn"):
            raise RuntimeError(f"collector.kind={kind} needs the 'spawn' start method (each worker opens its own EGL "
                               f"context); this process set {method!r} with multiprocessing.set_start_method.")
        return cls(env_fns, policy, frames_per_batch=frames_per_batch, total_frames=total_frames, device=device,
                   num_sub_threads=cfg.worker_threads)
    from torchrl.collectors.distributed import RayCollector

    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ImportError("collector.kind=ray needs Ray: pip install -e \".[ray]\"") from err
    if cfg.ray_address is None:  # the local instance this run starts: its collector actors at normal priority
        os.environ.setdefault("RAY_worker_niceness", "0")  # (Ray's default, 15, starves them beside the learner)
        check_local_ray_cpus(cfg)
    init = {"address": cfg.ray_address, "num_cpus": cfg.ray_num_cpus if cfg.ray_address is None else None,
            "include_dashboard": False}
    collector = RayCollector(env_fns, policy, collector_class=Collector, frames_per_batch=frames_per_batch,
                             total_frames=total_frames, sync=cfg.ray_sync, ray_init_config=init,
                             remote_configs={"num_cpus": cfg.worker_threads, "memory": 2 * 1024 ** 3},
                             collector_kwargs={"device": device, "storing_device": device},
                             update_after_each_batch=False)
    sync_weights(collector, policy)  # Ray's weight sync starts with the central policy's weights
    return collector


def check_local_ray_cpus(cfg: CollectorConfig, cores: int | None = None) -> int:
    """The CPUs of the local Ray instance ``cfg`` starts; a ``ValueError`` when its actors could not all be placed
    (Ray would leave them pending, and the run would wait for ever).

    Examples:
        >>> check_local_ray_cpus(CollectorConfig(kind="ray", workers=4, ray_num_cpus=4), cores=2)
        4
    """
    cpus = cfg.ray_num_cpus or cores or os.cpu_count() or 1
    need = cfg.workers * cfg.worker_threads
    if need > cpus:
        raise ValueError(f"collector.workers={cfg.workers} Ray actors of collector.worker_threads={cfg.worker_threads} "
                         f"CPU(s) need {need} CPUs; the local Ray instance has {cpus} (collector.ray_num_cpus="
                         f"{cfg.ray_num_cpus}): set collector.ray_num_cpus={need} to share the cores, or use fewer "
                         f"workers.")
    return cpus


def sync_weights(collector, policy) -> None:
    """Send ``policy``'s current weights to where the collector runs it (TorchRL's ``update_policy_weights_``)."""
    if isinstance(collector, Collector):
        collector.update_policy_weights_()  # the same module in this process: nothing to send
    else:
        collector.update_policy_weights_(policy)


def local_envs(collector):
    """The collector's training env when it steps in this process (``single``), else None (workers hold them)."""
    return collector.env if isinstance(collector, Collector) else None
