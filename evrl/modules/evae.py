"""EventVAE: event context network -> 8-d latent -> event image, with its loss and checkpoints."""
from __future__ import annotations

import dataclasses
import pathlib
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F

from evrl import events as ev
from evrl.modules.context import EventContextNetwork
from evrl.transforms.frames import gaussian_blur

RECON_LOSSES = ("huber", "mse", "bce")
POOLS = ("max", "max_sum")


def reconstruction_loss(recon: torch.Tensor, target: torch.Tensor, kind: str, event_weight: float = 1.0,
                        hit: torch.Tensor | None = None) -> torch.Tensor:
    """The per-pixel ``kind`` loss (huber, mse, bce), its mean weighted ``event_weight`` at the pixels that had an
    event and 1 elsewhere: ``hit`` (boolean, the target's shape), by default where the target is nonzero (a blurred
    target is nonzero around its events too: pass the event image's own pixels)."""
    if recon.shape != target.shape:
        raise ValueError(f"recon {tuple(recon.shape)} and target {tuple(target.shape)} must have one shape.")
    if kind == "huber":
        per_pixel = F.smooth_l1_loss(recon, target, reduction="none")
    elif kind == "mse":
        per_pixel = F.mse_loss(recon, target, reduction="none")
    elif kind == "bce":
        per_pixel = F.binary_cross_entropy(recon.clamp(1e-6, 1 - 1e-6), target, reduction="none")
    else:
        raise ValueError(f"kind must be one of {RECON_LOSSES}, got {kind!r}.")
    if event_weight == 1.0:
        return per_pixel.mean()
    if hit is None:
        hit = target != 0
    elif hit.shape != target.shape:
        raise ValueError(f"hit {tuple(hit.shape)} must have the target's shape {tuple(target.shape)}.")
    weight = 1.0 + (event_weight - 1.0) * hit.to(per_pixel.dtype)
    return (weight * per_pixel).sum() / weight.sum()


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over the latent, averaged over the batch."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean()


