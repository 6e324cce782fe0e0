"""EventEncoder: a frozen event encoder (e.g. the eVAE's) as a TorchRL transform: events -> latent."""
from __future__ import annotations

import pathlib

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs.transforms import Transform


class EventEncoder(Transform):
    """Runs a frozen ``TensorDictModule`` on each step's ragged events (``"events"``, ``"event_window"``) and
    writes its output (``"latent"``), on reset as well as on step, so ``CatFrames`` downstream sees a
    latent for every observation. TorchRL's ``ModuleTransform`` has no reset hook; this one does.

    The module runs under ``torch.no_grad`` in eval mode; its parameters are frozen. Offline, ``forward``
    encodes stored events of any batch (``[T]``, or ``[B, T]`` as a lazy stack).

    Args:
        module: a ``TensorDictModule`` with ``in_keys`` (events, window) and one out key, e.g.
            ``EventVAE.encoder_module()``.
        latent_dim: size of the output (read from the module's ``vae.config.latent_dim`` when omitted).

    Examples:
        >>> from torchrl.envs import CatFrames, Compose, ExcludeTransform, TransformedEnv
        >>> from evrl.envs import MovingBarEnv
        >>> from evrl.modules import EventVAE
        >>> from evrl.transforms import EventEncoder, EventSimulator
        >>> vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
        >>> env = TransformedEnv(MovingBarEnv(16, 16, seed=0), Compose(
        ...     EventSimulator(0.2), EventEncoder(vae.encoder_module()),
        ...     CatFrames(N=3, dim=-1, in_keys=["latent"], out_keys=["observation"]),
        ...     ExcludeTransform("events", "pixels")))
        >>> env.rollout(4)["next", "observation"].shape
        torch.Size([4, 24])
    """

    def __init__(self, module: TensorDictModuleBase, latent_dim: int | None = None):
        super().__init__(in_keys=list(module.in_keys), out_keys=list(module.out_keys))
        if len(module.out_keys) != 1:
            raise ValueError(f"the encoder module must write one key, got out_keys={module.out_keys}.")
        if latent_dim is None:
            vae = getattr(module.module, "vae", None)
            if vae is None:
                raise ValueError("pass latent_dim: it cannot be read from this module.")
            latent_dim = vae.config.latent_dim
        self.latent_dim = int(latent_dim)
        self.module = module.eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    @classmethod
    def from_checkpoint(cls, path: str | pathlib.Path, device: str | torch.device = "cpu", out_key: str = "latent",
                        in_keys=("events", "event_window")) -> EventEncoder:
        """The mean encoder of an :class:`~evrl.modules.EventVAE` checkpoint."""
        from evrl.modules import EventVAE

        vae = EventVAE.load(path, map_location=device)
        return cls(vae.encoder_module(in_keys=in_keys, out_keys=(out_key,)), vae.config.latent_dim)

    def _encode(self, td: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            if td.batch_dims > 1:  # ragged events of 2+ batch dims come as a lazy stack: encode each row
                return torch.stack([self._encode(sub) for sub in td.unbind(0)], 0)
            return self.module(td)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._encode(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._encode(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._encode(tensordict.copy())

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*observation_spec.shape, self.latent_dim),
                                                       dtype=torch.float32, device=observation_spec.device)
        return observation_spec
