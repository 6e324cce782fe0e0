"""Robustness sweeps (the paper's Fig. 4b-4f): fly trained policies under changed env conditions, cached per
(checkpoint, condition), and draw each figure with its intervals.

A :class:`Condition` is a set of ``env.*`` overrides (``control_hz``, ``course``, ``variant``, ``threshold``,
``dead_pixels``, ``background_rate_hz``, ``background_per_active``) and the camera keys it changes on purpose (an eVAE trained at 200 Hz
and threshold 0.2 is evaluated at others: :func:`~evrl.rl.encoders.check_encoder_fits` must allow them).
:func:`evaluate_condition` flies one policy under one condition (the held-out lane, a fresh layout every
episode, ``num_envs`` episodes side by side) and caches the result as JSON, written atomically, under the
checkpoint's SHA-256 and the condition's key: an interrupted sweep resumes where it stopped, and a changed
checkpoint is never read from an old result. :data:`FIGURES` names the paper's five sweeps, and ``4f_paper``.

The paper's axes and ours. Dead pixels (4e): the paper code drew a new mask every step (``dead_pixel_redraw=step``;
its ``x * y`` indexing bug is not reproduced), a sensor's dead pixels stay for the episode (``episode``, evrl's
default); both are swept, the fraction is the same axis. Noise (4f): evrl's ``background_rate_hz`` is a sensor's
background activity, Poisson events per pixel and second (:class:`~evrl.transforms.BackgroundActivity`); the
paper code's level added, each step, a noise event at every pixel with probability ``level * active / 4096``
(``active``: the step's pixels with an event), ``level`` noise events per active pixel whatever the step's length
(``background_per_active``, :class:`~evrl.transforms.ActivityScaledNoise`): ``figure=4f_paper`` sweeps it. The
two do not map onto each other by a constant: at the drone course's ~A active pixels per 5 ms step, a level
``L`` is ``L * A / (4096 * 0.005)`` events per pixel and second on average, but concentrated where the scene moves.

Examples:
    >>> [c.key for c in FIGURES["4e"].conditions][:2]
    ['dead_pixel_redraw=episode,dead_pixels=0', 'dead_pixel_redraw=episode,dead_pixels=0.1']
    >>> FIGURES["4b"].conditions[0].allow
    ('control_hz',)
"""
from __future__ import annotations

import json
import logging
import math
import pathlib
import textwrap
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from evrl.checkpoints import atomic_write_bytes, file_sha256
from evrl.rl.comparison import results_page
from evrl.rl.evaluation import variance_of_mean, wilson_interval
from evrl.rl.statistics import Arm, Claim, claims_json, claims_table, judge

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Condition:
    """``env`` overrides (``env.*`` keys of :class:`~evrl.rl.config.EnvConfig` without the prefix) and the camera
    keys (``threshold``, ``control_hz``) that may differ from the encoder's training."""

    env: dict
    allow: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        """A canonical, file-safe name: ``k=v`` pairs sorted by key (``"course=cones,control_hz=45"``)."""
        return ",".join(f"{k}={_fmt(v)}" for k, v in sorted(self.env.items())) or "as_trained"


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class Figure:
    """One sweep: the conditions, the value on its x axis, and what the paper claims of it."""

    name: str
    title: str
    axis: str                 # the env key on the x axis ("variant": categorical)
    conditions: tuple[Condition, ...]
    claim: str
    group: str | None = None  # an env key whose values get panels of their own (4b: the course)
    xlabel: str = ""
    claims: tuple[Claim, ...] = ()  # the claim as tests: arms named "{series}@{condition key}" (:func:`at`)


def _sweep(key: str, values: Sequence, allow: tuple[str, ...] = (), extra: dict | None = None) -> tuple:
    return tuple(Condition({**(extra or {}), key: v}, allow) for v in values)


def at(series: str, **env) -> str:
    """The arm of ``series`` (a representation, or a sweep's label) under the condition ``env``: the name a
    figure's claims compare (``"full@control_hz=400,course=poles"``)."""
    return f"{series}@{Condition(env).key}"


def _versus(text: str, better: str, worse: str, expects: str = "better", **env) -> Claim:
    return Claim(text, at(better, **env), at(worse, **env), expects)


def _holds(text: str, series: str, changed: dict, reference: dict) -> Claim:
    """``series`` scores the same under ``changed`` as under ``reference`` (a robustness claim)."""
    return Claim(text, at(series, **changed), at(series, **reference), "same")


