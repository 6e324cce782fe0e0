"""Numba CPU kernels of the fast context path: a segment max of ``table[row] + time code`` over events (and, for
the ``max_sum`` pool without time code, that max and the sum of the rows' ReLUs in one pass).

The context network's per-event feature before its final ReLU is ``A[code] + te(t)``: ``A`` depends on the
event's discrete ``(x, y[, p])`` alone (a table, computed once per weight update), ``te`` is the sinusoidal
time code. These kernels fuse the gather, the time code and the max over each window's events in one pass
(no ``[E, C]`` intermediate), vectorised over channels and parallel over windows and channel blocks.

Channel layout: the kernels read the table's columns as ``[sin channels | cos channels]`` (the time code's
pairs split in two contiguous halves, :func:`split_pairs`) so that the inner loop reads contiguous memory;
their outputs are in the natural (interleaved) layout.

The time code is evaluated as the reference :class:`~evrl.modules.TemporalEmbedding` defines it: the float32
phase ``t * f`` (one rounding, the same as torch's), then ``sin`` and ``cos`` of that phase. Here the pair shares
one Cody-Waite reduction modulo pi/2 and two short polynomials; their error is below 2e-7 absolute for the
phases of the code (``|t f| <= 100``), the order of torch's own float32 ``sin``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

from evrl._numba_pool import size_numba_pool

_F = np.float32
# 'reassoc' is left out on purpose: it would let LLVM fold the three-part reduction back into one product.
_FASTMATH = {"nnan", "ninf", "nsz", "contract", "arcp"}

_TWO_OVER_PI = _F(2.0 / math.pi)


def _split(value: float, bits: int) -> tuple[np.float32, float]:
    """``value``'s leading ``bits`` significant bits as float32 and the remainder (for Cody-Waite)."""
    e = math.frexp(value)[1]
    hi = math.floor(value * 2.0 ** (bits - e)) / 2.0 ** (bits - e)
    return _F(hi), value - hi


_PIO2_A, _rest = _split(math.pi / 2, 16)  # n * _PIO2_A is exact in float32 for |n| < 2^8
_PIO2_B = _F(_rest)  # the rest: its rounding (2^-40 of pi/2) times n <= 64 stays below 1e-10
# Taylor coefficients on |r| <= pi/4: truncation errors 1.8e-9 (sin to r^9) and 1.1e-10 (cos to r^10)
_S3, _S5, _S7, _S9 = (_F(-1 / 6), _F(1 / 120), _F(-1 / 5040), _F(1 / 362880))
_C2, _C4, _C6, _C8, _C10 = (_F(-1 / 2), _F(1 / 24), _F(-1 / 720), _F(1 / 40320), _F(-1 / 3628800))


@njit(inline="always", fastmath=_FASTMATH)
def _sincos(x):
    """``(sin x, cos x)`` of a float32 ``0 <= x < 2^8 pi / 2``: no branch and no call (the quadrant is an
    integer, the swaps and signs are selects), so the loops that use it vectorise."""
    q = np.int32(x * _TWO_OVER_PI + _F(0.5))  # the nearest quadrant, x >= 0
    n = _F(q)
    r = (x - n * _PIO2_A) - n * _PIO2_B  # |r| <= pi / 4
    r2 = r * r
    s = r + r * r2 * (_S3 + r2 * (_S5 + r2 * (_S7 + r2 * _S9)))
    c = _F(1.0) + r2 * (_C2 + r2 * (_C4 + r2 * (_C6 + r2 * (_C8 + r2 * _C10))))
    odd = (q & 1) != 0  # quadrants 1 and 3: sin and cos swap
    sin_x = c if odd else s
    cos_x = s if odd else c
    sin_x = -sin_x if (q & 2) != 0 else sin_x  # quadrants 2 and 3
    cos_x = -cos_x if ((q + 1) & 2) != 0 else cos_x  # quadrants 1 and 2
    return sin_x, cos_x


