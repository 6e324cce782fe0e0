"""The image baselines' PPO update (EIP, RGB): one NatureCNN shared by the policy and the value head (evrl's
default, Stable-Baselines3 CnnPolicy's) against a CNN each (the reference: ``representation.shared_cnn=false``),
and evrl's channels-last filters against the same shared model with plain NCHW filters (the reference layout).

Run: python benchmarks/bench_image_ppo.py [--steps 64] [--num-envs 8] [--threads 1] [--representations eip rgb]

Collects ``--steps`` batched steps of ``--num-envs`` real courses with the representation's env (EnvFactory, as
ppo_brp.py builds it) and a random-weight policy, then times what ppo_brp.py's trainer does with a rollout: GAE
and 8 epochs of minibatch steps (KL check, loss, backward, gradient clipping, Adam; 64 frames each), with
ppo_brp.py's loss module and optimiser for both networks. Prints ms per frame of the env and of the update, the
update's ratios, and the env steps/s end to end that those give.
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _ppo_update import time_update
from torchrl.objectives.value import GAE

from evrl.modules.cnn import NatureCNN
from evrl.rl.config import EnvConfig, PPOConfig, RepresentationConfig
from evrl.rl.env_factory import EnvFactory
from evrl.rl.ppo import make_loss, make_optimizer
from evrl.rl.representations import REPRESENTATIONS


def update_ms_per_frame(rep_cfg: RepresentationConfig, data, env, epochs: int, nchw: bool = False) -> float:
    """ms per frame of the trainer's update (GAE + ``epochs`` epochs of minibatch steps) on ``data``; ``nchw``:
    with the CNN's filters in the plain NCHW layout instead of evrl's channels-last."""
    torch.manual_seed(0)
    actor, critic = REPRESENTATIONS[rep_cfg.name].make_models(rep_cfg, env.observation_spec, env.action_spec)
    for cnn in {m for net in (actor, critic) for m in net.modules() if isinstance(m, NatureCNN)} if nchw else ():
        cnn.conv.to(memory_format=torch.contiguous_format)
    p = PPOConfig()
    with torch.no_grad():
        actor(data[:1].clone())  # materialise
    loss, gae = make_loss(p, actor, critic), GAE(gamma=p.gamma, lmbda=p.gae_lambda, value_network=critic,
                                                  average_gae=False)
    seconds = time_update(actor, loss, make_optimizer(p, loss), gae, data.clone(), p.minibatch_size, epochs,
                          p.max_grad_norm)
    return seconds / data.numel() * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=64, help="batched env steps collected")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (ppo_brp.py runs side by side: 1)")
    ap.add_argument("--epochs", type=int, default=PPOConfig().epochs)
    ap.add_argument("--representations", nargs="+", default=["eip", "rgb"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{'representation':<15} {'env ms/frame':>12} | {'update ms/frame: shared':>23} {'NCHW filters':>12} "
          f"{'ratio':>6} {'a CNN each':>11} {'ratio':>6} | {'steps/s: shared':>15} {'NCHW':>6} {'a CNN each':>11}")
    print("-" * 132)
    for name in args.representations:
        rep_cfg = RepresentationConfig(name=name)
        env = EnvFactory(EnvConfig(num_envs=args.num_envs), rep_cfg).make("train", seed=0, num_envs=args.num_envs)
        actor, _ = REPRESENTATIONS[name].make_models(rep_cfg, env.observation_spec, env.action_spec)
        with torch.no_grad():
            env.rollout(2, actor)
            t0 = time.perf_counter()
            data = env.rollout(args.steps, actor, break_when_any_done=False)
        env_ms = (time.perf_counter() - t0) / data.numel() * 1e3
        data = data.reshape(-1)
        shared = update_ms_per_frame(rep_cfg, data, env, args.epochs)
        nchw = update_ms_per_frame(rep_cfg, data, env, args.epochs, nchw=True)
        separate = update_ms_per_frame(RepresentationConfig(name=name, shared_cnn=False), data, env, args.epochs)
        env.close()
        print(f"{name:<15} {env_ms:>12.2f} | {shared:>23.2f} {nchw:>12.2f} {nchw / shared:>5.2f}x {separate:>11.2f} "
              f"{separate / shared:>5.2f}x | {1e3 / (env_ms + shared):>15.1f} {1e3 / (env_ms + nchw):>6.1f} "
              f"{1e3 / (env_ms + separate):>11.1f}")
    print(f"({args.num_envs} envs x {args.steps} steps; torch threads {args.threads}; {args.epochs} epochs, minibatch "
          f"{PPOConfig().minibatch_size}; no KL stop: every epoch runs)")


if __name__ == "__main__":
    main()
