"""EventSimulator: golden cases with analytic answers, a brute-force reference, envs, noise, errors."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, ExcludeTransform, SerialEnv, TransformedEnv, check_env_specs

from evrl import events as ev
from evrl._reference import reference_events
from evrl.envs import MovingBarEnv
from evrl.transforms import EventSimulator, PadEvents

EPS = 1e-3


def _video(log_frames, times):
    """Float intensity frames whose ``log(I + EPS)`` are ``log_frames`` ``[T, H, W]``."""
    log_frames = torch.as_tensor(log_frames, dtype=torch.float64)
    frames = (torch.exp(log_frames) - EPS).float()
    t = torch.as_tensor(times, dtype=torch.float64)[:, None]
    return TensorDict(pixels=frames, time=t, batch_size=[len(t)])


def _events(out):
    return ev.to_csr(out["events"])


def test_slow_ramp_gives_exactly_five_on_events():
    base = math.log(0.1 + EPS)
    logs = (base + 0.1 * torch.arange(11.0, dtype=torch.float64))[:, None, None]
    values, offsets = _events(EventSimulator(0.2, log_eps=EPS)(_video(logs, torch.arange(11) * 0.01)))
    assert values.shape[0] == 5
    assert (values[:, ev.P] == 1).all()
    assert offsets.diff().tolist() == [0, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1]


@pytest.mark.parametrize("step, expected", [(0.45, 2), (0.65, 3)])
def test_one_big_step_gives_every_crossing(step, expected):
    base = math.log(0.1 + EPS)
    logs = torch.tensor([base, base + step])[:, None, None]
    values, _ = _events(EventSimulator(0.2, log_eps=EPS)(_video(logs, [0.0, 0.001])))
    assert values.shape[0] == expected
    # crossing k of a +step jump in 1 ms happens at k * 0.2 / step ms
    expect_t = torch.tensor([k * 0.2 / step * 1e-3 for k in range(1, expected + 1)])
    assert torch.allclose(values[:, ev.T].double(), expect_t.double(), atol=1e-7)


def test_off_events_and_separate_thresholds():
    base = math.log(0.5 + EPS)
    logs = torch.tensor([base, base - 0.65, base - 0.65 + 0.65])[:, None, None]
    values, offsets = _events(EventSimulator(0.3, threshold_off=0.2, log_eps=EPS)(_video(logs, [0.0, 0.001, 0.002])))
    # down 0.65 with C_off 0.2: 3 OFF (ref at -0.6); up 0.65 to 0 relative: crossings of -0.3, 0.0 -> 2 ON
    assert offsets.diff().tolist() == [0, 3, 2]
    assert values[:3, ev.P].tolist() == [-1, -1, -1] and values[3:, ev.P].tolist() == [1, 1]


def test_crossing_times_are_per_pixel_not_spaced_by_the_busiest_pixel():
    base = math.log(0.01 + EPS)
    t0, dt = 0.5, 1e-3
    logs = torch.full((2, 1, 2), base, dtype=torch.float64)
    logs[1, 0, 0] += 1.01
    logs[1, 0, 1] += 2.01
    values, _ = _events(EventSimulator(0.2, log_eps=EPS)(_video(logs, [t0, t0 + dt])))
    for x, d_l in ((0, 1.01), (1, 2.01)):
        mine = values[values[:, ev.X] == x]
        n = int(d_l / 0.2)
        assert mine.shape[0] == n
        expect = torch.tensor([t0 + k * 0.2 / d_l * dt for k in range(1, n + 1)], dtype=torch.float64)
        assert (mine[:, ev.T].double() - expect).abs().max() < 1e-6


def test_black_pixel_gives_no_nan():
    frames = torch.zeros(3, 4, 4, dtype=torch.uint8)
    frames[2, 1, 1] = 255
    td = TensorDict(pixels=frames, time=torch.tensor([[0.0], [0.01], [0.02]], dtype=torch.float64), batch_size=[3])
    values, offsets = _events(EventSimulator(0.2)(td))
    assert torch.isfinite(values).all()
    assert offsets.diff().tolist()[:2] == [0, 0]
    assert int(math.log((1 + 1e-3) / 1e-3) / 0.2) == values.shape[0]  # log(1 + eps) - log(eps) in steps of 0.2


def test_x_is_the_column_and_y_the_row():
    frames = torch.zeros(2, 6, 9)
    frames[1, 4, 7] = 1.0  # row 4, column 7
    td = TensorDict(pixels=frames, time=torch.tensor([[0.0], [0.01]], dtype=torch.float64), batch_size=[2])
    values, _ = _events(EventSimulator(0.5)(td))
    assert set(values[:, ev.X].tolist()) == {7.0} and set(values[:, ev.Y].tolist()) == {4.0}


def test_linlog_response_is_linear_in_the_dark_and_increasing():
    sim = EventSimulator(0.2, intensity_response="linlog", linlog_threshold=0.1)
    i = torch.tensor([0.0, 0.05, 0.1, 0.5])
    out = sim.log_intensity(i)
    # below the threshold: the tangent of log at 0.1 (value log 0.1, slope 1 / 0.1)
    assert torch.allclose(out[:3], math.log(0.1) + (i[:3] - 0.1) / 0.1)
    assert torch.allclose(out[3], torch.log(i[3]))
    dense = sim.log_intensity(torch.linspace(0, 1, 10001))
    assert bool((dense.diff() > 0).all())  # monotonic: brighter is always a higher response
    # a dark pixel brightening from 2 to 18 DN emits ON events only
    frames = torch.tensor([[[2]], [[18]]], dtype=torch.uint8).expand(2, 1, 1).reshape(2, 1, 1)
    td = TensorDict(pixels=frames, time=torch.tensor([[0.0], [0.01]], dtype=torch.float64), batch_size=[2])
    values, _ = _events(sim(td))
    assert values.shape[0] > 0 and bool((values[:, ev.P] == 1).all())


def _random_walk(t_len, h, w, seed):
    g = torch.Generator().manual_seed(seed)
    logs = torch.zeros(t_len, h, w, dtype=torch.float64)
    logs[0] = torch.rand(h, w, generator=g, dtype=torch.float64) * 2 - 4
    steps = (torch.rand(t_len - 1, h, w, generator=g, dtype=torch.float64) - 0.5) * 1.2
    steps[: t_len // 3] = 0.0  # static first, then moving
    logs[1:] = logs[0] + steps.cumsum(0)
    return logs


def test_matches_the_brute_force_reference():
    logs = _random_walk(12, 5, 7, seed=3)
    times = torch.cumsum(torch.rand(12, dtype=torch.float64) * 0.01 + 1e-3, 0)
    sim = EventSimulator(0.2, threshold_off=0.25, log_eps=EPS)
    values, offsets = _events(sim(_video(logs, times)))
    video_logs = sim.log_intensity(_video(logs, times)["pixels"]).double().numpy()
    expected = reference_events(video_logs, times.numpy(), 0.2, 0.25)
    assert offsets.diff().tolist() == [len(e) for e in expected]
    ref = torch.from_numpy(np.concatenate(expected))
    assert torch.equal(values[:, [0, 1, 3]].double(), ref[:, [0, 1, 3]])
    assert (values[:, ev.T].double() - ref[:, 2]).abs().max() < 1e-6


def test_count_conservation_on_monotonic_motion():
    logs = torch.zeros(20, 6, 6, dtype=torch.float64)
    rate = torch.linspace(-0.2, 0.25, 36, dtype=torch.float64).reshape(6, 6)
    logs[:] = -3.05
    logs[8:] += rate * torch.arange(1, 13, dtype=torch.float64)[:, None, None]  # static 8 frames, then ramps
    sim = EventSimulator(0.2, log_eps=EPS)
    values, _ = _events(sim(_video(logs, torch.arange(20) * 0.005)))
    total = torch.zeros(6, 6)
    total.index_put_((values[:, ev.Y].long(), values[:, ev.X].long()), values[:, ev.P], accumulate=True)
    d_l = sim.log_intensity(_video(logs, torch.arange(20) * 0.005)["pixels"][[0, -1]]).double().diff(dim=0)[0]
    expected = torch.sign(d_l) * torch.floor(d_l.abs() / 0.2 + 1e-4)
    assert torch.equal(total.double(), expected)


def test_events_sorted_in_time_within_each_step():
    logs = _random_walk(10, 16, 16, seed=5)
    values, offsets = _events(EventSimulator(0.15, log_eps=EPS)(_video(logs, torch.arange(10) * 0.01)))
    for i in range(10):
        seg = values[offsets[i]:offsets[i + 1], ev.T]
        assert (seg.diff() >= 0).all()


def test_forward_on_batched_trajectories_equals_each_trajectory():
    a, b = _video(_random_walk(6, 4, 5, 1), torch.arange(6) * 0.01), _video(_random_walk(6, 4, 5, 2), torch.arange(6) * 0.02)
    sim = EventSimulator(0.2, log_eps=EPS)
    both = sim(torch.stack([a, b]))
    assert both.batch_size == (2, 6)
    for i, one in enumerate((a, b)):
        v1, o1 = _events(sim(one))
        v2, o2 = ev.to_csr(both[i]["events"])
        assert torch.equal(v1, v2) and torch.equal(o1, o2)
        assert torch.equal(both[i]["event_window"], sim(one)["event_window"])


def _bar_env(episode_steps=6, seed=0, **kw):
    return MovingBarEnv(height=8, width=10, episode_steps=episode_steps, seed=seed, **kw)


def test_stepping_an_env_equals_forward_on_its_frames():
    env = TransformedEnv(_bar_env(episode_steps=8), Compose(EventSimulator(0.2)))
    td = env.reset()
    steps, frames, times = [], [td["pixels"]], [td["time"]]
    for _ in range(5):
        td = env.rand_step(td)
        steps.append(ev.to_csr(td["next", "events"]))
        frames.append(td["next", "pixels"])
        times.append(td["next", "time"])
        td = td["next"]
    video = TensorDict(pixels=torch.stack(frames), time=torch.stack(times), batch_size=[6])
    v_off, o_off = _events(EventSimulator(0.2)(video))
    v_env, o_env = ev.concat_segments([v for v, _ in steps], [o for _, o in steps])
    assert torch.equal(v_env, v_off[int(o_off[1]):])
    assert int(v_env.shape[0]) > 0


def test_env_specs_pass_with_events_consumed_or_padded():
    check_env_specs(TransformedEnv(_bar_env(), Compose(EventSimulator(0.2), ExcludeTransform("events"))))
    check_env_specs(TransformedEnv(_bar_env(), Compose(EventSimulator(0.2), PadEvents(256))))


def test_partial_reset_under_serial_env():
    """Two envs with different episode lengths: each episode's events equal the offline simulation of it."""
    lengths = (3, 5)
    base = SerialEnv(2, [functools.partial(_bar_env, episode_steps=n, seed=i) for i, n in enumerate(lengths)])
    env = TransformedEnv(base, Compose(EventSimulator(0.2), PadEvents(512)))
    check_env_specs(env)
    roll = env.rollout(12, break_when_any_done=False)
    assert roll.batch_size == (2, 12)
    for b, n in enumerate(lengths):
        episodes = 12 // n
        for k in range(episodes):
            sl = slice(k * n, (k + 1) * n)
            frames = torch.cat([roll[b, sl.start]["pixels"][None], roll[b, sl]["next", "pixels"]])
            times = torch.cat([roll[b, sl.start]["time"][None], roll[b, sl]["next", "time"]])
            assert float(times[0]) == 0.0  # the episode starts afresh after the reset
            offline = EventSimulator(0.2)(TensorDict(pixels=frames, time=times, batch_size=[n + 1]))
            v_off, o_off = _events(offline)
            v_env, o_env = ev.from_padded(roll[b, sl]["next", "events", "xytp"], roll[b, sl]["next", "events", "count"])
            assert roll[b, sl]["next", "events", "overflow"].sum() == 0
            assert torch.equal(o_env, o_off[1:] - o_off[1])
            assert torch.equal(v_env, v_off)


