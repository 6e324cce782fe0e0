"""Typed configs of evrl's recipes (Hydra structured configs): one dataclass per concern, checked at start.

Hydra composes the YAML under ``recipes/config/`` over these schemas, so a wrong type or an unknown key fails
before any work starts, naming the key; the ranges no type can express are checked in ``__post_init__``, which
:func:`to_config` runs. A run saves its resolved config with every checkpoint (:func:`as_dict`), and
:func:`from_dict` rebuilds it, refusing keys a checkpoint predates unless they are given.

Examples:
    >>> from omegaconf import OmegaConf
    >>> cfg = to_config(OmegaConf.merge(OmegaConf.structured(PPOBRPConfig), OmegaConf.from_dotlist(["ppo.lr=1e-4"])))
    >>> cfg.ppo.lr, value(cfg.env.course), cfg.ppo.lr_schedule == "linear"
    (0.0001, 'poles', True)
    >>> from_dict(PPOBRPConfig, as_dict(cfg)) == cfg
    True
"""
from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf

T = TypeVar("T")


class Course(str, enum.Enum):
    poles = "poles"
    cones = "cones"
    gates = "gates"


class Variant(str, enum.Enum):
    train = "train"
    texture = "texture"
    shape = "shape"
    texture_shape = "texture_shape"
    moving_texture = "moving_texture"   # poles and cones: the obstacles turn, their texture moves (appendix F)


class Layouts(str, enum.Enum):
    fixed = "fixed"
    fresh = "fresh"


class Schedule(str, enum.Enum):
    linear = "linear"
    constant = "constant"


class Select(str, enum.Enum):
    validation = "validation"
    last = "last"


class EvalPolicy(str, enum.Enum):
    greedy = "greedy"
    sampled = "sampled"


class Window(str, enum.Enum):
    count = "count"
    step = "step"
    mixed = "mixed"


class CriticLoss(str, enum.Enum):
    smooth_l1 = "smooth_l1"  # TorchRL ClipPPOLoss's default
    l2 = "l2"                # Stable-Baselines3's (the paper's code)


class Lane(str, enum.Enum):
    heldout = "heldout"
    train = "train"


class EVAESource(str, enum.Enum):
    auto = "auto"          # the shipped eVAE when one fits the run (evrl.rl.shipped_evae), else pretrain
    shipped = "shipped"    # the shipped eVAE; an error when none fits
    pretrain = "pretrain"  # pretrain with the run's evae keys (cached by their hash)


class CollectorKind(str, enum.Enum):
    single = "single"            # TorchRL's Collector: the training envs step in this process
    multi_sync = "multi_sync"    # MultiSyncCollector: worker processes, every rollout a stack of all workers'
    multi_async = "multi_async"  # MultiAsyncCollector: worker processes, each rollout one worker's, first come
    ray = "ray"                  # torchrl.collectors.distributed.RayCollector: Ray actors, on this machine or a cluster


class ExpertVariant(str, enum.Enum):
    full = "full"          # the privileged expert knows every obstacle of the lane (evrl.rl.expert)
    sensor = "sensor"      # only what the camera could have seen so far


class CriticInput(str, enum.Enum):
    observation = "observation"  # the value network reads what the policy reads
    privileged = "privileged"    # it also reads the env's privileged entry (asymmetric actor-critic)


class DistillTarget(str, enum.Enum):
    soft = "soft"          # the teacher's value of every action, as a distribution over its safe actions
    argmax = "argmax"      # the teacher's choice (plain DAgger)


class Storage(str, enum.Enum):
    tensor = "tensor"      # torchrl LazyTensorStorage (in memory)
    memmap = "memmap"      # torchrl LazyMemmapStorage (on disk, in the run directory: large image observations)


class WandbMode(str, enum.Enum):
    offline = "offline"
    online = "online"
    disabled = "disabled"


def _threads(name: str, value) -> None:
    from evrl.rl.threads import check_threads

    check_threads(value, name)


