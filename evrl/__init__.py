"""evrl: TorchRL components for learning visuomotor policies from event cameras."""
from __future__ import annotations

__version__ = "0.1.0"
