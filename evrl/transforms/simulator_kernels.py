"""Numba kernels of :class:`~evrl.transforms.EventSimulator`'s fast path: one step of the per-pixel model.

Two passes over each env's pixels (parallel over envs): a count pass (threshold crossings per pixel, events
per env: the event budget is checked before anything is allocated) and a fill pass that writes each crossing's
quantised time and code into its env's segment and moves the pixel's reference level; then each env's events
are stably sorted by time. The arithmetic is the torch path's, operation for operation (float32 levels, the
crossing fraction ``-a / (b - a) + k c / (b - a)`` in float64 from float32 terms, times on a grid of 2^-24 of
the step), so the two paths give the same events (tested); the torch path stays the reference and serves the
options this one does not take (refractory period, shot and hot-pixel noise, devices other than the CPU).
"""
from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange

from evrl._numba_pool import serial_twin, size_numba_pool
from evrl.transforms._common import _FRAC_BITS

_SCALE = float(2 ** _FRAC_BITS)


@njit(parallel=True, cache=True, error_model="numpy")
def _count(log_i, ref, c_on, inv_c_on, neg_inv_c_off, leak, tol, counts):
    """Crossings per pixel (signed: ON > 0, OFF < 0) into ``counts`` ``[N, P]``; returns events per env."""
    n_env, n_pix = log_i.shape
    per_env = np.zeros(n_env, np.int64)
    for e in prange(n_env):
        total = 0
        for p in range(n_pix):
            d1 = log_i[e, p] - ref[e, p]
            if leak[e] != 0:
                d1 += leak[e] * c_on[p]
            n_on = np.floor(d1 * inv_c_on[p] + tol)
            n_off = np.floor(d1 * neg_inv_c_off[p] + tol)
            c = np.int64(max(n_on, np.float32(0.0))) - np.int64(max(n_off, np.float32(0.0)))
            counts[e, p] = c
            total += abs(c)
        per_env[e] = total
    return per_env


@njit(parallel=True, cache=True, error_model="numpy")
def _fill(log_i, last_log, ref, c_on, c_off, leak, counts, starts, code_bits, packed):
    """Write each crossing as one int64, its quantised time above ``code_bits`` bits of its code ``pixel << 1 | on``,
    into its env's segment (``starts`` ``[N + 1]``), sort each segment, and advance ``ref`` and ``last_log``.

    Sorting the packed numbers orders by time and, within one time, by pixel: the order a stable sort by time
    gives the crossings written in pixel order (one pixel's crossings at one time are the same event), in one
    plain sort of one array instead of an argsort and two gathers."""
    n_env, n_pix = log_i.shape
    for e in prange(n_env):
        i = starts[e]
        for p in range(n_pix):
            n = counts[e, p]
            if n == 0:
                continue
            lk = leak[e] * c_on[p] if leak[e] != 0 else np.float32(0.0)
            a = last_log[e, p] - ref[e, p]
            b = log_i[e, p] - ref[e, p]
            if leak[e] != 0:
                b += lk
            inv = np.float32(1.0) / (b - a)
            on = n > 0
            c = c_on[p] if on else -c_off[p]
            alpha = np.float64(np.float32(c * inv))
            base = np.float64(np.float32(-a * inv))
            for k in range(1, abs(n) + 1):
                frac = min(max(base + k * alpha, 0.0), 1.0)
                packed[i] = (np.int64(np.rint(frac * _SCALE)) << code_bits) | (p << 1) | (1 if on else 0)
                i += 1
        packed[starts[e]:starts[e + 1]].sort()
        for p in range(n_pix):
            n = counts[e, p]
            r = ref[e, p]
            if n > 0:  # one rounding of r + n c, as torch's add / addcmul (a fused multiply-add)
                r = np.float32(np.float64(r) + np.float64(n) * np.float64(c_on[p]))
            elif n < 0:
                r = np.float32(np.float64(r) - np.float64(-n) * np.float64(c_off[p]))
            if leak[e] != 0:
                r = r - leak[e] * c_on[p]
            ref[e, p] = r
            last_log[e, p] = log_i[e, p]


