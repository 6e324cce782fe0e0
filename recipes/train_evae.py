"""Pretrain the event VAE (eVAE) on simulated drone-flight events.

    python recipes/train_evae.py                       # paper-sized run (collects data first if needed)
    python recipes/train_evae.py preset=quick          # a couple of minutes on 2 CPU cores
    python recipes/train_evae.py representation=xy steps=5000 out=outputs/evae_xy
    python recipes/train_evae.py resume=outputs/evae/checkpoints/last.pt   # continue a stopped run

Method: (1) events are collected by flying the training courses with an exploratory policy through the
EventSimulator (or read from ``data=PATH``); (2) windows of consecutive events are sampled with their
target event images; (3) the eVAE (event context network -> 8-d latent -> image decoder) is trained with
a Huber reconstruction loss plus an annealed KL term; (4) figures: reconstructions, latent traces along a
flight, and the latent's invariance to the number of events seen.
"""
from __future__ import annotations

import os
import pathlib
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import torch
from tqdm.auto import tqdm

from evrl import events as ev
from evrl.config import parse_config, start_run
from evrl.data import EventDataset, FixedCountWindows, FixedTimeWindows
from evrl.data.collect import collect_events
from evrl.loggers import RunLoggers
from evrl.modules import EventVAE, EventVAEConfig
from evrl.plots import curves, latent_traces, reconstruction_grid, sparsity_curve

DEFAULTS = dict(
    out="outputs/evae",             # run directory: checkpoints/, csv/, wandb/, figures
    data=None,                      # an EventDataset directory; None: collect into {out}/data
    collect_steps=30000,            # env steps to collect when data is None (split over the courses)
    courses=("poles", "cones", "gates"),
    control_hz=200.0,
    threshold=0.2,                  # event camera contrast threshold (log units)
    representation="full",          # "full" (x, y, p; BRP-full) or "xy" (BRP-xy)
    widths=(64, 128, 1024),         # event context network, as in the paper's code
    latent_dim=8,
    steps=20000,                    # optimiser steps
    batch_size=50,                  # windows per batch (paper: 50)
    window="count",                 # "count": windows of events_per_window events (the paper); "step": one
                                    # control period (1 / control_hz), the windows EventEncoder sees in control
    events_per_window=2000,         # events per window (paper: 2000)
    lr=1e-3,
    kl_warmup_steps=1000,
    kl_anneal_steps=4000,
    kl_max_weight=1e-5,
    seed=0,
    threads=2,
    log_every=50,
    checkpoint_every=1000,
    wandb_mode="offline",           # offline (default), online or disabled
    resume=None,                    # a checkpoint to continue from
    progress=True,
)
PRESETS = {
    "quick": dict(collect_steps=1500, steps=300, batch_size=16, events_per_window=500, kl_warmup_steps=100,
                  kl_anneal_steps=100, log_every=20, checkpoint_every=100),
}


def load_or_collect_data(cfg) -> EventDataset:
    path = pathlib.Path(cfg["data"] or pathlib.Path(cfg["out"]) / "data")
    if (path / "meta.json").exists():
        ds = EventDataset(path)
        if len(ds) >= (cfg["collect_steps"] if cfg["data"] is None else 1):
            return ds
    summary = collect_events(path, cfg["collect_steps"], courses=cfg["courses"], control_hz=cfg["control_hz"],
                             threshold=cfg["threshold"], seed=cfg["seed"], progress=cfg["progress"], overwrite=True)
    print(f"collected {summary['steps']} steps, {summary['events']} events ({summary['events_per_step']:.0f}/step), "
          f"{summary['episodes']} episodes, {summary['disk_mb']:.1f} MB at {summary['path']}")
    return EventDataset(path)


def make_sampler(cfg, ds: EventDataset, batch_size: int, target_mode: str, seed: int):
    """The training windows: fixed event count (the paper) or one control period (what a policy's encoder sees)."""
    if cfg["window"] == "count":
        return FixedCountWindows(ds, cfg["events_per_window"], batch_size, target_mode, seed=seed)
    if cfg["window"] == "step":
        return FixedTimeWindows(ds, 1.0 / cfg["control_hz"], batch_size, target_mode, seed=seed)
    raise ValueError(f"window must be 'count' or 'step', got {cfg['window']!r}.")


def build_model(cfg, sensor_size) -> EventVAE:
    return EventVAE(EventVAEConfig(
        sensor_size=sensor_size, use_polarity=cfg["representation"] == "full", widths=tuple(cfg["widths"]),
        latent_dim=cfg["latent_dim"], kl_warmup_steps=cfg["kl_warmup_steps"], kl_anneal_steps=cfg["kl_anneal_steps"],
        kl_max_weight=cfg["kl_max_weight"], extra={"threshold": cfg["threshold"], "control_hz": cfg["control_hz"]}))


