"""evrl: TorchRL components for learning visuomotor policies from event cameras.

``import evrl`` changes nothing outside evrl: no environment variable, no other library. What the recipes opt into
is explicit (:func:`install_fast_paths`); MuJoCo's headless default (``MUJOCO_GL=egl``) is set where the drone
envs import MuJoCo (``evrl.envs``), unless the variable is already set, and only takes effect if MuJoCo was not
imported before (``torchrl.envs`` imports it): export ``MUJOCO_GL`` to be sure.

Examples:
    >>> import evrl
    >>> evrl.__version__
    '0.1.0'
"""
from __future__ import annotations

import os

__version__ = "0.1.0"
__all__ = ["__version__", "install_fast_paths"]


def install_fast_paths() -> None:
    """The speed-ups evrl's recipes opt into, measured in ``benchmarks/``: tensordict's ``TensorDict.from_any``
    returns a plain tensor at once (:mod:`evrl._tensordict_fastpath`, ``bench_tensordict_fastpath.py``), and Mesa's
    llvmpipe renders in the calling thread (``LP_NUM_THREADS=0`` unless set: 1.5-1.7 against 2.3 ms per drone step
    with rendering on 2 cores, where a pool of render threads competes with torch; it must be set before the first
    renderer is made). Idempotent.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> install_fast_paths()
        >>> x = torch.zeros(2)
        >>> TensorDict.from_any(x) is x
        True
    """
    from evrl import _tensordict_fastpath

    os.environ.setdefault("LP_NUM_THREADS", "0")
    _tensordict_fastpath.install()