def _positive(name: str, value, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not value > 0:
        raise ValueError(f"{name} must be positive{' or None' if allow_none else ''}, got {value!r}.")


@dataclass
class EnvConfig:
    """The drone course a policy flies and the event camera it sees it with."""

    course: Course = Course.poles
    variant: Variant = Variant.train    # texture / shape / texture_shape / moving_texture: evaluation
    control_hz: float = 200.0
    speed: float = 20.0                 # m/s
    threshold: float = 0.2              # event camera contrast threshold (log intensity)
    train_lane: int | None = None       # None: a random training lane per episode; k: lane k alone (the paper's code)
    randomize_layout: bool = True       # training lanes get fresh obstacle positions at every reset
    heldout_layouts: Layouts = Layouts.fixed  # evaluation: the held-out lane's one layout, or a fresh one per episode
    dead_pixels: float = 0.0            # fraction of dead pixels (PixelDropout)
    dead_pixel_redraw: str = "episode"  # episode: one mask per episode (a sensor's); step: a new mask every step
    background_rate_hz: float = 0.0     # background-activity noise per pixel (BackgroundActivity)
    background_per_active: float = 0.0  # the paper code's noise: events per active pixel per step (ActivityScaledNoise)
    num_envs: int = 8                   # courses stepped together (one DroneBatchEnv)

    def __post_init__(self):
        _positive("env.control_hz", self.control_hz)
        _positive("env.speed", self.speed)
        _positive("env.threshold", self.threshold)
        _positive("env.num_envs", self.num_envs)
        if self.dead_pixel_redraw not in ("episode", "step"):
            raise ValueError(f"env.dead_pixel_redraw must be episode or step, got {self.dead_pixel_redraw!r}.")
        if not 0.0 <= self.dead_pixels <= 1.0:
            raise ValueError(f"env.dead_pixels must be a fraction in [0, 1], got {self.dead_pixels!r}.")
        if self.background_rate_hz < 0:
            raise ValueError(f"env.background_rate_hz must be >= 0, got {self.background_rate_hz!r}.")
        if not self.background_per_active >= 0:
            raise ValueError(f"env.background_per_active must be >= 0, got {self.background_per_active!r}.")
        if self.train_lane is not None and self.train_lane < 0:
            raise ValueError(f"env.train_lane must be a lane index >= 0 or None, got {self.train_lane!r}.")


@dataclass
class EVAEConfig:
    """What an eVAE is pretrained on and how; its hash names the immutable cached checkpoint."""

    data: str | None = None             # an EventDataset directory; None: collect one
    collect_steps: int = 30000          # env steps to collect (split over the courses)
    # the collected flights' obstacles: the training lanes' one layout each (false), or placed afresh every episode
    # (true; the layouts PPO trains on with env.randomize_layout). Ignored with evae.data (its own flights)
    collect_fresh_layouts: bool = False
    courses: list[Course] = field(default_factory=lambda: [Course.poles, Course.cones, Course.gates])
    control_hz: float = 200.0
    threshold: float = 0.2
    use_polarity: bool = True           # BRP-full (x, y, p) or BRP-xy (x, y)
    use_time: bool = True               # add the sinusoidal time code (the paper's code ran BRP-xy without: tc=False)
    context_norm: bool = True           # batch-normalise the pooled context before the head (EventVAEConfig)
    recon_loss: str | None = None       # huber | mse | bce; None: huber for signed targets, bce for unsigned ones
    target_mode: str | None = None      # the decoder's target (EventsToFrame mode); None: time_weighted / recency
    event_weight: float = 1.0           # loss weight of pixels that had an event (the others: 1); sparse targets
    target_blur_px: float = 0.0         # the target event image blurred by a Gaussian of this sigma (px); 0: none
    pool: str = "max"                   # max (the paper's) | max_sum: the max beside the sum of the same features
    init: str | None = None             # an eVAE checkpoint (or shipped:NAME) whose weights training starts from
    train_encoder: bool = True          # false: the encoder stays as built (or as init), only the decoder learns
    widths: list[int] = field(default_factory=lambda: [64, 128, 1024])  # event context network (the paper's code)
    latent_dim: int = 8
    steps: int = 20000                  # optimiser steps
    batch_size: int = 50                # windows per batch (paper: 50)
    window: Window = Window.count       # count: events_per_window events (the paper); step: one control period
    #   mixed: one duration per window, log-uniform over the control periods of mixed_hz (one eVAE for all rates)
    mixed_hz: list[float] = field(default_factory=lambda: [45.0, 400.0])
    events_per_window: int = 2000
    lr: float = 1e-3
    kl_warmup_steps: int = 1000
    kl_anneal_steps: int = 4000
    kl_max_weight: float = 1e-5
    seed: int = 0

    def __post_init__(self):
        for name in ("collect_steps", "latent_dim", "steps", "batch_size", "events_per_window", "lr", "event_weight"):
            _positive(f"evae.{name}", getattr(self, name))
        if not self.courses:
            raise ValueError("evae.courses must name at least one course, got [].")
        if len(self.mixed_hz) != 2 or not 0 < min(self.mixed_hz):
            raise ValueError(f"evae.mixed_hz must be two positive control rates [slowest, fastest], got "
                             f"{list(self.mixed_hz)}.")
        if self.recon_loss not in (None, "huber", "mse", "bce"):
            raise ValueError(f"evae.recon_loss must be huber, mse, bce or null, got {self.recon_loss!r}.")
        if self.recon_loss == "bce" and self.use_polarity:
            raise ValueError("evae.recon_loss=bce needs targets in [0, 1]: use it with evae.use_polarity=false.")
        if self.pool not in ("max", "max_sum"):
            raise ValueError(f"evae.pool must be max or max_sum, got {self.pool!r}.")
        if self.pool == "max_sum" and (self.use_time or not self.context_norm):
            raise ValueError(f"evae.pool=max_sum needs evae.use_time=false and evae.context_norm=true, got "
                             f"use_time={self.use_time}, context_norm={self.context_norm}.")
        if not 0 <= self.target_blur_px <= 16:
            raise ValueError(f"evae.target_blur_px must lie in [0, 16] pixels (0: no blur), got {self.target_blur_px}.")


@dataclass
class EIVAEConfig:
    """The EIVAE baseline's pretraining: a convolutional VAE on each control period's event image (the same
    flights as the eVAE's: the same collection keys and seed give the same events)."""

    data: str | None = None             # an EventDataset directory; None: collect one
    collect_steps: int = 30000
    courses: list[Course] = field(default_factory=lambda: [Course.poles, Course.cones, Course.gates])
    control_hz: float = 200.0
    threshold: float = 0.2
    frame_mode: str = "polarity"        # the event image it encodes (EIP's input): polarity | time_weighted | recency
    channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])  # 4x4 stride-2 convolutions
    latent_dim: int = 8
    recon_loss: str = "huber"
    event_weight: float = 1.0           # loss weight of pixels that had an event (the others: 1)
    steps: int = 3000
    batch_size: int = 64                # windows (control periods) per batch
    lr: float = 1e-3
    kl_warmup_steps: int = 1000
    kl_anneal_steps: int = 4000
    kl_max_weight: float = 1e-5
    seed: int = 0

    def __post_init__(self):
        for name in ("collect_steps", "latent_dim", "steps", "batch_size", "lr", "event_weight"):
            _positive(f"eivae.{name}", getattr(self, name))
        if not self.courses:
            raise ValueError("eivae.courses must name at least one course, got [].")


