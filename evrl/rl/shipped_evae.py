"""The eVAEs that ship with evrl (``evrl/assets``): a fresh clone trains a policy without pretraining first.

Each :class:`ShippedEVAE` names its file, the SHA-256 it must have (checked on every load: a damaged or replaced
file is refused), the command that produced it and where its quality is reported. :func:`find_shipped_evae`
picks the one that fits a run: same inputs (polarity, time code), the same architecture and the same camera
(threshold, control rate, sensor size) as the pretraining the run would otherwise do. How it was trained
(steps, windows, loss) may differ from the run's ``evae`` keys; that is the point of shipping a better one.

Examples:
    >>> from evrl.rl.config import EVAEConfig
    >>> [s.name for s in SHIPPED_EVAES][:1]
    ['evae_full_200hz']
    >>> find_shipped_evae(EVAEConfig(threshold=0.35), camera_size=64) is None   # no shipped eVAE for that camera
    True
"""
from __future__ import annotations

import logging
import pathlib
from dataclasses import dataclass

from evrl.checkpoints import file_sha256, load_checkpoint
from evrl.rl.config import EVAEConfig

log = logging.getLogger(__name__)

ASSETS = pathlib.Path(__file__).resolve().parents[1] / "assets"
# what must agree between a run's would-be pretraining (its EVAEConfig) and a shipped eVAE's for one to replace
# the other: the inputs, the architecture and the camera
MATCH_KEYS = ("use_polarity", "use_time", "widths", "latent_dim", "threshold", "control_hz", "pool")


@dataclass(frozen=True)
class ShippedEVAE:
    """One eVAE file in ``evrl/assets``: its name, file, SHA-256, the command that made it and its report."""

    name: str
    file: str
    sha256: str
    command: str
    report: str = "docs/results/evae.md"
    root: pathlib.Path = ASSETS

    @property
    def path(self) -> pathlib.Path:
        return pathlib.Path(self.root) / self.file

    def verified_path(self) -> pathlib.Path:
        """The file's path once its SHA-256 is the one recorded here (``ValueError`` naming both otherwise)."""
        if not self.path.is_file():
            raise FileNotFoundError(f"the shipped eVAE {self.name!r} is missing: {self.path} (a partial checkout?).")
        digest = file_sha256(self.path)
        if digest != self.sha256:
            raise ValueError(f"the shipped eVAE {self.path} has SHA-256 {digest}, expected {self.sha256}: the file "
                             f"is damaged or was replaced; restore it with git (git checkout -- {self.path.name}).")
        return self.path

    def train_config(self) -> dict:
        """The :class:`~evrl.rl.config.EVAEConfig` it was pretrained with (as saved in its checkpoint)."""
        return load_checkpoint(self.verified_path(), "evae")["train_config"]


SHIPPED_EVAES: tuple[ShippedEVAE, ...] = (
    ShippedEVAE(
        name="evae_full_200hz",
        file="evae_full_200hz.pt",
        sha256="987cf35c5736c79e5b24bbcde7b82be50208700b4cc5e70432c57c1883753d75",
        # what ppo_brp.py seed=0 pretrains by default (then exported weights-only with export_evae)
        command="python recipes/train_evae.py evae.collect_steps=30000 evae.steps=3000 evae.batch_size=64 "
                "evae.window=step evae.seed=0 threads=1 out=outputs/evae_full_200hz",
    ),
    ShippedEVAE(
        name="evae_full_notime_200hz",
        file="evae_full_notime_200hz.pt",
        sha256="46689320af5231667a1de92cb69ca45434bcbf3e2790dae6d5a26469911c0e3d",
        # representation=full_notime: no time code, the unsigned latest-event target, event pixels weighted 5x
        # (docs/results/evae.md: the one eVAE whose latent reads the obstacles' bearing better than an untrained one)
        command="python recipes/train_evae.py evae.collect_steps=30000 evae.steps=3000 evae.batch_size=64 "
                "evae.window=step evae.use_time=false evae.target_mode=recency evae.event_weight=5 evae.seed=0 "
                "threads=1 out=outputs/evae_full_notime_200hz",
    ),
    ShippedEVAE(
        name="evae_full_notime_mixed",
        file="evae_full_notime_mixed.pt",
        sha256="e0268bd9f1cd011b778dbed4765270c6ded6daecdb53d60ac586ddd40d78226f",
        # full_notime's recipe on windows of 2.5-22 ms (log-uniform: one eVAE for 45-400 Hz control); a run gets it
        # with evae.window=mixed or representation.evae=shipped:evae_full_notime_mixed (docs/results/evae.md)
        command="python recipes/train_evae.py evae.collect_steps=30000 evae.steps=3000 evae.batch_size=64 "
                "evae.window=mixed evae.mixed_hz=[45,400] evae.use_time=false evae.target_mode=recency "
                "evae.event_weight=5 evae.seed=0 threads=1 out=outputs/evae_full_notime_mixed",
    ),
    ShippedEVAE(
        name="evae_full_notime_mixed_sum",
        file="evae_full_notime_mixed_sum.pt",
        sha256="48a294d90efbe53e9fcb171bbf84411663d6a3d2631d0e082c0c4fd383f1cb74",
        # the max_sum pool (the max beside the sum of the per-event features) on the 2 px event density, mixed
        # windows, 10,000 steps, seed 0: it meets both of issue 21's targets at 45 Hz (over four pretraining seeds
        # poles read 0.49-0.56, two under 0.5; docs/results/evae.md, points 9-10); a run gets it with
        # evae.window=mixed evae.pool=max_sum, or representation.evae=shipped:evae_full_notime_mixed_sum. Trained on
        # the flights of the default collection (30,000 steps of seed 0), here read back from an earlier run's data/
        # (train_config's data), by the code of stop 48 (shipped in commit 3a9d1a2); the training pass has since
        # added the same sums in another order (a dense histogram matmul, one MLP pass for both halves), so a rerun
        # agrees to float rounding at each step, not bitwise
        command="python recipes/train_evae.py evae.collect_steps=30000 evae.steps=10000 evae.batch_size=64 "
                "evae.window=mixed evae.mixed_hz=[45,400] evae.use_time=false evae.target_mode=recency "
                "evae.target_blur_px=2 evae.event_weight=5 evae.pool=max_sum evae.seed=0 threads=1 "
                "out=outputs/evae_full_notime_mixed_sum",
    ),
)


