"""On-disk event datasets (memory-mapped CSR), eVAE window samplers and event collection from envs."""
from __future__ import annotations

from evrl.data.dataset import EventDataset
from evrl.data.samplers import FixedCountWindows, FixedTimeWindows

__all__ = ["EventDataset", "FixedCountWindows", "FixedTimeWindows"]