def test_reset_step_emits_no_events_and_other_rows_keep_their_state():
    sim = EventSimulator(0.2)
    frames = torch.rand(2, 4, 4)
    td = TensorDict(pixels=frames, time=torch.zeros(2, 1, dtype=torch.float64), batch_size=[2])
    out = sim._reset(td.empty(), td.clone())
    assert out["events"].offsets().tolist() == [0, 0, 0]
    step = TensorDict(pixels=(frames * 0.5), time=torch.full((2, 1), 0.01, dtype=torch.float64), batch_size=[2])
    stepped = sim._call(step.clone())
    n_row0 = int(stepped["events"].offsets()[1])
    assert n_row0 > 0
    # reset row 1 only: it emits nothing, row 0 repeats its last observation
    reset_in = TensorDict(_reset=torch.tensor([[False], [True]]), batch_size=[2])
    new = TensorDict(pixels=torch.rand(2, 4, 4), time=torch.tensor([[0.01], [0.0]], dtype=torch.float64), batch_size=[2])
    out = sim._reset(reset_in, new)
    assert out["events"].offsets().tolist() == [0, n_row0, n_row0]
    assert torch.equal(sim._state.last_log[0], sim.log_intensity(frames[0] * 0.5).reshape(-1))


# --------------------------------------------------------------------------- realism knobs
def _static(t_len=101, size=64, hz=100.0, value=0.5):
    frames = torch.full((t_len, size, size), value)
    return TensorDict(pixels=frames, time=(torch.arange(t_len, dtype=torch.float64) / hz)[:, None], batch_size=[t_len])


