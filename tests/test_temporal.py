"""TemporalEmbedding against the paper's formula computed independently in float64."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from evrl.modules import TemporalEmbedding


@pytest.mark.parametrize("dim", [2, 16, 1024])
def test_matches_formula_in_float64(dim):
    t = torch.tensor([0.0, 0.001, 0.25, 0.5, 0.999, 1.0])
    out = TemporalEmbedding(dim)(t)
    assert out.shape == (6, dim)
    expected = np.zeros((6, dim))
    for i in range(dim // 2):  # the formula, written out in float64
        phase = 100.0 * t.double().numpy() / 1000.0 ** (i / dim)
        expected[:, 2 * i] = np.sin(phase)
        expected[:, 2 * i + 1] = np.cos(phase)
    assert np.abs(out.double().numpy() - expected).max() < 2e-5
    assert out[0, 0] == 0.0 and out[0, 1] == 1.0
    assert math.isclose(out[-1, 0].item(), math.sin(100.0), abs_tol=2e-5)


def test_rejects_odd_dim():
    with pytest.raises(ValueError, match="even"):
        TemporalEmbedding(3)
