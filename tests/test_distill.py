"""evrl.rl.distill and recipes/distill.py: DAgger learns a teacher's known action map on a real TorchRL env; the
student never reads the privileged entry; a resumed run equals an uninterrupted one; bad keys are refused."""
from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

from evrl.rl.config import EnvConfig, RepresentationConfig
from evrl.rl.distill import (LABEL_KEY, TEACHER_ACTION_KEY, MixedPolicy, check_student_inputs, class_weights, collect_round,
                             distillation_loss, fit_round, soft_targets)
from evrl.rl.env_factory import EnvFactory
from evrl.rl.representations import REPRESENTATIONS

ROOT = pathlib.Path(__file__).resolve().parents[1]


class LateralTeacher(TensorDictModuleBase):
    """A teacher with a known action map: back towards the lane's centre line (left when right of it, right when
    left of it), forward within 0.1 half-widths of it; its costs make the chosen action the only best one."""

    in_keys = ["lateral"]
    out_keys = ["action", LABEL_KEY, ("expert", "stuck")]

    @staticmethod
    def choice(lateral: torch.Tensor) -> torch.Tensor:
        lat = lateral.reshape(-1)
        return torch.where(lat < -0.1, 1, torch.where(lat > 0.1, 2, 0))

    def forward(self, td):
        a = self.choice(td["lateral"]).reshape(td.batch_size)
        q = torch.ones(*td.batch_size, 3)
        q.scatter_(-1, a.unsqueeze(-1), 0.0)
        td.set("action", a)
        td.set(LABEL_KEY, q)
        td.set(("expert", "stuck"), torch.zeros(*td.batch_size, 1, dtype=torch.bool))
        return td


def _blind_factory() -> EnvFactory:
    return EnvFactory(EnvConfig(num_envs=4), RepresentationConfig(name="none", obs_norm_steps=0))


def _blind_student(num_envs: int):
    """The blind control's training env (with the privileged entry) and ppo_brp.py's policy network for it."""
    env = _blind_factory().make("train", 0, num_envs, privileged=True)
    student, _ = REPRESENTATIONS["none"].make_models(RepresentationConfig(name="none"), env.observation_spec,
                                                     env.action_spec)
    return env, student


def test_dagger_learns_a_teachers_known_action_map():
    factory = _blind_factory()
    probe, student = _blind_student(4)
    student(probe.reset())
    probe.close()
    buffer = ReplayBuffer(storage=LazyTensorStorage(20_000), batch_size=256)
    optimizer = torch.optim.Adam(student.parameters(), lr=3e-3)
    keys = [*student.in_keys, LABEL_KEY, TEACHER_ACTION_KEY]
    torch.manual_seed(0)
    for r, beta in enumerate((1.0, 0.5, 0.0)):
        counts = collect_round(lambda seed: factory.make("train", seed, 4, privileged=True), student, LateralTeacher(),
                               beta, 100 + r, 2048, buffer, keys)
        assert counts["steps"] == 2048
        fit = fit_round(student, buffer, optimizer, 300, "argmax", 0.1, balance=1.0)
    assert len(buffer) == 3 * 2048 and fit["agreement"] > 0.95
    # the learnt map on laterals it was never shown in this order: a grid across the lane
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    grid = torch.linspace(-0.9, 0.9, 19).reshape(-1, 1)
    grid = grid[(grid.abs() - 0.1).abs().reshape(-1) > 0.05]  # away from the map's edges
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        got = student(TensorDict(observation=grid, lateral=grid, batch_size=[len(grid)]))["action"]
    assert (got == LateralTeacher.choice(grid)).float().mean() >= 0.9


def test_the_student_never_reads_the_privileged_entry():
    """Its in_keys leave it out, and changing every privileged value leaves its action unchanged."""
    env, student = _blind_student(2)
    td = env.reset()
    check_student_inputs(student)
    assert not any("privileged" in (k if isinstance(k, tuple) else (k,)) for k in student.in_keys)
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = student(td.clone())["logits"]
        changed = td.clone()
        changed["privileged"] = changed["privileged"].apply(lambda x: torch.rand_like(x.float()).to(x.dtype) * 50)
        b = student(changed)["logits"]
    assert torch.equal(a, b)
    env.close()

    class Peeking(torch.nn.Module):
        in_keys = [("privileged", "obstacles")]
    with pytest.raises(ValueError, match="privileged"):
        check_student_inputs(Peeking())


def test_soft_targets_losses_and_weights():
    q = torch.tensor([[0.0, 0.0, float("inf")], [float("inf")] * 3])
    assert soft_targets(q, 0.1).tolist() == [[0.5, 0.5, 0.0], [0.0, 0.0, 0.0]]
    logits = torch.zeros(2, 3, requires_grad=True)
    loss = distillation_loss(logits, q, "soft", 0.1)  # the stuck row is left out: uniform logits give ln 3
    assert float(loss.detach()) == pytest.approx(torch.log(torch.tensor(3.0)).item())
    # shares 3/4 and 1/4: weights 1/3 and 1 (x 2: a mean of 1 over the labels); power 0: all 1
    assert class_weights(torch.tensor([0, 0, 0, 1]), 3).tolist() == pytest.approx([2 / 3, 2.0, 0.0])
    assert class_weights(torch.tensor([0, 0, 0, 1]), 3, power=0.0).tolist() == pytest.approx([1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="target"):
        distillation_loss(logits, q, "median")
    with pytest.raises(ValueError, match="beta"):
        MixedPolicy(None, None, 2.0, torch.Generator())


def _distill(*args, check=True):
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "distill.py"), *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


