"""The paper's Fig. 4a: representations compared, the seeds of each averaged, from the run directories.

    python recipes/compare_representations.py "runs=[outputs/fig4a/full_s0,outputs/fig4a/full_s1,outputs/fig4a/eip_s0]"
    python recipes/compare_representations.py "runs=[...]" out=docs/results/fig4a
    python recipes/compare_representations.py runs=[runs/fig4a]   # a multirun: ppo_brp.py -m ... out=runs/fig4a

Method: (1) each run directory gives its config (the representation and seed), history (training returns, the
periodic validations) and, once finished, its summary (the held-out test of the delivered policy with its 95%
interval, the selected step, wall time, env steps/s) and ``evaluate_brp.py layouts=fresh`` result where present;
(2) runs are grouped by representation; per group, the training return and the validation success are put on
one grid of env steps and drawn as the mean across seeds with a standard-error band, on shared axes
(``{out}.png``); (3) the table, per representation and seed and then mean +- standard error per representation,
is printed and written to ``{out}.md`` under a header naming the figure and this command. A rerun rewrites the
tables and keeps whatever text stands above their marker line, so the page's own discussion survives new seeds;
(4) the page opens its generated part with the claims table: each of the paper's Fig. 4a claims whose arms are
present, judged by evrl.rl.statistics (a hierarchical bootstrap over seeds x shared layouts where the runs kept
their episodes, over seeds' rates where they did not; Holm across the claims; an equivalence test with margin
``margin``): established, refuted, equivalent, or undecided with the seeds it would need. Its JSON twin is
``{out}.json``, the rliable-style figure (IQM with intervals, probability of improvement) ``{out}_claims.png``.
"""
from __future__ import annotations

import json
import pathlib

import hydra
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes
from evrl.rl.comparison import (FIG4A_CLAIMS, arms_of, claims_figure, expand_runs, group_by_representation, load_run,
                                representations_figure, representations_table, results_page)
from evrl.rl.config import register_configs, to_config
from evrl.rl.statistics import claims_json, claims_table, judge

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


@hydra.main(version_base="1.3", config_path="config/compare_representations", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    groups = group_by_representation([load_run(r) for r in expand_runs(cfg.runs)])
    out = pathlib.Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    title = cfg.title or "representations: mean across seeds +- standard error"
    representations_figure(groups, out.with_suffix(".png"), cfg.smooth, title)
    arms = arms_of(groups)
    rows = judge(FIG4A_CLAIMS, arms, margin=cfg.margin, reps=cfg.reps)
    estimates = claims_figure(arms, rows, out.parent / f"{out.name}_claims.png", title)
    twin = {**claims_json(rows, arms), "iqm": estimates, "margin": cfg.margin}
    atomic_write_bytes((json.dumps(twin, indent=1) + "\n").encode(), out.with_suffix(".json"))
    rates_only = [k for k, a in arms.items() if not a.paired]
    text = "\n\n".join([
        f"## Claims (computed by evrl.rl.statistics; JSON twin [{out.name}.json]({out.name}.json))",
        f"![claims]({out.name}_claims.png)", claims_table(rows, cfg.margin),
        *([f"Rates only (records without episodes; compared over seeds, unpaired): {', '.join(rates_only)}."]
          if rates_only else []),
        "## Runs", representations_table(groups)])
    md = out.with_suffix(".md")
    atomic_write_bytes(results_page(text, md, title, out.with_suffix(".png"), "compare_representations.py").encode(),
                       md)
    print(text)
    return {"table": text, "figure": out.with_suffix(".png"), "groups": {k: len(v) for k, v in groups.items()},
            "claims": rows}


if __name__ == "__main__":
    main()
