"""DroneTorchEnv: the drone obstacle course as a native TorchRL ``EnvBase``."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from evrl.envs.drone import DroneObstacleEnv

INFO_KEYS = ("distance", "success", "collision", "hit_obstacle", "hit_kind")
PRIVILEGED_KEY = "privileged"  # what only experts, critics and evaluations read (DroneObstacleEnv's docstring)


def privileged_spec(gym_env: DroneObstacleEnv, device: str | torch.device = "cpu") -> Composite:
    """The ``"privileged"`` entry's spec (unbatched) of a course built with ``privileged=True``."""
    k = gym_env.max_parts
    return Composite(
        obstacles=Unbounded(shape=(k, 4), dtype=torch.float32, device=device),
        mask=Binary(n=k, shape=(k,), dtype=torch.bool, device=device),
        seen=Binary(n=k, shape=(k,), dtype=torch.bool, device=device),
        lane=Unbounded(shape=(3,), dtype=torch.float32, device=device),
        position=Unbounded(shape=(2,), dtype=torch.float64, device=device),
        device=device,
    )


def info_tensors(infos, obs, batch: tuple[int, ...] = ()) -> dict:
    """The TensorDict entries of courses' ``info`` dicts (and their privileged observations, where present),
    stacked along ``batch`` (``()`` for one course, ``(n,)`` for ``n`` of them)."""
    one = not batch
    infos, obs = ([infos], [obs]) if one else (infos, obs)

    def col(key, dtype):
        return torch.from_numpy(np.array([[i[key]] for i in infos], dtype=dtype).reshape(*batch, 1))

    out = {"distance": col("distance", np.float64), "success": col("success", bool),
           "collision": col("collision", bool), "hit_obstacle": col("hit_obstacle", np.int64),
           "hit_kind": col("hit_kind", np.int64)}
    if PRIVILEGED_KEY in obs[0]:
        stacked = {k: np.stack([o[PRIVILEGED_KEY][k] for o in obs]) for k in obs[0][PRIVILEGED_KEY]}
        out[PRIVILEGED_KEY] = TensorDict({k: torch.from_numpy(v[0] if one else v) for k, v in stacked.items()},
                                         batch_size=batch)
    return out


def drone_specs(gym_env: DroneObstacleEnv, device: str | torch.device = "cpu"
                ) -> tuple[Composite, Categorical | Bounded, Unbounded, Composite]:
    """One course's observation, action, reward and done specs (unbatched), as :class:`DroneTorchEnv` has them."""
    space = gym_env.observation_space
    pixels = {"pixels": Bounded(0, 255, shape=space["pixels"].shape, dtype=torch.uint8, device=device)} \
        if "pixels" in space.spaces else {}  # a course built with camera=False has no image
    observation = Composite(
        **pixels,
        time=Unbounded(shape=(1,), dtype=torch.float64, device=device),
        lateral=Unbounded(shape=(1,), dtype=torch.float32, device=device),
        distance=Unbounded(shape=(1,), dtype=torch.float64, device=device),
        success=Binary(n=1, shape=(1,), dtype=torch.bool, device=device),
        collision=Binary(n=1, shape=(1,), dtype=torch.bool, device=device),
        hit_obstacle=Unbounded(shape=(1,), dtype=torch.int64, device=device),
        hit_kind=Unbounded(shape=(1,), dtype=torch.int64, device=device),
        device=device,
    )
    if gym_env.privileged:
        observation[PRIVILEGED_KEY] = privileged_spec(gym_env, device)
    if gym_env.action_type == "discrete":
        action = Categorical(3, shape=(), dtype=torch.int64, device=device)
    else:
        action = Bounded(-1.0, 1.0, shape=(1,), dtype=torch.float32, device=device)
    reward = Unbounded(shape=(1,), dtype=torch.float32, device=device)
    done = Composite(
        {k: Binary(n=1, shape=(1,), dtype=torch.bool, device=device) for k in ("done", "terminated", "truncated")},
        device=device,
    )
    return observation, action, reward, done


