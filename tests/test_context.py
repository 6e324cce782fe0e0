"""EventContextNetwork: permutation invariance, ragged == padded == per-window, streaming == one-shot, empties."""
from __future__ import annotations

import pytest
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


# ---------------------------------------------------------------- the table path against the dense reference
def _paper_net(use_polarity=True, use_time=True, seed=0):
    torch.manual_seed(seed)
    return EventContextNetwork((64, 64), use_polarity=use_polarity, use_time=use_time)


def _paper_events(counts, seed=0):
    g = torch.Generator().manual_seed(seed)
    offsets = ev.counts_to_offsets(torch.tensor(counts))
    e = int(offsets[-1])
    seg = ev.segment_ids(offsets)
    window = torch.stack([torch.arange(len(counts)) * 0.005, torch.arange(1, len(counts) + 1) * 0.005], -1).double()
    t = (window[seg, 0] + torch.rand(e, generator=g, dtype=torch.float64) * 0.005).float()
    values = torch.stack([torch.randint(64, (e,), generator=g).float(), torch.randint(64, (e,), generator=g).float(), t,
                          torch.randint(2, (e,), generator=g).float() * 2 - 1], -1)
    return (*ev.sort_segments(values, offsets), window)


def _close(a, b, tol=1e-5):
    """|a - b| <= tol relative to the contexts' scale (their largest value)."""
    return float((a - b).abs().max()) <= tol * float(b.abs().max().clamp(min=1.0))


@pytest.mark.parametrize("use_polarity,use_time", [(True, True), (False, True), (True, False)])
def test_table_path_equals_dense_reference_at_paper_width(use_polarity, use_time):
    net = _paper_net(use_polarity, use_time)
    values, offsets, window = _paper_events([300, 0, 2000, 1, 57], seed=1)
    with torch.no_grad():
        net.backend = "dense"
        dense = net.forward_ragged(values, offsets, window)
        net.backend = "table"
        table = net.forward_ragged(values, offsets, window)
    assert table.shape == (5, 1024) and torch.equal(table[1], torch.zeros(1024))
    assert _close(table, dense), float((table - dense).abs().max())
    assert float((table - dense).abs().max()) > 0 or not use_time  # two computations, not one path twice


def test_table_training_gradients_equal_dense_and_forward_equals_inference():
    net = _paper_net()
    values, offsets, window = _paper_events([40, 25, 0, 60], seed=2)  # few events: no near-ties in the maxima
    grads, ctx = {}, {}
    for backend in ("dense", "table"):
        net.backend = backend
        net.zero_grad(set_to_none=True)
        ctx[backend] = net.forward_ragged(values, offsets, window)
        (ctx[backend] * torch.linspace(-1, 1, 1024)).sum().backward()
        grads[backend] = [p.grad.clone() for p in net.mlp.parameters()]
    assert ctx["table"].requires_grad
    assert _close(ctx["table"].detach(), ctx["dense"].detach())
    for g_table, g_dense in zip(grads["table"], grads["dense"]):
        assert float((g_table - g_dense).norm() / g_dense.norm()) < 1e-5
    with torch.no_grad():  # the training pass's values are the inference pass's, bit for bit
        assert torch.equal(net.forward_ragged(values, offsets, window), ctx["table"].detach())


def test_rows_of_a_large_sensor_equal_the_whole_table():
    net = _paper_net()
    values, offsets, window = _paper_events([500, 80], seed=3)
    with torch.no_grad():
        whole = net.forward_ragged(values, offsets, window)
        net.table_bytes = 0  # as a sensor too large for one table: rows of the codes a batch uses
        assert torch.allclose(net.forward_ragged(values, offsets, window), whole, rtol=0, atol=1e-6)


def test_torch_table_path_used_off_cpu_equals_the_kernel():
    net = _paper_net()
    values, offsets, window = _paper_events([300, 0, 120], seed=4)
    from evrl.transforms.frames import normalised_time

    with torch.no_grad():
        kernel = net.forward_ragged(values, offsets, window)
        codes = net.codes(values)
        torch_path = net._table_contexts_torch(net.table(), codes, codes, offsets,
                                               normalised_time(values, offsets, window), training=False)
    assert _close(torch_path, kernel, 1e-6)


