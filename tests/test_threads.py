"""evrl.rl.threads: 'auto' counts idle cores among the allowed ones; counts are checked; torch and numba follow."""
from __future__ import annotations

import threading
import time

import pytest
import torch

from evrl.rl import threads as th


@pytest.mark.parametrize("value, expected", [(1, 1), ("3", 3), (" 2 ", 2), ("auto", None), ("AUTO", None)])
def test_check_threads_accepts_counts_and_auto(value, expected):
    assert th.check_threads(value) == expected


@pytest.mark.parametrize("value", [0, -1, "0", 2.5, "two", True, None, "1.5"])
def test_check_threads_refuses_the_rest_naming_the_argument(value):
    with pytest.raises(ValueError, match="my.threads must be 'auto' or a positive integer"):
        th.check_threads(value, "my.threads")


def test_auto_leaves_out_a_core_that_other_work_keeps_busy():
    allowed = th.allowed_cores()
    if allowed < 2:
        pytest.skip(f"needs 2 allowed cores to see one taken, this process has {allowed}")
    idle = th.choose_threads("auto")
    stop = time.perf_counter() + 3.0
    spinner = threading.Thread(target=lambda: [None for _ in iter(lambda: time.perf_counter() > stop, True)])
    spinner.start()  # one busy core (a Python loop holds the GIL: one core at most)
    time.sleep(0.3)
    try:
        busy = th.choose_threads("auto")
    finally:
        spinner.join()
    assert 1 <= busy < allowed and busy <= idle


def test_set_threads_sets_torch_and_numba():
    import numba

    before = torch.get_num_threads()
    try:
        assert th.set_threads(1) == 1
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
