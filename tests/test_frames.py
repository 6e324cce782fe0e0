"""EventsToFrame: every mode against a per-event loop reference, specs, signs."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, ExcludeTransform, TransformedEnv, check_env_specs

from evrl import events as ev
from evrl.envs import MovingBarEnv
from evrl.transforms import EventSimulator, EventsToFrame
from evrl.transforms.frames import gaussian_blur

W, H = 7, 5


def _batch(seed=0, counts=(30, 0, 45)):
    g = torch.Generator().manual_seed(seed)
    offsets = ev.counts_to_offsets(torch.tensor(counts))
    e = int(offsets[-1])
    window = torch.tensor([[0.0, 0.01], [0.01, 0.02], [0.02, 0.04]], dtype=torch.float64)
    seg = ev.segment_ids(offsets)
    t = window[seg, 0] + torch.rand(e, generator=g, dtype=torch.float64) * (window[seg, 1] - window[seg, 0])
    values = torch.stack([torch.randint(W, (e,), generator=g).float(), torch.randint(H, (e,), generator=g).float(),
                          t.float(), torch.randint(2, (e,), generator=g).float() * 2 - 1], -1)
    values, offsets = ev.sort_segments(values, offsets)
    return TensorDict(events=ev.from_csr(values, offsets), event_window=window, batch_size=[3]), values, offsets, window


def _reference(values, offsets, window, mode, bins=5, tau=None):
    """A plain loop over events."""
    n = offsets.numel() - 1
    ch = {"count": 2, "polarity": 1, "time_weighted": 1, "recency": 1, "time_surface": 2}.get(mode, bins)
    out = torch.zeros(n, ch, H, W, dtype=torch.float64)
    for i in range(n):
        t0, t1 = float(window[i, 0]), float(window[i, 1])
        for e in values[offsets[i]:offsets[i + 1]].double().tolist():
            x, y, t, p = int(e[0]), int(e[1]), e[2], e[3]
            tn = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
            if mode == "count":
                out[i, 0 if p > 0 else 1, y, x] += 1
            elif mode == "polarity":
                out[i, 0, y, x] += p
            elif mode == "time_weighted":
                out[i, 0, y, x] = p * tn  # events are in time order: the latest overwrites
            elif mode == "recency":
                out[i, 0, y, x] = tn
            elif mode == "time_surface":
                out[i, 0 if p > 0 else 1, y, x] = math.exp(-(t1 - t) / (tau or (t1 - t0)))
            else:
                pos = tn * (bins - 1)
                lo = min(int(math.floor(pos)), bins - 1)
                hi = min(lo + 1, bins - 1)
                out[i, lo, y, x] += p * (1 - (pos - lo))
                out[i, hi, y, x] += p * (pos - lo)
        if mode == "polarity":
            out[i].clamp_(-1, 1)
    return out.float()


@pytest.mark.parametrize("mode", ["count", "polarity", "time_weighted", "recency", "time_surface", "voxel_grid"])
def test_modes_match_the_loop_reference(mode):
    td, values, offsets, window = _batch()
    out = EventsToFrame(mode, sensor_size=(W, H))(td)["event_frame"]
    ref = _reference(values, offsets, window, mode)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, atol=1e-5)


def test_time_surface_with_fixed_tau():
    td, values, offsets, window = _batch(seed=1)
    out = EventsToFrame("time_surface", sensor_size=(W, H), tau_s=0.003)(td)["event_frame"]
    assert torch.allclose(out, _reference(values, offsets, window, "time_surface", tau=0.003), atol=1e-5)


def test_all_off_stream_sums_negative_in_voxel_grid():
    td, values, offsets, window = _batch(seed=2)
    values = values.clone()
    values[:, 3] = -1
    td.set("events", ev.from_csr(values, offsets))
    grid = EventsToFrame("voxel_grid", sensor_size=(W, H), num_bins=4)(td)["event_frame"]
    assert grid.shape == (3, 4, H, W)
    assert float(grid[0].sum()) == pytest.approx(-30, abs=1e-4) and float(grid[2].sum()) == pytest.approx(-45, abs=1e-4)
    assert (grid <= 0).all()


def test_window_end_maps_to_one():
    table = torch.tensor([[0.0, 0.0, 0.02, 1.0], [1.0, 0.0, 0.01, -1.0]])
    td = TensorDict(events=ev.from_csr(table, torch.tensor([0, 2])),
                    event_window=torch.tensor([[0.01, 0.02]], dtype=torch.float64), batch_size=[1])
    img = EventsToFrame("time_weighted", sensor_size=(2, 1))(td)["event_frame"]
    assert img.flatten().tolist() == [1.0, -0.0]


def test_in_env_spec_and_shape():
    for mode, ch in (("count", 2), ("time_weighted", 1), ("voxel_grid", 3)):
        env = TransformedEnv(MovingBarEnv(6, 9, seed=0),
                             Compose(EventSimulator(0.2), EventsToFrame(mode, num_bins=3), ExcludeTransform("events")))
        check_env_specs(env)
        assert env.rollout(3)["next", "event_frame"].shape == (3, ch, 6, 9)


def test_bad_arguments_and_events_outside_sensor():
    with pytest.raises(ValueError, match="mode must be one of"):
        EventsToFrame("histogram")
    td, *_ = _batch()
    with pytest.raises(ValueError, match="outside the 3x3 sensor"):
        EventsToFrame("count", sensor_size=(3, 3))(td)


def _one(values, window=(0.0, 1.0)):
    return torch.tensor(values), torch.tensor([0, len(values)]), torch.tensor([window], dtype=torch.float64)


@pytest.mark.parametrize("values, window, match", [
    ([[1.0, 0.0, float("nan"), 1.0]], (0.0, 1.0), "must be finite"),
    ([[1.0, 0.0, 0.5, 1.0]], (0.0, float("nan")), "event_window must be finite"),
    ([[1.0, 0.0, 0.5, 1.0]], (1.0, 0.0), "reversed"),
    ([[1.7, 0.0, 0.5, 1.0]], (0.0, 1.0), "integer pixel coordinates"),
    ([[1.0, 0.0, 0.5, 0.0]], (0.0, 1.0), "polarity must be"),
    ([[1.0, 0.0, 0.5, 5.0]], (0.0, 1.0), "polarity must be"),
    ([[1.0, 0.0, 1.5, 1.0]], (0.0, 1.0), "lie in their step's event_window"),
])
def test_event_contents_no_image_can_represent_are_refused(values, window, match):
    from evrl.transforms.frames import event_frame

    v, o, w = _one(values, window)
    for mode in ("count", "time_weighted", "voxel_grid"):
        with pytest.raises(ValueError, match=match):
            event_frame(v, o, w, 2, 1, mode)


def test_the_latest_event_is_the_latest_in_time_not_in_table_order():
    from evrl.transforms.frames import event_frame

    v, o, w = _one([[1.0, 0.0, 0.9, 1.0], [1.0, 0.0, 0.1, -1.0]])  # ON at 0.9 stored before OFF at 0.1
    assert event_frame(v, o, w, 2, 1, "time_weighted")[0, 0, 0].tolist() == pytest.approx([0.0, 0.9])
    assert event_frame(v, o, w, 2, 1, "recency")[0, 0, 0].tolist() == pytest.approx([0.0, 0.9])


def _blur_by_hand(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """A brute-force 2-D Gaussian convolution, zero outside the image, truncated at ceil(3 sigma)."""
    r = max(1, math.ceil(3 * sigma))
    h, w = img.shape[-2:]
    weights = {(dy, dx): math.exp(-(dy * dy + dx * dx) / (2 * sigma * sigma)) for dy in range(-r, r + 1)
               for dx in range(-r, r + 1)}
    total = sum(weights.values())
    out = torch.zeros_like(img, dtype=torch.float64)
    for y in range(h):
        for x in range(w):
            for (dy, dx), k in weights.items():
                if 0 <= y + dy < h and 0 <= x + dx < w:
                    out[..., y, x] += k / total * img[..., y + dy, x + dx].double()
    return out


@pytest.mark.parametrize("sigma", [0.5, 1.5, 3.0])
def test_gaussian_blur_equals_the_brute_force_convolution(sigma):
    img = (torch.rand(2, 1, 7, 9, generator=torch.Generator().manual_seed(1)) > 0.7).float()
    img[1] *= -1  # signed images (an OFF event) blur the same way
    out = gaussian_blur(img, sigma)
    assert out.shape == img.shape
    torch.testing.assert_close(out.double(), _blur_by_hand(img, sigma), rtol=0, atol=1e-6)
    assert gaussian_blur(img, 0.0) is img
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="sigma_px"):
            gaussian_blur(img, bad)
    with pytest.raises(ValueError, match=r"\[\.\.\., H, W\]"):
        gaussian_blur(torch.zeros(5), 1.0)
