"""The recipes' typed Hydra configs: presets, type and range errors that name the key, resume resolution."""
from __future__ import annotations

import pathlib

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ValidationError

from evrl.envs import ENV_ID
from evrl.rl import as_dict, from_dict, resolve_ppo_config
from evrl.rl.config import EVAEConfig, PPOBRPConfig, config_hash, register_configs, to_config
from evrl.rl.ppo import CHECKPOINT_FORMAT

CONFIG = pathlib.Path(__file__).resolve().parents[1] / "recipes" / "config" / "ppo_brp"
register_configs()


def composed(*overrides: str):
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_defaults_and_the_quick_and_paper_presets():
    cfg = to_config(composed())
    assert (cfg.ppo.lr, cfg.ppo.total_frames, cfg.env.num_envs, cfg.representation.name) == (3e-4, 500_000, 8, "full")
    # the pretraining follows the env's camera and the run's seed unless told otherwise
    cfg = to_config(composed("env.threshold=0.3", "seed=4", "representation=xy"))
    assert (cfg.evae.threshold, cfg.evae.seed, cfg.evae.use_polarity, cfg.evae.window) == (0.3, 4, False, "step")
    quick = to_config(composed("preset=quick"))
    assert (quick.out, quick.ppo.total_frames, quick.evae.steps, quick.eval.final_eval_episodes) == \
        ("outputs/ppo_brp_quick", 20480, 300, 16)
    paper = to_config(composed("preset=paper"))
    assert (paper.ppo.lr, paper.ppo.lr_schedule, paper.ppo.minibatch_size, paper.ppo.epochs) == (1e-4, "constant", 32, 8)
    assert paper.ppo.target_kl is None and paper.ppo.entropy_coeff == 0 and paper.ppo.reward_scale == 1.0
    assert paper.ppo.critic_loss == "l2" and paper.representation.lateral_obs is False
    assert paper.representation.obs_norm_steps == 0 and paper.env.num_envs == 1 and paper.env.train_lane == 2
    assert paper.eval.select == "validation" and paper.evae.window == "count" and paper.evae.steps == 20000


@pytest.mark.parametrize("arg, key", [("ppo.total_frames=abc", "ppo.total_frames"), ("ppo.lr=fast", "ppo.lr"),
                                      ("env.randomize_layout=maybe", "randomize_layout"),
                                      ("seed=1.5", "seed"), ("ppo.lr_schedule=cosine", "lr_schedule"),
                                      ("eval.select=best", "select"), ("lr=fast", "lr")])
def test_wrong_types_and_unknown_keys_fail_at_composition(arg, key):
    with pytest.raises((ConfigCompositionException, ValidationError), match=key):
        to_config(composed(arg))


@pytest.mark.parametrize("arg, match", [("ppo.reward_scale=0", "ppo.reward_scale"), ("ppo.target_kl=0", "target_kl"),
                                        ("eval.eval_episodes=501", "eval.eval_episodes"),
                                        ("env.dead_pixels=1.5", "env.dead_pixels"),
                                        ("representation.name=dvs_cnn", "representation.name"),
                                        ("threads=two", "threads must be 'auto' or a positive integer"),
                                        ("threads=0", "threads"),
                                        ("evae.mixed_hz=[45]", r"evae.mixed_hz must be two positive control rates"),
                                        ("eval.fresh_test_episodes=-1", "eval.fresh_test_episodes must be >= 0"),
                                        ("seed=20", r"validation episodes \(reset seeds 20000-20007\) would be the "
                                                    r"fresh-layout test's")])
def test_ranges_are_checked_before_any_work(arg, match):
    with pytest.raises(ValueError, match=match):
        to_config(composed(arg))


def _fake_checkpoint(path, **changes):
    cfg = to_config(composed(*[f"{k}={v}" for k, v in changes.items()]))
    torch.save({"kind": "ppo", "format": CHECKPOINT_FORMAT, "env_id": ENV_ID, "config": as_dict(cfg)}, path)
    return cfg


