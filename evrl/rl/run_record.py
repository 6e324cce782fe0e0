"""Run records: what a ``ppo_brp.py`` run's results rest on, in one small JSON file that outlives the run directory.

A run directory holds megabytes of checkpoints and logs that are rarely kept (a scratch disk, a cluster's job
directory, a machine that is reset). The figures and tables of ``compare_representations.py`` and
``compare_runs.py`` need much less: the run's config, its history (training returns, periodic validations), its
summary (the held-out test of the delivered policy, the selected step, wall time) and its fresh-layout
evaluations. A **run record** is exactly that, written atomically as ``<name>.run.json``; the comparison recipes
read records wherever they read run directories, so a figure regenerates from a results directory under version
control. The policy itself is not in a record, only its checkpoints' SHA-256: a robustness sweep
(``robustness.py``) flies the run's checkpoint, and redraws a figure from a record where every condition's result
is in its cache (kept under that hash).

Runs whose directories are already gone, and only their ``summary.json`` survives, make a record without a
history (:func:`record_from_summary`): their table rows regenerate, their curves cannot.

Examples:
    >>> import pathlib, tempfile
    >>> rec = record_from_summary({"representation": "eip", "seed": 1, "frames": 4096, "final_success_rate": 0.5},
    ...                           {"success_rate": 0.25})
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "eip_s1.run.json"
    >>> write_record(rec, path)
    >>> run = read_record(path)
    >>> run["config"]["representation"]["name"], run["config"]["seed"], run["frames"], run["history"]
    ('eip', 1, 4096, None)
    >>> run["eval_fresh"]["success_rate"]
    0.25
"""
from __future__ import annotations

import json
import pathlib

from evrl.checkpoints import atomic_write_bytes, file_sha256

RECORD_FORMAT = "evrl-run-record/1"
RECORD_SUFFIX = ".run.json"
# the fields of a loaded run (evrl.rl.comparison.load_run) that a record keeps
FIELDS = ("config", "frames", "history", "summary", "eval_train", "eval_fresh", "checkpoints", "env_id",
          "distill_history")  # distill_history: recipes/distill.py's rounds (labels, validation success, ...)


def is_record(path: str | pathlib.Path) -> bool:
    """Whether ``path`` names a run record file (``*.run.json``)."""
    return pathlib.Path(path).name.endswith(RECORD_SUFFIX)


def checkpoint_hashes(run_dir: str | pathlib.Path) -> dict[str, str]:
    """``{"best.pt": sha256, "last.pt": sha256}`` of a run directory's checkpoints, those present."""
    ckpts = pathlib.Path(run_dir) / "checkpoints"
    return {name: file_sha256(ckpts / name) for name in ("best.pt", "last.pt") if (ckpts / name).is_file()}


def record_of(run: dict) -> dict:
    """The record of a loaded run (:func:`evrl.rl.comparison.load_run`): its config, frames, history, summary and
    evaluations, the env it was trained on, its checkpoints' SHA-256 and the directory it was read from."""
    checkpoints = run.get("checkpoints") or checkpoint_hashes(run["dir"])
    return {"format": RECORD_FORMAT, "source": str(run["dir"]), **{k: run.get(k) for k in FIELDS},
            "checkpoints": checkpoints}


def record_from_summary(summary: dict, eval_fresh: dict | None = None, eval_train: dict | None = None,
                        source: str | None = None, checkpoints: dict[str, str] | None = None,
                        env_id: str | None = None) -> dict:
    """The record of a run known only by its ``summary.json`` (and ``evaluate_brp.py`` results, the SHA-256 of its
    checkpoints where known, ``{"best.pt": ...}``, and the env id it was trained on): no history.

    The summary names the representation, seed and env steps the comparisons group and count by; a summary without
    them is an error naming the missing keys.
    """
    missing = [k for k in ("representation", "seed", "frames") if k not in summary]
    if missing:
        raise ValueError(f"summary lacks {missing}: expected a ppo_brp.py summary.json (it names the representation, "
                         f"seed and frames), got keys {sorted(summary)}.")
    return {"format": RECORD_FORMAT, "source": source or summary.get("checkpoint"),
            "config": {"representation": {"name": summary["representation"]}, "seed": int(summary["seed"])},
            "frames": int(summary["frames"]), "history": None, "summary": summary, "eval_train": eval_train,
            "eval_fresh": eval_fresh, "checkpoints": dict(checkpoints or {}), "env_id": env_id}


def write_record(record: dict, path: str | pathlib.Path) -> None:
    """Write ``record`` to ``path`` (``*.run.json``) atomically."""
    path = pathlib.Path(path)
    if not is_record(path):
        raise ValueError(f"path must end in {RECORD_SUFFIX!r} (that is how the comparison recipes find records), "
                         f"got {str(path)!r}.")
    atomic_write_bytes((json.dumps(record, indent=1) + "\n").encode(), path)


def read_record(path: str | pathlib.Path) -> dict:
    """A record as :func:`evrl.rl.comparison.load_run` returns a run (``"dir"`` is the record's path), or an error
    naming the file and what it should hold."""
    path = pathlib.Path(path)
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"runs: {str(path)!r} is not a readable run record ({err}); expected a JSON file written by "
                         f"recipes/archive_runs.py.") from err
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        got = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"runs: {str(path)!r} has format {got!r}; expected a run record of format "
                         f"{RECORD_FORMAT!r} (recipes/archive_runs.py writes them).")
    return {"dir": path, **{k: record.get(k) for k in FIELDS}, "checkpoints": record.get("checkpoints") or {}}
