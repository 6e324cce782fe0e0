"""EventVAE: a real overfitting test, KL schedule, checkpoints, TensorDict interface, config checks, max_sum pool."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from evrl import events as ev
from evrl.modules import EventVAE, EventVAEConfig
from evrl.transforms.frames import event_frame


def _bars(n=8, size=16, per_bar=60):
    """``n`` windows, each a vertical bar of events at its own column, ON first half / OFF second half."""
    vals = []
    for i in range(n):
        x = torch.full((per_bar,), float(i * 2 % size))
        y = torch.arange(per_bar).float() % size
        t = torch.linspace(0, 1, per_bar)
        p = torch.where(torch.arange(per_bar) < per_bar // 2, 1.0, -1.0)
        vals.append(torch.stack([x, y, t, p], -1))
    offsets = torch.arange(n + 1) * per_bar
    window = torch.tensor([[0.0, 1.0]] * n, dtype=torch.float64)
    return torch.cat(vals), offsets, window


@pytest.mark.parametrize("use_polarity", [True, False])
def test_overfits_a_tiny_dataset(use_polarity):
    torch.manual_seed(0)
    values, offsets, window = _bars()
    vae = EventVAE(sensor_size=(16, 16), use_polarity=use_polarity, widths=(32, 64, 128), encoder_hidden=64,
                   decoder_hidden=(64, 128), kl_warmup_steps=10_000)
    target = event_frame(values, offsets, window, 16, 16, vae.config.target_mode)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    first = None
    for step in range(300):
        recon, mu, logvar = vae(values, offsets, window)
        losses = vae.loss(recon, target, mu, logvar, vae.config.kl_weight(step))
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        first = float(losses["recon"].detach()) if first is None else first
    with torch.no_grad():
        final = float(vae.loss(vae(values, offsets, window, sample=False)[0], target, mu, logvar, 0.0)["recon"])
    assert final < first / 20, (first, final)


def test_a_frozen_encoder_keeps_its_weights_and_statistics_while_the_decoder_learns():
    torch.manual_seed(0)
    values, offsets, window = _bars()
    vae = EventVAE(sensor_size=(16, 16), widths=(16, 32, 64), encoder_hidden=32, decoder_hidden=(32, 64))
    vae(values, offsets, window)  # one batch in train mode: the context's batch norm has running statistics
    before = {k: v.clone() for k, v in vae.state_dict().items()}
    vae.freeze_encoder().train()
    assert not vae.context.training and not vae.encoder_head.training and vae.decoder.training
    mu0, _ = vae.encode(values, offsets, window)
    target = event_frame(values, offsets, window, 16, 16, vae.config.target_mode)
    opt = torch.optim.Adam([p for p in vae.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(20):
        recon, mu, logvar = vae(values, offsets, window)
        loss = vae.loss(recon, target, mu, logvar, 1e-3)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = vae.state_dict()
    frozen = [k for k in before if not k.startswith("decoder.")]
    assert any("running_mean" in k for k in frozen)  # the batch norm's statistics are among what stays
    assert all(torch.equal(before[k], after[k]) for k in frozen)
    assert not all(torch.equal(before[k], after[k]) for k in before if k.startswith("decoder."))
    # the latent is the one the eval-mode encoder gives (what a policy's EventEncoder sees)
    assert torch.equal(vae.encode(values, offsets, window)[0], mu0)
    copy = EventVAE(vae.config)
    copy.load_state_dict(before)
    with torch.no_grad():
        assert torch.equal(copy.eval().encode(values, offsets, window)[0], mu0)


def test_kl_schedule():
    cfg = EventVAEConfig(kl_warmup_steps=1000, kl_anneal_steps=4000, kl_max_weight=1e-5)
    assert cfg.kl_weight(0) == 0.0 and cfg.kl_weight(999) == 0.0
    assert cfg.kl_weight(3000) == pytest.approx(0.5e-5)
    assert cfg.kl_weight(5000) == pytest.approx(1e-5) and cfg.kl_weight(10**6) == pytest.approx(1e-5)


def test_loss_terms():
    vae = EventVAE(sensor_size=(4, 4), widths=(8, 8, 16))
    mu, logvar = torch.zeros(2, 8), torch.zeros(2, 8)
    target = torch.zeros(2, 1, 4, 4)
    out = vae.loss(target + 0.5, target, mu, logvar, kl_weight=1.0)
    assert out["kl"] == 0.0 and out["recon"] == pytest.approx(0.5 * 0.25)  # Huber: 0.5 x^2 below 1
    mu = torch.ones(2, 8)
    assert vae.loss(target, target, mu, logvar, 1.0)["kl"] == pytest.approx(4.0)  # 0.5 * sum(mu^2)


def test_encode_is_deterministic_and_forward_samples():
    values, offsets, window = _bars(2)
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
    a, _ = vae.encode(values, offsets, window)
    b, _ = vae.encode(values, offsets, window)
    assert torch.equal(a, b)
    r1, r2 = vae(values, offsets, window)[0], vae(values, offsets, window)[0]
    assert not torch.equal(r1, r2)
    assert torch.equal(vae(values, offsets, window, sample=False)[0], vae.decode(a))


def test_checkpoint_round_trip(tmp_path):
    values, offsets, window = _bars(3)
    vae = EventVAE(sensor_size=(16, 16), use_polarity=False, widths=(8, 16, 32), latent_dim=4, recon_loss="bce")
    vae(values, offsets, window)  # a training step moves the context norm's running statistics
    vae.eval()
    vae.save(tmp_path / "m.pt", step=7)
    loaded = EventVAE.load(tmp_path / "m.pt").eval()
    assert loaded.config == vae.config
    assert torch.equal(loaded.encode(values, offsets, window)[0], vae.encode(values, offsets, window)[0])
    assert torch.load(tmp_path / "m.pt", weights_only=False)["step"] == 7
    torch.save({"weights": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad.pt has no 'kind' entry.*expected an 'evae' checkpoint"):
        EventVAE.load(tmp_path / "bad.pt")


def test_encoder_tensordict_module():
    values, offsets, window = _bars(3)
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32)).eval()
    module = vae.encoder_module()
    td = module(TensorDict(events=ev.from_csr(values, offsets), event_window=window, batch_size=[3]))
    assert td["latent"].shape == (3, 8)
    assert torch.equal(td["latent"], vae.encode(values, offsets, window)[0])
    single = module(TensorDict(events=values[:60], event_window=window[0], batch_size=[]))
    assert torch.allclose(single["latent"], td["latent"][0], atol=1e-6)


def test_variants_are_one_argument_and_bad_config_errors():
    full, xy = EventVAE(widths=(8, 8, 16)), EventVAE(widths=(8, 8, 16), use_polarity=False)
    assert full.context.mlp[0].in_features == 3 and xy.context.mlp[0].in_features == 2
    assert full.config.target_mode == "time_weighted" and xy.config.target_mode == "recency"
    with pytest.raises(ValueError, match="recon_loss"):
        EventVAEConfig(recon_loss="l1")
    with pytest.raises(ValueError, match="bce"):
        EventVAEConfig(recon_loss="bce", use_polarity=True)


def test_context_norm_is_batch_independent_in_eval():
    values, offsets, window = _bars(4)
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
    for _ in range(3):
        vae(values, offsets, window)
    vae.eval()
    together = vae.encode(values, offsets, window)[0]
    alone = vae.encode(values[:60], torch.tensor([0, 60]), window[:1])[0]
    assert torch.allclose(together[:1], alone, atol=1e-6)
    assert EventVAE(widths=(8, 8, 16), context_norm=False).encoder_head[0].__class__.__name__ == "Linear"


def test_checkpoints_from_before_context_norm_still_load(tmp_path):
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32), context_norm=False)
    vae.save(tmp_path / "old.pt")
    ckpt = torch.load(tmp_path / "old.pt", weights_only=False)
    del ckpt["config"]["context_norm"]  # what a checkpoint written before the field looks like
    torch.save(ckpt, tmp_path / "old.pt")
    assert EventVAE.load(tmp_path / "old.pt").config.context_norm is False


def test_files_written_before_checkpoints_had_a_kind_still_load(tmp_path):
    from evrl.rl import evae_payload

    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
    torch.save({"config": dataclasses.asdict(vae.config), "state_dict": vae.state_dict(), "step": 3}, tmp_path / "o.pt")
    assert EventVAE.load(tmp_path / "o.pt").config == vae.config
    assert evae_payload(tmp_path / "o.pt")["config"] == dataclasses.asdict(vae.config)


def _random_windows(n_windows=6, size=16, seed=0):
    """Windows of 0-40 random events (one empty), pixels drawn from a small patch so that codes repeat."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 40, (n_windows,), generator=g)
    counts[1] = 0
    e = int(counts.sum())
    values = torch.stack([torch.randint(0, size // 2, (e,), generator=g).float(),
                          torch.randint(0, size // 2, (e,), generator=g).float(), torch.rand(e, generator=g),
                          torch.randint(0, 2, (e,), generator=g).float() * 2 - 1], -1)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
    return values, offsets, torch.tensor([[0.0, 1.0]] * n_windows, dtype=torch.float64)


@pytest.mark.parametrize("histogram", ["dense", "sparse"])
def test_the_sum_pool_s_sums_are_the_sum_of_every_event_s_features_with_their_gradient(histogram, monkeypatch):
    from evrl.modules import context
    if histogram == "sparse":  # the window-by-code histogram as a sparse matrix, as for large batches
        monkeypatch.setattr(context, "_DENSE_HISTOGRAM_NUMEL", 0)
    torch.manual_seed(0)
    values, offsets, _ = _random_windows()
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32), use_time=False, pool="max_sum")
    mlp = vae.context.mlp
    summed = vae.context.sum_ragged(values, offsets)
    grads = torch.autograd.grad((summed * torch.arange(32.0)).sum(), list(mlp.parameters()))
    # brute force: each event's features through the MLP, one event at a time, added to its window's row
    ref = torch.zeros(offsets.numel() - 1, 32)
    seg = ev.segment_ids(offsets)
    for i in range(values.shape[0]):
        x = torch.stack([(2 * values[i, 0] + 1) / 16 - 1, (2 * values[i, 1] + 1) / 16 - 1, values[i, 3]])
        ref[seg[i]] += torch.relu(mlp(x))
    ref_grads = torch.autograd.grad((ref * torch.arange(32.0)).sum(), list(mlp.parameters()))
    assert torch.allclose(summed, ref, rtol=1e-5, atol=1e-5) and summed[1].eq(0).all()
    with torch.no_grad():  # inference reads the kept table: the same sums
        assert torch.allclose(vae.context.sum_ragged(values, offsets), ref, rtol=1e-5, atol=1e-5)
    for g, r in zip(grads, ref_grads):
        assert torch.allclose(g, r, rtol=1e-4, atol=1e-4)


