"""Runs compared: a run directory's (or run record's) config, history and results (:func:`load_run`), and the
representations figure and table (the paper's Fig. 4a): seeds of each representation averaged, with
standard-error bands.

Examples:
    >>> import numpy as np
    >>> grid, mean, se = mean_band([([0, 10], [0.0, 1.0]), ([0, 10], [1.0, 1.0])], points=3)
    >>> grid.tolist(), mean.tolist(), [round(float(v), 3) for v in se]
    ([0.0, 5.0, 10.0], [0.5, 0.75, 1.0], [0.5, 0.25, 0.0])
"""
from __future__ import annotations

import json
import math
import pathlib
import shlex
import sys
from collections.abc import Sequence

import numpy as np

from evrl.rl.evaluation import result_name, variance_of_mean
from evrl.rl.statistics import Arm, Claim, interval_estimates

DISTILL_RECORD = "distill.run.json"  # the record recipes/distill.py writes in its run directory

#: the paper's Fig. 4a claims (Vemprala et al. 2021, section 5): each "better beats worse" on fresh held-out layouts
FIG4A_CLAIMS = (
    Claim("BRP beats EIP (BRP-full)", "full", "eip"),
    Claim("BRP beats EIP (BRP-xy)", "xy_notime", "eip"),
    Claim("BRP beats RGB (BRP-full)", "full", "rgb"),
    Claim("BRP beats RGB (BRP-xy)", "xy_notime", "rgb"),
    Claim("EIVAE is worse than BRP (BRP-full)", "full", "eivae"),
    Claim("EIVAE is worse than BRP (BRP-xy)", "xy_notime", "eivae"),
    Claim("BRP-full beats a random eVAE (pretraining matters)", "full", "random_evae"),
    Claim("a camera beats no camera (BRP-full vs blind; a control)", "full", "none"),
)


def expand_runs(paths: Sequence[str | pathlib.Path]) -> list[pathlib.Path]:
    """Runs from run directories, run records and directories of either (a Hydra multirun's ``out``, an archive
    of records), in the given order.

    A path with ``checkpoints/last.pt`` is a run (a ``distill.py`` run: its ``distill.run.json``); a ``*.run.json``
    file is a run record (:mod:`evrl.rl.run_record`);
    any other directory stands for every run and record below it (sorted; a multirun's job directories,
    ``evrl.rl.sweeps``); a path that is none of these, or a directory with neither below it, is an error naming it.
    """
    from evrl.rl.run_record import RECORD_SUFFIX, is_record

    runs = []
    for path in map(pathlib.Path, paths):
        if (path / DISTILL_RECORD).is_file():  # a distill.py run: its record is what the comparisons read
            runs.append(path / DISTILL_RECORD)
            continue
        if (path / "checkpoints" / "last.pt").is_file() or (is_record(path) and path.is_file()):
            runs.append(path)
            continue
        found = sorted([p.parent.parent for p in path.glob("**/checkpoints/last.pt")
                        if not (p.parent.parent / DISTILL_RECORD).is_file()]
                       + list(path.glob(f"**/*{RECORD_SUFFIX}"))) if path.is_dir() else []
        if not found:
            raise FileNotFoundError(f"runs: {str(path)!r} is neither a ppo_brp.py run directory (with "
                                    f"checkpoints/last.pt), a run record (*{RECORD_SUFFIX}) nor a directory of "
                                    f"them (a multirun's out, an archive).")
        runs.extend(found)
    return runs


def load_run(run: str | pathlib.Path) -> dict:
    """A ``ppo_brp.py`` run's config, history and (when present) its summary and unseen-layout evaluations, from
    its directory or its record (:mod:`evrl.rl.run_record`; a record of a run known only by its summary has
    ``history`` None)."""
    from evrl.rl.run_record import is_record, read_record
    from evrl.rl.runs import load_ppo_checkpoint, untrained_baseline

    run = pathlib.Path(run)
    if is_record(run):
        return read_record(run)
    ckpt_path = run / "checkpoints" / "last.pt"
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"runs: {str(run)!r} has no checkpoints/last.pt; expected a ppo_brp.py run directory.")
    # read, not flown: a run on another env version is compared (under its env id), not refused
    ckpt = load_ppo_checkpoint(ckpt_path, any_env=True)
    read = (lambda p: json.loads(p.read_text()) if p.is_file() else None)
    summary = read(run / "summary.json") or {"untrained": untrained_baseline(ckpt["history"])}
    delivered = summary.get("checkpoint", "last.pt")  # the unseen-layout evaluations of the policy the run delivered
    return {"dir": run, "config": ckpt["config"], "frames": int(ckpt["frames"]), "history": ckpt["history"],
            "summary": summary, "eval_train": read(run / result_name("train", "fresh", delivered)),
            "eval_fresh": read(run / result_name("heldout", "fresh", delivered)), "env_id": ckpt.get("env_id")}


