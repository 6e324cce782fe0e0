"""The ``max_sum`` pool's sum (``EventContextNetwork.sum_ragged``) against a per-event reference, at the paper's widths.

Run: python benchmarks/bench_sum_pool.py [--threads 2] [--repeats 5]

For batches of 64 windows of 100, 500 and 2000 events on a 64x64 sensor with polarity (random events, so nearly
every one of the 8,192 codes is in use at 2000 a window: the worst case for the distinct-code path; flight data
uses fewer), in inference and in training (forward + backward of a loss on the sums): ours (the sparse
window-by-code histogram times the features of the batch's distinct codes; in inference, the numba sum per window
of the rows of the kept ReLU of the whole code table) against the
reference (every event's features through the MLP, added into its window's row with ``index_add_``), in the same
run: ms per call, events/s, their ratio, and the largest difference of the two results (relative to the largest
value) and of the gradients. Then the whole pool in inference (the max and the sum, as an encode runs it): the two
in one pass over the events' rows against the two passes apart, beside the max alone.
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

    # The whole pool in inference, as an encode runs it: the max and the sum in one pass over the events' table
    # rows (forward_ragged(with_sum=True)) against the two passes apart (the max kernel, then the sum kernel over
    # the ReLU table), beside the max alone (the paper's pool). One window of 1,000 events is a 45 Hz encode.
    net = vae.context
    print("\nthe pool in inference: max and sum fused (ours) against the two passes apart; the max alone beside")
    print(f"{'windows':>7} {'events/win':>10} {'fused ms':>9} {'apart ms':>9} {'ratio':>7} {'max-only ms':>12} "
          f"{'ours M ev/s':>12} {'max rel diff':>13}")
    for n_windows, per_window in ((1, 1000), (64, 100), (64, 500), (64, 2000)):
        values, offsets = windows(n_windows, per_window)
        window = torch.tensor([[0.0, 1.0]] * n_windows, dtype=torch.float64)

        def apart():
            return torch.cat([net.forward_ragged(values, offsets, window), net.sum_ragged(values, offsets)], -1)
        with torch.no_grad():
            a, b = net.forward_ragged(values, offsets, window, with_sum=True), apart()
            t_fused = timeit(lambda: net.forward_ragged(values, offsets, window, with_sum=True), 5 * args.repeats)
            t_apart = timeit(apart, 5 * args.repeats)
            t_max = timeit(lambda: net.forward_ragged(values, offsets, window), 5 * args.repeats)
        print(f"{n_windows:>7} {per_window:>10} {1e3 * t_fused:>9.2f} {1e3 * t_apart:>9.2f} {t_apart / t_fused:>6.1f}x "
              f"{1e3 * t_max:>12.2f} {values.shape[0] / t_fused / 1e6:>12.2f} {rel(a, b):>13.1e}")


if __name__ == "__main__":
    main()
