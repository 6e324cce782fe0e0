"""EIVAE pretraining (the paper's image-VAE baseline): each control period's event image -> conv VAE -> itself.

:func:`train_eivae` mirrors :func:`~evrl.rl.evae_training.train_evae`'s run directory (``checkpoints/last.pt``
with optimiser and RNG states, so ``resume`` continues exactly; ``csv/``; reconstructions and training curves),
on the windows of the same collection (:func:`~evrl.rl.evae_training.load_or_collect_data`).
"""
from __future__ import annotations

import logging
import pathlib
import time

import torch
from tqdm.auto import tqdm

from evrl.checkpoints import load_checkpoint
from evrl.data import FixedTimeWindows
from evrl.loggers import RunLoggers
from evrl.modules.image_vae import EventImageVAE, EventImageVAEConfig
from evrl.plots import curves, reconstruction_grid
from evrl.rl.config import EIVAEConfig, LoggerConfig, as_dict, value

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
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start = 0
    if ckpt:
        optimizer.load_state_dict(ckpt["optimizer"])
        sampler.generator.set_state(ckpt["sampler_rng"])
        torch.set_rng_state(ckpt["torch_rng"])
        start = int(ckpt["step"])
    logs = RunLoggers(out, "train_eivae", value(logger.wandb_mode), config=as_dict(cfg),
                      run_id=ckpt.get("wandb_run_id") if ckpt else None)

    def save(step: int) -> None:
        model.save(ckpt_path, step=step, optimizer=optimizer.state_dict(), sampler_rng=sampler.generator.get_state(),
                   torch_rng=torch.get_rng_state(), train_config=as_dict(cfg), wandb_run_id=logs.run_id)

    history = {"step": [], "recon": [], "kl": [], "images_s": []}
    bar = tqdm(range(start, cfg.steps), desc="EIVAE", unit="step", disable=not logger.progress, initial=start,
               total=cfg.steps)
    t_last, n_images = time.perf_counter(), 0
    for step in bar:
        image = sampler.sample()["target"]  # the control period's event image: input and target
        recon, mu, logvar = model(image)
        losses = model.loss(recon, image, mu, logvar, model.config.kl_weight(step))
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        n_images += image.shape[0]
        if (step + 1) % logger.log_every == 0 or step + 1 == cfg.steps:
            rate = n_images / (time.perf_counter() - t_last)
            t_last, n_images = time.perf_counter(), 0
            scalars = {"recon": float(losses["recon"].detach()), "kl": float(losses["kl"].detach()),
                       "kl_weight": model.config.kl_weight(step), "images_per_s": rate}
            logs.log(scalars, step + 1)
            for k, v in (("step", step + 1), ("recon", scalars["recon"]), ("kl", scalars["kl"]), ("images_s", rate)):
                history[k].append(v)
            bar.set_postfix(recon=f"{scalars['recon']:.4f}", kl=f"{scalars['kl']:.2f}")
        if (step + 1) % logger.checkpoint_every == 0 or step + 1 == cfg.steps:
            save(step + 1)
    bar.close()

    model.eval()
    with torch.no_grad():
        image = FixedTimeWindows(ds, 1.0 / cfg.control_hz, 8, cfg.frame_mode, seed=123).sample()["target"]
        recon, _, _ = model(image, sample=False)
    model.train()
    reconstruction_grid(image, recon, out / "reconstructions.png", model.signed,
                        "EIVAE: event images vs reconstructions")
    if history["step"]:
        curves({"reconstruction loss": (history["step"], history["recon"]), "KL": (history["step"], history["kl"])},
               out / "training_curves.png", "optimiser step", "EIVAE training", logy=("reconstruction loss",))
    logs.close()
    return {"checkpoint": ckpt_path, "history": history, "model": model}
