"""evrl.rl.statistics: rliable's estimates, the paired hierarchical bootstrap, Holm, TOST, seeds needed, verdicts,
and a Fig. 4a page regenerated from a small fixed record set."""
from __future__ import annotations

import itertools
import json
import subprocess
import sys
import pathlib

import numpy as np
import pytest
from scipy import stats as sps

from evrl.rl.run_record import record_from_summary, write_record
from evrl.rl.statistics import (Arm, Claim, holm, interval_estimates, paired_bootstrap, probability_of_improvement,
                                seeds_needed, tost, judge)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _arm(name, rates, seeds, layouts, rng):
    """Episodes of ``seeds`` seeds on the same ``layouts`` layout seeds, each seed with its own success rate."""
    outcomes = [{"layout_seed": list(range(layouts)), "success": (rng.random(layouts) < r).tolist()}
                for r in rates[:seeds]]
    return Arm.from_outcomes(name, outcomes)


def test_iqm_and_its_interval_are_rliables():
    """The point estimates are rliable's; the interval is its stratified bootstrap, seeded here (rliable 1.2's own
    ignores its random_state): the two agree within Monte-Carlo error, and ours repeats exactly."""
    from rliable import library as rly
    from rliable import metrics

    scores = np.array([[0.1], [0.5], [0.6], [0.7], [0.9], [0.95], [0.3], [0.8]])
    est = interval_estimates({"a": scores}, reps=20000, seed=3)
    assert est["a"]["iqm"] == pytest.approx(sps.trim_mean(scores[:, 0], 0.25))  # IQM: the middle half's mean
    assert est["a"]["iqm"] == pytest.approx(metrics.aggregate_iqm(scores))
    _, ci = rly.get_interval_estimates({"a": scores}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=20000)
    assert est["a"]["iqm_ci95"] == pytest.approx(ci["a"][:, 0].tolist(), abs=0.03)
    assert interval_estimates({"a": scores}, reps=500, seed=1) == interval_estimates({"a": scores}, reps=500, seed=1)
    # P(X > Y) counts pairs of seeds: 3 of 4 pairs above, none tied
    assert probability_of_improvement(np.array([[1.0], [3.0]]), np.array([[0.0], [2.0]])) == pytest.approx(0.75)


def test_paired_bootstrap_matches_the_exact_resampling_distribution():
    """2 seeds x 2 layouts a side: every resample (seeds of a, seeds of b, shared layouts) is one of 4 x 4 x 4
    equally likely draws; the bootstrap's mean and variance converge to the exact ones."""
    a = np.array([[1.0, 0.0], [1.0, 1.0]])
    b = np.array([[0.0, 0.0], [1.0, 0.0]])
    draws = []
    for ra, rb, cols in itertools.product(itertools.product(range(2), repeat=2), repeat=3):
        cols = list(cols)
        draws.append(a[list(ra)][:, cols].mean() - b[list(rb)][:, cols].mean())
    draws = np.array(draws)
    got = paired_bootstrap(a, b, reps=200_000, seed=1)
    assert got["estimate"] == pytest.approx(a.mean() - b.mean())
    assert got["samples"].mean() == pytest.approx(draws.mean(), abs=3e-3)
    assert got["samples"].var() == pytest.approx(draws.var(), rel=0.02)
    assert got["p"] == pytest.approx(2 * np.mean(draws <= 0), abs=0.01)


def test_unpaired_bootstrap_resamples_seeds_alone():
    got = paired_bootstrap(np.array([[0.8], [0.8]]), np.array([[0.2], [0.2]]), reps=500, paired=False)
    assert got["ci95"] == pytest.approx([0.6, 0.6]) and got["p"] == pytest.approx(1 / 500)


def test_holm_adjusts_step_down():
    # sorted 0.01, 0.03, 0.04: x3, x2 (kept monotone), x1
    assert holm([0.04, 0.01, 0.03]) == pytest.approx([0.06, 0.03, 0.06])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_tost_and_seeds_needed():
    assert tost(np.zeros(100), margin=0.05) == pytest.approx(0.01)  # all inside: the floor of 1 / resamples
    assert tost(np.full(100, 0.06), margin=0.05) == 1.0
    with pytest.raises(ValueError, match="margin"):
        tost(np.zeros(3), margin=0)
    # a 0.1 gap at seed SD 0.156 (the pooled spread): 2 * 0.156^2 * (1.96 + 0.84)^2 / 0.1^2 ~ 38
    sd = 0.156
    a = 0.7 + sd * np.array([-1.0, 0.0, 1.0])
    assert seeds_needed(a, a - 0.1, 0.1) == int(np.ceil(2 * sd ** 2 * (sps.norm.ppf(0.975) + sps.norm.ppf(0.8)) ** 2
                                                        / 0.01))
    assert seeds_needed([0.5], [0.4], 0.1) is None