@dataclass
class RepresentationConfig:
    """What the policy observes: a name from :data:`evrl.rl.representations.REPRESENTATIONS` and its options."""

    name: str = "full"
    # a pretrained eVAE checkpoint, or shipped:NAME (evrl.rl.shipped_evae); None: the shipped eVAE that fits the run,
    # else pretrain one (cached by its config; evae_source)
    evae: str | None = None
    frame_stack: int = 3                # the latest latents stacked (torchrl's CatFrames)
    lateral_obs: bool = True            # append the drone's lane offset (the lane walls are invisible geofences)
    obs_norm_steps: int = 2000          # random-policy steps for ObservationNorm's statistics (0: off)
    hidden: list[int] = field(default_factory=lambda: [64, 64])  # policy and value MLPs
    # the image representations (eip, rgb): one NatureCNN whose features feed both the policy and the value head
    # (Stable-Baselines3 CnnPolicy's default, the paper's baselines; one CNN pass per minibatch); false: a CNN each
    shared_cnn: bool = True

    def __post_init__(self):
        from evrl.rl.representations import REPRESENTATIONS

        if self.name not in REPRESENTATIONS:
            raise ValueError(f"representation.name must be one of {sorted(REPRESENTATIONS)}, got {self.name!r}.")
        rep = REPRESENTATIONS[self.name]
        if self.evae is not None and (not rep.needs_evae or rep.evae_weights == "random"):
            what = "uses no eVAE" if not rep.needs_evae else "uses an untrained eVAE"
            raise ValueError(f"representation {self.name!r} {what}: representation.evae must be null, got "
                             f"{self.evae!r}.")
        _positive("representation.frame_stack", self.frame_stack)
        if self.obs_norm_steps < 0:
            raise ValueError(f"representation.obs_norm_steps must be >= 0, got {self.obs_norm_steps!r}.")


@dataclass
class PPOConfig:
    """PPO (TorchRL's Collector, GAE, ClipPPOLoss) and its schedules."""

    total_frames: int = 500_000
    frames_per_batch: int = 2048
    minibatch_size: int = 64            # paper: 32
    epochs: int = 8
    lr: float = 3e-4                    # paper: 1e-4 constant
    lr_schedule: Schedule = Schedule.linear
    reward_scale: float = 0.01          # PPO sees reward * reward_scale (logged returns stay unscaled)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    entropy_schedule: Schedule = Schedule.linear
    critic_coeff: float = 0.5
    critic_loss: CriticLoss = CriticLoss.smooth_l1  # ClipPPOLoss's loss_critic_type
    max_grad_norm: float = 0.5
    target_kl: float | None = 0.01      # stop a rollout's epochs past 1.5 x this (SB3's rule); None: off
    max_minutes: float | None = None    # stop training after this many minutes (then save and test)

    def __post_init__(self):
        for name in ("total_frames", "frames_per_batch", "minibatch_size", "epochs", "lr", "reward_scale"):
            _positive(f"ppo.{name}", getattr(self, name))
        _positive("ppo.target_kl", self.target_kl, allow_none=True)
        _positive("ppo.max_minutes", self.max_minutes, allow_none=True)


# periodic evaluations reset from seeds seed * 1000 + [0, eval_episodes), the final test from seed * 1000 + 500 + ...
VALIDATION_EPISODES_MAX = 500
# the first reset seed of the fresh-layout test, in the run (eval.fresh_test_episodes) and in evaluate_brp.py
FRESH_TEST_SEED = 20_000