def test_table_follows_weight_updates():
    net = _paper_net()
    values, offsets, window = _paper_events([200, 100], seed=5)
    with torch.no_grad():
        before = net.forward_ragged(values, offsets, window)
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    net.forward_ragged(values, offsets, window).sum().backward()
    opt.step()
    with torch.no_grad():
        after = net.forward_ragged(values, offsets, window)
        net.backend = "dense"
        dense = net.forward_ragged(values, offsets, window)
    assert not torch.allclose(after, before)
    assert _close(after, dense)


@pytest.mark.parametrize("column,value,match", [(0, 1.7, "integer"), (0, 64.0, "outside the sensor_size"),
                                               (1, -1.0, "outside the sensor_size"), (3, 0.0, "polarity"),
                                               (2, float("nan"), "finite")])
def test_table_path_refuses_events_no_code_holds(column, value, match):
    net = _net()
    values, offsets, window = _table([5, 3])
    if column == 0 and value == 64.0:
        value = 32.0  # this sensor is 32 wide
    values[4, column] = value
    with pytest.raises(ValueError, match=match):
        net.forward_ragged(values, offsets, window)
    net.backend = "dense"  # the reference takes real coordinates
    if column in (0, 1):
        net.forward_ragged(values, offsets, window)


def test_kernel_sincos_accuracy():
    import numpy as np

    from evrl.modules.context_kernels import _sincos_array

    x = np.linspace(0.0, 101.0, 400_001).astype(np.float32)  # the time code's phases: t in [0, 1], f <= 100
    s, c = _sincos_array(x)
    assert np.abs(s - np.sin(x.astype(np.float64))).max() < 2e-7
    assert np.abs(c - np.cos(x.astype(np.float64))).max() < 2e-7


@pytest.mark.parametrize("parallel", [False, True])
def test_segment_argmax_kernel_finds_the_first_winner_as_brute_force(parallel):
    """The training kernel's winners against a brute-force max over each window's events: small-integer rows give
    many exact ties (the first event wins), a window's channels that no event beats keep -1, an empty window keeps
    everything; with the time code its maxima equal the inference kernel's and each winner's value is the max."""
    from evrl.modules import context_kernels as k

    g = torch.Generator().manual_seed(3)
    natural = torch.randint(-3, 3, (7, 32), generator=g).float()
    rows = torch.randint(0, 7, (60,), generator=g)
    offsets = torch.tensor([0, 25, 25, 60])
    t = torch.rand(60, generator=g)
    freq = torch.linspace(0.5, 40.0, 16)
    table = k.split_pairs(natural).contiguous()
    def run(*args):  # parallel: two channel blocks a window, a strided share of the jobs for each of two threads
        if parallel:
            k._segment_argmax_parallel(*args[:6], 2, *args[6:], 2)
        else:
            k._segment_argmax(*args[:6], 1, *args[6:], 0, 1)

    out, arg = torch.zeros(3, 32), torch.full((3, 32), -1, dtype=torch.int64)
    run(table.numpy(), rows.numpy(), t.numpy(), offsets.numpy(), freq.numpy(), False, out.numpy(), arg.numpy())
    for w in range(3):
        lo, hi = int(offsets[w]), int(offsets[w + 1])
        for c in range(32):
            vals = natural[rows[lo:hi], c]
            best = float(vals.max()) if hi > lo else 0.0
            want = lo + int(torch.nonzero(vals == best)[0]) if best > 0 else -1  # strictly above the initial 0
            assert int(arg[w, c]) == want and float(out[w, c]) == max(best, 0.0)
    assert (arg[1] == -1).all() and (out[1] == 0).all()

    out, arg = torch.zeros(3, 32), torch.full((3, 32), -1, dtype=torch.int64)
    run(table.numpy(), rows.numpy(), t.numpy(), offsets.numpy(), freq.numpy(), True, out.numpy(), arg.numpy())
    assert torch.equal(out, k.segment_max(table, rows, t, offsets, freq, True, torch.zeros(3, 32)))
    s, c = k._sincos_array((t[:, None] * freq).reshape(-1).numpy())
    code = torch.stack([torch.from_numpy(s), torch.from_numpy(c)], -1).reshape(60, 32)  # natural (interleaved)
    won = arg >= 0
    value = natural[rows[arg.clamp(min=0)], torch.arange(32)] + code[arg.clamp(min=0), torch.arange(32)]
    assert won.any() and torch.equal(value[won], out[won])


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("use_time", [False, True])
def test_segment_max_kernel_equals_brute_force_for_every_window_length(parallel, use_time):
    """The inference kernel takes events four at a time with a one-by-one tail: windows of 0 to 9 events (every
    remainder mod 4, twice) give exactly the brute-force max of ``row + time code`` (and of the initial value)."""
    from evrl.modules import context_kernels as k

    g = torch.Generator().manual_seed(5)
    natural = torch.randn(11, 48, generator=g)
    lengths = torch.arange(10)
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), lengths.cumsum(0)])
    rows = torch.randint(0, 11, (int(offsets[-1]),), generator=g)
    t = torch.rand(rows.shape[0], generator=g)
    freq = torch.linspace(0.5, 90.0, 24)
    table = k.split_pairs(natural).contiguous()
    out = torch.full((10, 48), -0.5)
    args = (table.numpy(), rows.numpy(), t.numpy(), offsets.numpy(), freq.numpy(), use_time)
    if parallel:  # three channel blocks a window, a strided share of the jobs for each of two threads
        k._segment_max_parallel(*args, 3, out.numpy(), 2)
    else:
        k._segment_max(*args, 1, out.numpy(), 0, 1)
    s, c = k._sincos_array((t[:, None] * freq).reshape(-1).numpy())
    code = torch.stack([torch.from_numpy(s), torch.from_numpy(c)], -1).reshape(-1, 48) if use_time else 0.0
    value = natural[rows] + code
    for w in range(10):
        lo, hi = int(offsets[w]), int(offsets[w + 1])
        want = torch.full((48,), -0.5) if hi == lo else value[lo:hi].max(0).values.clamp(min=-0.5)
        assert torch.equal(out[w], want), w


