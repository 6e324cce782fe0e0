"""The frozen eVAE a policy sees through: given, or pretrained once per config and cached immutably; checked.

A policy checkpoint embeds the eVAE it was trained with (:func:`evae_payload`: config, weights and the
SHA-256 of the file they came from), so it loads anywhere without the original file. A pretrained eVAE is
cached as ``{cache}/evae-v{N}-{hash}/evae.pt`` (:func:`encoder_cache_dir`: ``N`` the env version its flights came
from, ``hash`` that of its full :class:`~evrl.rl.config.EVAEConfig`): a later pretraining with other settings or
on another env version goes elsewhere, and a finished ``evae.pt`` is never rewritten.
:func:`check_encoder_fits` refuses an env whose camera differs from the one the eVAE learnt from.
"""
from __future__ import annotations

import hashlib
import logging
import pathlib

from evrl.checkpoints import atomic_write_bytes, file_sha256, load_checkpoint
from evrl.rl.config import EIVAEConfig, EnvConfig, EVAEConfig, LoggerConfig, config_hash
from evrl.rl.representations import Representation

log = logging.getLogger(__name__)

# the env settings an eVAE is trained for, and where its config records them
CAMERA_KEYS = ("threshold", "control_hz")


def evae_payload(path: str | pathlib.Path) -> dict:
    """An eVAE checkpoint's config and weights, with the file's SHA-256 and path (what policy checkpoints embed).
    ``path`` may name a shipped eVAE, ``"shipped:NAME"`` (:data:`~evrl.rl.shipped_evae.SHIPPED_EVAES`; its SHA-256
    verified)."""
    from evrl.rl.shipped_evae import SHIPPED_PREFIX, shipped_evae

    if isinstance(path, str) and path.startswith(SHIPPED_PREFIX):
        path = shipped_evae(path[len(SHIPPED_PREFIX):]).verified_path()
    return encoder_payload(path, "evae")


def check_encoder_fits(evae: dict, env: EnvConfig, rep: Representation, allow: tuple[str, ...] = ()) -> None:
    """Refuse (``ValueError`` naming both values) an env or representation the eVAE was not trained for.

    ``allow`` names the camera keys (``"threshold"``, ``"control_hz"``) an experiment changes on purpose
    (a robustness sweep evaluates a policy at other rates and thresholds).
    """
    config = evae["config"]
    if config.get("use_polarity") != rep.use_polarity:
        raise ValueError(f"the eVAE ({evae.get('source', 'embedded')}) has use_polarity={config.get('use_polarity')}, "
                         f"but representation {rep.name!r} needs use_polarity={rep.use_polarity}.")
    if rep.use_time is not None and bool(config.get("use_time", True)) != rep.use_time:
        raise ValueError(f"the eVAE ({evae.get('source', 'embedded')}) has use_time={config.get('use_time', True)}, "
                         f"but representation {rep.name!r} needs use_time={rep.use_time} (set evae.use_time).")
    trained = config.get("extra", {})
    for key in CAMERA_KEYS:
        if key in allow or key not in trained:
            continue
        if key == "control_hz" and "control_hz_range" in trained:  # mixed windows: any rate they cover
            lo, hi = (float(hz) for hz in trained["control_hz_range"])
            if not lo <= float(env.control_hz) <= hi:
                raise ValueError(f"env.control_hz={env.control_hz} is outside the {lo:g}-{hi:g} Hz the eVAE "
                                 f"({evae.get('source', 'embedded')}) was trained for (its mixed windows); use an eVAE "
                                 f"trained for it, or allow the mismatch on purpose.")
            continue
        if float(trained[key]) != float(getattr(env, key)):
            raise ValueError(f"env.{key}={getattr(env, key)} differs from the {key}={trained[key]} the eVAE "
                             f"({evae.get('source', 'embedded')}) was trained with; use an eVAE trained for it, "
                             f"or allow the mismatch on purpose.")


def pretrained_evae(cfg: EVAEConfig, cache: str | pathlib.Path, logger: LoggerConfig) -> pathlib.Path:
    """The cached eVAE of ``cfg`` (``{cache}/evae-v{N}-{hash}/evae.pt``: :func:`encoder_cache_dir`), pretrained
    first when it is not there.

    An interrupted pretraining resumes from its ``checkpoints/last.pt``; once it finishes, ``evae.pt`` is
    written once (atomically) and used from then on.
    """
    from evrl.rl.evae_training import train_evae

    return _pretrained(cfg, cache, logger, "evae", train_evae)


def pretrained_eivae(cfg: EIVAEConfig, cache: str | pathlib.Path, logger: LoggerConfig) -> pathlib.Path:
    """The cached EIVAE of ``cfg`` (``{cache}/eivae-v{N}-{hash}/eivae.pt``), pretrained first, as
    :func:`pretrained_evae`."""
    from evrl.rl.eivae_training import train_eivae

    return _pretrained(cfg, cache, logger, "eivae", train_eivae)


