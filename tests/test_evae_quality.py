"""evae_quality: the reconstruction metrics against brute force, the probe on known functions, the labelled
held-out collection, and the whole evaluation of a tiny eVAE."""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest
import torch

from evrl.data import EventDataset
from evrl.data.collect import LABEL_NAMES, collect_events
from evrl.modules import EventVAE, EventVAEConfig
from evrl.rl.evae_quality import (auroc, course_of_steps, evaluate_evae, iou_at_k, latent_probe, latent_probe_cv,
                                  reconstruction_metrics, r2_score)


def _brute_auroc(score, label):
    pos = [s for s, l in zip(score.tolist(), label.tolist()) if l]
    neg = [s for s, l in zip(score.tolist(), label.tolist()) if not l]
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


def test_auroc_equals_the_pairwise_count_with_ties():
    g = torch.Generator().manual_seed(0)
    score = torch.randint(0, 6, (300,), generator=g).float()  # many ties
    label = torch.rand(300, generator=g) < 0.3 + 0.1 * score / 6
    assert auroc(score, label) == pytest.approx(_brute_auroc(score, label), abs=1e-12)
    assert auroc(torch.tensor([0.1, 0.9]), torch.tensor([False, True])) == 1.0
    assert auroc(torch.tensor([0.9, 0.1]), torch.tensor([False, True])) == 0.0
    assert math.isnan(auroc(torch.rand(5), torch.zeros(5, dtype=torch.bool)))


def test_iou_at_k_by_hand():
    score = torch.tensor([[0.9, 0.8, 0.1, 0.0], [0.0, 0.0, 0.0, 0.0], [0.2, 0.9, 0.8, 0.1]])
    hit = torch.tensor([[True, False, True, False], [False] * 4, [False, True, True, False]])
    # row 0: top-2 = {0, 1}, hits {0, 2}: IoU 1/3; row 1 has no hit (left out); row 2: top-2 = hits: 1
    assert iou_at_k(score, hit) == pytest.approx((1 / 3 + 1) / 2)


def test_reconstruction_metrics_of_a_known_error():
    target = torch.zeros(2, 1, 2, 2)
    target[0, 0, 0, 0] = 1.0
    recon = target.clone()
    recon[1, 0, 1, 1] = 0.5  # one wrong pixel of 8: mse 0.25 / 8
    m = reconstruction_metrics(recon, target)
    # the mean image is 0.5 at (0, 0): both windows miss it by 0.5 there, mse 2 * 0.25 / 8
    assert m["recon_mse"] == pytest.approx(0.25 / 8) and m["mean_image_mse"] == pytest.approx(0.5 / 8)
    assert m["recon_ratio"] == pytest.approx(0.5) and m["event_pixel_fraction"] == pytest.approx(1 / 8)
    assert m["iou_at_k"] == 1.0 and m["auroc"] == pytest.approx(_brute_auroc(recon.abs().reshape(-1),
                                                                               target.reshape(-1) != 0))
    with pytest.raises(ValueError, match="one shape"):
        reconstruction_metrics(recon, target[:1])


def test_rank_k_ratio_against_an_explicit_projection():
    from evrl.rl.evae_quality import rank_k_ratio

    g = torch.Generator().manual_seed(0)
    low = torch.randn(50, 3, generator=g, dtype=torch.float64) @ torch.randn(3, 36, generator=g, dtype=torch.float64)
    images = (low + 5.0).reshape(50, 1, 6, 6)  # rank 3 about a constant image
    assert rank_k_ratio(images, 3) < 1e-20 and rank_k_ratio(images, 0) == pytest.approx(1.0)
    noisy = images + torch.randn(images.shape, generator=g, dtype=torch.float64)
    x = noisy.flatten(1) - noisy.flatten(1).mean(0)
    vecs = torch.linalg.eigh(x.T @ x).eigenvectors[:, -2:]  # the 2 leading principal directions
    projected = x @ vecs @ vecs.T
    assert rank_k_ratio(noisy, 2) == pytest.approx(float((x - projected).pow(2).sum() / x.pow(2).sum()), rel=1e-9)
    with pytest.raises(ValueError, match="k must be >= 0, got -1"):
        rank_k_ratio(noisy, -1)


