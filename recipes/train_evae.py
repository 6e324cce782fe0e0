"""Pretrain the event VAE (eVAE) on simulated drone-flight events.

    python recipes/train_evae.py                               # paper-sized run (collects data first if needed)
    python recipes/train_evae.py preset=quick                  # a couple of minutes on 2 CPU cores
    python recipes/train_evae.py evae.use_polarity=false evae.steps=5000 out=outputs/evae_xy
    python recipes/train_evae.py resume=outputs/evae/checkpoints/last.pt   # continue a stopped run
    python recipes/train_evae.py evae.init=shipped:evae_full_notime_mixed evae.train_encoder=false \
        evae.use_time=false evae.window=mixed evae.target_mode=recency evae.target_blur_px=2  # a decoder, frozen latent

Method: (1) events are collected by flying the training courses with an exploratory policy through the
EventSimulator (each lane's one layout, or ``evae.collect_fresh_layouts=true``: obstacles placed afresh every
episode; or read from ``evae.data=PATH``); (2) windows of consecutive events are sampled with their
target event images; (3) the eVAE (event context network -> 8-d latent -> image decoder) is trained with
a reconstruction loss plus an annealed KL term; (4) figures: reconstructions, latent traces along a
flight, and the latent's invariance to the number of events seen.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.rl.config import register_configs
from evrl.rl.evae_training import train_evae
from evrl.rl.runs import resolve_train_evae_config
from evrl.rl.threads import set_threads

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


@hydra.main(version_base="1.3", config_path="config/train_evae", config_name="config")
def main(composed: DictConfig) -> None:
    # a new run, or resume=: the checkpoint's saved eVAE config and run directory
    cfg, _ = resolve_train_evae_config(composed, HydraConfig.get().overrides.task)
    set_threads(cfg.threads)
    result = train_evae(cfg.evae, cfg.out, cfg.logger, resume=cfg.resume)
    recon = result["history"]["recon"]
    print(f"eVAE: {cfg.evae.steps} steps, final recon {recon[-1] if recon else float('nan'):.4f}; checkpoint "
          f"{result['checkpoint']}; figures in {cfg.out}")


if __name__ == "__main__":
    main()
