"""Distil the privileged expert into a policy on an event representation (DAgger): the task's ceiling, learnt.

    python recipes/distill.py                                  # BRP-full (the shipped eVAE), poles @ 200 Hz
    python recipes/distill.py representation=eip seed=1        # any of ppo_brp.py's representations
    python recipes/distill.py dagger.target=argmax dagger.teacher=full   # plain DAgger on the full-knowledge expert
    python recipes/distill.py resume=outputs/distill/checkpoints/last.pt  # continue a stopped run, its config
    python recipes/distill.py resume=outputs/distill/checkpoints/last.pt dagger.rounds=12  # ... for more rounds
    python recipes/distill.py --help                           # every key (typed in evrl/rl/config.py)

Method: (1) the representation's frozen encoder (as ppo_brp.py: the shipped or a pretrained eVAE, the EIVAE, an
untrained eVAE, or none) and the observation's normalisation from a random-policy flight; (2) the student is
ppo_brp.py's policy network on the same observation (the three stacked latents and the lane offset, or the event
images), nothing more: its inputs never include the env's privileged entry; (3) each round a TorchRL Collector flies
``dagger.frames_per_round`` steps of the training lanes (fresh layouts) with the mixed policy (the teacher's action
with probability beta, falling linearly from ``dagger.beta`` to 0 over ``dagger.beta_rampdown_rounds`` rounds,
else the student's), the privileged expert (``dagger.teacher``: ``sensor`` knows what the camera could have seen,
``full`` the whole lane) labelling every step with its cost to go for each action; the labels extend a TorchRL
ReplayBuffer; (4) the student is fitted on samples of every label so far (``dagger.target``: soft targets from the
teacher's costs, or its argmax; cross-entropy); (5) after each round the student alone flies
``eval.val_episodes`` fresh held-out layouts (validation, never the test's), the best round's weights are kept, and
the run is checkpointed (weights, optimiser, labels: a resumed run equals an uninterrupted one); (6) the delivered
student flies ``eval.test_episodes`` fresh held-out layouts from FRESH_TEST_SEED (the policies' fresh-layout test,
episode by episode), written as ``eval_heldout_fresh_best.json``, with ``summary.json``, a run record
(``distill.run.json``, read by compare_representations.py) and ``learning_curve.png`` (success against labels).
"""
from __future__ import annotations

import functools
import json
import os
import pathlib
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

from evrl import install_fast_paths
from evrl.checkpoints import atomic_save, atomic_write_bytes, file_sha256, load_checkpoint
from evrl.envs import ENV_ID
from evrl.loggers import RunLoggers
from evrl.plots import curves
from evrl.rl import REPRESENTATIONS, EnvFactory, as_dict, evaluate, representation_encoder, start_run
from evrl.rl.config import FRESH_TEST_SEED, DistillConfig, from_dict, register_configs, to_config, value
from evrl.rl.distill import (LABEL_KEY, TEACHER_ACTION_KEY, beta_schedule, check_student_inputs, collect_round,
                             fit_round)
from evrl.rl.evaluation import result_name
from evrl.rl.expert import DroneExpert
from evrl.rl.comparison import DISTILL_RECORD
from evrl.rl.run_record import record_from_summary, write_record

register_configs()
install_fast_paths()  # opt-in speed-ups (evrl.install_fast_paths, measured in benchmarks/)


