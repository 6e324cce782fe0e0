"""Recipe configs: a defaults dict at the top of a recipe, presets, and ``key=value`` command-line overrides."""
from __future__ import annotations

import ast
import copy
import importlib.util
import os
import pathlib
import types
from collections.abc import Mapping, Sequence


def _parse_value(text: str, current):
    if isinstance(current, str) or current is None and not text[:1].isdigit():
        if text.lower() in ("none", "null"):
            return None
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    if isinstance(current, bool) and isinstance(value, str):
        if value.lower() in ("true", "yes", "1"):
            return True
        if value.lower() in ("false", "no", "0"):
            return False
    return value


def parse_config(defaults: Mapping, argv: Sequence[str], presets: Mapping[str, Mapping] | None = None) -> dict:
    """``defaults`` updated by ``preset=NAME`` (applied first) and then by each ``key=value`` in ``argv``.

    Values are parsed as Python literals (``lr=3e-4``, ``courses="('poles',)"``, ``device=cpu``); an unknown
    key or preset is an error that lists the known ones.

    Examples:
        >>> parse_config({"lr": 1e-3, "seed": 0, "out": "runs"}, ["lr=3e-4", "out=x"])
        {'lr': 0.0003, 'seed': 0, 'out': 'x'}
    """
    cfg = copy.deepcopy(dict(defaults))
    presets = presets or {}
    pairs = []
    for arg in argv:
        if "=" not in arg:
            raise ValueError(f"arguments are key=value overrides; got {arg!r}. Known keys: {sorted(cfg)}.")
        key, text = arg.split("=", 1)
        pairs.append((key.strip(), text))
    for key, text in pairs:
        if key == "preset":
            if text not in presets:
                raise ValueError(f"unknown preset {text!r}; known presets: {sorted(presets)}.")
            cfg.update(presets[text])
            cfg["preset"] = text
    for key, text in pairs:
        if key == "preset":
            continue
        if key not in cfg:
            raise ValueError(f"unknown config key {key!r}; known keys: {sorted(cfg)}.")
        cfg[key] = _parse_value(text, cfg[key])
    return cfg


def start_run(cfg: Mapping):
    """Create the run directory ``cfg["out"]``, set torch's thread count and seed; return the directory."""
    import torch

    out = pathlib.Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg["threads"]))
    torch.manual_seed(int(cfg["seed"]))
    return out


def load_recipe(name: str, directory: str | os.PathLike) -> types.ModuleType:
    """Import the recipe ``{directory}/{name}.py`` as a module (recipes are scripts, not a package).

    A recipe that builds on another (``ppo_brp.py`` pretrains with ``train_evae.py``) calls
    ``load_recipe("train_evae", pathlib.Path(__file__).parent)``.
    """
    path = pathlib.Path(directory) / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(f"recipe {name!r}: no file {path}.")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
