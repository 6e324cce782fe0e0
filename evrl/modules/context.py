"""EventContextNetwork: a PointNet-style per-event MLP, time code and symmetric max-pool to a context."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from evrl import events as ev
from evrl.modules import context_kernels as kernels
from evrl.modules.temporal import TemporalEmbedding
from evrl.transforms._common import check_positive_int
from evrl.transforms.frames import normalised_time

_MIN_ROWS = 16
# The max_sum pool's window-by-code histogram is a dense matrix up to this many entries (64 MB in float32).
_DENSE_HISTOGRAM_NUMEL = 2 ** 24


BACKENDS = ("auto", "table", "dense")
TABLE_BYTES = 256 * 2 ** 20


class _WinnerEntries(torch.autograd.Function):
    """``row[v] = hidden[u[v]] . weight[c[v]] + bias[c[v]]`` for the winners ``v``, as a zero-valued forward
    (the values are the kernel's; only the gradient is wanted) and a backward that picks the cheaper of a
    sparse scatter (``V x hidden`` work) and two matmuls through a ``[U, C]`` gradient (the dense path's)."""

    SPARSE_FACTOR = 256  # a winner's scatter (gathers, products, index_add of 128-wide rows) costs about this
    # many [U, C] matmul elements (measured on 2 cores: sparse wins at 10k winners of ~5k codes, loses at 65k)

    @staticmethod
    def forward(ctx, hidden, weight, bias, unique_index, channel):
        ctx.save_for_backward(hidden, weight, unique_index, channel)
        return hidden.new_zeros(channel.shape[0])

    @staticmethod
    def backward(ctx, grad):
        hidden, weight, u, c = ctx.saved_tensors
        n_rows, n_channels = hidden.shape[0], weight.shape[0]
        if grad.numel() * _WinnerEntries.SPARSE_FACTOR < n_rows * n_channels:
            g = grad[:, None]
            d_hidden = hidden.new_zeros(hidden.shape).index_add_(0, u, g * weight[c])
            d_weight = weight.new_zeros(weight.shape).index_add_(0, c, g * hidden[u])
            d_bias = grad.new_zeros(n_channels).index_add_(0, c, grad)
        else:
            dense = grad.new_zeros(n_rows, n_channels).index_put_((u, c), grad, accumulate=True)
            d_hidden, d_weight, d_bias = dense @ weight, dense.t() @ hidden, dense.sum(0)
        return d_hidden, d_weight, d_bias, None, None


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

    Two exact ways compute the same contexts (``backend``):

    - ``"dense"`` (the reference): the MLP on every event, the time code added, a segment max.
    - ``"table"``: an event's input is discrete (``W x H [x 2]`` values), so the last layer's pre-activations are
      a table ``A[code]`` computed once per weight update (kept while the weights are unchanged: in inference,
      once) and gathered per event; on the CPU a fused kernel (:mod:`evrl.modules.context_kernels`) adds the
      time code and takes the max in one pass. In training the max's winners are found that way, and the
      gradient reaches the MLP through the winners alone, as in the dense pass (an exact tie, of probability 0
      for distinct events, gives all gradient to one event instead of sharing it). A sensor whose table would exceed ``table_bytes`` computes the rows of the codes a batch uses.
      The table path needs integer pixel coordinates inside the sensor and polarities of +-1 (else a
      ``ValueError`` says which events are not); ``"dense"`` takes any real coordinates.

    ``"auto"`` (default) is ``"table"``. The two agree within float32 rounding (see the tests: 1e-5 relative).

    Args:
        sensor_size: ``(width, height)`` used to normalise coordinates.
        use_polarity: include ``p`` as an input feature (BRP-full) or not (BRP-xy).
        widths: the three layer widths; the last is the context size.
        use_time: add the temporal embedding (the paper's design; off for ablations).
        chunk_size: events per chunk in the dense path: bounds memory (``chunk_size * widths[-1]`` floats) and
            keeps the per-event features in cache (2048 events x 1024 channels: 8 MB).
        backend: ``"auto"``, ``"table"`` or ``"dense"`` (see above).
        table_bytes: the largest table kept whole (bytes); larger sensors compute the rows a batch uses.

    Examples:
        >>> import torch
        >>> from evrl.modules import EventContextNetwork
        >>> ecn = EventContextNetwork((64, 64), use_polarity=True)
        >>> table = torch.tensor([[3.0, 4.0, 0.5, 1.0], [10.0, 2.0, 1.0, -1.0]])
        >>> ctx = ecn.forward_ragged(table, torch.tensor([0, 2, 2]), torch.tensor([[0.0, 1.0], [1.0, 2.0]]))
        >>> ctx.shape, bool(ctx[1].eq(0).all())  # the second window is empty: zero context
        (torch.Size([2, 1024]), True)
        >>> ecn.backend = "dense"  # the reference path gives the same contexts
        >>> torch.allclose(ecn.forward_ragged(table, torch.tensor([0, 2, 2]), torch.tensor([[0.0, 1.0], [1.0, 2.0]])),
        ...                ctx, rtol=1e-5, atol=1e-5)
        True
    """

    def __init__(self, sensor_size: tuple[int, int], use_polarity: bool = True,
                 widths: Sequence[int] = (64, 128, 1024), use_time: bool = True, chunk_size: int = 2048,
                 backend: str = "auto", table_bytes: int = TABLE_BYTES):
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
        self.chunk_size = check_positive_int("chunk_size", chunk_size)
        self.backend = backend
        self.table_bytes = int(table_bytes)
        n_in = 3 if use_polarity else 2
        self.mlp = nn.Sequential(nn.Linear(n_in, widths[0]), nn.ReLU(), nn.Linear(widths[0], widths[1]), nn.ReLU(),
                                 nn.Linear(widths[1], widths[2]))
        self.time_code = TemporalEmbedding(widths[2])
        # pixel centres map to (-1, 1): x' = (2 x + 1) / W - 1; polarity stays +-1
        self.register_buffer("scale", torch.tensor([2.0 / w, 2.0 / h, 1.0][:n_in]), persistent=False)
        self.register_buffer("shift", torch.tensor([1.0 - 1.0 / w, 1.0 - 1.0 / h, 0.0][:n_in]), persistent=False)
        self.out_features = int(widths[2])
        self.num_codes = w * h * (2 if use_polarity else 1)
        self._table: tuple[tuple, torch.Tensor] | None = None

    @property
    def backend(self) -> str:
        return self._backend

    @backend.setter
    def backend(self, value: str) -> None:
        if value not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {value!r}.")
        self._backend = value

    # ------------------------------------------------------------------ the reference (dense) path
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

    def forward_ragged(self, values: torch.Tensor, offsets: torch.Tensor, window: torch.Tensor,
                       with_sum: bool = False) -> torch.Tensor:
        """Contexts ``[N, C]`` of the ``N`` segments of a CSR table; ``window`` ``[N, 2]`` normalises time.

        ``with_sum``: ``[N, 2C]``, the max followed by :meth:`sum_ragged`'s sums (the events' codes found once; on
        the CPU, in inference both in one pass over the events' table rows,
        :func:`~evrl.modules.context_kernels.segment_max_sum`, in training both from one MLP pass over the batch's
        distinct codes)."""
        n = offsets.numel() - 1
        if window.shape != (n, 2):
            raise ValueError(f"window must be [{n}, 2] (t_start, t_end per segment), got {tuple(window.shape)}.")
        if with_sum:
            self._check_sum_defined()  # before any work
        training = self._training()
        if self.backend != "dense":
            return self._table_contexts(values, offsets, window, training, with_sum)
        if with_sum:
            return torch.cat([self.forward_ragged(values, offsets, window), self.sum_ragged(values, offsets)], -1)
        t_norm = normalised_time(values, offsets, window.to(torch.float64))
        seg = ev.segment_ids(offsets)
        if not training:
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

    # ------------------------------------------------------------------ the table path
    def codes(self, values: torch.Tensor) -> torch.Tensor:
        """The discrete input of each event, ``[E]`` int64: ``x + W (y + H [p > 0])``.

        Raises ``ValueError`` (counting them) for events no code holds: non-integer, non-finite or
        out-of-sensor coordinates, polarities other than +-1.
        """
        ev.check_values(values, "events")
        w, h = self.sensor_size
        x, y = values[:, ev.X], values[:, ev.Y]
        bad = (x < 0) | (x >= w) | (y < 0) | (y >= h)
        if bool(bad.any()):
            raise ValueError(f"events: {int(bad.sum())} events lie outside the sensor_size {self.sensor_size} "
                             f"(e.g. x, y = {values[bad][0, :2].tolist()}); pass events of this sensor.")
        code = x.long() + w * y.long()
        if self.use_polarity:
            code = code + (w * h) * (values[:, ev.P] > 0).long()
        return code

    def inputs(self, codes: torch.Tensor) -> torch.Tensor:
        """The MLP's inputs (normalised ``x, y[, p]``) of the codes ``[U]``: ``[U, 2 or 3]``."""
        w, h = self.sensor_size
        cols = [codes % w, (codes // w) % h]
        if self.use_polarity:
            cols.append(codes // (w * h) * 2 - 1)
        return torch.stack(cols, -1).to(self.scale.dtype) * self.scale - self.shift

    def rows(self, codes: torch.Tensor, layout: str = "natural") -> torch.Tensor:
        """The last layer's pre-activations (bias included, no time code) of the inputs ``codes`` ``[U]``.

        ``layout="split"`` orders the columns as the CPU kernel reads them (sin channels, then cos channels): the
        last layer's weight rows are permuted, not the output copied."""
        x = self.inputs(codes)
        u = x.shape[0]
        if u < _MIN_ROWS:  # as in event_features: the same BLAS kernel for any number of rows
            x = torch.cat([x, x.new_zeros(_MIN_ROWS - u, x.shape[1])])
        if layout == "natural":
            return self.mlp(x)[:u]
        last = self.mlp[-1]
        perm = kernels.split_pairs(torch.arange(self.out_features, device=x.device))
        return torch.nn.functional.linear(self.mlp[:-1](x), last.weight[perm], last.bias[perm])[:u]

    def _weights_key(self) -> tuple:
        return (self.scale.device, *((p.data_ptr(), p._version) for p in self.mlp.parameters()))

    def table(self, layout: str = "natural") -> torch.Tensor:
        """The whole table ``[num_codes, C]``, kept until a weight changes (call it to build it ahead of time).

        ``layout="split"`` gives its columns as the CPU kernel reads them (sin channels, then cos channels);
        ``layout="relu"`` the natural table after the final ReLU (the per-event features without time code)."""
        key = self._weights_key()
        if self._table is None or self._table[0] != key:
            self._table = (key, {})
        cache = self._table[1]
        if layout == "relu" and layout not in cache:
            cache[layout] = torch.relu(self.table("natural")).contiguous()
        elif layout not in cache:
            with torch.no_grad():
                cache[layout] = torch.cat([self.rows(c, layout) for c in
                                           torch.arange(self.num_codes, device=self.scale.device).split(8192)])
        return cache[layout]

    def _lookup(self, codes: torch.Tensor, layout: str, training: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``(table, rows)`` with ``table[rows[e]]`` the pre-activation of event ``e`` (no autograd).

        The whole table when it fits ``table_bytes`` and is kept (inference) or worth building (more codes in use
        than not); else the rows of the codes this batch uses (in training the weights change every step)."""
        fits = self.num_codes * self.out_features * 4 <= self.table_bytes
        kept = self._table is not None and self._table[0] == self._weights_key() and layout in self._table[1]
        if fits and (kept or not training):
            return self.table(layout), codes
        unique, inverse = torch.unique(codes, return_inverse=True)
        if fits and unique.numel() * 4 > self.num_codes * 3:  # most codes in use: the whole table costs as much
            return self.table(layout), codes
        with torch.no_grad():
            return self.rows(unique, layout), inverse

    def _table_contexts(self, values, offsets, window, training: bool, with_sum: bool = False) -> torch.Tensor:
        n, c = offsets.numel() - 1, self.out_features
        if values.device.type != "cpu":
            codes = self.codes(values)
            t_norm = normalised_time(values, offsets, window.to(torch.float64))
            table, rows = self._lookup(codes, "natural", training)
            out = self._table_contexts_torch(table, rows, codes, offsets, t_norm, training)
        else:
            k = kernels
            offsets = offsets.to(torch.int64)
            codes, t_norm, bad = k.prepare(values, offsets, window, self.sensor_size, self.use_polarity)
            if bad:
                self.codes(values)  # raises, naming what is wrong
            if with_sum and training:
                return self._max_sum_training(codes, offsets, t_norm)
            table, rows = self._lookup(codes, "split", training)
            out = values.new_zeros(n, c)
            freq = self.time_code.frequency
            if with_sum:  # inference: the max and the sum in one pass over the rows
                sums = values.new_zeros(n, c)
                k.segment_max_sum(table, rows, offsets, out, sums)
                return torch.cat([out, sums], -1)
            if not training:
                k.segment_max(table, rows, t_norm, offsets, freq, self.use_time, out)
            else:  # the winners of the max, found by the kernel, and only their rows again with autograd
                arg = torch.full((n, c), -1, dtype=torch.int64)
                k.segment_argmax(table, rows, t_norm, offsets, freq, self.use_time, out, arg)
                out = self._winners_contexts(out, arg, codes)
        return torch.cat([out, self._sums(codes, offsets, training)], -1) if with_sum else out  # off the CPU

    def _max_sum_training(self, codes: torch.Tensor, offsets: torch.Tensor, t_norm: torch.Tensor) -> torch.Tensor:
        """Training of the ``max_sum`` pool without time code (CPU): the batch's distinct codes' pre-activations
        ``[U, C]``, computed once with autograd, serve both halves. The kernel finds each (window, channel)'s
        winning event in their detached copy; the max is the gather of the winners' entries (zero, with no
        gradient, where none beat the final ReLU's 0), the sum the window-by-code histogram times their ReLU.
        The same values and gradients as the max's winners pass beside :meth:`sum_ragged`, for one MLP forward
        and backward instead of three passes over the codes (test_context)."""
        n, c = offsets.numel() - 1, self.out_features
        if n == 0 or codes.numel() == 0:
            return torch.zeros(n, 2 * c, device=codes.device)
        unique, inverse = torch.unique(codes, return_inverse=True)
        pre = self.rows(unique)
        out, arg = pre.new_zeros(n, c), torch.full((n, c), -1, dtype=torch.int64)
        kernels.segment_argmax(kernels.split_pairs(pre.detach()).contiguous(), inverse, t_norm, offsets,
                               self.time_code.frequency, False, out, arg)
        won = arg >= 0
        maxed = torch.where(won, pre.gather(0, inverse[arg.clamp(min=0)]), pre.new_zeros(()))
        return torch.cat([maxed, self._histogram_sum(torch.relu(pre), inverse, offsets)], -1)

    # ------------------------------------------------------------------ the sum (EventVAE's max_sum pool)
    def sum_ragged(self, values: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """The sum ``[N, C]`` over each window's events of their features after the final ReLU, without the time
        code (a ``ValueError`` for a network with it: its features are per event, not per code).

        Computed per distinct input, not per event: in training the features of the batch's distinct codes
        ``[U, C]`` (differentiable) times the ``[N, U]`` matrix (dense or sparse) of how often each window holds
        each code, so neither the events' features nor their gradient is ever ``[E, C]``; in inference the rows of
        the kept ``"relu"`` :meth:`table`, summed per window by a numba pass on the CPU
        (:func:`~evrl.modules.context_kernels.segment_sum`; elsewhere the histogram over all codes times it).
        :meth:`forward_ragged` with ``with_sum=True`` gives the same sums beside the max, from one pass."""
        self._check_sum_defined()
        return self._sums(self.codes(values), offsets, self._training())

    def _training(self) -> bool:
        """Whether this pass trains: autograd on and a weight of the MLP that asks for a gradient."""
        return torch.is_grad_enabled() and any(p.requires_grad for p in self.mlp.parameters())

    def _check_sum_defined(self) -> None:
        if self.use_time:
            raise ValueError("the sum of the per-event features is defined without the time code: build the "
                             "network with use_time=False.")

    def _sums(self, codes: torch.Tensor, offsets: torch.Tensor, training: bool) -> torch.Tensor:
        n = offsets.numel() - 1
        if n == 0 or codes.numel() == 0:  # no events: the sum's identity
            return torch.zeros(n, self.out_features, device=codes.device)
        if training or self.num_codes * self.out_features * 4 > self.table_bytes:
            unique, column = torch.unique(codes, return_inverse=True)
            with torch.set_grad_enabled(training):
                rows = torch.relu(self.rows(unique))
        else:
            rows, column = self.table("relu"), codes
            if rows.device.type == "cpu":  # one fused pass over the events
                return kernels.segment_sum(rows, codes, offsets.to(torch.int64).contiguous(),
                                           rows.new_zeros(n, self.out_features))
        return self._histogram_sum(rows, column, offsets)

    @staticmethod
    def _histogram_sum(rows: torch.Tensor, column: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """``[N, C]``: the ``[N, R]`` matrix of how often each window's events hold each row (``column`` ``[E]``)
        times ``rows`` ``[R, C]`` (differentiable in ``rows``). Dense when it is small and at least 1/16 full (a
        training batch of 64 windows of flight-like events: ~0.2 full, its forward and backward ~3x faster dense
        than sparse), else sparse."""
        n, r = offsets.numel() - 1, rows.shape[0]
        pair, count = torch.unique(ev.segment_ids(offsets) * r + column, return_counts=True)
        if n * r <= min(_DENSE_HISTOGRAM_NUMEL, 16 * pair.numel()):
            return rows.new_zeros(n * r).index_put_((pair,), count.to(rows.dtype)).view(n, r) @ rows
        histogram = torch.sparse_coo_tensor(torch.stack([pair // rows.shape[0], pair % rows.shape[0]]),
                                            count.to(rows.dtype), (n, rows.shape[0]), is_coalesced=True,
                                            check_invariants=False)
        return torch.sparse.mm(histogram, rows)

    def _table_contexts_torch(self, table, rows, codes, offsets, t_norm, training: bool) -> torch.Tensor:
        """The table path in torch ops (for CUDA and other devices): gather, time code, segment max."""
        n = offsets.numel() - 1
        seg = ev.segment_ids(offsets)
        out = table.new_zeros(n, self.out_features)
        kept = []
        for s in range(0, rows.shape[0], self.chunk_size):
            sl = slice(s, s + self.chunk_size)
            feats = table[rows[sl]]
            if self.use_time:
                feats = feats + self.time_code(t_norm[sl])
            out = out.scatter_reduce(0, seg[sl, None].expand_as(feats), feats, "amax", include_self=True)
            if training:
                kept.append((s, feats))
        if not training:
            return out
        arg = torch.full_like(out, -1, dtype=torch.int64)
        for s, feats in kept:  # an event attaining the max (exact ties, of probability 0: any one of them)
            hit = (feats == out[seg[s:s + feats.shape[0]]]) & (feats > 0)
            e, ch = torch.nonzero(hit, as_tuple=True)
            arg[seg[s + e], ch] = s + e
        return self._winners_contexts(out, arg, codes)

    def _winners_contexts(self, out: torch.Tensor, arg: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Differentiable contexts: ``out`` ``[N, C]`` (the max, computed without autograd) with the gradient
        of the winning event ``arg`` ``[N, C]`` of each (window, channel) (``-1``: none beat 0, no gradient).

        Autograd runs the first two layers on the winners' codes; :class:`_WinnerEntries` adds the zero-valued
        entries ``hidden[u] . weight[c] + bias[c]`` (one per winner) whose backward is a sparse scatter or two
        matmuls through a ``[U, C]`` gradient, whichever is cheaper. The values stay exactly the no-grad ones."""
        valid = arg >= 0
        win, channel = arg[valid], torch.nonzero(valid, as_tuple=True)[1]
        unique, inverse = torch.unique(codes[win], return_inverse=True)
        last = self.mlp[-1]
        hidden = self.mlp[:-1](self.inputs(unique))
        row = _WinnerEntries.apply(hidden, last.weight, last.bias, inverse, channel)  # zeros, with a gradient
        flat = torch.nonzero(valid.reshape(-1)).squeeze(1)
        return out.reshape(-1).index_put((flat,), out.reshape(-1)[flat] + row).reshape(out.shape)

    def forward_padded(self, xytp: torch.Tensor, count: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        """Contexts ``[B, C]`` of padded events ``[B, N, 4]`` with valid counts ``[B]`` and windows ``[B, 2]``."""
        values, offsets = ev.from_padded(xytp, count)
        return self.forward_ragged(values, offsets, window.reshape(-1, 2))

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
