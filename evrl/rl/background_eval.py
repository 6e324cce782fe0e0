"""Evaluation rounds flown by a second process, so that training goes on while a policy is evaluated.

A PPO run validates its policy every ``eval.eval_every`` rollouts: ~8,000 env steps of flying each time, a fifth of
a default run's wall time when done in line (docs/benchmarks.md). The training process alone keeps one core of two
busy for most of that time, so :class:`BackgroundEvaluator` flies the rounds in a spawned process on its own env
while training goes on, and this process gives that process's core back while a round is in flight (its intra-op
threads drop by the worker's and return when the last round in flight is collected). :class:`InlineEvaluator`
has the same interface and flies each round in this process when it is asked: :func:`make_evaluator` picks it
where there is no core to give (a process of one thread: runs side by side at ``threads=1``, a multirun's jobs)
or no process to spawn from (a joblib/loky worker), and for ``eval.background=false``.

Both fly :func:`~evrl.rl.evaluation.evaluate`'s rounds with the weights a request carries, in the order asked,
and return each result with the env's transform state after it (what a checkpoint keeps to resume exactly,
:mod:`evrl.rl.env_state`): the same numbers in either, since a greedy evaluation draws nothing from the training
process's RNG and its env is its own.

TorchRL's ``torchrl.collectors.Evaluator`` (process backend) collects its episodes with a Collector; evrl's
evaluation flies seeded rounds with finished courses parked (:func:`~evrl.rl.evaluation.evaluate`), which every
result in docs/results is, hence this small worker of its own.
"""
from __future__ import annotations

import collections
import io
import logging
import multiprocessing
import os
import queue
import traceback
from collections.abc import Callable

import torch
import torch.multiprocessing as mp

from evrl.rl.env_state import restore_transforms_state, transforms_state
from evrl.rl.evaluation import evaluate
from evrl.rl.threads import use_threads

log = logging.getLogger(__name__)

_POLL_S = 1.0  # how often a blocking wait checks that the worker is still alive


class _LentThreads:
    """The intra-op threads this process has lent to its evaluation workers with requests in flight, process-wide
    (the thread count is): the first loan records the count to come back to; every loan and return sets this
    process's threads to it less what is still lent (at least one), whichever worker returns first."""

    def __init__(self):
        self.lent, self.own = 0, 1

    def lend(self, threads: int) -> None:
        if self.lent == 0:
            self.own = torch.get_num_threads()
        self.lent += threads
        use_threads(max(1, self.own - self.lent))

    def give_back(self, threads: int) -> None:
        self.lent -= threads
        use_threads(max(1, self.own - self.lent))


_LENT = _LentThreads()


def dumps(obj) -> bytes:
    """``torch.save`` into bytes (a copy of every tensor it holds)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def loads(data: bytes):
    """:func:`dumps`'s object back."""
    return torch.load(io.BytesIO(data), weights_only=False)


def actor_weights(actor: torch.nn.Module) -> dict:
    """A copy of the policy's weights, which a request carries (the module keeps training meanwhile)."""
    return {k: v.detach().clone() for k, v in actor.state_dict().items()}


class InlineEvaluator:
    """Flies each request at once, in this process (the interface of :class:`BackgroundEvaluator`).

    Args:
        make_env: ``() -> env``, the env the rounds fly.
        actor: the policy; a request's weights are loaded into it for the round, then its own put back.
    """

    def __init__(self, make_env: Callable, actor: torch.nn.Module):
        self.env, self.actor = make_env(), actor
        self.initial_state = transforms_state(self.env)
        self._done = collections.deque()

    @property
    def pending(self) -> int:
        """Requests whose results were not collected yet."""
        return len(self._done)

    def restore(self, state: list) -> None:
        """Put a checkpoint's env state back (before the requests that follow)."""
        restore_transforms_state(self.env, state)

    def submit(self, weights: dict, episodes: int, seed: int, max_steps: int | None = None) -> None:
        """Fly :func:`~evrl.rl.evaluation.evaluate`'s rounds with ``weights``; the result waits for :meth:`get`."""
        own = actor_weights(self.actor)
        self.actor.load_state_dict(weights)
        try:
            result = evaluate(self.env, self.actor, episodes, seed, max_steps)
        finally:
            self.actor.load_state_dict(own)
        self._done.append((result, transforms_state(self.env)))

    def get(self, block: bool = True) -> tuple[dict, list] | None:
        """The oldest uncollected ``(result, env state after it)``; None when there is none."""
        return self._done.popleft() if self._done else None

    def close(self) -> None:
        self.env.close()


def _next_request(requests, parent: int):
    """The next request; None when told to stop or when the process that asked is gone (killed, say)."""
    while True:
        try:
            return requests.get(timeout=_POLL_S)
        except queue.Empty:
            if os.getppid() != parent:
                return None


def _serve(make_env: Callable, actor_bytes: bytes, threads: int, requests, results, parent: int) -> None:
    """The worker: build the env and the policy, then fly requests in order until a ``None``."""
    try:
        use_threads(threads)
        inline = InlineEvaluator(make_env, loads(actor_bytes))
        results.put(("ready", dumps(inline.initial_state)))
        while (request := _next_request(requests, parent)) is not None:
            kind, payload = request
            if kind == "restore":
                inline.restore(loads(payload))
                continue
            inline.submit(**loads(payload))
            results.put(("result", dumps(inline.get())))
        inline.close()
        # stopped, or the parent is gone: exit without waiting to hand over results no one will read (a pipe's
        # buffer holds less than an env state, and this process holds the pipe's reading end too, so the wait
        # would be for ever)
        results.cancel_join_thread()
    except BaseException:  # the parent raises it, with this traceback
        results.put(("error", traceback.format_exc()))