def _rate(out, size=64, seconds=1.0):
    values, _ = _events(out)
    return values.shape[0] / (size * size * seconds), values


def test_noise_off_by_default_on_static_scene():
    assert _rate(EventSimulator(0.2)(_static()))[0] == 0.0


def test_leak_rate():
    rate, values = _rate(EventSimulator(0.2, leak_rate_hz=5.0, seed=0)(_static()))
    assert abs(rate - 5.0) / 5.0 < 0.1
    assert (values[:, ev.P] == 1).all()  # leak events are ON events


def test_shot_noise_rate():
    rate, values = _rate(EventSimulator(0.2, shot_noise_rate_hz=4.0, seed=1)(_static()))
    assert abs(rate - 4.0) / 4.0 < 0.1
    assert abs(float((values[:, ev.P] > 0).float().mean()) - 0.5) < 0.05


def test_hot_pixel_rate_and_location():
    sim = EventSimulator(0.2, hot_pixel_fraction=0.01, hot_pixel_rate_hz=100.0, seed=2)
    values, _ = _events(sim(_static()))
    hot = sim._sensor["hot"]
    assert hot.numel() == round(0.01 * 64 * 64)
    pix = values[:, ev.Y].long() * 64 + values[:, ev.X].long()
    assert set(pix.tolist()) <= set(hot.tolist())
    per_hot = values.shape[0] / hot.numel()
    assert abs(per_hot - 100.0) / 100.0 < 0.1