_UNSEEN = ("texture", "shape", "texture_shape", "moving_texture")
FIGURES: dict[str, Figure] = {f.name: f for f in (
    Figure("4b", "control rate", "control_hz",
           _sweep("control_hz", [45.0, 100.0, 200.0, 300.0, 400.0], ("control_hz",), {"course": "poles"})
           + _sweep("control_hz", [45.0, 100.0, 200.0, 300.0, 400.0], ("control_hz",), {"course": "cones"}),
           "BRP keeps its success at 400 Hz where EIP falls off", group="course", xlabel="control rate (Hz)",
           claims=(_versus("BRP-full beats EIP at 400 Hz (poles)", "full", "eip", control_hz=400.0, course="poles"),
                   _versus("BRP-xy beats EIP at 400 Hz (poles)", "xy_notime", "eip", control_hz=400.0, course="poles"),
                   _holds("BRP-full keeps its 200 Hz success at 400 Hz (poles)", "full",
                          {"control_hz": 400.0, "course": "poles"}, {"control_hz": 200.0, "course": "poles"}),
                   Claim("EIP falls off from 200 to 400 Hz (poles)", at("eip", control_hz=200.0, course="poles"),
                         at("eip", control_hz=400.0, course="poles")))),
    Figure("4c", "generalisation to unseen obstacles", "variant",
           _sweep("variant", ["train", "texture", "shape", "texture_shape", "moving_texture"]),
           "BRPs beat EIP on unseen textures and shapes (and a moving texture)", xlabel="obstacle variant",
           claims=tuple(_versus(f"BRP-{name} beats EIP on {v}", rep, "eip", variant=v)
                        for v in _UNSEEN for name, rep in (("full", "full"), ("xy", "xy_notime")))),
    Figure("4d", "event threshold", "threshold", _sweep("threshold", [0.1, 0.15, 0.2, 0.3, 0.4, 0.5], ("threshold",)),
           "BRP holds up around the trained threshold (0.2)", xlabel="contrast threshold (log intensity)",
           claims=tuple(_holds(f"BRP-{name} keeps its success at threshold {t:g} (trained at 0.2)", rep,
                               {"threshold": t}, {"threshold": 0.2})
                        for t in (0.15, 0.3) for name, rep in (("full", "full"), ("xy", "xy_notime")))),
    Figure("4e", "dead pixels", "dead_pixels",
           _sweep("dead_pixels", [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], extra={"dead_pixel_redraw": "episode"})
           + _sweep("dead_pixels", [0.1, 0.3, 0.5], extra={"dead_pixel_redraw": "step"}),
           "BRP is robust to 50% dead pixels", group="dead_pixel_redraw",
           xlabel="fraction of dead pixels (episode: one mask per episode, a sensor's; step: a new mask every "
                  "step, the paper code's)",
           claims=tuple(_holds(f"BRP-{name} keeps its success with 50% dead pixels ({redraw} masks)", rep,
                               {"dead_pixel_redraw": redraw, "dead_pixels": 0.5},
                               {"dead_pixel_redraw": "episode", "dead_pixels": 0.0})
                        for redraw in ("episode", "step") for name, rep in (("full", "full"), ("xy", "xy_notime")))),
    Figure("4f", "background activity", "background_rate_hz",
           _sweep("background_rate_hz", [0.0, 1.0, 5.0, 10.0, 20.0, 50.0]),
           "BRP-full is more sensitive to noise than BRP-xy", xlabel="background activity (events / pixel / s)",
           claims=tuple(_versus(f"BRP-xy beats BRP-full at {hz:g} noise events / pixel / s", "xy_notime", "full",
                                background_rate_hz=hz) for hz in (20.0, 50.0))),
    # the paper code's noise axis: binomial per step, p = level * active pixels / 4096 (ActivityScaledNoise)
    Figure("4f_paper", "background noise on the paper code's axis", "background_per_active",
           _sweep("background_per_active", [0.0, 0.05, 0.1, 0.2, 0.5, 1.0]),
           "BRP-full is more sensitive to noise than BRP-xy",
           xlabel="noise events per active pixel per step (the paper code's level)",
           claims=tuple(_versus(f"BRP-xy beats BRP-full at the paper code's noise level {lv:g}", "xy_notime", "full",
                                background_per_active=lv) for lv in (0.5, 1.0))),
)}


