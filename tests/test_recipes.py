"""Integration: the recipes run end to end through the real components (tiny sizes), checkpoint and resume."""
from __future__ import annotations

import json
import math
import pathlib

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from evrl.config import load_recipe
from evrl.modules import EventVAE

RECIPES = pathlib.Path(__file__).resolve().parents[1] / "recipes"


def _load(name):
    return load_recipe(name, RECIPES)


TINY_EVAE = ["collect_steps=300", "steps=30", "batch_size=4", "events_per_window=200", "widths=(16, 32, 64)",
             "log_every=10", "checkpoint_every=15", "kl_warmup_steps=5", "kl_anneal_steps=5", "progress=False",
             "wandb_mode=offline", "courses=('poles',)"]


@pytest.fixture(scope="module")
def evae_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("evae")
    result = _load("train_evae").main(TINY_EVAE + [f"out={out}"])
    return out, result


@pytest.mark.slow
def test_train_evae_logs_checkpoints_and_plots(evae_run):
    out, result = evae_run
    assert all(math.isfinite(v) for v in result["history"]["recon"])
    for name in ("reconstructions.png", "latent_traces.png", "sparsity_invariance.png", "training_curves.png"):
        assert (out / name).stat().st_size > 5000, name
    assert (out / "csv" / "train_evae" / "scalars" / "recon.csv").exists()
    assert any((out / "wandb").glob("offline-run-*"))  # real wandb, offline
    vae = EventVAE.load(out / "checkpoints" / "last.pt")
    assert vae.config.widths == (16, 32, 64)


@pytest.mark.slow
def test_train_evae_resume_continues_the_run(evae_run, tmp_path):
    out, _ = evae_run
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["step"] == 30
    result = _load("train_evae").main(TINY_EVAE + [f"out={out}", "steps=40",
                                                   f"resume={out / 'checkpoints' / 'last.pt'}", "wandb_mode=disabled"])
    assert result["history"]["step"] == [40]
    assert torch.load(out / "checkpoints" / "last.pt", weights_only=False)["step"] == 40


def _csv(path) -> list[tuple[int, float]]:
    """A TorchRL CSVLogger scalar file as (step, value) rows."""
    rows = [line.split(",") for line in path.read_text().split()]
    return [(int(step), float(value)) for step, value in rows]


