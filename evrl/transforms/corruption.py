"""Sensor corruptions for robustness studies: dead pixels and background-activity noise."""
from __future__ import annotations

import logging

import torch
from tensordict import TensorDictBase

from evrl import events as ev
from evrl.transforms._base import EventTransform
from evrl.transforms._common import (
    _ENV_SHIFT,
    assemble,
    check_positive,
    make_generator,
    random_events,
    reset_rows,
    sensor_size_from_parent,
)

log = logging.getLogger(__name__)


class PixelDropout(EventTransform):
    """Dead pixels: a per-env set of pixels that never fire, drawn afresh at every reset (or every step).

    ``p=0.5`` kills exactly ``round(0.5 * H * W)`` pixels of each env. ``redraw="episode"`` (default) fixes the
    mask for the whole episode, as a sensor's dead pixels are; offline, each trajectory of a ``[*B, T]`` batch
    gets its own mask. ``redraw="step"`` draws a new mask at every step (offline: for every step of a
    trajectory), as the paper's code did for its "induced sparsity" (it then indexed the mask ``x * y``, a bug
    not reproduced here): a per-step mask thins the stream without leaving pixels permanently blind.

    Args:
        p: fraction of dead pixels, in [0, 1].
        sensor_size: ``(width, height)``; read from the parent env's ``"pixels"`` spec when omitted.
        seed: seeds the masks.
        redraw: ``"episode"`` or ``"step"``: when a new mask is drawn.
        in_keys / out_keys: the events key (default ``"events"``, rewritten in place).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from evrl.events import from_csr
        >>> from evrl.transforms import PixelDropout
        >>> xs = torch.arange(16.0)
        >>> table = torch.stack([xs % 4, xs // 4, xs * 1e-3, torch.ones(16)], -1)  # one event per pixel
        >>> td = TensorDict(events=from_csr(table, torch.tensor([0, 16])), batch_size=[1])
        >>> PixelDropout(p=0.25, sensor_size=(4, 4), seed=0)(td)["events"].offsets().tolist()
        [0, 12]
    """

    def __init__(self, p: float, sensor_size: tuple[int, int] | None = None, seed: int | None = None,
                 in_keys=("events",), out_keys=None, redraw: str = "episode"):
        super().__init__(in_keys, out_keys or in_keys)
        self.p = check_positive("p", p)
        if self.p > 1:
            raise ValueError(f"p must be a fraction of pixels in [0, 1], got {p}.")
        if redraw not in ("episode", "step"):
            raise ValueError(f"redraw must be 'episode' or 'step', got {redraw!r}.")
        self.redraw = redraw
        self.sensor_size = sensor_size
        self._generator = make_generator(seed)
        self.dead: torch.Tensor | None = None  # [N, H * W] bool, True = dead

    def draw_masks(self, num: int) -> torch.Tensor:
        """``num`` fresh dead-pixel masks ``[num, H * W]`` with exactly ``round(p * H * W)`` dead pixels each."""
        w, h = sensor_size_from_parent(self, self.sensor_size)
        n_dead = int(round(self.p * w * h))
        ranks = torch.rand(num, w * h, generator=self._generator).argsort(-1).argsort(-1)
        return ranks < n_dead

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = tensordict_reset.batch_size.numel()
        rows = reset_rows(tensordict) if tensordict is not None else torch.ones(n, dtype=torch.bool)
        if self.dead is None or self.dead.shape[0] != n:
            self.dead = self.draw_masks(n)
        elif rows.any():
            self.dead[rows] = self.draw_masks(int(rows.sum()))
        return self._transform_events(tensordict_reset, None)

    def _transform_events(self, td: TensorDictBase, traj_len: int | None) -> TensorDictBase:
        values, offsets = self.read_events(td)
        n_seg = offsets.numel() - 1
        if self.redraw == "step":  # every step (segment) its own mask, online and offline
            dead, env = self.draw_masks(n_seg), ev.segment_ids(offsets)
        elif traj_len is None:
            if self.dead is None:
                raise RuntimeError("PixelDropout was stepped before any reset; call env.reset() first.")
            dead, env = self.dead, ev.segment_ids(offsets)
        else:  # offline: one mask per trajectory
            dead, env = self.draw_masks(max(n_seg // traj_len, 1)), ev.segment_ids(offsets) // traj_len
        w, h = sensor_size_from_parent(self, self.sensor_size)
        x, y = values[:, ev.X].long(), values[:, ev.Y].long()
        if values.shape[0] and (x.min() < 0 or y.min() < 0 or x.max() >= w or y.max() >= h):
            raise ValueError(f"events fall outside the {w}x{h} sensor: x in [{int(x.min())}, {int(x.max())}], "
                             f"y in [{int(y.min())}, {int(y.max())}].")
        keep = ~dead[env, y * w + x]
        return self.write_events(td, *ev.filter_events(values, offsets, keep))


class BackgroundActivity(EventTransform):
    """Background-activity noise: events at uniformly random pixels and times inside each step's window.

    Each pixel fires noise events as a Poisson process of ``rate_hz`` (both polarities together, each with
    probability 1/2); the noise is merged into the stream in time order. Reads ``"event_window"`` for the
    window of each step, so a reset step (a window of length 0) gets no noise.

    Args:
        rate_hz: noise rate per pixel, in events per second.
        sensor_size: ``(width, height)``; read from the parent env's ``"pixels"`` spec when omitted.
        seed: seeds the noise: env (or offline trajectory) ``i`` draws from its own stream, seeded ``seed + i``.
        in_keys: ``(events_key, window_key)``; out_keys: the events key.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from evrl.events import empty, from_csr
        >>> from evrl.transforms import BackgroundActivity
        >>> td = TensorDict(events=from_csr(*empty(1)), event_window=torch.tensor([[0.0, 1.0]]), batch_size=[1])
        >>> out = BackgroundActivity(rate_hz=2.0, sensor_size=(64, 64), seed=0)(td)
        >>> 7000 < out["events"].values().shape[0] < 9400  # about 2 Hz * 4096 pixels * 1 s
        True
    """

    def __init__(self, rate_hz: float, sensor_size: tuple[int, int] | None = None, seed: int | None = None,
                 in_keys=("events", "event_window"), out_keys=None):
        super().__init__(in_keys, out_keys or in_keys[:1])
        self.rate_hz = check_positive("rate_hz", rate_hz)
        self.sensor_size = sensor_size
        # one random stream per env (online) or trajectory (offline), seeded seed + i: what env i gets never
        # depends on what the other envs did (a partial reset of env 0 leaves env 1's noise as it was)
        self._base_seed = make_generator(seed).initial_seed()
        self._streams: list[torch.Generator] = []

    def stream(self, i: int) -> torch.Generator:
        """The random stream of env (or trajectory) ``i``."""
        while len(self._streams) <= i:
            self._streams.append(make_generator(self._base_seed + len(self._streams)))
        return self._streams[i]

    def _transform_events(self, td: TensorDictBase, traj_len: int | None) -> TensorDictBase:
        values, offsets = self.read_events(td)
        window = self.read_window(td, self.in_keys[1])
        if self.silent:
            return td
        w, h = sensor_size_from_parent(self, self.sensor_size)
        t0, dt = window[:, 0], window[:, 1] - window[:, 0]
        if not bool(torch.isfinite(dt).all()) or bool((dt < 0).any()):
            raise ValueError(f"BackgroundActivity needs finite windows with t_end >= t_start; "
                             f"{int((~torch.isfinite(dt) | (dt < 0)).sum())} windows are not.")
        rows = traj_len or 1  # windows per stream: one env step online, a trajectory's T steps offline
        active = self.active_pixels(values, offsets, w, h)
        fracs, codes = [], []
        for i in range(-(-dt.numel() // rows)):
            g, first = self.stream(i), i * rows
            counts = self.noise_counts(dt[first:first + rows], None if active is None else active[first:first + rows],
                                       w * h, g)
            frac, code = random_events(counts, w * h, g)
            fracs.append(frac)
            codes.append(code + (first << _ENV_SHIFT))  # rows of this stream -> rows of the batch
        noise_values, noise_offsets = assemble(torch.cat(fracs), torch.cat(codes), t0, dt, w)
        return self.write_events(td, *ev.merge(values, offsets, noise_values, noise_offsets))

    @property
    def silent(self) -> bool:
        """Whether this noise adds nothing (a zero rate)."""
        return self.rate_hz == 0

    def active_pixels(self, values: torch.Tensor, offsets: torch.Tensor, w: int, h: int) -> torch.Tensor | None:
        """Distinct pixels with an event, per window (what :class:`ActivityScaledNoise` scales by); None here."""
        return None

    def noise_counts(self, dt: torch.Tensor, active: torch.Tensor | None, pixels: int,
                     g: torch.Generator) -> torch.Tensor:
        """Noise events per window: Poisson with mean ``rate_hz * pixels * dt``."""
        return torch.poisson((self.rate_hz * pixels * dt).float(), generator=g)


class ActivityScaledNoise(BackgroundActivity):
    """The paper code's background noise: at each step every pixel fires with probability
    ``level * active / pixels``, ``active`` the number of pixels with an event in that step.

    The expected noise is ``level`` events per active pixel per step, whatever the step's length: it scales with
    the scene's activity (a static scene gets none), unlike :class:`BackgroundActivity`'s rate per pixel and
    second, a sensor's dark current. Counts are binomial over the pixels; a probability over 1
    (``level * active > pixels``) saturates at every pixel firing, and the steps where that happened are counted
    in ``saturated_steps`` and logged. Noise events get uniform times in the step's window and random polarity.

    Args:
        level: expected noise events per active pixel per step (``noise`` in the paper's code), ``>= 0``.
        sensor_size, seed, in_keys, out_keys: as :class:`BackgroundActivity`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from evrl.events import from_csr
        >>> from evrl.transforms import ActivityScaledNoise
        >>> table = torch.tensor([[0.0, 0.0, 0.1, 1.0], [1.0, 0.0, 0.2, 1.0], [1.0, 0.0, 0.3, -1.0]])
        >>> td = TensorDict(events=from_csr(table, torch.tensor([0, 3, 3])), batch_size=[2],
        ...                 event_window=torch.tensor([[0.0, 1.0], [1.0, 2.0]]))
        >>> out = ActivityScaledNoise(level=0.5, sensor_size=(64, 64), seed=0)(td)["events"]
        >>> out.offsets().diff().tolist()[1]  # the window without events gets no noise
        0
    """

    def __init__(self, level: float, sensor_size: tuple[int, int] | None = None, seed: int | None = None,
                 in_keys=("events", "event_window"), out_keys=None):
        if not level >= 0:
            raise ValueError(f"level must be >= 0 (noise events per active pixel per step), got {level!r}.")
        super().__init__(0.0, sensor_size, seed, in_keys, out_keys)  # no Poisson rate: noise_counts is its own
        self.level = float(level)
        self.saturated_steps = 0

    @property
    def silent(self) -> bool:
        return self.level == 0

    def active_pixels(self, values, offsets, w, h):
        seg = ev.segment_ids(offsets)
        code = seg * (w * h) + values[:, ev.Y].long() * w + values[:, ev.X].long()
        return torch.bincount(torch.unique(code) // (w * h), minlength=offsets.numel() - 1)

    def noise_counts(self, dt, active, pixels, g):
        prob = self.level * active.double() / pixels
        over = int((prob > 1).sum())
        if over:
            self.saturated_steps += over
            log.warning("ActivityScaledNoise(level=%g): %d step(s) asked for more noise than pixels (every pixel "
                        "fired); %d so far", self.level, over, self.saturated_steps)
        return torch.binomial(torch.full_like(prob, float(pixels)), prob.clamp(max=1.0), generator=g)
