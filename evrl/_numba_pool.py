"""One count for torch's intra-op pool and numba's parallel pool (the kernels of the eVAE and the simulator)."""
from __future__ import annotations

import types

import numba
import torch


def size_numba_pool() -> int:
    """Size numba's pool as torch's intra-op pool (``threads=1`` runs side by side stay on one core each) and
    return the count. Numba's OpenMP layer resets the process's OpenMP thread count when it starts (the first
    ``numba.get_num_threads`` starts it), which is torch's pool too: torch's count is put back."""
    n = torch.get_num_threads()
    want = max(1, min(n, numba.config.NUMBA_NUM_THREADS))
    if numba.get_num_threads() != want:
        numba.set_num_threads(want)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return want


def serial_twin(kernel, calls: dict | None = None, **options):
    """``kernel`` (a ``parallel=True`` numba function) compiled without parallelism (``prange`` runs as ``range``),
    cached on disk under its own name.

    Numba's disk cache names a function's entries after its module, qualified name and first line and does not key
    them by the ``parallel`` flag: a twin made as ``njit(cache=True)(kernel.py_func)`` shares the original's cache
    entry, and whichever of the two compiles first is what both load from then on (measured: the "parallel" eVAE
    kernel ran serially, 10.97 ms on 2 threads against 10.97 ms serial; 5.2 ms once compiled apart). The twin
    here is a copy of the Python function under the name ``<name>_serial``, so each has its own entry.

    ``calls`` maps global names the kernel uses to what its twin uses instead (the serial twins of the kernels it
    calls), so that one body orchestrates either kernel set.
    """
    f = kernel.py_func
    scope = {**f.__globals__, **calls} if calls else f.__globals__
    twin = types.FunctionType(f.__code__, scope, f"{f.__name__}_serial", f.__defaults__, f.__closure__)
    twin.__qualname__ = f"{f.__qualname__}_serial"
    twin.__module__ = f.__module__
    twin.__doc__ = f.__doc__
    return numba.njit(cache=True, **options)(twin)
