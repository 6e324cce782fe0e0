"""EventsToFrame: fixed-size event images (EIP input, eVAE targets) from ragged events."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import Bounded, Unbounded

from evrl import events as ev
from evrl.transforms._base import EventTransform
from evrl.transforms._common import check_positive, sensor_size_from_parent

MODES = ("count", "polarity", "time_weighted", "recency", "time_surface", "voxel_grid")


def normalised_time(values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """``(t - t_start) / (t_end - t_start)`` per event, so the window end maps to 1 (0 for empty windows)."""
    seg = ev.segment_ids(offsets)
    window = window.float().double()  # event times are float32: compare on the same grid (the end maps to 1)
    t0, t1 = window[seg, 0], window[seg, 1]
    span = (t1 - t0).clamp(min=1e-12)
    return ((values[:, ev.T].double() - t0) / span).clamp(0.0, 1.0).float()


def check_event_contents(values: torch.Tensor, seg: torch.Tensor, window: torch.Tensor) -> None:
    """Refuse (``ValueError``, counting the bad events) what no image can represent honestly: non-finite values
    or windows, non-integer pixel coordinates, polarities other than +-1, reversed windows, and times outside
    their step's window (beyond float32 rounding of the times)."""
    if not bool(torch.isfinite(window).all()):
        raise ValueError(f"event_window must be finite; {int((~torch.isfinite(window)).any(-1).sum())} windows "
                         f"are NaN or infinite.")
    if window.numel() and bool((window[:, 1] < window[:, 0]).any()):
        raise ValueError(f"event_window must have t_end >= t_start; {int((window[:, 1] < window[:, 0]).sum())} "
                         f"windows are reversed.")
    ev.check_values(values)
    if not values.shape[0]:
        return
    t = values[:, ev.T].double()
    w = window.double()[seg]
    tol = 1e-6 * w.abs().amax(-1).clamp(min=1.0)  # event times are float32, windows float64
    out = (t < w[:, 0] - tol) | (t > w[:, 1] + tol)
    if bool(out.any()):
        raise ValueError(f"event times must lie in their step's event_window; {int(out.sum())} events do not "
                         f"(e.g. t={float(t[out][0])} outside {w[out][0].tolist()}).")


