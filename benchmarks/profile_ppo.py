"""Where a BRP PPO step's time goes: render, env (physics + bookkeeping), events, encoder, PPO update.

Run: python benchmarks/profile_ppo.py [--steps 256] [--num-envs 8] [--minibatch 64] [--evae PATH]

Times the pieces of the composed env with timers around each transform (the real env and transforms,
stepping a random policy; ``--num-envs`` courses in one DroneBatchEnv as ppo_brp.py steps them, in a SerialEnv of
single-course envs for the reference, ``--steps`` batched steps), then one PPO update pass (GAE + 8 epochs of
``--minibatch``, 64 as in ppo_brp.py, each minibatch step as the trainer's: KL check, loss, backward, gradient
clipping, Adam) on the collected frames, and prints a table of ms per env step and the share of each part: evrl's
paths (the eVAE's table kernel, the simulator's numba step, the batched env, ppo_brp.py's loss module and
optimiser) beside the reference paths (``backend="dense"`` for the context network, ``backend="torch"`` for the
simulator, a ``SerialEnv``, TorchRL's functional ClipPPOLoss with the per-tensor Adam, tensordict's own
``TensorDict.from_any`` without evrl's fast path for tensors), measured in the same run.
"""
from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _ppo_update import time_update
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import CatFrames, Compose, ExcludeTransform, SerialEnv, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from evrl import _tensordict_fastpath
from evrl.envs import make_drone_env
from evrl.modules import EventVAE
from evrl.rl.config import PPOConfig
from evrl.rl.ppo import make_loss, make_optimizer
from evrl.transforms import EventEncoder, EventSimulator

TIMES: dict[str, float] = defaultdict(float)


def timed(name, fn):
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        out = fn(*a, **k)
        TIMES[name] += time.perf_counter() - t0
        return out
    return wrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--evae", default=None, help="an eVAE checkpoint (default: random paper-sized weights)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--minibatch", type=int, default=64, help="PPO minibatch size (ppo_brp.py: 64)")
    ap.add_argument("--num-envs", type=int, default=8, help="courses stepped together, as ppo_brp.py")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    runs = {"evrl": profile(args, False)}
    with _tensordict_fastpath.disabled():
        runs["reference"] = profile(args, True)
    print(f"{'part':<40} {'evrl ms/step':>12} {'share':>6} | {'reference ms/step':>17} {'share':>6} | {'ratio':>6}")
    print("-" * 96)
    ours, ref = runs["evrl"], runs["reference"]
    for name in ours["parts"]:
        a, b = ours["parts"][name], ref["parts"][name]
        print(f"{name:<40} {a:>12.3f} {a / ours['total']:>6.1%} | {b:>17.3f} {b / ref['total']:>6.1%} | {b / a:>5.1f}x")
    print("-" * 96)
    print(f"{'total':<40} {ours['total']:>12.3f} {'':>6} | {ref['total']:>17.3f} {'':>6} | "
          f"{ref['total'] / ours['total']:>5.1f}x")
    print(f"env steps/s end to end: evrl {1e3 / ours['total']:.0f}, reference {1e3 / ref['total']:.0f} "
          f"({ours['steps']} steps each; torch threads {args.threads}; reference: context backend='dense', "
          f"simulator backend='torch', SerialEnv, functional ClipPPOLoss + per-tensor Adam, tensordict's from_any)")


def profile(args, reference: bool) -> dict:
    """ms per env step of each part, for evrl's paths or (``reference``) the reference ones."""
    TIMES.clear()
    torch.manual_seed(0)
    sim = EventSimulator(0.2, backend="torch" if reference else "auto")
    enc = EventEncoder.from_checkpoint(args.evae) if args.evae else EventEncoder(EventVAE(sensor_size=(64, 64)).encoder_module())
    enc.module.module.vae.context.backend = "dense" if reference else "auto"
    def hook(g):
        g._renderer.render = timed("render (MuJoCo, 64x64)", g._renderer.render)
        g._forward = timed("physics + collisions", g._forward)

    def course():
        e = make_drone_env(course="poles", control_hz=200)
        hook(e.gym_env)
        return e

    if args.num_envs == 1:
        base = course()
    elif reference:  # one TorchRL env per course, batched by SerialEnv
        base = SerialEnv(args.num_envs, course)
    else:  # the courses in one batched env, as evrl's env factory builds them
        base = make_drone_env(course="poles", control_hz=200, num_envs=args.num_envs)
        for g in base.gym_envs:
            hook(g)
    sim._call = timed("events (EventSimulator)", sim._call)
    enc._call = timed("encoder (eVAE, 1024-wide)", enc._call)
    env = TransformedEnv(base, Compose(sim, enc, CatFrames(N=3, dim=-1, in_keys=["latent"], out_keys=["observation"]),
                                       ExcludeTransform("events", "pixels", "latent")))
    env.set_seed(0)
    actor = ProbabilisticActor(TensorDictModule(MLP(in_features=24, out_features=3, num_cells=[64, 64],
                                                    activation_class=nn.Tanh), ["observation"], ["logits"]),
                               in_keys=["logits"], spec=env.action_spec,
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    critic = ValueOperator(MLP(in_features=24, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh),
                           in_keys=["observation"])
    with torch.no_grad():
        env.rollout(5, actor)
        TIMES.clear()
        t0 = time.perf_counter()
        data = env.rollout(args.steps, actor, break_when_any_done=False)
    total_env = time.perf_counter() - t0
    n = data.numel()

    adv = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)
    ppo_cfg = PPOConfig(minibatch_size=args.minibatch)
    if reference:  # TorchRL's defaults: a functional loss module, the per-tensor Adam
        loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01, critic_coeff=0.5,
                           loss_critic_type="smooth_l1", normalize_advantage=True)
        opt = torch.optim.Adam(loss.parameters(), lr=ppo_cfg.lr)
    else:  # what ppo_brp.py's trainer builds
        loss = make_loss(ppo_cfg, actor, critic)
        opt = make_optimizer(ppo_cfg, loss)
    # the trainer's minibatch step, 8 epochs: KL check, loss, backward, clipped gradients, Adam
    update = time_update(actor, loss, opt, adv, data, args.minibatch, 8, ppo_cfg.max_grad_norm)

    parts = dict(TIMES)
    parts["TorchRL env + transforms bookkeeping"] = total_env - sum(parts.values())
    parts[f"PPO update (GAE + 8 epochs, mb {args.minibatch})"] = update
    return {"parts": {k: v / n * 1e3 for k, v in parts.items()}, "total": (total_env + update) / n * 1e3, "steps": n}


if __name__ == "__main__":
    main()
