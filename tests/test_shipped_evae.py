"""The shipped eVAE: its file verifies, fits the default run, and a damaged or unfitting file is refused."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from evrl.modules import EventVAE
from evrl.rl.config import EVAEConfig, LoggerConfig
from evrl.rl.encoders import choose_evae
from evrl.rl.shipped_evae import SHIPPED_EVAES, export_evae, find_shipped_evae


def test_the_shipped_file_verifies_loads_and_fits_the_default_run():
    (shipped,) = [s for s in SHIPPED_EVAES if s.name == "evae_full_200hz"]
    path = shipped.verified_path()
    assert path.stat().st_size < 10 * 2**20  # weights only: a few MB
    vae = EventVAE.load(path)
    assert vae.config.use_polarity and vae.config.use_time and vae.config.sensor_size == (64, 64)
    assert vae.config.extra == {"threshold": 0.2, "control_hz": 200.0}
    assert find_shipped_evae(EVAEConfig()) == path  # the default ppo_brp pretraining's inputs, camera and shape
    assert find_shipped_evae(EVAEConfig(seed=3, steps=10)) == path  # how it trains is not what must match
    notime = find_shipped_evae(EVAEConfig(use_time=False))  # representation=full_notime's
    assert notime.name == "evae_full_notime_200hz.pt" and not EventVAE.load(notime).config.use_time


@pytest.mark.parametrize("change", [{"threshold": 0.3}, {"control_hz": 100.0}, {"use_polarity": False},
                                    {"use_time": False, "use_polarity": False}, {"widths": [16, 32, 64]},
                                    {"pool": "max_sum", "use_time": False}])
def test_a_run_with_another_camera_or_shape_does_not_get_it(change):
    cfg = EVAEConfig(**change)
    assert find_shipped_evae(cfg) is None
    with pytest.raises(ValueError, match=f"{next(iter(change))}: shipped"):
        find_shipped_evae(cfg, require=True)
    assert find_shipped_evae(EVAEConfig(), camera_size=32) is None


def test_a_damaged_file_is_refused_naming_both_hashes(tmp_path):
    (shipped,) = SHIPPED_EVAES[:1]
    broken = tmp_path / shipped.file
    data = bytearray(shipped.path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    broken.write_bytes(bytes(data))
    copy = dataclasses.replace(shipped, root=tmp_path)
    with pytest.raises(ValueError, match=f"expected {shipped.sha256}"):
        copy.verified_path()
    with pytest.raises(ValueError, match="SHA-256"):
        find_shipped_evae(EVAEConfig(), shipped_evaes=(copy,))


def test_export_keeps_the_weights_and_drops_the_resume_state(tmp_path):
    vae = EventVAE(sensor_size=(16, 16), widths=(4, 8, 8))
    vae.save(tmp_path / "last.pt", step=7, optimizer={"big": torch.zeros(1000)}, train_config={"seed": 0})
    sha = export_evae(tmp_path / "last.pt", tmp_path / "out.pt", command="x")
    out = torch.load(tmp_path / "out.pt", weights_only=False)
    assert "optimizer" not in out and out["command"] == "x" and out["step"] == 7 and len(sha) == 64
    assert out["train_config"]["event_weight"] == 1.0  # keys newer than the run: the values it trained with
    assert all(torch.equal(out["state_dict"][k], v) for k, v in vae.state_dict().items())


def test_choose_evae_takes_the_shipped_one_unless_told_to_pretrain(tmp_path):
    assert choose_evae(EVAEConfig(), "auto", tmp_path, LoggerConfig()) == SHIPPED_EVAES[0].path
    assert choose_evae(EVAEConfig(), "shipped", tmp_path, LoggerConfig()) == SHIPPED_EVAES[0].path
    with pytest.raises(ValueError, match="evae_source must be"):
        choose_evae(EVAEConfig(), "sometimes", tmp_path, LoggerConfig())
    assert not any(tmp_path.iterdir())  # nothing was pretrained


def test_the_mixed_window_evae_serves_every_rate_its_windows_cover():
    """evae_full_notime_mixed (windows of 2.5-22 ms): a run asking for mixed windows gets it at any rate in
    45-400 Hz, a run asking for one rate's windows gets the 200 Hz one, and its policies fly 45-400 Hz only."""
    from evrl.rl.config import EnvConfig
    from evrl.rl.encoders import check_encoder_fits, evae_payload
    from evrl.rl.representations import REPRESENTATIONS
    from evrl.rl.shipped_evae import shipped_evae

    mixed = shipped_evae("evae_full_notime_mixed")
    path = mixed.verified_path()
    assert EventVAE.load(path).config.extra == {"threshold": 0.2, "control_hz": 200.0,
                                                "control_hz_range": [45.0, 400.0]}
    for hz in (45.0, 200.0, 400.0):
        assert find_shipped_evae(EVAEConfig(use_time=False, window="mixed", control_hz=hz)) == path
    assert find_shipped_evae(EVAEConfig(use_time=False)).name == "evae_full_notime_200hz.pt"
    with pytest.raises(ValueError, match=r"evae_full_notime_mixed \(control_hz: shipped '45-400 Hz', run 30.0"):
        find_shipped_evae(EVAEConfig(use_time=False, window="mixed", control_hz=30.0), require=True)
    with pytest.raises(ValueError, match="window: shipped 'step', run 'mixed'"):
        find_shipped_evae(EVAEConfig(use_time=True, window="mixed"), require=True)

    payload = evae_payload("shipped:evae_full_notime_mixed")
    assert payload["sha256"] == mixed.sha256 and payload["source"] == str(path)
    with pytest.raises(ValueError, match=r"no shipped eVAE is called 'nope'; expected one of \['evae_full_200hz'"):
        evae_payload("shipped:nope")
    rep = REPRESENTATIONS["full_notime"]
    for hz in (45.0, 100.0, 400.0):
        check_encoder_fits(payload, EnvConfig(control_hz=hz), rep)
    with pytest.raises(ValueError, match="outside the 45-400 Hz"):
        check_encoder_fits(payload, EnvConfig(control_hz=500.0), rep)
    with pytest.raises(ValueError, match="differs from the control_hz=200.0"):  # a one-rate eVAE: its rate only
        check_encoder_fits(evae_payload("shipped:evae_full_notime_200hz"), EnvConfig(control_hz=45.0), rep)


