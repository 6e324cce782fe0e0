"""The paper's robustness experiments (Fig. 4b-4f): trained policies flown under changed conditions.

    python recipes/robustness.py figure=4e runs=[outputs/brp_s0,outputs/brp_s1,outputs/eip_s0]   # dead pixels
    python recipes/robustness.py figure=4b runs=[...] episodes=40      # control rate 45-400 Hz, poles and cones
    python recipes/robustness.py figure=4c runs=[...] episodes=20      # unseen textures and shapes
    python recipes/robustness.py figure=4d runs=[...]                  # event threshold 0.1-0.5
    python recipes/robustness.py figure=4f runs=[...]                  # background activity
    python recipes/robustness.py figure=4f_paper runs=[...]            # noise on the paper code's axis
    python recipes/robustness.py figure=4e runs=[runs/fig4a]           # every run of a multirun (ppo_brp.py -m ...)
    python recipes/robustness.py figure=4b runs=[outputs/a,outputs/b] "labels=[eVAE A,eVAE B]"  # name the series
    python recipes/robustness.py figure=4b runs=[results/runs/a.run.json]  # redrawn from the cache, no checkpoint

Method: (1) each run's delivered policy (``checkpoints/best.pt``) is rebuilt from its checkpoint alone; (2) for
every condition of the figure (``evrl.rl.robustness.FIGURES``: env overrides such as ``dead_pixels=0.3``; the
camera keys a condition changes on purpose are allowed to differ from the encoder's training) it flies
``episodes`` episodes on the held-out lane, a fresh layout each, from ``seed``; each result is cached under the
checkpoint's SHA-256, so an interrupted sweep resumes, and a run record (``archive_runs.py``: it keeps the
hashes) redraws the figure from the cache once its run directory is gone; (3) per representation, the mean
success across its seeds with the Wilson 95% interval of the pooled episodes, and the distance with its standard
error, are drawn against the condition into ``{out}/fig{figure}.png``, with the tables in ``{out}/fig{figure}.md``.
"""
from __future__ import annotations

import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.rl.comparison import command_line, expand_runs
from evrl.rl.config import register_configs, to_config
from evrl.rl.robustness import FIGURES, SweptPolicy, run_sweep, write_figure
from evrl.rl.run_record import is_record, read_record
from evrl.rl.threads import set_threads

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


@hydra.main(version_base="1.3", config_path="config/robustness", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    set_threads(cfg.threads)
    figure = FIGURES[cfg.figure]
    checkpoints = []
    for run in expand_runs(cfg.runs):  # run directories, run records, or a multirun's out (every run below it)
        if is_record(run):  # its results come from the cache, under its checkpoint's hash
            sha = read_record(run)["checkpoints"].get(cfg.checkpoint)
            if sha is None:
                raise ValueError(f"runs: the record {str(run)!r} keeps no SHA-256 of checkpoints/{cfg.checkpoint}; "
                                 f"pass the run directory (archive_runs.py records the hashes of the checkpoints "
                                 f"it finds).")
            checkpoints.append(SweptPolicy(f"the record {str(run)!r}", None, sha))
            continue
        path = run / "checkpoints" / cfg.checkpoint
        if not path.is_file():
            raise FileNotFoundError(f"runs: {str(run)!r} has no checkpoints/{cfg.checkpoint}; expected a ppo_brp.py "
                                    f"run directory.")
        checkpoints.append(path)
    if cfg.labels and len(cfg.labels) != len(checkpoints):
        raise ValueError(f"labels must give one label per run; runs={list(cfg.runs)} hold {len(checkpoints)} runs, "
                         f"labels={list(cfg.labels)!r}.")
    rows = run_sweep(figure, checkpoints, cfg.episodes, cfg.seed, cfg.num_envs, cfg.cache, cfg.progress,
                     list(cfg.labels) or None)
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    result = write_figure(rows, figure, out / f"fig{cfg.figure}.png", out / f"fig{cfg.figure}.md",
                          command_line("robustness.py"))
    print(f"Fig. {cfg.figure} ({figure.title}): {len(rows)} evaluations of {len(checkpoints)} run(s); "
          f"{result['png']}, {result['md']}")
    return result


if __name__ == "__main__":
    main()
