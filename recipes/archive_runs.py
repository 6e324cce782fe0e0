"""Keep what a run's results rest on: each ``ppo_brp.py`` run's record, one small JSON file, in a directory you keep.

    python recipes/archive_runs.py "runs=[runs/eip_s1,runs/eip_s2]" out=docs/results/runs
    python recipes/archive_runs.py runs=[runs/fig4a] out=docs/results/runs   # every job of a multirun
    python recipes/compare_representations.py runs=[docs/results/runs]       # the figure, from the records alone

Method: (1) each run directory is read as the comparison recipes read it (``checkpoints/last.pt``: config and
history; ``summary.json``; the delivered policy's ``evaluate_brp.py`` results); (2) its record
(``evrl.rl.run_record``: those fields, no weights) is written atomically to ``{out}/{name}.run.json``, ``name``
the run directory's name unless ``names`` gives one per run. A rerun rewrites a run's record (a run that has since
finished, or gained an evaluation), and a run that has not finished is archived as it stands: its record has no
summary. Checkpoints stay in the run directory; the record keeps their SHA-256, so ``robustness.py`` redraws a
figure from a record and its cache, and only a condition never flown needs the checkpoint.
"""
from __future__ import annotations

import logging
import pathlib

import hydra
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.rl.comparison import expand_runs, load_run
from evrl.rl.config import register_configs, to_config
from evrl.rl.run_record import RECORD_SUFFIX, is_record, record_of, write_record

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)
log = logging.getLogger(__name__)


@hydra.main(version_base="1.3", config_path="config/archive_runs", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    runs = [r for r in expand_runs(cfg.runs) if not is_record(r)]  # records are already archived
    if not runs:
        raise ValueError(f"runs={list(cfg.runs)} hold no run directories (only records, which are archived already).")
    if cfg.names and len(cfg.names) != len(runs):
        raise ValueError(f"names must give one name per run; runs={list(cfg.runs)} hold {len(runs)} runs, "
                         f"names={list(cfg.names)!r}.")
    names = list(cfg.names) or [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ValueError(f"names must be distinct (pass names=[...]); the runs' directory names are {names!r}.")
    out = pathlib.Path(cfg.out)
    written = {}
    for name, run in zip(names, runs):
        record = record_of(load_run(run))
        path = out / f"{name}{RECORD_SUFFIX}"
        write_record(record, path)
        written[name] = path
        done = "finished" if record["summary"].get("final_success_rate") is not None else "not finished"
        log.info("%s -> %s (%s, %d env steps)", run, path, done, record["frames"])
    return {"records": written}


if __name__ == "__main__":
    main()
