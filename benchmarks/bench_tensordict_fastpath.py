"""evrl's fast path for ``TensorDict.from_any`` on a tensor (``evrl/_tensordict_fastpath.py``) against tensordict's
own function (the reference), alternating in one run: the call alone and the BRP policy's forward on a batch of 8
courses (timed), then how many calls the trainer's PPO update of one 2048-step rollout and one batched step of the
composed BRP env (drone courses, render, events, eVAE encoder, CatFrames) under the policy make (counted), and the
time the fast path saves on them (calls x the per-call difference). A whole update or env rollout is not timed
here: on this host they move by 10-30% between two runs, more than the saving.

Run: python benchmarks/bench_tensordict_fastpath.py [--repeats 3] [--env-steps 64] [--threads 1]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _ppo_update import time_update
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import CatFrames, Compose, ExcludeTransform, TransformedEnv
from torchrl.objectives.value import GAE

from evrl import _tensordict_fastpath
from evrl.envs import make_drone_env
from evrl.modules import EventVAE
from evrl.rl.config import PPOConfig, RepresentationConfig
from evrl.rl.ppo import make_loss, make_optimizer
from evrl.rl.representations import REPRESENTATIONS
from evrl.transforms import EventEncoder, EventSimulator


def brp_env(num_envs: int) -> TransformedEnv:
    torch.manual_seed(0)
    encoder = EventEncoder(EventVAE(sensor_size=(64, 64)).encoder_module())
    env = TransformedEnv(make_drone_env(course="poles", control_hz=200, num_envs=num_envs),
                         Compose(EventSimulator(0.2), encoder,
                                 CatFrames(N=3, dim=-1, in_keys=["latent"], out_keys=["observation"]),
                                 ExcludeTransform("events", "pixels", "latent")))
    env.set_seed(0)
    return env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="alternating pairs of each measurement")
    ap.add_argument("--env-steps", type=int, default=64, help="batched steps of 8 courses counted")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    env = brp_env(8)
    obs_dim = env.observation_spec["observation"].shape[-1]
    # the policy and value MLPs ppo_brp.py builds for BRP-full
    actor, critic = REPRESENTATIONS["full"].make_models(RepresentationConfig(), env.observation_spec, env.action_spec)
    with torch.no_grad():
        env.rollout(5, actor)
    obs = TensorDict(observation=torch.randn(8, obs_dim), batch_size=[8])
    n = 2048
    rollout = TensorDict({"observation": torch.randn(n, obs_dim),
                          "action": torch.randint(0, 3, (n,)), "action_log_prob": torch.full((n,), -1.1),
                          ("next", "observation"): torch.randn(n, obs_dim),
                          ("next", "reward"): torch.randn(n, 1), ("next", "done"): torch.zeros(n, 1, dtype=bool),
                          ("next", "terminated"): torch.zeros(n, 1, dtype=bool)}, [n])
    cfg = PPOConfig()
    loss = make_loss(cfg, actor, critic)
    opt = make_optimizer(cfg, loss)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)
    x = torch.zeros(3)

    def call() -> float:
        t0 = time.perf_counter()
        for _ in range(10_000):
            TensorDict.from_any(x)
        return (time.perf_counter() - t0) / 10_000 * 1e6

    def policy() -> float:
        with torch.no_grad():
            t0 = time.perf_counter()
            for _ in range(2_000):
                actor(obs.clone(False))
        return (time.perf_counter() - t0) / 2_000 * 1e6

    def calls(fn) -> int:
        """How many times ``fn`` calls ``from_any`` (counted through tensordict's own function)."""
        count = [0]
        with _tensordict_fastpath.disabled():
            own = TensorDictBase.__dict__["from_any"]

            def counted(cls, obj, *a, **k):
                count[0] += 1
                return own.__func__(cls, obj, *a, **k)

            TensorDictBase.from_any = classmethod(counted)
            try:
                fn()
            finally:
                TensorDictBase.from_any = own
        return count[0]

    timed = []
    for name, fn in (("TensorDict.from_any(tensor)", call), ("policy forward, 8 courses", policy)):
        fn()  # warm-up
        fast, ref = [], []
        for r in range(args.repeats):  # alternating, each first in turn
            for first in ((True, False) if r % 2 == 0 else (False, True)):
                if first:
                    fast.append(fn())
                else:
                    with _tensordict_fastpath.disabled():
                        ref.append(fn())
        timed.append((name, min(fast), min(ref)))
    saved_us = timed[0][2] - timed[0][1]
    print(f"{'timed (us, best of ' + str(args.repeats) + ')':<44} {'evrl (fast path)':>17} {'tensordict':>12} "
          f"{'ratio':>7}")
    print("-" * 84)
    for name, a, b in timed:
        print(f"{name:<44} {a:>17.4g} {b:>12.4g} {b / a:>6.2f}x")

    def one_update() -> None:
        time_update(actor, loss, opt, gae, rollout, 64, 8, cfg.max_grad_norm)

    def env_rollout() -> None:
        with torch.no_grad():
            env.rollout(args.env_steps, actor, break_when_any_done=False)

    per_update, per_env = calls(one_update), calls(env_rollout) / args.env_steps
    print(f"\n{'counted':<44} {'calls':>10} {'saved by the fast path':>24}")
    print("-" * 84)
    print(f"{'PPO update, 2048 steps x 8 epochs of 64':<44} {per_update:>10} {per_update * saved_us / 1e3:>20.1f} ms")
    print(f"{'one batched step of 8 courses, under the policy':<44} {per_env:>10.2f} "
          f"{per_env * saved_us:>20.1f} us")
    print(f"(torch threads {args.threads}; a default ppo_brp.py rollout: one update and 256 batched steps, so "
          f"~{(per_update * saved_us / 1e3 + 256 * per_env * saved_us / 1e3):.0f} ms saved per rollout, "
          f"{245 * (per_update * saved_us + 256 * per_env * saved_us) / 1e6:.0f} s over the run's 245 rollouts)")


if __name__ == "__main__":
    main()
