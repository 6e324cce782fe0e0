"""evrl.rl.robustness: condition keys, the figures' conditions, the aggregation arithmetic and the figure files.
(Flying real policies under every override: tests/test_recipes.py::test_robustness_*.)"""
from __future__ import annotations

import pytest

from evrl.rl.comparison import table_mark
from evrl.rl.config import EnvConfig
from evrl.rl.evaluation import wilson_interval
from evrl.rl.robustness import FIGURES, Condition, aggregate, write_figure


def test_every_figure_condition_is_a_valid_env_config():
    for fig in FIGURES.values():
        assert len({c.key for c in fig.conditions}) == len(fig.conditions), fig.name
        for c in fig.conditions:
            EnvConfig(**c.env)  # type and range checks of every override
            assert fig.axis in c.env and (fig.group is None or fig.group in c.env)
    assert {c.env["control_hz"] for c in FIGURES["4b"].conditions} >= {45.0, 100.0, 200.0, 300.0, 400.0}
    assert max(c.env["dead_pixels"] for c in FIGURES["4e"].conditions) == 0.5
    assert Condition({"threshold": 0.3, "course": "cones"}).key == "course=cones,threshold=0.3"


def _row(rep, seed, x, k, n, d, se=1.0):
    return {"representation": rep, "train_seed": seed, "condition": {"dead_pixels": x}, "key": f"dead_pixels={x}",
            "success_rate": k / n, "episodes": n, "success_ci95": list(wilson_interval(k, n)), "mean_distance": d,
            "mean_distance_se": se, "wall_s": 1.0}


def test_aggregate_pools_episodes_for_the_interval_and_seeds_for_the_distance_error():
    rows = [_row("full", 0, 0.0, 30, 40, 90.0), _row("full", 1, 0.0, 20, 40, 70.0), _row("full", 2, 0.0, 40, 40, 80.0),
            _row("eip", 0, 0.0, 10, 40, 50.0, se=4.0)]
    agg = aggregate(rows, FIGURES["4e"])
    full = agg[("full", None)][0.0]
    assert full["seeds"] == 3 and full["success"] == pytest.approx(0.75)
    assert full["success_ci95"] == pytest.approx(list(wilson_interval(90, 120)))
    assert full["distance"] == pytest.approx(80.0) and full["distance_se"] == pytest.approx(10.0 / 3 ** 0.5)
    assert agg[("eip", None)][0.0]["distance_se"] == 4.0  # one seed: the episodes' standard error


def test_write_figure_writes_the_png_and_both_tables(tmp_path):
    rows = [_row(rep, s, x, k, 10, 50.0 + k) for rep in ("full", "eip") for s in (0, 1)
            for x, k in ((0.0, 9), (0.3, 6), (0.5, 3))]
    res = write_figure(rows, FIGURES["4e"], tmp_path / "f.png", tmp_path / "f.md", "python recipes/robustness.py")
    text = (tmp_path / "f.md").read_text()
    assert (tmp_path / "f.png").stat().st_size > 10_000 and "| full |  | 0.3 | 2 | 0.60 |" in text
    assert text.count("| eip | 1 |") == 3 and "python recipes/robustness.py" in text
    assert set(res["series"]) == {"full|None", "eip|None"}
    # a reading written above the mark survives a rerun; the command and the tables below it are rewritten
    mark = table_mark("robustness.py")
    assert text.startswith("# Fig. 4e") and text.count(mark) == 1
    (tmp_path / "f.md").write_text("# my reading\n\nEIP falls off.\n\n" + mark + text.split(mark, 1)[1])
    write_figure(rows[:6], FIGURES["4e"], tmp_path / "f.png", tmp_path / "f.md", "python recipes/robustness.py x=1")
    again = (tmp_path / "f.md").read_text()
    assert again.startswith("# my reading\n\nEIP falls off.\n\n" + mark)
    assert "recipes/robustness.py x=1`" in again and "| eip |" not in again


def test_the_per_run_table_keeps_the_figures_order_of_conditions(tmp_path):
    fig = FIGURES["4f"]  # background rates 0, 1, 5, 10, 20, 50: as strings "10" sorts before "5"
    rows = [{**_row("full", 0, 0.0, 5, 10, 60.0), "condition": c.env, "key": c.key} for c in reversed(fig.conditions)]
    write_figure(rows, fig, tmp_path / "f.png", tmp_path / "f.md")
    per_run = (tmp_path / "f.md").read_text().split("## Per run", 1)[1]
    keys = [line.split(" | ")[2] for line in per_run.splitlines() if line.startswith("| full |")]
    assert keys == [c.key for c in fig.conditions] == [f"background_rate_hz={v:g}" for v in (0, 1, 5, 10, 20, 50)]


def test_labelled_runs_form_their_own_series_and_equal_labels_pool():
    """Two eVAEs under one representation: labels keep them apart; runs with one label pool as its seeds."""
    rows = [{**_row("full_notime", s, 0.0, k, 10, 60.0), "series": label}
            for s, k, label in ((0, 8, "shipped"), (1, 6, "shipped"), (0, 2, "mixed"))]
    agg = aggregate(rows, FIGURES["4e"])
    assert set(agg) == {("shipped", None), ("mixed", None)}
    assert agg[("shipped", None)][0.0]["seeds"] == 2 and agg[("shipped", None)][0.0]["success"] == pytest.approx(0.7)
    assert agg[("mixed", None)][0.0]["success"] == pytest.approx(0.2)
    assert aggregate([{k: v for k, v in r.items() if k != "series"} for r in rows], FIGURES["4e"]).keys() == {
        ("full_notime", None)}  # unlabelled: the representation's series


def test_a_sweep_refuses_labels_that_do_not_match_the_runs(tmp_path):
    from evrl.rl.robustness import run_sweep

    with pytest.raises(ValueError, match=r"labels must give one label per run: 2 runs, labels=\['a'\]"):
        run_sweep(FIGURES["4e"], [tmp_path / "a.pt", tmp_path / "b.pt"], 1, 0, 1, tmp_path, False, ["a"])


def test_a_policy_known_by_its_hash_alone_is_read_from_the_cache_and_a_missing_result_is_named(tmp_path):
    """A run record's policy (no checkpoint here) flies nothing: every result comes from the cache under its hash."""
    import json

    from evrl.rl.robustness import SweptPolicy, run_sweep

    sha = "ab" * 32
    figure = FIGURES["4e"]
    for i, cond in enumerate(figure.conditions):
        row = {**_row("eip", 1, cond.env["dead_pixels"], 10 - i, 10, 80.0), "condition": cond.env, "key": cond.key}
        path = tmp_path / sha[:16] / f"{cond.key}__n10_s30000_greedy.json"
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(row))
    policy = SweptPolicy("the record 'eip_s1.run.json'", None, sha)
    rows = run_sweep(figure, [policy], 10, 30_000, 1, tmp_path, False, ["EIP"])
    assert [r["key"] for r in rows] == [c.key for c in figure.conditions] and {r["series"] for r in rows} == {"EIP"}
    assert [r["success_rate"] for r in rows] == [(10 - i) / 10 for i in range(len(figure.conditions))]
    with pytest.raises(FileNotFoundError, match=r"eip_s1\.run\.json' has no checkpoint here.*SHA-256 abababababababab"
                                                 r".*dead_pixels=0 \(episodes=20, seed=30000, greedy\)"):
        run_sweep(figure, [policy], 20, 30_000, 1, tmp_path, False)  # 20 episodes were never flown
