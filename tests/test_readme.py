"""The README's Python example runs as written."""
from __future__ import annotations

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no python example"
    for block in blocks:
        exec(compile(block, str(README), "exec"), {"__name__": "readme"})


def test_readme_is_a_users_page():
    """At most 10 KB: what evrl is, how to install and test it, the main job, the recipes; the rest is in docs/."""
    assert len(README.read_bytes()) <= 10 * 1024
    text = README.read_text()
    for recipe in ("ppo_brp.py", "distill.py", "ceiling.py", "compare_representations.py", "robustness.py"):
        assert recipe in text, recipe
