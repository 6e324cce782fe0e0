"""Checkpoint files: written atomically, read back with errors that name the file and what it should hold.

Every checkpoint evrl writes is a ``torch.save`` dict with a ``"kind"`` (``"ppo"``, ``"evae"``) and a
``"format"`` version. :func:`atomic_save` writes a temporary file beside the target, flushes it to disk and
``os.replace``-s it over the target, so a process killed at any moment leaves the old file or the new one,
never a truncated one.

Examples:
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "ckpt.pt"
    >>> atomic_save({"kind": "ppo", "format": 2, "frames": 7}, path)
    >>> load_checkpoint(path, kind="ppo", formats=(2,))["frames"]
    7
    >>> try:
    ...     load_checkpoint(path, kind="evae")
    ... except ValueError as err:
    ...     print(str(err).split(" is ")[1])
    a 'ppo' checkpoint; expected an 'evae' checkpoint (written by recipes/train_evae.py or EventVAE.save).
"""
from __future__ import annotations

import hashlib
import io
import os
import pathlib
import tempfile
from collections.abc import Sequence

import torch

# what each kind of checkpoint is written by (for the error messages)
WRITERS = {"ppo": "recipes/ppo_brp.py (checkpoints/last.pt or best.pt)",
           "distill": "recipes/distill.py (checkpoints/last.pt or best.pt)",
           "evae": "recipes/train_evae.py or EventVAE.save",
           "eivae": "recipes/ppo_brp.py representation=eivae (its pretraining) or EventImageVAE.save"}
# files of a kind written before checkpoints carried their "kind": recognised by their keys
LEGACY = {"evae": lambda ckpt: "config" in ckpt and "state_dict" in ckpt}


def _umask() -> int:
    """The process's umask, read without changing it where Linux reports it (``/proc/self/status``): setting and
    restoring it, the portable way, briefly leaves files that other threads create in between unmasked."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(data: bytes, path: str | os.PathLike) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same directory, fsync, ``os.replace``), with
    the permissions ``open`` would give a new file (``mkstemp``'s own are owner-only: a lab's shared results
    directory would hold files its other members cannot read)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save(obj, path)``, atomically."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(buf.getvalue(), path)


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_checkpoint(path: str | os.PathLike, kind: str, formats: Sequence[int] | None = None,
                    map_location: str | torch.device = "cpu") -> dict:
    """Read an evrl checkpoint of ``kind``; a missing, truncated, foreign or too-old file is a clear error.

    ``formats`` lists the format versions the caller reads (None: any).
    """
    path = pathlib.Path(path)
    expected = f"an {kind!r} checkpoint" if kind[0] in "aeiou" else f"a {kind!r} checkpoint"
    written = f" (written by {WRITERS[kind]})" if kind in WRITERS else ""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file; expected {expected}{written}.")
    if path.stat().st_size == 0:
        raise ValueError(f"{path} is empty (0 bytes); expected {expected}{written}.")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # truncated zip archives, pickles of other things, random bytes
        raise ValueError(f"{path} cannot be read as a torch checkpoint ({type(exc).__name__}: {exc}); it may be "
                         f"truncated or not a checkpoint. Expected {expected}{written}.") from exc
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path} holds a {type(ckpt).__name__}, not a checkpoint dict; expected {expected}{written}.")
    found = ckpt.get("kind")
    if found is None and kind in LEGACY and LEGACY[kind](ckpt):
        return ckpt
    if found is None:
        raise ValueError(f"{path} has no 'kind' entry (keys: {sorted(map(str, ckpt))[:8]}): it predates evrl's "
                         f"checkpoint format or was not written by evrl; expected {expected}{written}.")
    if found != kind:
        article = "an" if str(found)[:1] in "aeiou" else "a"
        raise ValueError(f"{path} is {article} {found!r} checkpoint; expected {expected}{written}.")
    if formats is not None and ckpt.get("format") not in formats:
        raise ValueError(f"{path} has checkpoint format {ckpt.get('format')!r}; this evrl reads format(s) "
                         f"{list(formats)} of {kind!r} checkpoints.")
    return ckpt
