"""Statistics of comparisons between arms (representations, methods): rliable's estimates, and what it lacks.

An arm's scores are a matrix ``[seeds, layouts]`` of episode outcomes (success 0/1), its columns the layout seeds
the episodes flew: arms evaluated with the same seed and ``num_envs`` fly the same layouts
(:func:`~evrl.rl.evaluation.layout_seeds`), so two arms pair column by column. Records that kept only each seed's
rate (older runs) give a ``[seeds, 1]`` matrix of rates and compare unpaired, over seeds alone.

Needs the ``stats`` extra (``pip install -e ".[stats]"``: rliable, arch, pandas < 3, scipy). From rliable
(Agarwal et al. 2021, the field's standard): the IQM and mean with stratified-bootstrap intervals
(:func:`interval_estimates`) and the probability of improvement (:func:`probability_of_improvement`). Written here,
since rliable has none of them:

- :func:`paired_bootstrap`: the difference of two arms' mean success, resampling seeds within each arm and the
  shared layouts jointly (a hierarchical bootstrap over seeds x layouts: a hard layout is hard for both arms);
- :func:`holm`: Holm's step-down correction across one page's comparisons;
- :func:`tost`: two one-sided tests against an equivalence margin (default 0.05), so that "no difference" can be
  established and not only "a difference";
- :func:`seeds_needed`: the seeds per arm a comparison would need to be decided at the measured spread;
- :func:`judge`: a page's claims, each *established*, *refuted* (the opposite is established), *equivalent* (within
  the margin) or *undecided* (with the seeds it would need), computed, never typed.

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> a = (rng.random((10, 200)) < 0.9).astype(float)         # 10 seeds x 200 shared layouts
    >>> b = (rng.random((10, 200)) < 0.5).astype(float)
    >>> diff = paired_bootstrap(a, b, reps=2000, seed=0)
    >>> round(diff["estimate"], 2), diff["p"] < 0.01
    (0.39, True)
    >>> holm([0.01, 0.04, 0.03])
    [0.03, 0.06, 0.06]
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

VERDICTS = ("established", "refuted", "equivalent", "undecided")
MARGIN = 0.05   # the equivalence margin on success rate: differences within it count as no difference
ALPHA = 0.05
POWER = 0.8


@dataclass
class Arm:
    """One arm's scores: ``scores[seed, layout]`` (episode outcomes, or each seed's rate when ``paired`` is False),
    the layout seeds of its columns, and where they came from.

    Examples:
        >>> arm = Arm.from_outcomes("full", [{"layout_seed": [1, 2], "success": [True, False]},
        ...                                  {"layout_seed": [1, 2], "success": [True, True]}])
        >>> arm.scores.tolist(), arm.layouts, arm.seed_means().tolist()
        ([[1.0, 0.0], [1.0, 1.0]], [1, 2], [0.5, 1.0])
    """

    name: str
    scores: np.ndarray
    layouts: list[int] | None = None
    paired: bool = True
    records: list[str] = field(default_factory=list)

    @classmethod
    def from_outcomes(cls, name: str, outcomes: Sequence[Mapping], metric: str = "success",
                      records: Sequence[str] = ()) -> Arm:
        """An arm from each seed's per-episode outcomes (an evaluation's ``"outcomes"``); every seed must have flown
        the same layout seeds (the columns), or the error names the seeds that differ."""
        if not outcomes:
            raise ValueError(f"arm {name!r}: outcomes must list one evaluation per seed, got none.")
        layouts = list(outcomes[0]["layout_seed"])
        rows = []
        for i, out in enumerate(outcomes):
            by_layout = dict(zip(out["layout_seed"], out[metric]))
            if sorted(by_layout) != sorted(layouts) or len(out["layout_seed"]) != len(layouts):
                raise ValueError(f"arm {name!r}: seed {i} flew layouts {sorted(by_layout)[:5]}... and seed 0 "
                                 f"{sorted(layouts)[:5]}...; every seed of an arm must fly the same layout seeds "
                                 f"(evaluate with the same seed and num_envs).")
            rows.append([float(by_layout[s]) for s in layouts])
        return cls(name, np.asarray(rows, dtype=np.float64), layouts, True, list(records))

    @classmethod
    def from_rates(cls, name: str, rates: Sequence[float], records: Sequence[str] = ()) -> Arm:
        """An arm known only by each seed's rate (a record without episodes): compared over seeds, unpaired."""
        if not len(rates):
            raise ValueError(f"arm {name!r}: rates must list one rate per seed, got none.")
        return cls(name, np.asarray(rates, dtype=np.float64).reshape(-1, 1), None, False, list(records))

    @property
    def seeds(self) -> int:
        return int(self.scores.shape[0])

    @property
    def episodes_per_seed(self) -> int | None:
        return int(self.scores.shape[1]) if self.paired else None

    def seed_means(self) -> np.ndarray:
        return self.scores.mean(axis=1)


