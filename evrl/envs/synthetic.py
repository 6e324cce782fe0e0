"""MovingBarEnv: a tiny TorchRL camera env (a bright bar sweeping a dark field) with simulated time."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class MovingBarEnv(EnvBase):
    """A camera looking at a vertical bright bar that moves one step to the right (wrapping) per env step.

    Observations are ``"pixels"`` (uint8 ``[H, W, 3]``) and ``"time"`` (simulated seconds, float64 ``[1]``);
    the action (``0``: stay, ``1``: move by ``speed_px``, ``2``: move by ``2 * speed_px``) sets the bar's
    motion, the reward is 0, and the episode ends after ``episode_steps`` steps. It exists to exercise the
    event transforms inside real TorchRL envs without a renderer.

    Args:
        height, width: image size in pixels.
        control_hz: steps per simulated second.
        episode_steps: steps before ``done``.
        bar_width: width of the bar in pixels.
        speed_px: bar displacement per step for action 1.
        background, foreground: the two intensities (uint8).

    Examples:
        >>> from evrl.envs import MovingBarEnv
        >>> env = MovingBarEnv(height=8, width=8, episode_steps=3)
        >>> td = env.rollout(5)
        >>> td.batch_size, td["next", "time"][-1].item()
        (torch.Size([3]), 0.015)
    """

    def __init__(self, height: int = 16, width: int = 16, control_hz: float = 200.0, episode_steps: int = 50,
                 bar_width: int = 2, speed_px: int = 1, background: int = 30, foreground: int = 220,
                 seed: int | None = None):
        super().__init__(batch_size=torch.Size([]))
        if height < 1 or width < 1 or episode_steps < 1 or control_hz <= 0:
            raise ValueError(f"need positive height, width, episode_steps and control_hz; got {height}, {width}, "
                             f"{episode_steps}, {control_hz}.")
        self.height, self.width = height, width
        self.dt = 1.0 / control_hz
        self.episode_steps = episode_steps
        self.bar_width, self.speed_px = bar_width, speed_px
        self.background, self.foreground = background, foreground
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(height, width, 3), dtype=torch.uint8),
            time=Unbounded(shape=(1,), dtype=torch.float64),
        )
        self.action_spec = Categorical(3)
        self.reward_spec = Unbounded(shape=(1,))
        self._rng = torch.Generator()
        self._pos = 0
        self._step_count = 0
        self._t = 0.0
        if seed is not None:
            self.set_seed(seed)

    def _render(self) -> torch.Tensor:
        cols = (torch.arange(self.width) - self._pos) % self.width < self.bar_width
        img = torch.full((self.height, self.width), self.background, dtype=torch.uint8)
        img[:, cols] = self.foreground
        return img[..., None].expand(self.height, self.width, 3).clone()

    def _obs(self) -> TensorDict:
        return TensorDict(pixels=self._render(), time=torch.tensor([self._t], dtype=torch.float64))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._pos = int(torch.randint(self.width, (1,), generator=self._rng))
        self._step_count, self._t = 0, 0.0
        out = self._obs()
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = int(tensordict.get("action"))
        self._pos = (self._pos + action * self.speed_px) % self.width
        self._step_count += 1
        self._t = self._step_count * self.dt
        done = self._step_count >= self.episode_steps
        out = self._obs()
        out.set("reward", torch.zeros(1))
        out.set("done", torch.tensor([done]))
        out.set("terminated", torch.tensor([done]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng.manual_seed(0 if seed is None else int(seed))
