"""TorchRL transforms for event cameras: simulation, corruption, event images, padding, encoding."""
from __future__ import annotations

from evrl.transforms.corruption import ActivityScaledNoise, BackgroundActivity, PixelDropout
from evrl.transforms.encoder import EventEncoder
from evrl.transforms.frames import EventsToFrame
from evrl.transforms.padding import PadEvents, check_events_contained
from evrl.transforms.simulator import EventSimulator

__all__ = ["ActivityScaledNoise", "BackgroundActivity", "EventEncoder", "EventSimulator", "EventsToFrame", "PadEvents", "PixelDropout", "check_events_contained"]