def vae_loss(recon: torch.Tensor, target: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor, kl_weight: float,
             kind: str, event_weight: float = 1.0, hit: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``{"loss", "recon", "kl"}``: :func:`reconstruction_loss` + ``kl_weight`` x :func:`kl_divergence`."""
    rec = reconstruction_loss(recon, target, kind, event_weight, hit)
    kl = kl_divergence(mu, logvar)
    return {"loss": rec + kl_weight * kl, "recon": rec, "kl": kl}


def reparameterise(mu: torch.Tensor, logvar: torch.Tensor, sample: bool = True) -> torch.Tensor:
    """``z = mu + eps * exp(logvar / 2)`` with ``eps ~ N(0, I)`` when ``sample``, else ``mu``."""
    return mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu


def kl_schedule(step: int, warmup_steps: int, anneal_steps: int, max_weight: float) -> float:
    """The KL weight at ``step``: 0 for ``warmup_steps``, then linear up to ``max_weight`` over ``anneal_steps``."""
    if step < warmup_steps:
        return 0.0
    return max_weight * min(1.0, (step - warmup_steps) / max(anneal_steps, 1))


@dataclass
class EventVAEConfig:
    """Everything needed to rebuild an :class:`EventVAE` (stored in every checkpoint).

    Args:
        sensor_size: ``(width, height)`` of the events and of the decoded image.
        use_polarity: BRP-full (``True``: inputs ``x, y, p``, signed target, tanh output) or BRP-xy
            (``False``: inputs ``x, y``, unsigned target, sigmoid output).
        widths: event context network widths.
        encoder_hidden: hidden width of the two-layer encoder head.
        latent_dim: latent size.
        decoder_hidden: hidden widths of the two-layer decoder.
        use_time: add the temporal embedding of normalised time (window end = 1).
        context_norm: batch-normalise the pooled context before the encoder head. The time code's maxima
            are nearly the same in every window, so raw contexts differ little between windows and the
            latent collapses early in training (measured: latent std 0.02 vs 0.9 after 300 steps on flight
            data). Only the head sees it (the event network stays per event); at inference (``eval()``,
            as ``EventEncoder`` runs it) running statistics are used, so a window's latent never depends on
            its batch.
        recon_loss: ``"huber"``, ``"mse"`` or ``"bce"`` (``"bce"`` needs ``use_polarity=False``). Default:
            Huber for signed targets (the paper's code), BCE for unsigned ones: on sparse [0, 1] targets a
            sigmoid trained with Huber saturates to the all-zero image (its gradient vanishes), BCE does not.
        target_mode: the :class:`~evrl.transforms.EventsToFrame` mode of the decoder's target
            (default: ``"time_weighted"`` with polarity, ``"recency"`` without).
        event_weight: the reconstruction loss's weight of the pixels that had an event, the others weighing 1
            (the loss is the weighted mean). A control period lights a few percent of the pixels, so at 1 the
            all-blank image is already a low loss; a larger weight makes missing an event cost more.
        target_blur_px: the decoder's target is the ``target_mode`` event image blurred by a Gaussian of this
            many pixels (:func:`~evrl.transforms.frames.gaussian_blur`; 0: none): the event density around each
            pixel instead of which pixels fired in this one window, a draw that no code of the scene predicts
            (docs/results/evae.md). ``event_weight`` still weighs the pixels that had an event.
        pool: how the window's per-event features become the head's input. ``"max"`` (the paper's): their
            max per channel, the context of :class:`~evrl.modules.EventContextNetwork`. ``"max_sum"``: that max
            beside the **sum** over the window's events of the same features (``2 x widths[-1]`` numbers into the
            head). A max cannot count (a pixel that fired once and one that fired ten times give the same
            maximum) while the targets are sums over the events; a sum of per-event features is a learnt linear
            map of the window's event histogram, which is what the best linear code of the targets reads
            (docs/results/evae.md). Needs ``use_time=False`` (the sum is taken over the code table, per distinct
            input, not per event) and ``context_norm=True`` (the sum grows with the window's events: the batch
            norm gives it its scale). Still symmetric in the events, exact in any order.
        kl_warmup_steps, kl_anneal_steps, kl_max_weight: the KL weight is 0 for ``kl_warmup_steps`` steps,
            then rises linearly to ``kl_max_weight`` over ``kl_anneal_steps`` steps (the paper's code: 1000
            steps at 0, then up to 1e-5).
    """

    sensor_size: tuple[int, int] = (64, 64)
    use_polarity: bool = True
    widths: tuple[int, int, int] = (64, 128, 1024)
    encoder_hidden: int = 256
    latent_dim: int = 8
    decoder_hidden: tuple[int, int] = (128, 256)
    use_time: bool = True
    context_norm: bool = True
    recon_loss: str | None = None
    target_mode: str | None = None
    kl_warmup_steps: int = 1000
    kl_anneal_steps: int = 4000
    kl_max_weight: float = 1e-5
    event_weight: float = 1.0
    target_blur_px: float = 0.0
    pool: str = "max"
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.sensor_size = tuple(int(s) for s in self.sensor_size)
        self.widths = tuple(int(w) for w in self.widths)
        self.decoder_hidden = tuple(int(w) for w in self.decoder_hidden)
        if self.recon_loss is None:
            self.recon_loss = "huber" if self.use_polarity else "bce"
        if self.recon_loss not in RECON_LOSSES:
            raise ValueError(f"recon_loss must be one of {RECON_LOSSES}, got {self.recon_loss!r}.")
        if self.recon_loss == "bce" and self.use_polarity:
            raise ValueError("recon_loss='bce' needs targets in [0, 1]: use it with use_polarity=False.")
        if self.target_mode is None:
            self.target_mode = "time_weighted" if self.use_polarity else "recency"
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be positive, got {self.latent_dim}.")
        if not self.event_weight > 0:
            raise ValueError(f"event_weight must be positive, got {self.event_weight}.")
        self.target_blur_px = float(self.target_blur_px)
        if not 0 <= self.target_blur_px <= 16:
            raise ValueError(f"target_blur_px must lie in [0, 16] pixels (0: no blur), got {self.target_blur_px}.")
        if self.pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {self.pool!r}.")
        if self.pool == "max_sum" and (self.use_time or not self.context_norm):
            raise ValueError(f"pool='max_sum' needs use_time=False and context_norm=True (the sum is taken per "
                             f"distinct event input, and the batch norm scales it), got use_time={self.use_time}, "
                             f"context_norm={self.context_norm}.")
        from evrl.transforms.frames import MODES

        if self.target_mode not in MODES or self.target_mode in ("count", "time_surface", "voxel_grid"):
            raise ValueError(f"target_mode must be a one-channel EventsToFrame mode (polarity, time_weighted, "
                             f"recency), got {self.target_mode!r}.")
        if not self.use_polarity and self.target_mode in ("polarity", "time_weighted"):
            raise ValueError(f"target_mode={self.target_mode!r} is signed: it needs use_polarity=True (the decoder "
                             f"of an eVAE without polarity ends in a sigmoid).")

    @classmethod
    def from_dict(cls, config: dict) -> EventVAEConfig:
        """The config stored in a checkpoint (older checkpoints, written before ``context_norm``, had none)."""
        return cls(**{"context_norm": False, **config})

    def kl_weight(self, step: int) -> float:
        return kl_schedule(step, self.kl_warmup_steps, self.kl_anneal_steps, self.kl_max_weight)


class EventVAE(nn.Module):
    """The event VAE of Vemprala et al. (2021): raw events -> ``(mu, logvar)`` -> ``z`` -> event image.

    ``encode`` returns ``(mu, logvar)``; ``mu`` is what a policy should see (in ``eval()`` mode the latent of a
    window does not depend on its batch); ``forward`` samples ``z`` with the reparameterisation trick. The decoder is two dense layers to an ``H x W`` image
    (sigmoid for unsigned targets, tanh for signed ones).

    Args:
        config: an :class:`EventVAEConfig` (or its fields as keyword arguments).

    Examples:
        >>> import torch
        >>> from evrl.modules import EventVAE
        >>> vae = EventVAE(sensor_size=(32, 32), use_polarity=False, widths=(16, 32, 64)).eval()
        >>> table = torch.tensor([[3.0, 4.0, 0.5, 1.0], [10.0, 2.0, 1.0, -1.0]])
        >>> mu, logvar = vae.encode(table, torch.tensor([0, 2]), torch.tensor([[0.0, 1.0]]))
        >>> mu.shape, vae.decode(mu).shape
        (torch.Size([1, 8]), torch.Size([1, 1, 32, 32]))
    """

    def __init__(self, config: EventVAEConfig | None = None, **kwargs):
        super().__init__()
        if config is None:
            config = EventVAEConfig(**kwargs)
        elif kwargs:
            raise ValueError(f"pass either a config or keyword arguments, not both (got {sorted(kwargs)}).")
        self.config = config
        c = config
        self.context = EventContextNetwork(c.sensor_size, c.use_polarity, c.widths, c.use_time)
        pooled = c.widths[-1] * (2 if c.pool == "max_sum" else 1)
        norm = [nn.BatchNorm1d(pooled)] if c.context_norm else []
        self.encoder_head = nn.Sequential(*norm, nn.Linear(pooled, c.encoder_hidden), nn.ReLU(),
                                          nn.Linear(c.encoder_hidden, 2 * c.latent_dim))
        w, h = c.sensor_size
        self.decoder = nn.Sequential(nn.Linear(c.latent_dim, c.decoder_hidden[0]), nn.ReLU(),
                                     nn.Linear(c.decoder_hidden[0], c.decoder_hidden[1]), nn.ReLU(),
                                     nn.Linear(c.decoder_hidden[1], w * h))
        self.encoder_frozen = False

    def freeze_encoder(self) -> EventVAE:
        """Keep the encoder (the context network and its head) as it is from now on: its weights get no gradient
        and it stays in ``eval()`` mode whatever :meth:`train` is asked (its batch norm uses the running
        statistics, as a policy's encoder does), so only the decoder learns. Returns the model."""
        self.encoder_frozen = True
        for p in (*self.context.parameters(), *self.encoder_head.parameters()):
            p.requires_grad_(False)
        return self.train(self.training)

    def train(self, mode: bool = True) -> EventVAE:
        super().train(mode)
        if self.encoder_frozen:
            self.context.eval()
            self.encoder_head.eval()
        return self

    @property
    def signed(self) -> bool:
        return self.config.use_polarity

    def encode(self, values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor):
        """``(mu, logvar)`` ``[N, latent]`` of the ``N`` windows of a CSR table."""
        pooled = self.context.forward_ragged(values, offsets, window, with_sum=self.config.pool == "max_sum")
        stats = self.encoder_head(pooled)
        mu, logvar = stats.chunk(2, -1)
        return mu, logvar.clamp(-20.0, 10.0)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        w, h = self.config.sensor_size
        logits = self.decoder(z).reshape(*z.shape[:-1], 1, h, w)
        return torch.tanh(logits) if self.signed else torch.sigmoid(logits)

    def forward(self, values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor, sample: bool = True):
        """``(reconstruction, mu, logvar)``; ``z`` is sampled when ``sample`` else ``z = mu``."""
        mu, logvar = self.encode(values, offsets, window)
        return self.decode(reparameterise(mu, logvar, sample)), mu, logvar

    def target(self, events_image: torch.Tensor) -> torch.Tensor:
        """The decoder's target from the ``target_mode`` event image ``[N, 1, H, W]`` of the windows: the image
        itself, or blurred by ``target_blur_px``."""
        return gaussian_blur(events_image, self.config.target_blur_px)

    def loss(self, recon: torch.Tensor, events_image: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             kl_weight: float) -> dict[str, torch.Tensor]:
        """Reconstruction of :meth:`target` (mean per pixel, the event pixels of ``events_image`` weighted
        ``event_weight``) + ``kl_weight`` times the KL to N(0, I) (mean over windows)."""
        return vae_loss(recon, self.target(events_image), mu, logvar, kl_weight, self.config.recon_loss,
                        self.config.event_weight, hit=events_image != 0)

    # ------------------------------------------------------------------ TensorDict interfaces
    def encoder_module(self, in_keys=("events", "event_window"), out_keys=("latent",)) -> TensorDictModule:
        """A ``TensorDictModule`` mapping ragged events + window to ``mu`` (deterministic)."""
        return TensorDictModule(_MeanEncoder(self), in_keys=list(in_keys), out_keys=list(out_keys))

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str | pathlib.Path, **extra) -> None:
        """Write weights with the full config (and any ``extra`` entries, e.g. the training step), atomically."""
        from evrl.checkpoints import atomic_save

        atomic_save({"kind": "evae", "format": 1, **self.payload(), **extra}, path)

    def payload(self) -> dict:
        """What rebuilds this model anywhere: its config and weights (:meth:`from_payload` reads it)."""
        return {"config": dataclasses.asdict(self.config), "state_dict": self.state_dict()}

    @classmethod
    def from_payload(cls, payload: dict) -> EventVAE:
        """The model of a :meth:`payload` dict (a checkpoint's, or one embedded in a policy checkpoint).

        The caller's torch RNG is left as it was (the layers' random initial weights, which the payload's replace,
        draw from a fork of it): building an env that embeds the eVAE, here or in another process, draws nothing
        from the run's stream."""
        with torch.random.fork_rng(devices=[]):
            model = cls(EventVAEConfig.from_dict(payload["config"]))
        model.load_state_dict(payload["state_dict"])
        return model

    @classmethod
    def load(cls, path: str | pathlib.Path, map_location: str | torch.device = "cpu") -> EventVAE:
        """Rebuild a model from a checkpoint written by :meth:`save` (needs nothing else).

        A missing, empty, truncated or foreign file (a policy checkpoint, say) is an error naming the file.
        """
        from evrl.checkpoints import load_checkpoint

        return cls.from_payload(load_checkpoint(path, "evae", map_location=map_location))


class _MeanEncoder(nn.Module):
    """events carrier + window -> mu (what ``EventVAE.encoder_module`` wraps)."""

    def __init__(self, vae: EventVAE):
        super().__init__()
        self.vae = vae

    def forward(self, events: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        values, offsets = ev.to_csr(events)
        mu, _ = self.vae.encode(values, offsets, window.reshape(-1, 2))
        return mu if events.is_nested else mu[0]
