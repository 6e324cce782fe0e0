"""Evaluate a trained BRP policy: greedy (or sampled) episodes on the held-out lane or on unseen training layouts.

    python recipes/evaluate_brp.py checkpoint=outputs/ppo_brp/checkpoints/best.pt             # held-out lane
    python recipes/evaluate_brp.py checkpoint=outputs/ppo_brp/checkpoints/best.pt lane=train  # fresh layouts
    python recipes/evaluate_brp.py checkpoint=outputs/ppo_brp/checkpoints/best.pt layouts=fresh  # held-out lane,
                                                                                 # a new layout every episode

Method: (1) the checkpoint's own config, eVAE and observation normalisation rebuild the env the policy was
trained in (events -> eVAE latents x3 [+ lateral]); (2) the policy flies ``episodes`` episodes
(``policy=greedy``: the most likely action; ``policy=sampled``: actions drawn from it, as in training) on the
held-out lane (``lane=heldout``: one fixed layout, start positions drawn from ``seed``; ``layouts=fresh``: a
held-out-lane layout of its own for every episode) or on the training lanes with obstacles placed afresh at
every reset (``lane=train``: layouts the policy has not seen, drawn from the same distribution); (3) success
rate and mean distance are printed and written to ``{run}/eval_{lane}.json`` (``eval_{lane}_{layouts}.json``
for the lane's non-default layouts; ``..._best.json`` etc. for a checkpoint other than ``last.pt``, such as the
validation-selected ``best.pt``) beside the checkpoint's run.
"""
from __future__ import annotations

import json
import os
import pathlib
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import torch

from evrl.config import load_recipe, parse_config

DEFAULTS = {
    "checkpoint": None,     # a ppo_brp.py checkpoint (checkpoints/best.pt: the delivered policy; last.pt)
    "lane": "heldout",      # "heldout": the held-out lane; "train": the training lanes with unseen random layouts
    "layouts": None,        # "fixed": the lane's built layout(s); "fresh": a new layout every episode;
                            # None: "fixed" on the held-out lane, "fresh" on the training lanes
    "episodes": 40,
    "policy": "greedy",     # "greedy": the most likely action; "sampled": actions drawn from the policy, as in training
    "seed": 20_000,         # start positions (and, for lane=train, layouts) are drawn from seed + episode
    "num_envs": 8,          # episodes flown together (SerialEnv)
    "threads": 2,
    "out": None,            # where eval_{lane}.json goes; None: the checkpoint's run directory
}


# a lane's layouts when none are asked for: the held-out lane's own layout; the training lanes' moved afresh
DEFAULT_LAYOUTS = {"heldout": "fixed", "train": "fresh"}


def result_name(lane: str, layouts: str, checkpoint: str | pathlib.Path, policy: str = "greedy") -> str:
    """``eval_{lane}[_{layouts}][_{checkpoint}][_sampled].json``: the lane's default layouts, ``last.pt`` and the
    greedy policy add nothing."""
    stem = pathlib.Path(checkpoint).stem
    return (f"eval_{lane}" + ("" if layouts == DEFAULT_LAYOUTS[lane] else f"_{layouts}")
            + ("" if stem == "last" else f"_{stem}") + ("" if policy == "greedy" else f"_{policy}") + ".json")


def run(cfg: dict) -> dict:
    if not cfg["checkpoint"] or not pathlib.Path(cfg["checkpoint"]).is_file():
        raise ValueError(f"checkpoint must be a ppo_brp.py checkpoint file, got {cfg['checkpoint']!r}.")
    if cfg["lane"] not in ("heldout", "train"):
        raise ValueError(f"lane must be 'heldout' or 'train', got {cfg['lane']!r}.")
    if not (isinstance(cfg["episodes"], int) and cfg["episodes"] > 0):
        raise ValueError(f"episodes must be a positive integer, got {cfg['episodes']!r}.")
    layouts = cfg["layouts"] or DEFAULT_LAYOUTS[cfg["lane"]]
    if layouts not in ("fixed", "fresh"):
        raise ValueError(f"layouts must be 'fixed', 'fresh' or None, got {cfg['layouts']!r}.")
    ppo = load_recipe("ppo_brp", pathlib.Path(__file__).parent)
    if cfg["policy"] not in ppo.EVAL_POLICIES:
        raise ValueError(f"policy must be one of {sorted(ppo.EVAL_POLICIES)}, got {cfg['policy']!r}.")
    torch.set_num_threads(int(cfg["threads"]))
    ckpt = pathlib.Path(cfg["checkpoint"])
    actor, env, train_cfg = ppo.load_policy(ckpt, cfg["lane"], seed=cfg["seed"], num_envs=cfg["num_envs"],
                                            randomize_layout=layouts == "fresh", heldout_layouts=layouts)
    t0 = time.perf_counter()
    result = ppo.evaluate(env, actor, cfg["episodes"], cfg["seed"], policy=cfg["policy"])
    env.close()
    result.update(lane=cfg["lane"], layouts=layouts, policy=cfg["policy"], episodes=cfg["episodes"], seed=cfg["seed"],
                  checkpoint=str(ckpt), wall_s=time.perf_counter() - t0)
    out = pathlib.Path(cfg["out"]) if cfg["out"] else ckpt.parent.parent
    out.mkdir(parents=True, exist_ok=True)
    path = out / result_name(cfg["lane"], layouts, ckpt, cfg["policy"])
    path.write_text(json.dumps(result, indent=2))
    print(f"BRP-{train_cfg['representation']} seed {train_cfg['seed']} ({ckpt}): success {result['success_rate']:.2f} "
          f"over {cfg['episodes']} episodes on the {cfg['lane']} lane(s) ({layouts} layouts, {cfg['policy']} policy), mean distance {result['mean_distance']:.1f} m "
          f"({result['wall_s']:.0f} s); {path}")
    return result


def main(argv=None) -> dict:
    return run(parse_config(DEFAULTS, sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
