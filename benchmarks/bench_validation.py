"""A PPO run's wall time with its validations flown beside training (``eval.background=true``, the default) against
the same run validating in line (the reference), side by side in one invocation.

Run: python benchmarks/bench_validation.py [--frames 40960] [--eval-every 2] [--repeats 1]

Each row is ``python recipes/ppo_brp.py`` as a user runs it (the shipped eVAE, poles at 200 Hz, 8 courses,
``threads=2``), shortened to ``--frames`` env steps and validating every ``--eval-every`` rollouts (the default
run: 10; a smaller number weighs the validations more), with no final tests. It reports the training wall time
(``summary.json``'s ``wall_s``: PPO with its validations), env steps/s and the ratio over the reference, and checks
that both modes trained the same run (every logged scalar equal). The two modes alternate ``--repeats`` times, so a
drift of the machine's speed reaches both.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run(out: pathlib.Path, background: bool, frames: int, eval_every: int) -> dict:
    """One shortened default run; its summary.json and its logged scalars."""
    args = [sys.executable, str(ROOT / "recipes" / "ppo_brp.py"), f"ppo.total_frames={frames}",
            f"eval.eval_every={eval_every}", "eval.final_eval_episodes=1", "eval.fresh_test_episodes=0",
            f"eval.background={str(background).lower()}", "threads=2", "logger.progress=false",
            "logger.wandb_mode=disabled", f"out={out}"]
    subprocess.run(args, check=True, capture_output=True, cwd=ROOT)
    scalars = out / "csv" / "ppo_brp" / "scalars"
    logged = {p.stem: p.read_text() for p in sorted(scalars.glob("*.csv")) if p.stem != "env_steps_per_s"}
    return {**json.loads((out / "summary.json").read_text()), "logged": logged}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=40960, help="env steps of each run (default: 20 rollouts)")
    ap.add_argument("--eval-every", type=int, default=2, help="rollouts between validations (ppo_brp.py: 10)")
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    rows = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for background in (False, True):
                rows[background].append(run(pathlib.Path(tmp) / f"{background}_{r}", background, args.frames,
                                            args.eval_every))
    same = all(a["logged"] == b["logged"] for a, b in zip(rows[False], rows[True]))
    ref = sum(s["wall_s"] for s in rows[False]) / args.repeats
    print(f"{'validations':34s} {'wall s':>8s} {'env steps/s':>12s} {'ratio':>6s}")
    print("-" * 64)
    for background, label in ((False, "in line (reference)"), (True, "beside training (eval.background)")):
        wall = sum(s["wall_s"] for s in rows[background]) / args.repeats
        sps = sum(s["env_steps_per_s"] for s in rows[background]) / args.repeats
        print(f"{label:34s} {wall:8.1f} {sps:12.0f} {ref / wall:5.2f}x")
    print(f"({args.frames} env steps, a validation every {args.eval_every} rollouts, {args.repeats} run(s) of each, "
          f"alternating; the same run in both modes, every logged scalar equal: {same})")


if __name__ == "__main__":
    main()
