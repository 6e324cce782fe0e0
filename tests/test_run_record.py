"""evrl.rl.run_record: a run's record written and read back, found among run directories, compared without a history."""
from __future__ import annotations

import json

import pytest

from evrl.rl.comparison import expand_runs, group_by_representation, load_run, representations_figure, \
    representations_table
from evrl.rl.run_record import RECORD_FORMAT, read_record, record_from_summary, write_record

SUMMARY = {"representation": "eip", "seed": 2, "frames": 501760, "final_success_rate": 0.875,
           "final_success_ci95": [0.74, 0.95], "final_mean_distance": 96.7, "selected_frames": 450560,
           "wall_s": 6480.0, "env_steps_per_s": 77.6}


def _history(n: int) -> dict:
    return {"frames": [4096 * (k + 1) for k in range(n)], "train_return": [float(k) for k in range(n)],
            "eval_frames": [0, 4096 * n], "success": [0.0, 0.5], "distance": [40.0, 80.0]}


def test_a_record_reads_back_as_a_loaded_run(tmp_path):
    rec = {**record_from_summary(SUMMARY, {"success_rate": 0.75}), "history": _history(3)}
    write_record(rec, tmp_path / "eip_s2.run.json")
    run = load_run(tmp_path / "eip_s2.run.json")
    assert run["dir"] == tmp_path / "eip_s2.run.json"
    assert run["config"] == {"representation": {"name": "eip"}, "seed": 2} and run["frames"] == 501760
    assert run["summary"] == SUMMARY and run["eval_fresh"] == {"success_rate": 0.75} and run["eval_train"] is None
    assert run["history"] == _history(3)


def test_bad_records_are_refused_naming_the_file_and_what_was_expected(tmp_path):
    with pytest.raises(ValueError, match=r"path must end in '\.run\.json'"):
        write_record(record_from_summary(SUMMARY), tmp_path / "eip.json")
    (tmp_path / "other.run.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match=rf"other\.run\.json.*format 'something-else'; expected .*{RECORD_FORMAT}"):
        read_record(tmp_path / "other.run.json")
    (tmp_path / "cut.run.json").write_text('{"format": ')  # a truncated file
    with pytest.raises(ValueError, match=r"cut\.run\.json' is not a readable run record"):
        read_record(tmp_path / "cut.run.json")
    with pytest.raises(ValueError, match=r"summary lacks \['seed'\]"):
        record_from_summary({k: v for k, v in SUMMARY.items() if k != "seed"})


def test_records_are_found_in_a_directory_beside_run_directories(tmp_path):
    (tmp_path / "sweep" / "seed=0" / "checkpoints").mkdir(parents=True)
    (tmp_path / "sweep" / "seed=0" / "checkpoints" / "last.pt").write_bytes(b"")
    for seed in (1, 0):
        write_record(record_from_summary({**SUMMARY, "seed": seed}), tmp_path / "archive" / f"eip_s{seed}.run.json")
    runs = expand_runs([tmp_path / "archive", tmp_path / "sweep", tmp_path / "archive" / "eip_s1.run.json"])
    assert runs == [tmp_path / "archive" / "eip_s0.run.json", tmp_path / "archive" / "eip_s1.run.json",
                    tmp_path / "sweep" / "seed=0", tmp_path / "archive" / "eip_s1.run.json"]
    with pytest.raises(FileNotFoundError, match=r"neither a ppo_brp\.py run directory .* a run record"):
        expand_runs([tmp_path / "nothing.run.json"])


def test_runs_without_a_history_are_in_the_table_and_not_in_the_curves(tmp_path):
    with_curves = {**record_from_summary({**SUMMARY, "seed": 0, "final_success_rate": 0.5}), "history": _history(4)}
    without = record_from_summary({**SUMMARY, "seed": 1, "final_success_rate": 1.0})
    for i, rec in enumerate((with_curves, without)):
        write_record(rec, tmp_path / f"r{i}.run.json")
    groups = group_by_representation([load_run(p) for p in expand_runs([tmp_path])])
    means = [line for line in representations_table(groups).splitlines() if line.startswith("| eip | 2 |")]
    assert means == ["| eip | 2 | 0.75 +- 0.25 | - | 96.70 +- 0.00 |"]  # both seeds counted
    representations_figure(groups, tmp_path / "fig.png")
    assert (tmp_path / "fig.png").stat().st_size > 5000
    only_summaries = group_by_representation([load_run(tmp_path / "r1.run.json")])
    representations_figure(only_summaries, tmp_path / "empty.png")  # no curves at all: empty panels, no error
    assert (tmp_path / "empty.png").is_file()