@dataclass
class EvalConfig:
    """Validation during training and the final test on the held-out lane."""

    select: Select = Select.validation  # the delivered policy: best periodic validation success, or the last one
    eval_every: int = 10                # collector iterations between validations
    eval_episodes: int = 8
    final_eval_episodes: int = 40
    # the test of seeing: the delivered policy on this many fresh held-out layouts (from FRESH_TEST_SEED, as
    # evaluate_brp.py layouts=fresh num_envs=<env.num_envs> flies them); 0: none. The fixed lane's one layout has
    # straight gaps a blind policy flies through (docs/results/blind_corridor.md)
    fresh_test_episodes: int = 40
    # fly validations (and the fresh-layout test) in a second process while training goes on, this process giving
    # it one of its intra-op threads meanwhile (in line where it runs one: evrl.rl.background_eval); the same
    # numbers as in line (false)
    background: bool = True

    def __post_init__(self):
        _positive("eval.eval_every", self.eval_every)
        _positive("eval.final_eval_episodes", self.final_eval_episodes)
        if not 0 <= self.fresh_test_episodes:
            raise ValueError(f"eval.fresh_test_episodes must be >= 0 (0: no fresh-layout test), got "
                             f"{self.fresh_test_episodes!r}.")
        if not 0 < self.eval_episodes <= VALIDATION_EPISODES_MAX:
            raise ValueError(f"eval.eval_episodes must be in [1, {VALIDATION_EPISODES_MAX}] (its reset seeds must not "
                             f"reach the final test's), got {self.eval_episodes!r}.")


@dataclass
class LoggerConfig:
    """Where a run's numbers go and how often (in the run's own steps: PPO rollouts, eVAE optimiser steps)."""

    wandb_mode: WandbMode = WandbMode.offline  # offline: no account, no network (``wandb sync`` uploads later)
    checkpoint_every: int = 5           # steps between checkpoints: PPO rollouts, eVAE optimiser steps
    log_every: int = 50                 # eVAE optimiser steps between logged scalars (PPO logs every rollout)
    progress: bool = True               # tqdm bars


@dataclass
class CollectorConfig:
    """Where the training envs step (evrl.rl.collectors): in this process, in worker processes, or on Ray actors.

    Every worker builds ``env.num_envs`` courses with the whole observation pipeline (simulator, corruption,
    encoder), so only observations (25 floats a step for BRP) and the policy's weights cross between processes.
    """

    kind: CollectorKind = CollectorKind.single
    workers: int = 1                    # worker processes (multi_*) or Ray collector actors (ray)
    worker_threads: int = 1             # intra-op threads of each worker (its simulator, encoder and policy)
    ray_address: str | None = None      # ray: None starts a local Ray instance; "auto" or host:port joins a cluster
    ray_num_cpus: int | None = None     # ray, local instance: the CPUs it may use (None: Ray counts them)
    ray_sync: bool = True               # ray: every rollout gathers all actors' (on-policy); false: first come

    def __post_init__(self):
        _positive("collector.workers", self.workers)
        _positive("collector.worker_threads", self.worker_threads)
        _positive("collector.ray_num_cpus", self.ray_num_cpus, allow_none=True)
        if value(self.kind) == "single" and self.workers != 1:
            raise ValueError(f"collector.workers={self.workers} needs a multi-process collector (collector=multi_sync,"
                             f" multi_async or ray); collector=single steps its envs in this process.")


@dataclass
class PPOBRPConfig:
    """``recipes/ppo_brp.py``: PPO on a representation of the drone's event camera."""

    seed: int = 0
    out: str = "outputs/ppo_brp"
    device: str = "cpu"
    threads: str = "auto"              # intra-op threads: auto (the idle cores, evrl.rl.threads) or a count
    resume: str | None = None           # a run's checkpoints/last.pt: continue it with its saved config
    critic: CriticInput = CriticInput.observation  # privileged: the value network also reads the env's privileged entry
    env: EnvConfig = field(default_factory=EnvConfig)
    representation: RepresentationConfig = field(default_factory=RepresentationConfig)
    evae: EVAEConfig = field(default_factory=EVAEConfig)  # the pretraining when representation.evae is None
    evae_source: EVAESource = EVAESource.auto  # when representation.evae is None: shipped eVAE or pretraining
    eivae: EIVAEConfig = field(default_factory=EIVAEConfig)  # representation eivae's pretraining (cached by hash)
    evae_cache: str = "outputs/evae_cache"  # pretrained eVAEs, one directory per env version and config hash
    # (evae-v{N}-{hash}/evae.pt: evrl.rl.encoders.encoder_cache_dir)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    evae_logger: LoggerConfig = field(default_factory=lambda: LoggerConfig(checkpoint_every=500))  # the pretraining's

    def __post_init__(self):
        _threads("threads", self.threads)
        # validation resets from seed * 1000 + [0, eval_episodes): it must not fly the fresh-layout test's episodes
        first, n = int(self.seed) * 1000, self.eval.eval_episodes
        if self.eval.fresh_test_episodes and first < FRESH_TEST_SEED + self.eval.fresh_test_episodes \
                and FRESH_TEST_SEED < first + n:
            raise ValueError(f"seed={self.seed}: its validation episodes (reset seeds {first}-{first + n - 1}) would "
                             f"be the fresh-layout test's ({FRESH_TEST_SEED}-"
                             f"{FRESH_TEST_SEED + self.eval.fresh_test_episodes - 1}); pick another seed or set "
                             f"eval.fresh_test_episodes=0.")


