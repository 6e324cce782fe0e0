"""The ragged event layout: CSR <-> nested tensors, padding, tonic interop, filtering and merging."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from evrl import events as ev


def _table(counts, seed=0):
    g = torch.Generator().manual_seed(seed)
    offsets = ev.counts_to_offsets(torch.tensor(counts))
    e = int(offsets[-1])
    t = torch.rand(e, generator=g)
    values = torch.stack(
        [torch.randint(64, (e,), generator=g).float(), torch.randint(48, (e,), generator=g).float(), t,
         torch.randint(2, (e,), generator=g).float() * 2 - 1], -1)
    return ev.sort_segments(values, offsets)


def test_nested_carrier_is_zero_copy_and_round_trips():
    values, offsets = _table([3, 0, 5])
    nt = ev.from_csr(values, offsets)
    assert nt.shape[0] == 3 and nt.values().data_ptr() == values.data_ptr()
    v2, o2 = ev.to_csr(nt)
    assert torch.equal(v2, values) and torch.equal(o2, offsets)
    td = TensorDict(events=nt, batch_size=[3])
    assert torch.equal(td[2]["events"], values[3:])
    assert td[1]["events"].shape == (0, 4)


def test_the_direct_nested_constructor_gives_torchs_jagged_tensor():
    """The carrier is built with torch's NestedTensor class directly (~5x cheaper on the pinned torch) only where it
    equals nested_tensor_from_jagged's: the same class, shape, segments and storage; tables needing autograd
    take torch's public function (a view keeps the graph)."""
    assert ev._NESTED_TENSOR is not None  # the pinned torch (2.13) passes the import-time check
    values, offsets = _table([3, 0, 5, 1])
    fast, ref = ev.pack(values, offsets, [4], checked=True), torch.nested.nested_tensor_from_jagged(values, offsets)
    assert type(fast) is type(ref) and fast.shape[0] == ref.shape[0] == 4 and fast.layout == torch.jagged
    assert fast.values().data_ptr() == values.data_ptr() and fast.offsets() is offsets
    assert all(torch.equal(a, b) for a, b in zip(fast.unbind(), ref.unbind()))
    td = TensorDict(events=fast, batch_size=[4])
    assert torch.equal(td[2]["events"], values[3:8]) and td[1]["events"].shape == (0, 4)
    grad = values.clone().requires_grad_()
    ev.from_csr(grad, offsets).values().sum().backward()  # the public view: the gradient reaches the table
    assert torch.equal(grad.grad, torch.ones_like(values))


def test_pack_handles_unbatched_and_multidim_batches():
    values, offsets = _table([4])
    assert ev.pack(values, offsets, ()).shape == (4, 4)
    values, offsets = _table([1, 2, 0, 3, 4, 5])
    td = ev.pack_into(TensorDict(batch_size=[2, 3]), "events", values, offsets)
    assert td.batch_size == (2, 3)
    assert torch.equal(td[1, 2]["events"], values[int(offsets[5]):])
    v2, o2 = ev.unpack_from(td, "events")
    assert torch.equal(v2, values) and torch.equal(o2, offsets)
    with pytest.raises(ValueError, match="batch_shape"):
        ev.pack(values, offsets, (2, 3))


def test_padded_round_trip_and_overflow_counted():
    values, offsets = _table([2, 7, 0])
    xytp, count, overflow = ev.to_padded(values, offsets, capacity=5)
    assert xytp.shape == (3, 5, 4)
    assert count.tolist() == [2, 5, 0] and overflow.tolist() == [0, 2, 0]
    assert torch.equal(xytp[1], values[2:7])  # earliest events kept
    assert (xytp[0, 2:] == 0).all()
    v2, o2 = ev.from_padded(xytp, count)
    keep = torch.tensor([True] * 2 + [True] * 5 + [False] * 2)
    assert torch.equal(v2, values[keep]) and o2.tolist() == [0, 2, 7, 7]
    big = ev.to_padded(values, offsets, capacity=7)
    v3, o3 = ev.from_padded(big[0], big[1])
    assert torch.equal(v3, values) and torch.equal(o3, offsets)
    with pytest.raises(ValueError, match="capacity"):
        ev.to_padded(values, offsets, 0)


def test_tonic_round_trip_is_exact():
    values, _ = _table([50])
    values[:, ev.T] = torch.round(values[:, ev.T] * 1e6) / 1e6  # microsecond grid, as tonic stores time
    arr = ev.to_numpy(values)
    assert arr.dtype == np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])
    assert torch.equal(ev.from_numpy(arr), values)
    assert np.array_equal(ev.to_numpy(ev.from_numpy(arr)), arr)


