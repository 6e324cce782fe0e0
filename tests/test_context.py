"""EventContextNetwork: permutation invariance, ragged == padded == per-window, streaming == one-shot, empties."""
from __future__ import annotations

import torch

from evrl import events as ev
from evrl.modules import EventContextNetwork, StreamingContext


def _table(counts, seed=0, w=32, h=24):
    g = torch.Generator().manual_seed(seed)
    offsets = ev.counts_to_offsets(torch.tensor(counts))
    e = int(offsets[-1])
    window = torch.stack([torch.arange(len(counts)) * 0.01, torch.arange(1, len(counts) + 1) * 0.01], -1).double()
    seg = ev.segment_ids(offsets)
    t = (window[seg, 0] + torch.rand(e, generator=g, dtype=torch.float64) * 0.01).float()
    values = torch.stack([torch.randint(w, (e,), generator=g).float(), torch.randint(h, (e,), generator=g).float(), t,
                          torch.randint(2, (e,), generator=g).float() * 2 - 1], -1)
    values, offsets = ev.sort_segments(values, offsets)
    return values, offsets, window


def _net(**kw):
    torch.manual_seed(0)
    return EventContextNetwork((32, 24), widths=(16, 32, 64), **kw)


def test_permutation_invariant_within_windows():
    net = _net()
    values, offsets, window = _table([40, 0, 75, 3])
    ref = net.forward_ragged(values, offsets, window)
    seg = ev.segment_ids(offsets)
    perm = torch.randperm(values.shape[0], generator=torch.Generator().manual_seed(1))
    perm = perm[torch.argsort(seg[perm], stable=True)]  # shuffle inside each window only
    assert not torch.equal(perm, torch.arange(values.shape[0]))
    assert torch.equal(net.forward_ragged(values[perm], offsets, window), ref)


def test_ragged_padded_and_per_window_agree():
    net = _net(use_polarity=False)
    values, offsets, window = _table([10, 0, 33, 1, 20], seed=2)
    ragged = net.forward_ragged(values, offsets, window)
    xytp, count, overflow = ev.to_padded(values, offsets, capacity=40)
    assert overflow.sum() == 0
    padded = net.forward_padded(xytp, count, window)
    assert torch.allclose(padded, ragged, atol=1e-6)
    for i in range(5):
        one = net(values[offsets[i]:offsets[i + 1]], window[i])
        assert torch.allclose(one, ragged[i], atol=1e-6)
    nested = net(ev.from_csr(values, offsets), window)
    assert torch.equal(nested, ragged)


def test_streaming_equals_one_shot_for_random_chunkings():
    net = _net()
    values, offsets, window = _table([300, 0, 120], seed=3)
    ref = net.forward_ragged(values, offsets, window)
    g = torch.Generator().manual_seed(4)
    seg = ev.segment_ids(offsets)
    for trial in range(5):
        order = torch.randperm(values.shape[0], generator=g)  # any arrival order
        cuts = torch.sort(torch.randint(0, values.shape[0], (6,), generator=g)).values.tolist()
        stream = StreamingContext(net, window)
        for a, b in zip([0, *cuts], [*cuts, values.shape[0]]):
            idx = order[a:b]
            idx = idx[torch.argsort(seg[idx], stable=True)]
            counts = torch.bincount(seg[idx], minlength=3)
            stream.update(values[idx], ev.counts_to_offsets(counts))
        assert torch.equal(stream.context, ref), f"trial {trial}"


def test_empty_windows_are_zero_and_finite():
    net = _net()
    values, offsets = ev.empty(3)
    out = net.forward_ragged(values, offsets, torch.zeros(3, 2, dtype=torch.float64))
    assert torch.equal(out, torch.zeros(3, 64))
    xytp = torch.zeros(2, 5, 4)
    assert torch.equal(net.forward_padded(xytp, torch.zeros(2, dtype=torch.int64), torch.zeros(2, 2)), torch.zeros(2, 64))


def test_chunked_ragged_path_equals_unchunked():
    net = _net()
    values, offsets, window = _table([500, 700], seed=5)
    ref = net.forward_ragged(values, offsets, window)
    net.chunk_size = 37
    assert torch.equal(net.forward_ragged(values, offsets, window), ref)


def test_time_code_changes_the_context():
    values, offsets, window = _table([50], seed=6)
    with_t = _net()
    without = _net(use_time=False)
    assert not torch.allclose(with_t.forward_ragged(values, offsets, window),
                              without.forward_ragged(values, offsets, window))
