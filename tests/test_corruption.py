"""PixelDropout, BackgroundActivity and ActivityScaledNoise: exact fractions, rates within 10%, per-episode masks,
time order, noise per active pixel."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, ExcludeTransform, SerialEnv, TransformedEnv, check_env_specs

from evrl import events as ev
from evrl.envs import MovingBarEnv
from evrl.transforms import ActivityScaledNoise, BackgroundActivity, EventSimulator, PadEvents, PixelDropout


def _every_pixel(w, h, n_envs=1, t=0.5):
    """One event at every pixel of every env."""
    idx = torch.arange(w * h).repeat(n_envs)
    table = torch.stack([(idx % w).float(), (idx // w).float(), torch.full_like(idx, 0, dtype=torch.float32) + t,
                         torch.ones(idx.numel())], -1)
    return table, torch.arange(n_envs + 1) * (w * h)


def test_pixel_dropout_removes_exactly_the_dead_pixels():
    w, h = 16, 12
    values, offsets = _every_pixel(w, h, n_envs=3)
    td = TensorDict(events=ev.from_csr(values, offsets), batch_size=[3])
    drop = PixelDropout(p=0.5, sensor_size=(w, h), seed=0)
    drop._reset(TensorDict(batch_size=[3]), td.clone())
    out = drop._call(td.clone())
    kept_v, kept_o = ev.to_csr(out["events"])
    assert kept_o.diff().tolist() == [w * h // 2] * 3
    seg = ev.segment_ids(kept_o)
    alive = ~drop.dead[seg, kept_v[:, 1].long() * w + kept_v[:, 0].long()]
    assert alive.all()  # only dead pixels were removed (and exactly half of them are dead)
    assert not torch.equal(drop.dead[0], drop.dead[1])  # each env has its own mask


def test_pixel_dropout_mask_fixed_within_episode_and_redrawn_at_reset():
    w, h = 8, 8
    drop = PixelDropout(p=0.3, sensor_size=(w, h), seed=1)
    values, offsets = _every_pixel(w, h, n_envs=2)
    td = TensorDict(events=ev.from_csr(values, offsets), batch_size=[2])
    drop._reset(TensorDict(batch_size=[2]), td.clone())
    first = drop.dead.clone()
    a = ev.to_csr(drop._call(td.clone())["events"])[0]
    b = ev.to_csr(drop._call(td.clone())["events"])[0]
    assert torch.equal(a, b)
    drop._reset(TensorDict(_reset=torch.tensor([[True], [False]]), batch_size=[2]), td.clone())
    assert not torch.equal(drop.dead[0], first[0]) and torch.equal(drop.dead[1], first[1])
    assert int(drop.dead.sum(1)[0]) == round(0.3 * 64)


def test_pixel_dropout_in_env_reads_sensor_size_from_spec():
    env = TransformedEnv(MovingBarEnv(8, 10, episode_steps=5, seed=0),
                         Compose(EventSimulator(0.2), PixelDropout(p=1.0), PadEvents(256)))
    check_env_specs(env)
    roll = env.rollout(4)
    assert int(roll["next", "events", "count"].sum()) == 0


def test_pixel_dropout_offline_one_mask_per_trajectory():
    w, h = 6, 5
    values, offsets = _every_pixel(w, h, n_envs=4)  # two trajectories of two steps
    td = ev.pack_into(TensorDict(batch_size=[2, 2]), "events", values, offsets)
    out = PixelDropout(p=0.5, sensor_size=(w, h), seed=0)(td)
    for b in range(2):
        s0, s1 = (ev.to_csr(out[b, i]["events"])[0] for i in range(2))
        assert torch.equal(s0, s1) and s0.shape[0] == 15


def test_pixel_dropout_rejects_events_outside_the_sensor():
    td = TensorDict(events=ev.from_csr(torch.tensor([[3.0, 5.0, 0.0, 1.0]]), torch.tensor([0, 1])), batch_size=[1])
    drop = PixelDropout(p=0.5, sensor_size=(4, 4), seed=0)
    with pytest.raises(ValueError, match=r"outside the 4x4 sensor: x in \[3, 3\], y in \[5, 5\]"):
        drop(td)


def test_pixel_dropout_bad_arguments():
    with pytest.raises(ValueError, match=r"p must be a fraction of pixels in \[0, 1\], got 1.5"):
        PixelDropout(p=1.5)
    td = TensorDict(events=ev.from_csr(*ev.empty(1)), batch_size=[1])
    with pytest.raises(ValueError, match="needs the sensor size"):
        PixelDropout(p=0.1)(td)


def test_background_activity_rate_and_order():
    w, h, rate = 32, 32, 5.0
    window = torch.tensor([[0.0, 0.5], [0.5, 1.0], [1.0, 1.0]], dtype=torch.float64)
    values, offsets = _every_pixel(w, h, n_envs=3, t=0.75)
    td = TensorDict(events=ev.from_csr(values, offsets), event_window=window, batch_size=[3])
    ba = BackgroundActivity(rate_hz=rate, sensor_size=(w, h), seed=0)
    totals = torch.zeros(3)
    for _ in range(20):
        out = ba(td)
        v, o = ev.to_csr(out["events"])
        totals += o.diff().float() - w * h
        for i in range(3):
            seg = v[o[i]:o[i + 1]]
            assert (seg[:, 2].diff() >= 0).all()
            noise_t = seg[:, 2][seg[:, 2] != 0.75]
            assert ((noise_t >= window[i, 0]) & (noise_t <= window[i, 1])).all()
    expected = rate * w * h * 0.5 * 20
    assert abs(float(totals[0]) - expected) / expected < 0.1
    assert abs(float(totals[1]) - expected) / expected < 0.1
    assert totals[2] == 0  # a window of length 0 (a reset step) gets no noise


def test_background_activity_polarity_balanced_and_pixels_uniform():
    w, h = 8, 8
    td = TensorDict(events=ev.from_csr(*ev.empty(1)), event_window=torch.tensor([[0.0, 100.0]], dtype=torch.float64),
                    batch_size=[1])
    v = ev.to_csr(BackgroundActivity(rate_hz=10.0, sensor_size=(w, h), seed=3)(td)["events"])[0]
    assert abs(float((v[:, 3] > 0).float().mean()) - 0.5) < 0.02
    per_pixel = torch.bincount((v[:, 1] * w + v[:, 0]).long(), minlength=w * h).float()
    assert per_pixel.min() > 0.8 * 1000 and per_pixel.max() < 1.2 * 1000


def test_background_activity_in_serial_env_with_partial_resets():
    base = SerialEnv(2, [functools.partial(MovingBarEnv, 8, 8, episode_steps=n, seed=n) for n in (2, 3)])
    env = TransformedEnv(base, Compose(EventSimulator(0.2), BackgroundActivity(50.0, seed=0), PadEvents(512)))
    check_env_specs(env)
    roll = env.rollout(6, break_when_any_done=False)
    assert int(roll["next", "events", "overflow"].sum()) == 0
    env2 = TransformedEnv(MovingBarEnv(8, 8, seed=0), Compose(EventSimulator(0.2), BackgroundActivity(1.0),
                                                              ExcludeTransform("events")))
    check_env_specs(env2)


def test_background_activity_bad_arguments():
    with pytest.raises(ValueError, match="rate_hz must be a finite non-negative number, got -1.0"):
        BackgroundActivity(rate_hz=-1.0)
    td = TensorDict(events=ev.from_csr(*ev.empty(1)), batch_size=[1])
    with pytest.raises(ValueError, match="event_window"):
        BackgroundActivity(rate_hz=1.0, sensor_size=(4, 4))(td)


def test_background_activity_gives_each_env_its_own_stream():
    """A partial reset of env 0 (its window of length 0 draws no noise) leaves env 1's later noise as it was."""
    def windows(rows):
        return TensorDict(events=ev.from_csr(torch.zeros(0, 4), torch.zeros(len(rows) + 1, dtype=torch.int64)),
                          event_window=torch.tensor(rows, dtype=torch.float64), batch_size=[len(rows)])

    def env1_noise(first_window_of_env0):
        noise = BackgroundActivity(2000.0, sensor_size=(8, 8), seed=3)
        noise._call(windows([first_window_of_env0, [0.0, 0.01]]))
        out = noise._call(windows([[0.01, 0.02], [0.01, 0.02]]))
        values, offsets = ev.to_csr(out["events"])
        return values[int(offsets[1]):int(offsets[2])]

    stepped, reset = env1_noise([0.0, 0.01]), env1_noise([0.0, 0.0])  # env 0 stepped, or reset (no noise)
    assert stepped.shape[0] > 0 and torch.equal(stepped, reset)


