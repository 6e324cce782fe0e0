"""Ragged event batches: the layout every evrl part reads and writes.

Events of a batch of envs (or of the steps of a trajectory) are a flat CSR table: ``values`` ``[E, 4]``
float32 with columns ``(x, y, t, p)`` and ``offsets`` ``[N + 1]`` int64, segment ``i`` holding the
events ``values[offsets[i]:offsets[i + 1]]`` sorted by ``t``. ``x`` is the column, ``y`` the row,
``t`` seconds since episode start, ``p`` in ``{-1, +1}``.

Inside a TensorDict the table is carried as

* a jagged nested tensor ``[B, j, 4]`` for a batch of one dimension (built zero-copy);
* a dense ``[E, 4]`` tensor for an unbatched TensorDict (one env, one window);
* a lazy stack over the leading dims for batches of two or more dims (``td[b]["events"]`` is ragged).

:func:`to_padded` / :func:`from_padded` give the fixed-capacity export that every TorchRL path accepts,
and :func:`to_numpy` / :func:`from_numpy` speak tonic's structured dtype.
"""
from __future__ import annotations

from collections.abc import Sequence

import logging

import numpy as np
import torch
from tensordict import TensorDict

X, Y, T, P = 0, 1, 2, 3
log = logging.getLogger(__name__)
NUM_COLUMNS = 4

#: tonic's structured dtype for events (time in microseconds, polarity as bool: True = ON).
NUMPY_DTYPE = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])
# the same with signed integer polarity (-1 / +1), for tools that read p as a sign
NUMPY_DTYPE_INT_POLARITY = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])


def _check_csr(values: torch.Tensor, offsets: torch.Tensor) -> None:
    if values.ndim != 2 or values.shape[-1] != NUM_COLUMNS:
        raise ValueError(
            f"values must have shape [E, {NUM_COLUMNS}] (columns x, y, t, p), got shape {tuple(values.shape)}."
        )
    if offsets.ndim != 1 or offsets.dtype != torch.int64 or offsets.numel() < 1:
        raise ValueError(
            f"offsets must be a 1-d int64 tensor [N + 1], got shape {tuple(offsets.shape)} and dtype {offsets.dtype}."
        )
    if offsets.numel() > 1 and bool((offsets.diff() < 0).any()):
        raise ValueError(f"offsets must be non-decreasing (segment i holds events offsets[i]:offsets[i + 1]); "
                         f"{int((offsets.diff() < 0).sum())} decrease.")
    if int(offsets[0]) != 0 or int(offsets[-1]) != values.shape[0]:
        raise ValueError(
            f"offsets must start at 0 and end at the number of events ({values.shape[0]}), "
            f"got {int(offsets[0])} ... {int(offsets[-1])}."
        )


def counts_to_offsets(counts: torch.Tensor) -> torch.Tensor:
    """Turn per-segment event counts ``[N]`` into CSR offsets ``[N + 1]``."""
    offsets = torch.zeros(counts.numel() + 1, dtype=torch.int64, device=counts.device)
    torch.cumsum(counts.reshape(-1), 0, out=offsets[1:])
    return offsets


def segment_ids(offsets: torch.Tensor) -> torch.Tensor:
    """The segment index of every event, ``[E]`` int64."""
    counts = offsets.diff()
    return torch.repeat_interleave(torch.arange(counts.numel(), device=offsets.device), counts)


