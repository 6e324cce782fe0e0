"""evrl.rl.ceiling and recipes/ceiling.py: the expert's cells, unflyable layouts counted apart, the page and its twin."""
from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np

from evrl.rl.ceiling import fly_cell

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_a_wall_of_poles_is_unflyable_not_a_failure_of_the_expert():
    wall = tuple((30.0, float(y), 0.45) for y in np.arange(-5.0, 5.01, 0.8))
    cell = fly_cell("empty", 100.0, "full", episodes=2, seed=0, num_envs=2, lane=0,
                    course_kwargs={"extra_obstacles": wall})
    assert cell["flyable"] == 0.0 and cell["unflyable"] == 2 and np.isnan(cell["success"])
    assert cell["outcomes"]["hit"] == ["extra pole", "extra pole"]


def test_cells_keep_every_episode_on_the_policies_layout_seeds():
    cell = fly_cell("poles", 45.0, "sensor", episodes=3, seed=20_000, num_envs=2)
    out = cell["outcomes"]
    assert len(out["layout_seed"]) == len(out["flyable"]) == 3 and out["layout_seed"][0] == 20_000
    assert cell["success"] == 1.0 and cell["success_ci95"][1] == 1.0


def test_the_recipe_writes_the_table_and_resumes_from_its_cells(tmp_path):
    out = tmp_path / "ceiling"
    args = [sys.executable, str(ROOT / "recipes" / "ceiling.py"), "courses=[poles]", "control_hz=[45]",
            "episodes=2", "num_envs=2", f"out={out}"]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    twin = json.loads(out.with_suffix(".json").read_text())
    assert [(c["variant"], c["episodes"]) for c in twin["cells"]] == [("full", 2), ("sensor", 2)]
    assert set(twin["cells"][0]) >= {"course", "control_hz", "variant", "episodes", "flyable", "success",
                                     "success_ci95"}
    assert "| poles | 45 | full | 2 |" in out.with_suffix(".md").read_text()
    cached = tmp_path / "ceiling_cells" / "poles_45_full.json"
    cell = json.loads(cached.read_text())
    cell["mean_distance"] = -1.0  # a rerun reads the cached cell back rather than flying it again
    cached.write_text(json.dumps(cell))
    proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0 and "| -1.0 |" in out.with_suffix(".md").read_text()


def test_bad_keys_are_refused_before_any_work(tmp_path):
    import pytest

    from evrl.rl.config import CeilingConfig

    for bad in ({"episodes": 0}, {"courses": []}, {"control_hz": [-45.0]}):
        with pytest.raises(ValueError):
            CeilingConfig(**bad)
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "ceiling.py"), "variants=[oracle]",
                           f"out={tmp_path / 'c'}"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode != 0 and "oracle" in proc.stderr + proc.stdout and not (tmp_path / "c_cells").exists()
