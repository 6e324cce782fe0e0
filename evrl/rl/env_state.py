"""The mid-episode state of a run's training envs, so that a resumed run continues exactly where it stopped.

A TorchRL collector holds its envs in the middle of episodes: the drones' positions, the layouts and the RNGs of
the MuJoCo courses, each transform's per-env state (the simulator's reference intensities, a CatFrames history,
dead-pixel masks, noise streams) and the collector's current TensorDict. :func:`collector_state` captures them
(into a checkpoint), :func:`restore_collector_state` puts them back into a freshly built collector.
"""
from __future__ import annotations

import copy

import torch
from torchrl.envs import SerialEnv, TransformedEnv

from evrl.envs import DroneBatchEnv, DroneObstacleEnv


def _base(env):
    return env.base_env if isinstance(env, TransformedEnv) else env


def _drone_envs(env) -> list[DroneObstacleEnv]:
    """The MuJoCo courses under ``env`` (a DroneTorchEnv or a SerialEnv of DroneTorchEnvs; a DroneBatchEnv's
    state is its own :meth:`~evrl.envs.DroneBatchEnv.get_state`)."""
    base = _base(env)
    if isinstance(base, SerialEnv):
        return [_base(e).gym_env for e in base._envs]
    return [base.gym_env]


def _capture(value):
    """A copy of a transform attribute that holds state (generators by their state)."""
    if isinstance(value, torch.Generator):
        return ("generator", value.get_state())
    if isinstance(value, list) and value and all(isinstance(v, torch.Generator) for v in value):
        return ("generators", [v.get_state() for v in value])
    return ("value", copy.deepcopy(value))


def _restore(current, saved):
    kind, data = saved
    if kind == "generator":
        current.set_state(data)
        return current
    if kind == "generators":
        gens = [torch.Generator() for _ in data]
        for g, s in zip(gens, data):
            g.set_state(s)
        return gens
    return data


# the transform attributes that are state, not configuration (the rest is rebuilt from the config)
_STATE_ATTRS = ("_state", "_last", "_generator", "_sensor", "dead", "_streams")


def _transforms(env) -> list:
    return list(env.transform) if isinstance(env, TransformedEnv) else []  # an env without transforms: none


def transforms_state(env) -> list[dict]:
    """Each transform's state attributes and buffers (its configuration is rebuilt from the run's config); ``[]``
    for an env without transforms."""
    states = []
    for t in _transforms(env):
        state = {k: _capture(v) for k, v in vars(t).items() if k in _STATE_ATTRS}
        # a lazy buffer not yet materialised (CatFrames' before its first reset) holds no state
        state["buffers"] = {k: v.clone() for k, v in t._buffers.items()
                            if v is not None and not isinstance(v, torch.nn.parameter.UninitializedBuffer)}
        states.append(state)
    return states


def restore_transforms_state(env, states: list[dict]) -> None:
    """Put :func:`transforms_state`'s capture back into an env built with the same config."""
    transforms = _transforms(env)
    if len(states) != len(transforms):
        raise ValueError(f"the checkpoint holds {len(states)} transform states, the env has {len(transforms)}.")
    for t, saved in zip(transforms, states):
        for k, v in saved.items():
            if k == "buffers":
                for name, buf in v.items():
                    setattr(t, name, buf.clone())
            else:
                setattr(t, k, _restore(getattr(t, k, None), v))


def collector_state(collector) -> dict:
    """The training envs' and the collector's current state (see the module docstring)."""
    env = collector.env
    state = {"carrier": collector._carrier.clone(), "transforms": transforms_state(env)}
    if isinstance(_base(env), DroneBatchEnv):  # its courses, latest observations and pending seeds
        state["batch_env"] = _base(env).get_state()
    else:
        state["drones"] = [d.get_state() for d in _drone_envs(env)]
    return state


def restore_collector_state(collector, state: dict) -> None:
    """Put :func:`collector_state`'s capture back into a collector built with the same config."""
    env = collector.env
    restore_transforms_state(env, state["transforms"])
    base = _base(env)
    if isinstance(base, DroneBatchEnv):
        if "batch_env" not in state:
            raise ValueError("the checkpoint's envs were not a DroneBatchEnv (it holds no 'batch_env' state): "
                             "resume it with the evrl version that wrote it.")
        base.set_state(state["batch_env"])
    else:
        drones = _drone_envs(env)
        if len(drones) != len(state["drones"]):
            raise ValueError(f"the checkpoint holds {len(state['drones'])} env states, the collector has "
                             f"{len(drones)} envs.")
        for d, s in zip(drones, state["drones"]):
            d.set_state(s)
    collector._carrier = state["carrier"].clone()
