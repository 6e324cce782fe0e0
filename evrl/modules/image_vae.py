"""EventImageVAE: a convolutional VAE on event images (the paper's EIVAE baseline), 8-d latent like the eVAE.

Where the eVAE reads the raw event stream, this VAE reads the control period's event image
(:func:`~evrl.transforms.frames.event_frame` of ``frame_mode``) and reconstructs it; a frozen EIVAE's latent mean,
the three latest stacked, is the policy input of representation ``eivae``.
"""
from __future__ import annotations

import pathlib
from dataclasses import asdict, dataclass, field

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from evrl.checkpoints import atomic_save, load_checkpoint
from evrl.modules.evae import RECON_LOSSES, kl_schedule, reparameterise, vae_loss

SIGNED_MODES = ("polarity", "time_weighted")
UNSIGNED_MODES = ("recency",)


@dataclass
class EventImageVAEConfig:
    """Everything needed to rebuild an :class:`EventImageVAE` (stored in every checkpoint).

    Args:
        sensor_size: ``(width, height)``; each a multiple of ``2 ** len(channels)``.
        frame_mode: the one-channel event image it encodes and reconstructs (``polarity``: the clamped sum of
            polarities, EIP's input; ``time_weighted``; ``recency``). Signed modes decode through tanh,
            ``recency`` through a sigmoid.
        channels: the encoder's convolutions (4x4, stride 2, ReLU), mirrored by the decoder's transposed ones.
        latent_dim: latent size.
        recon_loss: ``huber`` or ``mse`` (``bce`` for ``recency``); ``event_weight``: the loss weight of pixels
            that had an event (the others: 1), as :class:`~evrl.modules.EventVAEConfig`.
        kl_warmup_steps, kl_anneal_steps, kl_max_weight: the KL weight schedule of the eVAE.
    """

    sensor_size: tuple[int, int] = (64, 64)
    frame_mode: str = "polarity"
    channels: tuple[int, ...] = (16, 32, 64, 128)
    latent_dim: int = 8
    recon_loss: str = "huber"
    event_weight: float = 1.0
    kl_warmup_steps: int = 1000
    kl_anneal_steps: int = 4000
    kl_max_weight: float = 1e-5
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.sensor_size = tuple(int(s) for s in self.sensor_size)
        self.channels = tuple(int(c) for c in self.channels)
        if self.frame_mode not in SIGNED_MODES + UNSIGNED_MODES:
            raise ValueError(f"frame_mode must be one of {SIGNED_MODES + UNSIGNED_MODES}, got {self.frame_mode!r}.")
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels must list positive widths, got {self.channels}.")
        step = 2 ** len(self.channels)
        if len(self.sensor_size) != 2 or any(s < step or s % step for s in self.sensor_size):
            raise ValueError(f"sensor_size must be (width, height), each a multiple of {step} (2 ** len(channels)), "
                             f"got {self.sensor_size}.")
        if self.recon_loss not in RECON_LOSSES or (self.recon_loss == "bce" and self.signed):
            raise ValueError(f"recon_loss must be huber or mse (bce only for unsigned frame modes), got "
                             f"{self.recon_loss!r} with frame_mode={self.frame_mode!r}.")
        if self.latent_dim < 1 or not self.event_weight > 0:
            raise ValueError(f"latent_dim and event_weight must be positive, got {self.latent_dim} and "
                             f"{self.event_weight}.")

    @property
    def signed(self) -> bool:
        return self.frame_mode in SIGNED_MODES

    def kl_weight(self, step: int) -> float:
        return kl_schedule(step, self.kl_warmup_steps, self.kl_anneal_steps, self.kl_max_weight)


