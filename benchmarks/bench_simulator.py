"""EventSimulator speed: frames/s, events/s and step latency, against the per-pixel reference.

Run: python benchmarks/bench_simulator.py [--frames 200] [--threads 2]

Two scenes: "texture", a sinusoidal texture sliding 1 px per frame (busy: ~0.6 events per pixel per frame),
and "edges", a few poles of moderate contrast sliding over a smooth background (sparse, like the drone
courses: ~0.05 events per pixel per frame). Our path is the env step path (``_call`` on a TensorDict per step, events sorted, noise off); the
reference is evrl._reference.reference_events, a plain per-pixel loop, timed on a few frames.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from tensordict import TensorDict

from evrl._reference import reference_events
from evrl.transforms import EventSimulator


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


def bench_ours(frames: torch.Tensor, hz: float = 200.0):
    n_t, n_env = frames.shape[:2]
    sim = EventSimulator(0.2)
    bs = [n_env] if n_env > 1 else []
    px = (lambda i: frames[i]) if n_env > 1 else (lambda i: frames[i, 0])
    t = lambda i: torch.full((*bs, 1), i / hz, dtype=torch.float64)  # noqa: E731
    sim._reset(TensorDict(batch_size=bs), TensorDict(pixels=px(0), time=t(0), batch_size=bs))
    lat, n_events = [], 0
    for i in range(1, n_t):
        td = TensorDict(pixels=px(i), time=t(i), batch_size=bs)
        t0 = time.perf_counter()
        out = sim._call(td)
        lat.append(time.perf_counter() - t0)
        ev = out["events"]
        n_events += (ev.values() if ev.is_nested else ev).shape[0]
    lat = np.asarray(lat[5:])  # skip warm-up
    return {
        "env_frames_s": n_env * len(lat) / lat.sum(),
        "events_s": n_events / (n_t - 1) * len(lat) / lat.sum(),
        "ev_px": n_events / ((n_t - 1) * n_env * frames.shape[-1] * frames.shape[-2]),
        "p50_ms": float(np.percentile(lat, 50) * 1e3),
        "p99_ms": float(np.percentile(lat, 99) * 1e3),
    }


def bench_reference(frames: torch.Tensor, n_ref: int, hz: float = 200.0):
    sim = EventSimulator(0.2)
    n_env = frames.shape[1]
    logs = sim.log_intensity(frames[:n_ref]).double().numpy()
    times = np.arange(n_ref) / hz
    t0 = time.perf_counter()
    n_events = 0
    for e in range(n_env):
        n_events += sum(len(s) for s in reference_events(logs[:, e], times, 0.2, 0.2))
    dt = time.perf_counter() - t0
    return {"env_frames_s": n_env * (n_ref - 1) / dt, "events_s": n_events / dt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="frames per configuration (ours)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    configs = [("64x64", 1, 64, 64, 4), ("64x64", 64, 64, 64, 2), ("346x260", 1, 260, 346, 2)]
    rows = []
    for scene, make in (("edges", moving_edges), ("texture", moving_texture)):
        for name, n_env, h, w, n_ref in configs:
            frames = make(args.frames, n_env, h, w)
            ours = bench_ours(frames)
            ref = bench_reference(frames[:, : min(n_env, 2)], n_ref)
            rows.append((scene, name, n_env, ours, ref))
    head = (f"{'scene':>8} {'size':>8} {'envs':>4} {'ev/px':>6} | {'env-frames/s':>12} {'Mev/s':>6} {'p50 ms':>7} "
            f"{'p99 ms':>7} | {'ref env-frames/s':>16} {'ref Mev/s':>9} | {'ratio':>6}")
    print(head)
    print("-" * len(head))
    for scene, name, n_env, o, r in rows:
        print(f"{scene:>8} {name:>8} {n_env:>4} {o['ev_px']:>6.3f} | {o['env_frames_s']:>12.0f} {o['events_s'] / 1e6:>6.2f} "
              f"{o['p50_ms']:>7.3f} {o['p99_ms']:>7.3f} | {r['env_frames_s']:>16.1f} {r['events_s'] / 1e6:>9.3f} | "
              f"{o['env_frames_s'] / r['env_frames_s']:>5.0f}x")
    print(f"(torch threads: {args.threads}; {args.frames} frames per config; ours: EventSimulator env step path, "
          "sorted, noise off; ref: per-pixel Python loop)")


if __name__ == "__main__":
    main()