def make_evaluator(make_env: Callable, actor: torch.nn.Module, background: bool = True, what: str = "validations"):
    """A :class:`BackgroundEvaluator` when ``background`` and this process has a core to give it (two or more
    intra-op threads) and can spawn one; else an :class:`InlineEvaluator`. ``what`` names its rounds in the log."""
    method = multiprocessing.get_start_method(allow_none=True)
    why = ("eval.background=false" if not background
           else "this process runs one intra-op thread, no core to share" if torch.get_num_threads() < 2
           else f"this process's start method {method!r} (a joblib worker?) cannot spawn a worker"
           if method not in (None, "fork", "spawn", "forkserver") else None)
    if why:
        log.info("%s: flown in this process (%s)", what, why)
        return InlineEvaluator(make_env, actor)
    log.info("%s: flown in a process of their own, beside this one", what)
    return BackgroundEvaluator(make_env, actor)


class BackgroundEvaluator:
    """Flies requests in a spawned worker process, in the order asked, while this process goes on.

    While a request is in flight this process runs with ``threads`` fewer intra-op threads (at least one), the
    worker's (with several workers in flight, theirs together): two processes spinning threads over the same cores
    slow both several-fold (docs/design.md).

    Args:
        make_env: a picklable ``() -> env`` (e.g. ``functools.partial(EnvFactory.make, "heldout", ...)``),
            built in the worker.
        actor: the policy module, copied into the worker once; each request carries its weights.
        threads: the worker's intra-op threads.

    Examples:
        >>> import functools, torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor
        >>> from evrl.envs import make_drone_env
        >>> from evrl.rl.background_eval import BackgroundEvaluator, actor_weights
        >>> from evrl.rl.evaluation import evaluate
        >>> make_env = functools.partial(make_drone_env, course="poles", num_envs=2, control_hz=50)
        >>> env = make_env()
        >>> actor = ProbabilisticActor(TensorDictModule(torch.nn.Linear(1, 3), ["lateral"], ["logits"]), ["logits"],
        ...                            spec=env.action_spec, distribution_class=torch.distributions.Categorical)
        >>> evaluator = BackgroundEvaluator(make_env, actor)
        >>> evaluator.submit(actor_weights(actor), episodes=2, seed=0, max_steps=100)  # it flies; we go on
        >>> result, env_state = evaluator.get()  # waits for it
        >>> evaluator.close()
        >>> result == evaluate(env, actor, 2, 0, max_steps=100)  # the same rounds flown here
        True
    """

    def __init__(self, make_env: Callable, actor: torch.nn.Module, threads: int = 1):
        ctx = mp.get_context("spawn")  # a forked MuJoCo renderer is not safe
        self._requests, self._results = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(target=_serve, args=(make_env, dumps(actor), threads, self._requests, self._results,
                                                      os.getpid()),
                                 daemon=True, name="evrl-evaluator")
        self._proc.start()
        self.threads, self.pending = threads, 0
        self._initial = None  # the worker's first message: its env's state as built

    def _receive(self, block: bool):
        """The worker's next message (None if ``block`` is false and none is there); raises on its failure."""
        while True:
            try:
                kind, data = self._results.get(timeout=_POLL_S) if block else self._results.get_nowait()
            except queue.Empty:
                if not self._proc.is_alive():
                    raise RuntimeError(f"the evaluation worker (pid {self._proc.pid}) died with exit code "
                                       f"{self._proc.exitcode} before answering") from None
                if not block:
                    return None
                continue
            if kind == "error":
                raise RuntimeError(f"the evaluation worker failed:\n{data}")
            return kind, data

    @property
    def initial_state(self) -> list:
        """The worker env's transform state before any request (waits for the worker to be built)."""
        if self._initial is None:
            _, data = self._receive(block=True)  # "ready", the first message
            self._initial = loads(data)
        return self._initial

    def restore(self, state: list) -> None:
        """Put a checkpoint's env state back in the worker (before the requests that follow)."""
        self._requests.put(("restore", dumps(state)))

    def submit(self, weights: dict, episodes: int, seed: int, max_steps: int | None = None) -> None:
        """Fly :func:`~evrl.rl.evaluation.evaluate`'s rounds with ``weights`` in the worker (:meth:`get` collects
        the result)."""
        self._requests.put(("evaluate", dumps({"weights": weights, "episodes": episodes, "seed": seed,
                                                "max_steps": max_steps})))
        if self.pending == 0:  # the worker takes its core: this process gives it up until the rounds are collected
            _LENT.lend(self.threads)
        self.pending += 1

    def get(self, block: bool = True) -> tuple[dict, list] | None:
        """The oldest uncollected ``(result, env state after it)``: waits for it if ``block``; None when none is
        ready (or none was asked)."""
        if self.pending == 0:
            return None
        if self._initial is None:  # the worker's first message, its env as built, comes before any result
            first = self._receive(block)
            if first is None:
                return None
            self._initial = loads(first[1])
        message = self._receive(block)
        if message is None:
            return None
        self.pending -= 1
        if self.pending == 0:
            _LENT.give_back(self.threads)
        return loads(message[1])

    def close(self) -> None:
        """Stop the worker (after the requests already asked; this process takes back the thread of any whose
        result was not collected)."""
        if self.pending:
            _LENT.give_back(self.threads)
            self.pending = 0
        if self._proc.is_alive():
            self._requests.put(None)
            self._proc.join(timeout=30)
        if self._proc.is_alive():
            log.warning("the evaluation worker did not stop in 30 s: terminating it")
            self._proc.terminate()
            self._proc.join()