class EventImageVAE(nn.Module):
    """Event image ``[B, 1, H, W]`` -> ``(mu, logvar)`` ``[B, latent]`` -> image.

    Args:
        config: an :class:`EventImageVAEConfig` (or its fields as keyword arguments).

    Examples:
        >>> import torch
        >>> vae = EventImageVAE(sensor_size=(32, 32), channels=(4, 8))
        >>> recon, mu, logvar = vae(torch.zeros(3, 1, 32, 32))
        >>> recon.shape, mu.shape
        (torch.Size([3, 1, 32, 32]), torch.Size([3, 8]))
    """

    kind = "eivae"  # what a policy checkpoint's frozen-encoder payload says it holds

    def __init__(self, config: EventImageVAEConfig | None = None, **kwargs):
        super().__init__()
        self.config = config if config is not None else EventImageVAEConfig(**kwargs)
        c = self.config
        w, h = c.sensor_size
        widths = (1, *c.channels)
        down = []
        for a, b in zip(widths[:-1], widths[1:]):
            down += [nn.Conv2d(a, b, 4, stride=2, padding=1), nn.ReLU()]
        self.encoder = nn.Sequential(*down, nn.Flatten())
        scale = 2 ** len(c.channels)
        self._bottleneck = (c.channels[-1], h // scale, w // scale)
        flat = c.channels[-1] * (h // scale) * (w // scale)
        self.head = nn.Linear(flat, 2 * c.latent_dim)
        self.expand = nn.Linear(c.latent_dim, flat)
        up = []
        for a, b in zip(widths[::-1][:-1], widths[::-1][1:]):
            up += [nn.ConvTranspose2d(a, b, 4, stride=2, padding=1), nn.ReLU()]
        self.decoder = nn.Sequential(*up[:-1])  # no ReLU after the last layer: tanh / sigmoid below

    @property
    def signed(self) -> bool:
        return self.config.signed

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w, h = self.config.sensor_size
        if image.dim() != 4 or tuple(image.shape[1:]) != (1, h, w):
            raise ValueError(f"image must be [B, 1, {h}, {w}], got {tuple(image.shape)}.")
        mu, logvar = self.head(self.encoder(image)).chunk(2, -1)
        return mu, logvar

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        logits = self.decoder(torch.relu(self.expand(z)).reshape(-1, *self._bottleneck))
        return torch.tanh(logits) if self.signed else torch.sigmoid(logits)

    def forward(self, image: torch.Tensor, sample: bool = True):
        """``(reconstruction, mu, logvar)``; ``z`` is sampled when ``sample`` else ``z = mu``."""
        mu, logvar = self.encode(image)
        return self.decode(reparameterise(mu, logvar, sample)), mu, logvar

    def loss(self, recon: torch.Tensor, target: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             kl_weight: float) -> dict[str, torch.Tensor]:
        """Reconstruction (weighted mean per pixel) + ``kl_weight`` times the KL to N(0, I), as the eVAE's."""
        return vae_loss(recon, target, mu, logvar, kl_weight, self.config.recon_loss, self.config.event_weight)

    # ------------------------------------------------------------------ TensorDict interfaces and files
    def encoder_module(self, in_keys=("frame",), out_keys=("latent",)) -> TensorDictModule:
        """A ``TensorDictModule`` mapping an event image ``[*B, 1, H, W]`` to ``mu`` (deterministic)."""
        return TensorDictModule(_MeanImageEncoder(self), in_keys=list(in_keys), out_keys=list(out_keys))

    def payload(self) -> dict:
        return {"kind": self.kind, "config": asdict(self.config), "state_dict": self.state_dict()}

    @classmethod
    def from_payload(cls, payload: dict) -> EventImageVAE:
        """The model of a :meth:`payload` dict; the caller's torch RNG left as it was (as
        :meth:`evrl.modules.EventVAE.from_payload`)."""
        with torch.random.fork_rng(devices=[]):
            vae = cls(EventImageVAEConfig(**payload["config"]))
        vae.load_state_dict(payload["state_dict"])
        return vae

    def save(self, path: str | pathlib.Path, **extra) -> None:
        atomic_save({"format": 1, **self.payload(), **extra}, path)

    @classmethod
    def load(cls, path: str | pathlib.Path) -> EventImageVAE:
        return cls.from_payload(load_checkpoint(path, "eivae"))


class _MeanImageEncoder(nn.Module):
    def __init__(self, vae: EventImageVAE):
        super().__init__()
        self.vae = vae

    def forward(self, frame: torch.Tensor) -> torch.Tensor:
        batch = frame.shape[:-3]
        mu, _ = self.vae.encode(frame.reshape(-1, *frame.shape[-3:]).float())
        return mu.reshape(*batch, mu.shape[-1])
