"""evrl.rl.comparison: runs grouped by representation, their mean +- standard error, the results page it writes."""
from __future__ import annotations

import math

import numpy as np

from evrl.rl.comparison import (group_by_representation, mean_band, representations_table, results_page, table_mark,
                                welch_difference)


def _run(name: str, seed: int, success: float | None, fresh: float | None = None) -> dict:
    """A loaded run as :func:`evrl.rl.comparison.load_run` returns it, with the fields the table reads."""
    summary = {} if success is None else {
        "final_success_rate": success, "final_success_ci95": [max(0.0, success - 0.1), min(1.0, success + 0.1)],
        "final_mean_distance": 90.0 + 10 * success, "selected_frames": 1000 * (seed + 1), "wall_s": 600.0 * (seed + 1),
        "env_steps_per_s": 100.0}
    return {"config": {"representation": {"name": name}, "seed": seed}, "frames": 4096, "summary": summary,
            "history": {"frames": [0], "train_return": [0.0], "eval_frames": [0], "success": [0.0]},
            "eval_fresh": None if fresh is None else {"success_rate": fresh, "near_wall_fraction": 0.25},
            "eval_train": None}


def test_runs_are_grouped_by_representation_in_first_seen_order_and_sorted_by_seed():
    runs = [_run("eip", 2, 0.1), _run("full", 1, 0.5), _run("eip", 0, 0.3)]
    groups = group_by_representation(runs)
    assert list(groups) == ["eip", "full"]
    assert [r["config"]["seed"] for r in groups["eip"]] == [0, 2]


def test_runs_on_two_env_versions_are_kept_apart():
    v1, v2 = ({**_run("full", 0, 0.5), "env_id": f"evrl/DroneObstacles-v{n}"} for n in (1, 2))
    assert list(group_by_representation([v1, v2])) == ["full (v1)", "full (v2)"]
    assert list(group_by_representation([v2, {**v2, "config": {**v2["config"], "seed": 1}}])) == ["full"]


def test_the_table_gives_each_seed_and_the_mean_with_its_standard_error():
    groups = group_by_representation([_run("full", 0, 0.5, fresh=0.6), _run("full", 1, 1.0, fresh=0.9),
                                      _run("none", 0, 0.0), _run("eip", 0, None)])
    lines = representations_table(groups).splitlines()
    seeds = [line for line in lines if line.count(" | ") == 9][1:]  # the per-seed rows, under their header
    assert seeds[0] == "| full | 0 | 4,096 | 0.50 (0.40-0.60) | 0.60 | 95.0 | 1000 | 10 | 100 | 0.25 |"
    assert seeds[3] == "| eip | 0 | 4,096 | - | - | - | - | - | - | - |"  # a run still going: no summary yet
    means = {line.split(" | ")[0][2:]: line for line in lines if line.count(" | ") == 5}
    # two seeds at 0.5 and 1.0: mean 0.75, standard error sd/sqrt(2) = 0.3536/1.4142 = 0.25; fresh: 0.75 +- 0.15
    assert means["full"] == "| full | 2 | 0.75 +- 0.25 | 0.75 +- 0.15 | 97.50 +- 2.50 | - |"
    assert means["none"] == "| none | 1 | 0.00 | - | 90.00 | - |"  # one seed: no error to give
    assert means["eip"] == "| eip | 1 | - | - | - | - |"
    assert "| fresh: minus full |" in lines[lines.index(means["full"]) - 2]


def test_each_representation_is_set_against_the_reference_by_welchs_t():
    # a = 0.5, 0.7: mean 0.6, s^2/n = 0.02/2 = 0.01; b = 0.6, 0.7, 0.8: mean 0.7, s^2/n = 0.01/3;
    # difference -0.1, its standard error sqrt(0.01 + 0.00333) = 0.11547, t = -0.866
    d, se, t = welch_difference([0.5, 0.7], [0.6, 0.7, 0.8])
    assert math.isclose(d, -0.1) and math.isclose(se, 0.115470, rel_tol=1e-5)
    assert math.isclose(t, -0.866025, rel_tol=1e-5)
    d, se, t = welch_difference([0.5], [0.6, 0.8])
    assert math.isclose(d, -0.2) and se is None and t is None  # one seed: a difference, no error
    assert welch_difference([0.5, 0.5], [0.6, 0.6])[1:] == (None, None)  # no spread: no t to give
    groups = group_by_representation([_run("full", 0, 0.5, fresh=0.6), _run("full", 1, 1.0, fresh=0.9),
                                      _run("eip", 0, 0.5, fresh=0.5), _run("eip", 1, 0.5, fresh=0.7)])
    # eip 0.6 +- 0.1 against full 0.75 +- 0.15: -0.15 +- sqrt(0.01 + 0.0225) = 0.18028, t = -0.83
    eip = [line for line in representations_table(groups).splitlines() if line.startswith("| eip | 2 |")]
    assert eip == ["| eip | 2 | 0.50 +- 0.00 | 0.60 +- 0.10 | 95.00 +- 0.00 | -0.15 +- 0.18 (t = -0.8) |"]
    without = representations_table(group_by_representation([_run("eip", 0, 0.5, fresh=0.5)]))
    assert "minus" not in without  # no reference among the runs: no column


def test_the_band_averages_seeds_on_the_span_they_all_cover():
    grid, mean, se = mean_band([([0, 10, 20], [0.0, 1.0, 1.0]), ([5, 15], [0.0, 0.0])], points=3)
    assert grid.tolist() == [5.0, 10.0, 15.0]
    assert mean.tolist() == [0.25, 0.5, 0.5]
    assert np.allclose(se, [0.25, 0.5, 0.5])  # two curves: |a - b| / 2
    _, _, one = mean_band([([0, 1], [0.0, 1.0])], points=2)
    assert all(math.isnan(v) for v in one)


def test_a_rerun_keeps_the_pages_own_text_and_rewrites_the_table(tmp_path):
    md, mark = tmp_path / "fig.md", table_mark("compare_representations.py")
    first = results_page("| table 1 |", md, "Fig. 4a", tmp_path / "fig.png", "compare_representations.py")
    assert first.startswith("# Fig. 4a\n\n![Fig. 4a](fig.png)\n\nMade by `python recipes/compare_representations.py")
    assert first.endswith(f"\n\n{mark}\n\n| table 1 |\n")
    md.write_text("# my reading\n\nBRP leads.\n\n" + mark + "\n\n| table 1 |\n")
    again = results_page("| table 2 |", md, "ignored", tmp_path / "fig.png", "compare_representations.py")
    assert again == f"# my reading\n\nBRP leads.\n\n{mark}\n\n| table 2 |\n"
    # another script's mark is not this one's: its page gets a header of its own
    assert results_page("| t |", md, "runs", tmp_path / "fig.png", "compare_runs.py").startswith("# runs\n")