def test_hand_built_tonic_array_converts():
    arr = np.zeros(3, dtype=[("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])
    arr["x"], arr["y"], arr["t"], arr["p"] = [5, 0, 63], [1, 2, 47], [10, 250, 1_000_000], [True, False, True]
    expected = torch.tensor([[5, 1, 10e-6, 1], [0, 2, 250e-6, -1], [63, 47, 1.0, 1]], dtype=torch.float32)
    assert torch.equal(ev.from_numpy(arr), expected)
    arr01 = np.zeros(1, dtype=[("t", np.int64), ("x", np.int64), ("y", np.int64), ("p", np.int8)])
    assert ev.from_numpy(arr01)[0, ev.P] == -1.0
    with pytest.raises(ValueError, match="missing"):
        ev.from_numpy(np.zeros(2, dtype=[("x", int), ("y", int)]))


def test_filter_select_merge_keep_time_order():
    a_values, a_offsets = _table([3, 4], seed=1)
    b_values, b_offsets = _table([2, 5], seed=2)
    m_values, m_offsets = ev.merge(a_values, a_offsets, b_values, b_offsets)
    assert m_offsets.tolist() == [0, 5, 14]
    for i in range(2):
        seg = m_values[m_offsets[i]:m_offsets[i + 1]]
        assert (seg[1:, ev.T] >= seg[:-1, ev.T]).all()
        expect = torch.cat([a_values[a_offsets[i]:a_offsets[i + 1]], b_values[b_offsets[i]:b_offsets[i + 1]]])
        assert sorted(map(tuple, seg.tolist())) == sorted(map(tuple, expect.tolist()))
    keep = m_values[:, ev.P] > 0
    f_values, f_offsets = ev.filter_events(m_values, m_offsets, keep)
    assert (f_values[:, ev.P] > 0).all() and int(f_offsets[-1]) == int(keep.sum())
    s_values, s_offsets = ev.select_segments(m_values, m_offsets, torch.tensor([False, True]))
    assert s_offsets.tolist() == [0, 0, 9] and torch.equal(s_values, m_values[5:])


def test_permute_segments():
    values, offsets = _table([1, 2, 3])
    v, o = ev.permute_segments(values, offsets, torch.tensor([2, 0, 1]))
    assert o.tolist() == [0, 3, 4, 6]
    assert torch.equal(v, torch.cat([values[3:], values[:1], values[1:3]]))


def test_bad_layout_is_a_clear_error():
    with pytest.raises(ValueError, match="offsets must start at 0"):
        ev.from_csr(torch.zeros(3, 4), torch.tensor([0, 2]))
    with pytest.raises(ValueError, match=r"\[E, 4\]"):
        ev.from_csr(torch.zeros(3, 3), torch.tensor([0, 3]))


def test_numpy_interop_refuses_what_the_dtypes_cannot_hold_and_offers_signed_polarity():
    import numpy as np

    ok = torch.tensor([[3.0, 4.0, 0.001, -1.0], [5.0, 6.0, 0.002, 1.0]])
    signed = ev.to_numpy(ok, polarity="int")
    assert signed["p"].tolist() == [-1, 1] and signed.dtype["p"] == np.int8
    assert ev.to_numpy(ok)["p"].tolist() == [False, True]
    for row, match in (([40000.0, 0.0, 0.0, 1.0], "int16 pixel range"), ([1.0, 0.0, float("nan"), 1.0], "NaN"),
                       ([-1.0, 0.0, 0.0, 1.0], "int16 pixel range"), ([1.0, 0.0, 0.0, 0.0], "polarity")):
        with pytest.raises(ValueError, match=match):
            ev.to_numpy(torch.tensor([row]))
    bad = np.zeros(1, dtype=ev.NUMPY_DTYPE)
    bad["x"] = -3
    with pytest.raises(ValueError, match="int16 pixel range"):
        ev.from_numpy(bad)


def test_from_numpy_keeps_microseconds_from_an_origin_and_counts_coarse_times(caplog):
    rec = np.zeros(4, dtype=ev.NUMPY_DTYPE)
    rec["t"] = 10 ** 12 + np.array([0, 1, 2, 5000])  # 1e6 s on an absolute clock, 1 us apart
    rec["p"] = True
    collapsed = ev.from_numpy(rec)
    assert collapsed[:, ev.T].unique().numel() == 1  # float32 at 1e6 s: one time for all
    assert "4 of 4 events" in caplog.text
    caplog.clear()
    table = ev.from_numpy(rec, origin_us=int(rec["t"][0]))
    assert torch.allclose(table[:, ev.T].double(), torch.tensor([0.0, 1e-6, 2e-6, 5e-3], dtype=torch.float64),
                          rtol=0, atol=1e-9)  # float32 of 5 ms: 2e-10
    assert caplog.text == ""
    with pytest.raises(ValueError, match="origin_us must be an integer"):
        ev.from_numpy(rec, origin_us=1.5)
