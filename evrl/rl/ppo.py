"""The PPO loop that every policy recipe shares: TorchRL's Collector, GAE and ClipPPOLoss, with lr and entropy
schedules, a KL stop, validation-based policy selection, atomic checkpoints that resume exactly, and loggers.

:class:`PPOTrainer` is built from the actor, the critic, a factory of training envs and a validation env;
``train()`` runs it to ``ppo.total_frames`` (or ``ppo.max_minutes``), writing ``checkpoints/last.pt`` every
``logger.checkpoint_every`` rollouts and ``checkpoints/best.pt`` at every new best validation (``eval.select``).
A checkpoint also holds the training envs mid-episode and the RNG states (:mod:`evrl.rl.env_state`), so a run
resumed from it continues exactly as the uninterrupted run would have.

Validations fly in a second process while training goes on (``eval.background``, :mod:`evrl.rl.background_eval`)
or in line: the same numbers either way. A validation's result is recorded when it arrives (its scalars logged at
the step it was asked at, best.pt written from the trainer's state of that step); a checkpoint taken meanwhile
carries the validations still in flight, and a run resumed from it flies them again.
"""
from __future__ import annotations

import collections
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
from evrl.rl.background_eval import actor_weights, dumps, loads, make_evaluator
from evrl.rl.collectors import local_envs, make_collector, sync_weights
from evrl.rl.config import PPOBRPConfig, PPOConfig, value
from evrl.rl.env_state import collector_state, restore_collector_state
from evrl.rl.representations import REPRESENTATIONS
from evrl.rl.threads import at_most_threads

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
    loss = RatioKeepingClipPPOLoss(actor, loss_critic(actor, critic), clip_epsilon=cfg.clip_epsilon,
                                   entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                                   loss_critic_type=value(cfg.critic_loss), normalize_advantage=True,
                                   functional=False)
    loss.register_load_state_dict_pre_hook(_legacy_loss_keys)
    return loss


class RatioKeepingClipPPOLoss(ClipPPOLoss):
    """TorchRL's ClipPPOLoss that keeps its last forward's per-sample ``log(pi_new(a) / pi_old(a))`` (detached,
    ``last_log_ratio``), so that the KL check of a minibatch (:func:`kl_from_log_ratio`) reads the loss's own pass
    instead of running the actor again (one forward of the minibatch fewer: ~12% of PPO's update here).

    Only a policy whose proximal policy is the behaviour policy (no delayed actor, no ratio cap: PPO as built by
    :func:`make_loss`) has that ratio as the loss's log-weight; anything else is refused.
    """

    last_log_ratio: torch.Tensor | None = None

    def _log_weight(self, tensordict, adv_shape):
        log_weight, dist, kl_approx, log_is_weight = super()._log_weight(tensordict, adv_shape)
        if log_is_weight is not None or not isinstance(log_weight, torch.Tensor):
            raise NotImplementedError("RatioKeepingClipPPOLoss keeps the behaviour ratio of a loss without a delayed "
                                      "actor or ratio cap, whose log-weight is that ratio.")
        self.last_log_ratio = log_weight.detach()
        return log_weight, dist, kl_approx, log_is_weight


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
    loss module's ``tensor_keys``, so the action and its log-prob are read where the loss reads them. (The trainer
    reads the ratio from its loss's pass instead: :class:`RatioKeepingClipPPOLoss`, the same numbers.)"""
    with torch.no_grad():
        return kl_from_log_ratio(actor.get_dist(batch).log_prob(batch[keys.action]) - batch[keys.sample_log_prob])


def kl_from_log_ratio(log_r: torch.Tensor) -> float:
    """:func:`policy_kl`'s k3 estimate from the per-sample ``log r = log pi_new(a) - log pi_old(a)``."""
    log_r = log_r.detach().double()
    # in float64 with expm1: in float32, exp(x) - 1 - x cancels to ~1e-8 noise for log-prob differences of
    # one rounding (the collector's batch and a minibatch round the policy's matmul differently)
    return float((torch.expm1(log_r) - log_r).mean())


