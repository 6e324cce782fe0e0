"""EIVAE pretraining (the paper's image-VAE baseline): each control period's event image -> conv VAE -> itself.

:func:`train_eivae` mirrors :func:`~evrl.rl.evae_training.train_evae`'s run directory (``checkpoints/last.pt``
with optimiser and RNG states, so ``resume`` continues exactly; ``csv/``; reconstructions and training curves),
on the windows of the same collection (:func:`~evrl.rl.evae_training.load_or_collect_data`).
"""
from __future__ import annotations

import logging
import pathlib

import torch

from evrl.checkpoints import load_checkpoint
from evrl.data import FixedTimeWindows
from evrl.modules.image_vae import EventImageVAE, EventImageVAEConfig
from evrl.plots import reconstruction_grid
from evrl.rl.config import EIVAEConfig, LoggerConfig
from evrl.rl.vae_pretraining import fit_vae

log = logging.getLogger(__name__)


def build_image_vae(cfg: EIVAEConfig, sensor_size) -> EventImageVAE:
    """The EIVAE of ``cfg``; the camera it learnt from travels in its config's extra, as the eVAE's."""
    return EventImageVAE(EventImageVAEConfig(
        sensor_size=sensor_size, frame_mode=cfg.frame_mode, channels=tuple(cfg.channels), latent_dim=cfg.latent_dim,
        recon_loss=cfg.recon_loss, event_weight=cfg.event_weight, kl_warmup_steps=cfg.kl_warmup_steps,
        kl_anneal_steps=cfg.kl_anneal_steps, kl_max_weight=cfg.kl_max_weight,
        extra={"threshold": cfg.threshold, "control_hz": cfg.control_hz}))


def train_eivae(cfg: EIVAEConfig, out: str | pathlib.Path, logger: LoggerConfig | None = None,
                resume: str | pathlib.Path | None = None) -> dict:
    """Pretrain an EIVAE into the run directory ``out``; returns its checkpoint path, history and model."""
    from evrl.rl.evae_training import load_or_collect_data

    logger = logger or LoggerConfig(checkpoint_every=1000)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    ckpt_path = out / "checkpoints" / "last.pt"
    ds = load_or_collect_data(cfg, out, logger.progress)  # the eVAE's collection: same keys, same events
    ckpt = load_checkpoint(resume, "eivae") if resume else None
    model = EventImageVAE.from_payload(ckpt) if ckpt else build_image_vae(cfg, ds.sensor_size)
    sampler = FixedTimeWindows(ds, 1.0 / cfg.control_hz, cfg.batch_size, cfg.frame_mode, seed=cfg.seed)

    def forward(batch):
        image = batch["target"]  # the control period's event image: input and target
        recon, mu, logvar = model(image)
        return recon, image, mu, logvar, image.shape[0]

    history, logs = fit_vae(model, sampler, forward, cfg, out, logger, ckpt, "train_eivae", "EIVAE", "images")
    model.eval()
    with torch.no_grad():
        image = FixedTimeWindows(ds, 1.0 / cfg.control_hz, 8, cfg.frame_mode, seed=123).sample()["target"]
        recon, _, _ = model(image, sample=False)
    model.train()
    reconstruction_grid(image, recon, out / "reconstructions.png", model.signed,
                        "EIVAE: event images vs reconstructions")
    logs.close()
    return {"checkpoint": ckpt_path, "history": history, "model": model}
