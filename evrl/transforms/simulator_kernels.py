"""Numba kernels of :class:`~evrl.transforms.EventSimulator`'s fast path: one step of the per-pixel model.

Two passes over each env's pixels (parallel over envs): a count pass (threshold crossings per pixel, events
per env: the event budget is checked before anything is allocated) and a fill pass that writes each crossing's
quantised time and code into its env's segment and moves the pixel's reference level; then each env's events
are stably sorted by time. The arithmetic is the torch path's, operation for operation (float32 levels, the
crossing fraction ``-a / (b - a) + k c / (b - a)`` in float64 from float32 terms, times on a grid of 2^-24 of
the step), so the two paths give the same events (tested); the torch path stays the reference and serves the
options this one does not take (refractory period, shot and hot-pixel noise, devices other than the CPU).

Without a leak, a pixel whose luminance did not change and that emitted nothing in the last step emits nothing
again: the env step visits only the other pixels (:func:`select_active`, :func:`step_active`), the same events at
~10% of a drone course's pixels (85-99% of them keep their luminance from one 200 Hz frame to the next).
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


@njit(cache=True, error_model="numpy")
def _pixel_count(d1, inv_c_on, neg_inv_c_off, tol):
    """One pixel's signed crossings (int32) of ``d1 = L - L_ref`` and whether they are over ``MAX_CROSSINGS``."""
    n_on = max(np.floor(d1 * inv_c_on + tol), np.float32(0.0))
    n_off = max(np.floor(d1 * neg_inv_c_off + tol), np.float32(0.0))
    big = (n_on > _MAX_CROSSINGS) | (n_off > _MAX_CROSSINGS)
    return np.int32(min(n_on, _MAX_CROSSINGS)) - np.int32(min(n_off, _MAX_CROSSINGS)), big


@njit(parallel=True, cache=True, error_model="numpy")
def _count(log_i, ref, th, leak, tol, counts):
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
            c, over = _pixel_count((log_i[e, p] - ref[e, p]) + lk * th[0, p], th[2, p], th[3, p], tol)
            big |= over
            counts[e, p] = c
            total += abs(c)
        per_env[e] = -1 if big else total
    return per_env


@njit(parallel=True, cache=True, error_model="numpy")
def _count_active(active, log_a, env_start, ref, th, tol, n_pix, counts):
    """:func:`_count` without a leak, at the active pixels only: ``active`` holds flat indices ``e * P + p`` into
    ``ref`` ``[N * P]``, env ``e``'s in ``active[env_start[e]:env_start[e + 1]]``, ``log_a`` their log intensities;
    ``counts`` ``[len(active)]``. The same arithmetic, so the same counts."""
    n_env = env_start.shape[0] - 1
    per_env = np.zeros(n_env, np.int64)
    for e in prange(n_env):
        total, big = 0, False
        k0 = env_start[e]
        if env_start[e + 1] - k0 == n_pix:  # every pixel active (a busy frame): in order, on views (indices a
            # loop variable, not a sum, so no negative-index test), a loop that vectorises
            log_e, ref_e, counts_e = log_a[k0:k0 + n_pix], ref[e * n_pix:(e + 1) * n_pix], counts[k0:k0 + n_pix]
            for p in range(n_pix):
                c, over = _pixel_count(log_e[p] - ref_e[p], th[2, p], th[3, p], tol)
                big |= over
                counts_e[p] = c
                total += abs(c)
        else:
            k1 = env_start[e + 1]
            active_e, log_e, counts_e = active[k0:k1], log_a[k0:k1], counts[k0:k1]
            for j in range(k1 - k0):
                g = active_e[j]
                p = g - e * n_pix
                c, over = _pixel_count(log_e[j] - ref[g], th[2, p], th[3, p], tol)
                big |= over
                counts_e[j] = c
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