def empty(num_segments: int, device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """An empty table with ``num_segments`` segments."""
    return (
        torch.zeros(0, NUM_COLUMNS, dtype=torch.float32, device=device),
        torch.zeros(num_segments + 1, dtype=torch.int64, device=device),
    )


def from_csr(values: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Build the jagged nested tensor ``[N, j, 4]`` that views ``values`` (no copy).

    Examples:
        >>> import torch
        >>> from evrl.events import from_csr, to_csr
        >>> nt = from_csr(torch.zeros(5, 4), torch.tensor([0, 2, 2, 5]))
        >>> nt.shape[0], to_csr(nt)[1].tolist()
        (3, [0, 2, 2, 5])
    """
    _check_csr(values, offsets)
    return _jagged(values, offsets)


def _jagged_direct():
    """torch's jagged ``NestedTensor`` class when constructing it directly gives what ``nested_tensor_from_jagged``
    gives (checked once on a small table), else ``None``.

    ``nested_tensor_from_jagged`` builds a view through the dispatcher (~170 us on this CPU, torch 2.13: the
    simulator's largest cost after its kernel in a batched env step); the class's constructor builds the same
    tensor over the same ``values`` and ``offsets`` in ~35 us. It is torch's internal API, so it is used only where
    it is shown equal here, and only for tables that need no autograd (a view keeps the graph to ``values``).
    The check also shows the tensor keeping its table as the attributes ``_values`` and ``_offsets``, which
    :func:`to_csr` then reads (``values()`` and ``offsets()`` each dispatch through the subclass: ~30 us a call)."""
    try:
        from torch.nested._internal.nested_tensor import NestedTensor
        values, offsets = torch.arange(12.0).reshape(3, 4), torch.tensor([0, 1, 1, 3])
        ref, fast = torch.nested.nested_tensor_from_jagged(values, offsets), NestedTensor(values, offsets)
        same = (type(fast) is type(ref) and fast.layout == ref.layout and fast.shape[0] == ref.shape[0]
                and fast.dim() == ref.dim() and fast.values().data_ptr() == values.data_ptr()
                and fast.offsets() is offsets and fast._values is values and fast._offsets is offsets
                and fast._lengths is None
                and fast._ragged_idx == ref._ragged_idx and fast.stride()[1:] == ref.stride()[1:]
                and all(torch.equal(a, b) for a, b in zip(fast.unbind(), ref.unbind())))
    except Exception as err:  # a torch without the class, or one whose constructor changed
        log.debug("nested tensors through nested_tensor_from_jagged: %s", err)
        return None
    return NestedTensor if same else None


_NESTED_TENSOR = _jagged_direct()


def _jagged(values: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """The jagged nested tensor ``[N, j, 4]`` over ``values`` and ``offsets`` (checked by the caller)."""
    if _NESTED_TENSOR is None or values.requires_grad:
        return torch.nested.nested_tensor_from_jagged(values, offsets)
    return _NESTED_TENSOR(values, offsets)


def to_csr(events: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(values, offsets)`` of a carrier: a jagged nested tensor ``[N, j, 4]`` or a dense ``[E, 4]``."""
    if type(events) is _NESTED_TENSOR and events._lengths is None and events._ragged_idx == 1:  # no dispatch
        offsets = events._offsets
        return events._values, offsets if offsets.dtype == torch.int64 else offsets.to(torch.int64)
    if events.is_nested:
        offsets = events.offsets()
        return events.values(), offsets.to(torch.int64)
    if events.ndim != 2 or events.shape[-1] != NUM_COLUMNS:
        raise ValueError(
            f"events must be a nested tensor [N, j, 4] or a dense tensor [E, 4], got shape {tuple(events.shape)}."
        )
    return events, torch.tensor([0, events.shape[0]], dtype=torch.int64, device=events.device)


def pack(values: torch.Tensor, offsets: torch.Tensor, batch_shape: Sequence[int], checked: bool = False
         ) -> torch.Tensor:
    """The TensorDict carrier for a batch of shape ``batch_shape`` (0 or 1 dims; see :func:`pack_into`).

    ``checked=True``: the caller built ``(values, offsets)`` itself and vouches for the CSR layout (a transform's
    own output); its checks are skipped. Anything read from a user is checked."""
    batch_shape = tuple(batch_shape)
    if not checked:
        _check_csr(values, offsets)
    n = offsets.numel() - 1
    if len(batch_shape) == 0:
        if n != 1:
            raise ValueError(f"an unbatched carrier needs exactly one segment, got {n}.")
        return values
    if len(batch_shape) == 1:
        if n != batch_shape[0]:
            raise ValueError(f"batch_shape {batch_shape} does not match the {n} segments of offsets.")
        return _jagged(values, offsets) if checked else from_csr(values, offsets)
    raise ValueError(
        f"a single tensor cannot carry ragged events for batch_shape {batch_shape} (2 or more dims); "
        "use evrl.events.pack_into, which builds a lazy stack, or export padded events (PadEvents)."
    )


def pack_into(td, key, values: torch.Tensor, offsets: torch.Tensor, extra: dict | None = None,
              checked: bool = False):
    """Write ragged events (one segment per batch element, row-major) and ``extra`` tensors into ``td``.

    ``checked``: as in :func:`pack` (a transform packing the table it built).

    For batches of two or more dims the result is a ``LazyStackedTensorDict`` over the first dim (returned;
    ``td`` itself is not modified then). For 0- or 1-dim batches ``td`` is updated in place and returned.
    """
    extra = extra or {}
    if td.batch_dims <= 1:
        put = _put_checked if checked and _takes_validated(td) else _put
        put(td, key, pack(values, offsets, td.batch_size, checked))
        for k, v in extra.items():
            put(td, k, v)
        return td
    from tensordict import LazyStackedTensorDict

    n0 = td.batch_size[0]
    per = offsets.numel() - 1
    if per % n0:
        raise ValueError(f"{per} segments do not split over the first batch dim of size {n0}.")
    per //= n0
    parts = []
    for i, sub in enumerate(td.unbind(0)):
        sub_off = offsets[i * per : (i + 1) * per + 1]
        sub_vals = values[int(sub_off[0]) : int(sub_off[-1])]
        sub_extra = {k: v[i] for k, v in extra.items()}
        parts.append(pack_into(sub.copy(), key, sub_vals, sub_off - sub_off[0], sub_extra, checked))
    return LazyStackedTensorDict(*parts, stack_dim=0)


def _put(td, key, value: torch.Tensor) -> None:
    td.set(key, value)


def _takes_validated(td) -> bool:
    """Whether ``td`` takes a value its maker shaped to the batch as it is: a plain unlocked CPU TensorDict with no
    device of its own (it casts nothing, so its check would be of the shape only)."""
    return type(td) is TensorDict and td.device is None and not td.is_locked


def _put_checked(td, key, value: torch.Tensor) -> None:
    """``td.set(key, value)`` for a value its maker shaped to the batch (a transform's own carrier and window) into
    a TensorDict that :func:`_takes_validated`. TensorDict's check of a nested tensor's shape costs ~20 us a call;
    such a TensorDict takes the value through the method TorchRL's own step bookkeeping uses for that
    (``_set_str``, validated)."""
    if isinstance(key, str):
        td._set_str(key, value, inplace=False, validated=True)
    else:
        td.set(key, value)


def unpack_from(td, key) -> tuple[torch.Tensor, torch.Tensor]:
    """``(values, offsets)`` of the ragged events under ``key``, one segment per batch element (row-major)."""
    if td.batch_dims <= 1:
        return to_csr(td.get(key))
    vals, offs = zip(*(unpack_from(sub, key) for sub in td.unbind(0)))
    return concat_segments(list(vals), list(offs))


def concat_segments(values: list[torch.Tensor], offsets: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Chain tables one after the other (their segments follow each other)."""
    shift = 0
    out = []
    for i, (v, o) in enumerate(zip(values, offsets)):
        out.append((o if i == 0 else o[1:]) + shift)
        shift += v.shape[0]
    return torch.cat(values), torch.cat(out)


def sort_segments(values: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort events by time inside each segment (stable: ties keep their order)."""
    if values.shape[0] == 0:
        return values, offsets
    seg = segment_ids(offsets)
    order = torch.argsort(values[:, T].double(), stable=True)
    order = order[torch.argsort(seg[order], stable=True)]
    return values[order], offsets


def filter_events(values: torch.Tensor, offsets: torch.Tensor, keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep the events where ``keep`` ``[E]`` (bool) is true; segments and time order are kept."""
    if keep.shape != values.shape[:1] or keep.dtype != torch.bool:
        raise ValueError(f"keep must be a bool tensor of shape [{values.shape[0]}], got {tuple(keep.shape)} {keep.dtype}.")
    seg = segment_ids(offsets)
    counts = torch.bincount(seg[keep], minlength=offsets.numel() - 1)
    return values[keep], counts_to_offsets(counts)


def select_segments(values: torch.Tensor, offsets: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep whole segments where ``rows`` ``[N]`` is true; the other segments become empty."""
    keep = rows.to(torch.bool)[segment_ids(offsets)]
    return filter_events(values, offsets, keep)


def merge(
    a_values: torch.Tensor, a_offsets: torch.Tensor, b_values: torch.Tensor, b_offsets: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge two tables segment by segment, keeping each segment sorted by time (``a`` first on ties)."""
    if a_offsets.numel() != b_offsets.numel():
        raise ValueError(f"cannot merge {a_offsets.numel() - 1} segments with {b_offsets.numel() - 1} segments.")
    values = torch.cat([a_values, b_values])
    seg = torch.cat([segment_ids(a_offsets), segment_ids(b_offsets)])
    order = torch.argsort(values[:, T].double(), stable=True)
    order = order[torch.argsort(seg[order], stable=True)]
    return values[order], a_offsets + b_offsets


def to_padded(
    values: torch.Tensor, offsets: torch.Tensor, capacity: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fixed-capacity export: ``(xytp [N, capacity, 4], count [N], overflow [N])``.

    The first ``capacity`` events of each segment (the earliest) are kept; ``overflow`` counts the ones
    that did not fit, so nothing is dropped silently. Unused slots are zero.
    """
    if capacity < 1:
        raise ValueError(f"capacity must be a positive number of events, got {capacity}.")
    n = offsets.numel() - 1
    counts = offsets.diff()
    seg = segment_ids(offsets)
    rank = torch.arange(values.shape[0], device=values.device) - offsets[:-1][seg]
    fits = rank < capacity
    out = torch.zeros(n, capacity, NUM_COLUMNS, dtype=values.dtype, device=values.device)
    out[seg[fits], rank[fits]] = values[fits]
    kept = counts.clamp(max=capacity)
    return out, kept, counts - kept


def from_padded(xytp: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`to_padded` (over any leading batch shape, flattened row-major)."""
    if xytp.shape[-1] != NUM_COLUMNS or xytp.shape[:-2] != count.shape:
        raise ValueError(
            f"xytp must be [*B, N, 4] and count [*B]; got {tuple(xytp.shape)} and {tuple(count.shape)}."
        )
    flat = xytp.reshape(-1, *xytp.shape[-2:])
    cnt = count.reshape(-1).to(torch.int64)
    if (cnt < 0).any() or (cnt > flat.shape[1]).any():
        raise ValueError(f"count must lie in [0, {flat.shape[1]}], got values in [{int(cnt.min())}, {int(cnt.max())}].")
    mask = torch.arange(flat.shape[1], device=flat.device) < cnt[:, None]
    return flat[mask], counts_to_offsets(cnt)


def to_numpy(values: torch.Tensor, polarity: str = "bool") -> np.ndarray:
    """One table ``[E, 4]`` as a tonic structured array (``x, y`` int16, ``t`` int64 us, ``p``).

    ``polarity="bool"`` gives tonic's default dtype (``p`` bool, True = ON); ``"int"`` gives ``p`` int8 in
    {-1, +1} (tonic's ``ToVoxelGrid`` and other signed transforms lose polarity on bools). Values that the dtype
    cannot hold are refused, counted: non-finite values, ``x``/``y`` outside [0, 32767] or not integers, ``t``
    beyond int64 microseconds, polarities other than +-1.
    """
    if values.ndim != 2 or values.shape[-1] != NUM_COLUMNS:
        raise ValueError(f"values must be [E, 4], got shape {tuple(values.shape)}.")
    if polarity not in ("bool", "int"):
        raise ValueError(f"polarity must be 'bool' or 'int', got {polarity!r}.")
    v = values.detach().cpu().double().numpy()
    _check_table(v, "values")
    dtype = NUMPY_DTYPE if polarity == "bool" else NUMPY_DTYPE_INT_POLARITY
    out = np.empty(v.shape[0], dtype=dtype)
    out["x"] = v[:, X]
    out["y"] = v[:, Y]
    out["t"] = np.rint(v[:, T] * 1e6).astype(np.int64)
    out["p"] = v[:, P] > 0 if polarity == "bool" else v[:, P]
    return out


def check_values(values: torch.Tensor, name: str = "events") -> None:
    """Refuse, counting them, event rows that are no events: a NaN or infinite column, a non-integer ``x`` or
    ``y``, a polarity other than +-1 (``values`` ``[E, 4]``, torch or numpy)."""
    v = torch.as_tensor(values)
    if not v.shape[0]:
        return
    bad = ~torch.isfinite(v).all(-1)
    if bool(bad.any()):
        raise ValueError(f"{name} must be finite; {int(bad.sum())} events have a NaN or infinite x, y, t or p.")
    xy = v[:, [X, Y]]
    bad = (xy != xy.floor()).any(-1)
    if bool(bad.any()):
        raise ValueError(f"{name}: x and y must be integer pixel coordinates; {int(bad.sum())} events are not "
                         f"(e.g. {v[bad][0, :2].tolist()}).")
    bad = (v[:, P] != 1) & (v[:, P] != -1)
    if bool(bad.any()):
        raise ValueError(f"{name}: polarity must be +1 or -1; {int(bad.sum())} events have other values "
                         f"(e.g. {float(v[bad][0, P])}).")


def _check_table(v: np.ndarray, name: str) -> None:
    """Refuse event rows no tonic array (int16 x, y; int64 us t; p = +-1) can hold, counting them."""
    check_values(v, name)
    if not v.shape[0]:
        return
    xy = v[:, [X, Y]]
    bad = ((xy < 0) | (xy > np.iinfo(np.int16).max)).any(1)
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} events have x or y outside the int16 pixel range [0, 32767] "
                         f"(e.g. {v[bad][0, :2].tolist()}).")
    bad = np.abs(v[:, T]) * 1e6 >= 2.0 ** 63
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} events have |t| beyond int64 microseconds.")


FLOAT32_EXACT_US = 2 ** 24  # float32 seconds keep 1 us resolution (spacing <= 0.95 us) below 2^24 us (16.8 s)


def from_numpy(events: np.ndarray, origin_us: int = 0) -> torch.Tensor:
    """A structured array with fields ``x, y, t`` (us) and ``p`` (bool or {0, 1} or {-1, 1}) as ``[E, 4]``.

    Times become float32 seconds since ``origin_us`` (subtracted in int64, exactly): pass a recording's first
    timestamp (``events["t"][0]``) when its clock is absolute, or float32 rounds them (at 1e6 s every event
    of a 5 ms window gets the same time). Times more than 2^24 us (16.8 s) from the origin are coarser than
    1 us: a warning counts them. Negative or non-integer coordinates and non-finite times are refused, counted.

    Examples:
        >>> import numpy as np
        >>> from evrl import events as ev
        >>> rec = np.zeros(2, dtype=ev.NUMPY_DTYPE)
        >>> rec["t"] = [1_000_000_000_000, 1_000_000_000_001]  # 1e6 s after the camera's epoch, 1 us apart
        >>> table = ev.from_numpy(rec, origin_us=int(rec["t"][0]))
        >>> round(float(table[1, ev.T] - table[0, ev.T]) * 1e6, 3)
        1.0
    """
    names = events.dtype.names or ()
    missing = {"x", "y", "t", "p"} - set(names)
    if missing:
        raise ValueError(f"events must be a structured array with fields x, y, t, p; missing {sorted(missing)} in {names}.")
    if isinstance(origin_us, bool) or not isinstance(origin_us, (int, np.integer)):
        raise ValueError(f"origin_us must be an integer number of microseconds, got {origin_us!r}.")
    p = events["p"].astype(np.int64)
    if p.size and not np.isin(p, (-1, 0, 1)).all():
        raise ValueError(f"events['p'] must be bool, {{0, 1}} or {{-1, 1}}, got values {np.unique(p)[:5]}.")
    t = events["t"]
    rel = (t.astype(np.int64) - np.int64(origin_us)).astype(np.float64) if np.issubdtype(t.dtype, np.integer) \
        else t.astype(np.float64) - float(origin_us)
    out = np.empty((events.shape[0], NUM_COLUMNS), dtype=np.float64)
    out[:, X] = events["x"]
    out[:, Y] = events["y"]
    out[:, T] = rel * 1e-6
    out[:, P] = np.where(p > 0, 1.0, -1.0)
    _check_table(out, "events")
    coarse = int((np.abs(rel) >= FLOAT32_EXACT_US).sum())
    if coarse:
        log.warning("from_numpy: %d of %d events lie more than 2^24 us (16.8 s) from origin_us=%d: float32 keeps "
                    "their times to %.1f us only; pass origin_us near their times (e.g. a window's start).", coarse,
                    out.shape[0], origin_us, float(np.spacing(np.float32(np.abs(rel).max() * 1e-6))) * 1e6)
    return torch.from_numpy(out).float()


def permute_segments(values: torch.Tensor, offsets: torch.Tensor, perm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reorder whole segments: new segment ``i`` is old segment ``perm[i]``."""
    counts = offsets.diff()[perm]
    new_offsets = counts_to_offsets(counts)
    starts = offsets[:-1][perm]
    idx = torch.repeat_interleave(starts - new_offsets[:-1], counts) + torch.arange(values.shape[0], device=values.device)
    return values[idx], new_offsets
