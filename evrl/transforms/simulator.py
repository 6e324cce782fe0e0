"""EventSimulator: rendered frames + simulated time -> ragged, time-sorted event streams."""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs.transforms import Transform

from evrl import events as ev
from evrl.transforms import simulator_kernels
from evrl.transforms._common import (
    assemble,
    check_positive,
    check_positive_int,
    event_code,
    luminance,
    make_generator,
    random_events,
    read_time,
    reset_rows,
)


# A crossing within this fraction of a threshold counts (guards floor() against rounding at exact levels).
_LEVEL_TOL = 1e-4


# the smallest contrast threshold accepted (log units): real sensors reach ~0.1, ESIM users go to ~0.05
MIN_THRESHOLD = 1e-3
BACKENDS = ("auto", "numba", "torch")
# peak working memory of the simulator per event (measured 2026-12-16 on 64x64 flashes: 52-53 bytes of peak RSS
# per event for 0.4 M and 17 M events; the transforms and encoders downstream add their own)
BYTES_PER_EVENT = 52

class _SensorState:
    """Per-env state of the pixel model: reference level, last log intensity, last time."""

    def __init__(self, log_i: torch.Tensor, t: torch.Tensor, ref: torch.Tensor, refractory: bool):
        self.ref = ref  # [N, P] float32 reference level L_ref
        self.last_log = log_i  # [N, P] float32 log intensity at the last frame
        self.t = t  # [N] float64 time of the last frame
        self.last_event_t = (
            torch.full_like(log_i, -math.inf, dtype=torch.float64) if refractory else None
        )

    def reset_rows(self, rows: torch.Tensor, other: _SensorState) -> None:
        self.ref[rows] = other.ref[rows]
        self.last_log[rows] = other.last_log[rows]
        self.t[rows] = other.t[rows]
        if self.last_event_t is not None:
            self.last_event_t[rows] = -math.inf


def _get(td: TensorDictBase, key) -> torch.Tensor | None:
    """``td.get(key, None)``; a string key through TensorDict's own lookup of one level (~0.1 us, not ~1 us), as
    TorchRL's transforms read theirs."""
    return td._get_str(key, None) if isinstance(key, str) else td.get(key, None)


