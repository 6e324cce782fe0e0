"""NatureCNN / ImageActorCriticNet: SB3 CnnPolicy's layer sizes worked out by hand, the extra input, bad shapes."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from evrl.modules.cnn import ImageActorCriticNet, ImageFeatures, NatureCNN


def test_nature_cnn_layers_are_sb3s():
    cnn = NatureCNN(3, (64, 64))
    convs = [m for m in cnn.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (3, 32, (8, 8), (4, 4)), (32, 64, (4, 4), (2, 2)), (64, 64, (3, 3), (1, 1))]
    # 64 -> (64 - 8) / 4 + 1 = 15 -> (15 - 4) / 2 + 1 = 6 -> (6 - 3) + 1 = 4: 64 x 4 x 4 = 1024 features into 512
    linear = [m for m in cnn.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == [(1024, 512)]
    assert cnn(torch.rand(2, 5, 3, 64, 64)).shape == (2, 5, 512)  # any batch shape


def test_extra_vector_enters_after_the_cnn():
    torch.manual_seed(0)
    net = ImageActorCriticNet(9, (64, 64), out_features=3, extra_features=1, hidden=(16,))
    img = torch.rand(4, 9, 64, 64)
    a, b = net(img, torch.zeros(4, 1)), net(img, torch.ones(4, 1))
    assert a.shape == (4, 3) and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="extra must be"):
        net(img)


def test_too_small_images_are_refused():
    with pytest.raises(ValueError, match="at least 36 x 36"):
        NatureCNN(1, (32, 32))


def test_image_features_are_the_cnns_with_the_extra_vector_appended():
    torch.manual_seed(0)
    trunk = ImageFeatures(3, (64, 64), extra_features=2)
    img, extra = torch.rand(4, 3, 64, 64), torch.rand(4, 2)
    out = trunk(img, extra)
    assert trunk.out_features == 514 and out.shape == (4, 514)
    torch.testing.assert_close(out[:, :512], trunk.cnn(img))
    torch.testing.assert_close(out[:, 512:], extra)
    with pytest.raises(ValueError, match=r"extra must be \[\*B, 2\]"):
        trunk(img, torch.rand(4, 1))


def test_channels_last_filters_compute_the_plain_convolutions_and_survive_a_checkpoint():
    torch.manual_seed(0)
    cnn = NatureCNN(9, (64, 64))
    convs = [m for m in cnn.modules() if isinstance(m, nn.Conv2d)]
    assert all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
    img = torch.rand(3, 9, 64, 64)
    x = img  # the reference: the same filters as plain NCHW tensors, layer by layer with torch.nn.functional
    for c in convs:
        x = torch.relu(nn.functional.conv2d(x, c.weight.contiguous(), c.bias, c.stride))
    linear = next(m for m in cnn.modules() if isinstance(m, nn.Linear))
    torch.testing.assert_close(cnn(img), torch.relu(linear(x.flatten(1))), rtol=1e-5, atol=1e-6)
    # a state dict loads into a fresh model to the same function and layout; Adam's moments keep the layout
    fresh = NatureCNN(9, (64, 64))
    fresh.load_state_dict(cnn.state_dict())
    assert torch.equal(fresh(img), cnn(img))
    assert fresh.conv[0].weight.is_contiguous(memory_format=torch.channels_last)
    opt = torch.optim.Adam(cnn.parameters())
    cnn(img).sum().backward()
    opt.step()
    assert opt.state[convs[0].weight]["exp_avg"].is_contiguous(memory_format=torch.channels_last)
