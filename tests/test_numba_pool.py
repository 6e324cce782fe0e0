"""evrl._numba_pool: serial twins of parallel kernels keep their own disk-cache entries; the pool follows torch."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

# A module with one parallel kernel and its twin; each call reports which pool threads ran its iterations.
KERNELS = textwrap.dedent('''
    import numpy as np
    from numba import get_thread_id, njit, prange

    from evrl._numba_pool import serial_twin


    @njit(parallel=True, cache=True)
    def spread(n):
        ids = np.zeros(n, dtype=np.int64)
        for i in prange(n):
            ids[i] = get_thread_id()
        return ids


    spread_serial = serial_twin(spread)


    @njit(parallel=True, cache=True)
    def gather(n):  # one body orchestrating a kernel: its twin calls the kernel's twin
        return spread(n)


    gather_serial = serial_twin(gather, {"spread": spread_serial})
''')

# Compile in the order given (the first compile is the one a shared cache entry would keep), then report how many
# threads each kernel's iterations ran on.
RUN = textwrap.dedent('''
    import sys
    import numba
    numba.set_num_threads(2)
    import kernels
    order = sys.argv[1].split(",")
    for name in order:
        getattr(kernels, name)(1000)
    print({name: len(set(getattr(kernels, name)(1000).tolist())) for name in order})
''')


def _run(tmp_path, order: str) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "NUMBA_NUM_THREADS": "2",
           "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", RUN, order], capture_output=True, text=True, env=env, cwd=tmp_path,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return eval(proc.stdout.strip().splitlines()[-1])  # a dict literal printed by RUN


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="a parallel region needs 2 threads to show")
def test_serial_twin_and_parallel_kernel_keep_apart_across_cached_runs(tmp_path):
    (tmp_path / "kernels.py").write_text(KERNELS)
    # the twin compiles (and is cached) first; then, from the cache, the parallel kernel must still be parallel
    first = _run(tmp_path, "spread_serial,spread")
    cached = _run(tmp_path, "spread,spread_serial")
    assert first == cached == {"spread_serial": 1, "spread": 2}
    index = sorted(p.name.split("-")[0] for p in (tmp_path / "cache").rglob("*.nbi"))
    assert index == ["kernels.spread", "kernels.spread_serial"]  # one cache entry each


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="a parallel region needs 2 threads to show")
def test_serial_twin_of_an_orchestrating_body_calls_the_substituted_kernels(tmp_path):
    (tmp_path / "kernels.py").write_text(KERNELS)
    assert _run(tmp_path, "gather_serial,gather") == {"gather_serial": 1, "gather": 2}


def test_serial_twin_computes_what_the_kernel_computes():
    import numpy as np

    from evrl.transforms import simulator_kernels as sk

    rng = np.random.default_rng(0)
    log_i, ref = (rng.normal(size=(3, 500)).astype(np.float32) for _ in range(2))
    c = np.full(500, 0.2, np.float32)
    th = np.stack([c, c, 1 / c, -1 / c])
    outs = []
    for kernel in (sk._count, sk._count_serial):
        counts = np.zeros((3, 500), np.int32)
        per_env = kernel(log_i, ref, th, np.zeros(3, np.float32), np.float32(1e-6), counts)
        outs.append((per_env, counts))
    assert sk._count_serial.py_func.__qualname__ == "_count_serial"
    assert np.abs(outs[0][1]).sum() > 0
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a, b)
