"""The PPO loop that every policy recipe shares: TorchRL's Collector, GAE and ClipPPOLoss, with lr and entropy
schedules, a KL stop, validation-based policy selection, atomic checkpoints that resume exactly, and loggers.

:class:`PPOTrainer` is built from the actor, the critic, a factory of training envs and a validation env;
``train()`` runs it to ``ppo.total_frames`` (or ``ppo.max_minutes``), writing ``checkpoints/last.pt`` every
``logger.checkpoint_every`` rollouts and ``checkpoints/best.pt`` at every new best validation (``eval.select``).
A checkpoint also holds the training envs mid-episode and the RNG states (:mod:`evrl.rl.env_state`), so a run
resumed from it continues exactly as the uninterrupted run would have.
"""
from __future__ import annotations

import logging
import pathlib
import time
from collections.abc import Callable

import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from evrl.checkpoints import atomic_save
from evrl.loggers import RunLoggers
from evrl.rl.collectors import local_envs, make_collector, sync_weights
from evrl.rl.config import PPOBRPConfig, PPOConfig, value
from evrl.rl.env_state import collector_state, restore_collector_state, restore_transforms_state, transforms_state
from evrl.rl.evaluation import evaluate

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 2  # 1: before the typed config and the embedded eVAE (refused with a message)


def make_loss(cfg: PPOConfig, actor, critic) -> ClipPPOLoss:
    """PPO's clipped surrogate + value + entropy loss; it holds the actor's and critic's weights.

    Built with ``functional=False``: PPO has no target networks, and TorchRL's functional mode swaps the weights
    into the modules on every call (24 ``_to_module`` calls per minibatch, 0.7 ms of a 3.5 ms loss forward here). The
    state dict then names the weights ``actor_network.*`` / ``critic_network.*``; checkpoints written in functional
    mode (``actor_network_params.*``) still load (:func:`_legacy_loss_keys`).

    A critic that shares its first module with the actor (``ActorValueOperator``'s two operators: the image
    representations' CNN) enters the loss as its value head alone: ClipPPOLoss runs the actor first, on the same
    tensordict, so the head reads the features of that pass and both losses train the trunk through it (one trunk
    pass per minibatch, as Stable-Baselines3 does, instead of two).
    """
    loss = ClipPPOLoss(actor, loss_critic(actor, critic), clip_epsilon=cfg.clip_epsilon,
                       entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                       loss_critic_type=value(cfg.critic_loss), normalize_advantage=True, functional=False)
    loss.register_load_state_dict_pre_hook(_legacy_loss_keys)
    return loss


def loss_critic(actor, critic):
    """What the loss runs as the critic: the value head alone when ``critic`` is (shared trunk, value head) and the
    actor starts with the same trunk (the same module object); else ``critic``."""
    heads = getattr(critic, "module", None)
    if (isinstance(critic, TensorDictSequential) and isinstance(actor, TensorDictSequential) and len(heads) == 2
            and heads[0] is actor.module[0]):
        return heads[1]
    return critic


def _legacy_loss_keys(module, state_dict, prefix, *args) -> None:
    """Rename a functional-mode loss state's ``{actor,critic}_network_params.*`` keys to the module's names."""
    for old in [k for k in state_dict if k.startswith((f"{prefix}actor_network_params.",
                                                         f"{prefix}critic_network_params."))]:
        state_dict[old.replace("_network_params.", "_network.", 1)] = state_dict.pop(old)


def make_optimizer(cfg: PPOConfig, loss: ClipPPOLoss) -> torch.optim.Adam:
    """Adam over the loss module's weights; the fused kernel (one pass over all weights: 0.34 ms a step here,
    against 1.2 ms for the per-tensor loop on these small networks)."""
    return torch.optim.Adam(loss.parameters(), lr=cfg.lr, fused=True)


def policy_kl(actor, batch, keys) -> float:
    """KL(collecting policy || current policy) on a minibatch, by the k3 estimator mean((r - 1) - log r) with
    r = pi_new(a) / pi_old(a): unbiased and never negative (the k1 estimator, -mean(log r), can be). ``keys``: the
    loss module's ``tensor_keys``, so the action and its log-prob are read where the loss reads them."""
    with torch.no_grad():
        log_r = (actor.get_dist(batch).log_prob(batch[keys.action]) - batch[keys.sample_log_prob]).double()
        # in float64 with expm1: in float32, exp(x) - 1 - x cancels to ~1e-8 noise for log-prob differences of
        # one rounding (the collector's batch and a minibatch round the policy's matmul differently)
        return float((torch.expm1(log_r) - log_r).mean())


def schedule_decay(frames: int, total_frames: int) -> float:
    """The linear schedules' factor before a rollout, from the frames seen before it (so a resume continues it)."""
    return 1.0 - frames / total_frames