def test_verdicts_established_equivalent_undecided_refuted():
    rng = np.random.default_rng(0)
    arms = {"big": _arm("big", [0.95] * 10, 10, 400, rng), "small": _arm("small", [0.3] * 10, 10, 400, rng),
            "same_a": _arm("same_a", [0.7] * 10, 10, 400, rng), "same_b": _arm("same_b", [0.7] * 10, 10, 400, rng),
            "noisy_a": _arm("noisy_a", [0.9, 0.4], 2, 40, rng), "noisy_b": _arm("noisy_b", [0.5, 0.7], 2, 40, rng)}
    rows = judge([Claim("big beats small", "big", "small"), Claim("same", "same_a", "same_b"),
                  Claim("noisy", "noisy_a", "noisy_b"), Claim("small beats big", "small", "big"),
                  Claim("absent", "big", "nowhere")], arms, reps=4000)
    verdict = {r["claim"]: r for r in rows}
    assert "absent" not in verdict  # a claim whose arm is missing is not judged
    assert verdict["big beats small"]["verdict"] == "established" and verdict["big beats small"]["paired"]
    assert verdict["small beats big"]["verdict"] == "refuted"
    assert verdict["same"]["verdict"] == "equivalent"
    noisy = verdict["noisy"]
    assert noisy["verdict"] == "undecided" and noisy["seeds_needed"] > 2
    assert noisy["p_holm"] >= noisy["p"] and all(r["p_holm"] <= 1 for r in rows)


def test_arms_refuse_seeds_that_flew_other_layouts():
    with pytest.raises(ValueError, match="same layout seeds"):
        Arm.from_outcomes("x", [{"layout_seed": [1, 2], "success": [1, 0]}, {"layout_seed": [1, 3], "success": [1, 1]}])


def _records(root: pathlib.Path, arms: dict[str, list[list[bool]]]) -> None:
    for name, seeds in arms.items():
        for seed, outcome in enumerate(seeds):
            fresh = {"success_rate": float(np.mean(outcome)), "episodes": len(outcome),
                     "outcomes": {"layout_seed": list(range(len(outcome))), "success": outcome}}
            rec = record_from_summary({"representation": name, "seed": seed, "frames": 1000}, fresh)
            write_record(rec, root / f"{name}_s{seed}.run.json")


def test_compare_representations_writes_the_claims_page_and_its_json_twin(tmp_path):
    """A fixed record set: BRP-full far above the blind control (established), EIP equal to BRP-full to the
    episode (equivalent); the verdicts come out of the recipe, in its table and its JSON twin."""
    rng = np.random.default_rng(1)
    full = [(rng.random(200) < 0.9).tolist() for _ in range(6)]
    _records(tmp_path / "records", {"full": full, "eip": full, "none": [(rng.random(200) < 0.1).tolist()
                                                                      for _ in range(6)]})
    out = tmp_path / "page" / "fig4a"
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "compare_representations.py"),
                           f"runs=[{tmp_path / 'records'}]", f"out={out}", "reps=2000"], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    twin = json.loads(out.with_suffix(".json").read_text())
    verdicts = {c["claim"]: c["verdict"] for c in twin["claims"]}
    assert verdicts["a camera beats no camera (BRP-full vs blind; a control)"] == "established"
    assert verdicts["BRP beats EIP (BRP-full)"] == "equivalent"
    assert twin["arms"]["full"] == {"seeds": 6, "episodes_per_seed": 200, "records": twin["arms"]["full"]["records"]}
    page = out.with_suffix(".md").read_text()
    assert "| BRP beats EIP (BRP-full) | full > eip | +0.000" in page and "**equivalent** | no |" in page
    assert (out.parent / "fig4a_claims.png").is_file()