def test_threshold_mismatch_is_per_pixel_and_fixed():
    sim = EventSimulator(0.2, threshold_sigma=0.1, seed=3)
    logs = torch.zeros(2, 32, 32, dtype=torch.float64) - 3
    logs[1] += 1.5
    values, _ = _events(sim(_video(logs, [0.0, 0.01])))
    c_on = sim._sensor["c_on"].reshape(32, 32)
    assert abs(float(c_on.std()) / 0.2 - 0.1) < 0.015 and abs(float(c_on.mean()) - 0.2) < 0.005
    counts = torch.zeros(32, 32)
    counts.index_put_((values[:, ev.Y].long(), values[:, ev.X].long()), torch.ones(values.shape[0]), accumulate=True)
    d_l = sim.log_intensity(_video(logs, [0.0, 0.01])["pixels"]).diff(dim=0)[0]
    assert torch.equal(counts, torch.floor(d_l / c_on + 1e-4))
    before = c_on.clone()
    sim(_video(logs, [0.0, 0.01]))
    assert torch.equal(sim._sensor["c_on"].reshape(32, 32), before)


def test_refractory_period():
    base = math.log(0.01 + EPS)
    logs = torch.tensor([base, base + 2.0, base + 4.0])[:, None, None]  # 10 crossings per 1 ms step
    sim = EventSimulator(0.2, log_eps=EPS, refractory_s=0.25e-3)
    values, offsets = _events(sim(_video(logs, [0.0, 1e-3, 2e-3])))
    # step 1: crossings at 0.1k ms -> kept k = 1, 4, 7, 10; step 2: at 1 + 0.1k ms, allowed from 1.25 ms
    assert offsets.diff().tolist() == [0, 4, 3]
    expect = torch.tensor([0.1, 0.4, 0.7, 1.0, 1.3, 1.6, 1.9], dtype=torch.float64) * 1e-3
    assert (values[:, ev.T].double() - expect).abs().max() < 1e-6


def test_seeded_noise_is_reproducible():
    kw = dict(shot_noise_rate_hz=2.0, leak_rate_hz=1.0, hot_pixel_fraction=0.01, hot_pixel_rate_hz=20.0)
    a = _events(EventSimulator(0.2, seed=7, **kw)(_static(21)))[0]
    b = _events(EventSimulator(0.2, seed=7, **kw)(_static(21)))[0]
    c = _events(EventSimulator(0.2, seed=8, **kw)(_static(21)))[0]
    assert torch.equal(a, b) and not torch.equal(a, c)


# --------------------------------------------------------------------------- bad input
def _td(pixels, time):
    return TensorDict(pixels=pixels, time=time, batch_size=[pixels.shape[0]])


T2 = torch.tensor([[0.0], [0.01]], dtype=torch.float64)


@pytest.mark.parametrize(
    "pixels, time, match",
    [
        (torch.rand(2, 4), T2, r"'pixels' must be \[\*B, H, W, 3\].*shape \(2, 4\)"),
        (torch.rand(2, 4, 4, 2), T2, r"'pixels' must be.*\(2, 4, 4, 2\)"),
        (torch.zeros(2, 4, 4, dtype=torch.int32), T2, "uint8 or floating point, got dtype torch.int32"),
        (torch.full((2, 4, 4), float("nan")), T2, "NaN"),
        (-torch.rand(2, 4, 4), T2, "negative intensities"),
        (torch.rand(2, 4, 4), torch.tensor([[0.0], [0.0]], dtype=torch.float64), "increase strictly"),
        (torch.rand(2, 4, 4), torch.zeros(2, 3, dtype=torch.float64), r"'time' must be a float tensor of shape \(2, 1\)"),
    ],
)
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_bad_input_is_a_clear_error(pixels, time, match, backend):
    with pytest.raises(ValueError, match=match):
        EventSimulator(0.2, backend=backend)(_td(pixels, time))


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="threshold must be a finite positive number, got 0.0"):
        EventSimulator(0.0)
    with pytest.raises(ValueError, match="intensity_response"):
        EventSimulator(0.2, intensity_response="exp")
    with pytest.raises(RuntimeError, match="before any reset"):
        EventSimulator(0.2)._call(_td(torch.rand(2, 4, 4), T2))


def test_a_step_over_the_event_budget_is_refused_counting_its_events():
    # one 8x8 flash from black to white: log(1 + eps) - log(eps) over a 0.2 threshold crosses ~69 levels per pixel
    frames = torch.stack([torch.zeros(8, 8), torch.ones(8, 8)])
    td = TensorDict(pixels=frames, time=torch.tensor([[0.0], [0.01]], dtype=torch.float64), batch_size=[2])
    expected = 64 * int((math.log(1 + 1e-3) - math.log(1e-3)) / 0.2 + 1e-9)
    values, _ = _events(EventSimulator(0.2, log_eps=1e-3, max_events_per_step=expected)(td))
    assert values.shape[0] == expected  # at the budget: every event
    with pytest.raises(RuntimeError, match=f"would emit {expected} threshold crossings in 1 env"):
        EventSimulator(0.2, log_eps=1e-3, max_events_per_step=expected - 1)(td)
    with pytest.raises(ValueError, match="max_events_per_step"):
        EventSimulator(0.2, max_events_per_step=0)


