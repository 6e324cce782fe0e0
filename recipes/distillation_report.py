"""The distillation page: every representation distilled from the privileged expert, beside the ceiling.

    python recipes/distillation_report.py runs=[runs/distill] out=docs/results/distillation

Method: (1) each distill.py run's record (``distill.run.json``) gives its representation, seed, labels, wall time,
its rounds (validation success against expert labels) and its test on fresh held-out layouts, every episode;
(2) per representation, the seeds' test success with a Wilson interval of the pooled episodes, mean labels and wall
time, and the validation success against labels (mean across seeds with a standard-error band:
``{out}.png``, the distillation analogue of Fig. 4a's learning curves); (3) the paper's Fig. 4a claims judged on the
distilled arms (evrl.rl.statistics; paired by layout: the runs fly the same fresh-layout test), and each arm against
the ``sensor`` ceiling (``ceiling`` key: its success on the same course and rate, from ceiling.json; its episodes,
on the first layouts of the same test, make it an arm each distilled arm is compared with, expecting the same);
(4) the page
``{out}.md`` and its JSON twin ``{out}.json``: ``{"arms": {representation: [{"seed", "episodes", "success", "labels",
"wall_s", "record"}, ...]}, "claims": [...]}``.
"""
from __future__ import annotations

import json
import pathlib

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes
from evrl.plots import curves
from evrl.rl.comparison import (FIG4A_CLAIMS, arms_of, expand_runs, group_by_representation, load_run, mean_band,
                                results_page)
from evrl.rl.config import register_configs, to_config
from evrl.rl.evaluation import wilson_interval
from evrl.rl.statistics import Arm, Claim, claims_json, claims_table, judge

register_configs()
CEILING_ARM = "sensor ceiling"  # the expert's episodes on the same course and rate, as an arm
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


def _history(run: dict) -> dict | None:
    """A distill run's rounds: from its record, else from its last checkpoint where the run directory is here."""
    if run.get("distill_history"):
        return run["distill_history"]
    last = pathlib.Path(run["dir"]).parent / "checkpoints" / "last.pt"
    return torch.load(last, weights_only=False)["history"] if last.is_file() else None


@hydra.main(version_base="1.3", config_path="config/distillation_report", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    runs = [load_run(r) for r in expand_runs(cfg.runs)]
    runs = [r for r in runs if (r["summary"] or {}).get("method") == "distill"]
    if not runs:
        raise ValueError(f"runs={list(cfg.runs)} hold no distill.py run records (distill.run.json).")
    groups = group_by_representation(runs)
    out = pathlib.Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    # 1-2. per representation: the seeds' tests, labels, wall time, and validation success against labels
    twin_arms, lines, series = {}, [], {}
    lines += ["| representation | seeds | test layouts per seed | success: seeds' mean (SD) | pooled 95% CI | labels | "
              "wall (min) |", "|---|---|---|---|---|---|---|"]
    for name, members in groups.items():
        rows = [{"seed": r["config"]["seed"], "episodes": r["eval_fresh"]["episodes"],
                 "success": r["eval_fresh"]["success_rate"], "labels": r["summary"]["labels"],
                 "wall_s": r["summary"]["wall_s"], "record": str(r["dir"])} for r in members]
        twin_arms[name] = rows
        rates = np.array([x["success"] for x in rows])
        wins = int(round(sum(x["success"] * x["episodes"] for x in rows)))
        n = sum(x["episodes"] for x in rows)
        low, high = wilson_interval(wins, n)
        sd = f"{rates.std(ddof=1):.3f}" if len(rates) > 1 else "-"
        lines.append(f"| {name} | {len(rows)} | {rows[0]['episodes']} | {rates.mean():.3f} ({sd}) | {low:.3f}-{high:.3f} "
                     f"| {np.mean([x['labels'] for x in rows]):,.0f} | {np.mean([x['wall_s'] for x in rows]) / 60:.1f} |")
        histories = [h for h in map(_history, members) if h]
        if histories:
            grid, mean, _ = mean_band([(h["labels"], h["success"]) for h in histories])
            series[f"{name} ({len(histories)} seeds)"] = (grid.tolist(), mean.tolist())

    # 3. the claims on the distilled arms, and the ceiling beside them (an arm of its own where its episodes are
    # here: the expert flew the first layouts of the same test, so the two pair by layout)
    arms = arms_of(groups)
    ceiling, claims = None, list(FIG4A_CLAIMS)
    if cfg.ceiling and pathlib.Path(cfg.ceiling).is_file():
        first = runs[0]["config"]["env"]
        twin_path = pathlib.Path(cfg.ceiling)
        ceiling_twin = json.loads(twin_path.read_text())
        ceiling = next((c for c in ceiling_twin["cells"] if c["course"] == first["course"] and c["variant"] == "sensor"
                        and c["control_hz"] == float(first["control_hz"])), None)
        cell_file = ceiling and pathlib.Path(ceiling_twin.get("episodes", {}).get(
            f"{ceiling['course']}_{ceiling['control_hz']:g}_sensor", ""))
        if cell_file and cell_file.is_file():
            outcomes = json.loads(cell_file.read_text())["outcomes"]
            arms[CEILING_ARM] = Arm.from_outcomes(CEILING_ARM, [outcomes], records=[str(cell_file)])
            claims += [Claim(f"distilled {name} reaches the sensor ceiling (within the margin)", name, CEILING_ARM,
                             "same") for name in groups]
    judged = judge(claims, arms, margin=cfg.margin, reps=cfg.reps)
    if ceiling and series:
        top = max(x for xs, _ in series.values() for x in xs)
        series["the sensor ceiling"] = ([0, top], [ceiling["success"]] * 2)
    curves({"validation success (fresh held-out layouts)": series}, out.with_suffix(".png"), "expert labels",
           cfg.title or "distilled from the privileged expert: validation success against labels",
           ylim={"validation success (fresh held-out layouts)": (-0.03, 1.03)})

    # 4. the page and its twin
    twin = {"arms": twin_arms, **{k: v for k, v in claims_json(judged, arms).items() if k == "claims"},
            "ceiling": ceiling and {k: ceiling[k] for k in ("course", "control_hz", "variant", "success",
                                                             "success_ci95", "episodes")}, "margin": cfg.margin}
    atomic_write_bytes((json.dumps(twin, indent=1) + "\n").encode(), out.with_suffix(".json"))
    text = "\n\n".join([
        f"## Claims on the distilled arms (computed by evrl.rl.statistics; JSON twin [{out.name}.json]({out.name}.json))",
        claims_table(judged, cfg.margin) if judged else "No claim has both its arms among these runs.",
        "## Arms" + (f" (the sensor ceiling on this course and rate: {ceiling['success']:.3f}, 95% CI "
                     f"{ceiling['success_ci95'][0]:.3f}-{ceiling['success_ci95'][1]:.3f}, over {ceiling['episodes']} "
                     f"layouts: [ceiling.md](ceiling.md))" if ceiling else ""), "\n".join(lines)])
    md = out.with_suffix(".md")
    atomic_write_bytes(results_page(text, md, "Distillation", out.with_suffix(".png"), "distillation_report.py").encode(),
                       md)
    print(text)
    return twin


if __name__ == "__main__":
    main()
