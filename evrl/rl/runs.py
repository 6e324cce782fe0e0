"""A run's bookkeeping: its config (fresh, or a resumed checkpoint's), its directory, threads and seed.

With ``resume=PATH`` the checkpoint's saved config is the base and only the keys given on the command line
override it, key by key: a run goes on as it started (same ``out``, seed, schedules), whatever today's
defaults are.
"""
from __future__ import annotations

import pathlib

import torch
from omegaconf import DictConfig, OmegaConf

from evrl.checkpoints import load_checkpoint
from evrl.envs import ENV_ID
from evrl.rl.config import PPOBRPConfig, TrainEVAEConfig, as_dict, from_dict, to_config
from evrl.rl.sweeps import job_out
from evrl.rl.threads import set_threads
from evrl.rl.ppo import CHECKPOINT_FORMAT

# config groups a resume cannot change (they set many keys at once; the run's saved values stand)
_GROUPS = ("representation", "preset")
# config groups a resume may change, by the keys they set (a run collected by workers may resume on others)
_KEYED_GROUPS = {"collector": ("collector.kind", "collector.workers")}


def override_keys(task_overrides: list[str]) -> list[str]:
    """The dotted keys a command line's ``key=value`` overrides set (Hydra's ``overrides.task``)."""
    return [o.split("=", 1)[0].lstrip("+~") for o in task_overrides]


def _new_run_or_resume_path(composed: DictConfig):
    """``(typed config, None)`` for a new run (its ``out`` a multirun job's own directory), or ``(None, path)`` of
    the checkpoint file ``resume`` names (a ``ValueError`` if it is not a file)."""
    resume = composed.get("resume")
    if not resume:
        cfg = to_config(composed)
        cfg.out = job_out(cfg.out)  # a multirun job's own directory (evrl.rl.sweeps)
        return cfg, None
    path = pathlib.Path(resume)
    if not path.is_file():
        raise ValueError(f"resume must be a checkpoint file (checkpoints/last.pt of a run), got {str(path)!r}.")
    return None, path


def resolve_ppo_config(composed: DictConfig, task_overrides: list[str]) -> tuple[PPOBRPConfig, dict | None]:
    """The run's typed config and, with ``resume``, the checkpoint it continues.

    ``composed``: Hydra's config (defaults, groups and overrides); ``task_overrides``: the command line's
    ``key=value`` strings. A resume takes the checkpoint's config, then the command line's keys from ``composed``.
    """
    cfg, path = _new_run_or_resume_path(composed)
    if path is None:
        return cfg, None
    keys = [k for k in override_keys(task_overrides) if k != "resume"]
    keys = [g for k in keys for g in _KEYED_GROUPS.get(k, (k,))]
    groups = [k for k in keys if k in _GROUPS]
    if groups:
        raise ValueError(f"resume continues a run with its saved config; the config group(s) {groups} cannot change "
                         f"it (override single keys, e.g. ppo.total_frames=...).")
    ckpt = load_ppo_checkpoint(path)
    overrides = {k: OmegaConf.select(composed, k) for k in keys}
    overrides["resume"] = str(path)
    return from_dict(PPOBRPConfig, ckpt["config"], overrides), ckpt


# the eVAE keys a resumed pretraining may change: how long it runs. The others fix its model, optimiser, data and
# sampler, which the checkpoint holds as they were (a new value would be another run, or fail to load)
EVAE_RESUMABLE = ("evae.steps",)


def resolve_train_evae_config(composed: DictConfig, task_overrides: list[str]) -> tuple[TrainEVAEConfig, dict | None]:
    """``train_evae.py``'s typed config and, with ``resume``, the checkpoint it continues.

    A resume takes the checkpoint's saved eVAE config (``train_config``) and its run directory (unless ``out=``
    is given); the command line may set ``evae.steps`` and the keys not saved (``logger.*``, ``threads``). Any other
    ``evae.*`` key given with a value other than the saved one is a ``ValueError`` naming both values (a key given
    with the saved value is accepted)."""
    cfg, path = _new_run_or_resume_path(composed)
    if path is None:
        return cfg, None
    keys = [k for k in override_keys(task_overrides) if k != "resume"]
    if "preset" in keys:
        raise ValueError("resume continues a run with its saved config; preset= cannot change it (override single "
                         "keys, e.g. evae.steps=...).")
    ckpt = load_checkpoint(path, "evae")
    if "train_config" not in ckpt:
        raise ValueError(f"resume={str(path)!r} holds no training config (an exported or foreign eVAE file, not a "
                         f"train_evae.py run's checkpoints/last.pt): it cannot be resumed.")
    data = OmegaConf.to_container(composed, resolve=True)
    data.update(evae=ckpt["train_config"], out=str(path.parent.parent))
    overrides = {k: OmegaConf.select(composed, k) for k in keys if not k.startswith("evae.") or k in EVAE_RESUMABLE}
    cfg = from_dict(TrainEVAEConfig, data, {**overrides, "resume": str(path)})
    asked, saved = OmegaConf.create(as_dict(to_config(composed))), OmegaConf.create(as_dict(cfg))
    changed = [f"{k}={OmegaConf.select(asked, k)!r} (the run's: {OmegaConf.select(saved, k)!r})" for k in keys
               if k.startswith("evae.") and k not in EVAE_RESUMABLE
               and OmegaConf.select(asked, k) != OmegaConf.select(saved, k)]
    if changed:
        raise ValueError(f"resume continues the run with its saved eVAE config; the command line changes "
                         f"{', '.join(changed)}. Only {', '.join(EVAE_RESUMABLE)} may change; for new training from "
                         f"these weights start a run with evae.init={path}.")
    return cfg, ckpt


def load_ppo_checkpoint(path: str | pathlib.Path, any_env: bool = False) -> dict:
    """A policy checkpoint of this evrl's format, or an error naming the file and what it should be.

    ``any_env=True`` reads a checkpoint of another env version too (its history and config are compared, not
    flown); otherwise one trained on another version is refused."""
    ckpt = load_checkpoint(path, "ppo", formats=(CHECKPOINT_FORMAT,))
    if not any_env and ckpt.get("env_id") != ENV_ID:
        raise ValueError(f"{path} was trained on {ckpt.get('env_id')!r}; this evrl builds {ENV_ID!r} (see the "
                         f"version history of evrl.envs.DroneObstacleEnv): retrain the policy on it.")
    return ckpt


def start_run(out: str | pathlib.Path, threads: int | str, seed: int) -> pathlib.Path:
    """Create the run directory, set the intra-op threads (``"auto"``: :func:`evrl.rl.threads.set_threads`)
    and torch's seed; return the directory."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    set_threads(threads)
    torch.manual_seed(int(seed))
    return out


def untrained_baseline(history: dict) -> dict | None:
    """The step-0 evaluation of a run's history (fresh runs make one)."""
    if history["eval_frames"][:1] != [0]:
        return None
    return {"success_rate": history["success"][0], "mean_distance": history["distance"][0]}