def test_pixel_dropout_per_step_masks_are_redrawn_every_step_with_the_exact_count():
    """redraw="step" (the paper code's semantics): each step its own mask of round(p * H * W) dead pixels, online
    and offline; over many steps every pixel fires at some point (none is permanently blind)."""
    w, h = 8, 8
    drop = PixelDropout(p=0.5, sensor_size=(w, h), seed=2, redraw="step")
    values, offsets = _every_pixel(w, h, n_envs=2)
    td = TensorDict(events=ev.from_csr(values, offsets), batch_size=[2])
    drop._reset(TensorDict(batch_size=[2]), td.clone())
    kept = []
    for _ in range(20):
        v, o = ev.to_csr(drop._call(td.clone())["events"])
        assert o.diff().tolist() == [32, 32]
        kept.append(v[: int(o[1])])
    assert not torch.equal(kept[0], kept[1])
    fired = torch.zeros(w * h, dtype=torch.bool)
    for v in kept:
        fired[(v[:, 1] * w + v[:, 0]).long()] = True
    assert bool(fired.all())
    offline = ev.pack_into(TensorDict(batch_size=[1, 2]), "events", values, offsets)
    out = PixelDropout(p=0.5, sensor_size=(w, h), seed=0, redraw="step")(offline)
    s0, s1 = (ev.to_csr(out[0, i]["events"])[0] for i in range(2))
    assert s0.shape[0] == s1.shape[0] == 32 and not torch.equal(s0, s1)
    with pytest.raises(ValueError, match="redraw must be"):
        PixelDropout(p=0.5, redraw="event")


