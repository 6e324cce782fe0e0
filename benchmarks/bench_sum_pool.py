"""The ``max_sum`` pool's sum (``EventContextNetwork.sum_ragged``) against a per-event reference, at the paper's widths.

Run: python benchmarks/bench_sum_pool.py [--threads 2] [--repeats 5]

For batches of 64 windows of 100, 500 and 2000 events on a 64x64 sensor with polarity (random events, so nearly
every one of the 8,192 codes is in use at 2000 a window: the worst case for the distinct-code path; flight data
uses fewer), in inference and in training (forward + backward of a loss on the sums): ours (the
window-by-code histogram times the features of the batch's distinct codes; in inference, the numba sum per window
of the rows of the kept ReLU of the whole code table) against the
reference (every event's features through the MLP, added into its window's row with ``index_add_``), in the same
run: ms per call, events/s, their ratio, and the largest difference of the two results (relative to the largest
value) and of the gradients. Then the whole pool (the max and the sum, as an encode and a training step run it):
the two together (in inference one pass over the events' rows; in training the distinct codes' features once)
against the two apart, beside the max alone.
"""
from __future__ import annotations

import argparse

import torch
from bench_encoder import rel, timeit  # benchmarks/ is the script's directory

from evrl import events as ev
from evrl.modules import EventVAE


def windows(n_windows: int, per_window: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    e = n_windows * per_window
    values = torch.stack([torch.randint(64, (e,), generator=g).float(), torch.randint(64, (e,), generator=g).float(),
                          torch.rand(e, generator=g), torch.randint(2, (e,), generator=g).float() * 2 - 1], -1)
    return values, torch.arange(n_windows + 1) * per_window


def reference(vae: EventVAE, values: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Every event's features (after the ReLU, no time code), summed into its window's row."""
    feats = vae.context.event_features(values, torch.zeros(values.shape[0]))
    return feats.new_zeros(offsets.numel() - 1, feats.shape[1]).index_add_(0, ev.segment_ids(offsets), feats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vae = EventVAE(sensor_size=(64, 64), use_time=False, pool="max_sum")
    params = list(vae.context.mlp.parameters())

    def train(fn, values, offsets):
        with torch.no_grad():  # a new version of every weight, as after an optimiser step: no kept table is reused
            for p in params:
                p.mul_(1.0)
        vae.zero_grad(set_to_none=True)
        out = fn(vae, values, offsets)
        out.square().mean().backward()
        return out.detach(), [p.grad.clone() for p in params]

    def ours_fn(vae, values, offsets):
        return vae.context.sum_ragged(values, offsets)
    print(f"threads={args.threads}, 64 windows a batch, widths (64, 128, 1024), 64x64 sensor with polarity")
    print(f"{'mode':<10} {'events/win':>10} {'ours ms':>9} {'ref ms':>9} {'ratio':>7} {'ours M ev/s':>12} "
          f"{'max rel diff':>13} {'grad diff':>10}")
    for per_window in (100, 500, 2000):
        values, offsets = windows(64, per_window)
        e = values.shape[0]
        with torch.no_grad():
            a, b = ours_fn(vae, values, offsets), reference(vae, values, offsets)
            t_ours = timeit(lambda: ours_fn(vae, values, offsets), args.repeats)
            t_ref = timeit(lambda: reference(vae, values, offsets), args.repeats)
        print(f"{'inference':<10} {per_window:>10} {1e3 * t_ours:>9.2f} {1e3 * t_ref:>9.2f} {t_ref / t_ours:>6.1f}x "
              f"{e / t_ours / 1e6:>12.2f} {rel(a, b):>13.1e} {'-':>10}")
        (a, ga), (b, gb) = train(ours_fn, values, offsets), train(reference, values, offsets)
        t_ours = timeit(lambda: train(ours_fn, values, offsets), args.repeats)
        t_ref = timeit(lambda: train(reference, values, offsets), args.repeats)
        grad = max(rel(x, y) for x, y in zip(ga, gb))
        print(f"{'training':<10} {per_window:>10} {1e3 * t_ours:>9.2f} {1e3 * t_ref:>9.2f} {t_ref / t_ours:>6.1f}x "
              f"{e / t_ours / 1e6:>12.2f} {rel(a, b):>13.1e} {grad:>10.1e}")

    # The whole pool, as an encode and a training step run it: the max and the sum together
    # (forward_ragged(with_sum=True): in inference one pass over the events' table rows; in training the distinct
    # codes' features once for both halves) against the two apart (the max pool's path, then sum_ragged), beside
    # the max alone (the paper's pool). One window of 1,000 events is a 45 Hz encode.
    net = vae.context
    print("\nthe whole pool: max and sum together (ours) against the two apart; the max alone beside")
    print(f"{'mode':<10} {'windows':>7} {'events/win':>10} {'together ms':>12} {'apart ms':>9} {'ratio':>7} "
          f"{'max-only ms':>12} {'ours M ev/s':>12} {'max rel diff':>13}")
    for mode, n_windows, per_window in (("inference", 1, 1000), ("inference", 64, 100), ("inference", 64, 500),
                                        ("inference", 64, 2000), ("training", 64, 500), ("training", 64, 2000)):
        values, offsets = windows(n_windows, per_window)
        window = torch.tensor([[0.0, 1.0]] * n_windows, dtype=torch.float64)

        def together(vae, values, offsets):
            return net.forward_ragged(values, offsets, window, with_sum=True)

        def apart(vae, values, offsets):
            return torch.cat([net.forward_ragged(values, offsets, window), net.sum_ragged(values, offsets)], -1)

        def max_only(vae, values, offsets):
            return net.forward_ragged(values, offsets, window)
        if mode == "inference":
            run, repeats = (lambda fn: fn(vae, values, offsets)), 5 * args.repeats
        else:
            run, repeats = (lambda fn: train(fn, values, offsets)[0]), args.repeats
        with torch.set_grad_enabled(mode == "training"):
            a, b = run(together), run(apart)
            t_ours, t_apart = timeit(lambda: run(together), repeats), timeit(lambda: run(apart), repeats)
            t_max = timeit(lambda: run(max_only), repeats)
        print(f"{mode:<10} {n_windows:>7} {per_window:>10} {1e3 * t_ours:>12.2f} {1e3 * t_apart:>9.2f} "
              f"{t_apart / t_ours:>6.1f}x {1e3 * t_max:>12.2f} {values.shape[0] / t_ours / 1e6:>12.2f} "
              f"{rel(a, b):>13.1e}")


if __name__ == "__main__":
    main()
