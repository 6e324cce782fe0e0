"""The env a policy trains and is tested in: drone course -> events [-> corruption] -> representation.

Examples:
    >>> from evrl.modules import EventVAE
    >>> from evrl.rl.config import EnvConfig, RepresentationConfig, value
    >>> vae = EventVAE(sensor_size=(64, 64), widths=(8, 16, 32), extra={"threshold": 0.2, "control_hz": 200.0})
    >>> factory = EnvFactory(EnvConfig(), RepresentationConfig(), vae.payload())
    >>> env = factory.make(lane="heldout", seed=0)
    >>> env.reset()["observation"].shape  # 3 latents of 8 and the lateral offset
    torch.Size([25])
    >>> env.close()
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.envs import (
    Compose,
    EnvBase,
    ObservationNorm,
    RewardScaling,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

from evrl.envs import make_drone_env
from evrl.rl.config import EnvConfig, RepresentationConfig, value
from evrl.rl.encoders import check_encoder_fits
from evrl.rl.representations import REPRESENTATIONS
from evrl.transforms import (ActivityScaledNoise, BackgroundActivity, EventSimulator, PixelDropout,
                             check_events_contained)


@dataclass
class EnvFactory:
    """Builds the policy's envs for one run.

    Args:
        env: the course and camera.
        representation: what the policy observes (:data:`~evrl.rl.representations.REPRESENTATIONS`).
        evae: the frozen encoder's payload (:func:`~evrl.rl.encoders.encoder_payload`: the eVAE's, or the EIVAE's
            for representation ``eivae``) when the representation needs one.
        obs_norm: ``(loc, scale)`` of the observation (:meth:`observation_stats`); None: not normalised.
        reward_scale: PPO sees ``reward * reward_scale``; ``"episode_reward"`` stays unscaled.
        allow_mismatch: camera keys that may differ from the eVAE's training (see
            :func:`~evrl.rl.encoders.check_encoder_fits`).
    """

    env: EnvConfig
    representation: RepresentationConfig
    evae: dict | None = None
    obs_norm: tuple[torch.Tensor, torch.Tensor] | None = None
    reward_scale: float = 0.01
    allow_mismatch: tuple[str, ...] = ()

    def __post_init__(self):
        self.rep = REPRESENTATIONS[self.representation.name]
        if self.rep.encoder_kind:
            if self.evae is None:
                what = {"evae": "an eVAE", "eivae": "an EIVAE"}[self.rep.encoder_kind]
                raise ValueError(f"representation {self.rep.name!r} needs {what}; got evae=None.")
            check_encoder_fits(self.evae, self.env, self.rep, self.allow_mismatch)

    def base(self, lane: str, fresh_layouts: bool, num_envs: int | None = None, privileged: bool = False) -> EnvBase:
        """The drone course(s) as a TorchRL env (``"pixels"`` where the representation uses the camera, ``"time"``,
        ``"lateral"``..., and ``"privileged"`` when asked for: an expert's or a critic's, never the policy's): one
        course (``num_envs=None``) or ``num_envs`` in one batched env (:class:`~evrl.envs.DroneBatchEnv`)."""
        e = self.env
        lane_arg = e.train_lane if lane == "train" and e.train_lane is not None else lane
        return make_drone_env(course=value(e.course), variant=value(e.variant), control_hz=e.control_hz,
                              speed=e.speed, lane=lane_arg, randomize_layout=fresh_layouts, device="cpu",
                              num_envs=num_envs, camera=self.rep.uses_camera, privileged=privileged)

    def make(self, lane: str = "train", seed: int = 0, num_envs: int = 1,
             fresh_layouts: bool | None = None, privileged: bool = False) -> TransformedEnv:
        """Course(s) -> events [-> dead pixels, noise] -> observation [-> normalised], episode stats, scaled reward.

        ``num_envs > 1`` steps that many courses together (one :class:`~evrl.envs.DroneBatchEnv`: what a
        ``SerialEnv`` of them computes, seed for seed, without its per-course bookkeeping): the event simulator,
        the encoder and the policy then run once per step on the whole batch. ``fresh_layouts`` (None: the training lanes
        follow ``env.randomize_layout``, the held-out lane ``env.heldout_layouts``) gives every episode a
        layout of its own. ``privileged`` adds the env's ``"privileged"`` entry (for an expert or a critic).
        """
        if lane not in ("train", "heldout"):
            raise ValueError(f"lane must be 'train' or 'heldout', got {lane!r}.")
        if fresh_layouts is None:
            fresh_layouts = self.env.randomize_layout if lane == "train" else self.env.heldout_layouts == "fresh"
        transforms = []
        if self.rep.uses_events:
            transforms.append(EventSimulator(self.env.threshold, seed=seed))
            if self.env.dead_pixels:
                transforms.append(PixelDropout(self.env.dead_pixels, seed=seed, redraw=self.env.dead_pixel_redraw))
            if self.env.background_rate_hz:
                transforms.append(BackgroundActivity(self.env.background_rate_hz, seed=seed))
            if self.env.background_per_active:  # the paper code's activity-scaled noise (after a sensor's own)
                transforms.append(ActivityScaledNoise(self.env.background_per_active, seed=seed + 1))
        transforms += self.rep.observation_transforms(self.representation, self.evae)
        if self.obs_norm is not None:
            transforms.append(ObservationNorm(loc=self.obs_norm[0], scale=self.obs_norm[1], in_keys=["observation"],
                                              standard_normal=True))
        env = TransformedEnv(self.base(lane, fresh_layouts, None if num_envs == 1 else num_envs, privileged),
                             Compose(*transforms, StepCounter(), RewardSum(),  # episode_reward: the unscaled return
                                     RewardScaling(loc=0.0, scale=self.reward_scale)))
        check_events_contained(env)  # a representation must consume the ragged events within the step
        env.set_seed(seed)
        return env

    @torch.no_grad()
    def observation_stats(self, steps: int, seed: int, num_envs: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the observation over a random-policy flight of ``steps`` steps on the training lanes."""
        env = self.make("train", seed=seed, num_envs=num_envs)
        roll = env.rollout(max(1, steps // num_envs), break_when_any_done=False)
        env.close()
        obs = roll["next", "observation"].reshape(-1, roll["next", "observation"].shape[-1])
        return obs.mean(0), obs.std(0).clamp(min=1e-6)
