"""The pretraining loop the eVAE and the EIVAE share: Adam, the resume state, logging, checkpoints, history.

A stopped run resumes exactly: the checkpoint holds the weights, the optimiser, the sampler's and torch's RNG
states and the step, and they are restored before the first batch is drawn.
"""
from __future__ import annotations

import pathlib
import time
from collections.abc import Callable

import torch
from tqdm.auto import tqdm

from evrl.loggers import RunLoggers
from evrl.plots import curves
from evrl.rl.config import LoggerConfig, as_dict, value


def fit_vae(model, sampler, forward: Callable, cfg, out: pathlib.Path, logger: LoggerConfig, ckpt: dict | None,
            run_name: str, label: str, unit: str) -> tuple[dict, RunLoggers]:
    """Train ``model`` for ``cfg.steps`` steps (from ``ckpt``'s step when resuming) on ``sampler``'s batches.

    ``forward(batch)`` gives ``(reconstruction, target, mu, logvar, n)``, ``n`` counting what the rate reports
    (``unit``: events, images). Writes ``{out}/checkpoints/last.pt`` every ``logger.checkpoint_every`` steps and
    at the end, and ``training_curves.png``; returns the history and the (open) loggers.
    """
    ckpt_path = out / "checkpoints" / "last.pt"
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)  # not a frozen part
    start = 0
    if ckpt:
        optimizer.load_state_dict(ckpt["optimizer"])
        sampler.generator.set_state(ckpt["sampler_rng"])
        torch.set_rng_state(ckpt["torch_rng"])
        start = int(ckpt["step"])
    logs = RunLoggers(out, run_name, value(logger.wandb_mode), config=as_dict(cfg),
                      run_id=ckpt.get("wandb_run_id") if ckpt else None)

    rate_key = f"{unit}_s"
    history = {"step": [], "recon": [], "kl": [], rate_key: []}
    if ckpt and "history" in ckpt:  # a resumed run's curves start where the run started, not at the resume
        history = {k: list(v) for k, v in ckpt["history"].items()}

    def save(step: int) -> None:
        model.save(ckpt_path, step=step, optimizer=optimizer.state_dict(), sampler_rng=sampler.generator.get_state(),
                   torch_rng=torch.get_rng_state(), train_config=as_dict(cfg), wandb_run_id=logs.run_id,
                   history=history)

    bar = tqdm(range(start, cfg.steps), desc=label, unit="step", disable=not logger.progress, initial=start,
               total=cfg.steps)
    t_last, count = time.perf_counter(), 0
    for step in bar:
        recon, target, mu, logvar, n = forward(sampler.sample())
        losses = model.loss(recon, target, mu, logvar, model.config.kl_weight(step))
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        count += n
        if (step + 1) % logger.log_every == 0 or step + 1 == cfg.steps:
            rate = count / (time.perf_counter() - t_last)
            t_last, count = time.perf_counter(), 0
            scalars = {"recon": float(losses["recon"].detach()), "kl": float(losses["kl"].detach()),
                       "kl_weight": model.config.kl_weight(step), f"{unit}_per_s": rate}
            logs.log(scalars, step + 1)
            for k, v in (("step", step + 1), ("recon", scalars["recon"]), ("kl", scalars["kl"]), (rate_key, rate)):
                history[k].append(v)
            bar.set_postfix(recon=f"{scalars['recon']:.4f}", kl=f"{scalars['kl']:.2f}")
        if (step + 1) % logger.checkpoint_every == 0 or step + 1 == cfg.steps:
            save(step + 1)
    bar.close()
    if history["step"]:
        curves({"reconstruction loss": (history["step"], history["recon"]), "KL": (history["step"], history["kl"])},
               out / "training_curves.png", "optimiser step", f"{label} training", logy=("reconstruction loss",))
    return history, logs
