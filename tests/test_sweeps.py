"""Hydra multiruns of the recipes (evrl.rl.sweeps): one run directory per job, threads per job from the launcher,
and the figure scripts reading a sweep directory. The joblib launcher runs for real."""
from __future__ import annotations

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import pytest

from evrl.rl.comparison import expand_runs
from evrl.rl.config import job_dir_name
from evrl.rl.sweeps import cores_per_job, in_multirun, job_out, launcher_cores

ROOT = pathlib.Path(__file__).resolve().parents[1]

TINY = ["representation=none", "preset=quick", "ppo.total_frames=32", "ppo.frames_per_batch=32",
        "ppo.minibatch_size=32", "ppo.epochs=1", "eval.eval_episodes=1", "eval.final_eval_episodes=1",
        "env.num_envs=2", "env.control_hz=50", "representation.obs_norm_steps=32", "logger.progress=false",
        "logger.wandb_mode=disabled"]


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / script), *args], capture_output=True, text=True,
                          timeout=600, env=env, cwd=ROOT)
    assert proc.returncode == 0, f"{script} {' '.join(args)}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def test_outside_a_multirun_a_run_keeps_its_out_and_its_threads():
    assert not in_multirun() and job_out("outputs/x") == "outputs/x" and launcher_cores() is None


def _launcher(*overrides: str):
    """``hydra.launcher`` of ppo_brp.py's config composed with ``overrides``, as the command line would."""
    from hydra import compose, initialize_config_dir

    from evrl.rl.config import register_configs

    register_configs()
    with initialize_config_dir(str(ROOT / "recipes" / "config" / "ppo_brp"), version_base="1.3"):
        return compose("config", list(overrides), return_hydra_config=True).hydra.launcher


LAUNCHERS = [("joblib", "hydra_joblib_launcher"), ("ray", "hydra_ray_launcher"),
             ("submitit_slurm", "hydra_submitit_launcher")]


@pytest.mark.parametrize("name,plugin", LAUNCHERS)
def test_the_documented_launchers_compose_and_give_each_job_its_cores(name, plugin):
    if importlib.util.find_spec(f"hydra_plugins.{plugin}") is None:
        pytest.skip(f"the {plugin} plugin is not installed (its extra: see the README)")
    extra = {"joblib": ["hydra.launcher.n_jobs=2"], "ray": ["hydra.launcher.ray.init.address=auto"],
             "submitit_slurm": ["hydra.launcher.partition=cpu", "hydra.launcher.cpus_per_task=4",
                                "hydra.launcher.timeout_min=240"]}[name]
    launcher = _launcher(f"hydra/launcher={name}", *extra)  # the README's commands
    assert plugin in launcher._target_
    assert cores_per_job(launcher, allowed=2) == {"joblib": 1, "ray": 1, "submitit_slurm": 4}[name]
    if name == "joblib":  # joblib's -1: one job per core
        assert cores_per_job(_launcher("hydra/launcher=joblib"), allowed=8) == 1
        assert cores_per_job(_launcher("hydra/launcher=joblib", "hydra.launcher.n_jobs=2"), allowed=8) == 4
    if name == "ray":
        assert cores_per_job(_launcher("hydra/launcher=ray", "+hydra.launcher.ray.remote.num_cpus=3")) == 3


def test_a_job_directory_is_named_by_its_overrides_and_stays_short():
    assert job_dir_name("representation=eip,seed=1", 3) == "representation=eip,seed=1"
    long = ",".join(f"ppo.key{i}=value{i}" for i in range(20))
    name = job_dir_name(long, 4)
    assert name.startswith("job4-") and len(name) == len("job4-") + 10
    assert job_dir_name(long, 4) == name and job_dir_name(long + "x", 4) != name  # a hash of the overrides


def test_sweep_directories_expand_to_their_runs_in_order(tmp_path):
    for job in ("b/seed=1", "a/seed=0", "a/seed=2"):
        (tmp_path / "sweep" / job / "checkpoints").mkdir(parents=True)
        (tmp_path / "sweep" / job / "checkpoints" / "last.pt").write_bytes(b"")
    single = tmp_path / "sweep" / "b" / "seed=1"
    assert expand_runs([single, tmp_path / "sweep" / "a"]) == [single, tmp_path / "sweep" / "a" / "seed=0",
                                                                 tmp_path / "sweep" / "a" / "seed=2"]
    with pytest.raises(FileNotFoundError, match=r"runs: '.*empty' is neither a ppo_brp.py run directory"):
        (tmp_path / "empty").mkdir()
        expand_runs([tmp_path / "empty"])


@pytest.mark.slow
def test_a_joblib_multirun_writes_one_run_per_job_with_the_cores_shared(tmp_path):
    out = tmp_path / "sweep"
    # two jobs side by side on the 2 cores (n_jobs=2): threads=auto gives each one core
    proc = _run("ppo_brp.py", "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1", *TINY,
                f"out={out}")
    assert proc.stdout.count("intra-op threads: 1 (asked 'auto'") == 2
    jobs = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(jobs) == 2 and (out / "multirun.yaml").is_file()
    seeds = []
    for job in jobs:
        config = json.loads((job / "config.json").read_text())
        summary = json.loads((job / "summary.json").read_text())
        assert config["out"] == str(job) and summary["frames"] == 32 and config["threads"] == "auto"
        seeds.append(summary["seed"])
    assert sorted(seeds) == [0, 1]

    # the table script takes the sweep directory itself: one row per job
    table = out.parent / "cmp.png"
    _run("compare_runs.py", f"runs=[{out}]", f"out={table}")
    md = table.with_suffix(".md")
    mark = "<!-- compare_runs.py rewrites what is below this line; the text above it is kept -->"
    head, body = md.read_text().split(mark)
    assert "![" in head and f'compare_runs.py "runs=[{out}]"' in head  # the figure and the command that made it
    rows = body.strip().splitlines()
    assert [r.split(" | ")[0] for r in rows[2:]] == ["| seed 0", "| seed 1"]
    # a rerun keeps the page's own text above the mark and rewrites the table
    md.write_text("# my sweep\n\nwhat I make of it\n\n" + mark + "\n\nan old table\n")
    _run("compare_runs.py", f"runs=[{out}]", f"out={table}")
    head, body = md.read_text().split(mark)
    assert head == "# my sweep\n\nwhat I make of it\n\n" and body.strip().splitlines()[2:] == rows[2:]