def test_resume_takes_the_checkpoints_config_and_the_command_lines_keys(tmp_path):
    _fake_checkpoint(tmp_path / "last.pt", seed=3, out=str(tmp_path / "run"), **{"ppo.lr": 1e-4})
    args = [f"resume={tmp_path / 'last.pt'}", "ppo.lr=2e-4"]
    cfg, ckpt = resolve_ppo_config(composed(*args), args)
    assert (cfg.seed, cfg.out, cfg.ppo.lr, cfg.resume) == (3, str(tmp_path / "run"), 2e-4, str(tmp_path / "last.pt"))
    assert ckpt["kind"] == "ppo"
    with pytest.raises(ValueError, match="representation"):  # a group sets many keys: not on a resume
        resolve_ppo_config(composed(*args, "representation=xy"), [*args, "representation=xy"])
    with pytest.raises(ValueError, match="resume"):
        resolve_ppo_config(composed("resume=no/such/last.pt"), ["resume=no/such/last.pt"])


def test_a_saved_config_without_a_newer_key_is_refused_naming_it():
    saved = as_dict(PPOBRPConfig())
    del saved["ppo"]["entropy_schedule"]  # what a checkpoint written before the key existed holds
    with pytest.raises(ValueError, match=r"ppo\.entropy_schedule"):
        from_dict(PPOBRPConfig, saved)
    assert from_dict(PPOBRPConfig, saved, {"ppo.entropy_schedule": "constant"}).ppo.entropy_schedule == "constant"


def test_config_hash_names_the_config():
    a, b = to_config(composed()), to_config(composed("env.threshold=0.3"))
    assert config_hash(a.evae) == config_hash(to_config(composed()).evae) != config_hash(b.evae)
    assert len(config_hash(a.evae)) == 12
    # a key added later leaves the hash of a config at its earlier behaviour alone: the cache keeps its name
    assert config_hash(EVAEConfig()) == "4d614043279f"  # EVAEConfig()'s hash before target_blur_px existed
    assert config_hash(EVAEConfig(target_blur_px=1.5)) != config_hash(EVAEConfig())
    assert config_hash(EVAEConfig(collect_fresh_layouts=True)) != config_hash(EVAEConfig())
    notime = EVAEConfig(use_time=False)
    assert config_hash(EVAEConfig(use_time=False, pool="max_sum")) != config_hash(notime)
    with pytest.raises(ValueError, match="evae.pool must be max or max_sum, got 'sum'"):
        EVAEConfig(pool="sum")
    with pytest.raises(ValueError, match="evae.pool=max_sum needs evae.use_time=false"):
        EVAEConfig(pool="max_sum")


def test_resume_refuses_an_evae_checkpoint(tmp_path):
    from evrl.modules import EventVAE

    EventVAE(sensor_size=(16, 16), widths=(8, 16, 32)).save(tmp_path / "evae.pt")
    args = [f"resume={tmp_path / 'evae.pt'}"]
    with pytest.raises(ValueError, match="is an 'evae' checkpoint; expected a 'ppo' checkpoint"):
        resolve_ppo_config(composed(*args), args)


def test_keys_newer_than_a_checkpoint_take_the_value_it_was_trained_with():
    """evae.use_time / context_norm / recon_loss came after the first checkpoints; every run before had the time
    code, the context norm and the automatic loss, so a saved config without them is read with exactly those."""
    from evrl.rl.config import PPOBRPConfig, as_dict, from_dict

    old = as_dict(PPOBRPConfig())
    for key in ("use_time", "context_norm", "recon_loss"):
        del old["evae"][key]
    cfg = from_dict(PPOBRPConfig, old)
    assert (cfg.evae.use_time, cfg.evae.context_norm, cfg.evae.recon_loss) == (True, True, None)
    assert from_dict(PPOBRPConfig, old, {"evae.use_time": False}).evae.use_time is False
    del old["ppo"]["lr"]  # a key without a known earlier value is still refused
    with pytest.raises(ValueError, match="ppo.lr"):
        from_dict(PPOBRPConfig, old)