# ---------------------------------------------------------------- the numba step against the torch reference
def _stepped(backend, log_frames, n_env, reset_at=(), **kw):
    """Step a simulator through ``log_frames`` ``[T, N, H, W]`` (log intensities, as luminance), with partial
    resets of env 0 at the steps ``reset_at``; return each step's (values, offsets) and the final state."""
    sim = EventSimulator(0.2, log_eps=1e-9, seed=0, backend=backend, **kw)
    frames = torch.exp(log_frames).clamp(max=1.0)
    t = lambda i: torch.full((n_env, 1), i / 200.0, dtype=torch.float64)  # noqa: E731
    sim._reset(TensorDict(batch_size=[n_env]), TensorDict(pixels=frames[0], time=t(0), batch_size=[n_env]))
    out = []
    for i in range(1, frames.shape[0]):
        if i in reset_at:
            mask = torch.zeros(n_env, 1, dtype=torch.bool)
            mask[0] = True
            sim._reset(TensorDict(_reset=mask, batch_size=[n_env]),
                       TensorDict(pixels=frames[i], time=t(i), batch_size=[n_env]))
            continue
        td = sim._call(TensorDict(pixels=frames[i], time=t(i), batch_size=[n_env]))
        out.append(ev.to_csr(td["events"]))
    return out, sim._state


@pytest.mark.parametrize("kw", [{}, {"threshold_off": 0.3}, {"leak_rate_hz": 5.0}, {"leak_rate_hz": 0.7},
                                {"threshold_sigma": 0.1}, {"intensity_response": "linlog"}])
def test_numba_step_equals_the_torch_reference_bit_for_bit(kw):
    log_frames = torch.stack([_random_walk(25, 16, 12, seed=s) for s in range(3)], 1) - 1.5  # [T, 3, H, W]
    ref, ref_state = _stepped("torch", log_frames, 3, reset_at=(9,), **kw)
    fast, fast_state = _stepped("numba", log_frames, 3, reset_at=(9,), **kw)
    assert sum(v.shape[0] for v, _ in ref) > 1000  # a busy scene: many crossings per pixel and step
    for (v_ref, o_ref), (v_fast, o_fast) in zip(ref, fast, strict=True):
        assert torch.equal(o_fast, o_ref)
        assert torch.equal(v_fast, v_ref)
    assert torch.equal(fast_state.ref, ref_state.ref) and torch.equal(fast_state.last_log, ref_state.last_log)


@pytest.fixture
def parallel_kernels(monkeypatch):
    """The numba step's parallel kernels (over envs) at any size: they run from PARALLEL_PIXELS env-pixels on and
    with more than one torch thread; the serial twins otherwise."""
    from evrl.transforms import simulator_kernels

    monkeypatch.setattr(simulator_kernels, "PARALLEL_PIXELS", 0)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("kw", [{}, {"leak_rate_hz": 5.0}])
def test_numba_parallel_step_equals_the_torch_reference_bit_for_bit(kw, parallel_kernels):
    test_numba_step_equals_the_torch_reference_bit_for_bit(kw)


@pytest.mark.parametrize("parallel", [False, True])
def test_numba_step_keeps_the_event_budget(parallel, request):
    if parallel:
        request.getfixturevalue("parallel_kernels")
    flash = torch.tensor([0.05, 1.0])[:, None, None, None].expand(2, 2, 8, 8)
    for backend in ("torch", "numba"):
        # floor(ln(1 / 0.05) / 0.2) = 14 crossings per pixel, x 64 pixels x 2 envs
        with pytest.raises(RuntimeError, match="would emit 1792 threshold crossings in 2 env"):
            _stepped(backend, torch.log(flash), 2, max_events_per_step=100)


def test_numba_backend_refuses_what_it_does_not_model():
    with pytest.raises(ValueError, match="refractory_s"):
        EventSimulator(0.2, refractory_s=1e-3, backend="numba")
    with pytest.raises(ValueError, match="backend must be one of"):
        EventSimulator(0.2, backend="fast")
    assert not EventSimulator(0.2, shot_noise_rate_hz=1.0)._uses_kernel(torch.zeros(1, 4))  # auto: torch for noise


def test_rgb8_luminance_kernel_equals_the_float_path_on_every_colour():
    """uint8 RGB frames take a fused table kernel; on all 2^24 colours it gives, bit for bit, the float path's
    ``(r w_r + g w_g) + b w_b`` of ``u8 / 255`` (so the events do not depend on how a renderer hands its frames
    over), which is also the per-channel sum written out here."""
    from evrl.transforms._common import BT601, luminance

    v = torch.arange(2 ** 24, dtype=torch.int64)
    rgb = torch.stack([v >> 16, (v >> 8) & 255, v & 255], -1).to(torch.uint8).reshape(4096, 4096, 3)
    fused = luminance(rgb, 0)
    c = rgb.float() / 255.0
    w = torch.tensor(BT601, dtype=torch.float32)
    assert fused.dtype == torch.float32 and fused.shape == (4096, 4096)
    assert torch.equal(fused, luminance(c, 0))
    assert torch.equal(fused, (c[..., 0] * w[0] + c[..., 1] * w[1]) + c[..., 2] * w[2])
    batched = luminance(rgb[:6].reshape(2, 3, 64, 64, 3), 2)  # two batch dims
    assert batched.shape == (2, 3, 64, 64) and torch.equal(batched, fused[:6].reshape(2, 3, 64, 64))
    assert torch.equal(luminance(rgb[:, ::2], 0), fused[:, ::2])  # a non-contiguous view