@pytest.mark.slow
def test_ppo_brp_quick_iterations(evae_run, tmp_path):
    evae_out, _ = evae_run
    ppo = _load("ppo_brp")
    args = ["preset=quick", f"evae={evae_out / 'checkpoints' / 'last.pt'}", f"out={tmp_path / 'ppo'}",
            "total_frames=256", "frames_per_batch=128", "minibatch_size=64", "epochs=2", "eval_every=2",
            "eval_episodes=1", "final_eval_episodes=3", "num_envs=2", "obs_norm_steps=64", "progress=False",
            "wandb_mode=offline", "randomize_layout=True"]
    result = ppo.main(args)
    assert math.isfinite(result["last_loss"]) and result["frames"] == 256
    assert 0.0 <= result["final"]["success_rate"] <= 1.0 and result["final"]["mean_distance"] > 0
    assert result["history"]["eval_frames"] == [0, 256]  # the untrained baseline, then the evaluation
    ckpt = torch.load(result["last_checkpoint"], weights_only=False)
    assert ckpt["frames"] == 256 and ckpt["config"]["total_frames"] == 256
    # the delivered policy is the best validation's (ties: the later one), saved when it was evaluated
    history, best = result["history"], ckpt["best"]
    i = max(range(2), key=lambda k: (history["success"][k], history["distance"][k], k))
    assert best == {"frames": history["eval_frames"][i], "success": history["success"][i],
                    "distance": history["distance"][i]}
    assert result["checkpoint"].name == "best.pt" and torch.load(result["checkpoint"], weights_only=False)["frames"] \
        == best["frames"]
    # validation flew the held-out lane on fresh layouts from seeds seed * 1000 + k: evaluate_brp.py, given the same,
    # gets the same numbers from best.pt
    val = _load("evaluate_brp").main([f"checkpoint={result['checkpoint']}", "episodes=1", "num_envs=2", "seed=0",
                                      "layouts=fresh", f"out={tmp_path / 'val'}", "threads=1"])
    assert (val["success_rate"], val["mean_distance"]) == pytest.approx((best["success"], best["distance"]), rel=1e-6)
    if best["frames"] != 256:  # the last policy's test is reported beside the selected one's
        last = _load("evaluate_brp").main([f"checkpoint={result['last_checkpoint']}", "episodes=3", "num_envs=2",
                                           "seed=500", f"out={tmp_path / 'last'}", "threads=1"])
        assert last["success_rate"] == result["last"]["success_rate"]
    else:
        assert result["last"] == result["final"]
    loc, scale = ckpt["obs_norm"]  # the observation normalisation travels with the checkpoint
    assert loc.shape == scale.shape == (25,) and bool((scale > 0).all())  # 3 x 8 latents + the lateral offset
    # evaluate_brp.py rebuilds the policy from the checkpoint alone: the same episodes give the same result
    ev = _load("evaluate_brp").main([f"checkpoint={result['checkpoint']}", "episodes=3", "num_envs=2", "seed=500",
                                     f"out={tmp_path / 'eval'}", "threads=1"])  # the final evaluation's seed
    assert ev["success_rate"] == result["final"]["success_rate"]
    assert ev["mean_distance"] == pytest.approx(result["final"]["mean_distance"], rel=1e-6)
    assert (tmp_path / "eval" / "eval_heldout_best.json").is_file()  # named after the checkpoint
    fresh = _load("evaluate_brp").main([f"checkpoint={result['checkpoint']}", "episodes=2", "num_envs=2", "seed=500",
                                        "layouts=fresh", f"out={tmp_path / 'ppo'}", "threads=1"])
    assert fresh["layouts"] == "fresh" and (tmp_path / "ppo" / "eval_heldout_fresh_best.json").is_file()
    # actions drawn from the policy (as in training) come from torch's RNG seeded with the episodes' seed
    sampled = [_load("evaluate_brp").main([f"checkpoint={result['checkpoint']}", "episodes=2", "num_envs=2",
                                           "seed=500", "policy=sampled", f"out={tmp_path / 'eval'}", "threads=1"])
               for _ in range(2)]
    assert sampled[0]["policy"] == "sampled" and (tmp_path / "eval" / "eval_heldout_best_sampled.json").is_file()
    assert sampled[0]["mean_distance"] == sampled[1]["mean_distance"]
    scalars = tmp_path / "ppo" / "csv" / "ppo_brp" / "scalars"
    assert _csv(scalars / "epochs_run.csv") == [(128, 2.0), (256, 2.0)]  # KL stayed under 1.5 x target_kl=0.01
    # resume= alone continues the run as it started (its out, its rollout size); arguments override key by key
    cfg = ppo.resolve_config([f"resume={result['last_checkpoint']}", "total_frames=384"])
    assert cfg["out"] == str(tmp_path / "ppo") and cfg["frames_per_batch"] == 128 and cfg["num_envs"] == 2
    assert cfg["total_frames"] == 384 and cfg["entropy_schedule"] == "linear"
    # the checkpoint loads into a fresh loss module and resumes; a target_kl no update can keep (its first minibatch
    # meets the collecting policy, KL 0; the second, one gradient step later, stops the rollout) runs 1 of 2 steps
    resumed = ppo.main(args + ["total_frames=384", f"resume={result['last_checkpoint']}", "wandb_mode=disabled",
                               "target_kl=1e-12"])
    assert resumed["frames"] == 384 and resumed["history"]["eval_frames"] == [0, 256, 384]
    assert _csv(scalars / "epochs_run.csv")[-1] == (384, 0.5)
    # the entropy bonus anneals linearly to 0 with the lr, from the frames before each rollout: 0 and 128 of 256,
    # then 256 of the resumed run's 384
    coeffs = _csv(scalars / "entropy_coeff.csv")
    assert [f for f, _ in coeffs] == [128, 256, 384]
    assert [c for _, c in coeffs] == pytest.approx([0.01, 0.005, 0.01 / 3])
    assert [lr for _, lr in _csv(scalars / "lr.csv")] == pytest.approx([3e-4, 1.5e-4, 1e-4])  # the lr alike
    assert all(0 < h <= math.log(3) + 1e-6 for _, h in _csv(scalars / "entropy.csv"))  # 3 headings: at most ln 3
    # the k3 estimator is never negative; a NaN (a broken log-prob) fails here too
    assert all(math.isfinite(kl) and kl >= 0 for _, kl in _csv(scalars / "approx_kl.csv"))
    assert (tmp_path / "ppo" / "learning_curve.png").stat().st_size > 5000
    # summary.json: the finished run's numbers, as the run returned them
    summary = json.loads((tmp_path / "ppo" / "summary.json").read_text())
    assert summary["frames"] == 384 and summary["frames_this_run"] == 128 and summary["runs"] == 2
    # the wall time counts both runs: the first run's, stored in its checkpoint, plus this one's
    assert summary["wall_s"] == pytest.approx(ckpt["wall_s"] + summary["wall_s_this_run"])
    assert ckpt["runs"] == 1 and 0 < ckpt["wall_s"] < result["wall_s"]  # saved before the final evaluation
    assert summary["final_success_rate"] == resumed["final"]["success_rate"]
    assert summary["untrained"]["mean_distance"] == resumed["history"]["distance"][0]
    # compare_runs.py tabulates and plots runs from their directories alone
    cmp = _load("compare_runs").main([f"runs={[str(tmp_path / 'ppo')]}", f"out={tmp_path / 'cmp' / 'seeds.png'}",
                                      "labels=['quick']"])
    row = cmp["table"].splitlines()[2].split(" | ")
    assert row[:4] == ["| quick", "384", f"{summary['final_success_rate']:.2f}", f"{summary['final_mean_distance']:.1f}"]
    assert row[5] == f"{summary['wall_s'] / 60:.0f}"  # both runs' minutes
    assert row[7] == f"{fresh['success_rate']:.2f}"  # the held-out lane with fresh layouts (evaluate_brp.py)
    assert (tmp_path / "cmp" / "seeds.png").stat().st_size > 5000 and (tmp_path / "cmp" / "seeds.md").is_file()


