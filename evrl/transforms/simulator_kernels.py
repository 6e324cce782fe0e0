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
from evrl.transforms._common import _BT601, _FRAC_BITS, _RGB8_TABLE

_BT601_NP = _BT601.numpy()
# u8 / 255 in float32 as the torch path computes it (the same division, tabled)
_GRAY8_TABLE = (torch.arange(256, dtype=torch.float32) / 255.0).numpy()

_SCALE = float(2 ** _FRAC_BITS)


# a pixel's crossings in one step are counted in int32; past this many the step is refused (a leak over a huge dt)
MAX_CROSSINGS_PER_PIXEL = 2 ** 30
_MAX_CROSSINGS = np.float32(MAX_CROSSINGS_PER_PIXEL)


@njit(parallel=True, cache=True, error_model="numpy")
def _count(log_i, ref, c_on, inv_c_on, neg_inv_c_off, leak, tol, counts):
    """Crossings per pixel (signed: ON > 0, OFF < 0) into ``counts`` ``[N, P]`` (int32); returns events per env, -1
    for an env where a pixel crosses more than ``MAX_CROSSINGS_PER_PIXEL`` levels. No branch in the pixel loop (the
    leak is added, 0 without one), int32 counts and the overflow test an OR (a float max would not vectorise
    without fast-math): the loop vectorises, ~2.2x the int64 loop with the leak's branch inside."""
    n_env, n_pix = log_i.shape
    per_env = np.zeros(n_env, np.int64)
    for e in prange(n_env):
        total, big = 0, False
        lk = leak[e]  # 0 without a leak: d1 + 0 c is d1 (a -0 turns +0, which floors the same)
        for p in range(n_pix):
            d1 = (log_i[e, p] - ref[e, p]) + lk * c_on[p]
            n_on = max(np.floor(d1 * inv_c_on[p] + tol), np.float32(0.0))
            n_off = max(np.floor(d1 * neg_inv_c_off[p] + tol), np.float32(0.0))
            big |= (n_on > _MAX_CROSSINGS) | (n_off > _MAX_CROSSINGS)
            c = np.int32(min(n_on, _MAX_CROSSINGS)) - np.int32(min(n_off, _MAX_CROSSINGS))
            counts[e, p] = c
            total += abs(c)
        per_env[e] = -1 if big else total
    return per_env


@njit(cache=True, error_model="numpy")
def sorted_keys(keys):
    """Non-negative int64 ``keys`` sorted ascending: ``keys`` itself, sorted in place, up to 256 keys (numba's sort,
    a quicksort, ~15-60 ns a key), else a new array from a bucket sort: a counting pass on the keys' top bits into
    about as many buckets as keys, a scatter, an insertion sort inside each bucket (numba's sort for one holding
    more than 32): ~4x faster on the busy texture's 2,400 keys a step."""
    n = keys.shape[0]
    if n <= 256:
        keys.sort()
        return keys
    n_buckets = 1
    while n_buckets < n:
        n_buckets *= 2
    top, shift = keys.max(), 0
    while (top >> shift) >= n_buckets:
        shift += 1
    bounds = np.zeros(n_buckets + 1, np.int64)
    for i in range(n):
        bounds[(keys[i] >> shift) + 1] += 1
    for b in range(n_buckets):
        bounds[b + 1] += bounds[b]
    fill_at = bounds[:-1].copy()
    out = np.empty(n, np.int64)
    for i in range(n):
        b = keys[i] >> shift
        out[fill_at[b]] = keys[i]
        fill_at[b] += 1
    for b in range(n_buckets):
        lo, end = bounds[b], bounds[b + 1]
        if end - lo > 32:
            out[lo:end].sort()
            continue
        for i in range(lo + 1, end):
            v = out[i]
            j = i - 1
            while j >= lo and out[j] > v:
                out[j + 1] = out[j]
                j -= 1
            out[j + 1] = v
    return out


