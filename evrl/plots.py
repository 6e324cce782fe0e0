"""Matplotlib figures that recipes write: reconstructions, latent traces, sparsity invariance, learning curves."""
from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence

import numpy as np
import torch


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def reconstruction_grid(targets: torch.Tensor, recons: torch.Tensor, path: str | pathlib.Path, signed: bool,
                        title: str = "", events: torch.Tensor | None = None) -> None:
    """Targets (top row) against reconstructions (bottom row), ``[N, 1, H, W]`` each; with ``events`` (the event
    images a blurred target was made from) a row of those above, and the target and reconstruction rows drawn on
    the scale of the targets' largest value (a blur spreads an event's value over its neighbours)."""
    plt = _plt()
    n = targets.shape[0]
    scale = 1.0
    if events is not None:
        top = float(targets.detach().abs().max()) if targets.numel() else 0.0
        scale = top if top > 0 else 1.0
    rows = ([("events", events, 1.0)] if events is not None else []) + [
        ("target", targets, scale), ("reconstruction", recons, scale)]
    fig, axes = plt.subplots(len(rows), n, figsize=(1.6 * n, 1.8 * len(rows)), squeeze=False)
    cmap = "RdBu_r" if signed else "magma"
    for i in range(n):
        for row, (_, imgs, vmax) in enumerate(rows):
            ax = axes[row, i]
            ax.imshow(imgs[i, 0].detach().cpu().numpy(), vmin=-vmax if signed else 0.0, vmax=vmax, cmap=cmap)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0, i].set_title(f"window {i}", fontsize=8)
    for row, (name, _, _) in enumerate(rows):
        axes[row, 0].set_ylabel(name)
    fig.suptitle(title or "eVAE: target event images vs reconstructions", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def latent_traces(latents: torch.Tensor, times: np.ndarray, path: str | pathlib.Path, title: str = "") -> None:
    """Each latent dimension over consecutive steps of one episode (the paper's latent-smoothness figure)."""
    plt = _plt()
    z = latents.detach().cpu().numpy()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for d in range(z.shape[1]):
        ax.plot(times, z[:, d], lw=1.2, label=f"z{d}")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("latent mean")
    ax.legend(ncol=min(z.shape[1], 8), fontsize=7, loc="upper right")
    ax.set_title(title or "eVAE latents along one flight", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sparsity_curve(kept: Sequence[int], mean: Sequence[float], std: Sequence[float], scale: float,
                   path: str | pathlib.Path, title: str = "") -> None:
    """Latent distance to the full-window latent against the number of events kept."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    m, s = np.asarray(mean), np.asarray(std)
    ax.plot(kept, m, "o-", label="||mu(k events) - mu(all)||")
    ax.fill_between(kept, m - s, m + s, alpha=0.25)
    ax.axhline(scale, color="gray", ls="--", lw=1, label="typical distance between windows")
    ax.set_xscale("log")
    ax.set_xlabel("events kept per window")
    ax.set_ylabel("latent distance")
    ax.set_title(title or "Sparsity invariance of the eVAE latent", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


Series = tuple[Sequence[float], Sequence[float]]


def curves(series: Mapping[str, Series | Mapping[str, Series]], path: str | pathlib.Path,
           xlabel: str, title: str = "", logy: Sequence[str] = (),
           ylim: Mapping[str, tuple[float, float]] | None = None) -> None:
    """One panel per named ``(x, y)`` series, or per mapping ``{label: (x, y)}`` of lines drawn together
    (e.g. one per seed, with a legend); ``ylim`` fixes a panel's y range (e.g. a rate's ``(0, 1)``)."""
    plt = _plt()
    from matplotlib.ticker import EngFormatter, MaxNLocator

    n = len(series)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False)
    for ax, (name, lines) in zip(axes[0], series.items()):
        labelled = isinstance(lines, Mapping)
        for label, (x, y) in (lines.items() if labelled else [(None, lines)]):
            ax.plot(x, y, lw=1.3, marker="o" if len(x) <= 40 else None, ms=3, label=label)
        if labelled and lines:
            ax.legend(fontsize=8)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 200k, 1.5M: readable at any step count
        ax.xaxis.set_major_locator(MaxNLocator(5))
        if name in logy:
            ax.set_yscale("log")
        if ylim and name in ylim:
            ax.set_ylim(*ylim[name])
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def probe_bars(probes: dict[str, dict], path: str | pathlib.Path, title: str = "") -> None:
    """Held-out R² of each label, one group of bars per label and one bar per (encoder, probe kind):
    ``probes`` maps an encoder's name to :func:`evrl.rl.evae_quality.latent_probe`'s result."""
    import numpy as np

    plt = _plt()
    names = list(next(iter(probes.values()))["linear"])
    bars = [(enc, kind) for enc in probes for kind in ("linear", "mlp") if probes[enc].get(kind)]
    fig, ax = plt.subplots(figsize=(1.2 + 1.6 * len(names), 3.6))
    width = 0.8 / max(len(bars), 1)
    for i, (enc, kind) in enumerate(bars):
        r2 = [probes[enc][kind].get(n, float("nan")) for n in names]
        ax.bar(np.arange(len(names)) + (i - (len(bars) - 1) / 2) * width, r2, width, label=f"{enc} ({kind})")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylabel("held-out R²")
    ax.set_ylim(min(-0.2, ax.get_ylim()[0]), 1.0)
    ax.legend(fontsize=7)
    ax.set_title(title or "latent probe: what the 8-d latent encodes", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