@njit(cache=True, error_model="numpy")
def _pixel_crossings(keys, i, p, n, a, b, r, c_on_p, c_off_p, code_bits):
    """Write pixel ``p``'s ``n`` crossings (signed) as keys from ``keys[i]`` on (``a``, ``b``: its log intensity
    minus its reference at the window's start and end); return the next free key and the pixel's new reference."""
    inv = np.float32(1.0) / (b - a)
    on = n > 0
    c = c_on_p if on else -c_off_p
    alpha = np.float64(np.float32(c * inv))
    base = np.float64(np.float32(-a * inv))
    low = (p << 1) | (1 if on else 0)
    for k in range(1, abs(n) + 1):
        frac = min(max(base + k * alpha, 0.0), 1.0)
        keys[i] = (np.int64(np.rint(frac * _SCALE)) << code_bits) | low
        i += 1
    if on:  # one rounding of r + n c, as torch's add / addcmul (a fused multiply-add)
        return i, np.float32(np.float64(r) + np.float64(n) * np.float64(c_on_p))
    return i, np.float32(np.float64(r) - np.float64(-n) * np.float64(c_off_p))


@njit(cache=True, error_model="numpy")
def _decode(keys, code_bits, t0, dt, width, values, row):
    """Sort one env's keys and write them as events ``(x, y, t, p)`` into ``values`` from ``row`` on. The row is
    ``floor((pixel + 1/2) / width)`` in float64 (exact below 2^24 pixels: the quotient is never within 1/(2 width)
    of a whole number), a multiply where ``//`` divides."""
    keys = sorted_keys(keys)
    mask = (np.int64(1) << code_bits) - 1
    inv_width = 1.0 / width
    for j in range(keys.shape[0]):
        code = keys[j] & mask
        pix = code >> 1
        y = np.int64((pix + 0.5) * inv_width)
        values[row + j, 0] = np.float32(pix - y * width)
        values[row + j, 1] = np.float32(y)
        values[row + j, 2] = np.float32(t0 + ((keys[j] >> code_bits) * (1.0 / _SCALE)) * dt)
        values[row + j, 3] = np.float32(1.0) if code & 1 else np.float32(-1.0)


@njit(parallel=True, cache=True, error_model="numpy")
def _fill(log_i, last_log, ref, th, leak, counts, starts, code_bits, t0, dt, width, values):
    """Write each env's crossings as int64 keys, the quantised time above ``code_bits`` bits of the code
    ``pixel << 1 | on``, sort them, decode them into the env's rows of ``values`` (``starts`` ``[N + 1]``), and
    advance ``ref`` and ``last_log``.

    Sorting the keys orders by time and, within one time, by pixel: the order a stable sort by time gives the
    crossings written in pixel order (one pixel's crossings at one time are the same event), in one plain sort of
    one array instead of an argsort and two gathers. A pixel's reference moves where its crossings are written (the
    leak, which moves every pixel's, after), so only the active pixels are visited twice."""
    n_env, n_pix = log_i.shape
    for e in prange(n_env):
        keys = np.empty(starts[e + 1] - starts[e], np.int64)
        i = 0
        lk = leak[e]
        for p in range(n_pix):
            n = counts[e, p]
            if n == 0:
                continue
            r = ref[e, p]
            b = log_i[e, p] - r
            if lk != 0:
                b += lk * th[0, p]
            i, ref[e, p] = _pixel_crossings(keys, i, p, n, last_log[e, p] - r, b, r, th[0, p], th[1, p], code_bits)
        if lk != 0:
            for p in range(n_pix):
                ref[e, p] = ref[e, p] - lk * th[0, p]
        last_log[e, :] = log_i[e, :]
        _decode(keys, code_bits, t0[e], dt[e], width, values, starts[e])


