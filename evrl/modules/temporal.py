"""TemporalEmbedding: the eVAE paper's sinusoidal code of normalised event time."""
from __future__ import annotations

import torch
from torch import nn


class TemporalEmbedding(nn.Module):
    """``te(t, 2i) = sin(100 t / 1000^(i / d))`` and ``te(t, 2i + 1) = cos(100 t / 1000^(i / d))``.

    ``t`` is the event time normalised over its window (window start 0, window end 1), ``d = dim``
    and ``i = 0 .. d / 2 - 1``, exactly as written in Vemprala et al. (2021).

    Args:
        dim: embedding size (even).

    Examples:
        >>> import torch
        >>> from evrl.modules import TemporalEmbedding
        >>> te = TemporalEmbedding(4)
        >>> te(torch.tensor([0.0])).tolist()  # sin(0), cos(0) for both frequencies
        [[0.0, 1.0, 0.0, 1.0]]
    """

    def __init__(self, dim: int):
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"dim must be a positive even number, got {dim}.")
        self.dim = dim
        i = torch.arange(dim // 2, dtype=torch.float64)
        self.register_buffer("frequency", (100.0 / 1000.0 ** (i / dim)).float(), persistent=False)

    def phase(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` ``[*]`` -> the float32 phases ``t * frequency`` ``[*, dim / 2]`` (one rounding: the product)."""
        return t[..., None].float() * self.frequency

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` ``[*]`` -> ``[*, dim]`` with sin at even and cos at odd positions (both of one phase)."""
        phase = self.phase(t)
        return torch.stack([phase.sin(), phase.cos()], -1).flatten(-2)
