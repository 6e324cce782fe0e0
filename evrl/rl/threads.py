"""Intra-op threads that fit the machine: the cores this process may use, less those others keep busy.

Two torch threads on a machine that something else also loads oversubscribe the cores (the eVAE pretraining
ran 7x slower so, measured on 2 cores). ``threads="auto"`` (the recipes' default) therefore counts the cores
that are idle now (from ``/proc/stat`` over a short interval, or the load average where that is missing)
among the ones this process may run on (its CPU affinity), and takes that many, at least one. Runs started at
the same moment cannot see each other: start seeds side by side with ``threads=1`` each, or as one Hydra
multirun, whose jobs take the cores their launcher gives them (:mod:`evrl.rl.sweeps`). torch's intra-op pool
and numba's (the eVAE's table kernel) get the same count.
"""
from __future__ import annotations

import contextlib
import logging
import os
import time

import torch

from evrl._numba_pool import size_numba_pool

log = logging.getLogger(__name__)


def allowed_cores() -> int:
    """The CPUs this process may run on (its affinity mask; ``os.cpu_count()`` where that is unknown)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _cpu_times() -> tuple[float, float] | None:
    try:
        with open("/proc/stat") as f:
            fields = [float(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return fields[3] + (fields[4] if len(fields) > 4 else 0.0), sum(fields)  # idle + iowait, total


def busy_cores(interval_s: float = 0.25) -> float:
    """How many cores other work keeps busy now: ``/proc/stat`` sampled over ``interval_s``, else the 1-min load."""
    a = _cpu_times()
    if a is not None:
        time.sleep(interval_s)
        b = _cpu_times()
        total = b[1] - a[1] if b is not None else 0.0
        if total > 0:
            return (1.0 - (b[0] - a[0]) / total) * (os.cpu_count() or 1)
    try:
        return os.getloadavg()[0]
    except OSError:
        return 0.0


def check_threads(threads: int | str, name: str = "threads") -> int | None:
    """``None`` for ``"auto"``, else the positive integer ``threads`` names; a ``ValueError`` naming ``name``
    for anything else (``0``, ``-1``, ``2.5``, ``"two"``)."""
    if isinstance(threads, str) and threads.strip().lower() == "auto":
        return None
    if isinstance(threads, bool) or not isinstance(threads, (int, str)) or not str(threads).strip().isdigit() \
            or int(threads) < 1:
        raise ValueError(f"{name} must be 'auto' or a positive integer, got {threads!r}.")
    return int(threads)


def choose_threads(threads: int | str = "auto") -> int:
    """``threads`` as a count: a positive integer as given, or ``"auto"``: the idle cores among the allowed ones.

    Examples:
        >>> from evrl.rl.threads import allowed_cores, choose_threads
        >>> choose_threads(3), choose_threads("2")
        (3, 2)
        >>> 1 <= choose_threads("auto") <= allowed_cores()
        True
    """
    n = check_threads(threads)
    if n is not None:
        return n
    from evrl.rl.sweeps import launcher_cores

    allowed = allowed_cores()
    given = launcher_cores()  # a job of a Hydra multirun: what its launcher gives it (evrl.rl.sweeps)
    if given is not None:
        return max(1, min(allowed, given))
    return max(1, min(allowed, allowed - int(round(busy_cores()))))


def use_threads(n: int) -> None:
    """Set torch's intra-op threads, and numba's pool to match, to ``n``."""
    torch.set_num_threads(n)
    size_numba_pool()


@contextlib.contextmanager
def at_most_threads(n: int | None):
    """Run the block with at most ``n`` intra-op threads (None: as set), then put the count back.

    Examples:
        >>> import torch
        >>> from evrl.rl.threads import at_most_threads
        >>> before = torch.get_num_threads()
        >>> with at_most_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    before = torch.get_num_threads()
    if n is not None and n < before:
        use_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            use_threads(before)


def set_threads(threads: int | str = "auto") -> int:
    """Set torch's (and numba's) intra-op threads from :func:`choose_threads`; returns the count."""
    n = choose_threads(threads)
    torch.set_num_threads(n)
    size_numba_pool()
    log.info("intra-op threads: %d (asked %r, %d cores allowed)", n, threads, allowed_cores())
    return n
