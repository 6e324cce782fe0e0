"""Demo: fly a random policy through a course and save a frame strip and a third-person view.

Run: python -m evrl.envs [--course poles] [--variant train] [--steps 200] [--seed 0] [--out outputs/demo]
"""
from __future__ import annotations

import argparse
import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from evrl.envs.courses import COURSES, VARIANTS
    from evrl.envs.drone import DroneObstacleEnv

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--course", default="poles", choices=list(COURSES))
    ap.add_argument("--variant", default="train", choices=list(VARIANTS))
    ap.add_argument("--lane", default="train")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/demo")
    args = ap.parse_args()
    lane = int(args.lane) if args.lane.isdigit() else args.lane
    env = DroneObstacleEnv(course=args.course, variant=args.variant, lane=lane, render_mode="rgb_array")
    rng = np.random.default_rng(args.seed)
    obs, info = env.reset(seed=args.seed)
    frames, step = [obs["pixels"]], 0
    for step in range(1, args.steps + 1):
        obs, _, term, trunc, info = env.step(int(rng.integers(3)))
        frames.append(obs["pixels"])
        if term or trunc:
            break
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    picks = np.linspace(0, len(frames) - 1, 8).round().astype(int)
    fig, axes = plt.subplots(1, 8, figsize=(16, 2.4))
    for ax, i in zip(axes, picks):
        ax.imshow(frames[i])
        ax.set_title(f"step {i}", fontsize=9)
        ax.axis("off")
    fig.suptitle(f"{args.course} / {args.variant}: forward camera, random policy", fontsize=10)
    fig.savefig(out / "frames.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    plt.imsave(out / "third_person.png", env.render())
    status = "success" if info["success"] else ("collision" if info["collision"] else "running")
    print(f"flew {step} steps, {float(info['distance']):.1f} m ({status}); wrote {out}/frames.png and "
          f"{out}/third_person.png")


if __name__ == "__main__":
    main()
