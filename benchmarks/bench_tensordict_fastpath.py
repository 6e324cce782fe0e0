"""evrl's fast path for ``TensorDict.from_any`` on a tensor (``evrl/_tensordict_fastpath.py``) against tensordict's
own function (the reference), alternating in one run: the call alone, the BRP policy's forward on a batch of 8
courses, the trainer's PPO update of one 2048-step rollout, and a rollout of the composed BRP env (drone courses,
render, events, eVAE encoder, CatFrames) under the policy.

Run: python benchmarks/bench_tensordict_fastpath.py [--repeats 3] [--env-steps 256] [--threads 1]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _ppo_update import time_update
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import CatFrames, Compose, ExcludeTransform, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives.value import GAE

from evrl import _tensordict_fastpath
from evrl.envs import make_drone_env
from evrl.modules import EventVAE
from evrl.rl.config import PPOConfig
from evrl.rl.ppo import make_loss, make_optimizer
from evrl.transforms import EventEncoder, EventSimulator


def models(obs_dim: int, action_spec):
    actor = ProbabilisticActor(TensorDictModule(MLP(in_features=obs_dim, out_features=3, num_cells=[64, 64],
                                                    activation_class=nn.Tanh), ["observation"], ["logits"]),
                               in_keys=["logits"], spec=action_spec,
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh),
                           in_keys=["observation"])
    return actor, critic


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
    ap.add_argument("--env-steps", type=int, default=256, help="batched steps of 8 courses per env rollout")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    env = brp_env(8)
    obs_dim = env.observation_spec["observation"].shape[-1]
    actor, critic = models(obs_dim, env.action_spec)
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

    def update() -> float:
        return time_update(actor, loss, opt, gae, rollout, 64, 8, cfg.max_grad_norm)

    def env_steps() -> float:
        with torch.no_grad():
            t0 = time.perf_counter()
            env.rollout(args.env_steps, actor, break_when_any_done=False)
        return 8 * args.env_steps / (time.perf_counter() - t0)

    cases = [("TensorDict.from_any(tensor)", "us", call, min), ("policy forward, 8 courses", "us", policy, min),
             ("PPO update, 2048 steps x 8 epochs", "s", update, min),
             ("BRP env rollout", "env steps/s", env_steps, max)]
    rows = []
    for name, unit, fn, best in cases:
        fn()  # warm-up
        fast, ref = [], []
        for r in range(args.repeats):  # alternating, each first in turn
            for first in ((True, False) if r % 2 == 0 else (False, True)):
                if first:
                    fast.append(fn())
                else:
                    with _tensordict_fastpath.disabled():
                        ref.append(fn())
        a, b = best(fast), best(ref)
        rows.append((name, unit, a, b, a / b if unit == "env steps/s" else b / a))
    print(f"{'measurement':<36} {'unit':<12} {'evrl (fast path)':>17} {'tensordict':>12} {'ratio':>7}")
    print("-" * 88)
    for name, unit, a, b, ratio in rows:
        print(f"{name:<36} {unit:<12} {a:>17.4g} {b:>12.4g} {ratio:>6.2f}x")
    print(f"(best of {args.repeats} alternating runs each after a warm-up; torch threads {args.threads}; ratio > 1: "
          f"the fast path is faster)")


if __name__ == "__main__":
    main()
