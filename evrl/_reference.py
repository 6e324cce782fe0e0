"""A straightforward per-pixel event simulator: the independent reference for tests and benchmarks.

It loops over pixels and crossings in Python (float64), so it is slow on purpose; it implements the same
model as :class:`evrl.transforms.EventSimulator` (noise off) from its definition, not from its code.
"""
from __future__ import annotations

import numpy as np


def reference_events(log_frames: np.ndarray, times: np.ndarray, c_on: float, c_off: float, tol: float = 1e-4):
    """Events of one env from log-intensity frames ``[T, H, W]`` at ``times`` ``[T]``.

    Returns a list (one entry per frame) of ``[E, 4]`` float64 arrays ``(x, y, t, p)`` sorted by time;
    frame 0 initialises the reference and has no events.
    """
    log_frames = np.asarray(log_frames, dtype=np.float64)
    ref = log_frames[0].copy()
    out = [np.zeros((0, 4))]
    h, w = ref.shape
    for i in range(1, len(times)):
        t0, dt = float(times[i - 1]), float(times[i] - times[i - 1])
        step = []
        for y in range(h):
            for x in range(w):
                l0, l1 = log_frames[i - 1, y, x], log_frames[i, y, x]
                while l1 - ref[y, x] >= c_on * (1 - tol):
                    ref[y, x] += c_on
                    frac = min(max((ref[y, x] - l0) / (l1 - l0), 0.0), 1.0)
                    step.append((x, y, t0 + frac * dt, 1.0))
                while ref[y, x] - l1 >= c_off * (1 - tol):
                    ref[y, x] -= c_off
                    frac = min(max((ref[y, x] - l0) / (l1 - l0), 0.0), 1.0)
                    step.append((x, y, t0 + frac * dt, -1.0))
        step.sort(key=lambda e: e[2])
        out.append(np.asarray(step, dtype=np.float64).reshape(-1, 4))
    return out