def running_mean(x: Sequence, y: Sequence, n: int) -> tuple[list, list]:
    """``y`` averaged over windows of ``n`` consecutive points, at each window's last ``x``."""
    y = np.asarray(y, dtype=np.float64)
    n = min(n, len(y))  # a short run: one window over all of it
    if n == 0:
        return [], []
    return list(x[n - 1:]), np.convolve(y, np.ones(n) / n, mode="valid").tolist()


def mean_band(curves: Sequence[tuple[Sequence, Sequence]], points: int = 60):
    """Curves ``(x, y)`` of several seeds on one grid (``points`` steps over the span they all cover, linear
    interpolation): ``(grid, mean, standard error)``; the error is NaN with one curve."""
    curves = [(np.asarray(x, float), np.asarray(y, float)) for x, y in curves if len(x)]
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    lo, hi = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    se = ys.std(0, ddof=1) / math.sqrt(len(ys)) if len(ys) > 1 else np.full(len(grid), np.nan)
    return grid, ys.mean(0), se


def group_by_representation(runs: Sequence[dict]) -> dict[str, list[dict]]:
    """Loaded runs keyed by their ``representation.name``, each group sorted by seed. Runs on more than one env
    version are kept apart: each key then carries its env's version (``full (v1)``, ``full (v2)``); so are runs of
    more than one method (``full (ppo)``, ``full (distill)``)."""
    envs = {r.get("env_id") for r in runs}
    methods = {(r.get("summary") or {}).get("method", "ppo") for r in runs}
    groups: dict[str, list[dict]] = {}
    for r in runs:
        name = r["config"]["representation"]["name"]
        if len(methods) > 1:  # PPO's and distilled runs of one representation are arms of their own
            name = f"{name} ({(r.get('summary') or {}).get('method', 'ppo')})"
        if len(envs) > 1:
            name = f"{name} ({str(r.get('env_id')).rsplit('-', 1)[-1]})"
        groups.setdefault(name, []).append(r)
    return {k: sorted(v, key=lambda r: r["config"]["seed"]) for k, v in groups.items()}


