"""EventContextNetwork: a PointNet-style per-event MLP, time code and symmetric max-pool to a context."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from evrl import events as ev
from evrl.modules.temporal import TemporalEmbedding
from evrl.transforms.frames import normalised_time

_MIN_ROWS = 16


class EventContextNetwork(nn.Module):
    """Per-event features of ``(x, y)`` or ``(x, y, p)``, plus the time code, max-pooled per window.

    Three dense layers (widths ``64 -> 128 -> 1024`` by default, ReLU between) map each event's
    coordinates (pixel centres normalised by the sensor size to (-1, 1)) to a feature; the :class:`TemporalEmbedding` of its
    normalised time is added to the last layer's output, a ReLU follows, and the max over each window's
    events gives the context. Features are non-negative, so an empty window's context is 0, the identity of
    that max: no special case, no NaN. The max is permutation invariant, associative and commutative, which
    :class:`StreamingContext` uses to fold events in chunk by chunk.

    No batch normalisation: the context of a window must not depend on the other windows of a batch (the
    paper's code used BatchNorm and had to treat training and control differently).

    Args:
        sensor_size: ``(width, height)`` used to normalise coordinates.
        use_polarity: include ``p`` as an input feature (BRP-full) or not (BRP-xy).
        widths: the three layer widths; the last is the context size.
        use_time: add the temporal embedding (the paper's design; off for ablations).
        chunk_size: events per chunk in the ragged path: bounds memory (``chunk_size * widths[-1]`` floats) and
            keeps the per-event features in cache (2048 events x 1024 channels: 8 MB).

    Examples:
        >>> import torch
        >>> from evrl.modules import EventContextNetwork
        >>> ecn = EventContextNetwork((64, 64), use_polarity=True)
        >>> table = torch.tensor([[3.0, 4.0, 0.5, 1.0], [10.0, 2.0, 1.0, -1.0]])
        >>> ctx = ecn.forward_ragged(table, torch.tensor([0, 2, 2]), torch.tensor([[0.0, 1.0], [1.0, 2.0]]))
        >>> ctx.shape, bool(ctx[1].eq(0).all())  # the second window is empty: zero context
        (torch.Size([2, 1024]), True)
    """

    def __init__(self, sensor_size: tuple[int, int], use_polarity: bool = True,
                 widths: Sequence[int] = (64, 128, 1024), use_time: bool = True, chunk_size: int = 2048):
        super().__init__()
        if len(widths) != 3 or any(int(w) < 1 for w in widths):
            raise ValueError(f"widths must be three positive layer sizes, got {tuple(widths)}.")
        if widths[-1] % 2:
            raise ValueError(f"the context size widths[-1] must be even (time code), got {widths[-1]}.")
        w, h = (int(s) for s in sensor_size)
        if w < 1 or h < 1:
            raise ValueError(f"sensor_size must be (width, height) with positive entries, got {tuple(sensor_size)}.")
        self.sensor_size = (w, h)
        self.use_polarity, self.use_time = bool(use_polarity), bool(use_time)
        self.chunk_size = int(chunk_size)
        n_in = 3 if use_polarity else 2
        self.mlp = nn.Sequential(nn.Linear(n_in, widths[0]), nn.ReLU(), nn.Linear(widths[0], widths[1]), nn.ReLU(),
                                 nn.Linear(widths[1], widths[2]))
        self.time_code = TemporalEmbedding(widths[2])
        # pixel centres map to (-1, 1): x' = (2 x + 1) / W - 1; polarity stays +-1
        self.register_buffer("scale", torch.tensor([2.0 / w, 2.0 / h, 1.0][:n_in]), persistent=False)
        self.register_buffer("shift", torch.tensor([1.0 - 1.0 / w, 1.0 - 1.0 / h, 0.0][:n_in]), persistent=False)
        self.out_features = int(widths[2])

    def event_features(self, values: torch.Tensor, t_norm: torch.Tensor, relu: bool = True) -> torch.Tensor:
        """Per-event features ``[E, C]`` from the table ``[E, 4]`` and normalised times ``[E]``.

        ``relu=False`` returns them before the final ReLU: the max-pool starts from 0, so
        ``max(0, max_e h_e) = max_e relu(h_e)`` and the pool applies the ReLU for free.
        """
        cols = [ev.X, ev.Y, ev.P] if self.use_polarity else [ev.X, ev.Y]
        x = values[:, cols] * self.scale - self.shift
        e = x.shape[0]
        if e < _MIN_ROWS:  # BLAS takes other kernels for very few rows; pad so every event's feature is
            x = torch.cat([x, x.new_zeros(_MIN_ROWS - e, x.shape[1])])  # computed the same way in any chunk
            t_norm = torch.cat([t_norm, t_norm.new_zeros(_MIN_ROWS - e)])
        last = self.mlp[-1]
        h = self.mlp[:-1](x)
        if self.use_time:  # the time code (plus the bias) is the addend of the last layer's matmul: one pass
            h = torch.addmm(self.time_code(t_norm).add_(last.bias), h, last.weight.t())
        else:
            h = last(h)
        h = h[:e]
        return torch.relu(h) if relu else h

    def forward_ragged(self, values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        """Contexts ``[N, C]`` of the ``N`` segments of a CSR table; ``window`` ``[N, 2]`` normalises time."""
        n = offsets.numel() - 1
        if window.shape != (n, 2):
            raise ValueError(f"window must be [{n}, 2] (t_start, t_end per segment), got {tuple(window.shape)}.")
        t_norm = normalised_time(values, offsets, window.to(torch.float64))
        seg = ev.segment_ids(offsets)
        if not (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())):
            return self._pool(values, t_norm, seg, n)[0]
        # Training: the max passes gradient only to the events that attain it ("winners"). Find them without
        # autograd, then run the differentiable pass on the winners alone: the same context and the same
        # gradients as the dense pass, at a fraction of its backward cost.
        with torch.no_grad():
            out, feats = self._pool(values, t_norm, seg, n, keep=True)
            winners = torch.cat([(f == out[seg[s:s + f.shape[0]]]).any(1) for s, f in feats]) if feats else \
                torch.zeros(0, dtype=torch.bool)
        idx = torch.nonzero(winners).squeeze(1)
        return self._pool(values[idx], t_norm[idx], seg[idx], n)[0]

    def _pool(self, values, t_norm, seg, n, keep: bool = False):
        """Chunked segment max of the event features; ``keep`` also returns the chunks' features."""
        out = values.new_zeros(n, self.out_features)
        kept = []
        for s in range(0, values.shape[0], self.chunk_size):  # a loop over chunks, not events
            feats = self.event_features(values[s:s + self.chunk_size], t_norm[s:s + self.chunk_size], relu=False)
            idx = seg[s:s + self.chunk_size, None].expand_as(feats)
            out = out.scatter_reduce(0, idx, feats, "amax", include_self=True)  # from 0: the final ReLU
            if keep:
                kept.append((s, feats))
        return out, kept

    def forward_padded(self, xytp: torch.Tensor, count: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        """Contexts ``[B, C]`` of padded events ``[B, N, 4]`` with valid counts ``[B]`` and windows ``[B, 2]``."""
        b, n = xytp.shape[:2]
        mask = torch.arange(n, device=xytp.device) < count[:, None]
        w = window.to(torch.float32)
        span = (w[:, 1] - w[:, 0]).clamp(min=1e-12)
        t_norm = ((xytp[..., ev.T] - w[:, :1]) / span[:, None]).clamp(0, 1)
        feats = self.event_features(xytp.reshape(b * n, 4), t_norm.reshape(-1)).reshape(b, n, -1)
        return (feats * mask[..., None]).amax(1) if n else xytp.new_zeros(b, self.out_features)

    def forward(self, events: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        """Contexts from the TensorDict carrier (nested ``[B, j, 4]`` or dense ``[E, 4]`` for one window)."""
        values, offsets = ev.to_csr(events)
        out = self.forward_ragged(values, offsets, window.reshape(-1, 2))
        return out if events.is_nested else out[0]


class StreamingContext:
    """A running context of ``num_windows`` windows, updated with chunks of events as they arrive.

    ``update`` folds a chunk in with an elementwise max, so after all chunks (in any order, in any
    split) :attr:`context` equals the one-shot :meth:`EventContextNetwork.forward_ragged` result exactly.

    Examples:
        >>> import torch
        >>> from evrl.modules import EventContextNetwork, StreamingContext
        >>> ecn = EventContextNetwork((32, 32), widths=(8, 8, 16))
        >>> table = torch.tensor([[1.0, 2.0, 0.1, 1.0], [5.0, 6.0, 0.7, -1.0], [7.0, 0.0, 0.9, 1.0]])
        >>> window = torch.tensor([[0.0, 1.0]])
        >>> stream = StreamingContext(ecn, window)
        >>> stream.update(table[:1], torch.tensor([0, 1])).update(table[1:], torch.tensor([0, 2]))
        ... # doctest: +ELLIPSIS
        <evrl.modules.context.StreamingContext object at ...>
        >>> torch.equal(stream.context, ecn.forward_ragged(table, torch.tensor([0, 3]), window))
        True
    """

    def __init__(self, network: EventContextNetwork, window: torch.Tensor):
        self.network = network
        self.window = window.reshape(-1, 2)
        self.context = torch.zeros(self.window.shape[0], network.out_features,
                                   device=window.device, dtype=torch.float32)

    @torch.no_grad()
    def update(self, values: torch.Tensor, offsets: torch.Tensor) -> StreamingContext:
        """Fold in a chunk: ``offsets`` ``[N + 1]`` assigns the chunk's events to the ``N`` windows."""
        self.context = torch.maximum(self.context, self.network.forward_ragged(values, offsets, self.window))
        return self

    def reset(self, rows: torch.Tensor | None = None) -> None:
        """Zero the context of all windows, or of the masked ones (a new window starts)."""
        if rows is None:
            self.context.zero_()
        else:
            self.context[rows] = 0.0