@dataclass(frozen=True)
class SweptPolicy:
    """A policy a sweep flies: its checkpoint file (None for a run record, whose checkpoint is elsewhere), the
    SHA-256 its cached results are kept under, and the name errors give it."""

    name: str
    checkpoint: pathlib.Path | None
    sha256: str

    @classmethod
    def of(cls, policy: SweptPolicy | str | pathlib.Path) -> SweptPolicy:
        """``policy`` as it stands, or the checkpoint file at that path (hashed)."""
        if isinstance(policy, SweptPolicy):
            return policy
        return cls(str(policy), pathlib.Path(policy), file_sha256(policy))


def evaluate_condition(checkpoint: SweptPolicy | str | pathlib.Path, condition: Condition, episodes: int, seed: int,
                       num_envs: int, cache: str | pathlib.Path, policy: str = "greedy") -> dict:
    """Success (with its Wilson 95% interval) and distance (mean +- SE) of ``checkpoint``'s policy over
    ``episodes`` held-out episodes (a fresh layout each) under ``condition``; read from ``cache`` when it was
    flown before (same checkpoint bytes, condition, episodes, seed and policy), written there otherwise. A
    :class:`SweptPolicy` without a checkpoint (a run record's) is read from the cache alone: a result missing there
    is an error naming the policy and the condition."""
    from evrl.rl.evaluation import evaluate
    from evrl.rl.policy import load_policy

    swept = SweptPolicy.of(checkpoint)
    digest = swept.sha256
    path = pathlib.Path(cache) / digest[:16] / f"{condition.key}__n{episodes}_s{seed}_{policy}.json"
    if path.is_file():
        return json.loads(path.read_text())
    if swept.checkpoint is None:
        raise FileNotFoundError(
            f"runs: {swept.name} has no checkpoint here, and its policy (SHA-256 {digest[:16]}) has no result for "
            f"{condition.key} (episodes={episodes}, seed={seed}, {policy}) in cache={str(cache)!r}: pass the run "
            f"directory, which holds the checkpoint, to fly it.")
    checkpoint = swept.checkpoint
    t0 = time.perf_counter()
    actor, env, cfg = load_policy(checkpoint, "heldout", seed=seed, num_envs=min(num_envs, episodes),
                                  env_overrides={"heldout_layouts": "fresh", **condition.env},
                                  allow_mismatch=condition.allow)
    try:
        result = evaluate(env, actor, episodes, seed, policy=policy)
    finally:
        env.close()
    result.update(condition=condition.env, key=condition.key, checkpoint=str(checkpoint), checkpoint_sha256=digest,
                  representation=cfg.representation.name, train_seed=cfg.seed, seed=seed, policy=policy,
                  wall_s=time.perf_counter() - t0)
    atomic_write_bytes(json.dumps(result, indent=1).encode(), path)
    return result


def run_sweep(figure: Figure, checkpoints: Sequence[SweptPolicy | str | pathlib.Path], episodes: int, seed: int,
              num_envs: int, cache: str | pathlib.Path, progress: bool = True,
              labels: Sequence[str] | None = None) -> list[dict]:
    """Every (checkpoint, condition) of ``figure``, cached ones read back; a tqdm bar counts them.

    ``labels`` (one per checkpoint) name the series each run's results join (runs with one label pool as its
    seeds; e.g. two eVAEs under one representation); without them a run joins its representation's series.
    """
    from tqdm.auto import tqdm

    if labels is not None and len(labels) != len(checkpoints):
        raise ValueError(f"labels must give one label per run: {len(checkpoints)} runs, labels={list(labels)!r}.")
    policies = [SweptPolicy.of(c) for c in checkpoints]
    jobs = [(i, cond) for i in range(len(policies)) for cond in figure.conditions]
    rows = []
    for i, cond in tqdm(jobs, desc=f"fig {figure.name}", unit="condition", disable=not progress):
        row = evaluate_condition(policies[i], cond, episodes, seed, num_envs, cache)
        rows.append({**row, "series": labels[i] if labels is not None else row["representation"]})
    return rows


def _series(row: dict) -> str:
    return row.get("series") or row["representation"]