def representations_figure(groups: dict[str, list[dict]], path: str | pathlib.Path, smooth: int = 10,
                           title: str = "") -> None:
    """Training return and validation success against env steps: per representation the mean across seeds with
    a standard-error band, shared axes. Runs without a history (records of runs known by their summary alone) are
    in the table, not in the curves; each legend entry counts the seeds its curves average."""
    from evrl.plots import _plt
    from evrl.rl.representations import REPRESENTATIONS

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for name, runs in groups.items():
        runs = [r for r in runs if r["history"] is not None]
        if not runs:
            continue
        label = f"{REPRESENTATIONS[name].label if name in REPRESENTATIONS else name} ({len(runs)} seed" \
                f"{'s' if len(runs) > 1 else ''})"
        panels = ([running_mean(r["history"]["frames"], r["history"]["train_return"], smooth) for r in runs],
                  [(r["history"]["eval_frames"], r["history"]["success"]) for r in runs])
        for ax, series in zip(axes, panels):
            grid, mean, se = mean_band(series)
            if not grid.size:
                continue
            line, = ax.plot(grid, mean, label=label)
            if len(runs) > 1:
                ax.fill_between(grid, mean - se, mean + se, color=line.get_color(), alpha=0.2)
    axes[0].set_ylabel(f"training episode return (mean of {smooth} rollouts)")
    axes[1].set_ylabel("validation success rate")
    axes[1].set_ylim(-0.03, 1.03)
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    if axes[1].get_legend_handles_labels()[0]:
        axes[1].legend(fontsize=8)
    fig.suptitle(title or "representations: mean across seeds +- standard error", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def arms_of(groups: dict[str, list[dict]]) -> dict[str, Arm]:
    """Each representation's runs as an :class:`~evrl.rl.statistics.Arm` of their fresh-layout tests: per-episode
    outcomes where every run kept them (paired by layout seed), else each run's rate ("rates only"). Runs without a
    fresh-layout test are left out; a representation with none has no arm."""
    arms = {}
    for name, runs in groups.items():
        runs = [r for r in runs if r.get("eval_fresh")]
        if not runs:
            continue
        records = [str(r["dir"]) for r in runs]
        if all("outcomes" in r["eval_fresh"] for r in runs):
            arms[name] = Arm.from_outcomes(name, [r["eval_fresh"]["outcomes"] for r in runs], records=records)
        else:
            arms[name] = Arm.from_rates(name, [r["eval_fresh"]["success_rate"] for r in runs], records=records)
    return arms


def claims_figure(arms: dict[str, Arm], rows: Sequence[dict], path: str | pathlib.Path, title: str = "") -> dict:
    """rliable's two views side by side: each arm's IQM of its seeds' success with a 95% stratified-bootstrap
    interval, and each claim's probability of improvement; returns the interval estimates it drew."""
    from evrl.plots import _plt

    plt = _plt()
    est = interval_estimates({k: a.seed_means()[:, None] for k, a in arms.items()}) if arms else {}
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.5 + 0.45 * max(len(est), len(rows), 2)))
    names = list(est)
    for i, k in enumerate(names):
        low, high = est[k]["iqm_ci95"]
        axes[0].plot([low, high], [i, i], lw=6, alpha=0.5, solid_capstyle="butt")
        axes[0].plot([est[k]["iqm"]], [i], "k|", ms=14)
    axes[0].set_yticks(range(len(names)), [f"{k} ({arms[k].seeds} seeds)" for k in names])
    axes[0].set_xlabel("IQM of the seeds' fresh-layout success (95% CI)")
    axes[0].set_xlim(-0.02, 1.02)
    for i, r in enumerate(rows):
        axes[1].barh(i, r["probability_of_improvement"], color={"established": "tab:green", "refuted": "tab:red",
                                                                "equivalent": "tab:blue"}.get(r["verdict"], "0.6"))
    axes[1].set_yticks(range(len(rows)), [f"P({r['arms'][0]} > {r['arms'][1]}): {r['verdict']}" for r in rows])
    axes[1].axvline(0.5, color="k", lw=0.8, ls="--")
    axes[1].set_xlim(0, 1)
    axes[1].set_xlabel("probability of improvement")
    for ax in axes:
        ax.grid(alpha=0.3, axis="x")
    fig.suptitle(title or "claims: IQM and probability of improvement", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return est


def _cell(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _mean_se(values: Sequence[float]) -> str:
    v = [x for x in values if x is not None]
    if not v:
        return "-"
    m = sum(v) / len(v)
    if len(v) == 1:
        return f"{m:.2f}"
    return f"{m:.2f} +- {math.sqrt(variance_of_mean(v, m)):.2f}"


def welch_difference(a: Sequence[float], b: Sequence[float]) -> tuple[float, float | None, float | None]:
    """The difference of the means of ``a`` and ``b`` (seeds of two representations), its standard error
    ``sqrt(s_a^2/n_a + s_b^2/n_b)`` and Welch's t (their ratio); the error and t are None unless each side has at
    least two values and the error is above zero."""
    if not a or not b:
        raise ValueError(f"welch_difference needs values on both sides, got a={list(a)}, b={list(b)}.")
    ma, mb = sum(a) / len(a), sum(b) / len(b)
    if len(a) < 2 or len(b) < 2:
        return ma - mb, None, None
    se = math.sqrt(variance_of_mean(a, ma) + variance_of_mean(b, mb))
    return ma - mb, (se if se > 0 else None), ((ma - mb) / se if se > 0 else None)


def _versus(values: Sequence[float | None], reference: Sequence[float | None]) -> str:
    a, b = [x for x in values if x is not None], [x for x in reference if x is not None]
    if not a or not b:
        return "-"
    d, se, t = welch_difference(a, b)
    return f"{d:+.2f}" if se is None else f"{d:+.2f} +- {se:.2f} (t = {t:.1f})"


def representations_table(groups: dict[str, list[dict]], reference: str = "full") -> str:
    """Markdown: per representation and seed, then per representation (mean +- standard error across seeds).

    "fresh: steps near a wall" is the share of the fresh-layout test's steps flown within 1.2 m of a wall
    (:func:`evrl.rl.evaluation.evaluate`; env v1's obstacle-free band, where a blind policy flew). Where the
    ``reference`` representation is among the groups, the second table also gives each one's fresh-layout success
    minus the reference's: the difference of the means +- its standard error, and Welch's t
    (:func:`welch_difference`; |t| near 2 or more with 3 seeds a side is where a difference starts to show)."""
    def get(d, k):
        return None if d is None else d.get(k)

    lines = ["| representation | seed | env steps | test success (95% CI) | fresh layouts success | test distance (m) | "
             "selected at step | wall (min) | env steps/s | fresh: steps near a wall |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, runs in groups.items():
        for r in runs:
            s = r["summary"]
            ci = s.get("final_success_ci95")
            test = "-" if ci is None else f"{s['final_success_rate']:.2f} ({ci[0]:.2f}-{ci[1]:.2f})"
            lines.append(" | ".join([
                f"| {name}", str(r["config"]["seed"]), f"{r['frames']:,}", test,
                _cell(get(r["eval_fresh"], "success_rate"), ".2f"), _cell(s.get("final_mean_distance"), ".1f"),
                str(s.get("selected_frames", "-")), _cell(s.get("wall_s") and s["wall_s"] / 60, ".0f"),
                _cell(s.get("env_steps_per_s"), ".0f"), _cell(get(r["eval_fresh"], "near_wall_fraction"), ".2f")])
                + " |")
    def fresh(runs):
        return [get(r["eval_fresh"], "success_rate") for r in runs]

    versus = reference in groups
    lines += ["", "| representation | seeds | test success | fresh layouts success | test distance (m) |"
              + (f" fresh: minus {reference} |" if versus else ""),
              "|---|---|---|---|---|" + ("---|" if versus else "")]
    for name, runs in groups.items():
        lines.append(f"| {name} | {len(runs)} | {_mean_se([r['summary'].get('final_success_rate') for r in runs])} | "
                     f"{_mean_se(fresh(runs))} | {_mean_se([r['summary'].get('final_mean_distance') for r in runs])} |"
                     + ((" - |" if name == reference else f" {_versus(fresh(runs), fresh(groups[reference]))} |")
                        if versus else ""))
    return "\n".join(lines)


def table_mark(script: str) -> str:
    """The line of a results page above which ``script`` keeps the text, and below which it rewrites the table."""
    return f"<!-- {script} rewrites what is below this line; the text above it is kept -->"


def _shell_word(arg: str) -> str:
    """``arg`` as a shell reads it back, written as a person would: bare, in double quotes (Hydra's lists of
    quoted strings), or shell-quoted where neither will do."""
    if shlex.quote(arg) == arg:
        return arg
    if not any(c in arg for c in '"$`\\!'):
        return f'"{arg}"'
    return shlex.quote(arg)


def command_line(script: str) -> str:
    """The command that is running ``recipes/{script}``, as a person would type it again (``sys.argv``, each
    argument quoted where a shell needs it: Hydra lists with spaces, quoted strings)."""
    return " ".join(_shell_word(a) for a in ["python", f"recipes/{script}", *sys.argv[1:]])


def results_page(text: str, md: str | pathlib.Path, title: str, figure: str | pathlib.Path, script: str,
                 head: str | None = None) -> str:
    """The markdown page ``md`` that ``recipes/{script}`` writes: the text above :func:`table_mark` of an existing
    page, kept as it stands (its discussion survives a rerun), else ``head`` (default: the title, the figure, the
    command that made it, as typed: ``sys.argv``); then the mark and the table ``text``."""
    md, mark = pathlib.Path(md), table_mark(script)
    old = md.read_text() if md.is_file() else ""
    if mark in old:
        head = old.split(mark, 1)[0].rstrip("\n")
    elif head is None:
        head = f"# {title}\n\n![{title}]({pathlib.Path(figure).name})\n\nMade by `{command_line(script)}`."
    return f"{head}\n\n{mark}\n\n{text}\n"
