"""The ``TensorDict.from_any`` fast path: a plain tensor returns at once, everything else as tensordict does."""
from __future__ import annotations

import dataclasses
import importlib.util

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

import evrl
from evrl import _tensordict_fastpath

evrl.install_fast_paths()  # opt-in: what the recipes do first (import evrl alone changes nothing, tested below)


def test_a_tensor_skips_the_lookups(monkeypatch):
    """The fast path returns the tensor itself without the module lookup that made the call slow."""
    def no_lookup(*args, **kwargs):
        raise AssertionError("from_any looked a module up for a plain tensor")

    monkeypatch.setattr(importlib.util, "find_spec", no_lookup)
    x = torch.arange(4.0)
    assert TensorDict.from_any(x) is x
    assert TensorDict.from_any(x, batch_size=[4]) is x
    module = TensorDictModule(torch.nn.Linear(4, 2), in_keys=["x"], out_keys=["y"])
    out = module(TensorDict(x=x.reshape(1, 4), batch_size=[1]))
    assert torch.equal(out["y"], module.module(x.reshape(1, 4)))


@dataclasses.dataclass
class Pair:
    a: torch.Tensor
    b: torch.Tensor


@pytest.mark.parametrize("make", [
    lambda: {"a": torch.ones(2, 3), "b": {"c": torch.zeros(2)}},
    lambda: (torch.ones(2), torch.zeros(2)),
    lambda: Pair(torch.ones(2), torch.zeros(2)),
    lambda: torch.nn.Parameter(torch.ones(3)),
    lambda: TensorDict(a=torch.ones(2), batch_size=[2]),
], ids=["dict", "tuple", "dataclass", "parameter", "tensordict"])
def test_other_inputs_convert_as_tensordict_does(make):
    original = TensorDictBase.from_any.__func__.__wrapped__
    ours, theirs = TensorDict.from_any(make(), auto_batch_size=True), original(TensorDict, make(), auto_batch_size=True)
    assert type(ours) is type(theirs)
    if isinstance(theirs, TensorDictBase):
        assert ours.batch_size == theirs.batch_size
        assert (ours == theirs).all()
    else:
        assert torch.equal(ours, theirs)


def test_install_is_idempotent():
    before = TensorDictBase.__dict__["from_any"]
    _tensordict_fastpath.install()
    assert TensorDictBase.__dict__["from_any"] is before


def test_disabled_runs_tensordicts_own_function(monkeypatch):
    looked = []
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: looked.append(name) or real(name, *a))
    x = torch.zeros(2)
    with _tensordict_fastpath.disabled():
        assert TensorDict.from_any(x) is x
    assert "pandas" in looked
    looked.clear()
    assert TensorDict.from_any(x) is x and not looked  # installed again after the block


def test_import_evrl_changes_nothing_outside_evrl():
    """A fresh interpreter: ``import evrl`` leaves the process environment and tensordict as they were; the fast
    paths are the recipes' explicit choice."""
    import subprocess
    import sys

    code = ("import os; from tensordict import TensorDictBase; env = dict(os.environ); "
            "f = TensorDictBase.__dict__['from_any']; import evrl; "
            "assert dict(os.environ) == env, set(os.environ.items()) ^ set(env.items()); "
            "assert TensorDictBase.__dict__['from_any'] is f; "
            "evrl.install_fast_paths(); assert TensorDictBase.__dict__['from_any'] is not f; print('ok')")
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("MUJOCO_GL", "LP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