def gaussian_blur(image: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """``image`` ``[..., H, W]`` convolved with a normalised Gaussian of ``sigma_px`` pixels (truncated at 3 sigma),
    zero outside the sensor (no events fall there); ``sigma_px=0`` returns ``image`` itself.

    A short window's event image is a sparse draw from the scene's event rate: which pixels of an edge fire in
    one control period is noise that no code of the scene predicts. Blurred, it estimates that rate (the density
    of events near each pixel), the part of the image the scene does decide.

    Examples:
        >>> import torch
        >>> from evrl.transforms.frames import gaussian_blur
        >>> img = torch.zeros(1, 1, 9, 9)
        >>> img[..., 4, 4] = 1.0
        >>> out = gaussian_blur(img, 1.0)
        >>> round(float(out.sum()), 4), bool(out[..., 4, 4] == out.max())  # mass kept away from the border
        (1.0, True)
    """
    if not sigma_px >= 0 or sigma_px == float("inf"):
        raise ValueError(f"sigma_px must be a finite number >= 0, got {sigma_px!r}.")
    if image.dim() < 2:
        raise ValueError(f"image must be [..., H, W], got shape {tuple(image.shape)}.")
    if sigma_px == 0:
        return image
    radius = max(1, int(math.ceil(3 * sigma_px)))
    taps = torch.arange(-radius, radius + 1, dtype=torch.float64)
    kernel = torch.exp(-taps.pow(2) / (2 * sigma_px**2))
    kernel = (kernel / kernel.sum()).to(image.dtype)
    h, w = image.shape[-2:]
    flat = image.reshape(-1, 1, h, w)
    flat = F.conv2d(flat, kernel.view(1, 1, 1, -1), padding=(0, radius))  # along x, then along y
    flat = F.conv2d(flat, kernel.view(1, 1, -1, 1), padding=(radius, 0))
    return flat.reshape(image.shape)


def event_frame(
    values: torch.Tensor,
    offsets: torch.Tensor,
    window: torch.Tensor,
    width: int,
    height: int,
    mode: str = "time_weighted",
    num_bins: int = 5,
    tau_s: float | None = None,
) -> torch.Tensor:
    """Event images ``[N, C, H, W]`` of the ``N`` segments (see :class:`EventsToFrame` for the modes)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}.")
    n = offsets.numel() - 1
    p_count = width * height
    seg = ev.segment_ids(offsets)
    check_event_contents(values, seg, window)
    x, y = values[:, ev.X].long(), values[:, ev.Y].long()
    if values.shape[0] and (x.min() < 0 or y.min() < 0 or x.max() >= width or y.max() >= height):
        raise ValueError(
            f"events fall outside the {width}x{height} sensor: x in [{int(x.min())}, {int(x.max())}], "
            f"y in [{int(y.min())}, {int(y.max())}]."
        )
    pol = values[:, ev.P]
    on = pol > 0
    pix = seg * p_count + y * width + x
    if mode == "count":
        out = torch.zeros(n * 2 * p_count)
        idx = seg * 2 * p_count + (~on).long() * p_count + y * width + x
        out.index_add_(0, idx, torch.ones_like(pol))
        return out.reshape(n, 2, height, width)
    if mode == "polarity":
        out = torch.zeros(n * p_count).index_add_(0, pix, pol).clamp_(-1, 1)
        return out.reshape(n, 1, height, width)
    tn = normalised_time(values, offsets, window)
    if mode in ("time_weighted", "recency"):
        # the latest event of each pixel: the largest t (the table need not be sorted), ties: the last in the table
        t = values[:, ev.T]
        t_max = torch.full((n * p_count,), -torch.inf).scatter_reduce_(0, pix, t, "amax", include_self=True)
        newest = t == t_max[pix]
        latest = torch.full((n * p_count,), -1, dtype=torch.int64)
        latest.scatter_reduce_(0, pix[newest], torch.nonzero(newest).squeeze(1), "amax", include_self=True)
        hit = latest >= 0
        out = torch.zeros(n * p_count)
        sign = pol[latest[hit]] if mode == "time_weighted" else 1.0
        out[hit] = sign * tn[latest[hit]]
        return out.reshape(n, 1, height, width)
    if mode == "time_surface":
        span = (window[:, 1] - window[:, 0]).float()
        tau = torch.full_like(span, float(tau_s)) if tau_s is not None else span
        age = (1.0 - tn) * span[seg]  # seconds before the window end
        surf = torch.exp(-age / tau[seg].clamp(min=1e-12))
        idx = seg * 2 * p_count + (~on).long() * p_count + y * width + x
        out = torch.zeros(n * 2 * p_count).scatter_reduce_(0, idx, surf, "amax", include_self=True)
        return out.reshape(n, 2, height, width)
    # voxel_grid: signed, bilinear in time over num_bins bins
    pos = tn * (num_bins - 1)
    lo = pos.floor().long().clamp(max=num_bins - 1)
    hi = (lo + 1).clamp(max=num_bins - 1)
    w_hi = pos - lo.float()
    out = torch.zeros(n * num_bins * p_count)
    base = seg * num_bins * p_count + y * width + x
    out.index_add_(0, base + lo * p_count, pol * (1 - w_hi))
    out.index_add_(0, base + hi * p_count, pol * w_hi)
    return out.reshape(n, num_bins, height, width)


class EventsToFrame(EventTransform):
    """Renders each step's events into a fixed-size image ``[*B, C, H, W]`` (float32).

    Modes (``tn`` is the time normalised over the step's window, window end = 1; "the latest event" of a pixel
    is the one with the largest ``t``, ties broken by table order, so the table need not be sorted):

    * ``"count"``: ``C = 2``, events per pixel, channel 0 ON and channel 1 OFF;
    * ``"polarity"``: ``C = 1``, signed sum of polarities clipped to [-1, 1];
    * ``"time_weighted"``: ``C = 1``, ``p * tn`` of the latest event at each pixel, in [-1, 1] (the eVAE
      target: recent events weigh most, the sign carries polarity);
    * ``"recency"``: ``C = 1``, ``tn`` of the latest event, in [0, 1] (the unsigned target of BRP-xy);
    * ``"time_surface"``: ``C = 2`` (ON, OFF), ``exp(-(t_end - t_last) / tau)`` of the latest event, in [0, 1];
    * ``"voxel_grid"``: ``C = num_bins``, polarities spread bilinearly over time bins (signed).

    Args:
        mode: one of the modes above.
        sensor_size: ``(width, height)``; read from the parent env's ``"pixels"`` spec when omitted.
        num_bins: time bins of ``"voxel_grid"``.
        tau_s: decay constant of ``"time_surface"`` in seconds (default: the window length).
        in_keys: ``(events_key, window_key)``; out_keys: the image key (default ``"event_frame"``).

    Events are checked first (:func:`check_event_contents`): a NaN or infinite value, a non-integer ``x``/``y``, a
    polarity other than +-1, a reversed or non-finite window, or a time outside its step's window is a
    ``ValueError`` that counts the events concerned, never a NaN or silently clamped image.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from evrl.events import from_csr
        >>> from evrl.transforms import EventsToFrame
        >>> table = torch.tensor([[1.0, 0.0, 0.5, 1.0], [1.0, 0.0, 1.0, -1.0]])  # two events at x=1, y=0
        >>> td = TensorDict(events=from_csr(table, torch.tensor([0, 2])), event_window=torch.tensor([[0.0, 1.0]]),
        ...                 batch_size=[1])
        >>> EventsToFrame("count", sensor_size=(2, 1))(td)["event_frame"].tolist()
        [[[[0.0, 1.0]], [[0.0, 1.0]]]]
        >>> EventsToFrame("time_weighted", sensor_size=(2, 1))(td)["event_frame"].tolist()  # latest wins
        [[[[0.0, -1.0]]]]
    """

    def __init__(self, mode: str = "time_weighted", sensor_size: tuple[int, int] | None = None, num_bins: int = 5,
                 tau_s: float | None = None, in_keys=("events", "event_window"), out_keys=("event_frame",)):
        super().__init__(in_keys, out_keys)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}.")
        if int(num_bins) < 1:
            raise ValueError(f"num_bins must be a positive integer, got {num_bins}.")
        self.mode, self.num_bins = mode, int(num_bins)
        self.tau_s = None if tau_s is None else check_positive("tau_s", tau_s, allow_zero=False)
        self.sensor_size = sensor_size

    @property
    def channels(self) -> int:
        return {"count": 2, "polarity": 1, "time_weighted": 1, "recency": 1, "time_surface": 2}.get(self.mode, self.num_bins)

    def _transform_events(self, td: TensorDictBase, traj_len: int | None) -> TensorDictBase:
        values, offsets = self.read_events(td)
        window = self.read_window(td, self.in_keys[1])
        w, h = sensor_size_from_parent(self, self.sensor_size)
        img = event_frame(values, offsets, window, w, h, self.mode, self.num_bins, self.tau_s)
        td.set(self.out_keys[0], img.reshape(*td.batch_size, self.channels, h, w))
        return td

    def transform_observation_spec(self, observation_spec):
        w, h = sensor_size_from_parent(self, self.sensor_size)
        shape = (*observation_spec.shape, self.channels, h, w)
        dev = observation_spec.device
        if self.mode in ("polarity", "time_weighted"):
            spec = Bounded(-1.0, 1.0, shape=shape, dtype=torch.float32, device=dev)
        elif self.mode in ("time_surface", "recency"):
            spec = Bounded(0.0, 1.0, shape=shape, dtype=torch.float32, device=dev)
        else:
            spec = Unbounded(shape=shape, dtype=torch.float32, device=dev)
        observation_spec[self.out_keys[0]] = spec
        return observation_spec
