"""The NatureCNN encoder of Stable-Baselines3's CnnPolicy: :class:`ImageFeatures` (the CNN and an extra vector, the
trunk a policy and a value head share, as CnnPolicy does) and :class:`ImageActorCriticNet` (a CNN and an MLP head of
its own)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.modules import MLP, ConvNet


class NatureCNN(nn.Module):
    """Mnih et al. (2015)'s convolutional encoder as Stable-Baselines3's ``CnnPolicy`` uses it (the paper's EIP and
    RGB baselines): 32 8x8 filters stride 4, 64 4x4 stride 2, 64 3x3 stride 1 (ReLU), flattened, a linear layer
    to ``features`` (ReLU). Built from TorchRL's ``ConvNet`` and ``MLP``.

    Args:
        in_channels: image channels (stacked frames x channels per frame).
        image_size: ``(height, width)``; at least 36 x 36 for the three convolutions.
        features: output size (SB3: 512).

    Examples:
        >>> import torch
        >>> from evrl.modules.cnn import NatureCNN
        >>> NatureCNN(3, (64, 64))(torch.zeros(5, 3, 64, 64)).shape
        torch.Size([5, 512])
    """

    def __init__(self, in_channels: int, image_size: tuple[int, int], features: int = 512):
        super().__init__()
        h, w = (int(s) for s in image_size)
        if h < 36 or w < 36:
            raise ValueError(f"image_size must be at least 36 x 36 for NatureCNN's convolutions, got {(h, w)}.")
        self.conv = ConvNet(in_features=int(in_channels), num_cells=[32, 64, 64], kernel_sizes=[8, 4, 3],
                            strides=[4, 2, 1], activation_class=nn.ReLU)
        # Filters stored channels-last (NHWC): oneDNN then runs the convolutions in that layout whatever the input's
        # (which stays NCHW, as TorchRL's vmap-ed value estimators need). On this 2-core CPU the forward + backward
        # of RGB's 9 input channels takes 1.33x less thread time so, EIP's 3 the same (benchmarks/bench_image_ppo.py,
        # docs/benchmarks.md). The same function: outputs equal the NCHW filters' to float rounding (tested);
        # load_state_dict and Adam's moments keep the layout.
        self.conv.to(memory_format=torch.channels_last)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, int(in_channels), h, w)).shape[-1]
        self.linear = nn.Sequential(nn.Linear(flat, int(features)), nn.ReLU())
        self.out_features = int(features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        batch = image.shape[:-3]
        out = self.linear(self.conv(image.reshape(-1, *image.shape[-3:])))
        return out.reshape(*batch, self.out_features)


def _append_extra(feats: torch.Tensor, extra: torch.Tensor | None, extra_features: int) -> torch.Tensor:
    if not extra_features:
        return feats
    if extra is None or extra.shape[-1] != extra_features:
        raise ValueError(f"extra must be [*B, {extra_features}], got {None if extra is None else tuple(extra.shape)}.")
    return torch.cat([feats, extra.to(feats.dtype)], -1)


class ImageFeatures(nn.Module):
    """``image [*B, C, H, W]`` (and an optional vector ``extra [*B, E]``) -> ``[*B, features + E]``: the
    :class:`NatureCNN` features with the extra vector appended. The trunk that Stable-Baselines3's ``CnnPolicy``
    shares between its policy and value heads (``share_features_extractor=True``, its default).

    Examples:
        >>> import torch
        >>> from evrl.modules.cnn import ImageFeatures
        >>> trunk = ImageFeatures(3, (64, 64), extra_features=1)
        >>> trunk.out_features, trunk(torch.zeros(2, 3, 64, 64), torch.zeros(2, 1)).shape
        (513, torch.Size([2, 513]))
    """

    def __init__(self, in_channels: int, image_size: tuple[int, int], extra_features: int = 0, features: int = 512):
        super().__init__()
        self.cnn = NatureCNN(in_channels, image_size, features)
        self.extra_features = int(extra_features)
        self.out_features = int(features) + self.extra_features

    def forward(self, image: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        return _append_extra(self.cnn(image), extra, self.extra_features)


class ImageActorCriticNet(nn.Module):
    """``image [*B, C, H, W]`` (and an optional vector ``extra [*B, E]``, e.g. the lateral offset) -> ``[*B, out]``:
    :class:`NatureCNN` features, the extra vector appended, then a tanh MLP of ``hidden`` layers.

    Examples:
        >>> import torch
        >>> from evrl.modules.cnn import ImageActorCriticNet
        >>> net = ImageActorCriticNet(3, (64, 64), out_features=3, extra_features=1, hidden=(64,))
        >>> net(torch.zeros(2, 3, 64, 64), torch.zeros(2, 1)).shape
        torch.Size([2, 3])
    """

    def __init__(self, in_channels: int, image_size: tuple[int, int], out_features: int, extra_features: int = 0,
                 hidden: Sequence[int] = (64, 64), features: int = 512):
        super().__init__()
        self.cnn = NatureCNN(in_channels, image_size, features)
        self.extra_features = int(extra_features)
        self.head = MLP(in_features=features + self.extra_features, out_features=int(out_features),
                        num_cells=list(hidden), activation_class=nn.Tanh)

    def forward(self, image: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        return self.head(_append_extra(self.cnn(image), extra, self.extra_features))
