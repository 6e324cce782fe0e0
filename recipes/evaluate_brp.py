"""Evaluate a trained policy: greedy (or sampled) episodes on the held-out lane or on unseen training layouts.

    python recipes/evaluate_brp.py checkpoint=outputs/ppo_brp/checkpoints/best.pt                # held-out lane
    python recipes/evaluate_brp.py checkpoint=outputs/ppo_brp/checkpoints/best.pt lane=train     # fresh layouts
    python recipes/evaluate_brp.py checkpoint=outputs/ppo_brp/checkpoints/best.pt layouts=fresh  # held-out lane,
                                                                                   # a new layout every episode

Method: (1) the checkpoint alone (its config, embedded eVAE and observation normalisation) rebuilds the env the
policy was trained in; (2) the policy flies ``episodes`` episodes (``policy=greedy``: the most likely action;
``policy=sampled``: actions drawn from it, as in training) on the held-out lane (``lane=heldout``: its one layout,
start positions drawn from ``seed``; ``layouts=fresh``: a held-out-lane layout of its own for every episode) or on
the training lanes with obstacles placed afresh at every reset (``lane=train``); (3) success rate with its 95%
Wilson interval and mean distance +- SE are printed and written beside the checkpoint's run as
``eval_{lane}[_{layouts}][_{checkpoint}][_sampled].json``.
"""
from __future__ import annotations

import json
import os
import pathlib
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
from omegaconf import DictConfig

from evrl import install_fast_paths
from evrl.checkpoints import atomic_write_bytes, file_sha256
from evrl.rl import evaluate, load_policy
from evrl.rl.config import register_configs, to_config, value
from evrl.rl.evaluation import DEFAULT_LAYOUTS, result_name
from evrl.rl.threads import set_threads

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


@hydra.main(version_base="1.3", config_path="config/evaluate_brp", config_name="config")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    if not cfg.checkpoint:
        raise ValueError("checkpoint must name a ppo_brp.py checkpoint file, e.g. checkpoint=outputs/ppo_brp/"
                         "checkpoints/best.pt; got None.")
    lane, policy = value(cfg.lane), value(cfg.policy)
    layouts = value(cfg.layouts) or DEFAULT_LAYOUTS[lane]
    set_threads(cfg.threads)
    ckpt = pathlib.Path(cfg.checkpoint)
    actor, env, train_cfg = load_policy(ckpt, lane, seed=cfg.seed, num_envs=cfg.num_envs, env_overrides={
        "randomize_layout": layouts == "fresh", "heldout_layouts": layouts})
    t0 = time.perf_counter()
    result = evaluate(env, actor, cfg.episodes, cfg.seed, policy=policy)
    env.close()
    result.update(lane=lane, layouts=layouts, policy=policy, seed=cfg.seed, checkpoint=str(ckpt),
                  checkpoint_sha256=file_sha256(ckpt), wall_s=time.perf_counter() - t0)
    out = pathlib.Path(cfg.out) if cfg.out else ckpt.parent.parent
    path = out / result_name(lane, layouts, ckpt, policy)
    atomic_write_bytes(json.dumps(result, indent=2).encode(), path)
    low, high = result["success_ci95"]
    print(f"{train_cfg.representation.name} seed {train_cfg.seed} ({ckpt}): success {result['success_rate']:.2f} "
          f"(95% CI {low:.2f}-{high:.2f}) over {cfg.episodes} episodes on the {lane} lane(s) ({layouts} layouts, "
          f"{policy} policy), distance {result['mean_distance']:.1f} +- {result['mean_distance_se']:.1f} m "
          f"({result['wall_s']:.0f} s); {path}")
    return result


if __name__ == "__main__":
    main()
