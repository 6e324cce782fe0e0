"""Hydra multiruns of the recipes: one run directory per job under ``out``, and threads that fit the launcher.

``python recipes/ppo_brp.py -m seed=0,1,2 representation=full,eip out=runs/fig4a`` runs six jobs with Hydra's
launcher of choice (``hydra/launcher=joblib`` side by side on this machine, ``=ray`` on a Ray cluster,
``=submitit_slurm`` on Slurm; ``docs/scaling.md``). The training recipes' Hydra config (``evrl_hydra_runs`` in
:mod:`evrl.rl.config`) makes the sweep directory the recipe's ``out`` and each job's directory the job's own
overrides (``out/representation=eip,seed=1``), which is the job's ``out``: the figure scripts take the sweep
directory itself (:func:`evrl.rl.comparison.expand_runs`).

``threads=auto`` in a job (:func:`evrl.rl.threads.choose_threads`) counts the cores the launcher gives it, not
the cores idle at its start (jobs started together cannot see each other): the joblib launcher's ``n_jobs``
share the allowed cores, a Ray task has its ``hydra.launcher.ray.remote.num_cpus`` (1 by default), a Slurm task
its ``cpus_per_task`` (or the CPUs its allocation lets it run on).
"""
from __future__ import annotations

from evrl.rl.threads import allowed_cores


def _hydra():
    """Hydra's runtime config when a recipe runs under Hydra, else None (library use, tests)."""
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def in_multirun() -> bool:
    """Whether this process runs one job of a Hydra multirun (``-m``)."""
    from hydra.types import RunMode

    hc = _hydra()
    return hc is not None and hc.mode == RunMode.MULTIRUN


def job_out(out: str) -> str:
    """The run directory: in a multirun the job's own (``{out}/{its overrides}``), else ``out``."""
    return str(_hydra().runtime.output_dir) if in_multirun() else out


def launcher_cores() -> int | None:
    """The cores the multirun's launcher gives each job; None outside a multirun or where it does not say."""
    return cores_per_job(_hydra().launcher) if in_multirun() else None


def cores_per_job(launcher, allowed: int | None = None) -> int | None:
    """The cores a Hydra launcher config (``hydra.launcher``) gives each job; None where it does not say.

    joblib: the ``allowed`` cores (default: this process's) shared by the ``n_jobs`` jobs that run side by side
    (``-1``: one job per core); Ray: the task's ``ray.remote.num_cpus`` (Ray's default 1); submitit: its
    ``cpus_per_task`` (unset: None, and ``threads=auto`` counts the cores the allocation lets the job run on).
    """
    allowed = allowed_cores() if allowed is None else allowed
    target = str(launcher.get("_target_", ""))
    if "joblib" in target:  # n_jobs jobs side by side share the cores (joblib: -1 = all cores, -2 = all but one)
        n_jobs = int(launcher.get("n_jobs") or 1)
        side_by_side = n_jobs if n_jobs > 0 else max(1, allowed + 1 + n_jobs)
        return max(1, allowed // side_by_side)
    if "ray" in target:  # a Ray task reserves remote.num_cpus (Ray's default: 1)
        remote = (launcher.get("ray") or {}).get("remote") or {}
        return int(remote.get("num_cpus") or 1)
    if "submitit" in target and launcher.get("cpus_per_task"):
        return int(launcher.get("cpus_per_task"))
    return None