def interval_estimates(arms: Mapping[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, dict]:
    """rliable's IQM and mean (``rliable.metrics``) with 95% stratified-bootstrap percentile intervals, per arm
    (``[runs, tasks]`` scores: here each seed's success rate, one task).

    The resampling is rliable's (runs drawn with replacement within each task, the aggregate recomputed) drawn here
    from ``numpy.random.default_rng(seed)``: rliable 1.2 hands its ``random_state`` to arch, which ignores it, so
    its own intervals change from call to call (tests/test_statistics.py compares the two within Monte-Carlo error).

    Examples:
        >>> est = interval_estimates({"a": np.array([[0.2], [0.4], [0.6], [0.8]])}, reps=500)
        >>> round(est["a"]["iqm"], 3), round(est["a"]["mean"], 3)
        (0.5, 0.5)
    """
    from rliable import metrics

    rng = np.random.default_rng(seed)
    out = {}
    for name, scores in arms.items():
        scores = np.asarray(scores, dtype=np.float64)
        runs, tasks = scores.shape
        draws = rng.integers(0, runs, size=(reps, runs, tasks))  # per task, its runs resampled
        resampled = np.take_along_axis(scores[None].repeat(reps, 0), draws, axis=1)
        iqm = np.array([metrics.aggregate_iqm(r) for r in resampled])
        mean = resampled.mean(axis=(1, 2))
        out[name] = {"iqm": float(metrics.aggregate_iqm(scores)),
                     "iqm_ci95": [float(v) for v in np.percentile(iqm, [2.5, 97.5])],
                     "mean": float(metrics.aggregate_mean(scores)),
                     "mean_ci95": [float(v) for v in np.percentile(mean, [2.5, 97.5])]}
    return out


def probability_of_improvement(a: np.ndarray, b: np.ndarray) -> float:
    """rliable's P(X > Y): the chance that a seed of arm ``a`` scores above a seed of arm ``b`` (ties count half),
    from ``[runs, tasks]`` scores."""
    from rliable import metrics

    return float(metrics.probability_of_improvement(np.asarray(a, float), np.asarray(b, float)))


def _bootstrap_means(scores: np.ndarray, row_weights: np.ndarray, col_weights: np.ndarray | None) -> np.ndarray:
    """Each resample's mean: rows weighted by their resampled counts, columns too where given."""
    if col_weights is None:
        return row_weights @ scores.mean(axis=1) / row_weights.sum(axis=1)
    return np.einsum("rs,sl,rl->r", row_weights, scores, col_weights) / (
        row_weights.sum(axis=1) * col_weights.sum(axis=1))


def paired_bootstrap(a: np.ndarray, b: np.ndarray, reps: int = 10000, seed: int = 0, paired: bool = True) -> dict:
    """The difference ``mean(a) - mean(b)`` with its 95% percentile interval and a two-sided p-value, by a
    hierarchical bootstrap: each resample draws ``a``'s seeds (rows) and ``b``'s seeds with replacement, each arm
    its own, and, when ``paired``, one set of layout columns for both (the columns are the same layouts).
    ``paired=False`` (rates only) resamples seeds alone. Returns the resampled differences too (``"samples"``),
    which :func:`tost` reads.

    The p-value is twice the smaller share of resampled differences on either side of 0 (at least ``1 / reps``).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if paired and a.shape[1] != b.shape[1]:
        raise ValueError(f"paired scores must share their layout columns, got {a.shape[1]} and {b.shape[1]}.")
    rng = np.random.default_rng(seed)
    wa = rng.multinomial(a.shape[0], np.full(a.shape[0], 1.0 / a.shape[0]), size=reps).astype(np.float64)
    wb = rng.multinomial(b.shape[0], np.full(b.shape[0], 1.0 / b.shape[0]), size=reps).astype(np.float64)
    wl = (rng.multinomial(a.shape[1], np.full(a.shape[1], 1.0 / a.shape[1]), size=reps).astype(np.float64)
          if paired else None)
    samples = _bootstrap_means(a, wa, wl) - _bootstrap_means(b, wb, wl)
    estimate = float(a.mean() - b.mean())
    low, high = np.percentile(samples, [2.5, 97.5])
    p = min(1.0, max(2 * min(float(np.mean(samples <= 0)), float(np.mean(samples >= 0))), 1.0 / reps))
    return {"estimate": estimate, "ci95": [float(low), float(high)], "p": p, "samples": samples}


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (family-wise error across one page's comparisons), in the given order.

    Examples:
        >>> holm([0.04])
        [0.04]
    """
    p = np.asarray(pvalues, dtype=np.float64)
    order = np.argsort(p, kind="stable")
    adjusted = np.empty_like(p)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        adjusted[i] = running
    return [round(float(x), 12) for x in adjusted]


def tost(samples: np.ndarray, margin: float = MARGIN) -> float:
    """The p-value of two one-sided tests of ``|difference| < margin`` from a bootstrap of the difference: the
    larger share of resamples at or beyond either margin (equivalence at level alpha when it is below alpha, i.e. the
    ``1 - 2 alpha`` interval lies inside the margins).

    Examples:
        >>> round(tost(np.array([-0.01, 0.0, 0.02, 0.06]), margin=0.05), 2)
        0.25
    """
    if not margin > 0:
        raise ValueError(f"margin must be > 0, got {margin!r}.")
    samples = np.asarray(samples, dtype=np.float64)
    return max(float(np.mean(samples >= margin)), float(np.mean(samples <= -margin)), 1.0 / samples.size)


def seeds_needed(a_seed_means: Sequence[float], b_seed_means: Sequence[float], estimate: float,
                 margin: float = MARGIN, alpha: float = ALPHA, power: float = POWER) -> int | None:
    """Seeds per arm that would decide the comparison at the measured spread: the fewer of those that would show
    the measured difference (two-sided, level ``alpha``, with ``power``) and those that would show equivalence
    within ``margin`` (when the difference is inside it). The spread is the pooled variance of the seeds' means
    (it holds the layouts' noise at the layouts flown). None when neither can be computed (a spread of zero, or
    one seed a side).

    Examples:
        >>> seeds_needed([0.5, 0.7, 0.6], [0.4, 0.6, 0.5], estimate=0.1)   # SD 0.1: 2 * 0.01 * 7.85 / 0.01
        16
    """
    from scipy import stats as sps

    a, b = np.asarray(a_seed_means, float), np.asarray(b_seed_means, float)
    if a.size < 2 or b.size < 2:
        return None
    var = ((a.size - 1) * a.var(ddof=1) + (b.size - 1) * b.var(ddof=1)) / (a.size + b.size - 2)
    if not var > 0:
        return None
    options = []
    if abs(estimate) > 1e-12:
        z = sps.norm.ppf(1 - alpha / 2) + sps.norm.ppf(power)
        options.append(2 * var * z * z / estimate ** 2)
    if abs(estimate) < margin:
        z = sps.norm.ppf(1 - alpha) + sps.norm.ppf(1 - (1 - power) / 2)
        options.append(2 * var * z * z / (margin - abs(estimate)) ** 2)
    return int(math.ceil(min(options) - 1e-9)) if options else None


@dataclass(frozen=True)
class Claim:
    """A claim of the paper about arms ``better`` and ``worse`` (``text`` says it in the paper's words): that the
    first scores above the second (``expects="better"``), or that the two score the same (``expects="same"``: a
    robustness claim, such as a policy keeping its success under a corruption). The verdict is always about
    ``better - worse``; :func:`supports` reads it against what the paper expects."""

    text: str
    better: str
    worse: str
    expects: str = "better"

    def __post_init__(self):
        if self.expects not in ("better", "same"):
            raise ValueError(f"expects must be 'better' or 'same', got {self.expects!r}.")


def supports(verdict: str, expects: str) -> str:
    """Whether a verdict bears the claim out (what it ``expects``): ``"yes"``, ``"no"`` or ``"undecided"``.

    Examples:
        >>> supports("established", "better"), supports("equivalent", "better"), supports("equivalent", "same")
        ('yes', 'no', 'yes')
    """
    if verdict == "undecided":
        return "undecided"
    return "yes" if verdict == ("established" if expects == "better" else "equivalent") else "no"


def welch_p(a: np.ndarray, b: np.ndarray, margin: float = MARGIN) -> tuple[float, float]:
    """Welch's t-tests on two arms' seed means: the two-sided p of a difference and the TOST p of equivalence within
    ``margin`` (NaN where a side has one seed or neither spreads)."""
    from scipy import stats as sps

    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2 or not (a.var() > 0 or b.var() > 0):
        return math.nan, math.nan
    p = float(sps.ttest_ind(a, b, equal_var=False).pvalue)
    low = float(sps.ttest_ind(a + margin, b, equal_var=False, alternative="greater").pvalue)
    high = float(sps.ttest_ind(a - margin, b, equal_var=False, alternative="less").pvalue)
    return p, max(low, high)


def judge(claims: Sequence[Claim], arms: Mapping[str, Arm], margin: float = MARGIN, alpha: float = ALPHA,
          reps: int = 10000, seed: int = 0) -> list[dict]:
    """Each claim whose two arms are present, judged (the module docstring); Holm across the claims, separately for
    the tests of a difference and of equivalence. Two arms pair by layout when both kept their episodes and
    share layout seeds (the shared ones are compared); otherwise they compare over seeds' rates.

    A bootstrap over a handful of seeds is over-confident (its spread is ``(n - 1) / n`` of the seeds' own), so each
    p-value is the larger of the bootstrap's and Welch's t-test on the seeds' means (:func:`welch_p`; on shared
    layouts the layouts' own difficulty is common to both arms' means and cancels in their difference): a verdict
    stands only where both agree."""
    rows = []
    for claim in claims:
        if claim.better not in arms or claim.worse not in arms:
            continue
        a, b = arms[claim.better], arms[claim.worse]
        paired = a.paired and b.paired
        if paired:
            shared = [s for s in a.layouts if s in set(b.layouts)]
            paired = len(shared) > 0
        if paired:
            ia, ib = {s: i for i, s in enumerate(a.layouts)}, {s: i for i, s in enumerate(b.layouts)}
            sa, sb = a.scores[:, [ia[s] for s in shared]], b.scores[:, [ib[s] for s in shared]]
        else:
            sa, sb = a.seed_means()[:, None], b.seed_means()[:, None]
        diff = paired_bootstrap(sa, sb, reps, seed, paired=paired)
        p_welch, p_tost_welch = welch_p(sa.mean(1), sb.mean(1), margin)
        rows.append({"claim": claim.text, "arms": [claim.better, claim.worse], "expects": claim.expects,
                     "estimate": diff["estimate"],
                     "ci95": diff["ci95"], "p": float(np.nanmax([diff["p"], p_welch])),
                     "p_tost": float(np.nanmax([tost(diff["samples"], margin), p_tost_welch])),
                     "paired": paired, "layouts": sb.shape[1] if paired else None,
                     "probability_of_improvement": probability_of_improvement(sa.mean(1, keepdims=True),
                                                                               sb.mean(1, keepdims=True)),
                     "seeds_per_arm": [a.seeds, b.seeds],
                     "seeds_needed": seeds_needed(sa.mean(1), sb.mean(1), diff["estimate"], margin, alpha)})
    for key, adjusted in (("p", "p_holm"), ("p_tost", "p_tost_holm")):
        for row, p in zip(rows, holm([r[key] for r in rows]) if rows else []):
            row[adjusted] = p
    for row in rows:
        if row["p_holm"] < alpha:
            row["verdict"] = "established" if row["estimate"] > 0 else "refuted"
        elif row["p_tost_holm"] < alpha:
            row["verdict"] = "equivalent"
        else:
            row["verdict"] = "undecided"
        row["bears_out"] = supports(row["verdict"], row["expects"])
    return rows


def claims_table(rows: Sequence[Mapping], margin: float = MARGIN) -> str:
    """Markdown: each judged claim with its estimate, interval, Holm-adjusted p and verdict."""
    lines = ["| claim | arms (paper expects) | difference (95% CI) | p (Holm) | equivalence p (Holm, margin "
             f"{margin:g}) | P(improvement) | seeds | pairing | verdict | bears the claim out |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        verdict = f"**{r['verdict']}**"
        if r["verdict"] == "undecided":
            verdict += f" (needs ~{r['seeds_needed']} seeds per arm)" if r["seeds_needed"] else " (spread unknown)"
        pairing = f"paired, {r['layouts']} layouts" if r["paired"] else "rates only (seeds)"
        sign = ">" if r["expects"] == "better" else "="
        lines.append(f"| {r['claim']} | {r['arms'][0]} {sign} {r['arms'][1]} | {r['estimate']:+.3f} "
                     f"({r['ci95'][0]:+.3f} to {r['ci95'][1]:+.3f}) | {r['p_holm']:.4f} | {r['p_tost_holm']:.4f} | "
                     f"{r['probability_of_improvement']:.2f} | {r['seeds_per_arm'][0]} / {r['seeds_per_arm'][1]} | "
                     f"{pairing} | {verdict} | {r['bears_out']} |")
    return "\n".join(lines)


def claims_json(rows: Sequence[Mapping], arms: Mapping[str, Arm]) -> dict:
    """A page's JSON twin: ``{"claims": [...], "arms": {name: {"seeds", "episodes_per_seed", "records"}}}``."""
    keep = ("claim", "arms", "expects", "estimate", "ci95", "p", "p_holm", "p_tost", "p_tost_holm", "paired",
            "layouts", "probability_of_improvement", "verdict", "bears_out", "seeds_per_arm", "seeds_needed")
    return {"claims": [{k: r[k] for k in keep} for r in rows],
            "arms": {k: {"seeds": a.seeds, "episodes_per_seed": a.episodes_per_seed, "records": a.records}
                     for k, a in arms.items()}}
