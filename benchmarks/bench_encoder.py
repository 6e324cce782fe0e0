"""eVAE encoder speed (inference, paper widths 64-128-1024): events/s and ms per window.

Run: python benchmarks/bench_encoder.py [--threads 2] [--repeats 5]

For 100, 500, 2000 and 10000 events per window: our ragged batched path (one call for a batch of
windows) against a simple reference that encodes the windows one by one in a Python loop, and the cost
of a StreamingContext update per chunk of events.
"""
from __future__ import annotations

import argparse
import time

import torch

from evrl.modules import EventVAE, StreamingContext


def windows(n_windows: int, per_window: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    e = n_windows * per_window
    offsets = torch.arange(n_windows + 1) * per_window
    t = torch.sort(torch.rand(n_windows, per_window, generator=g), -1).values.reshape(-1)
    values = torch.stack([torch.randint(64, (e,), generator=g).float(), torch.randint(64, (e,), generator=g).float(),
                          t, torch.randint(2, (e,), generator=g).float() * 2 - 1], -1)
    window = torch.tensor([[0.0, 1.0]] * n_windows, dtype=torch.float64)
    return values, offsets, window


def timeit(fn, repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vae = EventVAE(sensor_size=(64, 64)).eval()
    print(f"{'events/window':>13} {'windows':>7} | {'batched ms/win':>14} {'Mev/s':>6} | {'loop ms/win':>11} "
          f"{'Mev/s':>6} | {'ratio':>5} | {'stream chunk':>12} {'ms/chunk':>8}")
    print("-" * 100)
    for per_window in (100, 500, 2000, 10000):
        n_win = max(2, min(64, 64_000 // per_window))
        values, offsets, window = windows(n_win, per_window)
        batched = timeit(lambda: vae.encode(values, offsets, window), args.repeats)

        def loop():
            for i in range(n_win):
                sl = slice(int(offsets[i]), int(offsets[i + 1]))
                vae.encode(values[sl], torch.tensor([0, per_window]), window[i:i + 1])

        looped = timeit(loop, max(1, args.repeats // 2))
        chunk = max(per_window // 10, 10)
        one = values[:per_window]
        stream = StreamingContext(vae.context, window[:1])
        per_chunk = timeit(lambda: stream.update(one[:chunk], torch.tensor([0, chunk])), args.repeats * 4)
        e = n_win * per_window
        print(f"{per_window:>13} {n_win:>7} | {batched / n_win * 1e3:>14.3f} {e / batched / 1e6:>6.3f} | "
              f"{looped / n_win * 1e3:>11.3f} {e / looped / 1e6:>6.3f} | {looped / batched:>4.1f}x | "
              f"{chunk:>12} {per_chunk * 1e3:>8.3f}")
    print(f"(inference, torch threads {args.threads}; widths 64-128-1024, latent 8; encode = context network + head)")


if __name__ == "__main__":
    main()
