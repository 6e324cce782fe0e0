"""Compare ppo_brp.py runs (e.g. three seeds): one figure with every run's curves, and a markdown table.

    python recipes/compare_runs.py runs="['outputs/ppo_brp_seed0', 'outputs/ppo_brp_seed1', 'outputs/ppo_brp_seed2']"
    python recipes/compare_runs.py runs="['outputs/a', 'outputs/b']" labels="['lr 3e-4', 'lr 1e-4']" out=cmp.png

Method: (1) each run directory's ``checkpoints/last.pt`` gives its config and history (training returns, the
periodic evaluations: validation on fresh held-out-lane layouts, or the held-out test's episodes for runs with
``select=last``); its ``summary.json`` (written when a run finishes) gives the final 40-episode test of the delivered
policy (and of the last one, where the run selected an earlier one on validation), wall time and env steps/s, and
the delivered checkpoint's ``eval_heldout_fresh[_best].json`` / ``eval_train[_best].json``
(``evaluate_brp.py layouts=fresh`` / ``lane=train``) the success on unseen layouts, where present; (2) the curves of all runs are drawn on shared panels (training return,
periodic success, periodic distance); (3) the table is printed (markdown) and written beside the figure.
"""
from __future__ import annotations

import functools
import json
import pathlib
import sys

import numpy as np
import torch

from evrl.config import load_recipe, parse_config
from evrl.plots import curves

DEFAULTS = {
    "runs": [],             # ppo_brp.py run directories (each holds checkpoints/last.pt)
    "labels": [],           # one legend label per run; []: "seed S" from each run's config
    "out": "outputs/compare_runs.png",  # the figure; the table goes beside it as .md
    "title": None,
    "smooth": 10,           # the training-return panel shows the running mean over this many rollouts
}


def load_run(run: str | pathlib.Path) -> dict:
    """A run's config, history and (when present) its summary and unseen-layout evaluation."""
    run = pathlib.Path(run)
    ckpt_path = run / "checkpoints" / "last.pt"
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"runs: {str(run)!r} has no checkpoints/last.pt; expected a ppo_brp.py run directory.")
    ckpt = torch.load(ckpt_path, weights_only=False)
    read = (lambda p: json.loads(p.read_text()) if p.is_file() else None)
    summary = read(run / "summary.json") or _final_from_csv(run) or {}
    if summary.get("untrained") is None:  # runs that finished before summary.json existed
        summary["untrained"] = _ppo_brp().untrained_baseline(ckpt["history"])
    name = _evaluate_brp().result_name  # the unseen-layout evaluations of the policy the run delivered
    delivered = summary.get("checkpoint", "last.pt")
    return {"dir": run, "config": ckpt["config"], "frames": int(ckpt["frames"]), "history": ckpt["history"],
            "summary": summary, "eval_train": read(run / name("train", "fresh", delivered)),
            "eval_fresh": read(run / name("heldout", "fresh", delivered))}


@functools.cache
def _evaluate_brp():
    """recipes/evaluate_brp.py, which names the evaluation files."""
    return load_recipe("evaluate_brp", pathlib.Path(__file__).parent)


@functools.cache
def _ppo_brp():
    """recipes/ppo_brp.py, the owner of the run-history format."""
    return load_recipe("ppo_brp", pathlib.Path(__file__).parent)


def _final_from_csv(run: pathlib.Path) -> dict | None:
    """The final evaluation from the run's CSV log (runs that finished before summary.json existed)."""
    final = {}
    for key in ("final_success_rate", "final_mean_distance"):
        path = run / "csv" / "ppo_brp" / "scalars" / f"{key}.csv"
        lines = path.read_text().split() if path.is_file() else []
        if lines:
            final[key] = float(lines[-1].split(",")[1])
    return final or None


def _running_mean(x, y, n: int) -> tuple[list, list]:
    """``y`` averaged over windows of ``n`` consecutive points, at each window's last ``x``."""
    y = np.asarray(y, dtype=np.float64)
    n = min(n, len(y))  # a short run: one window over all of it
    if n == 0:
        return [], []
    return list(x[n - 1:]), np.convolve(y, np.ones(n) / n, mode="valid").tolist()


def _rate(v: float) -> str:
    """0, .88, 1: a rate as short as a table of many evaluations needs."""
    return "0" if v == 0 else "1" if v == 1 else f"{v:.2f}".lstrip("0")


