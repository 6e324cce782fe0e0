"""Fly the drone courses with an exploratory policy and write the simulated events to an EventDataset."""
from __future__ import annotations

import logging
import pathlib
from collections.abc import Sequence

import torch
from tqdm.auto import tqdm

from evrl import events as ev
from evrl.data.dataset import EventDataset

logger = logging.getLogger(__name__)

# the per-step labels of a labelled collection (collect_events(labels=True))
LABEL_NAMES = ("lateral", "obstacle_distance", "obstacle_bearing")


def even_split(total: int, parts: int) -> list[int]:
    """``total`` steps over ``parts`` courses, the first ``total % parts`` one more (how collection splits them)."""
    return [total // parts + (i < total % parts) for i in range(parts)]


class StickyRandomPolicy:
    """Random discrete actions that persist: each step keeps the last action with probability ``1 - p_switch``
    (wanders across the lane instead of jittering around a straight line)."""

    def __init__(self, p_switch: float = 0.08, num_actions: int = 3, seed: int = 0):
        self.p_switch, self.num_actions = p_switch, num_actions
        self.generator = torch.Generator().manual_seed(seed)
        self.action = 0

    def __call__(self) -> int:
        if torch.rand((), generator=self.generator) < self.p_switch:
            self.action = int(torch.randint(self.num_actions, (), generator=self.generator))
        return self.action


def collect_events(
    path: str | pathlib.Path,
    steps: int,
    courses: Sequence[str] = ("poles", "cones", "gates"),
    control_hz: float = 200.0,
    camera_size: int = 64,
    threshold: float = 0.2,
    seed: int = 0,
    lane: int | str = "train",
    chunk_steps: int = 512,
    progress: bool = True,
    overwrite: bool = False,
    labels: bool = False,
    randomize_layout: bool = False,
) -> dict:
    """Collect ``steps`` env steps split evenly over ``courses``; returns a summary dict.

    Each course is a :func:`~evrl.envs.make_drone_env` with an :class:`~evrl.transforms.EventSimulator`; the
    policy is :class:`StickyRandomPolicy`. Steps are appended in chunks of ``chunk_steps``, so the dataset is
    usable (and reopenable) while it grows. ``labels=True`` also records, per step, what the env knew when the
    step's events ended (:data:`LABEL_NAMES`: the lane offset and the nearest visible obstacle's distance and
    bearing, NaN when none is in view), for probing what a representation encodes.
    ``randomize_layout=True`` places each episode's obstacles afresh (held-out data that no training saw).
    """
    from torchrl.envs import TransformedEnv

    from evrl.envs import make_drone_env
    from evrl.transforms import EventSimulator

    if steps < 1:
        raise ValueError(f"steps must be positive, got {steps}.")
    per_course = even_split(steps, len(courses))
    ds = EventDataset.create(path, sensor_size=(camera_size, camera_size), overwrite=overwrite,
                             label_names=LABEL_NAMES if labels else (), courses=list(courses), control_hz=control_hz,
                             threshold=threshold, seed=seed, lane=lane, randomize_layout=randomize_layout,
                             course_steps=per_course)
    episode = 0
    bar = tqdm(total=steps, desc="collecting events", unit="step", disable=not progress)
    for c, (course, n_steps) in enumerate(zip(courses, per_course)):
        base = make_drone_env(course=course, control_hz=control_hz, camera_size=camera_size, lane=lane,
                              randomize_layout=randomize_layout)
        env = TransformedEnv(base, EventSimulator(threshold, seed=seed + c))
        env.set_seed(seed + 1000 * c)
        policy = StickyRandomPolicy(seed=seed + c)
        td = env.reset()
        buf_v, buf_o, buf_w, buf_e, buf_l = [], [], [], [], []
        for i in range(n_steps):
            td.set("action", torch.tensor(policy()))
            td = env.step(td)
            nxt = td["next"]
            buf_v.append(nxt["events"])
            buf_o.append(torch.tensor([0, nxt["events"].shape[0]]))
            buf_w.append(nxt["event_window"][None])
            buf_e.append(episode)
            if labels:
                buf_l.append([float(nxt["lateral"].reshape(())), *base.gym_env.nearest_obstacle()])
            if bool(nxt["done"]):
                episode += 1
                td = env.reset()
            else:
                td = nxt.exclude("events")
            if len(buf_v) == chunk_steps or i == n_steps - 1:
                values, offsets = ev.concat_segments(buf_v, buf_o)
                ds.append(values, offsets, torch.cat(buf_w), torch.tensor(buf_e),
                          labels=torch.tensor(buf_l) if labels else None)
                bar.update(len(buf_v))
                bar.set_postfix(events=ds.num_events, episodes=episode + 1)
                buf_v, buf_o, buf_w, buf_e, buf_l = [], [], [], [], []
        episode += 1  # the next course starts a new episode
        env.close()
    bar.close()
    summary = {"path": str(ds.path), "steps": len(ds), "events": ds.num_events, "episodes": ds.num_episodes,
               "events_per_step": ds.num_events / max(len(ds), 1), "disk_mb": ds.disk_bytes / 2**20}
    logger.info("collected %s", summary)
    return summary