# ------------------------------------------------ the numba backend's lean env step against the torch reference
def _frames_as(kind: str, log_frames: torch.Tensor) -> torch.Tensor:
    """``log_frames`` ``[T, *B, H, W]`` as what a renderer hands over: float / uint8, grey / RGB (a colour cast
    whose luminance moves with the log frame)."""
    grey = torch.exp(log_frames).clamp(max=1.0).float()
    if kind.endswith("rgb"):
        grey = torch.stack([grey, grey.sqrt(), grey * grey], -1)
    return (grey * 255).round().to(torch.uint8) if kind.startswith("u8") else grey


def _stepped_raw(backend, frames, batch, reset_at=(), **kw):
    """Step an env-step simulator through ``frames`` ``[T, *batch, ...]`` (partial resets of the first env at
    ``reset_at``); return each step's (values, offsets, window), the final sensor state and, per step, whether
    the lean path took it."""
    sim = EventSimulator(0.2, seed=0, backend=backend, **kw)
    lean, lean_step = [], sim._lean_step
    sim._lean_step = lambda td: lean.append(lean_step(td)) or lean[-1]
    t = lambda i: torch.full((*batch, 1), i / 200.0, dtype=torch.float64)  # noqa: E731
    sim._reset(TensorDict(batch_size=batch), TensorDict(pixels=frames[0], time=t(0), batch_size=batch))
    out = []
    for i in range(1, frames.shape[0]):
        if i in reset_at:
            mask = torch.zeros(*batch, 1, dtype=torch.bool)
            mask.view(-1)[0] = True
            sim._reset(TensorDict(_reset=mask, batch_size=batch),
                       TensorDict(pixels=frames[i], time=t(i), batch_size=batch))
            continue
        td = sim._call(TensorDict(pixels=frames[i], time=t(i), batch_size=batch))
        events = td["events"] if len(batch) == 1 else td.get("events")
        out.append((ev.to_csr(events) if len(batch) == 1 else (events, None), td["event_window"]))
    return out, sim._state, [r is not None for r in lean]


@pytest.mark.parametrize("kind", ["float", "float_rgb", "u8", "u8_rgb"])
@pytest.mark.parametrize("batch", [(3,), ()])
def test_lean_env_step_equals_the_torch_reference_for_every_input_kind(kind, batch):
    """The numba backend's env step (one compiled pass for luminance + eps and the times, torch's log in place,
    the kernel) against the torch path on the same frames, bit for bit: events, windows, sensor state."""
    n = math.prod(batch)
    log_frames = torch.stack([_random_walk(16, 12, 10, seed=s) for s in range(n)], 1) - 1.5  # [T, n, H, W]
    frames = _frames_as(kind, log_frames.reshape(16, *batch, 12, 10))
    kw = {"reset_at": (6,)} if batch else {}
    ref, ref_state, _ = _stepped_raw("torch", frames, batch, **kw)
    fast, fast_state, took_lean = _stepped_raw("numba", frames, batch, **kw)
    assert all(took_lean) and len(took_lean) == len(fast)
    assert sum(v.shape[0] for (v, _), _ in ref) > 200
    for ((v_ref, o_ref), w_ref), ((v_fast, o_fast), w_fast) in zip(ref, fast, strict=True):
        assert torch.equal(v_fast, v_ref) and torch.equal(w_fast, w_ref)
        assert (o_ref is None) == (o_fast is None) and (o_ref is None or torch.equal(o_fast, o_ref))
    for name in ("ref", "last_log", "t"):
        assert torch.equal(getattr(fast_state, name), getattr(ref_state, name)), name


def test_lean_env_step_falls_back_on_views_and_float64_and_keeps_to_the_reference():
    """Frames the lean path does not take (a non-contiguous view, float64, linlog) go the general way with the
    reference's events; steps that alternate between the two ways keep the sensor state the reference's."""
    log_frames = torch.stack([_random_walk(10, 8, 6, seed=s) for s in range(2)], 1) - 1.5
    grey = torch.exp(log_frames).clamp(max=1.0).float()
    wide = torch.stack([grey, grey], -1)[..., 0]  # [T, 2, H, W], not contiguous
    assert not wide[3].is_contiguous()
    for frames, kw in ((wide, {}), (grey.double(), {}), (grey, {"intensity_response": "linlog"})):
        ref, _, _ = _stepped_raw("torch", frames, (2,), **kw)
        fast, _, took_lean = _stepped_raw("numba", frames, (2,), **kw)
        assert not any(took_lean)
        for ((v_ref, o_ref), _), ((v_fast, o_fast), _) in zip(ref, fast, strict=True):
            assert torch.equal(v_fast, v_ref) and torch.equal(o_fast, o_ref)
    mixed = torch.stack([wide[i] if i % 2 else grey[i] for i in range(10)])  # contiguous and strided steps
    mixed_steps = [wide[i] if i % 2 else grey[i] for i in range(10)]
    _, ref_state, _ = _stepped_raw("torch", mixed, (2,))
    sim = EventSimulator(0.2, seed=0, backend="numba")
    t = lambda i: torch.full((2, 1), i / 200.0, dtype=torch.float64)  # noqa: E731
    sim._reset(TensorDict(batch_size=[2]), TensorDict(pixels=mixed_steps[0], time=t(0), batch_size=[2]))
    for i in range(1, 10):
        sim._call(TensorDict(pixels=mixed_steps[i], time=t(i), batch_size=[2]))
    assert torch.equal(sim._state.ref, ref_state.ref) and torch.equal(sim._state.t, ref_state.t)


