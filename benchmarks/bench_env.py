"""Drone env speed: steps/s per course at 64x64, 200 Hz, with and without rendering and events.

Run: python benchmarks/bench_env.py [--steps 600]

Rows: each course single-process (render + pixels), the same with the EventSimulator composed (the BRP
input path), SerialEnv / ParallelEnv of 2 (events included), and the physics-only floor (``camera=False``, as
the blind control's courses run: kinematics + collision detection only). Actions are random; episodes reset on
termination.
"""
from __future__ import annotations

import argparse
import functools
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl / mujoco are imported

import numpy as np
import torch
from torchrl.envs import Compose, ExcludeTransform, ParallelEnv, SerialEnv, TransformedEnv

from evrl.envs import DroneObstacleEnv, make_drone_env
from evrl.transforms import EventSimulator


def gym_steps_per_s(course: str, steps: int, render: bool) -> float:
    env = DroneObstacleEnv(course=course, control_hz=200, camera=render)  # camera=False: the physics-only floor
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(3)))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def events_env(course: str):
    return TransformedEnv(make_drone_env(course=course, control_hz=200),
                          Compose(EventSimulator(0.2), ExcludeTransform("events")))


def torchrl_steps_per_s(env, steps: int) -> float:
    env.set_seed(0)
    env.rollout(5, break_when_any_done=False)  # warm-up (process start, first frames)
    t0 = time.perf_counter()
    td = env.rollout(steps, break_when_any_done=False)
    return td.numel() / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=600)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for course in ("poles", "cones", "gates"):
        rows.append((course, "gymnasium, camera=False (floor)", gym_steps_per_s(course, args.steps, render=False)))
        rows.append((course, "gymnasium, render 64x64", gym_steps_per_s(course, args.steps, render=True)))
        rows.append((course, "TorchRL + EventSimulator", torchrl_steps_per_s(events_env(course), args.steps)))
    make = functools.partial(events_env, "poles")
    rows.append(("poles", "SerialEnv(2) + events", torchrl_steps_per_s(SerialEnv(2, make), args.steps // 2)))
    par = ParallelEnv(2, make, mp_start_method="spawn")  # fork after an EGL context hangs
    rows.append(("poles", "ParallelEnv(2) + events", torchrl_steps_per_s(par, args.steps // 2)))
    par.close()
    floor = {c: r for c, name, r in rows if "floor" in name}
    print(f"{'course':>7} | {'configuration':<34} | {'env steps/s':>11} | {'vs physics floor':>16}")
    print("-" * 78)
    for course, name, rate in rows:
        print(f"{course:>7} | {name:<34} | {rate:>11.0f} | {rate / floor[course]:>15.2f}x")
    print("(64x64 camera, 200 Hz, random actions, 2-core CPU; MUJOCO_GL=egl)")


if __name__ == "__main__":
    main()