def test_max_sum_pool_feeds_the_head_both_halves_and_stays_symmetric_and_batch_independent():
    torch.manual_seed(0)
    values, offsets, window = _random_windows()
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32), use_time=False, pool="max_sum")
    assert vae.encoder_head[0].num_features == 64 and vae.encoder_head[1].in_features == 64
    vae(values, offsets, window)  # running statistics for the batch norm
    vae.eval()
    mu = vae.encode(values, offsets, window)[0]
    s, e = int(offsets[2]), int(offsets[3])  # window 2 alone, its events reversed
    alone = vae.encode(values[s:e].flip(0), torch.tensor([0, e - s]), window[:1])[0]
    assert torch.allclose(mu[2:3], alone, atol=1e-5)
    # the sum counts: one event repeated changes the latent, where the max alone cannot see it
    once, twice = values[s:s + 1], values[s:s + 1].repeat(2, 1)
    mu1 = vae.encode(once, torch.tensor([0, 1]), window[:1])[0]
    mu2 = vae.encode(twice, torch.tensor([0, 2]), window[:1])[0]
    assert not torch.allclose(mu1, mu2)
    paper = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32), use_time=False).eval()
    assert torch.equal(paper.encode(once, torch.tensor([0, 1]), window[:1])[0],
                       paper.encode(twice, torch.tensor([0, 2]), window[:1])[0])