def _partly_static(t_len: int, n_env: int, seed: int) -> torch.Tensor:
    """Log frames ``[T, N, 12, 10]`` of a static background with a bright bar that moves one column every other step
    (steps where no pixel changes, pixels that fire and then stay) and a pixel that flips between two values."""
    g = torch.Generator().manual_seed(seed)
    logs = (torch.rand(1, n_env, 12, 10, generator=g) * 2 - 4).repeat(t_len, 1, 1, 1)
    for i in range(t_len):
        logs[i, :, 2:9, (i // 2) % 10] += 1.3
        logs[i, :, 11, 0] += 0.9 * (i % 3 == 0)
    return logs


@pytest.mark.parametrize("kind", ["float", "u8_rgb"])
@pytest.mark.parametrize("kw", [{}, {"threshold_sigma": 0.1}])
def test_lean_step_visits_only_pixels_that_can_fire_and_equals_the_reference(kind, kw):
    """Without a leak the lean step logs and steps only the pixels whose luminance changed or that emitted events in
    the last step. Through partial resets, a step the general path takes (a strided view), a step refused over the
    event budget, its events, windows and sensor state stay the torch reference's bit for bit, and a step whose
    frame repeats the last one visits only the last step's firing pixels."""
    n_env, t_len = 3, 18
    frames = _frames_as(kind, _partly_static(t_len, n_env, seed=1))
    t = lambda i: torch.full((n_env, 1), i / 200.0, dtype=torch.float64)  # noqa: E731

    def run(backend):
        sim = EventSimulator(0.2, seed=0, backend=backend, **kw)
        sim._reset(TensorDict(batch_size=[n_env]), TensorDict(pixels=frames[0], time=t(0), batch_size=[n_env]))
        out, visited = [], []
        for i in range(1, t_len):
            if i == 7:  # a partial reset of env 1 on a dimmer frame, from which the next frame brightens everywhere
                mask = torch.tensor([[False], [True], [False]])
                dim = frames[i] // 2 if kind == "u8_rgb" else frames[i] / 2
                sim._reset(TensorDict(_reset=mask, batch_size=[n_env]),
                           TensorDict(pixels=dim, time=t(i), batch_size=[n_env]))
                continue
            px = frames[i]
            if i == 11:  # the same frame as a strided view: the general path
                px = torch.stack([px, px], 1)[:, 0]
            if i == 13:  # a flash over the budget: refused, state untouched, then the run goes on
                sim.max_events_per_step = 1
                before = [getattr(sim._state, k).clone() for k in ("ref", "last_log", "t")]
                with pytest.raises(RuntimeError, match="over the budget"):
                    sim._call(TensorDict(pixels=1 - px if kind == "float" else 255 - px, time=t(i),
                                         batch_size=[n_env]))
                assert all(torch.equal(getattr(sim._state, k), v) for k, v in zip(("ref", "last_log", "t"), before))
                sim.max_events_per_step = 1_000_000
            td = sim._call(TensorDict(pixels=px, time=t(i), batch_size=[n_env]))
            out.append((ev.to_csr(td["events"]), td["event_window"].clone()))
            visited.append(None if sim._lean is None else int(sim._lean.env_start[-1]))
        return out, sim._state, visited

    ref, ref_state, _ = run("torch")
    fast, fast_state, visited = run("numba")
    assert sum(v.shape[0] for (v, _), _ in ref) > 300
    for ((v_ref, o_ref), w_ref), ((v_fast, o_fast), w_fast) in zip(ref, fast, strict=True):
        assert torch.equal(v_fast, v_ref) and torch.equal(o_fast, o_ref) and torch.equal(w_fast, w_ref)
    for name in ("ref", "last_log", "t"):
        assert torch.equal(getattr(fast_state, name), getattr(ref_state, name)), name
    n_pix = n_env * 12 * 10
    assert visited[0] == n_pix  # the first step after a reset knows no pixel's last luminance
    assert visited[9] is None  # the strided view went the general way
    # step 5 repeats step 4's frame (the bar moves at even steps, the flipping pixel is on at 3 and 6): only the
    # pixels that fired at step 4 are visited, and none fires again
    (v5, _), _ = fast[4]
    fired_at_4 = torch.unique(_flat_pixels(*fast[3][0], 12, 10)).numel()
    assert v5.shape[0] == 0 and visited[4] == fired_at_4 and 0 < fired_at_4 < n_pix // 4


def _flat_pixels(values, offsets, height, width):
    """Each event's flat pixel index ``e * H * W + y * W + x`` over the envs of a CSR table."""
    env = torch.repeat_interleave(torch.arange(offsets.numel() - 1), offsets.diff())
    return env * (height * width) + values[:, ev.Y].long() * width + values[:, ev.X].long()


def test_torchs_log_of_a_value_does_not_depend_on_where_it_lies():
    """The lean step logs the active pixels gathered into a short tensor; that is the whole frame's log only if torch's
    float32 log of a value is the same at any position, in any length of tensor (vector body or tail) and on any
    number of threads."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(300_001, generator=g) + 1e-3
    threads = torch.get_num_threads()
    try:
        for n_threads in (1, 2):
            torch.set_num_threads(n_threads)
            full = torch.log(x)
            for n in (1, 3, 7, 15, 17, 100, 4097):
                idx = torch.randperm(x.numel(), generator=g)[:n]
                assert torch.equal(torch.log(x[idx]), full[idx])
                for start in (0, 1, 5, 13):
                    part = x[start:start + n].clone()
                    assert torch.equal(part.log_(), full[start:start + n])
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("pixels, time, match", [
    (torch.full((2, 4, 4), float("nan")), 0.01, "NaN"),
    (torch.full((2, 4, 4), 1.5), 0.01, r"must lie in \[0, 1\]"),
    (-torch.rand(2, 4, 4), 0.01, "negative intensities"),
    (torch.rand(2, 4, 4, 3) * 2, 0.01, r"must lie in \[0, 1\]"),
    (torch.rand(2, 4, 4), 0.0, "increase strictly"),
    (torch.rand(2, 4, 4), float("inf"), "NaN or inf"),
])
def test_lean_env_step_refuses_bad_input_as_the_general_path_does(pixels, time, match):
    """The lean path only checks; a refused frame or time goes to the general path, which raises its error, and the
    sensor state stays as it was."""
    sim = EventSimulator(0.2, backend="numba")
    first = torch.rand(pixels.shape)
    sim._reset(TensorDict(batch_size=[2]), TensorDict(pixels=first, time=torch.zeros(2, 1, dtype=torch.float64),
                                                      batch_size=[2]))
    before = (sim._state.ref.clone(), sim._state.last_log.clone(), sim._state.t.clone())
    with pytest.raises(ValueError, match=match):
        sim._call(TensorDict(pixels=pixels, time=torch.full((2, 1), time, dtype=torch.float64), batch_size=[2]))
    assert all(torch.equal(a, b) for a, b in zip(before, (sim._state.ref, sim._state.last_log, sim._state.t)))


def test_a_pixel_past_the_int32_count_is_refused_not_wrapped():
    """The numba step counts a pixel's crossings in int32: a leak over a huge step (2e9 thresholds at each pixel)
    is refused with a RuntimeError, as the torch path refuses it over the event budget."""
    frames = torch.full((2, 1, 4, 4), 0.5)
    for backend in ("numba", "torch"):
        sim = EventSimulator(0.2, leak_rate_hz=1e3, backend=backend)
        times = torch.tensor([0.0, 2e6], dtype=torch.float64)
        sim._reset(TensorDict(batch_size=[1]), TensorDict(pixels=frames[0], time=times[:1, None], batch_size=[1]))
        with pytest.raises(RuntimeError, match="threshold crossings"):
            sim._call(TensorDict(pixels=frames[1], time=times[1:, None], batch_size=[1]))


@pytest.mark.parametrize("n", [0, 1, 200, 256, 257, 1000, 5000])
def test_the_kernels_sort_gives_numpys_sorted_keys(n):
    """The numba step's key sort (numba's sort up to 256 keys, a bucket sort above, numba's sort for a crowded
    bucket) against numpy's sort: random keys, many duplicates, and all keys in one bucket."""
    from evrl.transforms.simulator_kernels import sorted_keys

    rng = np.random.default_rng(n)
    cases = [rng.integers(0, 2 ** 38, n), rng.integers(0, 7, n), (rng.integers(0, 50, n) << 30) | rng.integers(0, 3, n),
             np.full(n, 12345), np.sort(rng.integers(0, 2 ** 20, n))[::-1].copy()]
    for keys in cases:
        keys = keys.astype(np.int64)
        assert np.array_equal(sorted_keys(keys.copy()), np.sort(keys))


def test_a_copied_simulator_steps_as_the_reference_after_lean_steps():
    """The lean step keeps numpy views of the sensor state; a deep copy or a pickled copy (ParallelEnv, a cloned
    env) must step its own state, not copies of the views that no longer share its memory."""
    import copy
    import pickle

    frames = torch.rand(6, 2, 8, 8, generator=torch.Generator().manual_seed(0))
    t = lambda i: torch.full((2, 1), i / 200.0, dtype=torch.float64)  # noqa: E731

    def started(backend):
        sim = EventSimulator(0.2, backend=backend)
        sim._reset(TensorDict(batch_size=[2]), TensorDict(pixels=frames[0], time=t(0), batch_size=[2]))
        sim._call(TensorDict(pixels=frames[1], time=t(1), batch_size=[2]))
        return sim

    def rest(sim):
        return [ev.to_csr(sim._call(TensorDict(pixels=frames[i], time=t(i), batch_size=[2]))["events"])
                for i in range(2, 6)] + [(sim._state.ref, sim._state.last_log)]

    ref = rest(started("torch"))
    fast = started("numba")
    assert fast._lean is not None
    for copied in (copy.deepcopy(fast), pickle.loads(pickle.dumps(fast)), fast):
        for (a, b), (c, d) in zip(rest(copied), ref, strict=True):
            assert torch.equal(a, c) and torch.equal(b, d)
