"""Representations: the name a recipe is given -> what turns an env's events into the policy's observation.

A :class:`Representation` says which frozen encoder it needs (an eVAE with or without polarity, or none),
builds the transforms from the env's ``"events"`` to ``"observation"``, and the policy and value networks
that fit that observation. :data:`REPRESENTATIONS` is the registry that ``representation.name`` picks from;
:func:`register` adds one.

Examples:
    >>> from evrl.modules import EventVAE
    >>> from evrl.rl.config import RepresentationConfig
    >>> rep = REPRESENTATIONS["full"]
    >>> rep.use_polarity, rep.needs_evae, REPRESENTATIONS["none"].needs_evae
    (True, True, False)
    >>> vae = EventVAE(sensor_size=(16, 16), widths=(8, 16, 32))
    >>> [type(t).__name__ for t in rep.observation_transforms(RepresentationConfig(), vae.payload())]
    ['EventEncoder', 'CatFrames', 'ExcludeTransform', 'CatTensors', 'ExcludeTransform']
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import CatFrames, CatTensors, ExcludeTransform, Transform
from torchrl.modules import MLP, ActorValueOperator, ProbabilisticActor, ValueOperator

from evrl.rl.config import RepresentationConfig

SHARED_FEATURES_KEY = "cnn_features"  # what a trunk shared by the policy and the value head writes


@dataclass(frozen=True)
class Representation:
    """A policy input built from the event stream.

    Args:
        name: the registry key (``representation.name``).
        description: one line for docs and ``--help``.
        use_polarity: the eVAE's inputs: ``True`` (x, y, p), ``False`` (x, y), ``None`` (no eVAE).
        evae_weights: ``"pretrained"`` (given, or pretrained and cached) or ``"random"`` (a frozen, untrained eVAE of
            the same shape: the control that shows what pretraining contributes).
        use_time: the eVAE's time code: ``True``, ``False`` (the paper code's BRP-xy) or ``None`` (either).
    """

    name: str
    description: str
    use_polarity: bool | None = None
    evae_weights: str = "pretrained"
    use_time: bool | None = True

    @property
    def normalise(self) -> bool:
        """Whether ``"observation"`` gets an ``ObservationNorm`` from a random flight (vectors; not images)."""
        return True

    @property
    def uses_events(self) -> bool:
        """Whether the env must simulate events for this representation."""
        return True

    @property
    def uses_camera(self) -> bool:
        """Whether the env must render its forward camera (``"pixels"``) for this representation."""
        return True

    @property
    def update_threads(self) -> int | None:
        """Intra-op threads of PPO's update: one for the small MLPs on vector observations (a 64-row minibatch
        through 25-64-64 layers ran 1.2-1.8x slower split over two threads, docs/benchmarks.md 2026-12-21), None
        (the run's) where the update is a CNN's."""
        return 1

    @property
    def label(self) -> str:
        """The short name of figures and summaries: the description up to its colon ("BRP-full")."""
        return self.description.split(":")[0]

    @property
    def needs_evae(self) -> bool:
        return self.use_polarity is not None

    @property
    def encoder_kind(self) -> str | None:
        """The frozen pretrained encoder it sees through: ``"evae"``, ``"eivae"`` or None."""
        return "evae" if self.needs_evae else None

    def observation_transforms(self, cfg: RepresentationConfig, evae: dict | None) -> list[Transform]:
        """events -> frozen eVAE latent -> the ``frame_stack`` latest latents [+ lateral] as ``"observation"``.

        ``evae`` is an eVAE payload (:meth:`evrl.modules.EventVAE.payload`): every env gets its own frozen copy.
        """
        from evrl.modules import EventVAE
        from evrl.transforms import EventEncoder

        vae = EventVAE.from_payload(evae)
        return _stack_latents(cfg, [EventEncoder(vae.encoder_module(), vae.config.latent_dim)], ["events", "pixels"])

    def make_models(self, cfg: RepresentationConfig, observation_spec, action_spec) -> tuple[ProbabilisticActor,
                                                                                              ValueOperator]:
        """Policy (categorical over the actions) and value MLPs on ``"observation"``, ``cfg.hidden`` tanh layers."""
        obs_dim = observation_spec["observation"].shape[-1]
        policy_net = MLP(in_features=obs_dim, out_features=action_spec.space.n, num_cells=list(cfg.hidden),
                         activation_class=nn.Tanh)
        value_net = MLP(in_features=obs_dim, out_features=1, num_cells=list(cfg.hidden), activation_class=nn.Tanh)
        return _actor_critic(policy_net, value_net, ["observation"], action_spec)


def _stack_latents(cfg: RepresentationConfig, encode: list[Transform], drop: list[str]) -> list[Transform]:
    """``encode`` (transforms that write ``"latent"``), the ``frame_stack`` latest latents stacked (CatFrames),
    ``drop`` and the latent excluded, the lateral offset appended when observed: ``"observation"``."""
    stack_key = "latent_stack" if cfg.lateral_obs else "observation"
    transforms = [*encode, CatFrames(N=cfg.frame_stack, dim=-1, in_keys=["latent"], out_keys=[stack_key]),
                  ExcludeTransform(*drop, "latent")]
    if cfg.lateral_obs:
        # "lateral" stays in the tensordict beside the observation: evaluate() reports where the policy flew
        transforms += [CatTensors(in_keys=["latent_stack", "lateral"], out_key="observation", del_keys=False),
                       ExcludeTransform("latent_stack")]
    return transforms


def _actor_critic(policy_net: nn.Module, value_net: nn.Module, in_keys: list[str], action_spec):
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=list(in_keys), out_keys=["logits"]),
        in_keys=["logits"], spec=action_spec, distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    return actor, ValueOperator(value_net, in_keys=list(in_keys))  # lists of their own: TorchRL may edit them


@dataclass(frozen=True)
class Blind(Representation):
    """No camera input: the drone's lateral offset in its lane alone (the control that shows what a policy achieves
    without seeing the obstacles; the offset is an addition of this project, not the paper's)."""

    @property
    def uses_events(self) -> bool:
        return False

    @property
    def uses_camera(self) -> bool:
        return False  # its courses render nothing (DroneObstacleEnv(camera=False)): the same episodes, cheaper

    def observation_transforms(self, cfg: RepresentationConfig, evae: dict | None) -> list[Transform]:
        if not cfg.lateral_obs:
            raise ValueError(f"representation {self.name!r} observes the lateral offset alone: "
                             f"representation.lateral_obs must be true.")
        return [CatTensors(in_keys=["lateral"], out_key="observation", del_keys=False)]


@dataclass(frozen=True)
class ImageRepresentation(Representation):
    """Images into a CNN trained end to end by PPO (the paper's baselines): ``source="events"``, each control
    period's :class:`~evrl.transforms.EventsToFrame` image of ``frame_mode`` (EIP), or ``source="rgb"``, the
    camera's frames in [0, 1] (RGB); the ``frame_stack`` latest stacked on the channel axis (``CatFrames``,
    ``dim=-3``) as ``"observation"`` ``[C, H, W]``; the lateral offset, when observed, enters after the CNN.
    Networks (NatureCNN, as Stable-Baselines3's ``CnnPolicy``): with ``representation.shared_cnn`` (the default, and
    SB3's) one :class:`~evrl.modules.cnn.ImageFeatures` trunk writes ``"cnn_features"`` for a policy and a value head
    of ``representation.hidden`` tanh layers (TorchRL's ``ActorValueOperator``; SB3's heads are linear:
    ``representation.hidden=[]``), trained by the sum of both losses; without it, an
    :class:`~evrl.modules.cnn.ImageActorCriticNet` each. No ObservationNorm: event images lie in [-1, 1], frames in
    [0, 1]."""

    source: str = "events"
    frame_mode: str = "polarity"

    @property
    def uses_events(self) -> bool:
        return self.source == "events"

    @property
    def update_threads(self) -> int | None:
        return None  # the CNN's update splits over the run's threads

    @property
    def needs_evae(self) -> bool:
        return False

    @property
    def normalise(self) -> bool:
        return False

    def observation_transforms(self, cfg: RepresentationConfig, evae: dict | None) -> list[Transform]:
        from torchrl.envs import ToTensorImage

        from evrl.transforms import EventsToFrame

        if self.source == "events":
            first = [EventsToFrame(self.frame_mode, out_keys=["frame"])]
            drop = ["events", "pixels", "frame"]
        else:
            first = [ToTensorImage(in_keys=["pixels"], out_keys=["frame"])]
            drop = ["pixels", "frame"]
        return [*first, CatFrames(N=cfg.frame_stack, dim=-3, in_keys=["frame"], out_keys=["observation"]),
                ExcludeTransform(*drop)]

    def make_models(self, cfg: RepresentationConfig, observation_spec, action_spec):
        from evrl.modules.cnn import ImageActorCriticNet, ImageFeatures

        c, h, w = observation_spec["observation"].shape[-3:]
        extra = observation_spec["lateral"].shape[-1] if cfg.lateral_obs else 0
        in_keys = ["observation", "lateral"] if cfg.lateral_obs else ["observation"]
        if not cfg.shared_cnn:
            nets = [ImageActorCriticNet(c, (h, w), n, extra, cfg.hidden) for n in (action_spec.space.n, 1)]
            return _actor_critic(*nets, in_keys, action_spec)
        trunk = ImageFeatures(c, (h, w), extra)
        policy_head, value_head = (MLP(in_features=trunk.out_features, out_features=n, num_cells=list(cfg.hidden),
                                       activation_class=nn.Tanh) for n in (action_spec.space.n, 1))
        policy, value = _actor_critic(policy_head, value_head, [SHARED_FEATURES_KEY], action_spec)
        shared = ActorValueOperator(TensorDictModule(trunk, in_keys=in_keys, out_keys=[SHARED_FEATURES_KEY]), policy,
                                    value)
        return shared.get_policy_operator(), shared.get_value_operator()


@dataclass(frozen=True)
class ImageVAERepresentation(Representation):
    """The EIVAE baseline: each control period's event image (``frame_mode``) through a frozen, pretrained
    convolutional VAE (:class:`~evrl.modules.image_vae.EventImageVAE`) to its 8-d latent mean, the ``frame_stack``
    latest stacked [+ the lateral offset] into the same MLP policy as BRP's."""

    frame_mode: str = "polarity"

    @property
    def needs_evae(self) -> bool:
        return False

    @property
    def encoder_kind(self) -> str | None:
        return "eivae"

    def observation_transforms(self, cfg: RepresentationConfig, evae: dict | None) -> list[Transform]:
        from evrl.modules.image_vae import EventImageVAE
        from evrl.transforms import EventEncoder, EventsToFrame

        if evae is None or evae.get("kind") != "eivae":
            raise ValueError(f"representation {self.name!r} needs an EIVAE payload (kind 'eivae'), got "
                             f"{None if evae is None else evae.get('kind', 'an eVAE')}.")
        vae = EventImageVAE.from_payload(evae)
        if vae.config.frame_mode != self.frame_mode:
            raise ValueError(f"the EIVAE encodes {vae.config.frame_mode!r} images, representation {self.name!r} "
                             f"makes {self.frame_mode!r} ones.")
        return _stack_latents(cfg, [EventsToFrame(self.frame_mode, out_keys=["frame"]),
                                    EventEncoder(vae.encoder_module(("frame",), ("latent",)), vae.config.latent_dim)],
                              ["events", "pixels", "frame"])


REPRESENTATIONS: dict[str, Representation] = {}


def register(rep: Representation) -> Representation:
    """Add ``rep`` to :data:`REPRESENTATIONS` (a name may be registered once)."""
    if rep.name in REPRESENTATIONS:
        raise ValueError(f"representation {rep.name!r} is already registered.")
    REPRESENTATIONS[rep.name] = rep
    return rep


register(Representation("full", "BRP-full: eVAE latents of (x, y, p, t) events, the latest three stacked", True))
register(Representation("xy", "BRP-xy: eVAE latents of (x, y, t) events (no polarity), the latest three stacked",
                        False))
register(Representation("random_evae", "random eVAE: BRP-full's inputs through a frozen untrained eVAE (a control)", True,
                        evae_weights="random"))
register(Representation("xy_notime", "BRP-xy (paper code): eVAE latents of (x, y) events without the time code, the "
                        "latest three stacked", False, use_time=False))
register(Representation("full_notime", "BRP-full (paper code): eVAE latents of (x, y, p) events without the time "
                        "code, the latest three stacked", True, use_time=False))
register(Blind("none", "blind: the lateral offset alone, no camera (a control)", use_time=None))
register(ImageRepresentation("eip", "EIP: a CNN on the latest three event images (signed polarity), trained end to end",
                             use_time=None, source="events", frame_mode="polarity"))
register(ImageVAERepresentation("eivae", "EIVAE: latents of a convolutional VAE on event images (signed polarity), "
                                "the latest three stacked", use_time=None, frame_mode="polarity"))
register(ImageRepresentation("rgb", "RGB: a CNN on the latest three camera frames, trained end to end", use_time=None,
                             source="rgb"))

