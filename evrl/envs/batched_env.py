"""DroneBatchEnv: several drone courses as one batched TorchRL ``EnvBase`` (one TensorDict per step for all)."""
from __future__ import annotations

import copy

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator  # the seed chain SerialEnv gives its envs (no public alias in 0.14)
from torchrl.envs import EnvBase

from evrl.envs.drone import DroneObstacleEnv
from evrl.envs.torchrl_env import drone_specs, info_tensors


class DroneBatchEnv(EnvBase):
    """``num_envs`` drone courses stepped together, with ``batch_size=[num_envs]``.

    It computes what ``SerialEnv(num_envs, lambda: DroneTorchEnv(**kwargs))`` computes, seed for seed (the courses
    are seeded along TorchRL's seed chain, as ``SerialEnv.set_seed`` seeds its envs), without its per-env
    bookkeeping: ``SerialEnv`` builds, copies and stacks one TensorDict per course and step (about a millisecond
    per course-step on the 2-core machine, a quarter of a PPO step), this env steps the MuJoCo courses in a loop
    over courses and writes one batched TensorDict. Partial resets (``"_reset"``, shape ``[num_envs, 1]``) reset
    only the courses they mark.

    :meth:`hold` parks courses whose flight no longer matters (an evaluation's episode that is over while the
    others fly on): they are neither simulated nor rendered until their next reset.

    Args:
        num_envs: courses stepped together (>= 1).
        device: where the TensorDicts live.
        **kwargs: passed to every :class:`~evrl.envs.drone.DroneObstacleEnv` (course, variant, lane, ...).

    Examples:
        >>> from evrl.envs import DroneBatchEnv
        >>> env = DroneBatchEnv(2, course="poles", camera_size=32)
        >>> td = env.rollout(3)
        >>> td["next", "pixels"].shape, td["next", "time"][:, -1, 0].tolist()
        (torch.Size([2, 3, 32, 32, 3]), [0.015, 0.015])
    """

    def __init__(self, num_envs: int, device: str | torch.device = "cpu", **kwargs):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}.")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.gym_envs = [DroneObstacleEnv(**kwargs) for _ in range(num_envs)]
        obs, action, reward, done = drone_specs(self.gym_envs[0], device)
        shape = self.batch_size
        self.observation_spec = obs.expand(shape)
        self.action_spec = action.expand(*shape, *action.shape)
        self.reward_spec = reward.expand(*shape, *reward.shape)
        self.done_spec = done.expand(shape)
        self._next_seeds: list[int | None] = [None] * num_envs
        self._last: list[tuple[dict, dict]] = [None] * num_envs  # each course's latest observation and info
        self._held = np.zeros(num_envs, dtype=bool)  # courses parked by hold(), released by their reset
        self.is_closed = False  # EnvBase starts 'closed' (a batched env's workers not started); this one is open

    def _batch(self) -> TensorDict:
        obs, info = zip(*self._last)
        dev = self.device
        pixels = {"pixels": torch.from_numpy(np.stack([o["pixels"] for o in obs]))} if "pixels" in obs[0] else {}
        return TensorDict(
            **pixels,
            time=torch.from_numpy(np.stack([o["time"] for o in obs])),
            lateral=torch.from_numpy(np.stack([o["lateral"] for o in obs])),
            **info_tensors(info, obs, tuple(self.batch_size)),
            batch_size=self.batch_size,
        ).to(dev)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(n).tolist()
        for i, g in enumerate(self.gym_envs):
            if mask is None or mask[i] or self._last[i] is None:
                seed, self._next_seeds[i] = self._next_seeds[i], None
                self._last[i] = g.reset(seed=seed)
                self._held[i] = False
        out = self._batch()
        flags = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        out.update({"done": flags, "terminated": flags.clone(), "truncated": flags.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").cpu().numpy()
        n = len(self.gym_envs)
        reward = np.empty((n, 1), dtype=np.float32)
        flags = np.empty((2, n, 1), dtype=bool)
        for i, g in enumerate(self.gym_envs):
            if self._held[i]:  # parked: the same view a step later, no reward, never done (no auto-reset)
                obs, info = self._last[i]
                obs = {**obs, "time": obs["time"] + 1.0 / g.control_hz}
                reward[i, 0], flags[:, i, 0] = 0.0, False
            else:
                obs, reward[i, 0], flags[0, i, 0], flags[1, i, 0], info = g.step(actions[i])
            self._last[i] = (obs, info)
        out = self._batch()
        terminated, truncated = torch.from_numpy(flags).to(self.device).unbind(0)
        out.update({"reward": torch.from_numpy(reward).to(self.device), "terminated": terminated,
                    "truncated": truncated, "done": terminated | truncated})
        return out

    def hold(self, mask) -> None:
        """Park the courses ``mask`` (``[num_envs]`` bools) marks until their next reset: a parked course is not
        simulated or rendered; each step returns its last view (its time advanced by one control period, as a
        camera watching a still scene: no events), reward 0 and not done. An evaluation parks the courses whose
        episode it has kept and saves their steps; courses not marked are untouched (already parked ones stay).

        Examples:
            >>> import torch
            >>> from evrl.envs import DroneBatchEnv
            >>> env = DroneBatchEnv(2, course="poles", camera_size=16)
            >>> td = env.reset()
            >>> env.hold(torch.tensor([True, False]))
            >>> td = env.step(td.set("action", torch.ones(2, dtype=torch.int64)))["next"]
            >>> td["distance"].flatten().tolist()[0], td["time"].flatten().tolist()
            (0.0, [0.005, 0.005])
        """
        mask = torch.as_tensor(mask, dtype=torch.bool).reshape(-1).numpy()
        if mask.shape != self._held.shape:
            raise ValueError(f"mask must hold one bool per course ({self._held.size}), got shape {mask.shape}.")
        self._held |= mask

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed the courses' next resets along TorchRL's seed chain (course 0: ``seed``); returns the next seed."""
        for i in range(len(self.gym_envs)):
            self._next_seeds[i] = seed
            if seed is not None and not static_seed:
                seed = seed_generator(seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    def get_state(self) -> dict:
        """Everything a mid-episode batch needs to continue exactly (a resumed run's envs): each course's
        :meth:`~evrl.envs.drone.DroneObstacleEnv.get_state`, its latest observation (a partial reset returns the
        others' as they are) and the seeds of pending resets. :meth:`set_state` restores it."""
        return {"courses": [g.get_state() for g in self.gym_envs], "last": copy.deepcopy(self._last),
                "next_seeds": list(self._next_seeds)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` (of a batch built with the same arguments and ``num_envs``)."""
        if len(state["courses"]) != len(self.gym_envs):
            raise ValueError(f"state holds {len(state['courses'])} courses, this DroneBatchEnv has "
                             f"{len(self.gym_envs)}.")
        for g, s in zip(self.gym_envs, state["courses"]):
            g.set_state(s)
        self._last, self._next_seeds = copy.deepcopy(state["last"]), list(state["next_seeds"])

    def render(self):
        """The third-person views of the courses, stacked (needs ``render_mode="rgb_array"``)."""
        return np.stack([g.render() for g in self.gym_envs])

    def close(self, *, raise_if_closed: bool = True):
        for g in self.gym_envs:
            g.close()
        super().close(raise_if_closed=raise_if_closed)
