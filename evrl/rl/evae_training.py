"""eVAE pretraining: events collected from drone flights -> windows -> reconstruction + annealed KL -> figures.

:func:`train_evae` is what ``recipes/train_evae.py`` runs and what :func:`evrl.rl.encoders.pretrained_evae`
runs for a policy recipe that was given no eVAE. A run directory holds ``checkpoints/last.pt`` (weights,
optimiser, RNG states: ``resume`` continues it exactly), ``csv/``, an offline ``wandb/`` run and the figures
(reconstructions, latent traces along a flight, sparsity invariance, training curves).
"""
from __future__ import annotations

import logging
import pathlib

import torch

from evrl import events as ev
from evrl.checkpoints import load_checkpoint
from evrl.data import EventDataset, FixedCountWindows, FixedTimeWindows
from evrl.data.collect import collect_events
from evrl.modules import EventVAE, EventVAEConfig
from evrl.plots import latent_traces, reconstruction_grid, sparsity_curve
from evrl.rl.config import EVAEConfig, LoggerConfig, value
from evrl.rl.vae_pretraining import fit_vae

log = logging.getLogger(__name__)


def load_or_collect_data(cfg: EVAEConfig, out: pathlib.Path, progress: bool = True) -> EventDataset:
    """``cfg.data``, or the dataset collected into ``{out}/data`` (collected first when it is not there, or when
    what is there was collected with other layouts than ``cfg.collect_fresh_layouts`` asks)."""
    path = pathlib.Path(cfg.data or out / "data")
    if (path / "meta.json").exists():
        ds = EventDataset(path)
        if cfg.data is not None and len(ds) >= 1:
            return ds
        fresh = bool(ds.meta.get("metadata", {}).get("randomize_layout", False))
        if cfg.data is None and len(ds) >= cfg.collect_steps and fresh == cfg.collect_fresh_layouts:
            return ds
    collect_events(path, cfg.collect_steps, courses=[value(c) for c in cfg.courses],
                   control_hz=cfg.control_hz, threshold=cfg.threshold, seed=cfg.seed, progress=progress,
                   overwrite=True, randomize_layout=cfg.collect_fresh_layouts)  # logs what it collected
    return EventDataset(path)


def make_sampler(cfg: EVAEConfig, ds: EventDataset, batch_size: int, target_mode: str, seed: int):
    """The training windows: fixed event count (the paper), one control period (what a policy's encoder sees) or
    mixed (each window one control period of a rate drawn log-uniformly from ``mixed_hz``)."""
    if cfg.window == "count":
        return FixedCountWindows(ds, cfg.events_per_window, batch_size, target_mode, seed=seed)
    if cfg.window == "mixed":
        slow, fast = sorted(float(hz) for hz in cfg.mixed_hz)
        return FixedTimeWindows(ds, (1.0 / fast, 1.0 / slow), batch_size, target_mode, seed=seed)
    return FixedTimeWindows(ds, 1.0 / cfg.control_hz, batch_size, target_mode, seed=seed)


def build_model(cfg: EVAEConfig, sensor_size) -> EventVAE:
    """The eVAE of ``cfg``; the camera it learnt from (threshold, control rate) travels in its config's extra, and
    for mixed windows the control rates they cover (``control_hz_range``: the rates a policy may run it at)."""
    extra = {"threshold": cfg.threshold, "control_hz": cfg.control_hz}
    if cfg.window == "mixed":
        extra["control_hz_range"] = sorted(float(hz) for hz in cfg.mixed_hz)
    return EventVAE(EventVAEConfig(
        sensor_size=sensor_size, use_polarity=cfg.use_polarity, widths=tuple(cfg.widths), latent_dim=cfg.latent_dim,
        use_time=cfg.use_time, context_norm=cfg.context_norm, recon_loss=cfg.recon_loss, target_mode=cfg.target_mode,
        event_weight=cfg.event_weight, target_blur_px=cfg.target_blur_px, pool=cfg.pool,
        kl_warmup_steps=cfg.kl_warmup_steps, kl_anneal_steps=cfg.kl_anneal_steps, kl_max_weight=cfg.kl_max_weight,
        extra=extra))


# the EventVAEConfig fields that fix the shapes of an eVAE's weights: an evae.init checkpoint must have this run's
ARCHITECTURE_KEYS = ("sensor_size", "use_polarity", "widths", "encoder_hidden", "latent_dim", "decoder_hidden",
                     "use_time", "context_norm", "pool")


def load_initial_weights(model: EventVAE, init: str | pathlib.Path) -> None:
    """Load the weights of the eVAE checkpoint ``init`` (a path or ``shipped:NAME``, its SHA-256 verified) into
    ``model``: a ``ValueError`` naming the field where its architecture differs from ``model``'s."""
    from evrl.rl.encoders import evae_payload  # (encoders runs this module's pretraining)

    payload = evae_payload(init)
    theirs = EventVAEConfig.from_dict(payload["config"])
    for key in ARCHITECTURE_KEYS:
        if getattr(theirs, key) != getattr(model.config, key):
            raise ValueError(f"evae.init={str(init)!r} is an eVAE with {key}={getattr(theirs, key)!r}, but this run "
                             f"builds {key}={getattr(model.config, key)!r}: set evae.{key} to match, or init from "
                             f"another eVAE.")
    model.load_state_dict(payload["state_dict"])


