"""Train an event-camera policy with PPO: events -> eVAE latents (x3) [+ lane offset] -> PPO (BRP, Vemprala et al.).

    python recipes/ppo_brp.py                              # BRP-full, poles @ 200 Hz, 5e5 env steps
    python recipes/ppo_brp.py preset=quick                 # minutes: a small end-to-end run of every component
    python recipes/ppo_brp.py preset=paper                 # the paper code's PPO settings (docs/presets.md)
    python recipes/ppo_brp.py representation=xy seed=1     # BRP-xy
    python recipes/ppo_brp.py representation=eivae         # the baselines: eip, rgb, eivae (and controls none, random_evae)
    python recipes/ppo_brp.py representation.evae=PATH     # a pretrained eVAE
    python recipes/ppo_brp.py representation=full_notime representation.evae=shipped:evae_full_notime_mixed  # by name
    python recipes/ppo_brp.py resume=outputs/ppo_brp/checkpoints/last.pt   # continue a stopped run, its config
    python recipes/ppo_brp.py --help                       # every key (typed in evrl/rl/config.py)

Method: (1) a frozen eVAE encoder (given; the one shipped in evrl/assets when it fits the camera and
representation, ``evae_source=auto``; or pretrained on flights of the training courses and cached by its config's
hash, ``evae_source=pretrain``) maps each control step's events to an 8-d latent; (2) the drone flies the training lanes, an
EventSimulator turns its camera frames into events, the encoder into latents, torchrl's CatFrames stacks the three
latest, joined by the drone's offset in its lane (the lane walls are invisible geofences) and standardised by
ObservationNorm (statistics from a random-policy flight); ``env.num_envs`` courses step together; (3) PPO (TorchRL's
Collector, GAE, ClipPPOLoss) trains policy and value MLPs; (4) periodic greedy validation on the held-out lane's
fresh layouts (never the test's) keeps the best policy (checkpoints/best.pt); (5) the test flies it on the held-out
lane: success rate with its 95% interval and distance, in summary.json, beside the last policy's, and on 40 fresh
held-out layouts (the test of seeing: ``eval_heldout_fresh_best.json``, as evaluate_brp.py layouts=fresh writes
it); learning_curve.png.
"""
from __future__ import annotations

import functools
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes, file_sha256
from evrl.envs import ENV_ID
from evrl.plots import curves
from evrl.rl import (
    REPRESENTATIONS,
    EnvFactory,
    PPOTrainer,
    as_dict,
    evaluate,
    representation_encoder,
    resolve_ppo_config,
    start_run,
    untrained_baseline,
)
from evrl.rl.background_eval import InlineEvaluator, make_evaluator
from evrl.rl.config import FRESH_TEST_SEED, register_configs, value
from evrl.rl.privileged_critic import actor_critic
from evrl.rl.evaluation import result_name

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)
# what summary.json keeps of the fresh-layout test (its file keeps the rest)
FRESH_KEYS = ("success_rate", "success_ci95", "mean_distance", "mean_distance_se", "episodes", "near_wall_fraction",
              "mean_abs_lateral")