def test_previous_window_ratio_of_a_repeating_and_of_an_independent_flight():
    from evrl.rl.evae_quality import previous_window_ratio

    g = torch.Generator().manual_seed(1)
    scenes = (torch.rand(4, 1, 8, 8, generator=g) < 0.2).double()
    still = scenes.repeat_interleave(25, 0)  # 4 flights, each the same window 25 times
    episodes = torch.arange(4).repeat_interleave(25)
    assert previous_window_ratio(still, episodes, sigma=0.0) < 1e-20  # the predecessor is the window itself
    assert 0.0 < previous_window_ratio(still, episodes, sigma=1.0) < 1.0  # blurred: close, not exact
    noise = (torch.rand(2000, 1, 8, 8, generator=g) < 0.2).double()  # every window drawn afresh
    assert previous_window_ratio(noise, torch.zeros(2000, dtype=torch.long), 0.0) == pytest.approx(1.0, abs=0.01)
    # windows of different flights never predict each other: 1 window per flight leaves nothing to score
    assert math.isnan(previous_window_ratio(noise[:5], torch.arange(5), 0.0))
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        previous_window_ratio(still, episodes, sigma=-1.0)


def test_probe_recovers_what_the_latent_holds_and_not_what_it_lacks():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(600, 4, generator=g)
    groups = torch.arange(600) // 20  # 30 "episodes"
    labels = torch.stack([2 * z[:, 0] - z[:, 1],              # linear in z
                          torch.sin(2 * z[:, 2]),               # not linear, smooth
                          torch.randn(600, generator=g)], 1)    # unrelated
    labels[::7, 1] = float("nan")
    r = latent_probe(z, labels, groups, ["lin", "sin", "noise"], seed=0)
    assert r["linear"]["lin"] == pytest.approx(1.0, abs=1e-9)
    assert r["mlp"]["sin"] > 0.9 > r["linear"]["sin"]
    assert r["linear"]["noise"] < 0.05 and r["mlp"]["noise"] < 0.1
    fit, held = r["windows"]["sin"]
    assert fit + held == 600 - len(range(0, 600, 7)) and r["windows"]["lin"][0] + r["windows"]["lin"][1] == 600
    assert held > 0 and r["windows"]["lin"][1] % 20 == 0  # whole episodes held out
    with pytest.raises(ValueError, match="at least 2 episodes"):
        latent_probe(z, labels, torch.zeros(600, dtype=torch.long), ["a", "b", "c"])
    assert r2_score(torch.ones(3), torch.ones(3)) != r2_score(torch.ones(3), torch.ones(3))  # NaN: no variance


def test_cross_validated_probe_reads_a_known_r2_and_does_not_learn_the_flights():
    """Out-of-fold R² over whole episodes: a label that is one latent plus noise of the same variance has R² 1/2
    (analytic); a label that is a constant of each flight, which the latents identify (one-hot) but do not explain,
    is not predicted for flights the fit never saw (a split that mixes windows of one flight reads R² ~1 there)."""
    g = torch.Generator().manual_seed(1)
    groups = torch.arange(40).repeat_interleave(50)  # 40 flights of 50 windows
    z = torch.randn(2000, 8, generator=g, dtype=torch.float64)
    half = z[:, 0] + torch.randn(2000, generator=g, dtype=torch.float64)
    flight = torch.eye(40, dtype=torch.float64)[groups] + 0.01 * torch.randn(2000, 40, generator=g, dtype=torch.float64)
    const = torch.randn(40, generator=g, dtype=torch.float64)[groups]
    r = latent_probe_cv(z, half[:, None], groups, ["half"], folds=5, seed=0)
    assert r["r2"]["half"] == pytest.approx(0.5, abs=0.05) and len(r["fold_r2"]["half"]) == 5
    assert all(abs(f - 0.5) < 0.15 for f in r["fold_r2"]["half"])
    leak = latent_probe_cv(flight, const[:, None], groups, ["const"], folds=5, seed=0)
    assert leak["r2"]["const"] < 0.2
    mixed = latent_probe_cv(flight, const[:, None], torch.arange(2000), ["const"])
    assert mixed["r2"]["const"] > 0.9  # windows as their own groups: the flights leak into the fit
    with pytest.raises(ValueError, match="folds must lie in"):
        latent_probe_cv(z, half[:, None], groups, ["half"], folds=41)


def test_cross_validated_mlp_probe_reads_a_nonlinear_label_the_linear_one_cannot():
    """The cross-validated MLP: a label cos(2 z0) (even in z0, so no linear part: linear R² 0, analytic) is read;
    noise is not; NaN labels (a third of the windows) are left out of its fit and of its R²; a constant of each
    flight that the latents identify is not predicted for flights the fit never saw."""
    g = torch.Generator().manual_seed(2)
    groups = torch.arange(30).repeat_interleave(40)
    z = torch.randn(1200, 4, generator=g, dtype=torch.float64)
    wave = torch.cos(2 * z[:, 0])
    noise = torch.randn(1200, generator=g, dtype=torch.float64)
    wave_nan = wave.clone()
    wave_nan[::3] = math.nan
    labels = torch.stack([wave, noise, wave_nan], 1)
    r = latent_probe_cv(z, labels, groups, ["wave", "noise", "wave_nan"], folds=5, seed=0, mlp=True)
    assert r["r2"]["wave"] < 0.02 and r["mlp_r2"]["wave"] > 0.9
    assert r["mlp_r2"]["noise"] < 0.05 and len(r["mlp_fold_r2"]["noise"]) == 5
    assert r["mlp_r2"]["wave_nan"] > 0.85 and all(f > 0.7 for f in r["mlp_fold_r2"]["wave_nan"])
    assert "mlp_r2" not in latent_probe_cv(z, labels, groups, ["wave", "noise", "wave_nan"])
    flight = torch.eye(30, dtype=torch.float64)[groups] + 0.01 * torch.randn(1200, 30, generator=g, dtype=torch.float64)
    const = torch.randn(30, generator=g, dtype=torch.float64)[groups]
    leak = latent_probe_cv(flight, const[:, None], groups, ["const"], folds=5, seed=0, mlp=True)
    assert leak["mlp_r2"]["const"] < 0.2