@dataclass
class SeriesPoint:
    """One representation at one condition: the seeds' success rates and distances, pooled."""

    successes: list[int] = field(default_factory=list)
    episodes: list[int] = field(default_factory=list)
    distances: list[float] = field(default_factory=list)
    distance_se: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        rates = [k / n for k, n in zip(self.successes, self.episodes)]
        k, n = sum(self.successes), sum(self.episodes)
        low, high = wilson_interval(k, n)
        s = len(rates)
        mean_d = sum(self.distances) / s
        se_d = (math.sqrt(variance_of_mean(self.distances, mean_d)) if s > 1
                else self.distance_se[0])
        return {"seeds": s, "success": sum(rates) / s, "success_ci95": [low, high], "distance": mean_d,
                "distance_se": se_d}


def aggregate(rows: Sequence[dict], figure: Figure) -> dict[tuple[str, str | None], dict]:
    """``{(representation, group value): {condition value: SeriesPoint.summary()}}``: the mean success across
    seeds with the Wilson 95% interval of all their episodes pooled, and the mean distance with the standard
    error across seeds (across episodes when there is one seed)."""
    points: dict = {}
    for r in rows:
        series = (_series(r), r["condition"].get(figure.group) if figure.group else None)
        p = points.setdefault(series, {}).setdefault(r["condition"][figure.axis], SeriesPoint())
        p.successes.append(round(r["success_rate"] * r["episodes"]))
        p.episodes.append(r["episodes"])
        p.distances.append(r["mean_distance"])
        p.distance_se.append(r["mean_distance_se"])
    return {s: {x: p.summary() for x, p in xs.items()} for s, xs in points.items()}


def condition_arms(rows: Sequence[dict]) -> dict[str, Arm]:
    """Each (series, condition)'s runs as an :class:`~evrl.rl.statistics.Arm` named :func:`at`'s way (and under
    their representation's name too, where one series label holds all of a representation's runs: the claims name
    representations): their per-episode outcomes where every run kept them (paired by layout seed), else their
    rates."""
    groups: dict[str, list[dict]] = {}
    series_of: dict[str, set[str]] = {}
    for r in rows:
        groups.setdefault(f"{_series(r)}@{r['key']}", []).append(r)
        series_of.setdefault(r["representation"], set()).add(_series(r))
    for r in rows:  # a representation flown under one series label is also its representation's arm
        if len(series_of[r["representation"]]) == 1 and _series(r) != r["representation"]:
            groups.setdefault(f"{r['representation']}@{r['key']}", []).append(r)
    arms = {}
    for name, runs in groups.items():
        records = [str(r.get("checkpoint")) for r in runs]
        if all("outcomes" in r for r in runs):
            arms[name] = Arm.from_outcomes(name, [r["outcomes"] for r in runs], records=records)
        else:
            arms[name] = Arm.from_rates(name, [r["success_rate"] for r in runs], records=records)
    return arms


