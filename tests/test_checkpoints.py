"""Checkpoint files: atomic writes survive kill -9 at any moment; bad files give errors naming file and kind."""
from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import time

import pytest
import torch

from evrl.checkpoints import atomic_save, file_sha256, load_checkpoint
from evrl.modules import EventVAE

# a child that rewrites one file forever: 2 MB of one repeated byte, its SHA-256 first (what a reader checks)
WRITER = """
import hashlib, sys
from evrl.checkpoints import atomic_write_bytes
path, i = sys.argv[1], 0
while True:
    body = bytes([i % 256]) * (2 << 20)
    atomic_write_bytes(hashlib.sha256(body).hexdigest().encode() + body, path)
    i += 1
"""


def test_a_file_rewritten_atomically_survives_sigkill_at_random_moments(tmp_path):
    path = tmp_path / "ckpt.bin"
    rng = random.Random(0)
    for _ in range(8):
        child = subprocess.Popen([sys.executable, "-c", WRITER, str(path)])
        deadline = time.time() + 30
        while not path.exists() and time.time() < deadline:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        child.send_signal(signal.SIGKILL)
        child.wait()
        data = path.read_bytes()
        digest, body = data[:64].decode(), data[64:]
        assert len(body) == 2 << 20 and hashlib.sha256(body).hexdigest() == digest  # a whole file, never a torn one
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "ckpt.bin"]
    assert all(name.startswith(".ckpt.bin.") for name in leftovers)  # at most the killed write's temporary file


def test_an_atomic_write_gets_the_permissions_of_a_plain_new_file(tmp_path):
    import os
    import stat

    from evrl.checkpoints import atomic_write_bytes

    old = os.umask(0o022)
    try:
        atomic_write_bytes(b"{}", tmp_path / "a.json")
        (tmp_path / "b.json").write_bytes(b"{}")
    finally:
        os.umask(old)
    mode = lambda name: stat.S_IMODE((tmp_path / name).stat().st_mode)  # noqa: E731
    assert mode("a.json") == mode("b.json") == 0o644


def test_bad_files_are_refused_naming_the_file_and_the_expected_kind(tmp_path):
    good = tmp_path / "good.pt"
    atomic_save({"kind": "ppo", "format": 2, "frames": 3}, good)
    assert load_checkpoint(good, "ppo", formats=(2,))["frames"] == 3
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "truncated.pt").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    cases = {"missing.pt": "no such checkpoint", "empty.pt": "is empty", "truncated.pt": "cannot be read",
             "foreign.pt": "no 'kind' entry", "list.pt": "holds a list"}
    for name, match in cases.items():
        with pytest.raises((ValueError, FileNotFoundError), match=match) as err:
            load_checkpoint(tmp_path / name, "ppo")
        assert str(tmp_path / name) in str(err.value) and "'ppo' checkpoint" in str(err.value)
    with pytest.raises(ValueError, match="is a 'ppo' checkpoint; expected an 'evae' checkpoint"):
        EventVAE.load(good)  # a policy checkpoint is not an eVAE
    with pytest.raises(ValueError, match=r"format 2; this evrl reads format\(s\) \[3\]"):
        load_checkpoint(good, "ppo", formats=(3,))


def test_evae_checkpoints_are_written_atomically_and_hashed(tmp_path):
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
    vae.save(tmp_path / "vae.pt", step=1)
    assert [p.name for p in tmp_path.iterdir()] == ["vae.pt"]  # no temporary file left behind
    assert file_sha256(tmp_path / "vae.pt") == hashlib.sha256((tmp_path / "vae.pt").read_bytes()).hexdigest()
    ckpt = torch.load(tmp_path / "vae.pt", weights_only=False)
    assert ckpt["kind"] == "evae" and ckpt["step"] == 1
    assert os.stat(tmp_path / "vae.pt").st_size > 0