@dataclass
class TrainEVAEConfig:
    """``recipes/train_evae.py``: pretrain an eVAE."""

    out: str = "outputs/evae"
    threads: str = "auto"              # intra-op threads: auto (the idle cores, evrl.rl.threads) or a count
    resume: str | None = None
    evae: EVAEConfig = field(default_factory=EVAEConfig)
    logger: LoggerConfig = field(default_factory=lambda: LoggerConfig(checkpoint_every=1000))

    def __post_init__(self):
        _threads("threads", self.threads)


@dataclass
class EvaluateConfig:
    """``recipes/evaluate_brp.py``: fly a trained policy."""

    checkpoint: str | None = None       # a ppo_brp.py checkpoint (checkpoints/best.pt: the delivered policy)
    lane: Lane = Lane.heldout           # heldout: the held-out lane; train: the training lanes with unseen layouts
    layouts: Layouts | None = None      # None: fixed on the held-out lane, fresh on the training lanes
    episodes: int = 40
    policy: EvalPolicy = EvalPolicy.greedy
    seed: int = FRESH_TEST_SEED         # start positions (and fresh layouts) are drawn from seed + episode
    num_envs: int = 8
    threads: str = "auto"              # intra-op threads: auto (the idle cores, evrl.rl.threads) or a count
    out: str | None = None              # where the result JSON goes; None: the checkpoint's run directory

    def __post_init__(self):
        _positive("episodes", self.episodes)
        _positive("num_envs", self.num_envs)
        _threads("threads", self.threads)


@dataclass
class EvaluateEVAEConfig:
    """``recipes/evaluate_evae.py``: what an eVAE learnt, on labelled held-out windows (evrl.rl.evae_quality)."""

    checkpoint: str | None = None       # an eVAE checkpoint (train_evae.py's checkpoints/last.pt, a cached evae.pt)
    data: str | None = None             # a labelled held-out EventDataset; None: outputs/evae_heldout/<camera, seed>
    collect_steps: int = 6000           # held-out env steps to collect when data is not there (split over courses)
    courses: list[Course] = field(default_factory=lambda: [Course.poles, Course.cones, Course.gates])
    collect_seed: int = 1000            # the held-out flights' seed (pretraining collects from seed 0 up)
    control_hz: float | None = None     # the held-out flights' control rate (one window each); None: the eVAE's own
    seed: int = 0                       # the probe's episode split, its MLP and the random eVAE's weights
    mlp_probe: bool = True              # also probe with a small MLP (beside the linear probe)
    threads: str = "auto"              # intra-op threads: auto (the idle cores, evrl.rl.threads) or a count
    out: str | None = None              # where the JSON and figures go; None: {checkpoint's run}/quality
    progress: bool = True

    def __post_init__(self):
        _positive("collect_steps", self.collect_steps)
        if self.control_hz is not None:
            _positive("control_hz", self.control_hz)
        _threads("threads", self.threads)


@dataclass
class RobustnessConfig:
    """``recipes/robustness.py``: one of the paper's robustness figures (evrl.rl.robustness.FIGURES) for some runs."""

    # 4b (control rate) | 4c (unseen obstacles) | 4d (threshold) | 4e | 4f | 4f_paper (noise, the paper code's axis)
    figure: str = "4e"
    runs: list[str] = field(default_factory=list)  # ppo_brp.py run directories (or multirun job directories)
    # one per run (after multiruns expand): the series a run joins, runs with one label pooled as its seeds;
    # default: the run's representation (so runs that differ otherwise, e.g. in their eVAE, need labels)
    labels: list[str] = field(default_factory=list)
    checkpoint: str = "best.pt"         # which checkpoint of each run: best.pt (the delivered policy) or last.pt
    episodes: int = 40                  # per run and condition, on the held-out lane with fresh layouts
    seed: int = 30_000                  # start positions and layouts (none the validation or the test used)
    num_envs: int = 8                   # episodes flown side by side
    cache: str = "outputs/robustness_cache"  # one JSON per (checkpoint SHA-256, condition): a sweep resumes
    out: str = "docs/results"           # fig{figure}.png and fig{figure}.md go here
    threads: str = "auto"              # intra-op threads: auto (the idle cores, evrl.rl.threads) or a count
    progress: bool = True

    def __post_init__(self):
        from evrl.rl.robustness import FIGURES

        if self.figure not in FIGURES:
            raise ValueError(f"figure must be one of {sorted(FIGURES)}, got {self.figure!r}.")
        if not self.runs:
            raise ValueError("runs must list ppo_brp.py run directories, e.g. runs=[outputs/a,outputs/b]; got [].")
        if self.checkpoint not in ("best.pt", "last.pt"):
            raise ValueError(f"checkpoint must be best.pt or last.pt, got {self.checkpoint!r}.")
        _positive("episodes", self.episodes)
        _positive("num_envs", self.num_envs)
        _threads("threads", self.threads)