@njit(parallel=True, cache=True, error_model="numpy")
def _fill_active(active, log_a, env_start, last_log, ref, quiet, th, counts, starts, code_bits, t0, dt, width, n_pix,
                 values):
    """:func:`_fill` without a leak, at the active pixels only (see :func:`_count_active`; ``last_log``, ``ref``
    flat ``[N * P]``); also marks in ``quiet`` ``[N * P]`` whether each active pixel emitted nothing."""
    n_env = env_start.shape[0] - 1
    for e in prange(n_env):
        keys = np.empty(starts[e + 1] - starts[e], np.int64)
        i = 0
        k0, k1 = env_start[e], env_start[e + 1]
        for k in range(k0, k1):
            n = counts[k]
            if n != 0:
                g = active[k]
                p, r = g - e * n_pix, ref[g]
                i, ref[g] = _pixel_crossings(keys, i, p, n, last_log[g] - r, log_a[k] - r, r, th[0, p], th[1, p],
                                             code_bits)
        if k1 - k0 == n_pix:  # every pixel active: in order, on views, a loop that vectorises
            quiet_e, last_e = quiet[e * n_pix:(e + 1) * n_pix], last_log[e * n_pix:(e + 1) * n_pix]
            counts_e, log_e = counts[k0:k1], log_a[k0:k1]
            for p in range(n_pix):
                quiet_e[p] = counts_e[p] == 0
                last_e[p] = log_e[p]
        else:
            for k in range(k0, k1):
                quiet[active[k]] = counts[k] == 0
                last_log[active[k]] = log_a[k]
        _decode(keys, code_bits, t0[e], dt[e], width, values, starts[e])


# Serial twins (prange runs as range) for small batches: a parallel region wakes the pool's threads and, on a
# busy machine, waits for a free core (measured on 2 loaded cores: ~1 ms per call for 0.1 ms of work); OpenMP's
# idle threads then spin, slowing what runs next. From PARALLEL_PIXELS env-pixels on, the parallel kernels run.
PARALLEL_PIXELS = 2 ** 18
_count_serial, _fill_serial, _count_active_serial, _fill_active_serial = (
    serial_twin(k, error_model="numpy") for k in (_count, _fill, _count_active, _fill_active))


@njit(cache=True, error_model="numpy")
def _offsets(per_env, n_pix, budget):
    """``(events, starts [N + 1], code_bits)`` from the count pass's events per env; events -1 for a pixel over
    ``MAX_CROSSINGS_PER_PIXEL``; ``code_bits``: the bits of the largest code, ``(n_pix - 1) << 1 | 1``."""
    n_env = per_env.shape[0]
    starts = np.zeros(n_env + 1, np.int64)
    if per_env.min() < 0:
        return np.int64(-1), starts, 0
    for e in range(n_env):
        starts[e + 1] = starts[e] + per_env[e]
    code_bits = 1
    while (np.int64(1) << code_bits) < 2 * n_pix:
        code_bits += 1
    return starts[-1], starts, code_bits


@njit(parallel=True, cache=True, error_model="numpy")
def _step(log_i, last_log, ref, th, leak, tol, t0, dt, width, budget):
    """The two passes in one call (one dispatch from Python, not two: at one 64x64 env the calls cost as much
    as the work). Returns ``(events, values, starts)``; over ``budget`` (or a pixel over
    ``MAX_CROSSINGS_PER_PIXEL``: events -1) it stops after the count, state untouched, with no values.
    :data:`_step_serial` is this body calling the serial twins."""
    n_env, n_pix = log_i.shape
    counts = np.empty((n_env, n_pix), np.int32)
    total, starts, code_bits = _offsets(_count(log_i, ref, th, leak, tol, counts), n_pix, budget)
    if total < 0 or total > budget:
        return total, np.empty((0, 4), np.float32), starts
    values = np.empty((total, 4), np.float32)
    _fill(log_i, last_log, ref, th, leak, counts, starts, code_bits, t0, dt, width, values)
    return total, values, starts


