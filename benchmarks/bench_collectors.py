"""Collection throughput: env steps/s of BRP's whole observation pipeline through TorchRL's collectors.

Run: python benchmarks/bench_collectors.py [--frames 4096] [--workers 1 2 4] [--ray]

Each row collects ``--frames`` env steps (after one warm-up rollout, so process and actor start-up are not
counted) with the training envs of ``ppo_brp.py``'s default run: poles at 200 Hz, 64x64 camera, EventSimulator,
the shipped eVAE's encoder, the three latest latents and the lane offset, an untrained policy. The reference is
TorchRL's ``Collector`` in this process (``collector=single``) with the same number of courses; the other rows
are ``MultiSyncCollector`` / ``MultiAsyncCollector`` with 1, 2 and 4 spawned workers of ``--envs-per-worker``
courses each, one intra-op thread per worker (``collector.worker_threads``), and with ``--ray`` the
``RayCollector`` on a local Ray instance. The ratio is against the reference.
"""
from __future__ import annotations

import argparse
import functools
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import torch

from evrl.rl import REPRESENTATIONS, EnvFactory, evae_payload
from evrl.rl.collectors import make_collector
from evrl.rl.config import CollectorConfig, EnvConfig, EVAEConfig, RepresentationConfig
from evrl.rl.shipped_evae import find_shipped_evae


def steps_per_s(kind: str, workers: int, envs: int, frames: int, make_env, actor) -> tuple[float, int]:
    """Env steps/s of ``frames`` steps after one warm-up rollout; returns (rate, frames collected)."""
    per_batch = workers * envs * 32 if kind in ("multi_sync", "ray") else envs * 32
    total = per_batch * (1 + max(1, frames // per_batch))
    # a local Ray instance with a logical CPU per actor (more actors than cores share them, as the processes do)
    cfg = CollectorConfig(kind=kind, workers=workers, ray_num_cpus=max(os.cpu_count() or 1, workers))
    collector = make_collector(cfg, make_env, actor, seed=0, num_envs=envs, frames_per_batch=per_batch,
                               total_frames=total)
    n, t0 = 0, None
    try:
        for i, data in enumerate(collector):
            if i == 0:  # warm-up: workers started, envs built, first frames rendered
                t0 = time.perf_counter()
                continue
            n += data.numel()
    finally:
        collector.shutdown()
    return n / (time.perf_counter() - t0), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=4096, help="env steps timed per row")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--envs-per-worker", type=int, default=4)
    ap.add_argument("--ray", action="store_true", help="also RayCollector (pip install -e '.[ray]')")
    args = ap.parse_args()
    torch.set_num_threads(1)

    env_cfg, rep_cfg = EnvConfig(num_envs=args.envs_per_worker), RepresentationConfig(name="full")
    evae = evae_payload(find_shipped_evae(EVAEConfig(), require=True))  # the default run's eVAE
    factory = EnvFactory(env_cfg, rep_cfg, evae)
    probe = factory.make("train", 0, 1)
    actor, _ = REPRESENTATIONS["full"].make_models(rep_cfg, probe.observation_spec, probe.action_spec)
    actor(probe.reset())
    probe.close()
    make_env = functools.partial(factory.make, "train")

    rows = []
    envs = args.envs_per_worker
    for workers in sorted(set([1] + args.workers)):
        # the reference (workers=1 only): the same courses stepped in this process
        kinds = (["single"] if workers == 1 else []) + ["multi_sync", "multi_async"] + (["ray"] if args.ray else [])
        for kind in kinds:
            rate, n = steps_per_s(kind, workers, envs, args.frames, make_env, actor)
            rows.append((kind, workers, workers * envs, rate, n))
            print(f"  {kind} x{workers}: {rate:.0f} env steps/s", flush=True)
    ref = next(r[3] for r in rows if r[0] == "single")
    print(f"{os.cpu_count()} cores; BRP-full training envs (poles, 200 Hz, 64x64, shipped eVAE), "
          f"{args.envs_per_worker} courses per worker, untrained policy\n")
    print("| collector | workers | courses | env steps/s | vs single | timed steps |")
    print("|---|---|---|---|---|---|")
    for kind, workers, courses, rate, n in rows:
        print(f"| {kind} | {workers} | {courses} | {rate:.0f} | {rate / ref:.2f}x | {n} |")


if __name__ == "__main__":
    main()