@njit(fastmath=_FASTMATH, cache=True)
def _sincos_array(x):
    """Element-wise :func:`_sincos` (for tests of its accuracy)."""
    s = np.empty_like(x)
    c = np.empty_like(x)
    for k in range(x.size):
        s[k], c[k] = _sincos(x[k])
    return s, c


# Each (window, channel block) is a job. The sin and cos halves are separate contiguous runs (of the table in
# the split layout and of local accumulators), so LLVM vectorises the inner loop (indexing one row at i and
# half + i defeats it: 7x slower); ``out`` (natural layout) is read and written once per job. The events go four
# at a time through one pass over the channels: one event per pass ran at ~2 cycles a channel (each accumulator
# loaded and stored per event), four per pass cut that traffic four-fold (1.9-2.3x the rate at 1024 channels;
# a max is exact in any order, so the maxima are the same). Eight per pass was slower (register pressure), and
# rows indexed at ``a + i`` with a run-time block start ``a`` ran 1.4x slower than views of the block.
@njit(inline="always", fastmath=_FASTMATH)
def _sincos4(t0, t1, t2, t3, f):
    """The time code of four events at one frequency: their four sines, then their four cosines."""
    u0, v0 = _sincos(t0 * f)
    u1, v1 = _sincos(t1 * f)
    u2, v2 = _sincos(t2 * f)
    u3, v3 = _sincos(t3 * f)
    return u0, u1, u2, u3, v0, v1, v2, v3


@njit(inline="always", fastmath=_FASTMATH)
def _four(table, rows, t, e, a, b, half):
    """Events ``e .. e + 3``: their rows' sin block ``[a, b)`` and cos block (views), then their four times."""
    r0, r1, r2, r3 = rows[e], rows[e + 1], rows[e + 2], rows[e + 3]
    return (table[r0, a:b], table[r1, a:b], table[r2, a:b], table[r3, a:b],
            table[r0, half + a:half + b], table[r1, half + a:half + b], table[r2, half + a:half + b],
            table[r3, half + a:half + b], t[e], t[e + 1], t[e + 2], t[e + 3])


@njit(inline="always")
def _block(job, blocks, half):
    """Job ``job``'s window ``w`` and channel block ``[a, b)`` (of each half of the split layout), ``blocks``
    blocks of ``half`` channels a window."""
    size = (half + blocks - 1) // blocks
    a = (job % blocks) * size
    return job // blocks, a, min(a + size, half)


@njit(inline="always")
def _load(x, w, a, b):
    """Copies of row ``w``'s channels of block ``[a, b)`` in the natural layout: the sin ones, then the cos ones."""
    return x[w, 2 * a:2 * b:2].copy(), x[w, 2 * a + 1:2 * b:2].copy()


@njit(fastmath=_FASTMATH, cache=True)
def _segment_max(table, rows, t, offsets, frequency, use_time, blocks, out, first, stride):
    """Jobs ``first, first + stride, ...`` of the segment max, job ``j`` being window ``j // blocks``'s channel
    block ``j % blocks``: all of them serially (``0, 1``), or one thread's share in :func:`_segment_max_parallel`."""
    half = table.shape[1] // 2
    for job in range(first, (offsets.size - 1) * blocks, stride):
        w, a, b = _block(job, blocks, half)
        n = b - a
        acc_s, acc_c = _load(out, w, a, b)
        freq = frequency[a:b]
        e, end = offsets[w], offsets[w + 1]
        while e + 4 <= end:
            s0, s1, s2, s3, c0, c1, c2, c3, t0, t1, t2, t3 = _four(table, rows, t, e, a, b, half)
            if use_time:
                for i in range(n):
                    u0, u1, u2, u3, v0, v1, v2, v3 = _sincos4(t0, t1, t2, t3, freq[i])
                    acc_s[i] = max(max(acc_s[i], max(s0[i] + u0, s1[i] + u1)), max(s2[i] + u2, s3[i] + u3))
                    acc_c[i] = max(max(acc_c[i], max(c0[i] + v0, c1[i] + v1)), max(c2[i] + v2, c3[i] + v3))
            else:
                for i in range(n):
                    acc_s[i] = max(max(acc_s[i], max(s0[i], s1[i])), max(s2[i], s3[i]))
                    acc_c[i] = max(max(acc_c[i], max(c0[i], c1[i])), max(c2[i], c3[i]))
            e += 4
        while e < end:
            row_s, row_c = table[rows[e], a:b], table[rows[e], half + a:half + b]
            te = t[e]
            for i in range(n):
                if use_time:
                    u, v = _sincos(te * freq[i])
                    acc_s[i] = max(acc_s[i], row_s[i] + u)
                    acc_c[i] = max(acc_c[i], row_c[i] + v)
                else:
                    acc_s[i] = max(acc_s[i], row_s[i])
                    acc_c[i] = max(acc_c[i], row_c[i])
            e += 1
        out[w, 2 * a:2 * b:2] = acc_s
        out[w, 2 * a + 1:2 * b:2] = acc_c


