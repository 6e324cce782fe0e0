"""PadEvents: export ragged events as fixed-capacity padded tensors that every TorchRL path accepts."""
from __future__ import annotations

import logging

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded

from evrl import events as ev
from evrl.transforms._base import EventTransform
from evrl.transforms._common import check_positive_int

logger = logging.getLogger(__name__)


class PadEvents(EventTransform):
    """Replaces ragged ``"events"`` by ``("events", "xytp")`` ``[*B, N, 4]``, ``("events", "count")`` ``[*B]``
    and ``("events", "overflow")`` ``[*B]``, with a fixed capacity ``N``.

    The earliest ``N`` events of each step are kept; the events that did not fit are counted in
    ``overflow`` (never dropped silently) and in :attr:`total_overflow`, and a warning is logged the first
    time it happens. Unused slots are zero. :func:`evrl.events.from_padded` inverts it.

    Args:
        capacity: events per step kept, ``N``.
        in_keys / out_keys: the ragged events key and the padded output key (default ``"events"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from evrl.events import from_csr
        >>> from evrl.transforms import PadEvents
        >>> td = TensorDict(events=from_csr(torch.ones(5, 4), torch.tensor([0, 1, 5])), batch_size=[2])
        >>> out = PadEvents(capacity=3)(td)
        >>> out["events", "count"].tolist(), out["events", "overflow"].tolist(), out["events", "xytp"].shape
        ([1, 3], [0, 1], torch.Size([2, 3, 4]))
    """

    def __init__(self, capacity: int, in_keys=("events",), out_keys=None):
        super().__init__(in_keys, out_keys or in_keys)
        self.capacity = check_positive_int("capacity", capacity)
        self.total_overflow = 0

    def _transform_events(self, td: TensorDictBase, traj_len: int | None) -> TensorDictBase:
        values, offsets = self.read_events(td)
        xytp, count, overflow = ev.to_padded(values, offsets, self.capacity)
        dropped = int(overflow.sum())
        if dropped:
            if self.total_overflow == 0:
                logger.warning("PadEvents: %d events did not fit capacity %d (counted in 'overflow').",
                               dropped, self.capacity)
            self.total_overflow += dropped
        out = td.exclude(self.in_keys[0])
        if out.batch_dims > 1 and hasattr(out, "tensordicts"):
            out = out.to_tensordict()
        key = self.out_keys[0]
        b = tuple(td.batch_size)
        out.set((key, "xytp") if isinstance(key, str) else (*key, "xytp"), xytp.reshape(*b, self.capacity, 4))
        out.set((key, "count") if isinstance(key, str) else (*key, "count"), count.reshape(b))
        out.set((key, "overflow") if isinstance(key, str) else (*key, "overflow"), overflow.reshape(b))
        return out

    def transform_observation_spec(self, observation_spec):
        b = observation_spec.shape
        dev = observation_spec.device
        del observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Composite(
            xytp=Unbounded(shape=(*b, self.capacity, 4), dtype=torch.float32, device=dev),
            count=Bounded(0, self.capacity, shape=b, dtype=torch.int64, device=dev),
            overflow=Unbounded(shape=b, dtype=torch.int64, device=dev),
            shape=b,
            device=dev,
        )
        return observation_spec


def check_events_contained(env) -> None:
    """Refuse an env whose observations still carry ragged events (a spec with a ``-1`` dimension).

    TorchRL's batched paths (``rollout``'s time stacking, ``SerialEnv`` / ``ParallelEnv``, collectors, replay
    buffers) cannot hold ragged tensors and fail deep inside ``tensordict`` when they meet them. Call this on the
    env a policy will see: it names the keys and the two remedies.

    Examples:
        >>> from torchrl.envs import Compose, ExcludeTransform, TransformedEnv
        >>> from evrl.envs import MovingBarEnv
        >>> from evrl.transforms import EventSimulator
        >>> check_events_contained(TransformedEnv(MovingBarEnv(8, 8), Compose(EventSimulator(0.2),
        ...                                                                    ExcludeTransform("events"))))
        >>> check_events_contained(TransformedEnv(MovingBarEnv(8, 8), EventSimulator(0.2)))
        Traceback (most recent call last):
        ...
        ValueError: the env's observations hold ragged events under ['events']: TorchRL's batched paths cannot stack them. Consume them in the step and drop them (EventsToFrame or EventEncoder, then ExcludeTransform('events')), or export them padded with PadEvents(capacity).
    """
    spec = env.observation_spec
    ragged = [k for k, s in spec.items(include_nested=True, leaves_only=True) if -1 in tuple(s.shape)]
    if ragged:
        names = [k if isinstance(k, str) else "/".join(k) for k in ragged]
        raise ValueError(f"the env's observations hold ragged events under {names}: TorchRL's batched paths cannot "
                         f"stack them. Consume them in the step and drop them (EventsToFrame or EventEncoder, then "
                         f"ExcludeTransform('events')), or export them padded with PadEvents(capacity).")