def test_event_weight_weighs_the_event_pixels_of_the_loss():
    vae = EventVAE(EventVAEConfig(sensor_size=(4, 4), widths=(8, 8, 8), event_weight=5.0))
    target = torch.zeros(1, 1, 4, 4)
    target[0, 0, 0, 0] = 1.0
    recon = torch.full((1, 1, 4, 4), 0.5)
    # huber (beta 1) = x^2 / 2 per pixel: event pixel 0.125 weight 5, 15 others 0.125 weight 1
    loss = vae.loss(recon, target, torch.zeros(1, 8), torch.zeros(1, 8), 0.0)["recon"]
    assert float(loss) == pytest.approx(0.125)
    recon[0, 0, 0, 0] = 1.0  # the event pixel right: only the others' error, 15 * 0.125 / (5 + 15)
    loss = vae.loss(recon, target, torch.zeros(1, 8), torch.zeros(1, 8), 0.0)["recon"]
    assert float(loss) == pytest.approx(15 * 0.125 / 20)
    with pytest.raises(ValueError, match="event_weight"):
        EventVAEConfig(event_weight=0.0)
    with pytest.raises(ValueError, match="target_blur_px"):
        EventVAEConfig(target_blur_px=-1.0)
    with pytest.raises(ValueError, match="target_mode"):
        EventVAEConfig(target_mode="count")


def test_a_blurred_target_is_learnt_with_the_event_pixels_weighted():
    sigma = 1.0
    vae = EventVAE(EventVAEConfig(sensor_size=(5, 5), widths=(8, 8, 8), event_weight=5.0, target_blur_px=sigma))
    events_image = torch.zeros(1, 1, 5, 5)
    events_image[0, 0, 2, 2] = 1.0
    # the target by hand: exp(-d^2 / 2) over the 7x7 truncated kernel, normalised, zero outside the 5x5 image
    w = {(dy, dx): math.exp(-(dy * dy + dx * dx) / 2) for dy in range(-3, 4) for dx in range(-3, 4)}
    target = torch.zeros(1, 1, 5, 5)
    for y in range(5):
        for x in range(5):
            target[0, 0, y, x] = w[(y - 2, x - 2)] / sum(w.values())
    torch.testing.assert_close(vae.target(events_image), target)
    recon = torch.zeros(1, 1, 5, 5)
    # huber = x^2 / 2 per pixel (errors < 1); the one event pixel weighs 5, the 24 others 1 (nonzero targets too)
    per_pixel = target.pow(2) / 2
    want = (per_pixel.sum() + 4 * per_pixel[0, 0, 2, 2]) / (24 + 5)
    loss = vae.loss(recon, events_image, torch.zeros(1, 8), torch.zeros(1, 8), 0.0)["recon"]
    assert float(loss) == pytest.approx(float(want))
    # the metrics score the reconstruction against the blurred target, and place it on the event pixels
    m = reconstruction_metrics(target.expand(2, 1, 5, 5), target.expand(2, 1, 5, 5),
                               hit=(events_image != 0).expand(2, 1, 5, 5))
    assert m["event_pixel_fraction"] == pytest.approx(1 / 25) and m["auroc"] == 1.0
    with pytest.raises(ValueError, match="hit"):
        reconstruction_metrics(target, target, hit=torch.ones(1, 1, 4, 4, dtype=torch.bool))


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    path = tmp_path_factory.mktemp("heldout") / "d"
    collect_events(path, 160, courses=("poles", "cones"), camera_size=16, seed=3, lane="heldout", labels=True,
                   randomize_layout=True, chunk_steps=50, progress=False)
    return EventDataset(path)