@hydra.main(version_base="1.3", config_path="config/ppo_brp", config_name="distill")
def main(composed: DictConfig) -> dict:
    cfg = to_config(composed)
    resume = load_checkpoint(cfg.resume, "distill") if cfg.resume else None
    if resume:  # the saved config, as it was; where to resume from, the threads and more rounds are the caller's
        given = {o.split("=", 1)[0] for o in HydraConfig.get().overrides.task}
        extend = {"dagger.rounds": cfg.dagger.rounds} if "dagger.rounds" in given else {}
        cfg = from_dict(DistillConfig, resume["config"], {"resume": cfg.resume, "threads": cfg.threads, **extend})
    out = start_run(cfg.out, cfg.threads, cfg.seed)
    rep, d, num_envs = REPRESENTATIONS[cfg.representation.name], cfg.dagger, cfg.env.num_envs

    # 1. the frozen encoder and the observation's normalisation (ppo_brp.py's)
    evae = resume["evae"] if resume else representation_encoder(cfg, rep)
    torch.manual_seed(cfg.seed)
    factory = EnvFactory(cfg.env, cfg.representation, evae)
    if resume:
        factory.obs_norm = resume["obs_norm"]
    elif cfg.representation.obs_norm_steps and rep.normalise:
        factory.obs_norm = factory.observation_stats(cfg.representation.obs_norm_steps, cfg.seed + 777, num_envs)
    make_train_env = functools.partial(factory.make, "train", num_envs=num_envs, privileged=True)
    probe = make_train_env(seed=cfg.seed)
    val_env = factory.make("heldout", seed=40_000 + 1000 * cfg.seed, num_envs=num_envs, fresh_layouts=True)

    # 2. the student (ppo_brp.py's policy network), the teacher, the labels, the optimiser
    student, _ = rep.make_models(cfg.representation, probe.observation_spec, probe.action_spec)
    student(probe.reset())  # materialise lazy parameters
    check_student_inputs(student)
    teacher = DroneExpert.for_env(probe, value(d.teacher), horizon=d.teacher_horizon)
    probe.close()
    keys = [*student.in_keys, LABEL_KEY, TEACHER_ACTION_KEY]
    storage = (LazyMemmapStorage(d.buffer_size, scratch_dir=out / "buffer_scratch") if value(d.storage) == "memmap"
               else LazyTensorStorage(d.buffer_size))
    buffer = ReplayBuffer(storage=storage, batch_size=d.batch_size)
    optimizer = torch.optim.Adam(student.parameters(), lr=d.lr)
    history = {"round": [], "labels": [], "success": [], "distance": [], "beta": [], "loss": [], "agreement": [],
               "turn_agreement": [], "turn_share": [], "wall_s": []}
    best, start, wall_before = None, 0, 0.0
    if resume:
        student.load_state_dict(resume["student"])
        optimizer.load_state_dict(resume["optimizer"])
        buffer.loads(out / "buffer")
        history, best, start, wall_before = resume["history"], resume["best"], resume["round"] + 1, resume["wall_s"]
    ckpts = out / "checkpoints"
    ckpts.mkdir(exist_ok=True)
    config = as_dict(cfg)
    logs = RunLoggers(out, f"distill_{rep.name}_s{cfg.seed}", value(cfg.logger.wandb_mode), config=config,
                      run_id=resume and resume.get("wandb_id"))
    meta = {"kind": "distill", "format": 1, "config": config, "env_id": ENV_ID, "evae": evae,
            "obs_norm": factory.obs_norm}

    # 3-5. the rounds: collect with the mixed policy, label, fit, validate, checkpoint
    t0 = time.perf_counter()
    for r in range(start, d.rounds):
        beta = beta_schedule(r, d.beta, d.beta_rampdown_rounds)
        counts = collect_round(make_train_env, student, teacher, beta, cfg.seed * 100_000 + r * 1000,
                               d.frames_per_round, buffer, keys)
        torch.manual_seed(cfg.seed * 7919 + r)  # the round's samples of the labels
        fit = fit_round(student, buffer, optimizer, d.updates_per_round, value(d.target), d.temperature, d.balance)
        val = evaluate(val_env, student, cfg.eval.val_episodes, 40_000 + 1000 * cfg.seed)
        wall = wall_before + time.perf_counter() - t0
        turns = sum(counts["teacher_actions"][1:]) / max(1, sum(counts["teacher_actions"]))
        for k, v in (("round", r), ("labels", len(buffer)), ("success", val["success_rate"]),
                     ("distance", val["mean_distance"]), ("beta", beta), ("loss", fit["loss"]),
                     ("agreement", fit["agreement"]), ("turn_agreement", fit["turn_agreement"]),
                     ("turn_share", turns), ("wall_s", wall)):
            history[k].append(v)
        logs.log({"val_success": val["success_rate"], "val_distance": val["mean_distance"], "beta": beta,
                  "loss": fit["loss"], "agreement": fit["agreement"], "turn_agreement": fit["turn_agreement"],
                  "teacher_turn_share": turns,
                  "teacher_stuck_steps": counts["stuck"]}, len(buffer))
        if best is None or val["success_rate"] > best["success"] or value(cfg.eval.select) == "last":
            best = {"round": r, "labels": len(buffer), "success": val["success_rate"]}
            atomic_save({**meta, "student": student.state_dict(), "round": r, "labels": len(buffer)},
                        ckpts / "best.pt")
        buffer.dumps(out / "buffer")
        atomic_save({**meta, "student": student.state_dict(), "optimizer": optimizer.state_dict(), "round": r,
                     "history": history, "best": best, "wall_s": wall, "labels": len(buffer),
                     "wandb_id": logs.run_id}, ckpts / "last.pt")
        print(f"round {r}: beta {beta:.2f}, {len(buffer)} labels (teacher turns {turns:.1%}), loss {fit['loss']:.3f}, "
              f"agreement {fit['agreement']:.3f} (on turns {fit['turn_agreement']:.3f}); validation success {val['success_rate']:.3f} ({wall / 60:.1f} min)")
    val_env.close()

    # 6. the test: the delivered student alone on fresh held-out layouts, every episode kept
    delivered = ckpts / "best.pt"
    student.load_state_dict(torch.load(delivered, weights_only=False)["student"])
    test_env = factory.make("heldout", seed=FRESH_TEST_SEED, num_envs=num_envs, fresh_layouts=True)
    fresh = evaluate(test_env, student, cfg.eval.test_episodes, FRESH_TEST_SEED)
    test_env.close()
    fresh.update(lane="heldout", layouts="fresh", policy="greedy", seed=FRESH_TEST_SEED, checkpoint=str(delivered),
                 checkpoint_sha256=file_sha256(delivered))
    atomic_write_bytes(json.dumps(fresh, indent=1).encode(), out / result_name("heldout", "fresh", delivered))
    wall = history["wall_s"][-1] if history["wall_s"] else wall_before
    summary = {"representation": rep.name, "method": "distill", "seed": cfg.seed, "frames": len(buffer),
               "labels": len(buffer), "rounds": d.rounds, "wall_s": wall,
               "selected_round": best["round"], "selected_labels": best["labels"],
               "selected_validation": best["success"], "fresh_success_rate": fresh["success_rate"],
               "fresh_success_ci95": fresh["success_ci95"], "fresh_episodes": fresh["episodes"],
               "teacher": value(d.teacher), "target": value(d.target), "evae_sha256": evae and evae["sha256"]}
    atomic_write_bytes(json.dumps(summary, indent=2).encode(), out / "summary.json")
    record = record_from_summary(summary, fresh, source=str(out), env_id=ENV_ID,
                                 checkpoints={p.name: file_sha256(p) for p in (delivered, ckpts / "last.pt")})
    record.update(config=config, distill_history=history)
    write_record(record, out / DISTILL_RECORD)
    curves({"validation success (fresh held-out layouts)": (history["labels"], history["success"]),
            "student agrees with the teacher": {"all steps": (history["labels"], history["agreement"]),
                                                "the teacher's turns": (history["labels"],
                                                                        history["turn_agreement"])}},
           out / "learning_curve.png", "expert labels", f"{rep.label} distilled from the {value(d.teacher)} expert",
           ylim={"validation success (fresh held-out layouts)": (-0.03, 1.03)})
    logs.log({"test_fresh_success": fresh["success_rate"]}, len(buffer))
    logs.close()
    low, high = fresh["success_ci95"]
    print(f"{rep.label} seed {cfg.seed} distilled: {len(buffer)} labels in {wall / 60:.1f} min; fresh held-out "
          f"success {fresh['success_rate']:.3f} ({low:.3f}-{high:.3f}) over {fresh['episodes']} layouts (round "
          f"{best['round']}); {out / 'summary.json'}")
    return summary


if __name__ == "__main__":
    main()