def test_max_sum_pool_is_refused_where_it_is_not_defined():
    with pytest.raises(ValueError, match="pool must be one of"):
        EventVAEConfig(pool="mean")
    with pytest.raises(ValueError, match="pool='max_sum' needs use_time=False"):
        EventVAEConfig(pool="max_sum")  # the time code is on by default
    with pytest.raises(ValueError, match="context_norm=False"):
        EventVAEConfig(pool="max_sum", use_time=False, context_norm=False)
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32), use_time=False, pool="max_sum")
    with pytest.raises(ValueError, match="outside the sensor_size"):
        vae.context.sum_ragged(torch.tensor([[20.0, 1.0, 0.5, 1.0]]), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="without the time code"):
        EventVAE(sensor_size=(16, 16), widths=(8, 16, 32)).context.sum_ragged(*_random_windows()[:2])
    with pytest.raises(ValueError, match="without the time code"):  # refused before the max is computed
        EventVAE(sensor_size=(16, 16), widths=(8, 16, 32)).context.forward_ragged(*_random_windows(), with_sum=True)


def test_checkpoints_from_before_the_pool_existed_load_as_the_paper_s_max(tmp_path):
    vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
    vae.save(tmp_path / "old.pt")
    ckpt = torch.load(tmp_path / "old.pt", weights_only=False)
    del ckpt["config"]["pool"]
    torch.save(ckpt, tmp_path / "old.pt")
    assert EventVAE.load(tmp_path / "old.pt").config.pool == "max"