class DroneTorchEnv(EnvBase):
    """A native TorchRL env around :class:`~evrl.envs.drone.DroneObstacleEnv` (same arguments).

    Observations: ``"pixels"`` (uint8), ``"time"`` (float64 ``[1]``, simulated seconds), ``"lateral"``
    (float32 ``[1]``, offset from the lane centre in half lane widths); per step also the
    episode's ``"distance"`` (m), ``"success"``, ``"collision"`` and what it hit (``"hit_obstacle"``,
    ``"hit_kind"``), and with ``privileged=True`` the ``"privileged"`` entry. Writing TensorDicts directly costs about
    a tenth of a millisecond per step, against about one for ``GymWrapper`` (its info reader and spec
    conversions), which matters over half a million PPO steps. Compose it with
    :class:`evrl.transforms.EventSimulator`; batch it with :class:`~evrl.envs.DroneBatchEnv` (the same courses in one
    batched step) or ``SerialEnv`` / ``ParallelEnv``.

    Examples:
        >>> from torchrl.envs import Compose, ExcludeTransform, TransformedEnv
        >>> from evrl.envs import make_drone_env
        >>> from evrl.transforms import EventSimulator, EventsToFrame
        >>> env = TransformedEnv(make_drone_env(course="poles", camera_size=32),
        ...                      Compose(EventSimulator(0.2), EventsToFrame("count"), ExcludeTransform("events")))
        >>> td = env.rollout(3)
        >>> td["next", "event_frame"].shape, td["next", "distance"].shape, td["next", "time"][-1].item()
        (torch.Size([3, 2, 32, 32]), torch.Size([3, 1]), 0.015)
    """

    def __init__(self, device: str | torch.device = "cpu", **kwargs):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.gym_env = DroneObstacleEnv(**kwargs)
        (self.observation_spec, self.action_spec, self.reward_spec,
         self.done_spec) = drone_specs(self.gym_env, device)
        self._next_seed: int | None = None
        self.is_closed = False  # EnvBase starts 'closed' until a batched env's workers start; this one is open

    def _obs_td(self, obs: dict, info: dict) -> TensorDict:
        dev = self.device
        pixels = {"pixels": torch.from_numpy(np.ascontiguousarray(obs["pixels"])).to(dev)} if "pixels" in obs else {}
        return TensorDict(
            **pixels,
            time=torch.from_numpy(obs["time"]).to(dev),
            lateral=torch.from_numpy(obs["lateral"]).to(dev),
            **info_tensors(info, obs),
        ).to(dev)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed, self._next_seed = self._next_seed, None
        obs, info = self.gym_env.reset(seed=seed)
        out = self._obs_td(obs, info)
        out.set("done", torch.zeros(1, dtype=torch.bool, device=self.device))
        out.set("terminated", torch.zeros(1, dtype=torch.bool, device=self.device))
        out.set("truncated", torch.zeros(1, dtype=torch.bool, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").cpu().numpy()
        obs, reward, terminated, truncated, info = self.gym_env.step(action)
        out = self._obs_td(obs, info)
        out.set("reward", torch.tensor([reward], dtype=torch.float32, device=self.device))
        out.set("terminated", torch.tensor([terminated], device=self.device))
        out.set("truncated", torch.tensor([truncated], device=self.device))
        out.set("done", torch.tensor([terminated or truncated], device=self.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = seed  # the next reset draws its start position from this seed

    def render(self):
        """The third-person view (needs ``render_mode="rgb_array"``)."""
        return self.gym_env.render()

    def close(self, *, raise_if_closed: bool = True):
        self.gym_env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_drone_env(device: str | torch.device = "cpu", num_envs: int | None = None, **kwargs) -> EnvBase:
    """A TorchRL drone env; kwargs go to :class:`~evrl.envs.drone.DroneObstacleEnv` (course, variant, lane...).

    ``num_envs=None`` gives one course (:class:`DroneTorchEnv`, ``batch_size=[]``), an int that many courses in one
    batched env (:class:`~evrl.envs.DroneBatchEnv`, ``batch_size=[num_envs]``).
    """
    if num_envs is None:
        return DroneTorchEnv(device=device, **kwargs)
    from evrl.envs.batched_env import DroneBatchEnv  # it builds on this module's specs
    return DroneBatchEnv(num_envs, device=device, **kwargs)