@njit(parallel=True, cache=True, error_model="numpy")
def _step_active(active, log_a, env_start, last_log, ref, quiet, th, tol, t0, dt, window, width, n_pix, budget):
    """:func:`_step` without a leak, at the active pixels only (:func:`select_active`), then ``t0`` moved to the
    window's end (``window[:, 1]``); the same returns."""
    counts = np.empty(env_start[-1], np.int32)
    total, starts, code_bits = _offsets(
        _count_active(active, log_a, env_start, ref, th, tol, n_pix, counts), n_pix, budget)
    if total < 0 or total > budget:
        return total, np.empty((0, 4), np.float32), starts
    values = np.empty((total, 4), np.float32)
    _fill_active(active, log_a, env_start, last_log, ref, quiet, th, counts, starts, code_bits, t0, dt, width, n_pix,
                 values)
    for e in range(t0.shape[0]):
        t0[e] = window[e, 1]
    return total, values, starts


_step_serial = serial_twin(_step, {"_count": _count_serial, "_fill": _fill_serial}, error_model="numpy")
_step_active_serial = serial_twin(_step_active, {"_count_active": _count_active_serial,
                                                 "_fill_active": _fill_active_serial}, error_model="numpy")


@njit(cache=True, error_model="numpy")
def select_active(lum, last_lum, quiet, n_pix, active, lum_a, env_start, mask):
    """The pixels a step without a leak must visit: those whose ``lum`` (``[N * P]`` float32, luminance +
    ``log_eps``) differs from ``last_lum`` (the last step's; NaN: unknown) and those that emitted an event in the
    last step (not ``quiet``). Any other pixel has the last step's log intensity and reference, so it crosses no
    level again: the count pass would find 0 with the same arithmetic. Writes their flat indices into ``active``,
    their ``lum`` into ``lum_a`` (both ``[N * P]``), env ``e``'s from ``env_start[e]`` to ``env_start[e + 1]``;
    returns how many. ``mask`` ``[N * P]`` uint8 is scratch.

    A vectorised pass marks the pixels; the gather then skips 8 unmarked pixels at a time (one 64-bit word of the
    marks, where a frame's width in pixels is a multiple of 8) and writes the others branch-free, each written, the
    cursor moving past the marked ones: ~5 us at 64x64, a third of one branch-free pass."""
    for g in range(lum.shape[0]):
        mask[g] = (lum[g] != last_lum[g]) | (quiet[g] == 0)
    n = 0
    words = mask.view(np.uint64) if n_pix % 8 == 0 else mask[:0].view(np.uint64)
    for e in range(env_start.shape[0] - 1):
        env_start[e] = n
        if n_pix % 8 == 0:
            for w in range(e * n_pix // 8, (e + 1) * n_pix // 8):
                if words[w] == 0:
                    continue
                for g in range(8 * w, 8 * w + 8):
                    active[n] = g
                    lum_a[n] = lum[g]
                    n += np.int64(mask[g])
        else:
            for g in range(e * n_pix, (e + 1) * n_pix):
                active[n] = g
                lum_a[n] = lum[g]
                n += np.int64(mask[g])
    env_start[-1] = n
    return n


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


@njit(cache=True, error_model="numpy")
def _frame_done(bad, t0, t1, dt, window, out, last_lum, quiet, n_pix, active, lum_a, env_start, mask):
    """The frame kernels' end: -1 for a bad frame, -2 for bad times, else :func:`select_active`'s count (0 when
    ``active`` is empty: no selection asked)."""
    if bad:
        return -1
    if not _step_times(t0, t1, dt, window):
        return -2
    if active.shape[0] == 0:
        return 0
    return select_active(out, last_lum, quiet, n_pix, active, lum_a, env_start, mask)


# The frame kernels: ``out`` = luminance + eps, the torch path's float32 operations in its order, then the step's
# times and, when asked, the active pixels (:func:`_frame_done`). The range test is an OR over the pixels (a float
# min / max would not vectorise without fast-math).
@njit(cache=True, error_model="numpy")
def _prepare_gray(img, eps, out, t0, t1, dt, window, last_lum, quiet, n_pix, active, lum_a, env_start, mask):
    bad = False
    for i in range(img.shape[0]):
        v = img[i]
        bad |= (v < 0) | (v > 1) | (v != v)
        out[i] = v + eps
    return _frame_done(bad, t0, t1, dt, window, out, last_lum, quiet, n_pix, active, lum_a, env_start, mask)


@njit(cache=True, error_model="numpy")
def _prepare_rgb(rgb, w, eps, out, t0, t1, dt, window, last_lum, quiet, n_pix, active, lum_a, env_start, mask):
    bad = False
    for i in range(rgb.shape[0]):
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        bad |= (min(r, g, b) < 0) | (max(r, g, b) > 1) | (r != r) | (g != g) | (b != b)
        out[i] = ((r * w[0] + g * w[1]) + b * w[2]) + eps
    return _frame_done(bad, t0, t1, dt, window, out, last_lum, quiet, n_pix, active, lum_a, env_start, mask)


@njit(cache=True, error_model="numpy")
def _prepare_gray8(img, table, eps, out, t0, t1, dt, window, last_lum, quiet, n_pix, active, lum_a, env_start, mask):
    for i in range(img.shape[0]):
        out[i] = table[img[i]] + eps
    return _frame_done(False, t0, t1, dt, window, out, last_lum, quiet, n_pix, active, lum_a, env_start, mask)


@njit(cache=True, error_model="numpy")
def _prepare_rgb8(rgb, table, eps, out, t0, t1, dt, window, last_lum, quiet, n_pix, active, lum_a, env_start, mask):
    for i in range(rgb.shape[0]):
        out[i] = ((table[0, rgb[i, 0]] + table[1, rgb[i, 1]]) + table[2, rgb[i, 2]]) + eps
    return _frame_done(False, t0, t1, dt, window, out, last_lum, quiet, n_pix, active, lum_a, env_start, mask)


# no selection: empty scratch (``active`` empty tells the frame kernels so)
NO_SELECTION = (np.empty(0, np.float32), np.empty(0, np.bool_), 1, np.empty(0, np.int64), np.empty(0, np.float32),
                 np.empty(1, np.int64), np.empty(0, np.uint8))


def frame_kernel(uint8: bool, rgb: bool) -> tuple:
    """``(kernel, leading arguments)`` of the frame kernel for uint8 or float32, RGB or grey frames, called as
    ``kernel(pixels, *leading, eps, out, t0, t1, dt, window, *selection)``: one pass over a step's frames and times,
    ``out`` ``[M]`` (float32) = the frames' luminance + ``eps``, the torch path's float32 operations in its order
    (so ``log(out)`` is its ``log(luminance + eps)`` bit for bit); ``dt = t1 - t0`` and ``window`` ``[N, 2]`` =
    (t0, t1). ``pixels``: C-contiguous ``[M]`` / ``[M, 3]``, uint8 or float32 (``u8 / 255`` and the channel weights
    tabled as torch computes them). ``selection``: :func:`select_active`'s arguments after ``lum`` (``last_lum,
    quiet, n_pix, active, lum_a, env_start, mask``), to choose the active pixels in the same call, or
    :data:`NO_SELECTION`. The kernel returns how many are active (0 without a selection), or -1 / -2, leaving the
    caller to raise its error, when float frames hold a NaN or a value outside [0, 1] / a time does not increase
    strictly or is not finite."""
    if uint8:
        return (_prepare_rgb8, (_RGB8_TABLE,)) if rgb else (_prepare_gray8, (_GRAY8_TABLE,))
    return (_prepare_rgb, (_BT601_NP,)) if rgb else (_prepare_gray, ())


def _run(kernels: tuple, n_env: int, n_pix: int, budget: int, *args):
    """Run ``kernels`` ``(parallel, serial twin)``: the parallel one (over envs) from ``PARALLEL_PIXELS`` env-pixels
    on with more than one torch thread, the twin otherwise. Returns ``(values, offsets)``, or ``(number of
    events, None)`` without touching the state over ``budget``."""
    if n_pix > 2 ** (61 - _FRAC_BITS):  # the packed sort key: the time's _FRAC_BITS + 1 bits, then the code's
        raise ValueError(f"the numba step packs time and pixel into one int64: {n_pix} pixels per frame are over "
                         f"its {2 ** (61 - _FRAC_BITS)}; use backend='torch'.")
    parallel = n_env * n_pix >= PARALLEL_PIXELS and n_env > 1 and torch.get_num_threads() > 1
    if parallel:
        size_numba_pool()  # numba's pool sized as torch's
    total, values, starts = kernels[0 if parallel else 1](*args, int(budget))
    if total < 0:
        raise RuntimeError(f"EventSimulator: this step would emit more than {MAX_CROSSINGS_PER_PIXEL} threshold "
                           f"crossings at one pixel, which the numba step does not count (int32 per pixel) and no "
                           f"event budget here holds; raise the threshold or use backend='torch'.")
    if total > budget:
        return int(total), None
    return values, starts


def step(log_i: np.ndarray, last_log: np.ndarray, ref: np.ndarray, th: np.ndarray, leak: np.ndarray, tol: float,
         t0: np.ndarray, dt: np.ndarray, width: int, budget: int):
    """One simulator step for ``N`` envs: ``log_i``, ``last_log``, ``ref`` ``[N, P]`` C-contiguous float32 arrays
    (the last two updated in place); ``th`` ``[4, P]`` float32, the sensor's thresholds made once
    (:func:`thresholds`); ``leak`` ``[N]`` float32 (leak rate x dt, 0: none); ``t0``, ``dt`` ``[N]`` float64.

    Returns ``(values [E, 4], offsets [N + 1])`` as numpy arrays, or ``(number of events, None)`` without touching
    the state when the step would emit more than ``budget`` events (the caller raises)."""
    n_env, n_pix = log_i.shape
    return _run((_step, _step_serial), n_env, n_pix, budget, log_i, last_log, ref, th, leak, np.float32(tol), t0, dt,
                int(width))


def step_active(active: np.ndarray, log_a: np.ndarray, env_start: np.ndarray, last_log: np.ndarray, ref: np.ndarray,
                quiet: np.ndarray, th: np.ndarray, tol: float, t0: np.ndarray, dt: np.ndarray, window: np.ndarray,
                width: int, budget: int):
    """:func:`step` without a leak, at the pixels :func:`select_active` chose (``active``, ``env_start``) with
    their log intensities ``log_a``; ``last_log``, ``ref`` and ``quiet`` flat ``[N * P]``, updated in place, and
    the times ``t0`` set to the step's end, ``window[:, 1]``. The same events and state as :func:`step` on the
    whole frames; the same returns (over the budget, nothing moves)."""
    n_env, n_pix = env_start.shape[0] - 1, th.shape[1]
    return _run((_step_active, _step_active_serial), n_env, n_pix, budget, active, log_a, env_start, last_log, ref,
                quiet, th, np.float32(tol), t0, dt, window, int(width), n_pix)


def thresholds(c_on: torch.Tensor, c_off: torch.Tensor, inv_c_on: torch.Tensor, neg_inv_c_off: torch.Tensor
               ) -> np.ndarray:
    """The kernels' ``th`` ``[4, P]`` float32 from the sensor's per-pixel ``c_on``, ``c_off``, ``1 / c_on``,
    ``-1 / c_off``: one array, so that a step passes one argument for them, not four (each argument of a numba call
    costs ~0.4 us)."""
    return torch.stack([x.reshape(-1) for x in (c_on, c_off, inv_c_on, neg_inv_c_off)]).contiguous().numpy()
