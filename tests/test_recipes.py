"""Integration: the recipes run end to end as a user runs them (subprocesses, tiny sizes), checkpoint and resume."""
from __future__ import annotations

import json
import math
import os
import pathlib
import re
import subprocess
import sys
import time

import pytest
import torch

from evrl.modules import EventVAE
from evrl.rl import evaluate, load_policy

ROOT = pathlib.Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"

TINY_EVAE = ["evae.collect_steps=300", "evae.steps=30", "evae.batch_size=4", "evae.events_per_window=200",
             "evae.widths=[16,32,64]", "logger.log_every=10", "logger.checkpoint_every=15", "evae.kl_warmup_steps=5",
             "evae.kl_anneal_steps=5", "logger.progress=false", "logger.wandb_mode=offline", "evae.courses=[poles]"]


def run_recipe(name: str, *args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python recipes/{name}.py args...`` as a user types it; returns the finished process (output captured)."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HYDRA_FULL_ERROR": "0"}
    proc = subprocess.run([sys.executable, str(RECIPES / f"{name}.py"), *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)
    if check and proc.returncode != 0:
        raise AssertionError(f"{name}.py {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n"
                             f"{proc.stderr[-3000:]}")
    return proc


def _csv(path) -> list[tuple[int, float]]:
    """A TorchRL CSVLogger scalar file as (step, value) rows."""
    rows = [line.split(",") for line in path.read_text().split()]
    return [(int(step), float(value)) for step, value in rows]


@pytest.fixture(scope="module")
def evae_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("evae")
    run_recipe("train_evae", *TINY_EVAE, f"out={out}")
    return out


@pytest.mark.slow
def test_train_evae_logs_checkpoints_and_plots(evae_run):
    out = evae_run
    recon = _csv(out / "csv" / "train_evae" / "scalars" / "recon.csv")
    assert [s for s, _ in recon] == [10, 20, 30] and all(math.isfinite(v) for _, v in recon)
    for name in ("reconstructions.png", "latent_traces.png", "sparsity_invariance.png", "training_curves.png"):
        assert (out / name).stat().st_size > 5000, name
    assert any((out / "wandb").glob("offline-run-*"))  # real wandb, offline
    vae = EventVAE.load(out / "checkpoints" / "last.pt")
    assert vae.config.widths == (16, 32, 64) and vae.config.extra == {"threshold": 0.2, "control_hz": 200.0}


@pytest.mark.slow
def test_train_evae_resume_continues_the_run(evae_run, tmp_path):
    out = tmp_path / "evae"
    run_recipe("train_evae", *TINY_EVAE, f"out={out}", "evae.steps=15", f"evae.data={evae_run / 'data'}")
    last = out / "checkpoints" / "last.pt"
    assert torch.load(last, weights_only=False)["step"] == 15
    # resume= takes the saved eVAE config and run directory: only evae.steps (and the unsaved logger keys) may
    # change; a key repeated with its saved value is accepted, another value is refused naming both
    refused = run_recipe("train_evae", f"resume={last}", "evae.lr=0.5", "logger.wandb_mode=disabled", check=False)
    assert refused.returncode != 0 and "evae.lr=0.5 (the run's: 0.001)" in refused.stderr
    run_recipe("train_evae", f"resume={last}", "evae.steps=30", "evae.batch_size=4", "logger.log_every=10",
               "logger.checkpoint_every=15", "logger.progress=false", "logger.wandb_mode=disabled")
    resumed = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    unbroken = torch.load(evae_run / "checkpoints" / "last.pt", weights_only=False)
    assert resumed["step"] == 30
    # 15 + 15 steps give the unbroken 30-step run's weights exactly (same data, RNG states restored)
    assert all(torch.equal(resumed["state_dict"][k], unbroken["state_dict"][k]) for k in unbroken["state_dict"])
    # the curves run from the start (the stopped run's last step, 15, logged as well), with the unbroken run's values
    assert resumed["history"]["step"] == [10, 15, 20, 30] and unbroken["history"]["step"] == [10, 20, 30]
    assert [resumed["history"]["recon"][i] for i in (0, 2, 3)] == unbroken["history"]["recon"]


@pytest.mark.slow
def test_train_evae_refits_the_decoder_of_a_trained_evae_for_another_target(evae_run, tmp_path):
    init = evae_run / "checkpoints" / "last.pt"
    run_recipe("train_evae", *TINY_EVAE, f"out={tmp_path / 'refit'}", "evae.steps=10", f"evae.data={evae_run / 'data'}",
               f"evae.init={init}", "evae.train_encoder=false", "evae.target_blur_px=1", "logger.wandb_mode=disabled")
    start, refit = (torch.load(p, weights_only=False)["state_dict"]
                    for p in (init, tmp_path / "refit" / "checkpoints" / "last.pt"))
    encoder = [k for k in start if not k.startswith("decoder.")]
    assert all(torch.equal(start[k], refit[k]) for k in encoder)  # weights and batch-norm statistics
    assert not all(torch.equal(start[k], refit[k]) for k in start if k.startswith("decoder."))
    assert EventVAE.load(tmp_path / "refit" / "checkpoints" / "last.pt").config.target_blur_px == 1.0
    # an eVAE of another architecture is refused, naming the field
    proc = run_recipe("train_evae", *TINY_EVAE, f"out={tmp_path / 'other'}", f"evae.data={evae_run / 'data'}",
                      f"evae.init={init}", "evae.widths=[16,32,128]", check=False)
    assert proc.returncode != 0 and "evae.init=" in proc.stderr and "widths=(16, 32, 64)" in proc.stderr


# env.speed=80: a flight is a quarter of the steps at 20 m/s (the speed is no camera key: the 200 Hz eVAE still fits)
PPO_TINY = ["preset=quick", "ppo.total_frames=256", "ppo.frames_per_batch=128", "ppo.minibatch_size=64",
            "ppo.epochs=2", "eval.eval_every=2", "eval.eval_episodes=1", "eval.final_eval_episodes=3", "env.num_envs=2",
            "env.speed=80", "representation.obs_norm_steps=64", "logger.progress=false", "logger.wandb_mode=offline",
            "threads=1", "eval.fresh_test_episodes=2"]


@pytest.fixture(scope="module")
def ppo_run(evae_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo") / "run"
    evae = tmp_path_factory.mktemp("evae_copy") / "evae.pt"  # a copy the test deletes: checkpoints embed the eVAE
    evae.write_bytes((evae_run / "checkpoints" / "last.pt").read_bytes())
    proc = run_recipe("ppo_brp", *PPO_TINY, f"representation.evae={evae}", f"out={out}")
    return out, evae, proc


@pytest.mark.slow
def test_ppo_brp_quick_iterations(ppo_run, tmp_path):
    out, evae, proc = ppo_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 256 and summary["runs"] == 1 and summary["final_episodes"] == 3
    assert 0.0 <= summary["final_success_rate"] <= 1.0 and summary["final_mean_distance"] > 0
    low, high = summary["final_success_ci95"]
    assert 0.0 <= low <= summary["final_success_rate"] <= high <= 1.0
    assert "held-out success" in proc.stdout
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    history = ckpt["history"]
    assert ckpt["frames"] == 256 and ckpt["config"]["ppo"]["total_frames"] == 256
    assert history["eval_frames"] == [0, 256]  # the untrained baseline, then the validation
    assert ckpt["pending_validations"] == []  # the run waited for its validations (flown by a second process)
    # the delivered policy is the best validation's (ties: the later one), saved when it was evaluated
    i = max(range(2), key=lambda k: (history["success"][k], history["distance"][k], k))
    best = ckpt["best"]
    assert best == {"frames": history["eval_frames"][i], "success": history["success"][i],
                    "distance": history["distance"][i]}
    assert pathlib.Path(summary["checkpoint"]).name == "best.pt"
    assert torch.load(summary["checkpoint"], weights_only=False)["frames"] == best["frames"]
    loc, scale = ckpt["obs_norm"]  # the observation normalisation travels with the checkpoint
    assert loc.shape == scale.shape == (25,) and bool((scale > 0).all())  # 3 x 8 latents + the lateral offset
    scalars = out / "csv" / "ppo_brp" / "scalars"
    assert _csv(scalars / "epochs_run.csv") == [(128, 2.0), (256, 2.0)]  # KL stayed under 1.5 x target_kl=0.01
    assert [c for _, c in _csv(scalars / "entropy_coeff.csv")] == pytest.approx([0.01, 0.005])
    assert [lr for _, lr in _csv(scalars / "lr.csv")] == pytest.approx([3e-4, 1.5e-4])
    assert all(0 < h <= math.log(3) + 1e-6 for _, h in _csv(scalars / "entropy.csv"))  # 3 headings: at most ln 3
    assert all(math.isfinite(kl) and kl >= 0 for _, kl in _csv(scalars / "approx_kl.csv"))
    assert (out / "learning_curve.png").stat().st_size > 5000
    assert json.loads((out / "config.json").read_text())["ppo"]["frames_per_batch"] == 128

    # the checkpoint flies without the eVAE file it was trained with (the eVAE is embedded, with its hash)
    evae.unlink()
    actor, env, cfg = load_policy(summary["checkpoint"], "heldout", seed=10_000, num_envs=2,
                                  env_overrides={"heldout_layouts": "fresh"})
    assert ckpt["evae"]["source"] == str(evae) and len(ckpt["evae"]["sha256"]) == 64
    # validation flew the held-out lane on fresh layouts from seeds seed * 1000 + k: the same episodes, the same numbers
    val = evaluate(env, actor, 1, 0)
    env.close()
    assert (val["success_rate"], val["mean_distance"]) == pytest.approx((best["success"], best["distance"]), rel=1e-6)

    # an env the embedded eVAE was not trained for is refused, naming both values, unless allowed by name
    with pytest.raises(ValueError, match=r"env\.threshold=0\.3 differs from the threshold=0\.2"):
        load_policy(summary["checkpoint"], env_overrides={"threshold": 0.3})
    _, env, cfg = load_policy(summary["checkpoint"], num_envs=1, env_overrides={"threshold": 0.3},
                              allow_mismatch=("threshold",))
    assert cfg.env.threshold == 0.3 and env.transform[0].threshold_on == pytest.approx(0.3)
    env.close()

    # evaluate_brp.py rebuilds the policy from the checkpoint alone: the final test's seed gives its numbers
    run_recipe("evaluate_brp", f"checkpoint={summary['checkpoint']}", "episodes=3", "num_envs=2", "seed=500",
               f"out={tmp_path / 'eval'}", "threads=1")
    ev = json.loads((tmp_path / "eval" / "eval_heldout_best.json").read_text())  # named after the checkpoint
    assert ev["success_rate"] == summary["final_success_rate"] and ev["episodes"] == 3
    assert ev["mean_distance"] == pytest.approx(summary["final_mean_distance"], rel=1e-6)
    assert ev["success_ci95"] == pytest.approx(summary["final_success_ci95"])
    # the run's fresh-layout test is evaluate_brp.py layouts=fresh's, episode for episode, at the run's num_envs
    # (a batch seeds its courses along TorchRL's seed chain: another num_envs flies other episodes)
    fresh = json.loads((out / "eval_heldout_fresh_best.json").read_text())
    assert summary["fresh_episodes"] == fresh["episodes"] == 2
    assert summary["fresh_success_rate"] == fresh["success_rate"]
    assert 0.0 <= summary["fresh_near_wall_fraction"] <= 1.0
    run_recipe("evaluate_brp", f"checkpoint={summary['checkpoint']}", "layouts=fresh", "episodes=2", "num_envs=2",
               f"out={tmp_path / 'eval'}", "threads=1")
    again = json.loads((tmp_path / "eval" / "eval_heldout_fresh_best.json").read_text())
    assert (again["success_rate"], again["mean_distance"]) == pytest.approx((fresh["success_rate"],
                                                                              fresh["mean_distance"]), rel=1e-6)


@pytest.mark.slow
def test_ppo_brp_resume_continues_with_the_saved_config(ppo_run, tmp_path):
    out, _, _ = ppo_run
    first = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    # resume= continues the run as it started (its out, rollout size, envs); arguments override key by key; a
    # target_kl no update can keep (the first minibatch meets the collecting policy, KL 0; the second, one gradient
    # step later, stops the rollout) runs 1 of 2 steps per epoch (the KL is taken in float64: the collector's batch
    # and a minibatch round the policy's matmul differently, and float32 turned that into ~1e-9 of KL); threads is
    # overridden like any other key
    run_recipe("ppo_brp", f"resume={out / 'checkpoints' / 'last.pt'}", "ppo.total_frames=384", "ppo.target_kl=1e-12",
               "logger.wandb_mode=disabled", "threads=1")
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["frames"] == 384 and ckpt["history"]["eval_frames"] == [0, 256, 384]
    assert ckpt["config"]["env"]["num_envs"] == 2 and ckpt["config"]["ppo"]["frames_per_batch"] == 128
    assert ckpt["config"]["threads"] == "1"
    scalars = out / "csv" / "ppo_brp" / "scalars"
    assert _csv(scalars / "epochs_run.csv")[-1] == (384, 0.5)
    # the schedules continue from the frames before each rollout: 256 of the resumed run's 384
    assert _csv(scalars / "entropy_coeff.csv")[-1][1] == pytest.approx(0.01 / 3)
    assert _csv(scalars / "lr.csv")[-1][1] == pytest.approx(1e-4)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 384 and summary["frames_this_run"] == 128 and summary["runs"] == 2
    # the wall time counts both runs: the first run's, stored in its checkpoint, plus this one's
    assert summary["wall_s"] == pytest.approx(first["wall_s"] + summary["wall_s_this_run"])
    # compare_runs.py tabulates and plots runs from their directories alone
    proc = run_recipe("compare_runs", f"runs=[{out}]", f"out={tmp_path / 'cmp' / 'seeds.png'}", "labels=[quick]")
    row = next(line for line in proc.stdout.splitlines() if line.startswith("| quick")).split(" | ")
    low, high = summary["final_success_ci95"]
    assert row[:4] == ["| quick", "384", f"{summary['final_success_rate']:.2f} ({low:.2f}-{high:.2f})",
                       f"{summary['final_mean_distance']:.1f}"]
    assert row[5] == f"{summary['wall_s'] / 60:.0f}"  # both runs' minutes
    assert (tmp_path / "cmp" / "seeds.png").stat().st_size > 5000 and (tmp_path / "cmp" / "seeds.md").is_file()
    # compare_representations.py (Fig. 4a): the run under its representation, its page headed by the command
    proc = run_recipe("compare_representations", f"runs=[{out}]", f"out={tmp_path / 'cmp' / 'fig4a'}")
    row = next(line for line in proc.stdout.splitlines() if line.startswith("| full | ")).split(" | ")
    assert row[1:4] == [str(summary["seed"]), "384", f"{summary['final_success_rate']:.2f} ({low:.2f}-{high:.2f})"]
    page = (tmp_path / "cmp" / "fig4a.md").read_text()
    assert "![" in page and "recipes/compare_representations.py" in page and (tmp_path / "cmp" / "fig4a.png").is_file()
    # archive_runs.py keeps the run's record; the figure and table regenerate from it with the run directory gone
    run_recipe("archive_runs", f"runs=[{out}]", f"out={tmp_path / 'archive'}", "names=[full_s0]")
    record = json.loads((tmp_path / "archive" / "full_s0.run.json").read_text())
    assert record["history"] == ckpt["history"] and record["summary"] == summary and record["frames"] == 384
    moved = tmp_path / "gone"
    out.rename(moved)  # the run directory is no longer where it was
    try:
        again = run_recipe("compare_representations", f"runs=[{tmp_path / 'archive'}]",
                           f"out={tmp_path / 'cmp2' / 'fig4a'}")
    finally:
        moved.rename(out)
    table = [line for line in proc.stdout.splitlines() if line.startswith("|")]
    assert table and [line for line in again.stdout.splitlines() if line.startswith("|")] == table
    assert (tmp_path / "cmp2" / "fig4a.png").stat().st_size > 5000


@pytest.mark.parametrize("arg, key", [("ppo.total_frames=abc", "ppo.total_frames"), ("lr=fast", "lr")])
def test_ppo_brp_refuses_a_bad_key_at_once(tmp_path, arg, key):
    t0 = time.perf_counter()
    proc = run_recipe("ppo_brp", arg, f"out={tmp_path / 'run'}", f"evae_cache={tmp_path / 'cache'}", check=False,
                      timeout=120)
    assert proc.returncode != 0 and f"full_key: {key}" in proc.stderr + proc.stdout
    assert time.perf_counter() - t0 < 60 and not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_recipes_list_their_config_with_help():
    text = run_recipe("ppo_brp", "--help").stdout
    for line in ("preset: none, paper, quick", "representation: eip, eivae, full, full_notime, none, random_evae, rgb, xy, xy_notime", "total_frames: 500000", "lr_schedule:"):
        assert line in text, line


def test_no_recipe_imports_another():
    names = {p.stem for p in RECIPES.glob("*.py")}
    for path in RECIPES.glob("*.py"):
        text = path.read_text()
        imported = set(re.findall(r"^\s*(?:from|import)\s+([\w.]+)", text, flags=re.M))
        assert not imported & names, (path.name, imported & names)
        assert "load_recipe" not in text and "importlib" not in text, path.name
    assert len((RECIPES / "ppo_brp.py").read_text().splitlines()) <= 200


@pytest.mark.slow
def test_a_run_killed_after_a_checkpoint_and_resumed_equals_the_uninterrupted_run(evae_run, tmp_path):
    """kill -9 after the checkpoint of rollout 2, resume: the same weights, bit for bit, and the same test. The
    uninterrupted run validates in line at one thread, the killed one in a second process at two (one given to the
    worker while it flies), whose checkpoint may hold the validation of its step 256 still in flight: the resumed
    run flies it again."""
    import signal

    args = [*PPO_TINY, "ppo.total_frames=384", "eval.final_eval_episodes=2", "logger.checkpoint_every=2",
            "logger.wandb_mode=disabled", f"representation.evae={evae_run / 'checkpoints' / 'last.pt'}", "threads=1"]
    run_recipe("ppo_brp", *args, "eval.background=false", f"out={tmp_path / 'whole'}")
    killed = [a for a in args if a != "threads=1"] + ["threads=2"]  # two threads: one to give the worker
    child = subprocess.Popen([sys.executable, str(RECIPES / "ppo_brp.py"), *killed, f"out={tmp_path / 'killed'}"],
                             cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt, deadline = tmp_path / "killed" / "checkpoints" / "last.pt", time.time() + 300
    while time.time() < deadline:  # the checkpoint is replaced atomically: whenever it exists, it loads
        if ckpt.is_file() and torch.load(ckpt, weights_only=False)["frames"] == 256:
            break
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert torch.load(ckpt, weights_only=False)["frames"] == 256  # killed before the run's end
    run_recipe("ppo_brp", f"resume={ckpt}")
    whole = torch.load(tmp_path / "whole" / "checkpoints" / "last.pt", weights_only=False)
    resumed = torch.load(ckpt, weights_only=False)
    assert resumed["frames"] == 384 and resumed["runs"] == 2
    assert all(torch.equal(whole["loss_module"][k], resumed["loss_module"][k]) for k in whole["loss_module"])
    assert whole["history"] == resumed["history"]
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("whole", "killed"))
    # the tests: in line at one thread; at two, the selected policy's in a second worker beside the last's
    keys = ("final_mean_distance", "last_mean_distance", "fresh_mean_distance", "selected_frames")
    assert [a[k] for k in keys] == [b[k] for k in keys]


@pytest.mark.slow
def test_the_blind_control_trains_on_the_lateral_offset_alone(tmp_path):
    out = tmp_path / "blind"
    # at 50 Hz an episode is a quarter of the steps (the blind policy needs no camera rate)
    run_recipe("ppo_brp", *PPO_TINY, "representation=none", "ppo.total_frames=128", "eval.final_eval_episodes=2",
               "env.control_hz=50", "logger.wandb_mode=disabled", f"out={out}", f"evae_cache={tmp_path / 'cache'}",
               "threads=1")
    summary = json.loads((out / "summary.json").read_text())
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert summary["representation"] == "none" and ckpt["evae"] is None and summary["evae_sha256"] is None
    assert ckpt["obs_norm"][0].shape == (1,) and not (tmp_path / "cache").exists()  # no eVAE was pretrained
    actor, env, cfg = load_policy(out / "checkpoints" / "last.pt", num_envs=1)
    assert env.reset()["observation"].shape == (1,) and "EventSimulator" not in [type(t).__name__ for t in env.transform]
    assert "pixels" not in env.base_env.observation_spec.keys()  # its courses render nothing (camera=False)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name, channels, events", [("eip", 3, True)])
def test_image_baselines_train_a_cnn_end_to_end(tmp_path, name, channels, events):
    """EIP (event images): a NatureCNN trained by the same PPO loop; no eVAE, no ObservationNorm. (RGB shares all
    of it but the image source, which tests/test_rl.py rolls out with its networks: one recipe run is enough.)"""
    out = tmp_path / name
    run_recipe("ppo_brp", *PPO_TINY, f"representation={name}", "ppo.total_frames=128", "eval.final_eval_episodes=1",
               "logger.wandb_mode=disabled", f"out={out}", f"evae_cache={tmp_path / 'cache'}", "threads=1")
    summary = json.loads((out / "summary.json").read_text())
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert summary["representation"] == name and ckpt["evae"] is None and ckpt["obs_norm"] is None
    assert ckpt["config"]["representation"]["shared_cnn"] is True  # one CNN for the policy and the value
    assert not any(k.startswith("critic_network") and ".cnn." in k for k in ckpt["loss_module"])
    assert not (tmp_path / "cache").exists()
    actor, env, cfg = load_policy(out / "checkpoints" / "last.pt", num_envs=1)
    td = env.reset()
    assert td["observation"].shape == (channels, 64, 64) and ("EventSimulator" in [type(t).__name__ for t in
                                                                                  env.transform]) == events
    assert actor(td)["action"].shape == ()
    env.close()


@pytest.mark.slow
def test_a_policy_trains_at_45_hz_on_the_shipped_mixed_window_evae_named_on_the_command_line(tmp_path):
    from evrl.rl.shipped_evae import shipped_evae

    out = tmp_path / "mixed45"
    run_recipe("ppo_brp", *PPO_TINY, "representation=full_notime", "representation.evae=shipped:evae_full_notime_mixed",
               "env.control_hz=45", "ppo.total_frames=128", "eval.final_eval_episodes=1", "logger.wandb_mode=disabled",
               f"out={out}", f"evae_cache={tmp_path / 'cache'}")
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["evae"]["sha256"] == shipped_evae("evae_full_notime_mixed").sha256
    assert ckpt["config"]["env"]["control_hz"] == 45.0 and not (tmp_path / "cache").exists()  # nothing pretrained


@pytest.mark.slow
def test_faithful_brp_xy_pretrains_an_evae_without_time_code(tmp_path):
    out = tmp_path / "xy"
    run_recipe("ppo_brp", *PPO_TINY, *TINY_EVAE[:-2], "representation=xy_notime", "ppo.total_frames=128",
               "eval.final_eval_episodes=2", "logger.wandb_mode=disabled", f"out={out}",
               f"evae_cache={tmp_path / 'cache'}", "threads=1")
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["evae"]["config"]["use_time"] is False and ckpt["evae"]["config"]["use_polarity"] is False
    assert json.loads((out / "summary.json").read_text())["representation"] == "xy_notime"


@pytest.mark.slow
def test_eivae_pretrains_an_image_vae_and_trains_on_its_frozen_latents(evae_run, tmp_path):
    out, cache = tmp_path / "eivae", tmp_path / "cache"
    run_recipe("ppo_brp", *PPO_TINY, "representation=eivae", f"eivae.data={evae_run / 'data'}", "eivae.steps=20",
               "eivae.batch_size=4", "eivae.channels=[4,8,8,8]", "eivae.courses=[poles]", "eivae.kl_warmup_steps=5",
               "eivae.kl_anneal_steps=5", "ppo.total_frames=128", "eval.final_eval_episodes=1",
               "logger.wandb_mode=disabled", f"out={out}", f"evae_cache={cache}", "threads=1")
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["evae"]["kind"] == "eivae" and list(ckpt["evae"]["config"]["channels"]) == [4, 8, 8, 8]
    (run,) = cache.glob("eivae-*")
    assert (run / "eivae.pt").is_file() and (run / "reconstructions.png").stat().st_size > 5000
    assert torch.load(run / "eivae.pt", weights_only=False)["step"] == 20
    actor, env, cfg = load_policy(out / "checkpoints" / "last.pt", num_envs=1)
    td = env.reset()
    assert td["observation"].shape == (3 * 8 + 1,) and actor(td)["action"].shape == ()
    env.close()


@pytest.mark.slow
def test_robustness_overrides_reach_the_env(ppo_run):
    """Each override of a robustness condition changes the env the policy flies in, measured on the env."""
    from evrl.transforms import BackgroundActivity, EventSimulator, PixelDropout

    ckpt = ppo_run[0] / "checkpoints" / "last.pt"

    def env_of(allow=(), **overrides):
        return load_policy(ckpt, "heldout", seed=0, num_envs=1, env_overrides=overrides, allow_mismatch=allow)[1]

    # dead pixels: the pixels that fire over a flight never include the episode's dead ones (30% of 64 x 64)
    env = env_of(dead_pixels=0.3)
    drop = next(t for t in env.transform if isinstance(t, PixelDropout))
    fired = []
    call = drop._call
    drop._call = lambda td: fired.append(call(td)) or fired[-1]  # a spy on the real transform's output
    env.rollout(30, break_when_any_done=False)
    dead = drop.dead.reshape(-1)
    assert int(dead.sum()) == round(0.3 * 64 * 64)
    from evrl import events as ev

    tables = [ev.unpack_from(td, "events")[0] for td in fired]
    for v in tables:
        assert not bool(dead[(v[:, 1] * 64 + v[:, 0]).long()].any())
    assert sum(v.shape[0] for v in tables) > 0
    env.close()
    # control rate: the step length is speed / rate; threshold, course, variant, noise reach their parts
    env = env_of(("control_hz",), control_hz=400.0)
    from torchrl.envs.utils import step_mdp

    td, distance = env.reset(), []
    for _ in range(3):  # straight ahead
        td = env.step(td.set("action", torch.tensor(0)))
        distance.append(float(td["next", "distance"]))
        td = step_mdp(td)
    assert distance == pytest.approx([80.0 / 400.0 * k for k in (1, 2, 3)], abs=1e-6)  # PPO_TINY's env.speed=80
    env.close()
    env = env_of(("threshold",), threshold=0.35, course="cones", variant="texture_shape", background_rate_hz=5.0,
                 background_per_active=0.2)
    assert next(t for t in env.transform if isinstance(t, EventSimulator)).threshold_on == 0.35
    noises = [t for t in env.transform if isinstance(t, BackgroundActivity)]  # a sensor's, then the paper code's
    assert [type(t).__name__ for t in noises] == ["BackgroundActivity", "ActivityScaledNoise"]
    assert noises[0].rate_hz == 5.0 and noises[1].level == 0.2
    spec = env.base_env.gym_env.course_spec
    assert (spec.course, spec.variant) == ("cones", "texture_shape")
    env.close()
    env = env_of(variant="moving_texture")  # Fig. 4c's moving texture: the poles turn as the policy flies
    gym_env = env.base_env.gym_env
    env.rollout(5, break_when_any_done=False)
    angle = 2 * math.pi * gym_env.course_spec.spin_hz * gym_env._steps / gym_env.control_hz
    assert gym_env._steps > 0 and angle > 0
    assert gym_env.data.geom_xmat[gym_env._ob_ids[0]][:2].tolist() == pytest.approx([math.cos(angle),
                                                                                     -math.sin(angle)])
    env.close()
    with pytest.raises(ValueError, match="threshold"):  # not allowed: the eVAE was trained at 0.2
        env_of(threshold=0.35)


@pytest.mark.slow
def test_robustness_recipe_writes_the_figure_and_resumes_from_its_cache(ppo_run, tmp_path):
    from evrl.rl.robustness import FIGURES, run_sweep

    run = ppo_run[0]
    run_recipe("robustness", "figure=4c", f"runs=[{run}]", "checkpoint=last.pt", "episodes=1", "num_envs=1",
               "threads=1", f"cache={tmp_path / 'cache'}", f"out={tmp_path / 'docs'}", "progress=false")
    cached = sorted((tmp_path / "cache").rglob("*.json"))
    assert len(cached) == 5 and (tmp_path / "docs" / "fig4c.png").stat().st_size > 10_000
    text = (tmp_path / "docs" / "fig4c.md").read_text()
    assert "variant=texture_shape" in text and "| full |" in text
    stamps = [p.stat().st_mtime_ns for p in cached]
    t0 = time.perf_counter()  # everything cached: nothing is flown again, the same results come back
    rows = run_sweep(FIGURES["4c"], [run / "checkpoints" / "last.pt"], 1, 30_000, 1, tmp_path / "cache", False)
    assert [p.stat().st_mtime_ns for p in cached] == stamps and time.perf_counter() - t0 < 5
    assert sorted(r["key"] for r in rows) == sorted(c.key for c in FIGURES["4c"].conditions)
    # labels name the series (read from the cache: the label is not part of a result)
    run_recipe("robustness", "figure=4c", f"runs=[{run}]", "labels=[my eVAE]", "checkpoint=last.pt", "episodes=1",
               "num_envs=1", "threads=1", f"cache={tmp_path / 'cache'}", f"out={tmp_path / 'docs'}", "progress=false")
    assert "| my eVAE |" in (tmp_path / "docs" / "fig4c.md").read_text()
    # the page's command runs again as pasted: the label with a space keeps its quotes
    assert '"labels=[my eVAE]"' in (tmp_path / "docs" / "fig4c.md").read_text()
    assert [p.stat().st_mtime_ns for p in cached] == stamps
    # the run's record keeps its checkpoints' hashes: it redraws the figure from the cache, flying nothing
    run_recipe("archive_runs", f"runs=[{run}]", f"out={tmp_path / 'archive'}", "names=[quick]")
    run_recipe("robustness", "figure=4c", f"runs=[{tmp_path / 'archive' / 'quick.run.json'}]", "labels=[my eVAE]",
               "checkpoint=last.pt", "episodes=1", "num_envs=1", "threads=1", f"cache={tmp_path / 'cache'}",
               f"out={tmp_path / 'from_record'}", "progress=false")
    tables = [[line for line in (tmp_path / d / "fig4c.md").read_text().splitlines() if line.startswith("|")]
              for d in ("docs", "from_record")]
    assert tables[0] and tables[1] == tables[0] and [p.stat().st_mtime_ns for p in cached] == stamps
    bad = run_recipe("robustness", "figure=4c", f"runs=[{run}]", "labels=[a,b]", "checkpoint=last.pt",
                     f"cache={tmp_path / 'cache'}", f"out={tmp_path / 'docs'}", check=False)
    assert bad.returncode != 0 and "labels must give one label per run" in bad.stderr
