"""Suite-wide setup: headless MuJoCo, and the schedule of ``python -m pytest -n 2`` (two workers, one per core)."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

# the recipe tests that share the module-scoped trained eVAE and PPO run (tests/test_recipes.py's fixtures) run on
# one worker, so each fixture is built once
_SHARED_RUNS = ("evae_run", "ppo_run")

if os.environ.get("PYTEST_XDIST_WORKER"):
    import torch

    # two workers on two cores: one intra-op thread each (two threads per process on shared cores oversubscribe)
    torch.set_num_threads(1)


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config, items):
    """Group the tests of the shared runs (``--dist loadgroup``) and schedule the long ones first, so the two
    workers finish together; the order within each class of test is kept."""
    def rank(item) -> int:
        if any(name in item.fixturenames for name in _SHARED_RUNS):
            item.add_marker(pytest.mark.xdist_group("shared_runs"))
            return 0
        return 1 if item.get_closest_marker("slow") else 2

    items.sort(key=rank)
