"""The library core the recipes share: evaluation intervals, the env factory's checks, the representation registry."""
from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from evrl.modules import EventVAE
from evrl.modules.cnn import NatureCNN
from evrl.rl import REPRESENTATIONS, EnvFactory, Representation, register, summarize, wilson_interval
from evrl.rl.config import EnvConfig, RepresentationConfig


def test_wilson_interval_matches_its_closed_form():
    # 0 of n: the upper end is z^2 / (n + z^2); n of n: the mirror image
    z2 = 1.959963984540054 ** 2
    assert wilson_interval(0, 40) == pytest.approx((0.0, z2 / (40 + z2)))
    assert wilson_interval(40, 40) == pytest.approx((40 / (40 + z2), 1.0))
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)  # the textbook 8/10 example
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)
    # the interval holds the rate itself, to the last bit, at 0 and n successes too (a plot's error bars are
    # p - low and high - p: rounding made them -1e-17 for 0 of 7 and 10 of 10)
    for n in range(1, 200):
        for k in (0, n // 3, n):
            low, high = wilson_interval(k, n)
            assert 0.0 <= low <= k / n <= high <= 1.0, (k, n)


def test_evaluation_says_where_the_policy_flew():
    """A straight flight keeps its start's offset: the mean |lateral| is the starts' mean; the near-wall share is
    the share of episodes that start in the wall band; a policy steering into a wall spends its last steps there."""
    from evrl.envs import make_drone_env
    from evrl.rl import evaluate
    from evrl.rl.evaluation import NEAR_WALL

    env = make_drone_env(course="empty", control_hz=50, camera_size=8, camera=False)
    straight = (lambda td: td.set("action", torch.zeros(td.batch_size, dtype=torch.long)))
    res = evaluate(env, straight, 4, seed=7)
    starts = []
    for r in range(4):  # the episodes evaluate flew: one round per episode, seeded seed + r
        env.set_seed(7 + r)
        starts.append(float(env.reset()["lateral"].abs()))
    assert res["success_rate"] == 1.0 and res["mean_abs_lateral"] == pytest.approx(sum(starts) / 4, rel=1e-6)
    assert res["near_wall_fraction"] == sum(s >= NEAR_WALL for s in starts) / 4
    left = evaluate(env, lambda td: td.set("action", torch.ones(td.batch_size, dtype=torch.long)), 1, seed=7)
    # 45 deg left at 0.4 m a step: the wall band (1.2 m wide less the drone's 0.2 m) is crossed in ~2-3 steps of
    # the flight's ~(5 - y0) / 0.28 steps
    assert left["success_rate"] == 0.0 and 0.0 < left["near_wall_fraction"] < 1.0
    env.close()


def test_summarize_gives_the_standard_error_of_the_mean_distance():
    s = summarize([True, False, False, True], [100.0, 20.0, 60.0, 100.0])
    assert s["success_rate"] == 0.5 and s["mean_distance"] == 70.0 and s["episodes"] == 4
    sd = math.sqrt(((30 ** 2) * 2 + 50 ** 2 + 10 ** 2) / 3)
    assert s["mean_distance_se"] == pytest.approx(sd / 2)
    with pytest.raises(ValueError, match="same episodes"):
        summarize([True], [1.0, 2.0])


def _payload(use_polarity=True, threshold=0.2, control_hz=200.0):
    vae = EventVAE(sensor_size=(64, 64), widths=(8, 16, 32), use_polarity=use_polarity,
                   extra={"threshold": threshold, "control_hz": control_hz})
    return {**vae.payload(), "sha256": "0" * 64, "source": "test.pt"}


def test_env_factory_builds_the_observation_and_passes_torchrl_spec_checks():
    env = EnvFactory(EnvConfig(dead_pixels=0.1, background_rate_hz=5.0), RepresentationConfig(),
                     _payload()).make("heldout", seed=0)
    check_env_specs(env)
    assert env.reset()["observation"].shape == (25,)
    names = [type(t).__name__ for t in env.transform]
    assert names[:3] == ["EventSimulator", "PixelDropout", "BackgroundActivity"]
    env.close()
    env = EnvFactory(EnvConfig(), RepresentationConfig(lateral_obs=False, frame_stack=2), _payload()).make()
    assert env.reset()["observation"].shape == (16,)
    env.close()


def test_env_factory_refuses_an_env_the_evae_was_not_trained_for():
    with pytest.raises(ValueError, match=r"env\.threshold=0\.3 differs from the threshold=0\.2"):
        EnvFactory(EnvConfig(threshold=0.3), RepresentationConfig(), _payload())
    with pytest.raises(ValueError, match=r"env\.control_hz=100\.0 differs from the control_hz=200\.0"):
        EnvFactory(EnvConfig(control_hz=100.0), RepresentationConfig(), _payload())
    with pytest.raises(ValueError, match="use_polarity=True, but representation 'xy' needs use_polarity=False"):
        EnvFactory(EnvConfig(), RepresentationConfig(name="xy"), _payload())
    with pytest.raises(ValueError, match="needs an eVAE"):
        EnvFactory(EnvConfig(), RepresentationConfig(), None)
    with pytest.raises(ValueError, match="has use_time=True, but representation 'xy_notime' needs use_time=False"):
        EnvFactory(EnvConfig(), RepresentationConfig(name="xy_notime"), _payload(use_polarity=False))
    # a sweep changes the rate on purpose
    EnvFactory(EnvConfig(control_hz=100.0), RepresentationConfig(), _payload(), allow_mismatch=("control_hz",))


def test_the_registry_names_each_representation_once():
    assert {"full", "xy"} <= set(REPRESENTATIONS)
    assert REPRESENTATIONS["xy"].use_polarity is False
    with pytest.raises(ValueError, match="already registered"):
        register(Representation("full", "again", True))


def test_policy_checkpoints_of_another_format_or_env_version_are_refused(tmp_path):
    import torch

    from evrl.envs import ENV_ID
    from evrl.rl import load_ppo_checkpoint
    from evrl.rl.ppo import CHECKPOINT_FORMAT

    # what ppo_brp.py wrote before this format: a flat config, the eVAE by path, no kind
    torch.save({"config": {"seed": 0, "lr": 3e-4}, "evae": "outputs/evae_full/checkpoints/last.pt"}, tmp_path / "v1.pt")
    with pytest.raises(ValueError, match="no 'kind' entry.*predates evrl's checkpoint format"):
        load_ppo_checkpoint(tmp_path / "v1.pt")
    torch.save({"kind": "ppo", "format": CHECKPOINT_FORMAT, "env_id": "evrl/DroneObstacles-v99"}, tmp_path / "new.pt")
    with pytest.raises(ValueError, match=f"trained on 'evrl/DroneObstacles-v99'; this evrl builds '{ENV_ID}'"):
        load_ppo_checkpoint(tmp_path / "new.pt")
    # read to be compared (not flown), another env version is accepted; another format still is not
    assert load_ppo_checkpoint(tmp_path / "new.pt", any_env=True)["env_id"] == "evrl/DroneObstacles-v99"
    with pytest.raises(ValueError, match="predates evrl's checkpoint format"):
        load_ppo_checkpoint(tmp_path / "v1.pt", any_env=True)


@pytest.mark.slow
def test_pretrained_evae_is_cached_once_per_config_and_never_rewritten(tmp_path):
    from evrl.checkpoints import file_sha256
    from evrl.rl import pretrained_evae
    from evrl.rl.config import EVAEConfig, LoggerConfig
    from evrl.rl.encoders import encoder_cache_dir

    cfg = EVAEConfig(collect_steps=60, steps=3, batch_size=2, events_per_window=50, widths=[8, 16, 32],
                     courses=["poles"], kl_warmup_steps=1, kl_anneal_steps=1)
    logger = LoggerConfig(wandb_mode="disabled", progress=False, checkpoint_every=2, log_every=1)
    path = pretrained_evae(cfg, tmp_path, logger)
    assert path.name == "evae.pt" and path.parent == encoder_cache_dir(cfg, tmp_path, "evae")
    digest, mtime = file_sha256(path), path.stat().st_mtime_ns
    assert pretrained_evae(cfg, tmp_path, logger) == path  # cached: not trained again, not rewritten
    assert (file_sha256(path), path.stat().st_mtime_ns) == (digest, mtime)
    other = pretrained_evae(EVAEConfig(**{**cfg.__dict__, "threshold": 0.3}), tmp_path, logger)
    assert other != path and other.parent != path.parent  # another config: another immutable file
    assert EventVAE.load(other).config.extra["threshold"] == 0.3


def test_the_pretraining_collects_fresh_layouts_when_asked_and_recollects_on_a_switch(tmp_path):
    """evae.collect_fresh_layouts: the flights' obstacles placed afresh every episode (the dataset records it);
    data collected the other way is not reused, data collected as asked is."""
    from evrl.data import EventDataset
    from evrl.rl.config import EVAEConfig
    from evrl.rl.evae_training import load_or_collect_data

    def collect(fresh: bool) -> EventDataset:
        cfg = EVAEConfig(collect_steps=1200, courses=["poles"], collect_fresh_layouts=fresh)
        return load_or_collect_data(cfg, tmp_path, progress=False)

    fixed = collect(False)
    assert fixed.meta["metadata"]["randomize_layout"] is False
    fresh = collect(True)
    assert fresh.meta["metadata"]["randomize_layout"] is True
    assert collect(True).meta == fresh.meta  # as asked: reused


def test_a_pretraining_is_cached_under_the_env_version_its_flights_came_from(tmp_path, monkeypatch):
    from evrl.envs.drone import DroneObstacleEnv
    from evrl.rl.config import EIVAEConfig, EVAEConfig, config_hash
    from evrl.rl.encoders import encoder_cache_dir

    cfg = EVAEConfig(widths=[8, 16, 32])
    here = encoder_cache_dir(cfg, tmp_path, "evae")
    assert here == tmp_path / f"evae-v{DroneObstacleEnv.VERSION}-{config_hash(cfg)}"
    assert encoder_cache_dir(EIVAEConfig(), tmp_path, "eivae").name.startswith(f"eivae-v{DroneObstacleEnv.VERSION}-")
    monkeypatch.setattr(DroneObstacleEnv, "VERSION", DroneObstacleEnv.VERSION - 1)
    # the same config on an older env's courses: other flights, another cache entry (a v1 eVAE is not reused on v2)
    assert encoder_cache_dir(cfg, tmp_path, "evae") != here


def test_the_random_evae_control_is_untrained_seeded_and_shaped_like_the_pretrained_one():
    from evrl.rl import random_evae
    from evrl.rl.config import EVAEConfig

    cfg = EVAEConfig(widths=[8, 16, 32], seed=5)
    a, b, c = random_evae(cfg), random_evae(cfg), random_evae(EVAEConfig(widths=[8, 16, 32], seed=6))
    assert a["sha256"] == b["sha256"] != c["sha256"] and a["source"] == "untrained eVAE (seed 5)"
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    env = EnvFactory(EnvConfig(), RepresentationConfig(name="random_evae"), a).make("heldout", seed=0)
    assert env.reset()["observation"].shape == (25,)
    env.close()
    with pytest.raises(ValueError, match="uses an untrained eVAE: representation.evae must be null"):
        RepresentationConfig(name="random_evae", evae="some/evae.pt")
    with pytest.raises(ValueError, match="uses no eVAE"):
        RepresentationConfig(name="none", evae="some/evae.pt")


def test_the_blind_control_needs_no_events_and_sees_the_lateral_offset():
    env = EnvFactory(EnvConfig(), RepresentationConfig(name="none"), None).make("train", seed=0)
    check_env_specs(env)
    td = env.reset()
    g = env.base_env.gym_env
    lateral = (g._pos[1] - g.layout.lane_y[g._lane_idx]) / (g.course_spec.lane_width / 2)
    assert td["observation"].tolist() == pytest.approx([lateral], abs=1e-6)
    assert "EventSimulator" not in [type(t).__name__ for t in env.transform]
    env.close()
    with pytest.raises(ValueError, match="lateral_obs must be true"):
        EnvFactory(EnvConfig(), RepresentationConfig(name="none", lateral_obs=False), None).make()


@pytest.mark.parametrize("name, channels, simulates", [("eip", 3, True), ("rgb", 9, False)])
def test_image_representations_stack_frames_for_a_cnn(name, channels, simulates):
    rep = REPRESENTATIONS[name]
    assert not rep.needs_evae and not rep.normalise and rep.uses_events == simulates
    cfg = RepresentationConfig(name=name)
    env = EnvFactory(EnvConfig(), cfg).make("heldout", seed=0)
    check_env_specs(env)
    td = env.reset()
    obs = td["observation"]
    assert obs.shape == (channels, 64, 64) and "pixels" not in td.keys() and "events" not in td.keys()
    lo, hi = (-1.0, 1.0) if simulates else (0.0, 1.0)  # signed event images; frames in [0, 1]
    assert lo <= float(obs.min()) and float(obs.max()) <= hi
    if not simulates:  # the first frame fills the stack at reset: the three stacked frames are equal
        assert torch.equal(obs[:3], obs[6:])
    actor, critic = rep.make_models(cfg, env.observation_spec, env.action_spec)
    assert actor.module[0] is critic.module[0]  # one CNN trunk (SB3 CnnPolicy's default)
    assert sum(isinstance(m, NatureCNN) for m in {*actor.modules(), *critic.modules()}) == 1
    out = env.rollout(4, actor)
    assert out["next", "observation"].shape == (4, channels, 64, 64)
    assert critic(out)["state_value"].shape == (4, 1)
    env.close()


def _rollout_with_advantages(name: str, steps: int, p):
    """A representation's models (seed 0) and a rollout of its policy on the held-out lane with GAE's advantages."""
    from torchrl.objectives.value import GAE

    cfg = RepresentationConfig(name=name)
    env = EnvFactory(EnvConfig(), cfg).make("heldout", seed=0)
    torch.manual_seed(0)
    actor, critic = REPRESENTATIONS[name].make_models(cfg, env.observation_spec, env.action_spec)
    with torch.no_grad():
        batch = env.rollout(steps, actor)
        GAE(gamma=p.gamma, lmbda=p.gae_lambda, value_network=critic, average_gae=False)(batch)
    env.close()
    return actor, critic, batch


def test_a_shared_cnn_trains_as_torchrls_loss_with_the_whole_critic_does():
    """With one CNN for the policy and the value, the loss runs the value head on the actor's features (one trunk
    pass): its losses and every gradient equal TorchRL's ClipPPOLoss given the whole critic (trunk + head), which
    runs the trunk again; stale features in the batch (a rollout stores them) are not what the head reads."""
    from torchrl.objectives import ClipPPOLoss

    from evrl.rl.config import PPOConfig
    from evrl.rl.ppo import loss_critic, make_loss
    from evrl.rl.representations import SHARED_FEATURES_KEY

    p = PPOConfig()
    actor, critic, batch = _rollout_with_advantages("eip", 16, p)
    assert loss_critic(actor, critic) is critic.module[1]
    batch[SHARED_FEATURES_KEY] = torch.zeros_like(batch[SHARED_FEATURES_KEY])
    ours = make_loss(p, actor, critic)
    reference = ClipPPOLoss(actor, critic, clip_epsilon=p.clip_epsilon, entropy_coeff=p.entropy_coeff,
                            critic_coeff=p.critic_coeff, loss_critic_type="smooth_l1", normalize_advantage=True,
                            functional=False)
    params = [*actor.parameters(), *critic.module[1].parameters()]

    def losses_and_grads(loss):
        loss.zero_grad()
        out = loss(batch.clone())
        (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        return {k: out[k].detach() for k in ("loss_objective", "loss_critic", "loss_entropy")}, \
            [q.grad.clone() for q in params]

    (a, grads_a), (b, grads_b) = losses_and_grads(ours), losses_and_grads(reference)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    trunk = list(actor.module[0].parameters())
    assert float(trunk[0].grad.abs().sum()) > 0
    for x, y in zip(grads_a, grads_b):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-7)
    # the value loss alone reaches the trunk through the shared features
    ours.zero_grad()
    ours(batch.clone())["loss_critic"].backward()
    assert float(trunk[0].grad.abs().sum()) > 0
    # the trunk's weights are held once: by the actor in the loss, not again by its critic
    assert not any(k.startswith("critic_network") and ".cnn." in k for k in ours.state_dict())


def test_runs_from_before_the_shared_cnn_load_with_a_cnn_each():
    from evrl.rl.config import PPOBRPConfig, as_dict, from_dict

    saved = as_dict(PPOBRPConfig(representation=RepresentationConfig(name="eip")))
    del saved["representation"]["shared_cnn"]
    assert from_dict(PPOBRPConfig, saved).representation.shared_cnn is False
    rep_cfg = RepresentationConfig(name="eip", shared_cnn=False)
    env = EnvFactory(EnvConfig(), rep_cfg).make("heldout", seed=0)
    actor, critic = REPRESENTATIONS["eip"].make_models(rep_cfg, env.observation_spec, env.action_spec)
    env.close()
    from evrl.rl.ppo import loss_critic

    cnns = {id(m) for net in (actor, critic) for m in net.modules() if isinstance(m, NatureCNN)}
    assert len(cnns) == 2 and loss_critic(actor, critic) is critic


def test_policy_kl_is_zero_for_log_probs_one_rounding_apart():
    """The KL stop's estimator: float32 log-probs that differ by one rounding (what a collector's batch and a
    minibatch give) must not read as a KL a tiny target_kl stops on; a real policy change must."""
    from types import SimpleNamespace

    from tensordict import TensorDict

    from evrl.rl.ppo import policy_kl

    logits = torch.randn(64, 3, generator=torch.Generator().manual_seed(0))
    action = torch.randint(3, (64,), generator=torch.Generator().manual_seed(1))
    log_p = torch.distributions.Categorical(logits=logits).log_prob(action)
    keys = SimpleNamespace(action="action", sample_log_prob="sample_log_prob")
    actor = SimpleNamespace(get_dist=lambda td: torch.distributions.Categorical(logits=td["logits"]))
    rounded = log_p + torch.where(torch.arange(64) % 2 == 0, 1, -1) * log_p.abs() * 2 ** -23  # one ulp either way
    batch = TensorDict(logits=logits, action=action, sample_log_prob=rounded, batch_size=[64])
    assert 0 <= policy_kl(actor, batch, keys) < 1e-12
    batch["sample_log_prob"] = log_p - 0.01  # a policy that moved
    assert policy_kl(actor, batch, keys) > 1e-5


@pytest.mark.filterwarnings("ignore:No target network updater")
def test_the_loss_keeps_the_ratio_the_kl_check_reads():
    """The trainer's KL check reads the loss's own pass: on a rollout of the blind control's policy (an MLP on the
    offset, built as BRP's; before and after a step, so that the policy moved) the kept log-ratio's KL is
    policy_kl's (a second forward of the actor) to the last bit, the losses are TorchRL's ClipPPOLoss's, and a loss
    with a delayed actor is refused."""
    from torchrl.objectives import ClipPPOLoss

    from evrl.rl.config import PPOConfig
    from evrl.rl.ppo import RatioKeepingClipPPOLoss, kl_from_log_ratio, make_loss, policy_kl

    p = PPOConfig()
    actor, critic, batch = _rollout_with_advantages("none", 32, p)
    loss = make_loss(p, actor, critic)
    assert isinstance(loss, RatioKeepingClipPPOLoss)
    opt = torch.optim.SGD(loss.parameters(), lr=0.5)
    out = loss(batch)
    assert kl_from_log_ratio(loss.last_log_ratio) == policy_kl(actor, batch, loss.tensor_keys) < 1e-12
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    opt.step()
    out = loss(batch)
    kl = kl_from_log_ratio(loss.last_log_ratio)
    assert kl > 1e-6 and kl == policy_kl(actor, batch, loss.tensor_keys)
    reference = ClipPPOLoss(actor, critic, clip_epsilon=p.clip_epsilon, entropy_coeff=p.entropy_coeff,
                            critic_coeff=p.critic_coeff, loss_critic_type="smooth_l1", normalize_advantage=True,
                            functional=False)(batch)
    for k in ("loss_objective", "loss_critic", "loss_entropy"):
        assert torch.equal(out[k], reference[k])
    delayed = RatioKeepingClipPPOLoss(actor, critic, delay_actor=True)
    with pytest.raises(NotImplementedError, match="delayed"):
        delayed(batch)


def test_the_loss_module_loads_a_functional_mode_state_and_computes_what_torchrls_default_does():
    """make_loss builds ClipPPOLoss with functional=False (faster); a checkpoint written by the functional default
    (``actor_network_params.*`` keys) loads into it, and both give the same losses on a batch."""
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.data import Categorical
    from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
    from torchrl.objectives import ClipPPOLoss

    from evrl.rl.config import PPOConfig
    from evrl.rl.ppo import make_loss

    def models(seed):
        torch.manual_seed(seed)
        actor = ProbabilisticActor(TensorDictModule(MLP(in_features=5, out_features=3, num_cells=[8]), ["observation"],
                                                    ["logits"]), in_keys=["logits"], spec=Categorical(3),
                                   distribution_class=torch.distributions.Categorical, return_log_prob=True)
        return actor, ValueOperator(MLP(in_features=5, out_features=1, num_cells=[8]), in_keys=["observation"])

    cfg = PPOConfig()
    old = ClipPPOLoss(*models(0), clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff,
                      critic_coeff=cfg.critic_coeff, loss_critic_type="smooth_l1", normalize_advantage=True)
    new = make_loss(cfg, *models(1))
    assert any(k.startswith("actor_network_params.") for k in old.state_dict())
    new.load_state_dict(old.state_dict())  # strict: every key matched after the rename
    batch = TensorDict(observation=torch.randn(16, 5), batch_size=[16])
    with torch.no_grad():
        old.actor_network(batch)
    batch["advantage"], batch["value_target"] = torch.randn(16, 1), torch.randn(16, 1)
    a, b = old(batch.clone()), new(batch.clone())
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        assert torch.equal(a[key], b[key]), key


def test_eivae_representation_encodes_event_images_with_the_frozen_image_vae():
    from evrl.modules.image_vae import EventImageVAE
    from evrl.rl.encoders import check_encoder_fits

    rep = REPRESENTATIONS["eivae"]
    assert rep.encoder_kind == "eivae" and not rep.needs_evae and rep.normalise and rep.uses_events
    torch.manual_seed(0)
    vae = EventImageVAE(sensor_size=(64, 64), channels=(4, 8, 8, 8), extra={"threshold": 0.2, "control_hz": 200.0})
    payload = {**vae.payload(), "sha256": "x", "source": "test"}
    cfg = RepresentationConfig(name="eivae")
    with pytest.raises(ValueError, match="needs an EIVAE"):
        EnvFactory(EnvConfig(), cfg)
    with pytest.raises(ValueError, match="threshold"):
        check_encoder_fits(payload, EnvConfig(threshold=0.3), rep)
    check_env_specs(EnvFactory(EnvConfig(), cfg, payload).make("heldout", seed=0))
    env = EnvFactory(EnvConfig(), cfg, payload).make("heldout", seed=0)
    torch.manual_seed(1)  # the random actions: the same flight as the EIP env's below
    out = env.rollout(5)
    assert out["next", "observation"].shape == (5, 3 * 8 + 1)
    # the newest latent is the image VAE's mean of that step's event image, computed here independently
    sim_env = EnvFactory(EnvConfig(), RepresentationConfig(name="eip")).make("heldout", seed=0)
    torch.manual_seed(1)
    frames = sim_env.rollout(5)["next", "observation"][:, -1:]  # EIP's newest polarity image of each step
    sim_env.close()
    with torch.no_grad():
        mu, _ = vae.encode(frames)
    assert torch.allclose(out["next", "observation"][:, 16:24], mu, atol=1e-5)
    env.close()
