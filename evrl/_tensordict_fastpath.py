"""A fast path for ``TensorDict.from_any`` on a plain tensor, the call every ``TensorDictModule`` makes per output.

tensordict 0.14's ``TensorDictBase.from_any`` runs ``importlib.util.find_spec("pandas")`` before it returns a
tensor unchanged (the DataFrame check added with its tabular import, pytorch/tensordict#1679). Without pandas
installed, that lookup walks the import system's path finders on every call: ~0.1 ms here, per policy, value
and encoder output: 776 calls in PPO's update of a rollout, 2 per batched env step, ~30 s of a default BRP run
(``benchmarks/bench_tensordict_fastpath.py``; 3.4% of the training process in a py-spy sample). For a ``torch.Tensor``
(exactly that type) the function returns its argument whatever the other arguments; :func:`install` makes it do
so before the checks, and leaves every other input to tensordict's own code. Opt-in: the recipes install it
(:func:`evrl.install_fast_paths`); :func:`disabled` runs a block with tensordict's own function (the reference of
``benchmarks/profile_ppo.py``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> install()
    >>> x = torch.zeros(3)
    >>> TensorDict.from_any(x) is x
    True
    >>> TensorDict.from_any({"a": x}, batch_size=[3])["a"] is x
    True
"""
from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase

_MARK = "_evrl_tensor_fast_path"


def install() -> None:
    """Give ``TensorDictBase.from_any`` (and every subclass's) an early return for a ``torch.Tensor``; idempotent."""
    original = TensorDictBase.__dict__["from_any"].__func__
    if getattr(original, _MARK, False):
        return

    @functools.wraps(original)
    def from_any(cls, obj, *args, **kwargs):
        if type(obj) is torch.Tensor:  # not a subclass: those may be tensor collections or other types it converts
            return obj
        return original(cls, obj, *args, **kwargs)

    setattr(from_any, _MARK, True)
    TensorDictBase.from_any = classmethod(from_any)


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the block with tensordict's own ``from_any`` (the fast path put back after it, if it was installed)."""
    current = TensorDictBase.__dict__["from_any"]
    installed = getattr(current.__func__, _MARK, False)
    if installed:
        TensorDictBase.from_any = classmethod(current.__func__.__wrapped__)
    try:
        yield
    finally:
        TensorDictBase.from_any = current
