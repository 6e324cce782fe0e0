"""eVAE context network speed at the paper's widths (64-128-1024): the table path against the dense reference.

Run: python benchmarks/bench_encoder.py [--threads 2] [--repeats 5]

For 100, 500, 2000 and 10000 events per window (a batch of windows per call), in inference and in training
(forward + backward of a loss on the contexts), the table path (``backend="table"``: discrete-input table +
fused numba kernel) against the dense reference (``backend="dense"``: the MLP on every event), in the same
run: ms per call, events/s, their ratio, and the largest difference of the two paths' contexts (relative to
the contexts' largest value) and of their gradients. Also the StreamingContext update per chunk.
"""
from __future__ import annotations

import argparse
import time

import torch

from evrl.modules import EventContextNetwork, StreamingContext


def windows(n_windows: int, per_window: int, seed: int = 0, polarity: bool = True):
    """Random events of a 64x64 sensor, time-sorted per window, windows [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    e = n_windows * per_window
    offsets = torch.arange(n_windows + 1) * per_window
    t = torch.sort(torch.rand(n_windows, per_window, generator=g), -1).values.reshape(-1)
    p = torch.randint(2, (e,), generator=g).float() * 2 - 1 if polarity else torch.ones(e)
    values = torch.stack([torch.randint(64, (e,), generator=g).float(), torch.randint(64, (e,), generator=g).float(),
                          t, p], -1)
    window = torch.tensor([[0.0, 1.0]] * n_windows, dtype=torch.float64)
    return values, offsets, window


def timeit(fn, repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def train_step(net: EventContextNetwork, values, offsets, window):
    net.zero_grad(set_to_none=True)
    ctx = net.forward_ragged(values, offsets, window)
    ctx.square().mean().backward()
    return ctx.detach(), [p.grad.clone() for p in net.mlp.parameters()]


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-30))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = EventContextNetwork((64, 64), use_polarity=True)
    print(f"{'mode':>9} {'ev/win':>6} {'wins':>4} | {'table ms':>9} {'Mev/s':>6} | {'dense ms':>9} {'Mev/s':>6} | "
          f"{'ratio':>6} | {'max rel diff':>12}")
    print("-" * 86)
    for mode in ("inference", "training"):
        for per_window in (100, 500, 2000, 10000):
            n_win = max(2, min(64, 64_000 // per_window)) if mode == "inference" else max(1, 20_000 // per_window)
            values, offsets, window = windows(n_win, per_window)
            e = n_win * per_window
            ms, outs = {}, {}
            for backend in ("table", "dense"):
                net.backend = backend
                if mode == "inference":
                    with torch.no_grad():
                        ms[backend] = timeit(lambda: net.forward_ragged(values, offsets, window), args.repeats)
                        outs[backend] = (net.forward_ragged(values, offsets, window), [])
                else:
                    ms[backend] = timeit(lambda: train_step(net, values, offsets, window), max(1, args.repeats // 2))
                    outs[backend] = train_step(net, values, offsets, window)
            diff = rel(outs["table"][0], outs["dense"][0])
            if mode == "training":  # gradients: relative norm of the difference (a near-tie may switch a winner)
                diff = max(diff, *(float((a - b).norm() / b.norm()) for a, b in zip(outs["table"][1], outs["dense"][1])))
            print(f"{mode:>9} {per_window:>6} {n_win:>4} | {ms['table'] * 1e3:>9.2f} {e / ms['table'] / 1e6:>6.2f} | "
                  f"{ms['dense'] * 1e3:>9.2f} {e / ms['dense'] / 1e6:>6.2f} | {ms['dense'] / ms['table']:>5.1f}x | "
                  f"{diff:>12.1e}")
    net.backend = "table"
    values, offsets, window = windows(1, 2000)
    stream = StreamingContext(net, window)
    for chunk in (50, 500):
        per_chunk = timeit(lambda: stream.update(values[:chunk], torch.tensor([0, chunk])), args.repeats * 4)
        print(f"StreamingContext.update, {chunk} events: {per_chunk * 1e3:.3f} ms")
    print(f"(torch threads {args.threads}; widths 64-128-1024, polarity on, 64x64 sensor; training: forward + backward "
          f"of mean(context^2); 'max rel diff': largest |table - dense| over the largest |dense| of the contexts and, "
          f"in training, the largest |grad_table - grad_dense| / |grad_dense| (2-norms) over the weights)")


if __name__ == "__main__":
    main()
