"""What a pretrained eVAE learnt: reconstructions and a latent probe on held-out flights, beside a random eVAE.

    python recipes/evaluate_evae.py checkpoint=outputs/evae/checkpoints/last.pt
    python recipes/evaluate_evae.py checkpoint=outputs/evae_cache/evae-v2-<hash>/evae.pt out=outputs/evae_quality
    python recipes/evaluate_evae.py checkpoint=evrl/assets/evae_full_notime_200hz.pt control_hz=45  # another rate

Method: (1) held-out flights are collected once with labels (the held-out lane, obstacles placed afresh every
episode, seeds no pretraining used; per step the lane offset and the nearest visible obstacle's distance and
bearing) on the eVAE's own camera (threshold; its control rate unless ``control_hz`` names another: windows of
another length than it trained on, as a policy flown at that rate gives it); (2) the eVAE encodes every control period and
decodes its latent mean; (3) reconstruction error over that of the mean target image, and the AUROC and IoU of the
pixels that had an event, per course; (4) linear and MLP probes from the 8-d latent to the labels, fit on 70% of
the episodes and scored by R² on the rest, and both cross-validated over 5 folds of flights (out-of-fold R², each
fold's value, and the eVAE's gain over the others fold by fold), for the eVAE, for an untrained eVAE of the same
shape and for the raw 8x8 event counts;
(5) ``evae_quality.json``, reconstructions per course and the probe's bars are written to ``out``.
"""
from __future__ import annotations

import json
import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
import torch
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes
from evrl.modules import EventVAE
from evrl.rl.config import as_dict, register_configs, to_config, value
from evrl.rl.evae_quality import evaluate_evae, heldout_dataset, write_quality_figures
from evrl.rl.threads import set_threads

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


@hydra.main(version_base="1.3", config_path="config/evaluate_evae", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    if not cfg.checkpoint:
        raise ValueError("checkpoint must name an eVAE checkpoint, e.g. checkpoint=outputs/evae/checkpoints/last.pt; "
                         "got None.")
    set_threads(cfg.threads)
    ckpt = pathlib.Path(cfg.checkpoint)
    model = EventVAE.load(ckpt)
    camera = model.config.extra
    rate = float(cfg.control_hz or camera.get("control_hz", 200.0))  # another rate: windows it did not train on
    ds = heldout_dataset(cfg.data, cfg.collect_steps, [value(c) for c in cfg.courses], rate,
                         float(camera.get("threshold", 0.2)), cfg.collect_seed, cfg.progress)
    with torch.random.fork_rng():
        torch.manual_seed(cfg.seed)
        untrained = EventVAE(model.config)
    result = evaluate_evae(model, ds, untrained, seed=cfg.seed, mlp=cfg.mlp_probe)
    out = pathlib.Path(cfg.out) if cfg.out else ckpt.parent.parent / "quality"
    figures = write_quality_figures(model, ds, result, out)
    result.update(checkpoint=str(ckpt), data=str(ds.path), config=as_dict(cfg),
                  figures={k: str(v) for k, v in figures.items()})
    atomic_write_bytes(json.dumps(result, indent=1).encode(), out / "evae_quality.json")
    rec, probe = result["reconstruction"], result["probe"]
    print(f"eVAE {ckpt}: recon/mean-image error " + ", ".join(f"{c} {m['recon_ratio']:.3f}" for c, m in rec.items())
          + f" (best rank-{model.config.latent_dim} linear code: "
          + ", ".join(f"{c} {m['rank_k_ratio']:.3f}" for c, m in rec.items()) + ")"
          + (f" of the target blurred by {model.config.target_blur_px:g} px (against the event image itself: "
             + ", ".join(f"{c} {m['recon_ratio_unblurred']:.3f}" for c, m in rec.items()) + ")"
             if model.config.target_blur_px > 0 else "")
          + f"; event AUROC {rec['all']['auroc']:.3f}; bearing R² linear {probe['evae']['linear']['obstacle_bearing']:.3f}"
          f" (random eVAE {probe['random_evae']['linear']['obstacle_bearing']:.3f})" + _cv_summary(result)
          + f"; {out / 'evae_quality.json'}")
    return result


def _cv_summary(result: dict) -> str:
    cv = result.get("probe_cv")
    if not cv:
        return ""
    def one(name: str, probe: str = "") -> str:
        folds = [f for f in cv[name][f"{probe}fold_r2"]["obstacle_bearing"] if f == f]
        spread = f" [{min(folds):.2f}, {max(folds):.2f}]" if folds else ""
        return f"{cv[name][f'{probe}r2']['obstacle_bearing']:.3f}{spread}"
    line = (f"; cross-validated over {cv['evae']['folds']} folds of flights: bearing {one('evae')}, random eVAE "
            f"{one('random_evae')}")
    if "mlp_r2" in cv["evae"]:
        line += f"; MLP {one('evae', 'mlp_')}, random eVAE {one('random_evae', 'mlp_')}"
    gain = result.get("probe_cv_paired", {}).get("random_evae", {})
    for probe, g in gain.items():  # the eVAE over the random eVAE, fold by fold (the same flights)
        folds = [f for f in g["obstacle_bearing"] if f == f]
        if folds:
            line += f"; {probe} gain over random per fold [{min(folds):+.2f}, {max(folds):+.2f}]"
    return line


if __name__ == "__main__":
    main()
