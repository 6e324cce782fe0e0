"""torch / tensordict.nn modules: the temporal code, the event context network and the event VAE."""
from __future__ import annotations

from evrl.modules.context import EventContextNetwork, StreamingContext
from evrl.modules.evae import EventVAE, EventVAEConfig
from evrl.modules.temporal import TemporalEmbedding

__all__ = ["EventContextNetwork", "EventVAE", "EventVAEConfig", "StreamingContext", "TemporalEmbedding"]
