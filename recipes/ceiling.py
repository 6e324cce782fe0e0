"""The task's ceiling: what a drone that knows the layout flies, per course x control rate x expert variant.

    python recipes/ceiling.py                                        # 3 courses x 4 rates x 2 variants, 200 each
    python recipes/ceiling.py courses=[poles] control_hz=[200] episodes=40 out=outputs/ceiling

Method: (1) for each cell, the privileged expert (evrl.rl.expert: ``full`` knows every obstacle of the lane,
``sensor`` only those the camera could have seen so far) flies ``episodes`` fresh held-out layouts (seed ``seed``,
``num_envs`` side by side: with the defaults the first 40 are the layouts of the policies' fresh-layout test), the
env without its camera (nothing is rendered; the expert reads the privileged entry); (2) at each reset a ``full``
planner judges whether any collision-free flight exists from the start: unflyable layouts are counted apart;
(3) each cell (its summary and every episode) is cached as ``{out}_cells/{course}_{hz}_{variant}.json``, so an
interrupted sweep resumes where it stopped; (4) the table (fraction flyable, success over the flyable layouts with
its Wilson 95% interval, mean distance) goes to ``{out}.md``, the cells without their episodes to ``{out}.json``,
success against control rate to ``{out}.png``.
"""
from __future__ import annotations

import json
import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
from omegaconf import DictConfig
from tqdm import tqdm

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes
from evrl.plots import curves
from evrl.rl.ceiling import fly_cell
from evrl.rl.comparison import results_page
from evrl.rl.config import register_configs, to_config, value
from evrl.rl.threads import set_threads

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


def table(cells: list[dict]) -> str:
    rows = ["| course | control (Hz) | expert | layouts | flyable | success of flyable (95% CI) | all layouts | "
            "mean distance (m) | replans / episode |", "|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        low, high = c["success_ci95"]
        rows.append(f"| {c['course']} | {c['control_hz']:g} | {c['variant']} | {c['episodes']} | {c['flyable']:.3f} | "
                    f"{c['success']:.3f} ({low:.3f}-{high:.3f}) | {c['success_all']:.3f} | {c['mean_distance']:.1f} | "
                    f"{c['replans_per_episode']:.1f} |")
    return "\n".join(rows)


@hydra.main(version_base="1.3", config_path="config/ceiling", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    set_threads(cfg.threads)
    out = pathlib.Path(cfg.out)
    cache = out.parent / f"{out.name}_cells"
    cache.mkdir(parents=True, exist_ok=True)

    # 1-3. every cell, flown or read back from its cache
    todo = [(value(c), float(hz), value(v)) for c in cfg.courses for hz in cfg.control_hz for v in cfg.variants]
    cells = []
    for course, hz, variant in (bar := tqdm(todo, desc="ceiling cells", unit="cell")):
        bar.set_postfix_str(f"{course} {hz:g} Hz {variant}")
        path = cache / f"{course}_{hz:g}_{variant}.json"
        cell = json.loads(path.read_text()) if path.is_file() else None
        same = cell and (cell["episodes"], cell["seed"], cell["num_envs"]) == (cfg.episodes, cfg.seed, cfg.num_envs)
        if not same:
            cell = fly_cell(course, hz, variant, cfg.episodes, cfg.seed, cfg.num_envs)
            atomic_write_bytes(json.dumps(cell).encode(), path)
        cells.append(cell)

    # 4. the page, its JSON twin and the figure
    text = table(cells)
    twin = {"cells": [{k: v for k, v in c.items() if k != "outcomes"} for c in cells],
            "episodes": {f"{c['course']}_{c['control_hz']:g}_{c['variant']}":
                         str(cache / f"{c['course']}_{c['control_hz']:g}_{c['variant']}.json") for c in cells}}
    atomic_write_bytes((json.dumps(twin, indent=1) + "\n").encode(), out.with_suffix(".json"))
    series = {}
    for c in cells:
        label = f"{c['course']} {c['variant']}"
        xs, ys = series.get(label, ([], []))
        series[label] = (xs + [c["control_hz"]], ys + [c["success"]])
    curves({"expert success (flyable layouts)": series}, out.with_suffix(".png"), "control rate (Hz)",
           f"the expert on {cfg.episodes} fresh held-out layouts per cell",
           ylim={"expert success (flyable layouts)": (-0.03, 1.03)})
    md = out.with_suffix(".md")
    atomic_write_bytes(results_page(text, md, "The task's ceiling", out.with_suffix(".png"), "ceiling.py").encode(), md)
    print(text)
    return {"cells": cells}


if __name__ == "__main__":
    main()
