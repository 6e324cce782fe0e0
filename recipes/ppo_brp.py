"""Train a bytestream-representation policy (BRP) with PPO: events -> eVAE latents (x3) -> PPO.

    python recipes/ppo_brp.py                          # BRP-full, poles @ 200 Hz, 5e5 env steps (see DEFAULTS)
    python recipes/ppo_brp.py preset=quick             # minutes: a small end-to-end run of every component
    python recipes/ppo_brp.py representation=xy seed=1 # BRP-xy
    python recipes/ppo_brp.py evae=outputs/evae/checkpoints/last.pt   # use a pretrained eVAE
    python recipes/ppo_brp.py resume=outputs/ppo_brp/checkpoints/last.pt  # continue a stopped run, its config

Method: (1) the drone flies the training course; an EventSimulator turns its camera frames into events;
(2) a frozen eVAE encoder (pretrained first with recipes/train_evae.py when none is given, and cached)
maps each control step's events to an 8-d latent, and torchrl's CatFrames stacks the three latest into
24 values, joined by the drone's lateral offset in its lane (the lane walls are invisible geofences, so
only the drone's state estimate knows where they are; ``lateral_obs=False`` leaves it out) and
standardised by TorchRL's ObservationNorm (statistics from a random-policy flight);
8 courses are stepped together in a SerialEnv; (3) PPO (TorchRL's Collector, GAE, ClipPPOLoss) trains
two-layer 64-unit policy and value MLPs; (4) periodic deterministic validation flies the held-out lane on fresh
layouts (never the test's) and keeps the best policy (checkpoints/best.pt; ``select=last`` keeps the last one); the
test flies it over ``final_eval_episodes`` on the held-out lane: success rate and distance (the summary line,
``summary.json``, with the last policy's test beside it, and learning_curve.png).
"""
from __future__ import annotations