@pytest.mark.parametrize("parallel", [False, True])
def test_segment_max_sum_kernel_equals_brute_force_for_every_window_length(parallel):
    """The fused max and ReLU-sum (the max_sum pool's inference): windows of 0 to 9 events give exactly the
    brute-force max (from the initial value) and the sum of the rows' ReLUs added in event order (the separate
    sum kernel's result, bit for bit)."""
    from evrl.modules import context_kernels as k

    g = torch.Generator().manual_seed(6)
    natural = torch.randn(11, 48, generator=g)
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), torch.arange(10).cumsum(0)])
    rows = torch.randint(0, 11, (int(offsets[-1]),), generator=g)
    table = k.split_pairs(natural).contiguous()
    out, sums = torch.full((10, 48), -0.5), torch.full((10, 48), 0.25)
    args = (table.numpy(), rows.numpy(), offsets.numpy())
    if parallel:  # three channel blocks a window, two threads' strided shares
        k._segment_max_sum_parallel(*args, 3, out.numpy(), sums.numpy(), 2)
    else:
        k._segment_max_sum(*args, 1, out.numpy(), sums.numpy(), 0, 1)
    relu = natural.relu()
    for w in range(10):
        lo, hi = int(offsets[w]), int(offsets[w + 1])
        want = torch.full((48,), -0.5) if hi == lo else natural[rows[lo:hi]].max(0).values.clamp(min=-0.5)
        total = torch.full((48,), 0.25)
        for e in range(lo, hi):  # one event at a time, in order
            total = total + relu[rows[e]]
        assert torch.equal(out[w], want) and torch.equal(sums[w], total), w
    assert torch.equal(sums, k.segment_sum(relu.contiguous(), rows, offsets, torch.full((10, 48), 0.25)))


def test_fused_max_sum_inference_equals_the_max_and_the_sum_apart():
    """forward_ragged(with_sum=True) in inference (one fused pass) against the max pool and sum_ragged called
    apart, on one and two threads (above PARALLEL_WORK)."""
    net = _net(use_time=False)
    values, offsets, window = _table([0, 1, 5, 300, 35_000, 77])
    from evrl.modules import context_kernels as k
    assert values.shape[0] * 64 >= k.PARALLEL_WORK  # two threads take the parallel kernel
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            with torch.no_grad():
                fused = net.forward_ragged(values, offsets, window, with_sum=True)
                apart = torch.cat([net.forward_ragged(values, offsets, window), net.sum_ragged(values, offsets)], -1)
            assert fused.shape == (6, 128) and torch.allclose(fused, apart, rtol=1e-6, atol=1e-5)
            assert fused[0].eq(0).all() and fused[4, 64:].gt(0).any()
    finally:
        torch.set_num_threads(before)