# The parallel kernels are a loop over the pool's threads, each running its strided share of the jobs through the
# serial kernel: the body is one function, compiled (and cached) once. On a fresh clone the first calls compiled for
# 11 s (serial) + 19 s (the body inside a parallel region) before; now ~6 + 10 s. A share per thread, not numba's
# chunks of jobs, so the same jobs run whatever the scheduler; each job writes only its window's channel block.
@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _segment_max_parallel(table, rows, t, offsets, frequency, use_time, blocks, out, threads):
    for i in prange(threads):
        _segment_max(table, rows, t, offsets, frequency, use_time, blocks, out, i, threads)


@njit(inline="always", fastmath=_FASTMATH)
def _first_best(v0, v1, v2, v3, e):
    """The largest of four values of events ``e .. e + 3`` and its event, the earliest on ties (selects only)."""
    u1 = v1 > v0
    m01 = v1 if u1 else v0
    i01 = e + 1 if u1 else e
    u3 = v3 > v2
    m23 = v3 if u3 else v2
    i23 = e + 3 if u3 else e + 2
    u = m23 > m01
    return (m23 if u else m01), (i23 if u else i01)


@njit(inline="always", fastmath=_FASTMATH)
def _keep(acc, arg, i, value, event):
    """``acc[i], arg[i] = value, event`` where ``value`` is strictly larger than ``acc[i]`` (selects, no branch)."""
    up = value > acc[i]
    acc[i] = value if up else acc[i]
    arg[i] = event if up else arg[i]


# The argmax kernel keeps each job's winners in int32 locals and updates them (and the maxima) with selects, never
# a conditional store: LLVM then vectorises the loop over channels (the branchy form did not: 1.75x slower on 50
# windows x 2000 events x 1024 channels with the time code, the same maxima and winners). Four events per pass, as
# in the max kernel: the four's winner is the earliest of its ties and replaces the kept one only if strictly
# larger, so the winner is the first in table order, as one event at a time finds it.
@njit(fastmath=_FASTMATH, cache=True)
def _segment_argmax(table, rows, t, offsets, frequency, use_time, blocks, out, arg, first, stride):
    """:func:`_segment_max`'s jobs that also record the winners in ``arg``."""
    half = table.shape[1] // 2
    zero = _F(0.0)
    for job in range(first, (offsets.size - 1) * blocks, stride):
        w, a, b = _block(job, blocks, half)
        n = b - a
        acc_s, acc_c = _load(out, w, a, b)
        arg_s, arg_c = np.empty(n, np.int32), np.empty(n, np.int32)
        for i in range(n):
            arg_s[i], arg_c[i] = arg[w, 2 * (a + i)], arg[w, 2 * (a + i) + 1]
        freq = frequency[a:b]
        e, end = offsets[w], offsets[w + 1]
        while e + 4 <= end:
            s0, s1, s2, s3, c0, c1, c2, c3, t0, t1, t2, t3 = _four(table, rows, t, e, a, b, half)
            ei = np.int32(e)
            for i in range(n):
                u0, u1, u2, u3, v0, v1, v2, v3 = _sincos4(t0, t1, t2, t3, freq[i])
                if not use_time:
                    u0 = u1 = u2 = u3 = v0 = v1 = v2 = v3 = zero
                ms, ws = _first_best(s0[i] + u0, s1[i] + u1, s2[i] + u2, s3[i] + u3, ei)
                mc, wc = _first_best(c0[i] + v0, c1[i] + v1, c2[i] + v2, c3[i] + v3, ei)
                _keep(acc_s, arg_s, i, ms, ws)
                _keep(acc_c, arg_c, i, mc, wc)
            e += 4
        while e < end:
            row_s, row_c = table[rows[e], a:b], table[rows[e], half + a:half + b]
            te = t[e]
            ei = np.int32(e)
            for i in range(n):
                u, v = _sincos(te * freq[i])
                _keep(acc_s, arg_s, i, row_s[i] + (u if use_time else zero), ei)
                _keep(acc_c, arg_c, i, row_c[i] + (v if use_time else zero), ei)
            e += 1
        out[w, 2 * a:2 * b:2] = acc_s
        out[w, 2 * a + 1:2 * b:2] = acc_c
        for i in range(n):
            arg[w, 2 * (a + i)], arg[w, 2 * (a + i) + 1] = arg_s[i], arg_c[i]


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _segment_argmax_parallel(table, rows, t, offsets, frequency, use_time, blocks, out, arg, threads):
    for i in prange(threads):
        _segment_argmax(table, rows, t, offsets, frequency, use_time, blocks, out, arg, i, threads)


