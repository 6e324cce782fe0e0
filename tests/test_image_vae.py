"""EventImageVAE (the EIVAE baseline): shapes, config checks, the shared loss, files, and that it learns."""
from __future__ import annotations

import pytest
import torch

from evrl.modules.image_vae import EventImageVAE, EventImageVAEConfig


def test_shapes_and_signed_or_unsigned_outputs():
    signed = EventImageVAE(sensor_size=(32, 16), channels=(4, 8), latent_dim=5)
    recon, mu, logvar = signed(torch.zeros(2, 1, 16, 32))
    assert recon.shape == (2, 1, 16, 32) and mu.shape == logvar.shape == (2, 5)
    assert float(recon.min()) >= -1 and float(recon.max()) <= 1
    unsigned = EventImageVAE(sensor_size=(16, 16), channels=(4, 8), frame_mode="recency", recon_loss="bce")
    recon, _, _ = unsigned(torch.zeros(2, 1, 16, 16))
    assert float(recon.min()) >= 0  # sigmoid
    with pytest.raises(ValueError, match=r"image must be \[B, 1, 16, 32\]"):
        signed.encode(torch.zeros(2, 1, 32, 32))


@pytest.mark.parametrize("kwargs, match", [
    ({"sensor_size": (30, 32), "channels": (4, 8)}, "multiple of 4"),
    ({"frame_mode": "count"}, "frame_mode"),
    ({"recon_loss": "bce"}, "bce only for unsigned"),
    ({"event_weight": 0.0}, "event_weight"),
])
def test_bad_configs_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EventImageVAEConfig(**kwargs)


def test_payload_and_file_round_trip(tmp_path):
    torch.manual_seed(0)
    vae = EventImageVAE(sensor_size=(16, 16), channels=(4, 8), extra={"threshold": 0.2})
    vae.save(tmp_path / "v.pt", step=3)
    again = EventImageVAE.load(tmp_path / "v.pt")
    x = torch.randn(3, 1, 16, 16)
    assert torch.equal(vae.encode(x)[0], again.encode(x)[0]) and again.config.extra == {"threshold": 0.2}
    module = again.encoder_module()
    from tensordict import TensorDict

    td = module(TensorDict(frame=x.reshape(3, 1, 1, 16, 16), batch_size=[3, 1]))
    assert td["latent"].shape == (3, 1, 8) and torch.allclose(td["latent"][:, 0], vae.encode(x)[0])
    with pytest.raises(ValueError, match="'eivae' checkpoint"):
        from evrl.modules import EventVAE

        EventVAE(sensor_size=(16, 16), widths=(4, 4, 4)).save(tmp_path / "e.pt")
        EventImageVAE.load(tmp_path / "e.pt")


def test_it_learns_to_reconstruct_a_few_event_images():
    """Four sparse signed images (a bar at four places): after training, the reconstruction error is far below the
    mean image's, the best any constant does."""
    torch.manual_seed(0)
    images = torch.zeros(4, 1, 16, 16)
    for i in range(4):
        images[i, 0, 2:14, 2 + 3 * i] = 1.0
        images[i, 0, 2:14, 3 + 3 * i] = -1.0
    vae = EventImageVAE(sensor_size=(16, 16), channels=(8, 16), latent_dim=4, kl_max_weight=0.0)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    for _ in range(400):
        recon, mu, logvar = vae(images, sample=False)
        loss = vae.loss(recon, images, mu, logvar, 0.0)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        recon, _, _ = vae(images, sample=False)
    mse = float((recon - images).pow(2).mean())
    baseline = float((images - images.mean(0, keepdim=True)).pow(2).mean())
    assert mse < 0.1 * baseline
