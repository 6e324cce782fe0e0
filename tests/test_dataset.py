"""EventDataset and window samplers: append / reopen, sizes, time normalisation, targets."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from evrl import events as ev
from evrl.data import EventDataset, FixedCountWindows, FixedTimeWindows
from evrl.transforms.frames import event_frame


def _steps(n_steps, per_step, t0=0.0, dt=0.005, seed=0, w=16, h=12):
    g = torch.Generator().manual_seed(seed)
    counts = torch.full((n_steps,), per_step)
    offsets = ev.counts_to_offsets(counts)
    seg = ev.segment_ids(offsets)
    t = t0 + (seg.double() + torch.sort(torch.rand(int(offsets[-1]), generator=g, dtype=torch.float64)).values) * dt
    t = torch.round(t * 1e6) / 1e6
    values = torch.stack([torch.randint(w, (seg.numel(),), generator=g).float(),
                          torch.randint(h, (seg.numel(),), generator=g).float(), t.float(),
                          torch.randint(2, (seg.numel(),), generator=g).float() * 2 - 1], -1)
    values, offsets = ev.sort_segments(values, offsets)
    window = torch.stack([t0 + torch.arange(n_steps) * dt, t0 + torch.arange(1, n_steps + 1) * dt], -1).double()
    return values, offsets, window


def test_append_reopen_and_len(tmp_path):
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    a = _steps(5, 30, seed=1)
    b = _steps(3, 10, seed=2)
    ds.append(*a, episode=0)
    assert len(EventDataset(tmp_path / "d")) == 5  # readable while collecting
    ds.append(*b, episode=torch.tensor([1, 1, 2]))
    re = EventDataset(tmp_path / "d")
    assert len(re) == 8 and re.num_events == 180 and re.num_episodes == 3
    values, offsets, window = re.steps(torch.arange(8))
    v_all, o_all = ev.concat_segments([a[0], b[0]], [a[1], b[1]])
    assert torch.equal(offsets, o_all)
    assert (values - v_all).abs().max() < 1e-6
    assert torch.allclose(window, torch.cat([a[2], b[2]]), atol=1e-6)
    events, steps = re.tensordict()
    assert events["x"].dtype == torch.int16 and events["t"].dtype == torch.int64 and events["p"].dtype == torch.int8
    assert steps["episode"].tolist() == [0] * 5 + [1, 1, 2]
    with pytest.raises(FileExistsError):
        EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    with pytest.raises(ValueError, match="outside the 16x12 sensor"):
        ds.append(torch.tensor([[20.0, 0.0, 0.0, 1.0]]), torch.tensor([0, 1]), torch.zeros(1, 2), episode=3)


def test_large_append_is_fast_and_memmapped(tmp_path):
    import time

    values = torch.zeros(2_000_000, 4)
    values[:, 2] = torch.linspace(0, 10, 2_000_000)
    values[:, 3] = 1.0  # ON events (polarity must be +-1)
    offsets = torch.linspace(0, 2_000_000, 2001).long()
    ds = EventDataset.create(tmp_path / "big", sensor_size=(64, 64))
    t0 = time.perf_counter()
    ds.append(values, offsets, torch.zeros(2000, 2), episode=0)
    assert time.perf_counter() - t0 < 5.0  # generous: measured ~0.1 s here; a loop over events would take minutes
    events, _ = EventDataset(tmp_path / "big").tensordict()
    from tensordict import MemoryMappedTensor

    assert all(isinstance(events[k], MemoryMappedTensor) for k in "xytp") and events.batch_size == (2_000_000,)


def test_fixed_count_windows(tmp_path):
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    ds.append(*_steps(10, 50, seed=3), episode=0)
    ds.append(*_steps(10, 50, seed=4), episode=1)
    sampler = FixedCountWindows(ds, num_events=120, batch_size=16, target_mode="time_weighted", seed=0)
    for _ in range(5):
        batch = sampler.sample()
        values, offsets = ev.to_csr(batch["events"])
        assert offsets.diff().tolist() == [120] * 16
        window = batch["event_window"]
        for i in range(16):
            seg = values[offsets[i]:offsets[i + 1]]
            assert (seg[:, 2].diff() >= 0).all()
            assert seg[0, 2].item() == pytest.approx(window[i, 0].item(), abs=1e-6)  # window = first..last event
            assert seg[-1, 2].item() == pytest.approx(window[i, 1].item(), abs=1e-6)  # newest event -> t_norm = 1
            # never crosses an episode boundary (episode 1 starts again at t = 0)
            assert (seg[:, 2].diff() > -1e-3).all()
        target = event_frame(values, offsets, window, 16, 12, "time_weighted")
        assert torch.equal(batch["target"], target)
        newest = values[offsets[1] - 1]
        assert batch["target"][0, 0, int(newest[1]), int(newest[0])].item() == pytest.approx(newest[3].item())
    with pytest.raises(ValueError, match="num_events"):
        FixedCountWindows(ds, num_events=10**6)
    with pytest.raises(ValueError, match="no episode holds"):
        FixedCountWindows(ds, num_events=600)


def test_fixed_time_windows(tmp_path):
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    values, offsets, window = _steps(20, 40, seed=5)
    ds.append(values, offsets, window, episode=0)
    sampler = FixedTimeWindows(ds, duration_s=0.012, batch_size=8, target_mode="recency", seed=1)
    batch = sampler.sample()
    v, o = ev.to_csr(batch["events"])
    w = batch["event_window"] + batch["time_origin"][:, None]  # windows are relative to their start
    assert torch.equal(batch["event_window"][:, 0], torch.zeros(8, dtype=torch.float64))
    t_all = values[:, 2].double()
    for i in range(8):
        expected = int(((t_all >= w[i, 0] - 5e-7) & (t_all <= w[i, 1] + 5e-7)).sum())
        assert int(o[i + 1] - o[i]) == expected
    assert (batch["target"] >= 0).all() and (batch["target"] <= 1).all()


def test_mixed_duration_windows_are_log_uniform_and_hold_their_events(tmp_path):
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    values, offsets, window = _steps(20, 40, seed=5)
    ds.append(values, offsets, window, episode=0)
    short, long = 0.0025, 0.0222  # 400 Hz and 45 Hz control periods
    sampler = FixedTimeWindows(ds, duration_s=(short, long), batch_size=4000, target_mode="recency", seed=2)
    batch = sampler.sample()
    w = batch["event_window"] + batch["time_origin"][:, None]
    whole = w[:, 0] > 0  # a window clamped at the episode's start is shorter
    length = batch["event_window"][whole, 1]
    assert bool((length >= short - 1e-6).all() and (length <= long + 1e-6).all())
    # uniform in log-duration: a quarter of them below short * (long / short) ** 0.25, half below the geometric mean
    for q in (0.25, 0.5, 0.75):
        frac = float((length < short * (long / short) ** q).double().mean())
        assert frac == pytest.approx(q, abs=0.03)
    v, o = ev.to_csr(batch["events"])
    t_all = values[:, 2].double()
    for i in range(0, 4000, 397):
        expected = int(((t_all >= w[i, 0] - 5e-7) & (t_all <= w[i, 1] + 5e-7)).sum())
        assert int(o[i + 1] - o[i]) == expected
    for bad in ((0.01, 0.005), (0.0, 0.01), (0.01,)):
        with pytest.raises(ValueError, match="duration_s must be"):
            FixedTimeWindows(ds, duration_s=bad)


def test_an_event_on_a_window_end_that_is_no_whole_microsecond_stays_in_its_window(tmp_path):
    # 45 Hz: window ends at k / 45 s (22222.2 us, ...); float32 event times at those ends round 1 us past them
    ends = torch.arange(1, 201, dtype=torch.float64) / 45.0
    window = torch.stack([ends - 1 / 45.0, ends], -1)
    t = torch.stack([window[:, 0], (window[:, 0] + window[:, 1]) / 2, window[:, 1]], 1).reshape(-1).float()
    values = torch.stack([torch.zeros_like(t), torch.zeros_like(t), t, torch.ones_like(t)], -1)
    offsets = torch.arange(0, 601, 3)
    plain = np.rint(t.double().numpy() * 1e6).astype(np.int64)
    window_us = np.rint(window.numpy() * 1e6).astype(np.int64)
    assert (plain.reshape(200, 3)[:, 2] > window_us[:, 1]).any()  # the case: rounding alone puts some past the end
    ds = EventDataset.create(tmp_path / "d", sensor_size=(4, 4))
    ds.append(values, offsets, window, episode=0)
    events, steps = ds.tensordict()
    stored = events["t"].clone().reshape(200, 3)
    lo, hi = steps["window"][:, :1].clone(), steps["window"][:, 1:].clone()
    assert bool(((stored >= lo) & (stored <= hi)).all())
    assert bool(((stored[:, 2:] - hi).abs() <= 1).all() and ((stored[:, :1] - lo).abs() <= 1).all())
    assert torch.equal(stored[:, 1], torch.from_numpy(plain.reshape(200, 3)[:, 1]))  # the others as rounded
    v, o, w = ds.steps(torch.arange(200), relative=True)
    event_frame(v, o, w.float(), 4, 4, "recency")  # every event inside its step's window: no error


def test_interleaved_episodes_are_ordered(tmp_path):
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    a, b = _steps(4, 25, seed=6), _steps(4, 25, seed=7)
    for i in range(4):  # two envs' steps written alternately
        ds.append(a[0][a[1][i]:a[1][i + 1]], torch.tensor([0, 25]), a[2][i:i + 1], episode=0)
        ds.append(b[0][b[1][i]:b[1][i + 1]], torch.tensor([0, 25]), b[2][i:i + 1], episode=1)
    batch = FixedCountWindows(ds, num_events=100, batch_size=4, seed=0).sample()
    v, o = ev.to_csr(batch["events"])
    shift = torch.stack([torch.zeros(4), torch.zeros(4), batch["time_origin"].float(), torch.zeros(4)], -1)
    firsts = [v[o[i]:o[i + 1]] + shift[i] for i in range(4)]  # times are relative to the window's start
    for seg in firsts:  # each window is one whole episode here, in time order
        assert (seg[:, 2].diff() >= 0).all()
        assert any(torch.allclose(seg, src[0], atol=1e-6) for src in (a, b))
    assert np.isfinite(v.numpy()).all()


# a child that appends steps forever: step k holds k % 7 + 1 events at x = k % 64 (what a reader checks), episode k // 3
APPENDER = """
import sys, torch
from evrl.data import EventDataset
ds = EventDataset(sys.argv[1])
k = len(ds)
while True:
    n = k % 7 + 1
    table = torch.tensor([[k % 64, 1.0, 0.001 * i, 1.0] for i in range(n)])
    ds.append(table, torch.tensor([0, n]), torch.tensor([[0.0, 0.01]]), episode=k // 3)
    k += 1
    if k == 3:
        open(sys.argv[2], "w").close()  # ready: the dataset has its first appends
"""


def _check_steps(ds):
    assert ds.num_events == sum(k % 7 + 1 for k in range(len(ds)))
    _, steps = ds.tensordict()
    for k in range(len(ds)):
        events = ds.step_events(k)
        assert events.shape[0] == k % 7 + 1 and bool((events[:, 0] == k % 64).all())
    assert steps["episode"].tolist() == [k // 3 for k in range(len(ds))]


def test_a_writer_killed_at_random_moments_loses_at_most_its_last_append(tmp_path):
    import random
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "ds"
    EventDataset.create(path, sensor_size=(64, 64))
    rng = random.Random(0)
    for i in range(5):
        ready = tmp_path / f"ready{i}"
        child = subprocess.Popen([sys.executable, "-c", APPENDER, str(path), str(ready)])
        deadline = time.time() + 60
        while not ready.exists() and len(EventDataset(path)) < 3 and time.time() < deadline:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.4))
        child.send_signal(signal.SIGKILL)
        child.wait()
        ds = EventDataset(path)  # meta.json is whole: it was replaced atomically
        _check_steps(ds)
    # the next append goes where the committed steps end, over the bytes a killed append may have left
    n, k = len(ds), len(ds)
    ds.append(torch.tensor([[k % 64, 1.0, 0.0, 1.0]] * (k % 7 + 1)), torch.tensor([0, k % 7 + 1]),
              torch.tensor([[0.0, 0.01]]), episode=k // 3)
    _check_steps(EventDataset(path))
    assert len(EventDataset(path)) == n + 1


def test_a_truncated_column_or_broken_meta_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "ds"
    ds = EventDataset.create(path, sensor_size=(64, 64))
    ds.append(torch.tensor([[1.0, 2.0, 0.001, 1.0]] * 4), torch.tensor([0, 4]), torch.tensor([[0.0, 0.01]]), 0)
    data = (path / "t.bin").read_bytes()
    (path / "t.bin").write_bytes(data[:-8])
    with pytest.raises(ValueError, match=r"t\.bin holds 24 bytes but meta\.json commits 32"):
        EventDataset(path)
    (path / "meta.json").write_text("")
    with pytest.raises(ValueError, match="meta.json is not valid JSON"):
        EventDataset(path)


def test_the_bytes_of_an_uncommitted_append_are_written_over(tmp_path):
    path = tmp_path / "ds"
    ds = EventDataset.create(path, sensor_size=(64, 64))
    for k in range(2):
        ds.append(torch.tensor([[k % 64, 1.0, 0.0, 1.0]] * (k % 7 + 1)), torch.tensor([0, k % 7 + 1]),
                  torch.tensor([[0.0, 0.01]]), episode=k // 3)
    for name in ("x", "y", "t", "p", "episode", "window", "offsets"):  # what a writer killed before its commit leaves
        with open(path / f"{name}.bin", "ab") as f:
            f.write(b"\x07" * 24)
    ds = EventDataset(path)
    _check_steps(ds)
    k = 2
    ds.append(torch.tensor([[k % 64, 1.0, 0.0, 1.0]] * (k % 7 + 1)), torch.tensor([0, k % 7 + 1]),
              torch.tensor([[0.0, 0.01]]), episode=k // 3)
    _check_steps(EventDataset(path))


def test_absolute_clock_keeps_microseconds(tmp_path):
    """Issue 19 (12): at t = 1e6 s float32 seconds round every event of a 5 ms step to one time. Stored as int64
    us and read relative to each window's start, the recording keeps its microseconds."""
    origin = 10 ** 12  # 1e6 s on the camera's clock
    values, offsets, window = _steps(6, 40, seed=7)  # relative times, on whole microseconds
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12))
    ds.append(values, offsets, window, episode=0, origin_us=origin)
    events, steps = ds.tensordict()
    assert int(events["t"][0]) == origin + round(float(values[0, ev.T]) * 1e6)
    assert int(steps["window"][1, 0]) == origin + 5000
    absolute = ds.gather(torch.arange(40, 80)) - torch.tensor([0.0, 0.0, 1e6, 0.0])  # the old reading
    assert absolute[:, ev.T].unique().numel() <= 2  # float32 at 1e6 s: 62.5 ms spacing, all times collapse
    rel, rel_offsets, rel_window = ds.steps(torch.arange(6), relative=True)
    assert torch.equal(rel_offsets, offsets)
    assert torch.allclose(rel_window, window - window[:, :1], atol=1e-12)
    expected = values[:, ev.T].double() - window[ev.segment_ids(offsets), 0]
    assert (rel[:, ev.T].double() - expected).abs().max() < 1e-8  # float32 of the given times; 1 us = 1e-6
    batch = FixedTimeWindows(ds, duration_s=0.005, batch_size=8, seed=0).sample()
    v, o = ev.to_csr(batch["events"])
    t_abs = batch["time_origin"][ev.segment_ids(o)] + v[:, ev.T].double()  # recovers the absolute clock
    assert t_abs.min() >= 1e6 and (t_abs - 1e6).max() <= float(window[-1, 1]) + 1e-6
    for i in range(8):
        seg = v[o[i]:o[i + 1], ev.T]
        us = seg.double() * 1e6
        assert (us - us.round()).abs().max() < 0.01 and seg.unique().numel() > seg.numel() // 2  # not collapsed
        assert float(seg.max()) <= float(batch["event_window"][i, 1]) + 1e-9 and float(seg.min()) >= 0