TINY = ("representation=none", "representation.obs_norm_steps=100", "env.num_envs=2", "dagger.frames_per_round=256",
        "dagger.updates_per_round=20",
        "dagger.batch_size=64", "eval.val_episodes=2", "eval.test_episodes=2", "logger.wandb_mode=disabled",
        "threads=1", "env.control_hz=45")


@pytest.mark.slow
def test_a_resumed_distillation_equals_the_uninterrupted_run(tmp_path):
    _distill(*TINY, "dagger.rounds=2", f"out={tmp_path / 'straight'}")
    _distill(*TINY, "dagger.rounds=1", f"out={tmp_path / 'stopped'}")
    _distill(f"resume={tmp_path / 'stopped' / 'checkpoints' / 'last.pt'}", "dagger.rounds=2", "threads=1",
             f"out={tmp_path / 'stopped'}")
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "stopped" / "checkpoints" / "last.pt", weights_only=False)
    assert a["round"] == b["round"] == 1 and a["labels"] == b["labels"] == 512
    for k, v in a["student"].items():
        assert torch.equal(v, b["student"][k]), k
    assert a["history"]["success"] == b["history"]["success"]
    rec = (tmp_path / "straight" / "distill.run.json").read_text()
    assert '"representation": "none"' in rec and '"outcomes"' in rec


def test_bad_keys_are_refused_before_any_work(tmp_path):
    from evrl.rl.config import DAggerConfig, RepresentationConfig

    for bad in ({"beta": 2.0}, {"rounds": 0}, {"balance": 1.5}, {"temperature": 0.0}):
        with pytest.raises(ValueError, match=f"dagger.{next(iter(bad))}"):
            DAggerConfig(**bad)
    with pytest.raises(ValueError, match="representation.name"):
        RepresentationConfig(name="foo")
    for bad in ("representation=foo", "dagger.teacher=oracle"):  # a group option and an enum, from the command line
        proc = _distill(bad, f"out={tmp_path / 'run'}", check=False)
        assert proc.returncode != 0 and not (tmp_path / "run").exists(), bad


def test_the_distillation_report_reads_records_and_judges_the_claims(tmp_path):
    """Fixed distill records: BRP-full near the ceiling and the blind student far below, 3 seeds each on the same
    40 layouts: the control claim is established; the twin lists every seed with its labels and wall time."""
    import json

    import numpy as np

    from evrl.rl.run_record import record_from_summary, write_record

    rng = np.random.default_rng(0)
    for name, rate in (("full", 0.95), ("none", 0.1)):
        for seed in range(3):
            outcome = (rng.random(40) < rate).tolist()
            fresh = {"success_rate": float(np.mean(outcome)), "episodes": 40,
                     "outcomes": {"layout_seed": list(range(40)), "success": outcome}}
            summary = {"representation": name, "seed": seed, "frames": 1000, "method": "distill", "labels": 1000,
                       "wall_s": 60.0}
            rec = record_from_summary(summary, fresh)
            rec["config"]["env"] = {"course": "poles", "control_hz": 200.0}
            rec["distill_history"] = {"labels": [500, 1000], "success": [rate / 2, rate]}
            write_record(rec, tmp_path / "records" / f"{name}_s{seed}" / "distill.run.json")
    ceiling = tmp_path / "ceiling.json"
    ceiling.write_text(json.dumps({"cells": [{"course": "poles", "control_hz": 200.0, "variant": "sensor",
                                              "success": 1.0, "success_ci95": [0.98, 1.0], "episodes": 200}]}))
    out = tmp_path / "page" / "distillation"
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "distillation_report.py"),
                           f"runs=[{tmp_path / 'records'}]", f"out={out}", f"ceiling={ceiling}", "reps=2000"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    twin = json.loads(out.with_suffix(".json").read_text())
    assert sorted(twin["arms"]) == ["full", "none"] and len(twin["arms"]["full"]) == 3
    assert set(twin["arms"]["full"][0]) == {"seed", "episodes", "success", "labels", "wall_s", "record"}
    verdicts = {c["claim"]: c["verdict"] for c in twin["claims"]}
    assert verdicts["a camera beats no camera (BRP-full vs blind; a control)"] == "established"
    assert twin["ceiling"]["success"] == 1.0 and out.with_suffix(".png").is_file()


def test_the_mixed_policy_flies_the_teacher_with_probability_beta():
    """beta 1: the teacher's action every step; 0: the student's most likely one; the teacher labels every step."""
    env, student = _blind_student(4)
    td = env.reset()
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = student(td.clone())["action"]
    td["lateral"] = torch.tensor([[-0.5], [0.5], [0.0], [-0.9]])
    for beta, expected in ((1.0, LateralTeacher.choice(td["lateral"])), (0.0, greedy)):
        out = MixedPolicy(student, LateralTeacher(), beta, torch.Generator().manual_seed(0))(td.clone())
        assert torch.equal(out["action"], expected) and torch.equal(out[TEACHER_ACTION_KEY],
                                                                     LateralTeacher.choice(td["lateral"]))
    env.close()