@pytest.mark.slow
def test_train_evae_step_windows_are_one_control_period(evae_run):
    """``window=step`` trains on the windows EventEncoder sees in control: one period of 1 / control_hz."""
    from evrl import events as ev
    from evrl.data import EventDataset

    out, _ = evae_run
    train_evae = _load("train_evae")
    cfg = train_evae.parse_config(train_evae.DEFAULTS, TINY_EVAE + ["window=step", "control_hz=200.0"])
    batch = train_evae.make_sampler(cfg, EventDataset(out / "data"), 16, "time_weighted", seed=0).sample()
    window = batch["event_window"]
    span = window[:, 1] - window[:, 0]
    assert bool((span <= 1 / 200 + 1e-9).all()) and bool((span > 1 / 200 - 1e-9).float().mean() > 0.5)
    values, offsets = ev.to_csr(batch["events"])
    seg = ev.segment_ids(offsets)
    t = values[:, ev.T].double()
    assert bool((t >= window[seg, 0] - 1e-6).all() and (t <= window[seg, 1] + 1e-6).all())
    with pytest.raises(ValueError, match="window"):
        train_evae.make_sampler({**cfg, "window": "seconds"}, EventDataset(out / "data"), 4, "time_weighted", 0)


@pytest.mark.slow
def test_ppo_brp_env_observes_latents_and_lateral_and_scales_the_reward(evae_run):
    evae_out, _ = evae_run
    ppo = _load("ppo_brp")
    cfg = ppo.parse_config(ppo.DEFAULTS, ["reward_scale=0.01"])
    env = ppo.make_env(cfg, evae_out / "checkpoints" / "last.pt", "train", seed=0, num_envs=1)
    check_env_specs(env)
    td = env.reset()
    # the observation: the three latest latents (24 values), then the lateral offset
    g = env.base_env.gym_env
    lateral = (g._pos[1] - g.layout.lane_y[g._lane_idx]) / (g.course_spec.lane_width / 2)
    assert td["observation"].shape == (25,) and float(td["observation"][-1]) == pytest.approx(lateral, abs=1e-6)
    td["action"] = torch.tensor(0)  # straight ahead: 20 m/s / 200 Hz = 0.1 m of progress, reward 0.1
    nxt = env.step(td)["next"]
    assert float(nxt["reward"]) == pytest.approx(0.1 * 0.01)
    assert float(nxt["episode_reward"]) == pytest.approx(0.1)  # the logged return is in metres
    env.close()


