"""Compare ppo_brp.py runs (e.g. three seeds): one figure with every run's curves, and a markdown table.

    python recipes/compare_runs.py runs=[outputs/ppo_brp_seed0,outputs/ppo_brp_seed1,outputs/ppo_brp_seed2]
    python recipes/compare_runs.py runs=[outputs/a,outputs/b] "labels=[lr 3e-4,lr 1e-4]" out=cmp.png
    python recipes/compare_runs.py runs=[outputs/ppo_brp]      # every job of a multirun (ppo_brp.py -m seed=0,1,2)

Method: (1) each run directory's ``checkpoints/last.pt`` (or a run record, ``*.run.json``:
``evrl.rl.run_record``) gives its config and history (training returns, the
periodic validations); its ``summary.json`` (written when a run finishes) the final test of the delivered policy
with its 95% interval (and the last policy's), wall time and env steps/s; the delivered checkpoint's
``eval_heldout_fresh[_best].json`` / ``eval_train[_best].json`` (``evaluate_brp.py layouts=fresh`` /
``lane=train``) the success on unseen layouts, where present; (2) the curves of all runs are drawn on shared
panels (training return, periodic success, periodic distance); (3) the table is printed (markdown) and written
beside the figure (``out`` with ``.md``), under a header naming the figure and this command. A rerun rewrites the
table and keeps whatever text stands above its marker line, so a results page's own discussion survives.
"""
from __future__ import annotations

import pathlib

import hydra
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes
from evrl.plots import curves
from evrl.rl.comparison import expand_runs, load_run, results_page, running_mean
from evrl.rl.config import register_configs, to_config

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


def _rate(v: float) -> str:
    """0, .88, 1: a rate as short as a table of many evaluations needs."""
    return "0" if v == 0 else "1" if v == 1 else f"{v:.2f}".lstrip("0")


def _wall(summary: dict) -> str:
    """The run's training wall time in minutes, over all its resumes."""
    return "-" if summary.get("wall_s") is None else f"{summary['wall_s'] / 60:.0f}"


def _selected(summary: dict) -> str:
    """Where a run that selects on validation took its policy, and the last policy's test beside it."""
    if summary.get("selected_validation") is None:  # select=last, or a run from before the selection
        return "last"
    return (f"{summary['selected_frames']:,} ({summary['last_success_rate']:.2f}, "
            f"{summary['last_mean_distance']:.1f})")


def _with_ci(summary: dict) -> str:
    """The final success rate and its Wilson 95% interval."""
    if summary.get("final_success_rate") is None:
        return "-"
    low, high = summary["final_success_ci95"]
    return f"{summary['final_success_rate']:.2f} ({low:.2f}-{high:.2f})"


def table(runs: dict[str, dict]) -> str:
    """Markdown: one row per run (missing numbers are "-": a run that has not finished has no summary)."""
    def cell(value, fmt):
        return "-" if value is None else format(value, fmt)

    header = ("| run | env steps | final success (95% CI) | final mean distance (m) | untrained (success, m) | "
              "wall (min) | env steps/s | held-out, fresh layouts | training lanes, unseen layouts | "
              "selected at step (last policy: success, m) | periodic success |")
    rows = [header, "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, r in runs.items():
        s, t, f = r["summary"], r["eval_train"] or {}, r["eval_fresh"] or {}
        base = s.get("untrained")
        rows.append(" | ".join([
            f"| {label}", f"{r['frames']:,}", _with_ci(s),
            cell(s.get("final_mean_distance"), ".1f"),
            f"{base['success_rate']:.2f}, {base['mean_distance']:.1f}" if base else "-",
            _wall(s), cell(s.get("env_steps_per_s"), ".0f"),
            cell(f.get("success_rate"), ".2f"), cell(t.get("success_rate"), ".2f"), _selected(s),
            " ".join(_rate(v) for v in r["history"]["success"]) + " |" if r["history"] else "- |"]))
    return "\n".join(rows)


@hydra.main(version_base="1.3", config_path="config/compare_runs", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    loaded = [load_run(r) for r in expand_runs(cfg.runs)]
    if cfg.labels and len(cfg.labels) != len(loaded):
        raise ValueError(f"labels must give one label per run; runs={list(cfg.runs)} hold {len(loaded)} runs, "
                         f"labels={list(cfg.labels)!r}.")
    labels = list(cfg.labels) or [f"seed {r['config']['seed']}" for r in loaded]
    if len(set(labels)) != len(labels):
        raise ValueError(f"labels must be distinct (pass labels=[...]), got {labels!r}.")
    runs = dict(zip(labels, loaded))
    # a record of a run known by its summary alone has no history: a row in the table, no curves
    none = {"frames": [], "train_return": [], "eval_frames": [], "success": [], "distance": []}
    hist = {k: r["history"] or none for k, r in runs.items()}
    out = pathlib.Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    first = loaded[0]["config"]
    smooth = cfg.smooth
    title = cfg.title or f"{first['representation']['name']} PPO on {first.get('env', {}).get('course', '?')}"
    curves({f"training episode return (mean of {smooth} rollouts)" if smooth > 1 else "training episode return":
            {k: running_mean(h["frames"], h["train_return"], smooth) for k, h in hist.items()},
            "periodic success rate": {k: (h["eval_frames"], h["success"]) for k, h in hist.items()},
            "periodic mean distance (m)": {k: (h["eval_frames"], h["distance"]) for k, h in hist.items()}},
           out, "env steps", title, ylim={"periodic success rate": (-0.03, 1.03)})
    text = table(runs)
    md = out.with_suffix(".md")
    atomic_write_bytes(results_page(text, md, title, out, "compare_runs.py").encode(), md)
    print(text)
    return {"table": text, "figure": out, "runs": runs}


if __name__ == "__main__":
    main()
