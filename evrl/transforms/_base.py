"""EventTransform: the base of transforms that read (and possibly rewrite) ragged events."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from evrl import events as ev


class EventTransform(Transform):
    """A transform over ragged ``"events"``: ``_transform_events(td, traj_len)`` does the work for steps and for
    offline trajectories alike (``traj_len`` is ``None`` for env steps, ``T`` for ``forward``).
    """

    def __init__(self, in_keys, out_keys):
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))

    @property
    def events_key(self):
        return self.in_keys[0]

    def read_events(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        if self.events_key not in td.keys(include_nested=True):
            raise KeyError(
                f"{type(self).__name__} expected ragged events under {self.events_key!r}; keys are {list(td.keys())}. "
                "Put it after an EventSimulator."
            )
        return ev.unpack_from(td, self.events_key)

    def read_window(self, td: TensorDictBase, key="event_window") -> torch.Tensor:
        w = td.get(key, None)
        if w is None or tuple(w.shape) != (*td.batch_size, 2):
            raise ValueError(
                f"{type(self).__name__} expected {key!r} of shape {(*td.batch_size, 2)} (t_start, t_end), got "
                f"{None if w is None else tuple(w.shape)}."
            )
        return w.reshape(-1, 2).to(torch.float64)

    def write_events(self, td: TensorDictBase, values, offsets) -> TensorDictBase:
        key = self.out_keys[0]
        if td.batch_dims > 1:
            return ev.pack_into(td.exclude(key) if key in td.keys() else td, key, values, offsets)
        return ev.pack_into(td, key, values, offsets)

    def _transform_events(self, td: TensorDictBase, traj_len: int | None) -> TensorDictBase:
        raise NotImplementedError

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._transform_events(next_tensordict, None)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._transform_events(tensordict_reset, None)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use on stored steps or trajectories (batch ``[T]`` or ``[*B, T]``)."""
        traj_len = tensordict.batch_size[-1] if tensordict.batch_dims else 1
        return self._transform_events(tensordict.copy(), traj_len)