def test_max_sum_training_pass_equals_the_dense_reference_with_its_gradients():
    """The max_sum pool's training pass (the distinct codes' features once, for the max's winners and the sum)
    against the dense path's max beside every event's features summed, at the paper's width: values and gradients;
    its values are the inference pass's."""
    net = _paper_net(use_time=False)
    values, offsets, window = _paper_events([40, 25, 0, 60, 1], seed=3)
    values = torch.cat([values, values[:7]])  # repeated inputs: the sum counts them, the max does not
    offsets = torch.cat([offsets[:-1], offsets[-1:] + 7])
    seg = ev.segment_ids(offsets)
    grads, ctx = {}, {}
    for backend in ("dense", "table"):
        net.backend = backend
        net.zero_grad(set_to_none=True)
        if backend == "dense":  # the reference: the dense max, and every event's features added to its window's row
            feats = net.event_features(values, torch.zeros(values.shape[0]))
            summed = feats.new_zeros(5, 1024).index_add(0, seg, feats)
            ctx[backend] = torch.cat([net.forward_ragged(values, offsets, window), summed], -1)
        else:
            ctx[backend] = net.forward_ragged(values, offsets, window, with_sum=True)
        (ctx[backend] * torch.linspace(-1, 1, 2048)).sum().backward()
        grads[backend] = [p.grad.clone() for p in net.mlp.parameters()]
    assert ctx["table"].shape == (5, 2048) and ctx["table"].requires_grad and ctx["table"][2].eq(0).all()
    assert _close(ctx["table"].detach(), ctx["dense"].detach())
    for g_table, g_dense in zip(grads["table"], grads["dense"]):
        assert float((g_table - g_dense).norm() / g_dense.norm()) < 1e-5
    with torch.no_grad():
        assert _close(net.forward_ragged(values, offsets, window, with_sum=True), ctx["table"].detach())


def test_segment_max_on_two_threads_equals_one_thread():
    """Above PARALLEL_WORK at two torch threads the jobs run on numba's pool, a strided share per thread: the same
    maxima and winners, bit for bit, as on one thread, for one window (split by channel blocks) and for many."""
    from evrl.modules import context_kernels as k

    g = torch.Generator().manual_seed(11)
    table = k.split_pairs(torch.randn(300, 256, generator=g)).contiguous()
    before = torch.get_num_threads()
    try:
        for lengths in ([9_000], [2_000, 0, 3_001, 1_500, 2_999, 7]):
            offsets = torch.tensor([0, *lengths]).cumsum(0)
            rows = torch.randint(0, 300, (int(offsets[-1]),), generator=g)
            t = torch.rand(rows.shape[0], generator=g)
            freq = torch.linspace(0.5, 90.0, 128)
            assert rows.shape[0] * 256 >= k.PARALLEL_WORK
            results = []
            for threads in (1, 2):
                torch.set_num_threads(threads)
                out, arg = torch.zeros(len(lengths), 256), torch.full((len(lengths), 256), -1, dtype=torch.int64)
                k.segment_argmax(table, rows, t, offsets, freq, True, out, arg)
                results.append((k.segment_max(table, rows, t, offsets, freq, True, torch.zeros_like(out)), out, arg))
            assert all(torch.equal(a, b) for a, b in zip(*results))
    finally:
        torch.set_num_threads(before)


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend must be one of"):
        EventContextNetwork((8, 8), backend="fast")


def test_the_kernel_keeps_torchs_thread_count():
    """numba's OpenMP layer resets the OpenMP thread count when it starts; threads=1 runs must stay at 1."""
    import subprocess
    import sys

    code = ("import torch; torch.set_num_threads(1)\n"
            "from evrl.modules import EventContextNetwork\n"
            "n = EventContextNetwork((8, 8), widths=(4, 4, 8))\n"
            "with torch.no_grad(): n.forward_ragged(torch.tensor([[1., 1., .5, 1.]]), torch.tensor([0, 1]), "
            "torch.tensor([[0., 1.]]))\n"
            "print(torch.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