def write_figures(model: EventVAE, ds: EventDataset, cfg: EVAEConfig, out: pathlib.Path) -> dict:
    """Reconstructions, latent traces along the longest flight, and the latent's sparsity invariance."""
    model.eval()
    figs = {}
    with torch.no_grad():
        # (a) reconstructions of a fixed set of windows
        batch = make_sampler(cfg, ds, 8, model.config.target_mode, seed=123).sample()
        values, offsets = ev.to_csr(batch["events"])
        recon, _, _ = model(values, offsets, batch["event_window"], sample=False)
        figs["reconstructions"] = out / "reconstructions.png"
        blurred = model.config.target_blur_px > 0
        reconstruction_grid(model.target(batch["target"]), recon, figs["reconstructions"], model.signed,
                            events=batch["target"] if blurred else None)

        # (b) latents along one flight: one latent per control step of the longest episode
        _, steps = ds.tensordict()
        episodes = steps["episode"]
        longest = int(torch.bincount(episodes).argmax())
        idx = torch.nonzero(episodes == longest).squeeze(1)[:400]
        values, offsets, window = ds.steps(idx, relative=True)
        mu, _ = model.encode(values, offsets, window)
        figs["latent_traces"] = out / "latent_traces.png"
        latent_traces(mu, steps["window"][idx, 1].double().numpy() * 1e-6, figs["latent_traces"],
                      f"eVAE latents, episode {longest}, one window per control step")

        # (c) sparsity invariance: distance to the full-window latent when keeping k events
        gen = torch.Generator().manual_seed(7)
        n = cfg.events_per_window
        batch = FixedCountWindows(ds, n, 32, model.config.target_mode, seed=321).sample()
        values, offsets = ev.to_csr(batch["events"])
        full, _ = model.encode(values, offsets, batch["event_window"])
        kept = sorted({k for k in (5, 10, 20, 50, 100, 200, 500, 1000, 2000, n) if k <= n})
        mean, std = [], []
        for k in kept:
            rank = torch.rand(32, n, generator=gen).argsort(-1).argsort(-1)
            keep = (rank < k).reshape(-1)
            sub_v, sub_o = ev.filter_events(values, offsets, keep)
            mu_k, _ = model.encode(sub_v, sub_o, batch["event_window"])
            d = (mu_k - full).norm(dim=-1)
            mean.append(float(d.mean()))
            std.append(float(d.std()))
        scale = float(torch.cdist(full, full).sum() / (32 * 31))
        figs["sparsity"] = out / "sparsity_invariance.png"
        sparsity_curve(kept, mean, std, scale, figs["sparsity"])
    model.train()
    return {"figures": figs, "sparsity": dict(zip(kept, mean)), "between_windows": scale}


def train_evae(cfg: EVAEConfig, out: str | pathlib.Path, logger: LoggerConfig | None = None,
               resume: str | pathlib.Path | None = None) -> dict:
    """Pretrain an eVAE into the run directory ``out``; returns its checkpoint path, history and figures.

    Seeds torch from ``cfg.seed`` first (threads are the caller's). ``resume`` (a ``checkpoints/last.pt``)
    continues a stopped run: the same weights, optimiser and RNG states, so the result equals an unbroken run's.
    """
    logger = logger or LoggerConfig(checkpoint_every=1000)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    ckpt_path = out / "checkpoints" / "last.pt"

    # 1. data: event windows and their target images
    ds = load_or_collect_data(cfg, out, logger.progress)

    # 2. model and optimiser (or the stopped run's, with its RNG states)
    ckpt = load_checkpoint(resume, "evae") if resume else None
    model = EventVAE.from_payload(ckpt) if ckpt else build_model(cfg, ds.sensor_size)
    if cfg.init and not ckpt:  # start from another eVAE's weights (with a decoder for another target, say)
        load_initial_weights(model, cfg.init)
    if not cfg.train_encoder:
        model.freeze_encoder()
    sampler = make_sampler(cfg, ds, cfg.batch_size, model.config.target_mode, seed=cfg.seed)

    # 3. training: reconstruction + annealed KL
    def forward(batch):
        values, offsets = ev.to_csr(batch["events"])
        recon, mu, logvar = model(values, offsets, batch["event_window"])
        return recon, batch["target"], mu, logvar, values.shape[0]

    history, logs = fit_vae(model, sampler, forward, cfg, out, logger, ckpt, "train_evae", "eVAE", "events")

    # 4. figures a researcher looks at first
    result = write_figures(model, ds, cfg, out)
    logs.close()
    return {"checkpoint": ckpt_path, "history": history, "model": model, **result}