def test_per_step_labels_append_reopen_and_are_checked(tmp_path):
    values, offsets, window = _steps(6, 5)
    ds = EventDataset.create(tmp_path / "d", sensor_size=(16, 12), label_names=["a", "b"])
    labels = torch.arange(12.0).reshape(6, 2)
    labels[2, 1] = float("nan")  # "no obstacle in view" is a label value, kept as is
    ds.append(values, offsets, window, episode=0, labels=labels)
    ds.append(values[:5], offsets[:2], window[:1], episode=1, labels=torch.tensor([[-1.0, -2.0]]))
    again = EventDataset(tmp_path / "d")
    stored = again.tensordict()[1]["labels"]
    assert again.label_names == ["a", "b"] and stored.shape == (7, 2)
    assert torch.allclose(stored[:6], labels, equal_nan=True)
    assert stored[6].tolist() == [-1.0, -2.0]
    with pytest.raises(ValueError, match=r"labels must be \[6, 2\]"):
        ds.append(values, offsets, window, episode=2)
    with pytest.raises(ValueError, match=r"labels must be \[6, 2\].*got \(6, 3\)"):
        ds.append(values, offsets, window, episode=2, labels=torch.zeros(6, 3))
    plain = EventDataset.create(tmp_path / "p", sensor_size=(16, 12))
    with pytest.raises(ValueError, match="no label_names"):
        plain.append(values, offsets, window, episode=0, labels=labels)
    assert plain.label_names == [] and "labels" not in plain.tensordict()[1].keys()
    with pytest.raises(ValueError, match="distinct"):
        EventDataset.create(tmp_path / "q", sensor_size=(16, 12), label_names=["a", "a"])