def test_a_labelled_collection_records_what_the_env_knew(heldout):
    ds = heldout
    labels = ds.tensordict()[1]["labels"]
    assert ds.label_names == list(LABEL_NAMES) and labels.shape == (160, 3)
    assert course_of_steps(ds) == ["poles"] * 80 + ["cones"] * 80
    lateral, distance, bearing = labels.unbind(1)
    assert bool((lateral.abs() <= 1.0).all())  # lane offset in half-widths: the walls end an episode
    seen = ~torch.isnan(distance)
    assert bool(seen.any()) and torch.equal(seen, ~torch.isnan(bearing))
    assert bool((distance[seen] > 0).all() and (distance[seen] <= 60.0).all())
    assert bool((bearing[seen].abs() <= math.pi / 4 + 1e-6).all())


def test_evaluate_evae_reports_every_course_and_the_random_control(heldout):
    torch.manual_seed(0)
    cfg = EventVAEConfig(sensor_size=(16, 16), widths=(8, 16, 32))
    result = evaluate_evae(EventVAE(cfg), heldout, EventVAE(cfg), seed=0, mlp=False)
    assert set(result["reconstruction"]) == {"all", "poles", "cones"}
    assert result["reconstruction"]["poles"]["windows"] == 80
    assert all(0.0 <= m["rank_k_ratio"] <= 1.0 for m in result["reconstruction"].values())
    assert all(m["previous_window_ratio"] > 0.0 for m in result["reconstruction"].values())
    assert set(result["probe"]) == {"evae", "random_evae", "event_image_8x8"}
    assert set(result["probe"]["evae"]["linear"]) == set(LABEL_NAMES)
    cv = result["probe_cv"]
    assert set(cv) == {"evae", "random_evae", "event_image_8x8"} and set(cv["evae"]["r2"]) == set(LABEL_NAMES)
    n_episodes = int(torch.unique(heldout.tensordict()[1]["episode"]).numel())
    assert cv["evae"]["folds"] == min(5, n_episodes) == len(cv["evae"]["fold_r2"]["lateral"])
    assert "mlp_r2" not in cv["evae"]  # mlp=False: neither probe fits an MLP
    gain = result["probe_cv_paired"]["random_evae"]["linear"]["lateral"]
    want = [a - b for a, b in zip(cv["evae"]["fold_r2"]["lateral"], cv["random_evae"]["fold_r2"]["lateral"])]
    assert gain == want and set(result["probe_cv_paired"]) == {"random_evae", "event_image_8x8"}
    assert "mlp" not in result["probe_cv_paired"]["random_evae"]
    assert "recon_ratio_unblurred" not in result["reconstruction"]["all"]
    blurred = evaluate_evae(EventVAE(dataclasses.replace(cfg, target_blur_px=1.5)), heldout, seed=0, mlp=False)
    m = blurred["reconstruction"]["all"]
    assert m["recon_ratio_unblurred"] > 0 and m["recon_ratio"] != m["recon_ratio_unblurred"]
    # the event pixels are the event image's, not the blurred target's (nonzero around every event)
    assert m["event_pixel_fraction"] == result["reconstruction"]["all"]["event_pixel_fraction"]
    unlabelled = EventDataset.create(heldout.path.parent / "plain", sensor_size=(16, 16))
    with pytest.raises(ValueError, match="no labels"):
        evaluate_evae(EventVAE(cfg), unlabelled)


def run_recipe(name: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    root = pathlib.Path(__file__).resolve().parents[1]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HYDRA_FULL_ERROR": "0"}
    proc = subprocess.run([sys.executable, str(root / "recipes" / f"{name}.py"), *args], capture_output=True,
                          text=True, timeout=600, env=env, cwd=root)
    assert not check or proc.returncode == 0, f"{name}.py {args}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def test_evaluate_evae_recipe_writes_its_report_and_refuses_data_of_another_rate(heldout, tmp_path):
    torch.manual_seed(0)
    ckpt = tmp_path / "evae.pt"
    EventVAE(EventVAEConfig(sensor_size=(16, 16), widths=(8, 16, 32),
                            extra={"threshold": 0.2, "control_hz": 200.0})).save(ckpt)
    out = tmp_path / "quality"
    proc = run_recipe("evaluate_evae", f"checkpoint={ckpt}", f"data={heldout.path}", f"out={out}", "threads=1",
                      "mlp_probe=false", "progress=false")
    report = json.loads((out / "evae_quality.json").read_text())
    assert set(report["reconstruction"]) == {"all", "poles", "cones"} and "best rank-8 linear code" in proc.stdout
    assert (out / "reconstructions_cones.png").stat().st_size > 5000
    # the windows of a 45 Hz policy are not in a 200 Hz collection: refused, naming both rates
    proc = run_recipe("evaluate_evae", f"checkpoint={ckpt}", f"data={heldout.path}", f"out={out}", "threads=1",
                      "control_hz=45", check=False)
    assert proc.returncode != 0 and "collected with control_hz=200.0, but 45.0 was asked for" in proc.stderr