import functools
import itertools
import json
import os
import pathlib
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import (
    CatFrames,
    CatTensors,
    Compose,
    ExcludeTransform,
    ObservationNorm,
    RewardScaling,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from evrl.config import load_recipe, parse_config, start_run
from evrl.envs import make_drone_env
from evrl.loggers import RunLoggers
from evrl.plots import curves
from evrl.transforms import EventEncoder, EventSimulator

DEFAULTS = dict(
    out="outputs/ppo_brp",
    seed=0,
    device="cpu",
    threads=2,
    # environment (the paper's training course)
    course="poles",
    control_hz=200.0,
    speed=20.0,
    threshold=0.2,
    randomize_layout=True,          # training lanes get fresh obstacle positions at every reset, so the policy
                                    # cannot learn their layouts by heart; False: the four fixed training layouts
    heldout_layouts="fixed",        # evaluation: "fixed" (the held-out lane's one layout) or "fresh" (every
                                    # evaluation episode its own held-out-lane layout: a rate, not one layout)
    # representation
    representation="full",          # "full" (BRP-full: x, y, p) or "xy" (BRP-xy)
    evae=None,                      # eVAE checkpoint; None: pretrain one (cached under evae_out)
    evae_out=None,                  # default: outputs/evae_{representation}[_{preset}]
    evae_overrides={},              # config overrides for the pretraining (see recipes/train_evae.py)
    frame_stack=3,
    lateral_obs=True,               # append the drone's offset from its lane centre ("lateral", 1 value) to the
                                    # 24 latents: the lane walls are invisible geofences; False: latents only
    obs_norm_steps=2000,            # random-policy steps to estimate the observation's mean and std (0: off)
    # PPO (paper: 5e5 steps, rollout 2048, batch 32, lr 1e-4, 8 epochs, gamma 0.99, lambda 0.95, clip 0.2)
    total_frames=500_000,
    num_envs=8,                     # training envs stepped together (TorchRL SerialEnv); the rollout is shared
    frames_per_batch=2048,
    minibatch_size=64,              # paper: 32; 64 halves the update's cost (256 gradient steps per rollout)
    epochs=8,
    lr=3e-4,                        # paper: 1e-4; 3e-4 (SB3 / CleanRL's default), annealed (lr_schedule)
    lr_schedule="linear",           # "linear": anneal to 0 over total_frames (SB3 / CleanRL's PPO); "constant"
    reward_scale=0.01,              # PPO sees reward * reward_scale (progress 0.001/step, +-1 at the end): the
                                    # critic regresses targets of order 1, not 100 (logged returns stay unscaled)
    gamma=0.99,
    gae_lambda=0.95,
    clip_epsilon=0.2,
    entropy_coeff=0.01,             # SB3's default is 0; without it a seed's greedy policy collapsed onto one heading
    entropy_schedule="linear",      # "linear": entropy_coeff anneals to 0 with the lr (the bonus explores early, then
                                    # lets the policy sharpen: at 200 Hz one step's advantage is small and a fixed
                                    # bonus kept the policies near-uniform); "constant": entropy_coeff throughout
    critic_coeff=0.5,
    max_grad_norm=0.5,
    target_kl=0.01,                 # stop a rollout's epochs once a minibatch's KL(old || new) passes 1.5 x this (SB3's
                                    # rule; k3 estimator, never negative); one rollout cannot drag the policy far
                                    # from the one that collected it. None: all epochs always run
    hidden=(64, 64),
    # evaluation on the held-out lane
    select="validation",            # the policy the run delivers and tests: "validation": the one with the best
                                    # periodic validation success (held-out-lane episodes, each on a fresh layout of
                                    # its own, never the test's), kept as checkpoints/best.pt; "last": the last one
                                    # (the periodic evaluations then fly the test episodes' lane and layouts)
    eval_every=10,                  # collector iterations between evaluations
    eval_episodes=8,
    final_eval_episodes=40,
    checkpoint_every=5,
    max_minutes=None,               # stop training after this many minutes (then save, evaluate, plot); None: off
    wandb_mode="offline",
    resume=None,
    progress=True,
)
# the eVAE pretraining that the full run uses when no checkpoint is given (sized for 2 CPU cores)
# windows of one control period: the eVAE learns on the very windows the policy's encoder sees
EVAE_PIPELINE = dict(collect_steps=30000, steps=3000, batch_size=64, window="step")
PRESETS = {
    "quick": dict(out="outputs/ppo_brp_quick", total_frames=20_480, frames_per_batch=1024, minibatch_size=64, epochs=4,
                  lr=3e-4, eval_every=10, eval_episodes=8, final_eval_episodes=16, checkpoint_every=5,
                  obs_norm_steps=800,
                  evae_overrides=dict(collect_steps=1500, steps=300, batch_size=32, events_per_window=500,
                                      kl_warmup_steps=100, kl_anneal_steps=100, log_every=20, checkpoint_every=100)),
}


# periodic evaluations reset from seeds seed * 1000 + [0, eval_episodes), the final test from seed * 1000 + 500 + ...
VALIDATION_EPISODES_MAX = 500
# how evaluation episodes choose actions: the most likely one, or drawn from the policy as in training
EVAL_POLICIES = {"greedy": ExplorationType.DETERMINISTIC, "sampled": ExplorationType.RANDOM}
# what a checkpoint saved before a config key existed was trained with (newer defaults differ)
LEGACY_CONFIG = {"entropy_schedule": "constant"}


def checkpoint_config(ckpt: dict) -> dict:
    """The full config a checkpoint was trained with: its saved one, and for keys it predates their old value
    (``LEGACY_CONFIG``), else ``DEFAULTS``'."""
    return {**DEFAULTS, **LEGACY_CONFIG, **ckpt["config"]}


def pretrained_evae(cfg) -> pathlib.Path:
    """The eVAE checkpoint to use: the given one, the cached one, or a freshly pretrained one."""
    if cfg["evae"]:
        return pathlib.Path(cfg["evae"])
    suffix = f"_{cfg['preset']}" if cfg.get("preset") else ""
    out = pathlib.Path(cfg["evae_out"] or f"outputs/evae_{cfg['representation']}{suffix}")
    ckpt = out / "checkpoints" / "last.pt"
    train_evae = load_recipe("train_evae", pathlib.Path(__file__).parent)
    evae_cfg = {**train_evae.DEFAULTS, **EVAE_PIPELINE, **cfg["evae_overrides"], "out": str(out),
                "representation": cfg["representation"], "seed": cfg["seed"], "threshold": cfg["threshold"],
                "control_hz": cfg["control_hz"], "wandb_mode": cfg["wandb_mode"], "progress": cfg["progress"]}
    if ckpt.exists():
        done = torch.load(ckpt, weights_only=False)
        if int(done["step"]) >= evae_cfg["steps"]:
            print(f"using the cached eVAE {ckpt}")
            return ckpt
        evae_cfg["resume"] = str(ckpt)
    print(f"pretraining the eVAE ({evae_cfg['steps']} steps) into {out}")
    train_evae.train(evae_cfg)
    return ckpt


def make_env(cfg, evae_path, lane="train", seed=0, num_envs=1, obs_norm=None, fresh_layouts: bool | None = None):
    """Drone course(s) -> events -> frozen eVAE latent -> stack of the last three latents -> normalised.

    ``num_envs > 1`` steps that many courses together (a ``SerialEnv``): the event simulator, the encoder
    and the policy then run once per step on the whole batch. ``obs_norm`` is ``(loc, scale)`` of the
    stacked latents (see :func:`observation_stats`). ``fresh_layouts`` (None: from ``cfg``, by lane) gives
    every episode a layout of its own.
    """
    if fresh_layouts is None:
        fresh_layouts = cfg["randomize_layout"] if lane == "train" else cfg["heldout_layouts"] == "fresh"

    def base():
        return make_drone_env(course=cfg["course"], control_hz=cfg["control_hz"], speed=cfg["speed"], lane=lane,
                              randomize_layout=fresh_layouts, device="cpu")

    transforms = [
        EventSimulator(cfg["threshold"], seed=seed),
        EventEncoder.from_checkpoint(evae_path),
        CatFrames(N=cfg["frame_stack"], dim=-1, in_keys=["latent"],
                  out_keys=["latent_stack" if cfg["lateral_obs"] else "observation"]),
        ExcludeTransform("events", "pixels", "latent"),
    ]
    if cfg["lateral_obs"]:
        transforms.append(CatTensors(in_keys=["latent_stack", "lateral"], out_key="observation"))
    if obs_norm is not None:
        transforms.append(ObservationNorm(loc=obs_norm[0], scale=obs_norm[1], in_keys=["observation"],
                                          standard_normal=True))
    env = TransformedEnv(base() if num_envs == 1 else SerialEnv(num_envs, base),
                         Compose(*transforms, StepCounter(), RewardSum(),  # episode_reward: the unscaled return
                                 RewardScaling(loc=0.0, scale=cfg["reward_scale"])))
    env.set_seed(seed)
    return env


@torch.no_grad()
def observation_stats(cfg, evae_path, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of the stacked latents over a random-policy flight on the training lanes."""
    env = make_env(cfg, evae_path, "train", seed=cfg["seed"] + 777, num_envs=cfg["num_envs"])
    roll = env.rollout(max(1, steps // cfg["num_envs"]), break_when_any_done=False)
    env.close()
    obs = roll["next", "observation"].reshape(-1, roll["next", "observation"].shape[-1])
    return obs.mean(0), obs.std(0).clamp(min=1e-6)


def make_models(cfg, obs_dim: int, action_spec):
    policy_net = MLP(in_features=obs_dim, out_features=action_spec.space.n, num_cells=list(cfg["hidden"]),
                     activation_class=nn.Tanh)
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"], spec=action_spec, distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    value_net = MLP(in_features=obs_dim, out_features=1, num_cells=list(cfg["hidden"]), activation_class=nn.Tanh)
    critic = ValueOperator(value_net, in_keys=["observation"])
    return actor, critic


def make_loss(cfg, actor, critic) -> ClipPPOLoss:
    """PPO's clipped surrogate + value + entropy loss; it holds the actor's and critic's weights."""
    return ClipPPOLoss(actor, critic, clip_epsilon=cfg["clip_epsilon"], entropy_coeff=cfg["entropy_coeff"],
                       critic_coeff=cfg["critic_coeff"], normalize_advantage=True)


def load_policy(path: str | pathlib.Path, lane: str = "heldout", seed: int = 10_000, num_envs: int | None = None,
                **overrides) -> tuple[ProbabilisticActor, TransformedEnv, dict]:
    """A trained checkpoint's policy and an env to fly it in (the checkpoint's own config and eVAE).

    ``lane`` is ``"heldout"`` or ``"train"``; ``overrides`` change the env config (``randomize_layout=True``
    gives the training lanes unseen layouts, ``heldout_layouts="fresh"`` the held-out lane). Returns
    ``(actor, env, cfg)``.
    """
    ckpt = torch.load(path, weights_only=False)
    cfg = {**checkpoint_config(ckpt), **overrides}
    env = make_env(cfg, ckpt["evae"], lane, seed=seed, num_envs=num_envs or cfg["num_envs"], obs_norm=ckpt["obs_norm"])
    actor, critic = make_models(cfg, env.observation_spec["observation"].shape[-1], env.action_spec)
    make_loss(cfg, actor, critic).load_state_dict(ckpt["loss_module"])  # the loss module shares the weights
    return actor, env, cfg


@torch.no_grad()
def evaluate(env, actor, episodes: int, seed: int, max_steps: int | None = None, policy: str = "greedy") -> dict:
    """Episodes on the held-out lane: success rate and mean distance.

    ``env`` may hold several envs (a ``SerialEnv``): each round seeds them, flies every one until its first
    episode ends and keeps that episode; rounds repeat until ``episodes`` episodes are done. ``max_steps``
    bounds a round (None: the env's own truncation ends every episode). ``policy="greedy"`` flies the most
    likely action (TorchRL's ``ExplorationType.DETERMINISTIC``); ``"sampled"`` draws actions from the policy's
    distribution as in training, from torch's RNG seeded with ``seed`` (the caller's RNG state is restored after).
    """
    if policy not in EVAL_POLICIES:
        raise ValueError(f"policy must be one of {sorted(EVAL_POLICIES)}, got {policy!r}.")
    n = env.batch_size.numel() if env.batch_size else 1
    success, distance = [], []
    sampled = policy == "sampled"  # greedy episodes draw nothing from torch's RNG: a training run's stays as it was
    with torch.random.fork_rng(enabled=sampled), set_exploration_type(EVAL_POLICIES[policy]):
        if sampled:
            torch.manual_seed(seed)
        for r in range(-(-episodes // n)):
            env.set_seed(seed + r * n)
            td = env.reset()
            finished = torch.zeros(n, dtype=torch.bool)
            ok, dist = torch.zeros(n, dtype=torch.bool), torch.zeros(n)
            for _ in range(max_steps) if max_steps else itertools.count():
                td, td_next = env.step_and_maybe_reset(actor(td))
                done = td["next", "done"].reshape(n)
                new = done & ~finished
                ok[new] = td["next", "success"].reshape(n)[new]
                dist[new] = td["next", "distance"].reshape(n)[new].float()
                finished |= done
                if finished.all():
                    break
                td = td_next
            success += ok.tolist()
            distance += dist.tolist()
    success, distance = success[:episodes], distance[:episodes]
    return {"success_rate": sum(success) / len(success), "mean_distance": sum(distance) / len(distance)}


def policy_kl(actor, batch, keys) -> float:
    """KL(collecting policy || current policy) on a minibatch, by the k3 estimator mean((r - 1) - log r) with
    r = pi_new(a) / pi_old(a): unbiased and never negative (the k1 estimator, -mean(log r), can be). ``keys``: the
    loss module's ``tensor_keys``, so the action and its log-prob are read where the loss reads them."""
    with torch.no_grad():
        log_r = actor.get_dist(batch).log_prob(batch[keys.action]) - batch[keys.sample_log_prob]
        return float((log_r.exp() - 1 - log_r).mean())


def untrained_baseline(history: dict) -> dict | None:
    """The step-0 evaluation of a run's history (fresh runs make one; runs from before it have none)."""
    if history["eval_frames"][:1] != [0]:
        return None
    return {"success_rate": history["success"][0], "mean_distance": history["distance"][0]}


def train(cfg: dict) -> dict:
    if cfg["lr_schedule"] not in ("linear", "constant"):
        raise ValueError(f"lr_schedule must be 'linear' or 'constant', got {cfg['lr_schedule']!r}.")
    if cfg["entropy_schedule"] not in ("linear", "constant"):
        raise ValueError(f"entropy_schedule must be 'linear' or 'constant', got {cfg['entropy_schedule']!r}.")
    if not cfg["reward_scale"] > 0:
        raise ValueError(f"reward_scale must be positive, got {cfg['reward_scale']!r}.")
    if cfg["target_kl"] is not None and not cfg["target_kl"] > 0:
        raise ValueError(f"target_kl must be positive or None, got {cfg['target_kl']!r}.")
    if cfg["heldout_layouts"] not in ("fixed", "fresh"):
        raise ValueError(f"heldout_layouts must be 'fixed' or 'fresh', got {cfg['heldout_layouts']!r}.")
    if cfg["select"] not in ("validation", "last"):
        raise ValueError(f"select must be 'validation' or 'last', got {cfg['select']!r}.")
    if not 0 < int(cfg["eval_episodes"]) <= VALIDATION_EPISODES_MAX:
        raise ValueError(f"eval_episodes must be in [1, {VALIDATION_EPISODES_MAX}] (its reset seeds must not reach "
                         f"the final test's), got {cfg['eval_episodes']!r}.")
    out = start_run(cfg)  # run directory, threads, seed

    # 1. representation: a frozen eVAE encoder
    evae_path = pretrained_evae(cfg)

    # 2. environments: training lanes, and the held-out lane for evaluation
    ckpt = torch.load(cfg["resume"], weights_only=False) if cfg["resume"] else None
    if ckpt:
        obs_norm = ckpt.get("obs_norm")  # checkpoints from before the normalisation have none
    else:
        obs_norm = observation_stats(cfg, evae_path, cfg["obs_norm_steps"]) if cfg["obs_norm_steps"] else None
    env_fn = functools.partial(make_env, cfg, evae_path, "train", cfg["seed"], cfg["num_envs"], obs_norm)
    probe = make_env(cfg, evae_path, "train", cfg["seed"], 1, obs_norm)
    obs_dim = probe.observation_spec["observation"].shape[-1]
    actor, critic = make_models(cfg, obs_dim, probe.action_spec)
    actor(probe.reset())  # materialise parameters before the collector copies the policy
    max_steps = probe.base_env.gym_env.max_steps
    probe.close()
    test_env = make_env(cfg, evae_path, "heldout", seed=10_000 + cfg["seed"], num_envs=cfg["num_envs"],
                        obs_norm=obs_norm)
    select_on_validation = cfg["select"] == "validation"
    # validation: the held-out lane, every episode on a fresh layout (the test's layout is never flown in training)
    periodic_env = make_env(cfg, evae_path, "heldout", seed=10_000 + cfg["seed"], num_envs=cfg["num_envs"],
                            obs_norm=obs_norm, fresh_layouts=True) if select_on_validation else test_env

    # 3. PPO: GAE advantages, clipped surrogate, minibatches without replacement
    advantage = GAE(gamma=cfg["gamma"], lmbda=cfg["gae_lambda"], value_network=critic, average_gae=False)
    loss_module = make_loss(cfg, actor, critic)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg["lr"])
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg["frames_per_batch"]), sampler=SamplerWithoutReplacement(),
                          batch_size=cfg["minibatch_size"])
    start_frames, history = 0, {"frames": [], "train_return": [], "eval_frames": [], "success": [], "distance": []}
    best = None  # the best periodic validation so far: {"frames", "success", "distance"}
    if ckpt:
        loss_module.load_state_dict(ckpt["loss_module"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_frames, history = int(ckpt["frames"]), ckpt["history"]
        best = ckpt.get("best")
        torch.set_rng_state(ckpt["torch_rng"])
    # training wall time of the earlier runs this one resumes (None: a checkpoint older than this record)
    wall_before, runs = (ckpt.get("wall_s"), ckpt.get("runs", 1) + 1) if ckpt else (0.0, 1)
    collector = Collector(env_fn, actor, frames_per_batch=cfg["frames_per_batch"],
                          total_frames=cfg["total_frames"] - start_frames, device=cfg["device"])
    logs = RunLoggers(out, "ppo_brp", cfg["wandb_mode"], config={**cfg, "evae": str(evae_path)},
                      run_id=ckpt.get("wandb_run_id") if ckpt else None)

    checkpoints = out / "checkpoints"

    def save(frames, name="last.pt"):
        checkpoints.mkdir(exist_ok=True)
        torch.save({"config": cfg, "evae": str(evae_path), "frames": frames, "loss_module": loss_module.state_dict(),
                    "optimizer": optimizer.state_dict(), "history": history, "torch_rng": torch.get_rng_state(),
                    "obs_norm": obs_norm, "wandb_run_id": logs.run_id, "runs": runs, "best": best,
                    "wall_s": None if wall_before is None else wall_before + time.perf_counter() - t_start},
                   checkpoints / name)

    # 4. collect, train, evaluate (a fresh run first evaluates the untrained policy: the curve's baseline)
    def periodic(at: int) -> dict:
        nonlocal best
        ev = evaluate(periodic_env, actor, cfg["eval_episodes"], cfg["seed"] * 1000, max_steps)
        history["eval_frames"].append(at)
        history["success"].append(ev["success_rate"])
        history["distance"].append(ev["mean_distance"])
        score = (ev["success_rate"], ev["mean_distance"])
        if select_on_validation and (best is None or score >= (best["success"], best["distance"])):
            best = {"frames": at, "success": score[0], "distance": score[1]}  # ties: the later, longer-trained one
            save(at, "best.pt")
        return {f"eval_{k}": v for k, v in ev.items()}

    t_start, last_loss = time.perf_counter(), float("nan")
    if not ckpt:
        logs.log(periodic(0), 0)
    frames = start_frames
    bar = tqdm(total=cfg["total_frames"], initial=start_frames, desc="PPO", unit="step", disable=not cfg["progress"])
    for it, data in enumerate(collector, start=start_frames // cfg["frames_per_batch"]):
        decay = 1.0 - frames / cfg["total_frames"]  # from the frames seen before this batch, so resume continues it
        if cfg["lr_schedule"] == "linear":
            for group in optimizer.param_groups:
                group["lr"] = cfg["lr"] * decay
        # ClipPPOLoss keeps the coefficient as a buffer, which a resumed checkpoint restores: set it either way
        loss_module.entropy_coeff.fill_(cfg["entropy_coeff"] * (decay if cfg["entropy_schedule"] == "linear" else 1.0))
        frames += data.numel()
        steps_done, kls, entropies, stopped = 0, [], [], False
        for _ in range(cfg["epochs"]):
            with torch.no_grad():
                advantage(data)
            buffer.extend(data.reshape(-1))
            for batch in buffer:
                kls.append(policy_kl(actor, batch, loss_module.tensor_keys))
                if cfg["target_kl"] is not None and kls[-1] > 1.5 * cfg["target_kl"]:
                    stopped = True
                    break
                losses = loss_module(batch)
                loss = losses["loss_objective"] + losses["loss_critic"] + losses.get("loss_entropy", 0.0)
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg["max_grad_norm"])
                optimizer.step()
                last_loss = float(loss.detach())
                entropies.append(float(losses["entropy"]))
                steps_done += 1
            if stopped:
                break
        collector.update_policy_weights_()
        done = data["next", "done"].squeeze(-1)
        ep_returns = data["next", "episode_reward"][done]
        steps_per_epoch = -(-data.numel() // cfg["minibatch_size"])
        scalars = {"loss": last_loss, "lr": optimizer.param_groups[0]["lr"], "approx_kl": max(kls),
                   "entropy_coeff": float(loss_module.entropy_coeff),
                   # the policy's mean entropy over the minibatches it trained on (nats; ln 3 = 1.10 is uniform)
                   **({"entropy": sum(entropies) / len(entropies)} if entropies else {}),
                   "epochs_run": steps_done / steps_per_epoch,
                   "env_steps_per_s": (frames - start_frames) / (time.perf_counter() - t_start)}
        if ep_returns.numel():
            scalars["train_return"] = float(ep_returns.mean())
            scalars["train_success"] = float(data["next", "success"][done].float().mean())
            history["frames"].append(frames)
            history["train_return"].append(scalars["train_return"])
        if (it + 1) % cfg["eval_every"] == 0 or frames >= cfg["total_frames"]:
            scalars.update(periodic(frames))
        logs.log(scalars, frames)
        bar.update(data.numel())
        # ret: the mean return of the episodes that ended in the latest rollout that ended any (none: "-")
        ret = f"{history['train_return'][-1]:.1f}" if history["train_return"] else "-"
        bar.set_postfix(loss=f"{last_loss:.3f}", ret=ret, sps=f"{scalars['env_steps_per_s']:.0f}")
        if (it + 1) % cfg["checkpoint_every"] == 0:
            save(frames)
        if cfg["max_minutes"] and time.perf_counter() - t_start > 60 * cfg["max_minutes"]:
            print(f"stopping after {cfg['max_minutes']} min (max_minutes) at {frames} env steps; resume={out}/"
                  f"checkpoints/last.pt continues the run")
            break
    bar.close()
    collector.shutdown()
    save(frames)

    # the test: the held-out lane's episodes (its layout, or fresh ones with heldout_layouts="fresh"), flown by the
    # selected policy, and by the last one when that is another
    def test() -> dict:
        return evaluate(test_env, actor, cfg["final_eval_episodes"], cfg["seed"] * 1000 + 500, max_steps)

    last = test()
    use_best = select_on_validation and best is not None  # None: no validation yet (stopped by max_minutes)
    selected = checkpoints / ("best.pt" if use_best else "last.pt")
    if use_best and best["frames"] != frames:
        loss_module.load_state_dict(torch.load(selected, weights_only=False)["loss_module"])
        final = test()
    else:
        final = last
    kind = "validation" if select_on_validation else "held-out"
    curves({"training episode return": (history["frames"], history["train_return"]),
            f"{kind} success rate": (history["eval_frames"], history["success"]),
            f"{kind} mean distance (m)": (history["eval_frames"], history["distance"])},
           out / "learning_curve.png", "env steps", f"BRP-{cfg['representation']} PPO on {cfg['course']}",
           ylim={f"{kind} success rate": (-0.03, 1.03)})
    logs.log({**{f"final_{k}": v for k, v in final.items()}, **{f"last_{k}": v for k, v in last.items()}}, frames)
    logs.close()
    wall = time.perf_counter() - t_start
    wall_total = None if wall_before is None else wall_before + wall
    untrained = untrained_baseline(history)
    baseline = f" (untrained: {untrained['success_rate']:.2f}, {untrained['mean_distance']:.1f} m)" if untrained else ""
    summary = {"representation": cfg["representation"], "seed": cfg["seed"], "frames": frames,
               "frames_this_run": frames - start_frames, "runs": runs, "wall_s": wall_total,
               "wall_s_this_run": wall, "env_steps_per_s": (frames - start_frames) / wall,
               "final_episodes": cfg["final_eval_episodes"],
               **{f"final_{k}": v for k, v in final.items()}, "untrained": untrained,
               "select": cfg["select"], "selected_frames": best["frames"] if use_best else frames,
               "selected_validation": best, **{f"last_{k}": v for k, v in last.items()},
               "checkpoint": str(selected), "last_checkpoint": str(checkpoints / "last.pt"), "evae": str(evae_path)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))  # what recipes/compare_runs.py tabulates
    resumed = "" if runs == 1 else (f", this run {frames - start_frames} steps in {wall / 60:.1f} min, "
                                    f"run {runs} of the training")
    total = "?" if wall_total is None else f"{wall_total / 60:.1f}"
    chosen = "" if not use_best else (
        f" (the policy of step {best['frames']}, best validation success {best['success']:.2f}; the last policy: "
        f"{last['success_rate']:.2f}, {last['mean_distance']:.1f} m)")
    print(f"BRP-{cfg['representation']} seed {cfg['seed']}: {frames} env steps in {total} min "
          f"({summary['env_steps_per_s']:.0f} steps/s{resumed}); held-out success {final['success_rate']:.2f} over "
          f"{cfg['final_eval_episodes']} episodes, mean distance {final['mean_distance']:.1f} m{chosen}{baseline}; "
          f"curve {out / 'learning_curve.png'}")
    return {"final": final, "last": last, "history": history, "frames": frames, "wall_s": wall,
            "last_loss": last_loss, "checkpoint": selected, "last_checkpoint": checkpoints / "last.pt",
            "evae": evae_path, "summary": summary}


def resolve_config(argv: list[str]) -> dict:
    """The run's config from ``key=value`` arguments. With ``resume=PATH`` the checkpoint's own config is the base
    (``checkpoint_config``: the run goes on as it started, same ``out``, seed, schedules) and the arguments
    override it key by key."""
    cfg = parse_config(DEFAULTS, argv, PRESETS)
    if not cfg["resume"]:
        return cfg
    path = pathlib.Path(cfg["resume"])
    if not path.is_file():
        raise ValueError(f"resume must be a checkpoint file (checkpoints/last.pt of a run), got {str(path)!r}.")
    return parse_config(checkpoint_config(torch.load(path, weights_only=False)), argv, PRESETS)


def main(argv=None) -> dict:
    return train(resolve_config(sys.argv[1:] if argv is None else list(argv)))


if __name__ == "__main__":
    main()