def _active(w, h, counts, t=0.25):
    """Row i: events at the first ``counts[i]`` pixels (two at pixel 0, so events != active pixels)."""
    rows, offs = [], [0]
    for n in counts:
        idx = torch.cat([torch.zeros(1, dtype=torch.long), torch.arange(n)]) if n else torch.zeros(0, dtype=torch.long)
        rows.append(torch.stack([(idx % w).float(), (idx // w).float(), torch.full((idx.numel(),), t),
                                 torch.ones(idx.numel())], -1))
        offs.append(offs[-1] + idx.numel())
    return torch.cat(rows), torch.tensor(offs)


def test_activity_scaled_noise_is_level_events_per_active_pixel_per_step():
    w, h, level = 32, 32, 0.5
    counts = [0, 10, 200]
    values, offsets = _active(w, h, counts)
    window = torch.tensor([[0.0, 0.005], [0.0, 0.005], [0.0, 0.5]], dtype=torch.float64)  # the length does not matter
    td = TensorDict(events=ev.from_csr(values, offsets), event_window=window, batch_size=[3])
    noise = ActivityScaledNoise(level=level, sensor_size=(w, h), seed=0)
    totals, trials = torch.zeros(3), 200
    for _ in range(trials):
        v, o = ev.to_csr(noise(td)["events"])
        totals += (o.diff() - offsets.diff()).float()
        for i in range(3):
            assert (v[o[i]:o[i + 1], 2].diff() >= 0).all()  # merged in time order
    # binomial over 1024 pixels with p = level * active / 1024: mean level * active (active 0, 10, 200 pixels)
    assert totals[0] == 0
    for i, active in ((1, 10), (2, 200)):
        mean, sd = level * active, (level * active * (1 - level * active / (w * h))) ** 0.5
        assert abs(float(totals[i]) / trials - mean) < 4 * sd / trials ** 0.5
    assert noise.saturated_steps == 0


def test_activity_scaled_noise_saturates_loudly_and_refuses_a_negative_level(caplog):
    w, h = 4, 4
    values, offsets = _active(w, h, [16])
    td = TensorDict(events=ev.from_csr(values, offsets), event_window=torch.tensor([[0.0, 1.0]]), batch_size=[1])
    noise = ActivityScaledNoise(level=2.0, sensor_size=(w, h), seed=0)
    out = noise(td)["events"]
    assert out.offsets().tolist() == [0, 17 + 16]  # every pixel fired once: the most there is
    assert noise.saturated_steps == 1 and "asked for more noise than pixels" in caplog.text
    with pytest.raises(ValueError, match=r"level must be >= 0 \(noise events per active pixel per step\), got -0.1"):
        ActivityScaledNoise(level=-0.1)
    assert ActivityScaledNoise(level=0.0, sensor_size=(w, h))(td)["events"].offsets().tolist() == [0, 17]
