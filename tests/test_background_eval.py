"""evrl.rl.background_eval: the worker flies the rounds that evaluate() flies here, keeps its env's state in the
order asked (and takes a checkpoint's back), gives this process's thread back while it flies, reports a failure
with the worker's own error, and exits when the process it serves is killed."""
from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical
from torchrl.modules import ProbabilisticActor

from evrl.envs import make_drone_env
from evrl.rl.background_eval import BackgroundEvaluator, InlineEvaluator, actor_weights
from evrl.rl.config import EnvConfig, RepresentationConfig
from evrl.rl.env_factory import EnvFactory

# event images with background noise: each env's noise stream advances with every step flown, so the env's state
# after a request says how many steps each course flew
FACTORY = EnvFactory(EnvConfig(control_hz=50.0, background_rate_hz=20.0), RepresentationConfig(name="eip"))
MAKE_ENV = functools.partial(FACTORY.make, "heldout", seed=7, num_envs=2, fresh_layouts=True)


def _actor() -> ProbabilisticActor:
    """A policy of the lateral offset alone, for MAKE_ENV's two courses' three headings."""
    torch.manual_seed(0)
    return ProbabilisticActor(TensorDictModule(torch.nn.Linear(1, 3), ["lateral"], ["logits"]), ["logits"],
                              spec=Categorical(3, shape=(2,)), distribution_class=torch.distributions.Categorical)


def _flat(state) -> list[torch.Tensor]:
    """The tensors of an env state (generator states included), in order."""
    if isinstance(state, torch.Tensor):
        return [state]
    if isinstance(state, dict):
        return [t for k in sorted(state) for t in _flat(state[k])]
    if isinstance(state, (list, tuple)):
        return [t for v in state for t in _flat(v)]
    return []


def _same(a, b) -> bool:
    fa, fb = _flat(a), _flat(b)
    return len(fa) == len(fb) and all(torch.equal(x, y) for x, y in zip(fa, fb))


@pytest.fixture(scope="module")
def flown():
    """Two requests (other weights, other seeds) flown in line and in the worker, and the worker itself."""
    actor = _actor()
    inline = InlineEvaluator(MAKE_ENV, actor)
    first = actor_weights(actor)
    second = {k: v + 0.5 * torch.randn_like(v) for k, v in first.items()}
    background = BackgroundEvaluator(MAKE_ENV, actor)
    requests = [(first, 2, 0, 80), (second, 2, 5, 80)]
    for evaluator in (inline, background):
        for r in requests:
            evaluator.submit(*r)
    inline_done = [inline.get(), inline.get()]
    assert inline.get() is None and all(torch.equal(v, first[k]) for k, v in actor.state_dict().items())
    yield inline, background, requests, inline_done, [background.get(), background.get()]
    background.close()
    inline.close()


def test_the_worker_flies_the_rounds_flown_here_and_its_env_state_follows_them(flown):
    inline, background, _, here, there = flown
    assert [r for r, _ in there] == [r for r, _ in here]
    assert here[0][0] != here[1][0]  # the two requests flew differently
    assert _same(there[0][1], here[0][1]) and _same(there[1][1], here[1][1])
    # the noise streams moved with the steps flown (so the comparison above could fail)
    assert not _same(here[0][1], background.initial_state) and not _same(here[1][1], here[0][1])
    assert _same(background.initial_state, inline.initial_state)


def test_a_restored_state_flies_the_next_request_again(flown):
    _, background, requests, here, _ = flown
    background.restore(here[0][1])  # as after the first request: the second flies as it did
    background.submit(*requests[1])
    result, state = background.get()
    assert result == here[1][0] and _same(state, here[1][1])


def test_this_process_gives_the_worker_a_thread_while_it_flies(flown):
    _, background, requests, _, _ = flown
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        background.submit(*requests[0])
        background.submit(*requests[1])
        assert torch.get_num_threads() == 1 and background.pending == 2
        background.get()
        assert torch.get_num_threads() == 1  # one still in flight
        background.get()
        assert torch.get_num_threads() == 2 and background.pending == 0 and background.get() is None
    finally:
        torch.set_num_threads(before)


def test_two_workers_in_flight_take_a_thread_each_and_give_them_back_in_either_order(flown):
    _, background, requests, here, _ = flown
    other = BackgroundEvaluator(MAKE_ENV, _actor())
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        for first, second in ((background, other), (other, background)):
            first.submit(*requests[0])
            assert torch.get_num_threads() == 2
            second.submit(*requests[0])
            assert torch.get_num_threads() == 1
            assert first.get()[0] == here[0][0]
            assert torch.get_num_threads() == 2  # the second still flies
            assert second.get()[0] == here[0][0]
            assert torch.get_num_threads() == 3
        other.submit(*requests[0])
        other.close()  # closed before its result was collected: its thread comes back
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_a_worker_that_fails_raises_here_with_its_error():
    evaluator = BackgroundEvaluator(functools.partial(make_drone_env, course="moon"), None)
    try:
        with pytest.raises(RuntimeError, match="the evaluation worker failed:(.|\n)*moon"):
            evaluator.initial_state
    finally:
        evaluator.close()


WORKER_OF_A_KILLED_PARENT = """
import functools, os, signal, sys, torch
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical
from torchrl.modules import ProbabilisticActor
from evrl.rl.background_eval import BackgroundEvaluator, actor_weights
from evrl.rl.config import EnvConfig, RepresentationConfig
from evrl.rl.env_factory import EnvFactory

if __name__ == "__main__":
    factory = EnvFactory(EnvConfig(control_hz=50.0, background_rate_hz=20.0), RepresentationConfig(name="eip"))
    actor = ProbabilisticActor(TensorDictModule(torch.nn.Linear(1, 3), ["lateral"], ["logits"]), ["logits"],
                               spec=Categorical(3, shape=(8,)), distribution_class=torch.distributions.Categorical)
    evaluator = BackgroundEvaluator(functools.partial(factory.make, "heldout", seed=7, num_envs=8), actor)
    evaluator.initial_state
    evaluator.submit(actor_weights(actor), 8, 0, 80)  # its result (8 envs' state) is larger than a pipe's buffer
    print(evaluator._proc.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"  # a zombie has exited
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process states from /proc")
def test_the_worker_of_a_killed_process_exits(tmp_path):
    script, out = tmp_path / "killed.py", tmp_path / "out.txt"
    script.write_text(WORKER_OF_A_KILLED_PARENT)
    with open(out, "w") as f:  # a file, not a pipe: a worker that outlives the script would hold a pipe open
        proc = subprocess.run([sys.executable, str(script)], stdout=f, stderr=subprocess.STDOUT, timeout=300)
    assert proc.returncode == -signal.SIGKILL, out.read_text()[-2000:]
    pid, deadline = int(out.read_text().split()[-1]), time.time() + 60
    while not _gone(pid) and time.time() < deadline:
        time.sleep(0.2)
    assert _gone(pid)