def schedule_decay(frames: int, total_frames: int) -> float:
    """The linear schedules' factor before a rollout, from the frames seen before it (so a resume continues it)."""
    return 1.0 - frames / total_frames


class PPOTrainer:
    """PPO on ``make_env``'s envs, validated on ``make_validation_env``'s; state and checkpoints in ``out``.

    Args:
        cfg: the run's config (``ppo``, ``eval`` and ``logger`` are read; all of it is saved in checkpoints).
        actor, critic: the policy and value modules (parameters materialised).
        make_env: a picklable factory of the training envs, ``make_env(seed=..., num_envs=...)`` (e.g.
            ``functools.partial(EnvFactory.make, "train")``): the collector (``collector.kind``,
            :mod:`evrl.rl.collectors`) builds them in this process or in each of its workers.
        make_validation_env: a picklable ``() -> env``, the env periodic validations fly (greedy), built in the
            evaluation worker or here (``eval.background``, :func:`~evrl.rl.background_eval.make_evaluator`);
            :attr:`evaluator` flies it.
        out: the run directory.
        meta: what every checkpoint carries besides the trainer's state (config, eVAE, observation norm...).
        max_steps: bound of an evaluation round (the env's truncation).
        resume: a loaded checkpoint to continue (weights, optimiser, history, RNG, selection).
    """

    def __init__(self, cfg: PPOBRPConfig, actor, critic, make_env: Callable, make_validation_env: Callable,
                 out: pathlib.Path, meta: dict, max_steps: int, resume: dict | None = None):
        self.cfg, self.p, self.actor, self.out, self.meta = cfg, cfg.ppo, actor, pathlib.Path(out), meta
        self.max_steps = max_steps
        self.evaluator = make_evaluator(make_validation_env, actor, cfg.eval.background)
        # the validation env's state after the latest recorded validation (None: as built); the validations asked
        # and not yet recorded: (frames, policy weights, the trainer's state then)
        self.validation_state, self.in_flight = None, collections.deque()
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
            self.validation_state = resume["validation_state"]
            self.evaluator.restore(self.validation_state)
            self.buffer.sampler.load_state_dict(resume["sampler"])
            torch.set_rng_state(resume["torch_rng"])
        self.logs = RunLoggers(self.out, "ppo_brp", value(cfg.logger.wandb_mode), config=meta["config"],
                               run_id=resume["wandb_run_id"] if resume else None)
        self.checkpoints = self.out / "checkpoints"
        self.frames, self.last_loss = self.start_frames, float("nan")
        self.t_start = time.perf_counter()
        self.fresh = resume is None
        for v in (resume or {}).get("pending_validations", []):  # in flight when the checkpoint was written
            self._ask_validation(v["frames"], v["weights"], v["state"])

    def wall_s(self) -> float:
        """Training wall time over this run and the runs it resumes."""
        return self.wall_before + time.perf_counter() - self.t_start

    def state(self, frames: int) -> dict:
        """The trainer's state after ``frames`` env steps (a checkpoint less the run's meta and validations)."""
        envs = local_envs(self.collector)
        return {"frames": frames, "loss_module": self.loss_module.state_dict(),
                "optimizer": self.optimizer.state_dict(), "history": self.history, "torch_rng": torch.get_rng_state(),
                "wandb_run_id": self.logs.run_id, "runs": self.runs, "best": self.best, "wall_s": self.wall_s(),
                # a finished collector has closed its envs: a run extended from its last checkpoint restarts the
                # episodes (only a checkpoint taken mid-run continues them exactly)
                # (workers hold their envs: a run they collected resumes with new episodes)
                "collector_state": None if envs is None or envs.is_closed else collector_state(self.collector),
                # SamplerWithoutReplacement draws the next pass's permutation when a pass ends: keep it
                "sampler": self.buffer.sampler.state_dict()}

    def save(self, frames: int, name: str = "last.pt", state: dict | None = None) -> pathlib.Path:
        """Write a checkpoint (atomically): what it takes to resume, and to fly the policy anywhere; ``state``:
        :meth:`state` of an earlier step (default: now's)."""
        path = self.checkpoints / name
        atomic_save({"kind": "ppo", "format": CHECKPOINT_FORMAT, **self.meta, **(state or self.state(frames)),
                     "validation_state": self.evaluator.initial_state if self.validation_state is None
                     else self.validation_state,
                     # (an earlier step's state: the validations asked after it are not its own)
                     "pending_validations": [] if state else [{"frames": at, "weights": w, "state": s}
                                                              for at, w, s in self.in_flight]},
                    path)
        return path

    def validate(self, at: int) -> None:
        """Ask for greedy episodes of the current policy on the validation env (:meth:`collect_validations`
        records them)."""
        self._ask_validation(at, actor_weights(self.actor), dumps(self.state(at)))
        self.collect_validations(block=False)

    def _ask_validation(self, at: int, weights: dict, state: bytes) -> None:
        self.in_flight.append((at, weights, state))
        self.evaluator.submit(weights, self.cfg.eval.eval_episodes, self.cfg.seed * 1000, self.max_steps)

    def collect_validations(self, block: bool) -> None:
        """Record the validations that are done (``block``: all of them, waiting): history, logs, and a new best
        (ties: the later policy) saved as best.pt, the trainer's state when it was asked."""
        while self.in_flight and (done := self.evaluator.get(block)) is not None:
            (at, _, state), (ev, self.validation_state) = self.in_flight.popleft(), done
            self.history["eval_frames"].append(at)
            self.history["success"].append(ev["success_rate"])
            self.history["distance"].append(ev["mean_distance"])
            score = (ev["success_rate"], ev["mean_distance"])
            if self.select_on_validation and (self.best is None
                                              or score >= (self.best["success"], self.best["distance"])):
                self.best = {"frames": at, "success": score[0], "distance": score[1]}
                state = loads(state)  # as it was then, with the validations up to this one
                state["history"].update({k: list(self.history[k]) for k in ("eval_frames", "success", "distance")})
                self.save(at, "best.pt", {**state, "best": self.best})
            self.logs.log({f"eval_{k}": ev[k] for k in ("success_rate", "mean_distance")}, at)

    def selected_weights(self) -> dict:
        """The delivered policy's weights (:meth:`selected_checkpoint`'s), the live actor left as it is."""
        path = self.selected_checkpoint()
        if path.name == "last.pt":
            return actor_weights(self.actor)
        prefix = "actor_network."
        state = torch.load(path, weights_only=False)["loss_module"]
        return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}

    def update(self, data) -> dict:
        """PPO's epochs over one rollout (stopped early by the KL rule), at the representation's
        ``update_threads``; returns the rollout's scalars."""
        with at_most_threads(REPRESENTATIONS[self.cfg.representation.name].update_threads):
            return self._update(data)

    def _update(self, data) -> dict:
        p = self.p
        steps_done, kls, entropies = 0, [], []
        for _ in range(p.epochs):
            with torch.no_grad():
                self.advantage(data)
            self.buffer.extend(data.reshape(-1))
            stopped = False
            for batch in self.buffer:
                losses = self.loss_module(batch)  # the KL check reads this pass's ratio; over the bound, no step
                kls.append(kl_from_log_ratio(self.loss_module.last_log_ratio))
                if p.target_kl is not None and kls[-1] > 1.5 * p.target_kl:
                    stopped = True
                    break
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
            self.validate(0)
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
            self.logs.log(scalars, self.frames)
            self.collect_validations(block=False)
            if (it + 1) % cfg.eval.eval_every == 0 or self.frames >= p.total_frames:
                self.validate(self.frames)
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
        self.collect_validations(block=True)
        self.save(self.frames)
        self.collector.shutdown()

    def selected_checkpoint(self) -> pathlib.Path:
        """The policy the run delivers: best.pt (validation selection, once there was a validation) or last.pt."""
        use_best = self.select_on_validation and self.best is not None
        return self.checkpoints / ("best.pt" if use_best else "last.pt")