SHIPPED_PREFIX = "shipped:"  # representation.evae=shipped:NAME names a shipped eVAE


def shipped_evae(name: str, shipped_evaes: tuple[ShippedEVAE, ...] | None = None) -> ShippedEVAE:
    """The shipped eVAE called ``name`` (``ValueError`` listing the names otherwise)."""
    for shipped in SHIPPED_EVAES if shipped_evaes is None else shipped_evaes:
        if shipped.name == name:
            return shipped
    names = [s.name for s in (SHIPPED_EVAES if shipped_evaes is None else shipped_evaes)]
    raise ValueError(f"representation.evae={SHIPPED_PREFIX}{name}: no shipped eVAE is called {name!r}; expected "
                     f"one of {names}.")


def export_evae(src: str | pathlib.Path, dst: str | pathlib.Path, **extra) -> str:
    """Write the weights-only copy of a finished eVAE pretraining ``src`` (its ``checkpoints/last.pt``) to ``dst``
    (atomically): config, weights, step and the training config, without the optimiser and RNG states a resume
    needs. ``extra`` entries (the command that made it...) are added. Returns the new file's SHA-256, the value
    its :class:`ShippedEVAE` records."""
    from evrl.checkpoints import atomic_save
    from evrl.rl.config import IMPLIED_BEFORE_KEY

    ckpt = load_checkpoint(src, "evae")
    train = dict(ckpt["train_config"])
    for key, v in IMPLIED_BEFORE_KEY.items():  # a config saved before a key existed: the value it trained with
        if key.startswith("evae."):
            train.setdefault(key[len("evae."):], v)
    config = dict(ckpt["config"])
    if train.get("window") == "mixed" and "control_hz_range" not in config.get("extra", {}):
        # trained before its config recorded the rates its windows cover: they are its training config's mixed_hz
        config["extra"] = {**config.get("extra", {}), "control_hz_range": sorted(map(float, train["mixed_hz"]))}
    atomic_save({"kind": "evae", "format": ckpt.get("format", 1), "config": config,
                 "state_dict": ckpt["state_dict"], "step": ckpt["step"], "train_config": train, **extra}, dst)
    return file_sha256(dst)


def _mismatch(shipped: dict, cfg: EVAEConfig, camera_size: int, sensor_size) -> list[str]:
    wanted = {"use_polarity": cfg.use_polarity, "use_time": cfg.use_time, "widths": list(cfg.widths),
              "latent_dim": cfg.latent_dim, "threshold": float(cfg.threshold), "control_hz": float(cfg.control_hz),
              "pool": cfg.pool}
    shipped = {"pool": "max", **shipped}  # pretrained before evae.pool existed: the paper's max
    got = {k: (list(shipped[k]) if k == "widths" else float(shipped[k]) if k in ("threshold", "control_hz")
               else shipped[k]) for k in MATCH_KEYS}
    mixed = shipped.get("window") == "mixed"
    if mixed:  # mixed windows serve every control rate they cover
        lo, hi = sorted(map(float, shipped["mixed_hz"]))
        got["control_hz"] = wanted["control_hz"] if lo <= wanted["control_hz"] <= hi else f"{lo:g}-{hi:g} Hz"
    diff = [f"{k}: shipped {got[k]!r}, run {wanted[k]!r}" for k in MATCH_KEYS if got[k] != wanted[k]]
    if mixed != (cfg.window == "mixed"):  # a run asks for mixed windows (evae.window=mixed) or for one rate's
        diff.append(f"window: shipped {shipped.get('window')!r}, run {getattr(cfg.window, 'value', cfg.window)!r}")
    if tuple(sensor_size) != (camera_size, camera_size):
        diff.append(f"sensor: shipped {tuple(sensor_size)}, run {(camera_size, camera_size)}")
    return diff


def find_shipped_evae(cfg: EVAEConfig, camera_size: int = 64, require: bool = False,
                      shipped_evaes: tuple[ShippedEVAE, ...] = SHIPPED_EVAES) -> pathlib.Path | None:
    """The verified path of the shipped eVAE that fits a run whose pretraining would be ``cfg`` on a
    ``camera_size`` square camera, or None (``require=True``: a ``ValueError`` listing what differs)."""
    reasons = []
    for shipped in shipped_evaes:
        if not shipped.path.is_file() and not require:
            continue
        ckpt = load_checkpoint(shipped.verified_path(), "evae")
        diff = _mismatch(ckpt["train_config"], cfg, camera_size, ckpt["config"]["sensor_size"])
        if not diff:
            log.info("using the shipped eVAE %s (%s)", shipped.name, shipped.path)
            return shipped.path
        reasons.append(f"{shipped.name} ({'; '.join(diff)})")
    if require:
        raise ValueError("evae_source=shipped, but no shipped eVAE fits this run: " + (" | ".join(reasons) or
                         "none is shipped") + ". Use evae_source=auto or pretrain to pretrain one.")
    return None
