"""Experiment logging for recipes: TorchRL's CSVLogger and WandbLogger (offline by default)."""
from __future__ import annotations

import os
import pathlib


class RunLoggers:
    """CSV (always) and wandb (``mode``: ``"offline"`` by default, ``"online"`` or ``"disabled"``) loggers.

    wandb runs offline unless asked otherwise: no account and no network needed; ``wandb sync`` uploads later.
    """

    def __init__(self, out_dir: str | pathlib.Path, exp_name: str, wandb_mode: str = "offline",
                 project: str = "evrl", config: dict | None = None, run_id: str | None = None):
        from torchrl.record.loggers import CSVLogger

        if wandb_mode not in ("offline", "online", "disabled"):
            raise ValueError(f"wandb_mode must be 'offline', 'online' or 'disabled', got {wandb_mode!r}.")
        out_dir = pathlib.Path(out_dir)
        self.loggers = [CSVLogger(exp_name, log_dir=str(out_dir / "csv"))]
        self.wandb = None
        if wandb_mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            os.environ.setdefault("WANDB_SILENT", "true")
            self.wandb = WandbLogger(exp_name, offline=wandb_mode == "offline", save_dir=str(out_dir), project=project,
                                     log_env_packages=False, config=config or {}, id=run_id,
                                     resume="allow" if run_id else None)
            self.loggers.append(self.wandb)

    @property
    def run_id(self) -> str | None:
        return None if self.wandb is None else self.wandb.experiment.id

    def log(self, scalars: dict, step: int) -> None:
        for lg in self.loggers:
            for k, v in scalars.items():
                lg.log_scalar(k, float(v), step=step)

    def close(self) -> None:
        if self.wandb is not None:
            self.wandb.experiment.finish()