def _wall(summary: dict, frames: int) -> str:
    """The run's training wall time in minutes, over all its resumes where known, else its last part's."""
    this = summary.get("wall_s_this_run", summary.get("wall_s"))  # summaries before resumes were counted: one run
    total = summary.get("wall_s") if "wall_s_this_run" in summary else None
    part = summary.get("frames_this_run", frames)
    if total is None and part == frames:  # one run from step 0: its time is the whole
        total = this
    if total is not None:
        return f"{total / 60:.0f}"
    return "-" if this is None else f"{this / 60:.0f} (last {part:,} steps)"


def _selected(summary: dict) -> str:
    """Where a run that selects on validation took its policy, and the last policy's test beside it."""
    if summary.get("selected_validation") is None:  # select=last, or a run from before the selection
        return "last"
    return (f"{summary['selected_frames']:,} ({summary['last_success_rate']:.2f}, "
            f"{summary['last_mean_distance']:.1f})")


def table(runs: dict[str, dict]) -> str:
    """Markdown: one row per run (missing numbers are "-": a run that has not finished has no summary)."""
    def cell(value, fmt):
        return "-" if value is None else format(value, fmt)

    header = ("| run | env steps | final success | final mean distance (m) | untrained (success, m) | "
              "wall (min) | env steps/s | held-out, fresh layouts | training lanes, unseen layouts | "
              "selected at step (last policy: success, m) | periodic success |")
    rows = [header, "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, r in runs.items():
        s, t, f = r["summary"], r["eval_train"] or {}, r["eval_fresh"] or {}
        base = s.get("untrained")
        rows.append(" | ".join([
            f"| {label}", f"{r['frames']:,}", cell(s.get("final_success_rate"), ".2f"),
            cell(s.get("final_mean_distance"), ".1f"),
            f"{base['success_rate']:.2f}, {base['mean_distance']:.1f}" if base else "-",
            _wall(s, r["frames"]), cell(s.get("env_steps_per_s"), ".0f"),
            cell(f.get("success_rate"), ".2f"), cell(t.get("success_rate"), ".2f"), _selected(s),
            " ".join(_rate(v) for v in r["history"]["success"]) + " |"]))
    return "\n".join(rows)


def compare(cfg: dict) -> dict:
    if not cfg["runs"] or isinstance(cfg["runs"], str):
        raise ValueError(f"runs must be a list of ppo_brp.py run directories, got {cfg['runs']!r}.")
    smooth = cfg["smooth"]
    if not (isinstance(smooth, int) and smooth >= 1):
        raise ValueError(f"smooth must be a positive number of rollouts, got {smooth!r}.")
    labels = cfg["labels"]
    if labels and len(labels) != len(cfg["runs"]):
        raise ValueError(f"labels must give one label per run ({len(cfg['runs'])}), got {labels!r}.")
    loaded = [load_run(r) for r in cfg["runs"]]
    labels = labels or [f"seed {r['config']['seed']}" for r in loaded]
    if len(set(labels)) != len(labels):
        raise ValueError(f"labels must be distinct (pass labels=[...]), got {labels!r}.")
    runs = dict(zip(labels, loaded))
    out = pathlib.Path(cfg["out"])
    out.parent.mkdir(parents=True, exist_ok=True)
    first = loaded[0]["config"]
    curves({f"training episode return (mean of {smooth} rollouts)" if smooth > 1 else "training episode return":
            {k: _running_mean(r["history"]["frames"], r["history"]["train_return"], smooth) for k, r in runs.items()},
            "periodic success rate": {k: (r["history"]["eval_frames"], r["history"]["success"])
                                      for k, r in runs.items()},
            "periodic mean distance (m)": {k: (r["history"]["eval_frames"], r["history"]["distance"])
                                           for k, r in runs.items()}},
           out, "env steps", cfg["title"] or f"BRP-{first['representation']} PPO on {first['course']}",
           ylim={"periodic success rate": (-0.03, 1.03)})
    text = table(runs)
    out.with_suffix(".md").write_text(text + "\n")
    print(text)
    return {"table": text, "figure": out, "runs": runs}


def main(argv=None) -> dict:
    return compare(parse_config(DEFAULTS, sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