@dataclass
class CompareRepresentationsConfig:
    """``recipes/compare_representations.py``: the representations figure (Fig. 4a) and table of many runs."""

    runs: list[str] = field(default_factory=list)  # run or multirun directories, or run records (archive_runs.py)
    out: str = "docs/results/fig4a"     # {out}.png, {out}.md, {out}.json (the claims) and {out}_claims.png
    title: str | None = None
    smooth: int = 10                    # the training-return panel's running mean, in rollouts
    margin: float = 0.05                # the equivalence margin on success rate (evrl.rl.statistics.tost)
    reps: int = 10000                   # bootstrap resamples per claim

    def __post_init__(self):
        if not self.runs:
            raise ValueError("runs must list ppo_brp.py run directories, e.g. runs=[outputs/a,outputs/b]; got [].")
        _positive("smooth", self.smooth)
        _positive("margin", self.margin)
        _positive("reps", self.reps)


@dataclass
class CompareRunsConfig:
    """``recipes/compare_runs.py``: curves and a table of several runs."""

    runs: list[str] = field(default_factory=list)  # run directories, or sweep directories (every run below them)
    labels: list[str] = field(default_factory=list)  # one per run (after sweeps expand); default: "seed N"
    out: str = "outputs/compare_runs.png"
    title: str | None = None
    smooth: int = 10                    # the training-return panel's running mean, in rollouts

    def __post_init__(self):
        if not self.runs:
            raise ValueError("runs must list ppo_brp.py run directories, e.g. runs=[outputs/a,outputs/b]; got [].")
        _positive("smooth", self.smooth)


@dataclass
class DAggerConfig:
    """The distillation's rounds (evrl.rl.distill): collect with the mixed policy, label, fit the student."""

    rounds: int = 12
    frames_per_round: int = 16384       # env steps a round collects (over env.num_envs courses side by side)
    beta: float = 1.0                   # the teacher's share of round 0's steps (then linear to 0)
    beta_rampdown_rounds: int = 4       # rounds over which beta falls to 0 (0: beta for ever)
    teacher: ExpertVariant = ExpertVariant.sensor  # sensor: what the camera could have seen; full: the whole lane
    teacher_horizon: float | None = 10.0  # the teacher plans around the parts this far ahead only (None: all known)
    target: DistillTarget = DistillTarget.argmax  # the teacher's choice carries its tie-break; soft targets split ties
    temperature: float = 0.1            # soft targets: softmax of -(cost to go - the best) / temperature (steps):
    # a needless 45-degree step costs ~0.29 steps of progress, so 0.1 gives it ~5% of the mass
    balance: float = 1.0                # class weights: (share of the labels)^-balance (1: every class alike; 0: none)
    updates_per_round: int = 500        # optimiser steps after each round, on samples of every label so far
    batch_size: int = 512
    lr: float = 1e-3
    buffer_size: int = 2_000_000        # labels kept (a bound that is reached is an error, not a silent drop)
    storage: Storage = Storage.tensor

    def __post_init__(self):
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"dagger.beta must be a probability in [0, 1], got {self.beta!r}.")
        for name in ("rounds", "frames_per_round", "updates_per_round", "batch_size", "buffer_size"):
            _positive(f"dagger.{name}", getattr(self, name))
        _positive("dagger.temperature", self.temperature)
        _positive("dagger.lr", self.lr)
        _positive("dagger.teacher_horizon", self.teacher_horizon, allow_none=True)
        if not 0.0 <= self.balance <= 1.0:
            raise ValueError(f"dagger.balance must be in [0, 1] (0: unweighted classes, 1: inversely to their share), "
                             f"got {self.balance!r}.")
        if self.beta_rampdown_rounds < 0:
            raise ValueError(f"dagger.beta_rampdown_rounds must be >= 0, got {self.beta_rampdown_rounds!r}.")


@dataclass
class DistillEvalConfig:
    """The distilled student's validation (selection) and test, each on fresh held-out layouts, flown alone."""

    val_episodes: int = 40              # after every round, from seed 40000 + 1000 * seed (never the test's layouts)
    test_episodes: int = 40             # the delivered student on fresh held-out layouts from FRESH_TEST_SEED
    select: Select = Select.validation  # validation: the round that flew its validation best; last: the last round

    def __post_init__(self):
        _positive("eval.val_episodes", self.val_episodes)
        _positive("eval.test_episodes", self.test_episodes)