def write_figure(rows: Sequence[dict], figure: Figure, png: str | pathlib.Path, md: str | pathlib.Path,
                 command: str = "", margin: float = 0.05, reps: int = 10000) -> dict:
    """The figure (success rate with its interval, and distance, against the condition; one line per
    representation, panels per group) and its markdown page: a header (the title, the figure, the paper's claim),
    then the command and the tables (per representation and seed, and aggregated). A rerun rewrites what is below
    the page's :func:`~evrl.rl.comparison.table_mark` and keeps the text above it (a reading of the figure).

    The generated part opens with the figure's claims (:attr:`Figure.claims`) judged by
    :func:`~evrl.rl.statistics.judge` on the runs' fresh-layout episodes under each condition; the page's JSON twin
    (``md`` with ``.json``) holds them."""
    from evrl.plots import _plt

    agg = aggregate(rows, figure)
    plt = _plt()
    groups = sorted({g for _, g in agg}, key=str)
    fig, axes = plt.subplots(2, len(groups), figsize=(4.6 * len(groups), 6.4), squeeze=False, sharex="col")
    order = [c.env[figure.axis] for c in figure.conditions]
    xs_all = list(dict.fromkeys(order))
    categorical = not all(isinstance(x, (int, float)) for x in xs_all)
    for j, g in enumerate(groups):
        for (rep, gg), pts in sorted(agg.items(), key=lambda kv: kv[0][0]):
            if gg != g:
                continue
            xs = [x for x in xs_all if x in pts]
            pos = [xs_all.index(x) for x in xs] if categorical else xs
            s = [pts[x]["success"] for x in xs]
            lo = [pts[x]["success"] - pts[x]["success_ci95"][0] for x in xs]
            hi = [pts[x]["success_ci95"][1] - pts[x]["success"] for x in xs]
            n = max(pts[x]["seeds"] for x in xs)
            label = f"{rep} ({n} seed{'s' if n > 1 else ''})"
            axes[0, j].errorbar(pos, s, yerr=[lo, hi], marker="o", capsize=3, label=label)
            axes[1, j].errorbar(pos, [pts[x]["distance"] for x in xs], yerr=[pts[x]["distance_se"] for x in xs],
                                marker="o", capsize=3, label=label)
        axes[0, j].set_ylim(-0.03, 1.03)
        axes[0, j].set_ylabel("success rate (95% Wilson)")
        axes[1, j].set_ylabel("distance (m, +- SE)")
        axes[1, j].set_xlabel(textwrap.fill(figure.xlabel or figure.axis, 52))  # within its panel's width
        axes[0, j].set_title(f"{figure.group}={g}" if figure.group else figure.title, fontsize=10)
        if categorical:
            axes[1, j].set_xticks(range(len(xs_all)), [str(x).replace("_", "\n") for x in xs_all])  # "moving\ntexture"
        axes[0, j].legend(fontsize=8)
    fig.suptitle(f"Fig. {figure.name}: {figure.title}", fontsize=11)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)

    head = (f"# Fig. {figure.name}: {figure.title}\n\n![fig{figure.name}]({pathlib.Path(png).name})\n\n"
            f"The paper's claim: {figure.claim}.")
    arms = condition_arms(rows)
    judged = judge(figure.claims, arms, margin=margin, reps=reps)
    twin = claims_json(judged, {k: a for k, a in arms.items() if any(k in r["arms"] for r in judged)})
    atomic_write_bytes((json.dumps({**twin, "margin": margin}, indent=1) + "\n").encode(),
                       pathlib.Path(md).with_suffix(".json"))
    rates_only = sorted({k for r in judged for k in r["arms"] if not arms[k].paired})
    lines = [f"Regenerate: `{command}`" if command else "", "",
             f"## Claims (computed by evrl.rl.statistics; JSON twin [{pathlib.Path(md).stem}.json]"
             f"({pathlib.Path(md).stem}.json))", "",
             claims_table(judged, margin) if judged else "No claim of this figure has both its arms among these runs.",
             *(["", f"Rates only (results without episodes; compared over seeds, unpaired): {', '.join(rates_only)}."]
               if rates_only else []), "",
             "## Per representation (mean across seeds; success: Wilson 95% interval of the pooled episodes; "
             "distance: standard error across seeds, across episodes where there is one seed)", "",
             f"| representation | {figure.group or ''} | {figure.axis} | seeds | success | 95% CI | distance (m) |",
             "|---|---|---|---|---|---|---|"]
    for (rep, g), pts in sorted(agg.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))):
        for x in xs_all:
            if x in pts:
                p = pts[x]
                lines.append(f"| {rep} | {'' if g is None else g} | {x} | {p['seeds']} | {p['success']:.2f} | "
                             f"{p['success_ci95'][0]:.2f}-{p['success_ci95'][1]:.2f} | {p['distance']:.1f} +- "
                             f"{p['distance_se']:.1f} |")
    lines += ["", "## Per run", "", "| representation | train seed | condition | episodes | success | 95% CI | "
              "distance (m) | wall (s) |", "|---|---|---|---|---|---|---|---|"]
    place = {c.key: i for i, c in enumerate(figure.conditions)}  # the figure's order (5 before 10), not the keys'
    for r in sorted(rows, key=lambda r: (_series(r), r["train_seed"], place.get(r["key"], len(place)), r["key"])):
        lo, hi = r["success_ci95"]
        lines.append(f"| {_series(r)} | {r['train_seed']} | {r['key']} | {r['episodes']} | "
                     f"{r['success_rate']:.2f} | {lo:.2f}-{hi:.2f} | {r['mean_distance']:.1f} +- "
                     f"{r['mean_distance_se']:.1f} | {r['wall_s']:.0f} |")
    text = results_page("\n".join(lines), md, figure.title, png, "robustness.py", head=head)
    atomic_write_bytes(text.encode(), md)
    return {"png": str(png), "md": str(md), "series": {f"{k[0]}|{k[1]}": v for k, v in agg.items()},
            "claims": judged}
