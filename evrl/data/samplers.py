"""Window samplers for eVAE training: fixed-count and fixed-time windows, batched ragged, with targets."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from evrl import events as ev
from evrl.data.dataset import EventDataset
from evrl.transforms.frames import event_frame


class _WindowSampler:
    """Shared set-up: events ordered by (episode, time) so that windows are contiguous index ranges."""

    def __init__(self, dataset: EventDataset, batch_size: int, target_mode: str, seed: int | None):
        if len(dataset) == 0 or dataset.num_events == 0:
            raise ValueError(f"the dataset at {dataset.path} holds no events; collect some first.")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}.")
        self.dataset, self.batch_size, self.target_mode = dataset, int(batch_size), target_mode
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        events, steps = dataset.tensordict()
        self.episode = torch.repeat_interleave(steps["episode"].clone(), steps["count"])
        key = (self.episode << 40) | events["t"].clone()
        self.order = None if bool((key.diff() >= 0).all()) else torch.argsort(key, stable=True)
        self.key = key if self.order is None else key[self.order]
        self.episode = self.episode if self.order is None else self.episode[self.order]

    def _gather(self, start: torch.Tensor, count: torch.Tensor, window_us: torch.Tensor) -> TensorDict:
        """The windows' events with times from each window's start (exact on any clock: the stored int64
        microseconds minus the start), windows ``[0, length]`` s, and ``"time_origin"``: their starts (s)."""
        offsets = ev.counts_to_offsets(count)
        flat = torch.repeat_interleave(start - offsets[:-1], count) + torch.arange(int(offsets[-1]))
        if self.order is not None:
            flat = self.order[flat]
        origin = window_us[:, 0]
        values = self.dataset.gather(flat, torch.repeat_interleave(origin, count))
        window = (window_us - origin[:, None]).double() * 1e-6
        w, h = self.dataset.sensor_size
        target = event_frame(values, offsets, window, w, h, self.target_mode)
        return TensorDict(events=ev.from_csr(values, offsets), event_window=window, target=target,
                          time_origin=origin.double() * 1e-6, batch_size=[offsets.numel() - 1])

    def __iter__(self):
        while True:
            yield self.sample()

    def sample(self) -> TensorDict:
        raise NotImplementedError


class FixedCountWindows(_WindowSampler):
    """Windows of ``num_events`` consecutive events of one episode from a random start (the paper's
    training batches: 50 windows of 2000 events). The window runs from its first to its last event, so
    the normalised time of the newest event is 1.

    Returns TensorDicts ``[batch_size]`` with ``"events"`` (nested; times from the window's start),
    ``"event_window"`` (``[0, length]`` s), ``"time_origin"`` (the window's start on the dataset's clock, s) and
    ``"target"`` (the :func:`~evrl.transforms.frames.event_frame` of ``target_mode``).

    Examples:
        >>> import tempfile, torch
        >>> from evrl.data import EventDataset, FixedCountWindows
        >>> ds = EventDataset.create(tempfile.mkdtemp(), sensor_size=(8, 8))
        >>> t = torch.arange(100.0) * 1e-3
        >>> table = torch.stack([t * 0 + 1, t * 0 + 2, t, torch.ones(100)], -1)
        >>> ds.append(table, torch.tensor([0, 50, 100]), torch.tensor([[0.0, 0.05], [0.05, 0.1]]), episode=0)
        >>> batch = FixedCountWindows(ds, num_events=20, batch_size=4, seed=0).sample()
        >>> batch["events"].offsets().tolist(), batch["target"].shape
        ([0, 20, 40, 60, 80], torch.Size([4, 1, 8, 8]))
    """

    def __init__(self, dataset: EventDataset, num_events: int = 2000, batch_size: int = 50,
                 target_mode: str = "time_weighted", seed: int | None = 0):
        super().__init__(dataset, batch_size, target_mode, seed)
        self.num_events = int(num_events)
        e = self.key.numel()
        if not 1 <= self.num_events <= e:
            raise ValueError(f"num_events must lie in [1, {e}] (events in the dataset), got {num_events}.")
        same = self.episode[: e - self.num_events + 1] == self.episode[self.num_events - 1:]
        self.valid_starts = torch.nonzero(same).squeeze(1)
        if self.valid_starts.numel() == 0:
            raise ValueError(f"no episode holds {self.num_events} events; lower num_events.")

    def sample(self) -> TensorDict:
        pick = torch.randint(self.valid_starts.numel(), (self.batch_size,), generator=self.generator)
        start = self.valid_starts[pick]
        count = torch.full((self.batch_size,), self.num_events, dtype=torch.int64)
        ends = self.key[torch.stack([start, start + self.num_events - 1], -1)]  # [batch, 2]: the first, last event
        return self._gather(start, count, ends & ((1 << 40) - 1))  # their times (us): the key's low 40 bits


class FixedTimeWindows(_WindowSampler):
    """Windows of ``duration_s`` seconds ending at a random step's end, with all events of that episode in
    them (so a window can hold 0 events). Same output as :class:`FixedCountWindows`.

    ``duration_s`` may be a range ``(shortest, longest)``: each window then draws its own duration, uniform in
    log-duration (so each octave of control rates gets as many windows): one eVAE for policies at 45-400 Hz
    trains on ``(1 / 400, 1 / 45)``.

    Examples:
        >>> import tempfile, torch
        >>> from evrl.data import EventDataset, FixedTimeWindows
        >>> ds = EventDataset.create(tempfile.mkdtemp(), sensor_size=(8, 8))
        >>> t = torch.arange(100.0) * 1e-3
        >>> table = torch.stack([t * 0 + 1, t * 0 + 2, t, torch.ones(100)], -1)
        >>> ds.append(table, torch.tensor([0, 50, 100]), torch.tensor([[0.0, 0.05], [0.05, 0.1]]), episode=0)
        >>> batch = FixedTimeWindows(ds, (0.0025, 0.0222), batch_size=64, seed=0).sample()
        >>> lengths = batch["event_window"][:, 1]
        >>> bool((lengths >= 0.0025 - 1e-6).all() and (lengths <= 0.0222 + 1e-6).all())
        True
    """

    def __init__(self, dataset: EventDataset, duration_s: float | tuple[float, float], batch_size: int = 50,
                 target_mode: str = "time_weighted", seed: int | None = 0):
        super().__init__(dataset, batch_size, target_mode, seed)
        span = tuple(duration_s) if isinstance(duration_s, (tuple, list)) else (duration_s, duration_s)
        if len(span) != 2 or not 0 < span[0] <= span[1]:
            raise ValueError(f"duration_s must be a positive duration or a range (shortest, longest) with "
                             f"0 < shortest <= longest, got {duration_s!r}.")
        self.duration_us = (int(round(span[0] * 1e6)), int(round(span[1] * 1e6)))
        if self.duration_us[0] < 1:
            raise ValueError(f"duration_s must be at least 1 us (the dataset's clock), got {duration_s!r}.")
        _, steps = dataset.tensordict()
        self.step_episode, self.step_end = steps["episode"].clone(), steps["window"][:, 1].clone()

    def _durations(self) -> torch.Tensor:
        """Each window's duration in us: the one duration, or log-uniform over the range."""
        short, long = self.duration_us
        if short == long:
            return torch.full((self.batch_size,), short, dtype=torch.int64)
        u = torch.rand(self.batch_size, generator=self.generator, dtype=torch.float64)
        return torch.exp(math.log(short) + u * (math.log(long) - math.log(short))).round().long()

    def sample(self) -> TensorDict:
        s = torch.randint(self.step_end.numel(), (self.batch_size,), generator=self.generator)
        ep, t_end = self.step_episode[s], self.step_end[s]
        t_start = (t_end - self._durations()).clamp(min=0)
        lo = torch.searchsorted(self.key, (ep << 40) | t_start)
        hi = torch.searchsorted(self.key, (ep << 40) | t_end, right=True)
        return self._gather(lo, hi - lo, torch.stack([t_start, t_end], -1))