@dataclass
class DistillConfig:
    """``recipes/distill.py``: DAgger from the privileged expert into a policy on a representation's observation."""

    seed: int = 0
    out: str = "outputs/distill"
    threads: str = "auto"
    resume: str | None = None           # a run's checkpoints/last.pt: continue it with its saved config
    env: EnvConfig = field(default_factory=EnvConfig)
    representation: RepresentationConfig = field(default_factory=RepresentationConfig)
    evae: EVAEConfig = field(default_factory=EVAEConfig)
    evae_source: EVAESource = EVAESource.auto
    eivae: EIVAEConfig = field(default_factory=EIVAEConfig)
    evae_cache: str = "outputs/evae_cache"
    dagger: DAggerConfig = field(default_factory=DAggerConfig)
    eval: DistillEvalConfig = field(default_factory=DistillEvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    evae_logger: LoggerConfig = field(default_factory=lambda: LoggerConfig(checkpoint_every=500))

    def __post_init__(self):
        _threads("threads", self.threads)


@dataclass
class CeilingConfig:
    """``recipes/ceiling.py``: the privileged expert on fresh held-out layouts, per course x rate x variant."""

    courses: list[Course] = field(default_factory=lambda: [Course.poles, Course.cones, Course.gates])
    control_hz: list[float] = field(default_factory=lambda: [45.0, 100.0, 200.0, 400.0])
    variants: list[ExpertVariant] = field(default_factory=lambda: [ExpertVariant.full, ExpertVariant.sensor])
    episodes: int = 200                 # fresh held-out layouts per cell
    seed: int = FRESH_TEST_SEED         # the first 40 layouts are the policies' fresh-layout test's
    num_envs: int = 8                   # side by side (the layouts depend on it: 8, as the policies' test)
    out: str = "docs/results/ceiling"   # {out}.md, {out}.json, {out}.png; cells cached in {out}_cells/
    threads: str = "1"

    def __post_init__(self):
        if not self.variants or not self.courses or not self.control_hz:
            raise ValueError(f"courses, control_hz and variants must not be empty, got {list(self.courses)!r}, "
                             f"{list(self.control_hz)!r} and {list(self.variants)!r}.")
        for hz in self.control_hz:
            _positive("control_hz", hz)
        _positive("episodes", self.episodes)
        _positive("num_envs", self.num_envs)
        _threads("threads", self.threads)


@dataclass
class DistillationReportConfig:
    """``recipes/distillation_report.py``: the distilled arms' page, claims and ceiling."""

    runs: list[str] = field(default_factory=list)  # distill.py run directories or their records (distill.run.json)
    out: str = "docs/results/distillation"  # {out}.md, {out}.json, {out}.png
    title: str | None = None
    ceiling: str | None = "docs/results/ceiling.json"  # recipes/ceiling.py's twin (None: no ceiling beside)
    margin: float = 0.05
    reps: int = 10000

    def __post_init__(self):
        if not self.runs:
            raise ValueError("runs must list distill.py run directories, e.g. runs=[runs/distill]; got [].")
        _positive("margin", self.margin)
        _positive("reps", self.reps)


@dataclass
class ArchiveRunsConfig:
    """``recipes/archive_runs.py``: each run's record (config, history, summary, evaluations) into a directory."""

    runs: list[str] = field(default_factory=list)  # run directories, or sweep directories (every run below them)
    names: list[str] = field(default_factory=list)  # one per run (after sweeps expand); default: the run's dir name
    out: str = "docs/results/runs"      # {out}/{name}.run.json

    def __post_init__(self):
        if not self.runs:
            raise ValueError("runs must list ppo_brp.py run directories, e.g. runs=[outputs/a,outputs/b]; got [].")


def value(x) -> str:
    """An enum member's value (a config's choice as the plain string it was given as); other values unchanged."""
    return x.value if isinstance(x, enum.Enum) else x


def job_dir_name(overrides: str, num: int | str) -> str:
    """A multirun job's directory name: its overrides (``representation=eip,seed=1``; a ``/`` in a value becomes
    ``_``), or ``job{num}-{hash}`` where they would make a name over 120 characters.

    Examples:
        >>> job_dir_name("representation=eip,seed=1", 3), job_dir_name("", 0)
        ('representation=eip,seed=1', 'job0')
        >>> job_dir_name("representation.evae=runs/a/evae.pt", 1)
        'representation.evae=runs_a_evae.pt'
    """
    name = str(overrides).replace("/", "_") or f"job{num}"
    return name if len(name) <= 120 else f"job{num}-{hashlib.sha256(name.encode()).hexdigest()[:10]}"


# the training recipes' multirun subdirectory (resolved where the launcher runs the job: evrl.rl.config is imported)
OmegaConf.register_new_resolver("evrl_job_dir", job_dir_name, replace=True)

# keys that do not change what a run computes, left out of a multirun job's directory name
SWEEP_NAME_EXCLUDES = ("out", "threads", "logger.progress", "logger.wandb_mode", "evae_logger.progress",
                       "evae_logger.wandb_mode", "evae_cache")


def register_configs() -> None:
    """Store the schemas in Hydra's ConfigStore: a recipe's YAML names its schema first in its defaults list."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    # every recipe: the run directory is the recipe's own `out` (Hydra keeps to the working directory and writes
    # no outputs/ of its own); its log goes to the terminal
    cs.store(name="evrl_hydra", package="_global_", node={
        "hydra": {"run": {"dir": "."}, "output_subdir": None, "job": {"chdir": False}}})
    # the training recipes' multiruns (-m): the sweep directory is `out`, each job's run directory is named by its
    # overrides (out/representation=eip,seed=1) and is the job's `out` (evrl.rl.sweeps.job_out)
    cs.store(name="evrl_hydra_runs", package="_global_", node={
        "hydra": {"sweep": {"dir": "${out}",
                            "subdir": "${evrl_job_dir:${hydra:job.override_dirname},${hydra:job.num}}"},
                  "job": {"config": {"override_dirname": {"exclude_keys": list(SWEEP_NAME_EXCLUDES)}}}}})
    for name, node in (("ppo_brp_schema", PPOBRPConfig), ("train_evae_schema", TrainEVAEConfig),
                       ("evaluate_schema", EvaluateConfig), ("compare_runs_schema", CompareRunsConfig),
                       ("evaluate_evae_schema", EvaluateEVAEConfig), ("robustness_schema", RobustnessConfig),
                       ("compare_representations_schema", CompareRepresentationsConfig),
                       ("archive_runs_schema", ArchiveRunsConfig), ("ceiling_schema", CeilingConfig),
                       ("distill_schema", DistillConfig), ("distillation_report_schema", DistillationReportConfig)):
        cs.store(name=name, node=node)


def to_config(cfg: DictConfig) -> Any:
    """The typed dataclass of a composed Hydra config, with every range check run."""
    return OmegaConf.to_object(cfg)


def as_dict(cfg) -> dict:
    """A config as plain JSON-able data (enums as their names): what checkpoints and summaries store."""
    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True, enum_to_str=True)


# Keys added after checkpoints were written, with the value every run before them had in effect (not a newer
# default): a checkpoint that lacks them is read with these, exactly what it was trained with.
IMPLIED_BEFORE_KEY = {"evae.use_time": True, "evae.context_norm": True, "evae.recon_loss": None,
                      "evae.target_mode": None, "evae.event_weight": 1.0, "evae.mixed_hz": [45.0, 400.0],
                      "evae.target_blur_px": 0.0, "evae.pool": "max", "evae.init": None, "evae.train_encoder": True,
                      "evae.collect_fresh_layouts": False,
                      "evae_source": "pretrain", "representation.shared_cnn": False, "critic": "observation",
                      "env.dead_pixel_redraw": "episode", "env.background_per_active": 0.0,
                      "eval.fresh_test_episodes": 0,
                      **{f"collector.{k}": v for k, v in as_dict(CollectorConfig()).items()},
                      **{f"eivae.{k}": v for k, v in dataclasses.asdict(EIVAEConfig()).items()}}


def from_dict(schema: type[T], data: dict, overrides: dict | None = None) -> T:
    """Rebuild a saved config; ``overrides`` (dotted key -> value) replace saved values, type-checked.

    A key the schema has and the saved config lacks (the checkpoint predates it) is refused, naming it,
    unless ``overrides`` give it or it is in :data:`IMPLIED_BEFORE_KEY` (a key whose value before it existed is
    known): a run never silently takes a newer default it was not trained with.
    """
    overrides = overrides or {}
    saved = _leaf_keys(data)
    implied = {k: v for k, v in IMPLIED_BEFORE_KEY.items() if k not in saved and k not in overrides
               and k in _leaf_keys(as_dict(schema()))}
    overrides = {**implied, **overrides}
    missing = sorted(k for k in _leaf_keys(as_dict(schema())) if k not in saved and k not in overrides)
    if missing:
        raise ValueError(f"the saved config has no value for {missing} (it predates these keys); pass them "
                         f"explicitly, e.g. {missing[0]}=...")
    merged = OmegaConf.merge(OmegaConf.structured(schema), data)
    for key, value in overrides.items():
        OmegaConf.update(merged, key, value, merge=False)
    return to_config(merged)


def _leaf_keys(data: dict, prefix: str = "") -> set[str]:
    keys = set()
    for k, v in data.items():
        if isinstance(v, dict) and v:
            keys |= _leaf_keys(v, f"{prefix}{k}.")
        else:
            keys.add(f"{prefix}{k}")
    return keys


# Keys added to a cached config after caches were written, left out of its hash at this value (what every config
# before them had in effect), so a cache made before the key existed keeps its name.
HASH_NEUTRAL = {"target_blur_px": 0.0, "init": None, "train_encoder": True, "collect_fresh_layouts": False,
                "pool": "max"}


def config_hash(cfg) -> str:
    """A short content hash of a config (sorted JSON): the name of what it produces, e.g. a cached eVAE."""
    data = as_dict(cfg) if dataclasses.is_dataclass(cfg) else cfg
    data = {k: v for k, v in data.items() if not (k in HASH_NEUTRAL and v == HASH_NEUTRAL[k])}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]