def save_checkpoint(path, model, optimizer, sampler, step, cfg, run_id):
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path, step=step, optimizer=optimizer.state_dict(), sampler_rng=sampler.generator.get_state(),
               torch_rng=torch.get_rng_state(), train_config=cfg, wandb_run_id=run_id)


def write_figures(model: EventVAE, ds: EventDataset, cfg, out: pathlib.Path) -> dict:
    model.eval()
    figs = {}
    with torch.no_grad():
        # (a) reconstructions of a fixed set of windows
        batch = make_sampler(cfg, ds, 8, model.config.target_mode, seed=123).sample()
        values, offsets = ev.to_csr(batch["events"])
        recon, _, _ = model(values, offsets, batch["event_window"], sample=False)
        figs["reconstructions"] = out / "reconstructions.png"
        reconstruction_grid(batch["target"], recon, figs["reconstructions"], model.signed)

        # (b) latents along one flight: one latent per control step of the longest episode
        _, steps = ds.tensordict()
        episodes = steps["episode"]
        longest = int(torch.bincount(episodes).argmax())
        idx = torch.nonzero(episodes == longest).squeeze(1)[:400]
        values, offsets, window = ds.steps(idx)
        mu, _ = model.encode(values, offsets, window)
        figs["latent_traces"] = out / "latent_traces.png"
        latent_traces(mu, window[:, 1].numpy(), figs["latent_traces"],
                      f"eVAE latents, episode {longest}, one window per control step")

        # (c) sparsity invariance: distance to the full-window latent when keeping k events
        gen = torch.Generator().manual_seed(7)
        n = cfg["events_per_window"]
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


def train(cfg: dict) -> dict:
    out = start_run(cfg)  # run directory, threads, seed

    # 1. data: event windows and their target images
    ds = load_or_collect_data(cfg)

    # 2. model and optimiser (or the stopped run's, with its RNG states)
    ckpt = torch.load(cfg["resume"], weights_only=False) if cfg["resume"] else None
    model = EventVAE(EventVAEConfig.from_dict(ckpt["config"])) if ckpt else build_model(cfg, ds.sensor_size)
    sampler = make_sampler(cfg, ds, cfg["batch_size"], model.config.target_mode, seed=cfg["seed"])
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    start = 0
    if ckpt:
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        sampler.generator.set_state(ckpt["sampler_rng"])
        torch.set_rng_state(ckpt["torch_rng"])
        start = int(ckpt["step"])
    logs = RunLoggers(out, "train_evae", cfg["wandb_mode"], config=cfg,
                      run_id=ckpt.get("wandb_run_id") if ckpt else None)

    # 3. training: reconstruction + annealed KL
    history = {"step": [], "recon": [], "kl": [], "events_s": []}
    bar = tqdm(range(start, cfg["steps"]), desc="eVAE", unit="step", disable=not cfg["progress"],
               initial=start, total=cfg["steps"])
    t_last, n_events = time.perf_counter(), 0
    for step in bar:
        batch = sampler.sample()
        values, offsets = ev.to_csr(batch["events"])
        recon, mu, logvar = model(values, offsets, batch["event_window"])
        losses = model.loss(recon, batch["target"], mu, logvar, model.config.kl_weight(step))
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        n_events += values.shape[0]
        if (step + 1) % cfg["log_every"] == 0 or step + 1 == cfg["steps"]:
            rate = n_events / (time.perf_counter() - t_last)
            t_last, n_events = time.perf_counter(), 0
            scalars = {"recon": float(losses["recon"].detach()), "kl": float(losses["kl"].detach()),
                       "kl_weight": model.config.kl_weight(step), "events_per_s": rate}
            logs.log(scalars, step + 1)
            for k, v in (("step", step + 1), ("recon", scalars["recon"]), ("kl", scalars["kl"]), ("events_s", rate)):
                history[k].append(v)
            bar.set_postfix(recon=f"{scalars['recon']:.4f}", kl=f"{scalars['kl']:.2f}")
        if (step + 1) % cfg["checkpoint_every"] == 0 or step + 1 == cfg["steps"]:
            save_checkpoint(out / "checkpoints" / "last.pt", model, optimizer, sampler, step + 1, cfg, logs.run_id)
    bar.close()

    # 4. figures a researcher looks at first
    result = write_figures(model, ds, cfg, out)
    if history["step"]:
        curves({"reconstruction loss": (history["step"], history["recon"]), "KL": (history["step"], history["kl"])},
               out / "training_curves.png", "optimiser step", "eVAE training", logy=("reconstruction loss",))
    logs.close()
    final = history["recon"][-1] if history["recon"] else float("nan")
    print(f"eVAE: {cfg['steps']} steps, final recon {final:.4f}; checkpoint {out / 'checkpoints' / 'last.pt'}; "
          f"figures in {out}")
    return {"checkpoint": out / "checkpoints" / "last.pt", "history": history, **result}


def main(argv=None) -> dict:
    return train(parse_config(DEFAULTS, sys.argv[1:] if argv is None else argv, PRESETS))


if __name__ == "__main__":
    main()