@njit(cache=True)
def _prepare(values, offsets, window, width, height, polarity, codes, t_norm):
    """Codes ``x + W (y + H [p > 0])`` and normalised times of the events (float64 arithmetic, as
    :func:`~evrl.transforms.frames.normalised_time`); returns how many events no code holds."""
    bad = 0
    for w in range(offsets.size - 1):
        t0 = np.float64(np.float32(window[w, 0]))
        span = max(np.float64(np.float32(window[w, 1])) - t0, 1e-12)
        for e in range(offsets[w], offsets[w + 1]):
            x, y, t, p = values[e, 0], values[e, 1], values[e, 2], values[e, 3]
            ok = (np.isfinite(t) and x >= 0 and x < width and y >= 0 and y < height
                  and x == np.floor(x) and y == np.floor(y) and (p == 1 or p == -1))
            if not ok:
                bad += 1
                codes[e] = 0
            else:
                codes[e] = np.int64(x) + width * np.int64(y) + (width * height if polarity and p > 0 else 0)
            t_norm[e] = np.float32(min(max((np.float64(t) - t0) / span, 0.0), 1.0))
    return bad


def prepare(values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor, sensor_size: tuple[int, int],
            polarity: bool) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``(codes [E] int64, t_norm [E] float32, number of events no code holds)`` in one pass over the events."""
    e = values.shape[0]
    codes = torch.empty(e, dtype=torch.int64)
    t_norm = torch.empty(e, dtype=torch.float32)
    bad = _prepare(values.float().contiguous().numpy(), offsets.contiguous().numpy(),
                   window.double().contiguous().numpy(), int(sensor_size[0]), int(sensor_size[1]), bool(polarity),
                   codes.numpy(), t_norm.numpy())
    return codes, t_norm, int(bad)


# Below this much work (events x channels) a call runs serially: a parallel region costs a wake-up of the pool's
# threads, and on a loaded machine it waits for a free core (measured on 2 busy cores: 1.2-2 ms per call, against
# 0.1 ms of work), and OpenMP's idle threads spin after it, slowing what runs next.
PARALLEL_WORK = 2 * 2 ** 20


def split_pairs(x: torch.Tensor) -> torch.Tensor:
    """Columns ``[s0, c0, s1, c1, ...]`` -> ``[s0, s1, ... | c0, c1, ...]`` (the kernels' layout)."""
    return torch.cat([x[..., 0::2], x[..., 1::2]], -1)


def _blocks(num_windows: int, half: int, threads: int) -> int:
    """Channel blocks per window so that every thread has work (a single window splits its channels)."""
    if num_windows >= 2 * threads:
        return 1
    return max(1, min(half // 16, -(-2 * threads // max(num_windows, 1))))


def _launch(kernels: tuple, args: tuple, outs: tuple, work: int, num_windows: int, half: int) -> None:
    """``kernels`` ``(serial, parallel)`` over all the jobs: serially below ``PARALLEL_WORK`` or at one torch
    thread, else on numba's pool sized as torch's (:func:`size_numba_pool`), a strided share per thread. A job
    writes only its own window's channel block, so the result is the same at any thread count."""
    if work < PARALLEL_WORK or torch.get_num_threads() == 1:
        kernels[0](*args, 1, *outs, 0, 1)
        return
    threads = size_numba_pool()
    kernels[1](*args, _blocks(num_windows, half, threads), *outs, threads)


def segment_max(table: torch.Tensor, rows: torch.Tensor, t: torch.Tensor, offsets: torch.Tensor,
                frequency: torch.Tensor, use_time: bool, out: torch.Tensor) -> torch.Tensor:
    """``out[w] = max(out[w], max_e table[rows[e]] + te(t[e]))`` over each window's events, in place.

    ``table`` ``[R, C]`` in the split-pairs layout and ``out`` ``[N, C]`` (natural layout), float32, contiguous, CPU;
    ``rows`` ``[E]`` int64 in ``[0, R)``; ``t`` ``[E]`` float32; ``offsets`` ``[N + 1]``; ``frequency`` ``[C / 2]``.
    Parallel over windows and channel blocks from ``PARALLEL_WORK`` events x channels on, serial below.
    """
    args = (table.numpy(), rows.numpy(), t.numpy(), offsets.numpy(), frequency.numpy(), use_time)
    _launch((_segment_max, _segment_max_parallel), args, (out.numpy(),), rows.shape[0] * table.shape[1],
            out.shape[0], table.shape[1] // 2)
    return out


def segment_argmax(table: torch.Tensor, rows: torch.Tensor, t: torch.Tensor, offsets: torch.Tensor,
                   frequency: torch.Tensor, use_time: bool, out: torch.Tensor, arg: torch.Tensor) -> None:
    """:func:`segment_max` that also records in ``arg`` ``[N, C]`` (int64, ``-1`` initially) the event that
    attains each maximum (the first in table order on ties); entries where no event beats ``out`` stay.
    The kernel counts events in int32: a call takes fewer than 2^31 events (32 GiB of event values)."""
    if rows.shape[0] >= 2 ** 31:
        raise ValueError(f"segment_argmax takes fewer than 2**31 events per call, got {rows.shape[0]}; "
                         f"split the batch of {out.shape[0]} windows.")
    args = (table.numpy(), rows.numpy(), t.numpy(), offsets.numpy(), frequency.numpy(), use_time)
    _launch((_segment_argmax, _segment_argmax_parallel), args, (out.numpy(), arg.numpy()),
            rows.shape[0] * table.shape[1], out.shape[0], table.shape[1] // 2)


# The max_sum pool at inference (no time code): the max of each window's rows and the sum of their ReLUs in the same
# pass, so each event's row is read from memory once (the rows are 4 KB at the paper's width, gathered at random:
# the sum on its own, a second pass over a second table, cost about twice the max). The same jobs, layout and four
# events a pass as _segment_max; the sums add each window's events in their order, one at a time (no reassociation),
# as _segment_sum does.
@njit(fastmath=_FASTMATH, cache=True)
def _segment_max_sum(table, rows, offsets, blocks, out, sums, first, stride):
    """Jobs ``first, first + stride, ...`` of :func:`segment_max_sum` (``blocks`` channel blocks a window)."""
    half = table.shape[1] // 2
    for job in range(first, (offsets.size - 1) * blocks, stride):
        w, a, b = _block(job, blocks, half)
        acc_s, acc_c = _load(out, w, a, b)
        sum_s, sum_c = _load(sums, w, a, b)
        n, zero = b - a, _F(0.0)
        e, end = offsets[w], offsets[w + 1]
        while e + 4 <= end:
            r0, r1, r2, r3 = rows[e], rows[e + 1], rows[e + 2], rows[e + 3]
            s0, s1, s2, s3 = table[r0, a:b], table[r1, a:b], table[r2, a:b], table[r3, a:b]
            c0, c1 = table[r0, half + a:half + b], table[r1, half + a:half + b]
            c2, c3 = table[r2, half + a:half + b], table[r3, half + a:half + b]
            for i in range(n):
                acc_s[i] = max(max(acc_s[i], max(s0[i], s1[i])), max(s2[i], s3[i]))
                acc_c[i] = max(max(acc_c[i], max(c0[i], c1[i])), max(c2[i], c3[i]))
                sum_s[i] = (((sum_s[i] + max(s0[i], zero)) + max(s1[i], zero)) + max(s2[i], zero)) + max(s3[i], zero)
                sum_c[i] = (((sum_c[i] + max(c0[i], zero)) + max(c1[i], zero)) + max(c2[i], zero)) + max(c3[i], zero)
            e += 4
        while e < end:
            row_s, row_c = table[rows[e], a:b], table[rows[e], half + a:half + b]
            for i in range(n):
                acc_s[i] = max(acc_s[i], row_s[i])
                acc_c[i] = max(acc_c[i], row_c[i])
                sum_s[i] += max(row_s[i], zero)
                sum_c[i] += max(row_c[i], zero)
            e += 1
        out[w, 2 * a:2 * b:2] = acc_s
        out[w, 2 * a + 1:2 * b:2] = acc_c
        sums[w, 2 * a:2 * b:2] = sum_s
        sums[w, 2 * a + 1:2 * b:2] = sum_c


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _segment_max_sum_parallel(table, rows, offsets, blocks, out, sums, threads):
    for i in prange(threads):
        _segment_max_sum(table, rows, offsets, blocks, out, sums, i, threads)


def segment_max_sum(table: torch.Tensor, rows: torch.Tensor, offsets: torch.Tensor, out: torch.Tensor,
                    sums: torch.Tensor) -> None:
    """``out[w] = max(out[w], max_e table[rows[e]])`` and ``sums[w] += sum_e relu(table[rows[e]])`` over each
    window's events, in place and in one pass: the ``max_sum`` pool's inference without a time code.

    ``table`` ``[R, C]`` in the split-pairs layout; ``out`` and ``sums`` ``[N, C]`` (natural layout), float32,
    contiguous, CPU; ``rows`` ``[E]`` int64 in ``[0, R)``; ``offsets`` ``[N + 1]`` int64. Parallel as
    :func:`segment_max`; the sums are the same at any thread count (each window's events are added in order)."""
    _launch((_segment_max_sum, _segment_max_sum_parallel), (table.numpy(), rows.numpy(), offsets.numpy()),
            (out.numpy(), sums.numpy()), rows.shape[0] * table.shape[1], out.shape[0], table.shape[1] // 2)


@njit(fastmath=_FASTMATH, cache=True)
def _segment_sum(table, rows, offsets, out):
    for w in range(offsets.size - 1):
        acc = out[w]
        for e in range(offsets[w], offsets[w + 1]):
            row = table[rows[e]]
            for c in range(acc.size):  # contiguous rows: vectorised over the channels
                acc[c] += row[c]


def segment_sum(table: torch.Tensor, rows: torch.Tensor, offsets: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``out[w] += sum_e table[rows[e]]`` over each window's events, in place (serial, one pass, no ``[E, C]``
    intermediate): the inference half of the ``max_sum`` pool, on the ReLU of the code table.

    ``table`` ``[R, C]`` and ``out`` ``[N, C]`` float32, contiguous, CPU; ``rows`` ``[E]`` int64 in ``[0, R)``;
    ``offsets`` ``[N + 1]`` int64."""
    _segment_sum(table.numpy(), rows.numpy(), offsets.numpy(), out.numpy())
    return out
