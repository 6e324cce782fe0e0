"""One count for torch's intra-op pool and numba's parallel pool (the kernels of the eVAE and the simulator)."""
from __future__ import annotations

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
