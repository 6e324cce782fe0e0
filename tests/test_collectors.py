"""The training collectors (evrl.rl.collectors): TorchRL's multi-process collectors and RayCollector, started for
real on this machine (spawned workers with their own EGL contexts; a local Ray instance)."""
from __future__ import annotations

import functools
import importlib.util
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest
import torch

from evrl.rl import REPRESENTATIONS, EnvFactory
from evrl.rl.collectors import (WORKER_SEED_STRIDE, WorkerEnv, check_collector_batch, check_local_ray_cpus,
                                make_collector, sync_weights)
from evrl.rl.config import CollectorConfig, EnvConfig, RepresentationConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
HAS_RAY = importlib.util.find_spec("ray") is not None


def test_a_batch_that_does_not_split_over_the_workers_is_refused():
    assert check_collector_batch(CollectorConfig(kind="multi_sync", workers=2), 64, 8) == 32
    assert check_collector_batch(CollectorConfig(kind="multi_async", workers=3), 64, 8) == 64  # one worker's rollout
    with pytest.raises(ValueError, match=r"ppo.frames_per_batch=40 must split into collector.workers=2 equal shares "
                                         r"of whole steps of env.num_envs=8 courses \(a multiple of 16\)"):
        check_collector_batch(CollectorConfig(kind="multi_sync", workers=2), 40, 8)
    with pytest.raises(ValueError, match=r"collector.workers=2 needs a multi-process collector"):
        CollectorConfig(kind="single", workers=2)
    with pytest.raises(ValueError, match=r"collector.workers must be positive, got 0"):
        CollectorConfig(kind="ray", workers=0)


def test_more_ray_actors_than_the_local_instance_can_place_is_refused():
    # Ray would leave the third and fourth actor pending for ever: a clear error instead
    with pytest.raises(ValueError, match=r"collector.workers=4 Ray actors of collector.worker_threads=1 CPU\(s\) "
                                         r"need 4 CPUs; the local Ray instance has 2"):
        check_local_ray_cpus(CollectorConfig(kind="ray", workers=4, ray_num_cpus=2))
    assert check_local_ray_cpus(CollectorConfig(kind="ray", workers=2), cores=2) == 2


def test_a_worker_env_seeds_the_torch_rng_of_its_process():
    made = []
    fn = WorkerEnv(lambda seed, num_envs: made.append((seed, num_envs)) or torch.rand(3), seed=7, num_envs=2)
    first, second = fn(), fn()
    assert made == [(7, 2), (7, 2)] and torch.equal(first, second)  # the same draws after the same seed


@pytest.fixture(scope="module")
def blind_policy():
    """The blind control's training envs (no events: the cheapest real env) and an untrained policy."""
    rep_cfg = RepresentationConfig(name="none")
    factory = EnvFactory(EnvConfig(num_envs=2), rep_cfg)
    probe = factory.make("train", 0, 1)
    actor, _ = REPRESENTATIONS["none"].make_models(rep_cfg, probe.observation_spec, probe.action_spec)
    actor(probe.reset())
    probe.close()
    return functools.partial(factory.make, "train"), actor


@pytest.mark.slow
def test_multi_sync_workers_fly_their_own_seeds_and_collect_with_the_synced_weights(blind_policy):
    make_env, actor = blind_policy
    collector = make_collector(CollectorConfig(kind="multi_sync", workers=2), make_env, actor, seed=0, num_envs=2,
                               frames_per_batch=32, total_frames=64)
    try:
        batches = iter(collector)
        first = next(batches)
        assert first.batch_size == torch.Size([2, 2, 8])  # workers x courses x steps: 32 frames
        # worker i flies from seed 1000 * i: the two workers' drones start differently
        start = first["observation"][:, :, 0]
        assert not torch.equal(start[0], start[1])
        reference = make_env(seed=WORKER_SEED_STRIDE, num_envs=2).reset()["observation"]
        assert torch.equal(start[1], reference)

        # new weights (a policy that strongly prefers one heading), sent the TorchRL way: the next rollout's log-probs
        # are the new policy's, computed here on the workers' observations
        with torch.no_grad():
            for p in actor.parameters():
                p.mul_(3.0).add_(0.1)
        sync_weights(collector, actor)
        second = next(batches)
        with torch.no_grad():
            here = actor.get_dist(second).log_prob(second["action"])
        assert torch.allclose(second["action_log_prob"], here, atol=1e-5)
        with torch.no_grad():  # (and not the old policy's: the comparison can fail)
            for p in actor.parameters():
                p.sub_(0.1).div_(3.0)
            old = actor.get_dist(second).log_prob(second["action"])
        assert not torch.allclose(second["action_log_prob"], old, atol=1e-3)
    finally:
        collector.shutdown()


TINY_RAY = ["representation=none", "preset=quick", "ppo.total_frames=64", "ppo.frames_per_batch=32",
            "ppo.minibatch_size=32", "ppo.epochs=1", "eval.eval_every=10", "eval.eval_episodes=1",
            "eval.final_eval_episodes=1", "env.num_envs=2", "env.control_hz=50", "representation.obs_norm_steps=32",
            "logger.progress=false", "logger.wandb_mode=disabled", "threads=1", "logger.checkpoint_every=1"]


def _losses(out: pathlib.Path) -> list[tuple[int, float]]:
    """The run's logged PPO loss, (env steps, value) per rollout (TorchRL's CSVLogger)."""
    rows = [line.split(",") for line in (out / "csv" / "ppo_brp" / "scalars" / "loss.csv").read_text().split()]
    return [(int(step), float(v)) for step, v in rows]


def _recipe(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "RAY_USAGE_STATS_ENABLED": "0"}
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "ppo_brp.py"), *args], capture_output=True,
                          text=True, timeout=600, env=env, cwd=ROOT)
    assert proc.returncode == 0, f"{' '.join(args)}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.mark.slow
@pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed (pip install -e \".[ray]\")")
def test_ray_collector_trains_a_tiny_run_on_a_local_ray_instance_and_resumes(tmp_path):
    out = tmp_path / "ray"
    # two Ray collector actors of 2 courses each, on a local Ray instance of 2 CPUs
    _recipe(*TINY_RAY, "collector=ray", "collector.ray_num_cpus=2", f"out={out}")
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["frames"] == 64 and ckpt["config"]["collector"]["kind"] == "ray"
    assert ckpt["collector_state"] is None  # the envs lived in the actors
    assert [s for s, _ in _losses(out)] == [32, 64] and all(math.isfinite(v) for _, v in _losses(out))

    # resumed in this process's own collector (the collector may change on resume; a second Ray start would double
    # the test's time): it takes the whole rollout and goes on from the Ray run's weights and optimiser
    _recipe(f"resume={out / 'checkpoints' / 'last.pt'}", "ppo.total_frames=96", "collector=single")
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads((out / "config.json").read_text())["collector"]["kind"] == "single"
    assert summary["frames"] == 96 and summary["runs"] == 2 and summary["frames_this_run"] == 32
    resumed = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    # the resumed run went on from the first run's optimiser state (Adam's step count: one minibatch per rollout)
    assert [s for s, _ in _losses(out)] == [32, 64, 96] and all(math.isfinite(v) for _, v in _losses(out))
    assert float(resumed["optimizer"]["state"][0]["step"]) == float(ckpt["optimizer"]["state"][0]["step"]) + 1