@njit(parallel=True, cache=True, error_model="numpy")
def _fill(log_i, last_log, ref, c_on, c_off, leak, counts, starts, code_bits, t0, dt, width, values):
    """Write each env's crossings as int64 keys, the quantised time above ``code_bits`` bits of the code
    ``pixel << 1 | on``, sort them, decode them into the env's rows of ``values`` (``starts`` ``[N + 1]``), and
    advance ``ref`` and ``last_log``.

    Sorting the keys orders by time and, within one time, by pixel: the order a stable sort by time gives the
    crossings written in pixel order (one pixel's crossings at one time are the same event), in one plain sort of
    one array instead of an argsort and two gathers. A pixel's reference moves where its crossings are written (the
    leak, which moves every pixel's, after), so only the active pixels are visited twice. The decoded row is
    ``floor((pixel + 1/2) / width)`` in float64 (exact below 2^24 pixels: the quotient is never within
    1/(2 width) of a whole number), a multiply where ``//`` divides."""
    n_env, n_pix = log_i.shape
    mask = (np.int64(1) << code_bits) - 1
    inv_width = 1.0 / width
    for e in prange(n_env):
        keys = np.empty(starts[e + 1] - starts[e], np.int64)
        i = 0
        lk = leak[e]
        for p in range(n_pix):
            n = counts[e, p]
            if n == 0:
                continue
            r = ref[e, p]
            a = last_log[e, p] - r
            b = log_i[e, p] - r
            if lk != 0:
                b += lk * c_on[p]
            inv = np.float32(1.0) / (b - a)
            on = n > 0
            c = c_on[p] if on else -c_off[p]
            alpha = np.float64(np.float32(c * inv))
            base = np.float64(np.float32(-a * inv))
            low = (p << 1) | (1 if on else 0)
            for k in range(1, abs(n) + 1):
                frac = min(max(base + k * alpha, 0.0), 1.0)
                keys[i] = (np.int64(np.rint(frac * _SCALE)) << code_bits) | low
                i += 1
            if on:  # one rounding of r + n c, as torch's add / addcmul (a fused multiply-add)
                ref[e, p] = np.float32(np.float64(r) + np.float64(n) * np.float64(c_on[p]))
            else:
                ref[e, p] = np.float32(np.float64(r) - np.float64(-n) * np.float64(c_off[p]))
        if lk != 0:
            for p in range(n_pix):
                ref[e, p] = ref[e, p] - lk * c_on[p]
        last_log[e, :] = log_i[e, :]
        keys = sorted_keys(keys)
        row = starts[e]
        for j in range(keys.shape[0]):
            code = keys[j] & mask
            pix = code >> 1
            y = np.int64((pix + 0.5) * inv_width)
            values[row + j, 0] = np.float32(pix - y * width)
            values[row + j, 1] = np.float32(y)
            values[row + j, 2] = np.float32(t0[e] + ((keys[j] >> code_bits) * (1.0 / _SCALE)) * dt[e])
            values[row + j, 3] = np.float32(1.0) if code & 1 else np.float32(-1.0)


# Serial twins (prange runs as range) for small batches: a parallel region wakes the pool's threads and, on a
# busy machine, waits for a free core (measured on 2 loaded cores: ~1 ms per call for 0.1 ms of work); OpenMP's
# idle threads then spin, slowing what runs next. From PARALLEL_PIXELS env-pixels on, the parallel kernels run.
PARALLEL_PIXELS = 2 ** 18
_count_serial, _fill_serial = (serial_twin(k, error_model="numpy") for k in (_count, _fill))


@njit(parallel=True, cache=True, error_model="numpy")
def _step(log_i, last_log, ref, c_on, c_off, inv_c_on, neg_inv_c_off, leak, tol, t0, dt, width, budget):
    """The two passes in one call (one dispatch from Python, not two: at one 64x64 env the calls cost as much
    as the work). Returns ``(events, values, starts)``; over ``budget`` it stops after the count, state untouched,
    with no values. :data:`_step_serial` is this body calling the serial twins."""
    n_env, n_pix = log_i.shape
    counts = np.empty((n_env, n_pix), np.int32)
    per_env = _count(log_i, ref, c_on, inv_c_on, neg_inv_c_off, leak, tol, counts)
    if per_env.min() < 0:  # a pixel over MAX_CROSSINGS_PER_PIXEL: refused, state untouched
        return np.int64(-1), np.empty((0, 4), np.float32), np.zeros(n_env + 1, np.int64)
    starts = np.zeros(n_env + 1, np.int64)
    for e in range(n_env):
        starts[e + 1] = starts[e] + per_env[e]
    total = starts[-1]
    if total > budget:
        return total, np.empty((0, 4), np.float32), starts
    code_bits = 1
    while (np.int64(1) << code_bits) < 2 * n_pix:  # the bits of the largest code, (n_pix - 1) << 1 | 1
        code_bits += 1
    values = np.empty((total, 4), np.float32)
    _fill(log_i, last_log, ref, c_on, c_off, leak, counts, starts, code_bits, t0, dt, width, values)
    return total, values, starts


_step_serial = serial_twin(_step, {"_count": _count_serial, "_fill": _fill_serial}, error_model="numpy")


@njit(cache=True, error_model="numpy")
def _step_times(t0, t1, dt, window):
    """``dt = t1 - t0`` and ``window = (t0, t1)`` for ``[N]`` float64 times; False when a time does not increase
    strictly or is not finite."""
    ok = True
    for e in range(t0.shape[0]):
        dt[e] = t1[e] - t0[e]
        ok &= (dt[e] > 0) & np.isfinite(t1[e])
        window[e, 0], window[e, 1] = t0[e], t1[e]
    return ok


# The frame kernels: ``out`` = luminance + eps, the torch path's float32 operations in its order, then the step's
# times; 0 when both are good, 1 for float frames with a NaN or a value outside [0, 1], 2 for bad times. The range
# test is an OR over the pixels (a float min / max would not vectorise without fast-math).
@njit(cache=True, error_model="numpy")
def _prepare_gray(img, eps, out, t0, t1, dt, window):
    bad = False
    for i in range(img.shape[0]):
        v = img[i]
        bad |= (v < 0) | (v > 1) | (v != v)
        out[i] = v + eps
    if bad:
        return 1
    return 0 if _step_times(t0, t1, dt, window) else 2