class _LeanBuffers:
    """The lean env step's numpy views of one sensor state (``.numpy()`` costs ~1 us a call: made once) and its
    scratch, including what lets a step without a leak visit only the pixels that may cross a level: each pixel's
    luminance + ``log_eps`` at the last step (NaN: unknown) and whether it emitted nothing then. Not state: made
    again for each new state and after any step, reset or restore the lean path did not make."""

    def __init__(self, state: _SensorState):
        n_env, n_pix = state.last_log.shape
        self.tensors = (state.last_log, state.ref, state.t)  # which state these views are of
        self.last_log, self.ref, self.t0 = state.last_log.numpy(), state.ref.numpy(), state.t.numpy()
        self.last_log_flat, self.ref_flat = self.last_log.reshape(-1), self.ref.reshape(-1)  # views, not copies
        self.log = torch.empty(n_env * n_pix)  # the step's log intensities (all pixels, or the active ones first)
        self.log_np = self.log.numpy()
        lums = np.full((2, n_env * n_pix), np.nan, np.float32)  # this step's and the last step's, taking turns
        self.quiet = np.zeros(n_env * n_pix, np.bool_)
        self.active = np.empty(n_env * n_pix, np.int64)
        self.env_start = np.zeros(n_env + 1, np.int64)  # zeros: a frame of no pixels selects none
        scratch = (self.quiet, n_pix, self.active, self.log_np, self.env_start, np.empty(n_env * n_pix, np.uint8))
        # the frame kernel's (out, selection) for each turn: select_active(lum, last_lum, *scratch)
        self.frame_out = [(lums[i], (lums[1 - i], *scratch)) for i in (0, 1)]
        self.turn = 0
        self.dt = np.empty(n_env)
        self._log_prefixes: dict[int, torch.Tensor] = {}

    def of(self, state: _SensorState) -> bool:
        last_log, ref, t = self.tensors
        return last_log is state.last_log and ref is state.ref and t is state.t

    def log_prefix(self, n: int) -> None:
        """torch's log, in place, of ``log[:n]`` (and of the scratch up to the next multiple of 256: its views are
        made once, a slice costs as much as the log of a thousand values)."""
        k = -(-n // 256) * 256
        view = self._log_prefixes.get(k)
        if view is None:
            view = self._log_prefixes[k] = self.log[:k]
        view.log_()


class EventSimulator(Transform):
    """Simulates a DVS event camera from rendered frames (ESIM / v2e per-pixel model).

    Each pixel keeps a reference level ``L_ref``. Between two frames its log intensity is taken to move
    linearly from ``L0`` to ``L1``; each crossing of ``L_ref + k * C_on`` (or ``L_ref - k * C_off``) emits one
    event at the interpolated crossing time, and ``L_ref`` moves by whole thresholds. The reference is set
    from the first frame after a reset, and a reset step emits no events. Time is simulated time read from
    ``"time"`` (seconds since episode start), never wall-clock time.

    Reads ``"pixels"`` (uint8 ``[*B, H, W, 3]`` / ``[*B, H, W]`` or float in [0, 1]) and ``"time"``
    (``[*B, 1]``); writes ragged ``"events"`` (see :mod:`evrl.events`) and ``"event_window"``
    ``[*B, 2]`` = (t_start, t_end) of the step.

    Args:
        threshold: ON contrast threshold ``C_on`` in log units.
        threshold_off: OFF threshold ``C_off``; defaults to ``threshold``.
        log_eps: the offset in ``log(I + log_eps)`` (``I`` in [0, 1]); keeps black pixels finite.
        intensity_response: ``"log"`` or ``"linlog"`` (linear below ``linlog_threshold``, as in v2e).
        linlog_threshold: intensity (in [0, 1]) below which the ``"linlog"`` response is linear.
        threshold_sigma: per-pixel threshold mismatch, the std of a Gaussian relative to the threshold
            (drawn once per sensor size, clamped to at least 1% of the threshold).
        refractory_s: refractory period in seconds: after an event, a pixel emits nothing for this long
            (its reference still follows the crossings).
        leak_rate_hz: leak events: the reference drifts down so a static pixel fires ON events at this rate.
        shot_noise_rate_hz: per-pixel rate of shot-noise events (random polarity, uniform in time).
        hot_pixel_fraction: fraction of pixels that are hot (drawn once per sensor size).
        hot_pixel_rate_hz: firing rate of each hot pixel (random polarity, Poisson).
        seed: seeds the noise and the per-pixel draws; ``None`` draws a random seed.
        max_events_per_step: the event budget of one env step (threshold crossings, before refractory filtering
            and noise). A step over it raises a ``RuntimeError`` that counts its events, before anything of that
            size is allocated: never a silent drop, never a process killed for memory. The simulator's peak
            working memory is about ``BYTES_PER_EVENT`` (52) bytes per event, so the default of one million is
            ~50 MB per env step (a 64x64 drone flight emits hundreds to thousands per step).
        backend: ``"auto"`` (default), ``"numba"`` or ``"torch"``. ``"numba"`` runs a step as two fused passes
            over each env's pixels (:mod:`evrl.transforms.simulator_kernels`: count, then fill and sort; in an
            env step without a leak, over the pixels whose luminance changed or that fired in the last step), with
            the torch path's arithmetic, so both give the same events; it does not model the refractory period
            or shot and hot-pixel noise. ``"torch"`` is the reference, in vectorised torch ops, and takes every
            option and device. ``"auto"`` uses numba on the CPU when no option needs torch.
        in_keys: ``(pixels_key, time_key)``.
        out_keys: ``(events_key, window_key)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from evrl.transforms import EventSimulator
        >>> # a 4x4 video whose log intensity rises by 0.5 per frame: 2 ON events per pixel, then 3, 2, 3
        >>> frames = torch.exp(0.5 * torch.arange(5.0) - 3)[:, None, None].expand(5, 4, 4)
        >>> video = TensorDict(pixels=frames, time=torch.arange(5.0, dtype=torch.float64)[:, None] * 0.01,
        ...                    batch_size=[5])
        >>> out = EventSimulator(threshold=0.2, log_eps=1e-9)(video)
        >>> out["events"].shape[0], out["events"].offsets().diff().tolist()
        (5, [0, 32, 48, 32, 48])
        >>> out["event_window"][1].tolist()  # step 1 covers t in [0.00, 0.01] s
        [0.0, 0.01]
    """

    def __init__(
        self,
        threshold: float = 0.2,
        threshold_off: float | None = None,
        *,
        log_eps: float = 1e-3,
        intensity_response: str = "log",
        linlog_threshold: float = 20.0 / 255.0,
        threshold_sigma: float = 0.0,
        refractory_s: float = 0.0,
        leak_rate_hz: float = 0.0,
        shot_noise_rate_hz: float = 0.0,
        hot_pixel_fraction: float = 0.0,
        hot_pixel_rate_hz: float = 0.0,
        seed: int | None = None,
        max_events_per_step: int = 1_000_000,
        backend: str = "auto",
        in_keys: Sequence[str] = ("pixels", "time"),
        out_keys: Sequence[str] = ("events", "event_window"),
    ):
        if len(in_keys) != 2 or len(out_keys) != 2:
            raise ValueError(f"in_keys must be (pixels, time) and out_keys (events, window); got {in_keys}, {out_keys}.")
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))
        self.threshold_on = check_positive("threshold", threshold, allow_zero=False)
        self.threshold_off = check_positive(
            "threshold_off", threshold if threshold_off is None else threshold_off, allow_zero=False
        )
        for name, c in (("threshold", self.threshold_on), ("threshold_off", self.threshold_off)):
            if c < MIN_THRESHOLD:
                raise ValueError(f"{name} must be at least {MIN_THRESHOLD} (log intensity), got {c}: below it one "
                                 f"grey level's step crosses thousands of thresholds per pixel.")
        self.max_events_per_step = check_positive_int("max_events_per_step", max_events_per_step)
        self.log_eps = check_positive("log_eps", log_eps, allow_zero=False)
        if intensity_response not in ("log", "linlog"):
            raise ValueError(f"intensity_response must be 'log' or 'linlog', got {intensity_response!r}.")
        self.intensity_response = intensity_response
        self.linlog_threshold = check_positive("linlog_threshold", linlog_threshold, allow_zero=False)
        self.threshold_sigma = check_positive("threshold_sigma", threshold_sigma)
        self.refractory_s = check_positive("refractory_s", refractory_s)
        self.leak_rate_hz = check_positive("leak_rate_hz", leak_rate_hz)
        self.shot_noise_rate_hz = check_positive("shot_noise_rate_hz", shot_noise_rate_hz)
        self.hot_pixel_fraction = check_positive("hot_pixel_fraction", hot_pixel_fraction)
        if self.hot_pixel_fraction > 1:
            raise ValueError(f"hot_pixel_fraction must lie in [0, 1], got {hot_pixel_fraction}.")
        self.hot_pixel_rate_hz = check_positive("hot_pixel_rate_hz", hot_pixel_rate_hz)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
        self.backend = backend
        if backend == "numba" and self._torch_only_options():
            raise ValueError(f"backend='numba' does not model {self._torch_only_options()}: use backend='torch' "
                             f"or 'auto' (which picks torch for them).")
        self.seed = seed
        self._generator = make_generator(seed)
        self._sensor: dict[str, torch.Tensor] | None = None  # per-pixel draws, fixed per sensor size
        self._state: _SensorState | None = None
        self._last: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # last step's output
        self._flat: tuple | None = None  # the sensor's thresholds as the numba step takes them (not state)
        self._lean_input: tuple | None = None  # (input signature, its _lean_layout) of the last step the lean path saw
        self._lean: _LeanBuffers | None = None  # the lean step's views of the sensor state and scratch (not state)
        self._lean_eps = np.float32(self.log_eps)

    # ------------------------------------------------------------------ pixel model
    def log_intensity(self, intensity: torch.Tensor) -> torch.Tensor:
        """The pixel response: ``log(I + eps)``, or lin-log: ``log(I)`` above ``linlog_threshold`` ``th`` and, below
        it, the tangent line ``log(th) + (I - th) / th``: continuous, with a continuous slope, and increasing
        everywhere, so a pixel that brightens never emits OFF events (v2e's ``I * log(th) / th`` is increasing
        only in DN units, where ``log(th) > 0``; on intensities in [0, 1] it slopes downward)."""
        if self.intensity_response == "log":
            return torch.log(intensity + self.log_eps)
        th = self.linlog_threshold
        lin = math.log(th) + (intensity - th) / th
        return torch.where(intensity < th, lin, torch.log(intensity.clamp(min=th)))

    def _sensor_draws(self, num_pixels: int) -> dict[str, torch.Tensor]:
        if self._sensor is not None and self._sensor["num_pixels"] == num_pixels:
            return self._sensor
        g = self._generator
        draws: dict = {"num_pixels": num_pixels}
        for name, c in (("c_on", self.threshold_on), ("c_off", self.threshold_off)):
            if self.threshold_sigma > 0:
                noise = torch.randn(1, num_pixels, generator=g) * self.threshold_sigma
                draws[name] = (c * (1 + noise)).clamp(min=0.01 * c)
            else:
                draws[name] = torch.full((1, num_pixels), c)
        draws["uniform"] = self.threshold_sigma == 0
        draws["inv_c_on"], draws["neg_inv_c_off"] = 1.0 / draws["c_on"], -1.0 / draws["c_off"]
        n_hot = int(round(self.hot_pixel_fraction * num_pixels))
        draws["hot"] = torch.randperm(num_pixels, generator=g)[:n_hot]
        self._sensor = draws
        return draws

    def _initial_state(self, log_i: torch.Tensor, t: torch.Tensor) -> _SensorState:
        ref = log_i.clone()
        if self.leak_rate_hz > 0:  # random leak phase, so static pixels do not all fire at once
            c_on = self._sensor["c_on"]
            ref -= torch.rand(ref.shape, generator=self._generator) * c_on
        return _SensorState(log_i.clone(), t.clone(), ref, self.refractory_s > 0)

    def _frame(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, int]:
        pix_key, time_key = self.in_keys
        pixels = td.get(pix_key, None)
        if pixels is None:
            raise KeyError(f"EventSimulator expected frames under {pix_key!r}; keys are {list(td.keys())}.")
        img = luminance(pixels, td.batch_dims, key=str(pix_key))
        h, w = img.shape[-2:]
        log_i = self.log_intensity(img.reshape(-1, h * w))
        self._sensor_draws(h * w)
        return log_i, read_time(td, str(time_key)), w

    def _step_events(self, state: _SensorState, log_i: torch.Tensor, t1: torch.Tensor, width: int):
        """Advance ``state`` to the frame ``log_i`` at times ``t1``; return (values, offsets, window)."""
        n_env, n_pix = log_i.shape
        if state.last_log.shape != log_i.shape:
            raise ValueError(
                f"frame size changed from {tuple(state.last_log.shape)} to {tuple(log_i.shape)} (envs, pixels) "
                "without a reset."
            )
        if self._uses_kernel(log_i):
            return self._kernel_step(state, log_i, t1, width)
        t0 = state.t
        dt = t1 - t0
        if (dt <= 0).any():
            raise self._time_error(t0, t1, int(torch.nonzero(dt <= 0)[0]))
        s = self._sensor
        c_on, c_off = s["c_on"], s["c_off"]
        leak = (self.leak_rate_hz * dt.float())[:, None] * c_on if self.leak_rate_hz > 0 else None
        last_log, ref = state.last_log, state.ref
        d1 = log_i - ref
        if leak is not None:
            d1 += leak
        n_on = torch.mul(d1, s["inv_c_on"]).add_(_LEVEL_TOL).floor_().clamp_(min=0)
        n_off = torch.mul(d1, s["neg_inv_c_off"]).add_(_LEVEL_TOL).floor_().clamp_(min=0)
        signed = (n_on - n_off).reshape(-1)
        nz = torch.nonzero(signed).squeeze(1)
        a = torch.take(last_log, nz) - torch.take(ref, nz)  # d0 = L0 - L_ref, at active pixels only
        b = torch.take(d1, nz)

        # one row per active pixel, then one row per crossing k = 1..n of that pixel: the crossing sits at
        # frac_k = (k * C - d0) / (d1 - d0) of the window, written as gamma + i * alpha for the global event
        # index i (float64, so the large i * alpha cancels exactly enough).
        cnt_f = torch.take(signed, nz)
        on = cnt_f > 0
        cnt = cnt_f.abs().to(torch.int64)
        env_nz = torch.div(nz, n_pix, rounding_mode="floor")
        local = nz - env_nz * n_pix
        inv_slope = 1.0 / (b - a)
        if s["uniform"]:
            c = torch.where(on, self.threshold_on, -self.threshold_off)
        else:
            c = torch.where(on, torch.take(c_on, local), -torch.take(c_off, local))
        alpha = (c * inv_slope).double()
        start = torch.cumsum(cnt, 0) - cnt
        gamma = torch.addcmul(-a * inv_slope, (1 - start).double(), alpha)
        n_events = int(start[-1] + cnt[-1]) if cnt.numel() else 0
        if n_events > self.max_events_per_step * n_env:  # counted before the event table is allocated
            raise self._over_budget(n_events, n_env)  # and before the state moves: a refused step changes nothing
        if s["uniform"]:
            ref.add_(n_on, alpha=self.threshold_on).sub_(n_off, alpha=self.threshold_off)
        else:
            ref.addcmul_(n_on, c_on).addcmul_(n_off, c_off, value=-1.0)
        if leak is not None:
            ref -= leak
        state.last_log = log_i
        state.t = t1.clone()
        group = torch.repeat_interleave(torch.arange(nz.numel()), cnt, output_size=n_events)
        index = torch.arange(n_events, dtype=torch.float64)
        frac = torch.addcmul(torch.take(gamma, group), index, torch.take(alpha, group)).clamp_(0.0, 1.0)
        code = torch.take(event_code(env_nz, local, on), group)

        if state.last_event_t is not None:
            k = (index - torch.take(start, group).double() + 1).float()
            keep = self._refractory(state, torch.take(nz, group), group, cnt, k, frac, t0, dt, code >> 32)
            frac, code = frac[keep], code[keep]

        frac, code = self._add_noise(frac, code, n_env, n_pix, dt)
        values, offsets = assemble(frac, code, t0, dt, width)
        return values, offsets, torch.stack([t0, t1], -1)

    def _over_budget(self, n_events: int, n_env: int) -> RuntimeError:
        return RuntimeError(f"EventSimulator: this step would emit {n_events} threshold crossings in {n_env} env(s), "
                            f"over the budget of max_events_per_step={self.max_events_per_step} per env "
                            f"(~{self.max_events_per_step * BYTES_PER_EVENT / 2**20:.0f} MiB of working memory "
                            f"each); raise max_events_per_step or the threshold ({self.threshold_on}).")

    def _uses_kernel(self, log_i: torch.Tensor) -> bool:
        """The numba step serves the CPU without refractory period or shot / hot-pixel noise."""
        return self.backend != "torch" and log_i.device.type == "cpu" and not self._torch_only_options()

    def _torch_only_options(self) -> list[str]:
        return [name for name, on in (("refractory_s", self.refractory_s > 0),
                                      ("shot_noise_rate_hz", self.shot_noise_rate_hz > 0),
                                      ("hot_pixel_rate_hz", self.hot_pixel_rate_hz > 0 and self.hot_pixel_fraction > 0))
                if on]

    @staticmethod
    def _time_error(t0, t1, bad: int) -> ValueError:
        return ValueError(f"'time' must increase strictly within an episode: env {bad} went from {float(t0[bad])} s "
                          f"to {float(t1[bad])} s.")

    def _kernel_step(self, state: _SensorState, log_i: torch.Tensor, t1: torch.Tensor, width: int):
        """The numba step. Its few small per-env numbers (times, leak) are numpy arrays: at one 64x64 env the
        step's kernel takes ~20 us, and each torch op on a one-element tensor a few us more."""
        t0, t1 = state.t.numpy(), t1.numpy()
        dt = t1 - t0
        if (dt <= 0).any():
            raise self._time_error(t0, t1, int(np.flatnonzero(dt <= 0)[0]))
        values, offsets = self._run_kernel(log_i.contiguous().numpy(), state.last_log.numpy(), state.ref.numpy(),
                                           t0, dt, width)
        window = torch.from_numpy(np.stack([t0, t1], -1))
        state.t = window[:, 1].clone()
        return torch.from_numpy(values), torch.from_numpy(offsets), window

    def _run_kernel(self, log_i: np.ndarray, last_log: np.ndarray, ref: np.ndarray, t0: np.ndarray, dt: np.ndarray,
                    width: int) -> tuple[np.ndarray, np.ndarray]:
        """:func:`simulator_kernels.step` with this sensor's thresholds, leak and event budget (raised over it)."""
        n_env = log_i.shape[0]
        if self.leak_rate_hz > 0:  # as the torch path's float32 (rate * dt.float())
            leak = np.float32(self.leak_rate_hz) * dt.astype(np.float32)
        else:
            leak = np.zeros(n_env, np.float32)
        return self._budgeted(simulator_kernels.step(log_i, last_log, ref, self._kernel_thresholds(self._sensor), leak,
                                                     _LEVEL_TOL, t0, dt, width, self._budget(n_env)), n_env)

    def _budget(self, n_env: int) -> int:
        return self.max_events_per_step * n_env

    def _budgeted(self, result: tuple, n_env: int) -> tuple[np.ndarray, np.ndarray]:
        """A kernel's ``(values, offsets)``; its ``(events, None)`` over the budget raised as the budget's error."""
        values, offsets = result
        if offsets is None:
            raise self._over_budget(values, n_env)
        return values, offsets

    def _lean_step(self, td: TensorDictBase) -> tuple | None:
        """The numba backend's env step for the usual input: CPU frames of the size seen at reset, C-contiguous uint8
        or float32, grey or RGB, float64 times, the log response. The luminance + ``log_eps``, the step's times and,
        without a leak, the pixels to visit (those whose luminance changed or that emitted events in the last step:
        :func:`~evrl.transforms.simulator_kernels.select_active`) are one compiled pass, torch's log runs in place on
        those pixels, then the kernel at them: three calls where the general path makes ~20 torch and TensorDict
        calls of a few us each (at one 64x64 env, together as long as the kernel itself). Torch's log of a value does
        not depend on where it lies in a tensor (tested), so these are the same numbers. Returns None, having
        changed nothing, for any other input or one the general path refuses (which then raises its error); both
        give the same events bit for bit (tests/test_simulator.py).
        """
        pix_key, time_key = self.in_keys
        pixels, t = _get(td, pix_key), _get(td, time_key)
        if pixels is None or t is None:
            return None
        signature = (pixels.shape, pixels.dtype, pixels.is_cpu, pixels.requires_grad, t.shape, t.dtype, t.is_cpu,
                     t.requires_grad, td.batch_size)
        if self._lean_input is None or self._lean_input[0] != signature:
            self._lean_input = (signature, self._lean_layout(td, pixels, t))
        layout = self._lean_input[1]
        if layout is None or not pixels.is_contiguous():
            return None
        frame_shape, width, frame_kernel, leading = layout
        buf = self._lean
        if buf is None or not buf.of(self._state):
            buf = self._lean = _LeanBuffers(self._state)
        t0, dt = buf.t0, buf.dt
        n_env = t0.shape[0]
        window = np.empty((n_env, 2))
        active = self.leak_rate_hz == 0
        out, selection = buf.frame_out[buf.turn] if active else (buf.log_np, simulator_kernels.NO_SELECTION)
        n = frame_kernel(pixels.numpy().reshape(frame_shape), *leading, self._lean_eps, out, t0, t.numpy().reshape(-1),
                         dt, window, *selection)
        if n < 0:
            return None  # NaN or out of [0, 1], or a time that does not increase: the general path says which
        if active:
            if n:
                buf.log_prefix(n)
            values, offsets = self._budgeted(simulator_kernels.step_active(
                buf.active, buf.log_np, buf.env_start, buf.last_log_flat, buf.ref_flat, buf.quiet,
                self._kernel_thresholds(self._sensor), _LEVEL_TOL, t0, dt, window, width, self._budget(n_env)), n_env)
            buf.turn ^= 1  # this step's luminance is the next step's last (the pixels not visited kept theirs)
        else:
            buf.log.log_()
            values, offsets = self._run_kernel(buf.log_np.reshape(buf.last_log.shape), buf.last_log, buf.ref, t0, dt,
                                               width)
            t0[:] = window[:, 1]  # the sensor's time, in place
        if not td.batch_dims:
            window = window.reshape(2)  # numpy's reshape: a third of torch's cost
        return torch.from_numpy(values), torch.from_numpy(offsets), torch.from_numpy(window)

    def __getstate__(self):
        """A copy (``copy.deepcopy``, pickling: ``ParallelEnv``, cloned envs) leaves the lean step's numpy views
        behind: a copied view is an array of its own, no longer the copied state's memory, so the copy makes them
        again from its own state."""
        state = super().__getstate__()
        state["_lean"] = None
        return state

    def _lean_layout(self, td: TensorDictBase, pixels: torch.Tensor, t: torch.Tensor) -> tuple | None:
        """``(the frames' flat shape, width, frame kernel, its leading arguments)`` when the lean path takes frames
        and times shaped as these, else None."""
        if (not self._uses_kernel(pixels) or self.intensity_response != "log" or pixels.device.type != "cpu"
                or pixels.dtype not in (torch.uint8, torch.float32) or t.dtype != torch.float64
                or t.device.type != "cpu" or pixels.requires_grad or t.requires_grad or self._state is None):
            return None
        batch = tuple(td.batch_size)
        n_env, n_pix = self._state.last_log.shape
        frame = tuple(pixels.shape[len(batch):])
        rgb = len(frame) == 3
        if (tuple(pixels.shape[:len(batch)]) != batch or len(frame) not in (2, 3) or (rgb and frame[2] != 3)
                or frame[0] * frame[1] != n_pix or math.prod(batch) != n_env
                or tuple(t.shape) not in (batch, batch + (1,))):
            return None
        return ((-1, 3) if rgb else (-1,), frame[1], *simulator_kernels.frame_kernel(pixels.dtype == torch.uint8, rgb))

    def _kernel_thresholds(self, s: dict) -> np.ndarray:
        """The sensor's thresholds as the numba step takes them (:func:`simulator_kernels.thresholds`), made once
        per sensor draw (a restored checkpoint's draws are new tensors: they are made again)."""
        if self._flat is None or self._flat[0] is not s["c_on"]:
            self._flat = (s["c_on"], simulator_kernels.thresholds(s["c_on"], s["c_off"], s["inv_c_on"],
                                                                  s["neg_inv_c_off"]))
        return self._flat[1]

    def _refractory(self, state, pix, group, cnt, k, frac, t0, dt, env) -> torch.Tensor:
        """Keep the crossings that respect the refractory period; remember each pixel's last event time.

        Within one step the crossings of a pixel are evenly spaced in time, so after the first crossing
        allowed by the pixel's last event, every ``stride``-th one is kept (``stride = ceil(r / spacing)``).
        """
        t_k = t0[env] + frac * dt[env]
        n_groups = cnt.numel()
        ok = t_k >= state.last_event_t.reshape(-1)[pix] + self.refractory_s
        inf = torch.full((n_groups,), math.inf)
        k0 = inf.scatter_reduce(0, group[ok], k[ok], "amin", include_self=True)[group]
        first_t = inf.double().scatter_reduce(0, group, t_k, "amin", include_self=True)
        last_t = (-inf).double().scatter_reduce(0, group, t_k, "amax", include_self=True)
        spacing = ((last_t - first_t) / (cnt.double() - 1).clamp(min=1)).clamp(min=1e-12)
        stride = torch.where(cnt > 1, torch.ceil(self.refractory_s / spacing - 1e-9).clamp(min=1), 1.0)
        keep = ok & (torch.remainder(k - k0, stride[group].float()) == 0)
        state.last_event_t.reshape(-1).scatter_reduce_(0, pix[keep], t_k[keep], "amax", include_self=True)
        return keep

    def _add_noise(self, frac, code, n_env, n_pix, dt):
        g = self._generator
        parts = [(frac, code)]
        if self.shot_noise_rate_hz > 0:
            counts = torch.poisson((self.shot_noise_rate_hz * n_pix * dt).float(), generator=g)
            parts.append(random_events(counts, n_pix, g))
        hot = self._sensor["hot"]
        if self.hot_pixel_rate_hz > 0 and hot.numel() > 0:
            rates = (self.hot_pixel_rate_hz * dt.float())[:, None].expand(n_env, hot.numel()).contiguous()
            per_pixel = torch.poisson(rates, generator=g).to(torch.int64).reshape(-1)
            pix = hot.repeat(n_env).repeat_interleave(per_pixel)
            env = torch.arange(n_env).repeat_interleave(hot.numel()).repeat_interleave(per_pixel)
            f = torch.rand(env.numel(), generator=g, dtype=torch.float64)
            parts.append((f, event_code(env, pix, torch.randint(2, (env.numel(),), generator=g))))
        if len(parts) == 1:
            return frac, code
        return tuple(torch.cat(c) for c in zip(*parts))

    # ------------------------------------------------------------------ TorchRL hooks
    def _write(self, td: TensorDictBase, values, offsets, window) -> TensorDictBase:
        ev_key, win_key = self.out_keys
        if window.dim() != td.batch_dims + 1:  # [N, 2] from the step; [2] for an unbatched td
            window = window.reshape(*td.batch_size, 2)
        return ev.pack_into(td, ev_key, values, offsets, {win_key: window}, checked=True)  # its own table

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._state is None:
            raise RuntimeError("EventSimulator was stepped before any reset; call env.reset() first.")
        lean = self._lean_step(next_tensordict)
        if lean is not None:
            values, offsets, window = lean
        else:
            self._lean = None  # the general path moves the state: the lean step's memo of it no longer holds
            log_i, t1, width = self._frame(next_tensordict)
            if log_i.shape[0] != self._state.t.shape[0]:
                raise ValueError(
                    f"batch of {log_i.shape[0]} envs does not match the {self._state.t.shape[0]} envs seen at reset."
                )
            values, offsets, window = self._step_events(self._state, log_i, t1, width)
        # nn.Module's __setattr__ looks the name up among parameters, buffers and modules (~4 us, each step)
        object.__setattr__(self, "_last", (values, offsets, window))
        return self._write(next_tensordict, values, offsets, window)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._lean = None  # reset rows change the state in place: the lean step's memo of it no longer holds
        log_i, t, _ = self._frame(tensordict_reset)
        rows = reset_rows(tensordict, "_reset") if tensordict is not None else torch.ones(t.numel(), dtype=torch.bool)
        rows = rows.expand(t.numel()) if rows.numel() == 1 else rows
        fresh = self._initial_state(log_i, t)
        if self._state is None or self._state.t.shape != t.shape or rows.all():
            if not rows.all() and self._state is not None:
                raise ValueError(f"partial reset of {int(rows.sum())} rows but the batch changed to {t.numel()} envs.")
            self._state = fresh
            values, offsets = ev.empty(t.numel())
            window = torch.stack([t, t], -1)
        else:
            self._state.reset_rows(rows, fresh)
            values, offsets, window = self._last if self._last is not None else (*ev.empty(t.numel()), None)
            values, offsets = ev.select_segments(values, offsets, ~rows)
            if window is None:
                window = torch.stack([t, t], -1)
            window = torch.where(rows[:, None], torch.stack([t, t], -1), window)
        self._last = (values, offsets, window)
        return self._write(tensordict_reset, values, offsets, window)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline simulation of trajectories: batch ``[*B, T]``, the last batch dim is time.

        The first frame of each trajectory plays the reset frame (no events); step ``i`` holds the events
        between frames ``i - 1`` and ``i``, exactly as stepping an env through the same frames would.
        """
        if tensordict.batch_dims < 1:
            raise ValueError("forward() needs a trajectory with a time dimension: batch [T] or [*B, T].")
        n_t = tensordict.batch_size[-1]
        log_all, t_all, width = self._frame(tensordict)  # checks the whole trajectory up front
        log_all = log_all.reshape(-1, n_t, log_all.shape[-1])
        t_all = t_all.reshape(-1, n_t)
        state = None
        vals, offs, wins = [], [], []
        for i in range(n_t):
            log_i, t = log_all[:, i].contiguous(), t_all[:, i].contiguous()
            if state is None:
                state = self._initial_state(log_i, t)
                v, o = ev.empty(t.numel())
                w = torch.stack([t, t], -1)
            else:
                v, o, w = self._step_events(state, log_i, t, width)
            vals.append(v)
            offs.append(o)
            wins.append(w)
        values, offsets = ev.concat_segments(vals, offs)  # step-major: segment = i * N + n
        n_env = log_all.shape[0]
        perm = torch.arange(n_env * n_t).reshape(n_t, n_env).T.reshape(-1)  # -> n * T + i
        values, offsets = ev.permute_segments(values, offsets, perm)
        window = torch.stack(wins, 1)  # [N, T, 2]
        out = tensordict.copy()
        return self._write(out, values, offsets, window)

    def transform_observation_spec(self, observation_spec):
        ev_key, win_key = self.out_keys
        shape = observation_spec.shape
        observation_spec[ev_key] = Unbounded(shape=(*shape, -1, 4), dtype=torch.float32, device=observation_spec.device)
        observation_spec[win_key] = Unbounded(shape=(*shape, 2), dtype=torch.float64, device=observation_spec.device)
        return observation_spec