def test_the_sum_pool_evae_serves_the_runs_that_ask_for_its_pool():
    from evrl.rl.shipped_evae import shipped_evae

    path = shipped_evae("evae_full_notime_mixed_sum").verified_path()
    vae = EventVAE.load(path)
    assert (vae.config.pool, vae.config.use_time, vae.config.target_blur_px) == ("max_sum", False, 2.0)
    assert vae.config.extra["control_hz_range"] == [45.0, 400.0]
    for hz in (45.0, 200.0):
        assert find_shipped_evae(EVAEConfig(use_time=False, window="mixed", pool="max_sum", control_hz=hz)) == path
    assert find_shipped_evae(EVAEConfig(use_time=False, window="mixed")).name == "evae_full_notime_mixed.pt"
    with pytest.raises(ValueError, match=r"evae_full_notime_200hz \(pool: shipped 'max', run 'max_sum'\)"):
        find_shipped_evae(EVAEConfig(use_time=False, pool="max_sum"), require=True)


def test_export_records_the_rates_of_an_evae_trained_before_its_config_did(tmp_path):
    vae = EventVAE(sensor_size=(16, 16), widths=(4, 8, 8), extra={"threshold": 0.2, "control_hz": 200.0})
    vae.save(tmp_path / "last.pt", step=1, train_config={"window": "mixed", "mixed_hz": [400.0, 45.0]})
    export_evae(tmp_path / "last.pt", tmp_path / "out.pt")
    assert EventVAE.load(tmp_path / "out.pt").config.extra["control_hz_range"] == [45.0, 400.0]


def test_a_mixed_window_pretraining_records_the_rates_it_covers():
    from evrl.rl.evae_training import build_model

    assert build_model(EVAEConfig(window="mixed", mixed_hz=[400.0, 45.0], widths=[4, 8, 8]),
                       (16, 16)).config.extra == {"threshold": 0.2, "control_hz": 200.0,
                                                  "control_hz_range": [45.0, 400.0]}
    assert "control_hz_range" not in build_model(EVAEConfig(widths=[4, 8, 8]), (16, 16)).config.extra