class PPOTrainer:
    """PPO on ``make_env``'s envs, validated on ``validation_env``; state and checkpoints in ``out``.

    Args:
        cfg: the run's config (``ppo``, ``eval`` and ``logger`` are read; all of it is saved in checkpoints).
        actor, critic: the policy and value modules (parameters materialised).
        make_env: a picklable factory of the training envs, ``make_env(seed=..., num_envs=...)`` (e.g.
            ``functools.partial(EnvFactory.make, "train")``): the collector (``collector.kind``,
            :mod:`evrl.rl.collectors`) builds them in this process or in each of its workers.
        validation_env: the env periodic validations fly (greedy).
        out: the run directory.
        meta: what every checkpoint carries besides the trainer's state (config, eVAE, observation norm...).
        max_steps: bound of an evaluation round (the env's truncation).
        resume: a loaded checkpoint to continue (weights, optimiser, history, RNG, selection).
    """

    def __init__(self, cfg: PPOBRPConfig, actor, critic, make_env: Callable, validation_env, out: pathlib.Path,
                 meta: dict, max_steps: int, resume: dict | None = None):
        self.cfg, self.p, self.actor, self.out, self.meta = cfg, cfg.ppo, actor, pathlib.Path(out), meta
        self.validation_env, self.max_steps = validation_env, max_steps
        self.select_on_validation = cfg.eval.select == "validation"
        self.advantage = GAE(gamma=self.p.gamma, lmbda=self.p.gae_lambda, value_network=critic, average_gae=False)
        self.loss_module = make_loss(self.p, actor, critic)
        self.optimizer = make_optimizer(self.p, self.loss_module)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(self.p.frames_per_batch),
                                   sampler=SamplerWithoutReplacement(), batch_size=self.p.minibatch_size)
        self.start_frames = 0
        self.history = {"frames": [], "train_return": [], "eval_frames": [], "success": [], "distance": []}
        self.best = None  # the best periodic validation so far: {"frames", "success", "distance"}
        if resume:
            self.loss_module.load_state_dict(resume["loss_module"])
            self.optimizer.load_state_dict(resume["optimizer"])
            self.start_frames, self.history = int(resume["frames"]), resume["history"]
            self.best = resume["best"]
        # training wall time of the earlier runs this one resumes
        self.wall_before, self.runs = (resume["wall_s"], resume["runs"] + 1) if resume else (0.0, 1)
        self.collector = make_collector(cfg.collector, make_env, actor, seed=cfg.seed, num_envs=cfg.env.num_envs,
                                        frames_per_batch=self.p.frames_per_batch,
                                        total_frames=self.p.total_frames - self.start_frames, device=cfg.device)
        if resume:  # the envs mid-episode, the validation env's streams, then torch's RNG: the run goes on exactly
            if resume["collector_state"] is not None and local_envs(self.collector) is not None:
                restore_collector_state(self.collector, resume["collector_state"])
            elif local_envs(self.collector) is None:
                log.warning("collector.kind=%s: the resumed run's envs start new episodes in the workers (only "
                            "collector=single resumes them mid-episode)", value(cfg.collector.kind))
            else:
                log.warning("resuming a finished run (or one collected by workers): its envs start new episodes "
                            "(its last checkpoint holds no mid-episode state)")
            restore_transforms_state(validation_env, resume["validation_state"])
            self.buffer.sampler.load_state_dict(resume["sampler"])
            torch.set_rng_state(resume["torch_rng"])
        self.logs = RunLoggers(self.out, "ppo_brp", value(cfg.logger.wandb_mode), config=meta["config"],
                               run_id=resume["wandb_run_id"] if resume else None)
        self.checkpoints = self.out / "checkpoints"
        self.frames, self.last_loss = self.start_frames, float("nan")
        self.t_start = time.perf_counter()
        self.fresh = resume is None

    def wall_s(self) -> float:
        """Training wall time over this run and the runs it resumes."""
        return self.wall_before + time.perf_counter() - self.t_start

    def save(self, frames: int, name: str = "last.pt") -> pathlib.Path:
        """Write a checkpoint (atomically): what it takes to resume, and to fly the policy anywhere."""
        path = self.checkpoints / name
        envs = local_envs(self.collector)
        atomic_save({"kind": "ppo", "format": CHECKPOINT_FORMAT, **self.meta, "frames": frames,
                     "loss_module": self.loss_module.state_dict(), "optimizer": self.optimizer.state_dict(),
                     "history": self.history, "torch_rng": torch.get_rng_state(), "wandb_run_id": self.logs.run_id,
                     "runs": self.runs, "best": self.best, "wall_s": self.wall_s(),
                     # a finished collector has closed its envs: a run extended from its last checkpoint restarts the
                     # episodes (only a checkpoint taken mid-run continues them exactly)
                     # (workers hold their envs: a run they collected resumes with new episodes)
                     "collector_state": None if envs is None or envs.is_closed else collector_state(self.collector),
                     "validation_state": transforms_state(self.validation_env),
                     # SamplerWithoutReplacement draws the next pass's permutation when a pass ends: keep it
                     "sampler": self.buffer.sampler.state_dict()}, path)
        return path

    def validate(self, at: int) -> dict:
        """Greedy episodes on the validation env; a new best (ties: the later policy) is saved as best.pt."""
        e = self.cfg.eval
        ev = evaluate(self.validation_env, self.actor, e.eval_episodes, self.cfg.seed * 1000, self.max_steps)
        self.history["eval_frames"].append(at)
        self.history["success"].append(ev["success_rate"])
        self.history["distance"].append(ev["mean_distance"])
        score = (ev["success_rate"], ev["mean_distance"])
        if self.select_on_validation and (self.best is None or score >= (self.best["success"], self.best["distance"])):
            self.best = {"frames": at, "success": score[0], "distance": score[1]}
            self.save(at, "best.pt")
        return {f"eval_{k}": ev[k] for k in ("success_rate", "mean_distance")}

    def update(self, data) -> dict:
        """PPO's epochs over one rollout (stopped early by the KL rule); returns the rollout's scalars."""
        p = self.p
        steps_done, kls, entropies = 0, [], []
        for _ in range(p.epochs):
            with torch.no_grad():
                self.advantage(data)
            self.buffer.extend(data.reshape(-1))
            stopped = False
            for batch in self.buffer:
                kls.append(policy_kl(self.actor, batch, self.loss_module.tensor_keys))
                if p.target_kl is not None and kls[-1] > 1.5 * p.target_kl:
                    stopped = True
                    break
                losses = self.loss_module(batch)
                loss = losses["loss_objective"] + losses["loss_critic"] + losses.get("loss_entropy", 0.0)
                self.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.loss_module.parameters(), p.max_grad_norm)
                self.optimizer.step()
                self.last_loss = float(loss.detach())
                entropies.append(float(losses["entropy"]))
                steps_done += 1
            if stopped:
                break
        steps_per_epoch = -(-data.numel() // p.minibatch_size)
        return {"loss": self.last_loss, "lr": self.optimizer.param_groups[0]["lr"], "approx_kl": max(kls),
                "entropy_coeff": float(self.loss_module.entropy_coeff),
                # the policy's mean entropy over the minibatches it trained on (nats; ln 3 = 1.10 is uniform)
                **({"entropy": sum(entropies) / len(entropies)} if entropies else {}),
                "epochs_run": steps_done / steps_per_epoch}

    def train(self) -> None:
        """Collect, update, validate, checkpoint (a fresh run first validates the untrained policy: the baseline)."""
        p, cfg = self.p, self.cfg
        if self.fresh:
            self.logs.log(self.validate(0), 0)
        bar = tqdm(total=p.total_frames, initial=self.start_frames, desc="PPO", unit="step",
                   disable=not cfg.logger.progress)
        for it, data in enumerate(self.collector, start=self.start_frames // p.frames_per_batch):
            decay = schedule_decay(self.frames, p.total_frames)
            if p.lr_schedule == "linear":
                for group in self.optimizer.param_groups:
                    group["lr"] = p.lr * decay
            # ClipPPOLoss keeps the coefficient as a buffer, which a resumed checkpoint restores: set it either way
            self.loss_module.entropy_coeff.fill_(p.entropy_coeff * (decay if p.entropy_schedule == "linear" else 1.0))
            self.frames += data.numel()
            scalars = self.update(data)
            sync_weights(self.collector, self.actor)  # the workers collect the next rollout with the new policy
            scalars["env_steps_per_s"] = (self.frames - self.start_frames) / (time.perf_counter() - self.t_start)
            done = data["next", "done"].squeeze(-1)
            ep_returns = data["next", "episode_reward"][done]
            if ep_returns.numel():
                scalars["train_return"] = float(ep_returns.mean())
                scalars["train_success"] = float(data["next", "success"][done].float().mean())
                self.history["frames"].append(self.frames)
                self.history["train_return"].append(scalars["train_return"])
            if (it + 1) % cfg.eval.eval_every == 0 or self.frames >= p.total_frames:
                scalars.update(self.validate(self.frames))
            self.logs.log(scalars, self.frames)
            bar.update(data.numel())
            # ret: the mean return of the episodes that ended in the latest rollout that ended any (none: "-")
            ret = f"{self.history['train_return'][-1]:.1f}" if self.history["train_return"] else "-"
            bar.set_postfix(loss=f"{self.last_loss:.3f}", ret=ret, sps=f"{scalars['env_steps_per_s']:.0f}")
            if (it + 1) % cfg.logger.checkpoint_every == 0:
                self.save(self.frames)
            if p.max_minutes and time.perf_counter() - self.t_start > 60 * p.max_minutes:
                log.warning("stopping after %s min (ppo.max_minutes) at %d env steps; resume=%s continues the run",
                            p.max_minutes, self.frames, self.checkpoints / "last.pt")
                break
        bar.close()
        self.save(self.frames)
        self.collector.shutdown()

    def selected_checkpoint(self) -> pathlib.Path:
        """The policy the run delivers: best.pt (validation selection, once there was a validation) or last.pt."""
        use_best = self.select_on_validation and self.best is not None
        return self.checkpoints / ("best.pt" if use_best else "last.pt")
