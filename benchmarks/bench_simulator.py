"""EventSimulator speed: env-frames/s, events/s and step latency, against a numba per-pixel baseline.

Run: python benchmarks/bench_simulator.py [--frames 200] [--threads 2]

Two scenes: "texture", a sinusoidal texture sliding 1 px per frame (busy: ~0.6 events per pixel per frame),
and "edges", a few poles of moderate contrast sliding over a smooth background (sparse, like the drone
courses: ~0.05 events per pixel per frame). Our paths are the env step path (``_call`` on a TensorDict per
step: luminance, log, events sorted in time, packed as a nested tensor; noise off) with ``backend="numba"``
(the default on the CPU) and ``backend="torch"`` (the reference). The baseline is a compiled per-pixel
simulator in the style of Prophesee's CPU video-to-event converter, written here with numba: per frame a
count pass and a fill pass over the pixels (log, threshold crossings, linearly interpolated times), then a
sort by time, one env after the other (single-threaded), on the same frames and threshold: equal work, no
TorchRL around it. ``ratio`` is our numba path's env-frames/s over the baseline's. ``kernel`` times the same
work without the transform (the pixels that changed or fired last step, torch's log of them and the numba step on
bare arrays): what is left between the two ratios is the TorchRL transform's fixed cost per call (input checks,
sensor state, the TensorDict and its event carrier). Like a drone course (85-99% of whose pixels keep their
luminance from one 200 Hz frame to the next), "edges" has a static background (91% of pixels); every pixel of
"texture" changes in every frame.
The four paths step each frame in turn, in an order that rotates, so that a machine whose speed drifts during the
run (other tenants on a shared host moved the baseline by 1.5x from one run to the next) slows them alike.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from tensordict import TensorDict

from numba import njit

from evrl.transforms import EventSimulator, simulator_kernels
from evrl.transforms.simulator import _LEVEL_TOL


def moving_edges(n_frames: int, n_envs: int, h: int, w: int) -> torch.Tensor:
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    frames = []
    for i in range(n_frames):
        shift = torch.arange(n_envs, dtype=torch.float32)[:, None, None] * 3.0 + i * 0.7
        poles = (torch.remainder(x - shift, w / 4) < w / 16).float()  # four poles across the view
        img = 0.35 + 0.1 * y / h + 0.25 * poles
        frames.append(img)
    return torch.stack(frames)  # [T, N, H, W]


def moving_texture(n_frames: int, n_envs: int, h: int, w: int) -> torch.Tensor:
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    frames = []
    for i in range(n_frames):
        phase = torch.arange(n_envs, dtype=torch.float32)[:, None, None] * 0.7
        img = 0.5 + 0.4 * torch.sin((x - i) * 0.35 + phase) * torch.cos(y * 0.21 + 0.05 * i)
        frames.append(img)
    return torch.stack(frames)  # [T, N, H, W]


def ours(frames: torch.Tensor, backend: str, hz: float = 200.0):
    """The EventSimulator env step path: one ``_call`` per frame on a TensorDict (made outside the timing)."""
    n_t, n_env = frames.shape[:2]
    sim = EventSimulator(0.2, backend=backend)
    bs = [n_env] if n_env > 1 else []
    px = (lambda i: frames[i]) if n_env > 1 else (lambda i: frames[i, 0])
    t = lambda i: torch.full((*bs, 1), i / hz, dtype=torch.float64)  # noqa: E731
    sim._reset(TensorDict(batch_size=bs), TensorDict(pixels=px(0), time=t(0), batch_size=bs))

    def prepare(i):
        return TensorDict(pixels=px(i), time=t(i), batch_size=bs)

    def step(td):
        ev = sim._call(td)["events"]
        return (ev.values() if ev.is_nested else ev).shape[0]

    return prepare, step


def kernel(frames: torch.Tensor, hz: float = 200.0, c: float = 0.2, eps: float = 1e-3):
    """Our step without the transform around it, on bare arrays, no TensorDict, no checks: the work of the lean env
    step without a leak (the pixels that changed or fired last step, torch's log of them, the numba step at them),
    the same work as the baseline's."""
    n_t, n_env = frames.shape[:2]
    flat = frames.reshape(n_t, n_env, -1)
    n_pix = flat.shape[-1]
    lum = (flat + eps).reshape(n_t, -1).numpy()
    ref = torch.log(flat[0] + eps).reshape(-1).numpy()
    last, last_lum = ref.copy(), lum[0].copy()
    quiet = np.zeros(n_env * n_pix, np.bool_)
    active, env_start = np.empty(n_env * n_pix, np.int64), np.empty(n_env + 1, np.int64)
    mask = np.empty(n_env * n_pix, np.uint8)
    log_a = torch.empty(n_env * n_pix)
    th = np.stack([np.full(n_pix, c, np.float32), np.full(n_pix, c, np.float32),
                   np.full(n_pix, 1 / np.float32(c), np.float32), np.full(n_pix, -1 / np.float32(c), np.float32)])
    dt = np.full(n_env, 1 / hz)
    t0 = np.zeros(n_env)
    windows = [np.stack([np.full(n_env, (i - 1) / hz), np.full(n_env, i / hz)], -1) for i in range(n_t)]
    log_np = log_a.numpy()

    def step(i):
        n = simulator_kernels.select_active(lum[i], last_lum, quiet, n_pix, active, log_np, env_start, mask)
        log_a[:n].log_()
        values, _ = simulator_kernels.step_active(active, log_np, env_start, last, ref, quiet, th, _LEVEL_TOL,
                                                  t0, dt, windows[i], frames.shape[-1], 2 ** 40)
        last_lum[:] = lum[i]
        return values.shape[0]

    return (lambda i: i), step


@njit(cache=True)
def _baseline_frame(img, ref, last, c, eps, t0, dt, out_t, out_xyp):
    """One frame of one env: count pass, fill pass (events in pixel order), sort by time; returns the count."""
    h, w = img.shape
    n = 0
    for y in range(h):  # count pass
        for x in range(w):
            d = np.log(img[y, x] + eps) - ref[y, x]
            n += int(abs(d) / c)
    k = 0
    for y in range(h):  # fill pass
        for x in range(w):
            new = np.log(img[y, x] + eps)
            d = new - ref[y, x]
            m = int(abs(d) / c)
            if m:
                s = 1.0 if d > 0 else -1.0
                a = last[y, x] - ref[y, x]
                slope = new - last[y, x]
                for j in range(1, m + 1):  # a level left over from rounding on a still pixel fires at the end
                    out_t[k] = t0 + dt * ((s * j * c - a) / slope if slope != 0 else 1.0)
                    out_xyp[k, 0], out_xyp[k, 1], out_xyp[k, 2] = x, y, s
                    k += 1
                ref[y, x] += s * m * c
            last[y, x] = new
    order = np.argsort(out_t[:n])
    out_t[:n] = out_t[:n][order]
    out_xyp[:n] = out_xyp[:n][order]
    return n


def baseline(frames: torch.Tensor, hz: float = 200.0, eps: float = 1e-3):
    f = frames.double().numpy()
    n_t, n_env = f.shape[:2]
    ref = np.log(f[0] + eps)
    last = ref.copy()
    cap = 8 * f.shape[-1] * f.shape[-2]
    out_t, out_xyp = np.empty(cap), np.empty((cap, 3))
    _baseline_frame(f[1, 0], ref[0].copy(), last[0].copy(), 0.2, eps, 0.0, 1 / hz, out_t, out_xyp)  # compile

    def step(i):
        return sum(_baseline_frame(f[i, e], ref[e], last[e], 0.2, eps, (i - 1) / hz, 1 / hz, out_t, out_xyp)
                   for e in range(n_env))

    return (lambda i: i), step


def bench(frames: torch.Tensor, skip: int = 5) -> dict:
    """Every path steps the same frame before any steps the next, each timed alone, in an order that rotates from
    frame to frame: a machine whose speed drifts (other tenants, clocks) slows all of them alike."""
    paths = {"numba": ours(frames, "numba"), "torch": ours(frames, "torch"), "baseline": baseline(frames),
             "kernel": kernel(frames)}
    names = list(paths)
    lat = {k: [] for k in names}
    events = {k: 0 for k in names}
    for i in range(1, frames.shape[0]):
        for j in range(len(names)):
            name = names[(i + j) % len(names)]
            prepare, step = paths[name]
            arg = prepare(i)
            t0 = time.perf_counter()
            n = step(arg)
            lat[name].append(time.perf_counter() - t0)
            events[name] += n
    n_env, n_px = frames.shape[1], frames.shape[-1] * frames.shape[-2]
    out = {}
    for name in names:
        x = np.asarray(lat[name][skip:])  # skip warm-up (and numba's first call)
        rate = len(x) / x.sum()
        out[name] = {"env_frames_s": n_env * rate, "events_s": events[name] / len(lat[name]) * rate,
                     "ev_px": events[name] / (len(lat[name]) * n_env * n_px),
                     "p50_ms": float(np.percentile(x, 50) * 1e3), "p99_ms": float(np.percentile(x, 99) * 1e3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="frames per configuration")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    # one env; 8, the recipe's batch (ppo_brp.py steps env.num_envs=8 courses through one simulator); 64; DAVIS346
    configs = [("64x64", 1, 64, 64), ("64x64", 8, 64, 64), ("64x64", 64, 64, 64), ("346x260", 1, 260, 346)]
    head = (f"{'scene':>8} {'size':>8} {'envs':>4} {'ev/px':>6} | {'numba env-fr/s':>14} {'Mev/s':>6} {'p50 ms':>7} "
            f"{'p99 ms':>7} | {'torch env-fr/s':>14} {'p99 ms':>7} | {'baseline env-fr/s':>17} {'Mev/s':>6} | "
            f"{'ratio':>6} {'vs torch':>8} | {'kernel env-fr/s':>15} {'ratio':>6}")
    print(head)
    print("-" * len(head))
    for scene, make in (("edges", moving_edges), ("texture", moving_texture)):
        for name, n_env, h, w in configs:
            frames = make(args.frames if n_env < 64 else max(20, args.frames // 8), n_env, h, w)
            r = bench(frames)
            fast, ref, base, kern = r["numba"], r["torch"], r["baseline"], r["kernel"]
            print(f"{scene:>8} {name:>8} {n_env:>4} {fast['ev_px']:>6.3f} | {fast['env_frames_s']:>14.0f} "
                  f"{fast['events_s'] / 1e6:>6.2f} {fast['p50_ms']:>7.3f} {fast['p99_ms']:>7.3f} | "
                  f"{ref['env_frames_s']:>14.0f} {ref['p99_ms']:>7.3f} | {base['env_frames_s']:>17.0f} "
                  f"{base['events_s'] / 1e6:>6.2f} | {fast['env_frames_s'] / base['env_frames_s']:>5.2f}x "
                  f"{fast['env_frames_s'] / ref['env_frames_s']:>7.1f}x | {kern['env_frames_s']:>15.0f} "
                  f"{kern['env_frames_s'] / base['env_frames_s']:>5.2f}x")
    print(f"(torch threads: {args.threads}; {args.frames} frames at 1 and 8 envs, {max(20, args.frames // 8)} at 64; "
          "ours: the EventSimulator env step path, sorted, noise off; baseline: numba count + fill per pixel, "
          "sorted, single-threaded, no TorchRL; kernel: our changed-pixel pass, torch log + numba step on bare "
          "arrays, the transform's "
          "checks, state and TensorDict left out, its ratio over the baseline's; the four paths step each frame in "
          "turn, interleaved)")


if __name__ == "__main__":
    main()