@pytest.mark.parametrize("arg, match", [("lr_schedule=cosine", "lr_schedule"), ("reward_scale=0", "reward_scale"),
                                        ("select=best", "select"), ("target_kl=0", "target_kl"),
                                        ("eval_episodes=501", "eval_episodes"),
                                        ("entropy_schedule=cosine", "entropy_schedule"),
                                        ("resume=no/such/last.pt", "resume")])
def test_ppo_brp_rejects_bad_arguments(arg, match):
    with pytest.raises(ValueError, match=match):
        _load("ppo_brp").main([arg, "wandb_mode=disabled"])


def test_ppo_brp_resume_takes_the_checkpoints_config(tmp_path):
    ppo = _load("ppo_brp")
    # a checkpoint from before entropy_schedule existed was trained with a fixed bonus: resuming it keeps that
    saved = {k: v for k, v in ppo.DEFAULTS.items() if k != "entropy_schedule"}
    torch.save({"config": {**saved, "seed": 3, "out": str(tmp_path / "run"), "lr": 1e-4}}, tmp_path / "last.pt")
    cfg = ppo.resolve_config([f"resume={tmp_path / 'last.pt'}", "lr=2e-4"])
    assert (cfg["seed"], cfg["out"], cfg["lr"]) == (3, str(tmp_path / "run"), 2e-4)
    assert cfg["entropy_schedule"] == "constant" and cfg["resume"] == str(tmp_path / "last.pt")
    assert ppo.resolve_config(["seed=5"])["entropy_schedule"] == "linear"  # a fresh run: today's defaults


@pytest.mark.parametrize("arg, match", [("lane=test", "lane"), ("episodes=0", "episodes"), ("layouts=random", "layouts"),
                                        ("policy=mode", "policy")])
def test_evaluate_brp_rejects_bad_arguments(tmp_path, arg, match):
    ckpt = tmp_path / "last.pt"
    ckpt.write_bytes(b"")  # exists: the argument checks come before the checkpoint is read
    with pytest.raises(ValueError, match=match):
        _load("evaluate_brp").main([f"checkpoint={ckpt}", arg])
    with pytest.raises(ValueError, match="checkpoint"):
        _load("evaluate_brp").main([f"checkpoint={tmp_path / 'missing.pt'}"])


def test_compare_runs_rejects_bad_arguments(tmp_path):
    cmp = _load("compare_runs")
    with pytest.raises(ValueError, match="runs"):
        cmp.main(["runs=[]"])
    with pytest.raises(FileNotFoundError, match="checkpoints/last.pt"):
        cmp.main([f"runs={[str(tmp_path)]}"])
    with pytest.raises(ValueError, match="smooth"):
        cmp.main([f"runs={[str(tmp_path)]}", "smooth=0"])