@hydra.main(version_base="1.3", config_path="config/ppo_brp", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg, resume = resolve_ppo_config(composed, list(HydraConfig.get().overrides.task))
    out = start_run(cfg.out, cfg.threads, cfg.seed)
    rep = REPRESENTATIONS[cfg.representation.name]

    # 1. representation: the frozen eVAE (the run's, when resumed; untrained for the random_evae control; none for
    # the blind one), embedded in every checkpoint
    evae = resume["evae"] if resume else representation_encoder(cfg, rep)
    torch.manual_seed(cfg.seed)  # what follows draws the same numbers whether the eVAE was pretrained or cached

    # 2. environments: the training lanes, the held-out lane's validation layouts and its test
    factory = EnvFactory(cfg.env, cfg.representation, evae, reward_scale=cfg.ppo.reward_scale)
    if resume:
        factory.obs_norm = resume["obs_norm"]
    elif cfg.representation.obs_norm_steps and rep.normalise:
        factory.obs_norm = factory.observation_stats(cfg.representation.obs_norm_steps, cfg.seed + 777,
                                                     cfg.env.num_envs)
    privileged = value(cfg.critic) == "privileged"  # the training envs also emit what only the critic reads
    make_train_env = functools.partial(factory.make, "train", privileged=privileged)  # built where the collector is
    probe = factory.make("train", cfg.seed, 1, privileged=privileged)

    # 3. models: policy and value networks on the representation's observation (critic=privileged: the value
    # network also reads the privileged entry, the policy never)
    actor, critic = actor_critic(value(cfg.critic), rep, cfg.representation, probe.observation_spec,
                                 probe.action_spec)
    actor(probe.reset())  # materialise parameters before the collector copies the policy
    max_steps = probe.base_env.gym_env.max_steps
    probe.close()
    make_test_env = functools.partial(factory.make, "heldout", seed=10_000 + cfg.seed, num_envs=cfg.env.num_envs)
    make_fresh_env = functools.partial(make_test_env, fresh_layouts=True)  # fresh layouts, never the test's

    # 4. PPO: collect, GAE, clipped surrogate; validate, select, checkpoint (a checkpoint flies anywhere alone)
    config = as_dict(cfg)
    meta = {"config": config, "env_id": ENV_ID, "evae": evae, "obs_norm": factory.obs_norm}
    validating = cfg.eval.select == "validation"  # on fresh layouts, else on the test's lane (other seeds)
    trainer = PPOTrainer(cfg, actor, critic, make_train_env, make_fresh_env if validating else make_test_env, out,
                         meta, max_steps, resume)
    atomic_write_bytes(json.dumps(config, indent=2).encode(), out / "config.json")
    trainer.train()

    # 5. the tests, each on an env of its own, flown side by side: the held-out lane's episodes, flown by the last
    # policy here and by the selected one, when that is another, in a second evaluator; the test of seeing, the
    # delivered policy on fresh held-out layouts as evaluate_brp.py layouts=fresh flies them (the fixed lane's one
    # layout has straight gaps a blind policy flies through), by the validation's evaluator
    selected, weights = trainer.selected_checkpoint(), trainer.selected_weights()
    best = trainer.best if selected.name == "best.pt" else None
    test_seed = cfg.seed * 1000 + 500
    selected_flier = None
    if best and best["frames"] != trainer.frames:
        selected_flier = make_evaluator(make_test_env, actor, cfg.eval.background, "the selected policy's test")
        selected_flier.submit(weights, cfg.eval.final_eval_episodes, test_seed, max_steps)
    fresh_flier = None
    if cfg.eval.fresh_test_episodes:
        fresh_flier = trainer.evaluator if validating else InlineEvaluator(make_fresh_env, actor)
        fresh_flier.submit(weights, cfg.eval.fresh_test_episodes, FRESH_TEST_SEED)
    test_env = make_test_env()
    last = evaluate(test_env, actor, cfg.eval.final_eval_episodes, test_seed, max_steps)
    test_env.close()
    final = selected_flier.get()[0] if selected_flier else last
    fresh = fresh_flier.get()[0] if fresh_flier else None
    for flier in {trainer.evaluator, fresh_flier or trainer.evaluator, selected_flier or trainer.evaluator}:
        flier.close()
    if fresh:
        fresh.update(lane="heldout", layouts="fresh", policy="greedy", seed=FRESH_TEST_SEED, checkpoint=str(selected),
                     checkpoint_sha256=file_sha256(selected))
        atomic_write_bytes(json.dumps(fresh, indent=2).encode(), out / result_name("heldout", "fresh", selected))

    # 6. report: curves, scalars, summary.json (what recipes/compare_runs.py tabulates)
    history, frames = trainer.history, trainer.frames
    kind = "validation" if cfg.eval.select == "validation" else "held-out"
    curves({"training episode return": (history["frames"], history["train_return"]),
            f"{kind} success rate": (history["eval_frames"], history["success"]),
            f"{kind} mean distance (m)": (history["eval_frames"], history["distance"])},
           out / "learning_curve.png", "env steps", f"{rep.label} PPO on {config['env']['course']}",
           ylim={f"{kind} success rate": (-0.03, 1.03)})
    trainer.logs.log({**{f"final_{k}": final[k] for k in ("success_rate", "mean_distance")},
                      **{f"last_{k}": last[k] for k in ("success_rate", "mean_distance")}}, frames)
    trainer.logs.close()
    wall = trainer.wall_s()
    this_run = wall - trainer.wall_before
    summary = {"representation": rep.name, "seed": cfg.seed, "frames": frames,
               "frames_this_run": frames - trainer.start_frames, "runs": trainer.runs, "wall_s": wall,
               "wall_s_this_run": this_run, "env_steps_per_s": (frames - trainer.start_frames) / this_run,
               "final_episodes": cfg.eval.final_eval_episodes, **{f"final_{k}": v for k, v in final.items()},
               "untrained": untrained_baseline(history), "select": config["eval"]["select"],
               "selected_frames": best["frames"] if best else frames, "selected_validation": best,
               **{f"last_{k}": v for k, v in last.items()}, "checkpoint": str(selected),
               "last_checkpoint": str(trainer.checkpoints / "last.pt"),
               "evae_sha256": evae and evae["sha256"], "evae_source": evae and evae["source"],
               **{f"fresh_{k}": v for k, v in (fresh or {}).items() if k in FRESH_KEYS}}
    atomic_write_bytes(json.dumps(summary, indent=2).encode(), out / "summary.json")
    low, high = final["success_ci95"]
    print(f"{rep.label} seed {cfg.seed}: {frames} env steps in {wall / 60:.1f} min "
          f"({summary['env_steps_per_s']:.0f} steps/s this run); held-out success {final['success_rate']:.2f} "
          f"(95% CI {low:.2f}-{high:.2f}) over {final['episodes']} episodes, distance {final['mean_distance']:.1f} "
          f"+- {final['mean_distance_se']:.1f} m (policy of step {summary['selected_frames']}; the last policy: "
          f"{last['success_rate']:.2f}, {last['mean_distance']:.1f} m)"
          + (f"; fresh held-out layouts {fresh['success_rate']:.2f} ({fresh['success_ci95'][0]:.2f}-"
             f"{fresh['success_ci95'][1]:.2f}) over {fresh['episodes']}" if fresh else "")
          + f"; {out / 'summary.json'}")
    return summary


if __name__ == "__main__":
    main()
