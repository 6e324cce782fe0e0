"""EventDataset: an on-disk, memory-mapped event dataset in the CSR layout (append while collecting)."""
from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict

from evrl import events as ev
from evrl.checkpoints import atomic_write_bytes

# column name -> dtype on disk (events: flat, E rows; steps: one row per frame / env step)
EVENT_COLUMNS = {"x": np.int16, "y": np.int16, "t": np.int64, "p": np.int8}
STEP_COLUMNS = {"episode": np.int64, "window": np.int64}  # window: (t_start, t_end) in microseconds
STEP_WIDTH = {"episode": 1, "window": 2}  # values per step of each step column
LABEL_DTYPE = np.float32  # the optional "labels" step column: one float per name in meta["label_names"]


def _times_in_windows(t: np.ndarray, offsets: np.ndarray, window_us: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """Event times ``t`` (seconds, float64 copies of ``dtype`` values) as int64 microseconds, those on their step's
    window ends kept on them.

    An event exactly at its window's end can round 1 us past it: times are float32 (an ulp is 0.24 us at 4 s)
    and a window's end is rarely a whole microsecond (1 / 45 s is 22222.2 us); the stored event would then fall
    outside the window its step reports. An event past an end by no more than the two roundings and its time's own
    representation error explain is put on that end, where the unrounded values place it. Events further out are
    stored as given (a table whose windows do not bound its events: :func:`~evrl.transforms.frames.event_frame`
    refuses those, naming them).
    """
    t_us = np.rint(t * 1e6).astype(np.int64)
    if t.size == 0 or window_us.shape[0] == 0:
        return t_us
    step = np.repeat(np.arange(window_us.shape[0]), np.diff(offsets))
    lo, hi = window_us[step, 0], window_us[step, 1]
    eps = torch.finfo(dtype).eps if dtype.is_floating_point else 0.0
    slack = 1 + np.ceil(np.abs(t) * 1e6 * eps).astype(np.int64)  # both roundings, and the time's own
    past_end = (t_us > hi) & (t_us <= hi + slack)
    before_start = (t_us < lo) & (t_us >= lo - slack)
    t_us[past_end] = hi[past_end]
    t_us[before_start] = lo[before_start]
    return t_us


class EventDataset:
    """Events of many steps on disk: flat ``x, y`` (int16), ``t`` (int64 us since episode start), ``p`` (int8)
    plus per-step ``offsets`` (int64 ``[S + 1]``), ``episode`` id and ``window`` (us), and optionally per-step
    ``labels`` (float32, one column per name of ``label_names``: what the env knew at that step, e.g. the
    nearest obstacle's bearing, for probing what a representation encodes).

    Each column is a raw little-endian file appended to as steps arrive; ``meta.json`` records the sizes
    after every append, so a reader (or a crashed writer) reopens exactly the steps written so far. An append
    is committed by replacing ``meta.json`` atomically after its column bytes are on disk: a writer killed at
    any moment leaves the dataset as it was before that append (the next append writes over the bytes the
    killed one left behind; readers never index them), and a column shorter than ``meta.json`` says is an
    error naming the file.
    :meth:`tensordict` gives memory-mapped ``TensorDict`` views (no copy).

    Examples:
        >>> import tempfile, torch
        >>> from evrl.data import EventDataset
        >>> path = tempfile.mkdtemp()
        >>> ds = EventDataset.create(path, sensor_size=(64, 64))
        >>> table = torch.tensor([[1.0, 2.0, 0.001, 1.0], [3.0, 4.0, 0.004, -1.0]])
        >>> ds.append(table, torch.tensor([0, 1, 2]), torch.tensor([[0.0, 0.002], [0.002, 0.005]]), episode=0)
        >>> len(EventDataset(path)), EventDataset(path).num_events
        (2, 2)
        >>> EventDataset(path).step_events(1).tolist()
        [[3.0, 4.0, 0.004000000189989805, -1.0]]
    """

    def __init__(self, path: str | pathlib.Path):
        self.path = pathlib.Path(path)
        meta_file = self.path / "meta.json"
        if not meta_file.exists():
            raise FileNotFoundError(f"{self.path} is not an event dataset (no meta.json); create one with "
                                    "EventDataset.create(path, sensor_size).")
        try:
            self.meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{meta_file} is not valid JSON ({exc}); it was not written by this evrl's "
                             f"EventDataset (which replaces it atomically).") from exc
        self.sensor_size = tuple(self.meta["sensor_size"])
        self._cache: dict | None = None
        for name, size in self._committed_bytes().items():
            actual = (self.path / f"{name}.bin").stat().st_size
            if actual < size:
                raise ValueError(f"{self.path / f'{name}.bin'} holds {actual} bytes but meta.json commits {size}: "
                                 f"the dataset is truncated (a copy cut short?).")

    def _committed_bytes(self) -> dict[str, int]:
        """Each column file's size as of the last committed append."""
        e, s = int(self.meta["num_events"]), int(self.meta["num_steps"])
        sizes = {n: e * np.dtype(d).itemsize for n, d in EVENT_COLUMNS.items()}
        sizes.update({n: s * STEP_WIDTH[n] * np.dtype(d).itemsize for n, d in STEP_COLUMNS.items()})
        sizes["offsets"] = (s + 1) * np.dtype(np.int64).itemsize
        if self.label_names:
            sizes["labels"] = s * len(self.label_names) * np.dtype(LABEL_DTYPE).itemsize
        return sizes

    @property
    def label_names(self) -> list[str]:
        """The names of the per-step ``labels`` columns ([] when the dataset has none)."""
        return list(self.meta.get("label_names", []))

    @classmethod
    def create(cls, path: str | pathlib.Path, sensor_size: tuple[int, int], overwrite: bool = False,
               label_names: tuple[str, ...] | list[str] = (), **metadata) -> EventDataset:
        """A new, empty dataset at ``path`` (``overwrite`` to replace an existing one); ``label_names`` names the
        per-step float labels every :meth:`append` must then give."""
        path = pathlib.Path(path)
        label_names = [str(n) for n in label_names]
        if len(set(label_names)) != len(label_names):
            raise ValueError(f"label_names must be distinct, got {label_names}.")
        if (path / "meta.json").exists() and not overwrite:
            raise FileExistsError(f"an event dataset already exists at {path}; pass overwrite=True to replace it.")
        path.mkdir(parents=True, exist_ok=True)
        for name in [*EVENT_COLUMNS, *STEP_COLUMNS, "offsets", *(["labels"] if label_names else [])]:
            (path / f"{name}.bin").write_bytes(b"")
        with open(path / "offsets.bin", "ab") as f:
            f.write(np.zeros(1, dtype=np.int64).tobytes())
        meta = {"sensor_size": [int(s) for s in sensor_size], "num_events": 0, "num_steps": 0, "num_episodes": 0,
                "metadata": metadata, **({"label_names": label_names} if label_names else {})}
        atomic_write_bytes(json.dumps(meta, indent=1).encode(), path / "meta.json")
        return cls(path)

    def __len__(self) -> int:
        return int(self.meta["num_steps"])

    @property
    def num_events(self) -> int:
        return int(self.meta["num_events"])

    @property
    def num_episodes(self) -> int:
        return int(self.meta["num_episodes"])

    @property
    def disk_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.path.iterdir())

    def append(self, values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor, episode: int | torch.Tensor,
               origin_us: int = 0, labels: torch.Tensor | None = None):
        """Append the steps of a CSR table: ``offsets`` ``[S + 1]``, ``window`` ``[S, 2]`` (seconds), the
        episode id of each step (one int for all, or ``[S]``) and, when the dataset has ``label_names``, their
        ``labels`` ``[S, len(label_names)]``. Event times are stored in int64 microseconds:
        ``origin_us`` plus the (rounded) times and windows given, which are seconds since ``origin_us`` (a recording
        on an absolute clock: ``events.from_numpy(rec, origin_us=t0)``, then ``append(..., origin_us=t0)``)."""
        if isinstance(origin_us, bool) or not isinstance(origin_us, (int, np.integer)):
            raise ValueError(f"origin_us must be an integer number of microseconds, got {origin_us!r}.")
        ev._check_csr(values, offsets)
        s = offsets.numel() - 1
        if window.shape != (s, 2):
            raise ValueError(f"window must be [{s}, 2] (t_start, t_end in seconds), got {tuple(window.shape)}.")
        k = len(self.label_names)
        if k and (labels is None or tuple(labels.shape) != (s, k)):
            got = None if labels is None else tuple(labels.shape)
            raise ValueError(f"labels must be [{s}, {k}] (one per step and name of {self.label_names}), got {got}.")
        if not k and labels is not None:
            raise ValueError("labels were given but this dataset has no label_names; create it with label_names.")
        w, h = self.sensor_size
        v = values.detach().cpu().double().numpy()
        ev._check_table(v, "values")  # finite, integer pixels, polarity +-1, t within int64 microseconds
        if v.shape[0] and (v[:, 0].min() < 0 or v[:, 0].max() >= w or v[:, 1].min() < 0 or v[:, 1].max() >= h):
            raise ValueError(f"events fall outside the {w}x{h} sensor of this dataset.")
        episode = torch.as_tensor(episode, dtype=torch.int64).expand(s).numpy()
        origin = np.int64(origin_us)
        window_us = np.rint(window.detach().cpu().double().numpy() * 1e6).astype(np.int64)
        t_us = _times_in_windows(v[:, 2], offsets.cpu().numpy(), window_us, values.dtype)
        cols = {"x": v[:, 0], "y": v[:, 1], "t": t_us + origin, "p": v[:, 3]}
        steps = {"episode": episode, "window": window_us + origin}
        data = {**{n: cols[n].astype(d).tobytes() for n, d in EVENT_COLUMNS.items()},
                **{n: steps[n].astype(d).tobytes() for n, d in STEP_COLUMNS.items()},
                "offsets": (offsets[1:].cpu().numpy().astype(np.int64) + self.num_events).tobytes()}
        if k:
            data["labels"] = labels.detach().cpu().numpy().astype(LABEL_DTYPE).tobytes()
        # write each column at its committed end (over whatever a killed append left there), make it durable,
        # then commit the append by replacing meta.json
        for name, size in self._committed_bytes().items():
            with open(self.path / f"{name}.bin", "r+b") as f:
                f.truncate(size)
                f.seek(size)
                f.write(data[name])
                f.flush()
                os.fsync(f.fileno())
        meta = dict(self.meta, num_events=self.num_events + int(values.shape[0]), num_steps=len(self) + s)
        if s:
            meta["num_episodes"] = max(self.meta["num_episodes"], int(episode.max()) + 1)
        atomic_write_bytes(json.dumps(meta, indent=1).encode(), self.path / "meta.json")
        self.meta = meta
        self._cache = None

    def tensordict(self) -> tuple[TensorDict, TensorDict]:
        """Memory-mapped views: ``(events [E], steps [S])`` TensorDicts (``steps`` holds ``offsets[:-1]``,
        ``count``, ``episode``, ``window`` and, when the dataset has them, ``labels``)."""
        if self._cache is None:
            e, s = self.num_events, len(self)

            def col(name, dtype, shape):
                if not int(np.prod(shape)):
                    return torch.zeros(shape, dtype=torch.from_numpy(np.zeros(0, dtype)).dtype)
                return MemoryMappedTensor.from_filename(str(self.path / f"{name}.bin"),
                                                        dtype=torch.from_numpy(np.zeros(0, dtype)).dtype, shape=shape)

            events = TensorDict({n: col(n, d, (e,)) for n, d in EVENT_COLUMNS.items()}, batch_size=[e])
            offsets = col("offsets", np.int64, (s + 1,))
            steps = TensorDict({"episode": col("episode", np.int64, (s,)), "window": col("window", np.int64, (s, 2)),
                                "start": offsets[:-1], "count": offsets.diff()}, batch_size=[s])
            if self.label_names:
                steps["labels"] = col("labels", LABEL_DTYPE, (s, len(self.label_names)))
            self._cache = {"events": events, "steps": steps, "offsets": offsets}
        return self._cache["events"], self._cache["steps"]

    @property
    def offsets(self) -> torch.Tensor:
        self.tensordict()
        return self._cache["offsets"]

    def gather(self, index: torch.Tensor, origin_us: torch.Tensor | int = 0) -> torch.Tensor:
        """Events at flat indices ``index`` as a float32 table ``[len(index), 4]``, t in seconds since
        ``origin_us`` (one int, or one per event), subtracted from the stored int64 microseconds exactly: a
        recording on an absolute clock keeps its microseconds when the origin is near the events' times."""
        events, _ = self.tensordict()
        t = events["t"][index] - torch.as_tensor(origin_us, dtype=torch.int64)
        return torch.stack([events["x"][index].float(), events["y"][index].float(), (t.double() * 1e-6).float(),
                            events["p"][index].float()], -1)

    def step_events(self, i: int) -> torch.Tensor:
        """The events of step ``i`` as ``[E, 4]``."""
        if not 0 <= i < len(self):
            raise IndexError(f"step {i} out of range for a dataset of {len(self)} steps.")
        off = self.offsets
        return self.gather(torch.arange(int(off[i]), int(off[i + 1])))

    def steps(self, index: torch.Tensor, relative: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(values, offsets, window [S, 2] seconds)`` of the steps ``index``: their events as a CSR table.

        ``relative=True`` gives each step's times from its own window start (window ``[0, length]``), exact
        whatever the clock (the absolute start is ``tensordict()[1]["window"][index, 0]``, microseconds); the
        default keeps the stored clock, in float32 seconds (microsecond resolution up to 16.8 s)."""
        index = torch.as_tensor(index, dtype=torch.int64)
        _, steps = self.tensordict()
        start, count = steps["start"][index], steps["count"][index]
        offsets = ev.counts_to_offsets(count)
        flat = torch.repeat_interleave(start - offsets[:-1], count) + torch.arange(int(offsets[-1]))
        window_us = steps["window"][index]
        if not relative:
            return self.gather(flat), offsets, window_us.double() * 1e-6
        origin = window_us[:, :1]
        return (self.gather(flat, torch.repeat_interleave(origin[:, 0], count)), offsets,
                (window_us - origin).double() * 1e-6)
