"""torch / tensordict.nn modules: the temporal code, the event context network and the event VAE."""
from __future__ import annotations

from evrl.modules.context import EventContextNetwork, StreamingContext
from evrl.modules.evae import EventVAE, EventVAEConfig
from evrl.modules.image_vae import EventImageVAE, EventImageVAEConfig
from evrl.modules.temporal import TemporalEmbedding

__all__ = ["EventContextNetwork", "EventImageVAE", "EventImageVAEConfig", "EventVAE", "EventVAEConfig", "StreamingContext", "TemporalEmbedding"]