def encoder_cache_dir(cfg: EVAEConfig | EIVAEConfig, cache: str | pathlib.Path, kind: str) -> pathlib.Path:
    """Where the pretraining of ``cfg`` is cached: ``{cache}/{kind}-v{N}-{hash}``, ``N`` the env version its flights
    are collected from (:attr:`~evrl.envs.drone.DroneObstacleEnv.VERSION`: another version's courses are other
    data, so a cache from before a version bump is not reused) and ``hash`` the config's
    (:func:`~evrl.rl.config.config_hash`)."""
    from evrl.envs.drone import DroneObstacleEnv

    return pathlib.Path(cache) / f"{kind}-v{DroneObstacleEnv.VERSION}-{config_hash(cfg)}"


def _pretrained(cfg, cache, logger, kind: str, train) -> pathlib.Path:
    run = encoder_cache_dir(cfg, cache, kind)
    final = run / f"{kind}.pt"
    if final.is_file():
        log.info("using the cached %s %s", kind, final)
        return final
    last = run / "checkpoints" / "last.pt"
    resume = None
    if last.is_file():
        done = load_checkpoint(last, kind)
        resume = last if int(done["step"]) < cfg.steps else None
        if resume is None:  # finished, but the final file was not yet written
            _publish(last, final)
            return final
    log.info("pretraining the %s (%d steps) into %s", kind, cfg.steps, run)
    train(cfg, run, logger, resume=resume)
    _publish(last, final)
    return final


def encoder_payload(path: str | pathlib.Path, kind: str) -> dict:
    """A frozen encoder checkpoint's payload as policy checkpoints embed it: :func:`evae_payload` (``"evae"``) or
    the EIVAE's (``"eivae"``: its ``kind``, config and weights, the file's SHA-256 and path)."""
    ckpt = load_checkpoint(path, kind)
    payload = {"config": ckpt["config"], "state_dict": ckpt["state_dict"], "sha256": file_sha256(path),
               "source": str(path)}
    return payload if kind == "evae" else {"kind": kind, **payload}  # eVAE payloads predate the kind entry


def choose_evae(cfg: EVAEConfig, source: str, cache: str | pathlib.Path, logger: LoggerConfig,
                camera_size: int = 64) -> pathlib.Path:
    """The eVAE file of a run given no ``representation.evae``: ``source="auto"`` the shipped eVAE that fits
    (:func:`~evrl.rl.shipped_evae.find_shipped_evae`), else the :func:`pretrained_evae` of ``cfg``;
    ``"shipped"`` the shipped one or an error saying what differs; ``"pretrain"`` always the pretraining."""
    from evrl.rl.shipped_evae import find_shipped_evae

    if source not in ("auto", "shipped", "pretrain"):
        raise ValueError(f"evae_source must be auto, shipped or pretrain, got {source!r}.")
    if source != "pretrain":
        path = find_shipped_evae(cfg, camera_size, require=source == "shipped")
        if path is not None:
            return path
    return pretrained_evae(cfg, cache, logger)


def _publish(last: pathlib.Path, final: pathlib.Path) -> None:
    """Write the finished pretraining's checkpoint as the immutable ``evae.pt`` (atomically)."""
    atomic_write_bytes(last.read_bytes(), final)


def random_evae(cfg: EVAEConfig, sensor_size: tuple[int, int] = (64, 64)) -> dict:
    """The payload of a frozen, untrained eVAE of ``cfg``'s shape, initialised from ``cfg.seed`` (the control of
    representation ``random_evae``): the same architecture and camera as a pretrained one, no training."""
    import io

    import torch

    from evrl.rl.evae_training import build_model

    with torch.random.fork_rng():
        torch.manual_seed(cfg.seed)
        vae = build_model(cfg, sensor_size)
    buf = io.BytesIO()
    torch.save(vae.payload(), buf)
    return {**vae.payload(), "sha256": hashlib.sha256(buf.getvalue()).hexdigest(),
            "source": f"untrained eVAE (seed {cfg.seed})"}


def representation_encoder(cfg, rep: Representation) -> dict | None:
    """The frozen encoder payload a training recipe's representation needs (None for one without): the EIVAE
    pretrained on the run's flights (``eivae``), an untrained eVAE (``random_evae``), or the eVAE named by
    ``representation.evae`` or else chosen by ``evae_source`` (:func:`choose_evae`). ``cfg`` is the recipe's config
    (``representation``, ``evae``, ``evae_source``, ``eivae``, ``evae_cache``, ``evae_logger``)."""
    from evrl.rl.config import value

    if not rep.encoder_kind:
        return None
    if rep.encoder_kind == "eivae":  # the image-VAE baseline: pretrained on the same flights' event images
        return encoder_payload(pretrained_eivae(cfg.eivae, cfg.evae_cache, cfg.evae_logger), "eivae")
    if rep.evae_weights == "random":
        return random_evae(cfg.evae)
    path = cfg.representation.evae or choose_evae(cfg.evae, value(cfg.evae_source), cfg.evae_cache, cfg.evae_logger)
    return evae_payload(path)