@njit(parallel=True, cache=True, error_model="numpy")
def _decode(packed, code_bits, starts, t0, dt, width, values):
    mask = (np.int64(1) << code_bits) - 1
    for e in prange(starts.size - 1):
        for i in range(starts[e], starts[e + 1]):
            code = packed[i] & mask
            pix = code >> 1
            values[i, 0] = np.float32(pix % width)
            values[i, 1] = np.float32(pix // width)
            values[i, 2] = np.float32(t0[e] + ((packed[i] >> code_bits) * (1.0 / _SCALE)) * dt[e])
            values[i, 3] = np.float32(1.0) if code & 1 else np.float32(-1.0)


# Serial twins (prange runs as range) for small batches: a parallel region wakes the pool's threads and, on a
# busy machine, waits for a free core (measured on 2 loaded cores: ~1 ms per call for 0.1 ms of work); OpenMP's
# idle threads then spin, slowing what runs next. From PARALLEL_PIXELS env-pixels on, the parallel kernels run.
PARALLEL_PIXELS = 2 ** 18
_count_serial, _fill_serial, _decode_serial = (serial_twin(k, error_model="numpy") for k in (_count, _fill, _decode))


@njit(parallel=True, cache=True, error_model="numpy")
def _step(log_i, last_log, ref, c_on, c_off, inv_c_on, neg_inv_c_off, leak, tol, t0, dt, width, budget):
    """The three passes in one call (one dispatch from Python, not three: at one 64x64 env the calls cost as much
    as the work). Returns ``(events, values, starts)``; over ``budget`` it stops after the count, state untouched,
    with no values. :data:`_step_serial` is this body calling the serial twins."""
    n_env, n_pix = log_i.shape
    counts = np.empty((n_env, n_pix), np.int64)
    per_env = _count(log_i, ref, c_on, inv_c_on, neg_inv_c_off, leak, tol, counts)
    starts = np.zeros(n_env + 1, np.int64)
    starts[1:] = np.cumsum(per_env)
    total = starts[-1]
    if total > budget:
        return total, np.empty((0, 4), np.float32), starts
    code_bits = 1
    while (np.int64(1) << code_bits) < 2 * n_pix:  # the bits of the largest code, (n_pix - 1) << 1 | 1
        code_bits += 1
    packed = np.empty(total, np.int64)
    _fill(log_i, last_log, ref, c_on, c_off, leak, counts, starts, code_bits, packed)
    values = np.empty((total, 4), np.float32)
    _decode(packed, code_bits, starts, t0, dt, width, values)
    return total, values, starts


_step_serial = serial_twin(_step, {"_count": _count_serial, "_fill": _fill_serial, "_decode": _decode_serial},
                           error_model="numpy")


def step(log_i: torch.Tensor, last_log: torch.Tensor, ref: torch.Tensor, c_on: np.ndarray, c_off: np.ndarray,
         inv_c_on: np.ndarray, neg_inv_c_off: np.ndarray, leak: np.ndarray, tol: float, t0: np.ndarray,
         dt: np.ndarray, width: int, budget: int):
    """One simulator step for ``N`` envs (``log_i``, ``last_log``, ``ref`` ``[N, P]`` float32 tensors, updated in
    place; thresholds ``[P]`` and their ``1 / c_on``, ``-1 / c_off`` as float32 numpy arrays (the sensor's, made
    once); ``leak`` ``[N]`` float32 numpy (leak rate x dt, 0: none); ``t0``, ``dt`` ``[N]`` float64 numpy).

    Returns ``(values [E, 4], offsets [N + 1])``, or ``(number of events, None)`` without touching the state when
    the step would emit more than ``budget`` events (the caller raises)."""
    n_env, n_pix = log_i.shape
    if n_pix > 2 ** (61 - _FRAC_BITS):  # the packed sort key: the time's _FRAC_BITS + 1 bits, then the code's
        raise ValueError(f"the numba step packs time and pixel into one int64: {n_pix} pixels per frame are over "
                         f"its {2 ** (61 - _FRAC_BITS)}; use backend='torch'.")
    parallel = n_env * n_pix >= PARALLEL_PIXELS and n_env > 1 and torch.get_num_threads() > 1
    if parallel:
        size_numba_pool()  # numba's pool sized as torch's
    kernel = _step if parallel else _step_serial
    total, values, starts = kernel(log_i.numpy(), last_log.numpy(), ref.numpy(), c_on, c_off, inv_c_on,
                                   neg_inv_c_off, leak, np.float32(tol), t0, dt, int(width), int(budget))
    if total > budget:
        return int(total), None
    return torch.from_numpy(values), torch.from_numpy(starts)