@njit(cache=True, error_model="numpy")
def _prepare_rgb(rgb, w, eps, out, t0, t1, dt, window):
    bad = False
    for i in range(rgb.shape[0]):
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        bad |= (min(r, g, b) < 0) | (max(r, g, b) > 1) | (r != r) | (g != g) | (b != b)
        out[i] = ((r * w[0] + g * w[1]) + b * w[2]) + eps
    if bad:
        return 1
    return 0 if _step_times(t0, t1, dt, window) else 2


@njit(cache=True, error_model="numpy")
def _prepare_gray8(img, table, eps, out, t0, t1, dt, window):
    for i in range(img.shape[0]):
        out[i] = table[img[i]] + eps
    return 0 if _step_times(t0, t1, dt, window) else 2


@njit(cache=True, error_model="numpy")
def _prepare_rgb8(rgb, table, eps, out, t0, t1, dt, window):
    for i in range(rgb.shape[0]):
        out[i] = ((table[0, rgb[i, 0]] + table[1, rgb[i, 1]]) + table[2, rgb[i, 2]]) + eps
    return 0 if _step_times(t0, t1, dt, window) else 2


def prepare(pixels: np.ndarray, rgb: bool, eps: np.float32, out: np.ndarray, t0: np.ndarray, t1: np.ndarray,
            dt: np.ndarray, window: np.ndarray) -> bool:
    """One pass over a step's frames and times: ``out`` ``[M]`` (float32) = the frames' luminance + ``eps``, the
    torch path's float32 operations in its order (so ``log(out)`` is its ``log(luminance + eps)`` bit for bit);
    ``dt = t1 - t0`` and ``window`` ``[N, 2]`` = (t0, t1). ``pixels``: C-contiguous ``[M]`` / ``[M, 3]``, uint8
    or float32 (``u8 / 255`` and the channel weights tabled as torch computes them). Returns False, leaving the
    caller to raise its error, when float frames hold a NaN or a value outside [0, 1] or a time does not increase
    strictly or is not finite."""
    if pixels.dtype == np.uint8:
        if rgb:
            return _prepare_rgb8(pixels, _RGB8_TABLE, eps, out, t0, t1, dt, window) == 0
        return _prepare_gray8(pixels, _GRAY8_TABLE, eps, out, t0, t1, dt, window) == 0
    if rgb:
        return _prepare_rgb(pixels, _BT601_NP, eps, out, t0, t1, dt, window) == 0
    return _prepare_gray(pixels, eps, out, t0, t1, dt, window) == 0


def step(log_i: np.ndarray, last_log: np.ndarray, ref: np.ndarray, c_on: np.ndarray, c_off: np.ndarray,
         inv_c_on: np.ndarray, neg_inv_c_off: np.ndarray, leak: np.ndarray, tol: float, t0: np.ndarray,
         dt: np.ndarray, width: int, budget: int):
    """One simulator step for ``N`` envs: ``log_i``, ``last_log``, ``ref`` ``[N, P]`` C-contiguous float32 arrays
    (the last two updated in place); thresholds ``[P]`` and their ``1 / c_on``, ``-1 / c_off`` as float32 arrays
    (the sensor's, made once); ``leak`` ``[N]`` float32 (leak rate x dt, 0: none); ``t0``, ``dt`` ``[N]`` float64.

    Returns ``(values [E, 4], offsets [N + 1])`` as numpy arrays, or ``(number of events, None)`` without touching
    the state when the step would emit more than ``budget`` events (the caller raises)."""
    n_env, n_pix = log_i.shape
    if n_pix > 2 ** (61 - _FRAC_BITS):  # the packed sort key: the time's _FRAC_BITS + 1 bits, then the code's
        raise ValueError(f"the numba step packs time and pixel into one int64: {n_pix} pixels per frame are over "
                         f"its {2 ** (61 - _FRAC_BITS)}; use backend='torch'.")
    parallel = n_env * n_pix >= PARALLEL_PIXELS and n_env > 1 and torch.get_num_threads() > 1
    if parallel:
        size_numba_pool()  # numba's pool sized as torch's
    kernel = _step if parallel else _step_serial
    total, values, starts = kernel(log_i, last_log, ref, c_on, c_off, inv_c_on, neg_inv_c_off, leak, np.float32(tol),
                                   t0, dt, int(width), int(budget))
    if total < 0:
        raise RuntimeError(f"EventSimulator: this step would emit more than {MAX_CROSSINGS_PER_PIXEL} threshold "
                           f"crossings at one pixel, which the numba step does not count (int32 per pixel) and no "
                           f"event budget here holds; raise the threshold or use backend='torch'.")
    if total > budget:
        return int(total), None
    return values, starts
