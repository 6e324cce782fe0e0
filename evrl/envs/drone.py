"""DroneObstacleEnv: a constant-speed drone with a forward camera flying MuJoCo obstacle courses."""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from evrl.envs._mujoco import gl_error, mujoco
from evrl.envs.courses import OBSTACLE_KINDS, CourseSpec, build_course, place_obstacles


_HIDDEN_GROUP = 5  # obstacles outside the view distance are moved here and not drawn
_HEADINGS = (0.0, math.pi / 4, -math.pi / 4)  # forward, forward-left, forward-right
_NO_HIT, _WALL = OBSTACLE_KINDS.index("none"), OBSTACLE_KINDS.index("wall")


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A ``mujoco.Renderer``, or a clear error naming the ``MUJOCO_GL`` backends to try."""
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # the GL backends raise a variety of types
        raise gl_error(exc) from exc


class DroneObstacleEnv(gym.Env):
    """A point-model quadrotor at constant speed and altitude avoiding obstacles, as in Vemprala et al. 2021.

    Each step moves the drone ``speed / control_hz`` metres along the chosen heading and advances the
    simulated time by ``1 / control_hz`` seconds. The camera (``"pixels"``, uint8 ``[H, W, 3]``) looks
    along +x; ``"time"`` is the simulated time since reset; ``"lateral"`` is the drone's offset from its lane's
    centre line in half lane widths (0 on the centre, +-1 on the left / right side walls), what a drone's
    state estimate tells it about the geofence (the walls collide but are not drawn, so no camera sees them).
    Reward: forward progress (m) per step, +100 on passing the goal line at ``x = length`` (success,
    terminated), -100 on any collision (terminated).
    Collisions are MuJoCo contacts of a capsule swept over the step's path with obstacles and lane walls,
    so no step can tunnel through an obstacle. ``info`` says what a collision hit: ``"hit_obstacle"`` (the
    obstacle's index within its lane, -1 for none or a wall) and ``"hit_kind"`` (an index into
    :data:`~evrl.envs.courses.OBSTACLE_KINDS`: none, wall, pole, cone, gate post...).

    With ``privileged=True`` the observation also holds ``"privileged"``, what only an expert, a critic or an
    evaluation may read (never a student policy): ``"obstacles"`` (float32 ``[K, 4]``: each obstacle part of the
    lane being flown that reaches the flight altitude, as ``(dx, dy, radius, kind)``, its centre relative to the
    drone in metres, the radius bounding its footprint, :class:`~evrl.envs.courses.CourseLayout`), ``"mask"`` (bool
    ``[K]``, the rows that hold a part; ``K`` is the most parts any lane of the course has), ``"seen"`` (bool ``[K]``:
    the part has been inside the camera's horizontal field of view and ``view_distance`` at some step of this
    episode, occlusion aside: what the camera could have seen), ``"lane"`` (float32 ``[3]``: the left and right
    walls' ``dy`` and the goal line's ``dx``) and ``"position"`` (float64 ``[2]``: the drone's ``x`` and its
    offset from the lane's centre line, m).

    Args:
        course: ``"poles"``, ``"cones"``, ``"gates"`` or ``"empty"``.
        variant: ``"train"``, ``"texture"``, ``"shape"``, ``"texture_shape"`` or ``"moving_texture"`` (evaluation
            variants; the moving texture turns every obstacle about its vertical axis at ``spin_hz`` turns per
            second of simulated time, ``course_kwargs={"spin_hz": ...}``: the pattern moves, the round shape and so
            the collisions stay as they are).
        lane: lane index, ``"train"`` (a random training lane per episode) or ``"heldout"`` (the held-out lane).
        control_hz: control rate (45 to 400 and beyond).
        speed: forward speed in m/s.
        action_type: ``"discrete"`` (forward, forward-left 45 deg, forward-right 45 deg) or ``"continuous"``
            (heading in [-1, 1] times 45 deg, positive = left).
        camera_size: ``(width, height)`` of the forward camera, or one int for a square image.
        fovy: vertical field of view of the camera (degrees).
        grayscale: emit ``[H, W]`` luminance instead of RGB.
        course_seed: the course layout seed; the start position is drawn from the ``reset`` seed.
        max_steps: truncation limit (default: three times the steps needed to fly the course straight).
        view_distance: obstacles farther ahead than this (m) are not drawn (they would be a pixel or less).
        render_mode: ``"rgb_array"`` makes :meth:`render` return a third-person view.
        render_size: side of the third-person image.
        course_kwargs: further :class:`~evrl.envs.courses.CourseSpec` fields (``length``, ``density``, ...).
        randomize_layout: at each reset, place the episode's lane's obstacles afresh (same count and sizes,
            new positions drawn from the reset's seed), so a policy cannot learn the training layouts by
            heart. With ``lane="train"`` (or a training lane's index) every training lane moves and the held-out
            lane keeps its layout; with ``lane="heldout"`` every evaluation episode gets a held-out-lane layout of
            its own and the training lanes keep theirs.
        camera: ``False``: no forward camera, nothing rendered, no ``"pixels"`` in the observation (a policy that
            sees no image, e.g. the blind control, flies the same episodes without the rendering cost).
        privileged: add the ``"privileged"`` entry (above) to the observation.

    Version History:
        * v0: the first versioned env (2026-12-16): swept-capsule collisions, ``"lateral"`` in the observation,
          ``randomize_layout``, obstacles culled beyond ``view_distance``. Policy checkpoints record the id
          they were trained on and are refused, with a message, by an evrl whose env has another version.
        * v1 (2026-12-16): with ``randomize_layout=True`` on the training lanes a reset moves every training lane
          (v0 moved only the lane about to be flown, so the neighbouring lanes in view kept earlier episodes'
          layouts and two envs reset with one seed after different histories saw different worlds). What the
          camera sees after ``reset(seed=s)`` is now a function of ``s`` alone.
        * v2 (2026-12-18): poles and cones are placed across the whole lane, up to the walls
          (:data:`~evrl.envs.courses.WALL_MARGIN`); v1 kept every obstacle centre 1.2 m from the walls, which left
          an obstacle-free corridor along each wall that a blind policy found (``course_kwargs={"wall_margin":
          1.2}`` builds v1's layouts).

    Examples:
        >>> from evrl.envs.drone import DroneObstacleEnv
        >>> env = DroneObstacleEnv(course="poles", control_hz=200, camera_size=32)
        >>> obs, info = env.reset(seed=0)
        >>> obs["pixels"].shape, obs["time"].tolist()
        ((32, 32, 3), [0.0])
        >>> obs, reward, terminated, truncated, info = env.step(0)
        >>> round(reward, 3), round(float(info["distance"]), 3), obs["time"].tolist()
        (0.1, 0.1, [0.005])
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}
    VERSION = 2  # the ids' -vN: bumped (and written in the version history) whenever a behaviour changes

    def __init__(
        self,
        course: str = "poles",
        variant: str = "train",
        lane: int | str = "train",
        control_hz: float = 200.0,
        speed: float = 20.0,
        action_type: str = "discrete",
        camera_size: int | tuple[int, int] = 64,
        fovy: float = 90.0,
        grayscale: bool = False,
        course_seed: int = 0,
        max_steps: int | None = None,
        view_distance: float = 60.0,
        render_mode: str | None = None,
        render_size: int = 256,
        course_kwargs: dict | None = None,
        randomize_layout: bool = False,
        camera: bool = True,
        privileged: bool = False,
    ):
        super().__init__()
        if not control_hz > 0 or not speed > 0:
            raise ValueError(f"control_hz and speed must be positive, got {control_hz} and {speed}.")
        if action_type not in ("discrete", "continuous"):
            raise ValueError(f"action_type must be 'discrete' or 'continuous', got {action_type!r}.")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        w, h = (camera_size, camera_size) if isinstance(camera_size, int) else tuple(camera_size)
        if int(w) != w or int(h) != h or w < 1 or h < 1:
            raise ValueError(f"camera_size must be a positive int or (width, height) of positive ints, got "
                             f"{camera_size!r}.")
        self.course_spec = CourseSpec(course=course, variant=variant, seed=course_seed, **(course_kwargs or {}))
        n_lanes = self.course_spec.num_lanes
        if not (lane in ("train", "heldout") or (isinstance(lane, (int, np.integer)) and 0 <= lane < n_lanes)):
            raise ValueError(f"lane must be 'train', 'heldout' or an index in [0, {n_lanes}), got {lane!r}.")
        self.lane, self.control_hz, self.speed = lane, float(control_hz), float(speed)
        self.step_length = self.speed / self.control_hz
        self.action_type, self.grayscale = action_type, grayscale
        self.width, self.height = int(w), int(h)
        self.render_mode, self.render_size = render_mode, int(render_size)
        self.view_distance = float(view_distance)
        self.fovy = float(fovy)
        self.max_steps = max_steps or int(math.ceil(3 * self.course_spec.length / self.step_length))

        spec, self.layout = build_course(self.course_spec, (self.width, self.height), fovy,
                                         offscreen_size=self.render_size if render_mode else 0,
                                         step_length=self.step_length)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._sweep_qpos = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "sweep_free")])
        self._drone_qpos = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "drone_free")])
        self._ob_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in self.layout.obstacle_geoms],
                                dtype=int)
        self._ob_group = m.geom_group[self._ob_ids].copy() if self._ob_ids.size else np.zeros(0, dtype=int)
        self.randomize_layout = bool(randomize_layout)
        self._spin = 2 * math.pi * self.course_spec.spin_hz if self.course_spec.spinning else 0.0  # rad/s
        if self.randomize_layout or self._spin:
            # the world body's bounding-volume tree is built at compile time from the geoms' positions; moved
            # obstacles would be missed by it, so test every world geom against the sweep (bounding spheres first)
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        if self._spin:
            # the compiler marks a world geom's frame as its body's rotation (geom_sameframe) and then ignores
            # geom_quat: mark the turning obstacles as frames of their own
            m.geom_sameframe[self._ob_ids] = int(mujoco.mjtSameFrame.mjSAMEFRAME_NONE)
        self._ob_pos0 = m.geom_pos[self._ob_ids].copy() if self._ob_ids.size else np.zeros((0, 3))
        self._ob_quat0 = m.geom_quat[self._ob_ids].copy() if self._ob_ids.size else np.zeros((0, 4))
        self._ob_xy0 = self.layout.obstacle_xy.copy()
        self._geom_row = {int(g): i for i, g in enumerate(self._ob_ids)}
        self._wall_ids = {i for i in range(m.ngeom) if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "")
                          .startswith("wall_")}
        self._sweep_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "drone_sweep")
        self.privileged = bool(privileged)
        lay = self.layout
        blocking = ~np.isnan(lay.obstacle_radius)
        # each lane's rows of parts at flight altitude, in layout order: the privileged entry's rows
        self._lane_rows = [np.flatnonzero((lay.obstacle_lane == lane) & blocking)
                           for lane in range(self.course_spec.num_lanes)]
        self.max_parts = max((len(r) for r in self._lane_rows), default=0)
        self._seen = np.zeros(0, dtype=bool)
        self.half_fov = math.atan(math.tan(math.radians(fovy) / 2) * w / h)  # horizontal, rad
        self.camera = bool(camera)
        self._renderer = make_renderer(m, self.height, self.width) if self.camera else None
        self._scene_option = mujoco.MjvOption()
        self._scene_option.geomgroup[_HIDDEN_GROUP] = 0
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_POST_PROCESSING, mujoco.mjtRndFlag.mjRND_HAZE):
            if self._renderer is not None:
                self._renderer.scene.flags[flag] = 0
        self._chase: mujoco.Renderer | None = None

        shape = (self.height, self.width) if grayscale else (self.height, self.width, 3)
        spaces = dict(pixels=gym.spaces.Box(0, 255, shape=shape, dtype=np.uint8)) if self.camera else {}
        if self.privileged:
            k = self.max_parts
            spaces["privileged"] = gym.spaces.Dict(
                obstacles=gym.spaces.Box(-np.inf, np.inf, shape=(k, 4), dtype=np.float32),
                mask=gym.spaces.MultiBinary(k), seen=gym.spaces.MultiBinary(k),
                lane=gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
                position=gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64))
        self.observation_space = gym.spaces.Dict(
            **spaces,
            time=gym.spaces.Box(0.0, np.inf, shape=(1,), dtype=np.float64),
            lateral=gym.spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32),
        )
        self.action_space = (gym.spaces.Discrete(3) if action_type == "discrete"
                             else gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32))
        self._pos = np.zeros(3)
        self._x0 = 0.0
        self._steps = 0
        self._lane_idx = 0
        self._done = True

    # ------------------------------------------------------------------ geometry
    def _set_sweep(self, delta: np.ndarray | None) -> None:
        """Lay the collision capsule over the segment just flown (``delta``: the step's displacement).

        ``None`` parks it out of the course (at reset nothing has been flown yet).
        """
        q = self.data.qpos[self._sweep_qpos:self._sweep_qpos + 7]
        if delta is None:
            q[:] = (0.0, 0.0, -50.0, 1.0, 0.0, 0.0, 0.0)
            return
        length = float(np.hypot(delta[0], delta[1]))
        ux, uy = delta[0] / length, delta[1] / length
        s = math.sqrt(0.5)
        q[:3] = (self._pos[0] - delta[0] / 2, self._pos[1] - delta[1] / 2, self._pos[2])
        q[3:] = (s, -uy * s, ux * s, 0.0)  # rotates the capsule's z axis onto (ux, uy, 0)

    def _relayout(self, lane: int) -> None:
        """Move ``lane``'s obstacles (every part of each) to fresh positions drawn from ``np_random``."""
        rows = np.flatnonzero((self.layout.obstacle_lane == lane) & (self.layout.obstacle_index >= 0))
        if not rows.size:
            return
        index = self.layout.obstacle_index[rows]
        centres = place_obstacles(self.course_spec, self.np_random, index.max() + 1)
        centres[:, 1] += self.layout.lane_y[lane]
        shift = centres[index] - self._ob_xy0[rows]
        self.model.geom_pos[self._ob_ids[rows], :2] = self._ob_pos0[rows, :2] + shift
        self.layout.obstacle_xy[rows] = centres[index]

    def _cull(self) -> None:
        if not self._ob_ids.size:
            return
        rel = self.layout.obstacle_xy - self._pos[:2]
        visible = (rel[:, 0] > -2.0) & (rel[:, 0] < self.view_distance) & (np.abs(rel[:, 1]) < self.view_distance)
        self.model.geom_group[self._ob_ids] = np.where(visible, self._ob_group, _HIDDEN_GROUP)

    def _turn_obstacles(self) -> None:
        """Turn each obstacle about its vertical axis to ``spin * t`` (the moving texture's angle at this step)."""
        half = 0.5 * self._spin * self._steps / self.control_hz
        c, s = math.cos(half), math.sin(half)
        w, x, y, z = self._ob_quat0.T
        # (c, 0, 0, s) * q0: a turn about the world z axis after the geom's own orientation
        self.model.geom_quat[self._ob_ids] = np.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], 1)

    def _forward(self) -> bool:
        """Place the drone, run MuJoCo's kinematics and collision detection; return True on contact."""
        if self._spin:
            self._turn_obstacles()
        a = self._drone_qpos
        self.data.qpos[a:a + 7] = (*self._pos, 1.0, 0.0, 0.0, 0.0)
        mujoco.mj_forward(self.model, self.data)
        return self.data.ncon > 0

    def _hit(self) -> tuple[int, int]:
        """``(obstacle index within its lane or -1, kind)`` of what the sweep touches (an obstacle before a wall)."""
        hit = (-1, _NO_HIT)
        for c in self.data.contact[:self.data.ncon]:
            other = c.geom2 if c.geom1 == self._sweep_geom else c.geom1
            row = self._geom_row.get(int(other))
            if row is not None:
                return int(self.layout.obstacle_index[row]), int(self.layout.obstacle_kind[row])
            if int(other) in self._wall_ids:
                hit = (-1, _WALL)
        return hit

    def _privileged(self) -> dict:
        """The ``"privileged"`` entry (the class docstring); marks the parts in the camera's view as seen."""
        rows, k = self._lane_rows[self._lane_idx], self.max_parts
        lay, cs = self.layout, self.course_spec
        rel = lay.part_xy[rows] - self._pos[:2]
        radius = lay.obstacle_radius[rows]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        off_axis = np.abs(np.arctan2(rel[:, 1], rel[:, 0])) - np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0, 1))
        self._seen |= (rel[:, 0] + radius > 0) & (off_axis <= self.half_fov) & (dist - radius <= self.view_distance)
        obstacles = np.zeros((k, 4), dtype=np.float32)
        obstacles[:len(rows), :2], obstacles[:len(rows), 2], obstacles[:len(rows), 3] = rel, radius, \
            lay.obstacle_kind[rows]
        mask, seen = np.zeros(k, dtype=bool), np.zeros(k, dtype=bool)
        mask[:len(rows)], seen[:len(rows)] = True, self._seen
        y_lane = self._pos[1] - lay.lane_y[self._lane_idx]
        half = cs.lane_width / 2
        return {"obstacles": obstacles, "mask": mask, "seen": seen,
                "lane": np.array([half - y_lane, -half - y_lane, cs.length - self._pos[0]], dtype=np.float32),
                "position": np.array([self._pos[0], y_lane], dtype=np.float64)}

    def _observe(self) -> dict:
        self._cull()
        lateral = (self._pos[1] - self.layout.lane_y[self._lane_idx]) / (self.course_spec.lane_width / 2)
        obs = {"time": np.array([self._steps / self.control_hz], dtype=np.float64),
               "lateral": np.array([lateral], dtype=np.float32)}
        if self.privileged:
            obs["privileged"] = self._privileged()
        if self._renderer is None:
            return obs
        self._renderer.update_scene(self.data, camera="fpv", scene_option=self._scene_option)
        rgb = self._renderer.render()
        if self.grayscale:
            rgb = np.rint(rgb @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)
        return {"pixels": rgb, **obs}

    def _info(self, success=False, collision=False) -> dict:
        obstacle, kind = self._hit() if collision else (-1, _NO_HIT)
        return {"distance": np.float64(self._pos[0] - self._x0), "success": np.bool_(success),
                "collision": np.bool_(collision), "lane": np.int64(self._lane_idx),
                "hit_obstacle": np.int64(obstacle), "hit_kind": np.int64(kind)}

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cs = self.course_spec
        if self.lane == "train":
            self._lane_idx = int(self.np_random.integers(cs.num_lanes - 1))
        elif self.lane == "heldout":
            self._lane_idx = cs.num_lanes - 1
        else:
            self._lane_idx = int(self.lane)
        if self.randomize_layout:
            # every lane this env may fly moves, from the reset's seed alone: neighbouring lanes are in view, so
            # what the camera sees must not depend on which lanes earlier episodes flew (v1)
            lanes = [cs.num_lanes - 1] if self.lane == "heldout" else range(cs.num_lanes - 1)
            for lane in lanes:
                self._relayout(lane)
        y0 = self.layout.lane_y[self._lane_idx] + self.np_random.uniform(-cs.lane_width / 4, cs.lane_width / 4)
        x0 = self.np_random.uniform(-2.0, 0.0)
        if options and "start" in options:
            x0, y0 = (float(v) for v in options["start"])
        self._pos = np.array([x0, y0, cs.altitude])
        self._x0 = x0
        self._steps = 0
        self._done = False
        self._seen = np.zeros(len(self._lane_rows[self._lane_idx]), dtype=bool)
        self._set_sweep(None)
        self._forward()
        return self._observe(), self._info()

    def get_state(self) -> dict:
        """Everything a mid-episode env needs to continue exactly (a resumed run's envs): the drone, the episode
        counters, the layout and the RNG. :meth:`set_state` restores it."""
        return {"pos": self._pos.copy(), "x0": self._x0, "steps": self._steps, "lane_idx": self._lane_idx,
                "done": self._done, "seen": self._seen.copy(), "obstacle_xy": self.layout.obstacle_xy.copy(),
                "geom_pos": self.model.geom_pos[self._ob_ids].copy(), "np_random": self.np_random.bit_generator.state}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` (of an env built with the same arguments)."""
        self._pos, self._x0, self._steps = state["pos"].copy(), state["x0"], state["steps"]
        self._lane_idx, self._done = state["lane_idx"], state["done"]
        self._seen = state.get("seen", np.zeros(len(self._lane_rows[self._lane_idx]), dtype=bool)).copy()
        self.layout.obstacle_xy[:] = state["obstacle_xy"]
        self.model.geom_pos[self._ob_ids] = state["geom_pos"]
        self.np_random.bit_generator.state = state["np_random"]
        self._forward()

    def nearest_obstacle(self) -> tuple[float, float]:
        """``(distance m, bearing rad)`` of the nearest obstacle part the camera can see: its centre ahead, within
        the horizontal field of view and ``view_distance``; bearing positive to the left (the camera looks along
        +x). ``(nan, nan)`` when none is in view. What a representation must encode to steer (its probe's label).
        """
        rel = self.layout.obstacle_xy - self._pos[:2]
        distance = np.hypot(rel[:, 0], rel[:, 1])
        bearing = np.arctan2(rel[:, 1], rel[:, 0])
        seen = (rel[:, 0] > 0) & (np.abs(bearing) <= self.half_fov) & (distance <= self.view_distance)
        if not seen.any():
            return math.nan, math.nan
        i = int(np.flatnonzero(seen)[np.argmin(distance[seen])])
        return float(distance[i]), float(bearing[i])

    def heading(self, action) -> float:
        """The heading angle (rad, positive = left) of an action."""
        if self.action_type == "discrete":
            raw = np.asarray(action).reshape(())
            a = int(raw)
            if a != raw or a not in (0, 1, 2):
                raise ValueError(f"a discrete action must be 0 (forward), 1 (left) or 2 (right), got {action!r}.")
            return _HEADINGS[a]
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        if not -1.0 <= a <= 1.0 or a != a:
            raise ValueError(f"a continuous action must lie in [-1, 1], got {action!r}.")
        return a * math.pi / 4

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first.")
        theta = self.heading(action)
        delta = self.step_length * np.array([math.cos(theta), math.sin(theta)])
        x_before = self._pos[0]
        self._pos[:2] += delta
        self._steps += 1
        self._set_sweep(delta)
        collision = self._forward()
        success = (not collision) and self._pos[0] >= self.course_spec.length - 1e-9
        reward = float(self._pos[0] - x_before) + (100.0 if success else 0.0) - (100.0 if collision else 0.0)
        terminated = collision or success
        truncated = (not terminated) and self._steps >= self.max_steps
        self._done = terminated or truncated
        return self._observe(), reward, terminated, truncated, self._info(success, collision)

    def render(self):
        """A third-person view (``render_size`` squared, uint8 RGB) of the drone and the course."""
        if self.render_mode != "rgb_array":
            raise RuntimeError("render() needs render_mode='rgb_array' at construction.")
        if self._chase is None:
            self._chase = make_renderer(self.model, self.render_size, self.render_size)
        groups = self.model.geom_group[self._ob_ids].copy()
        self.model.geom_group[self._ob_ids] = self._ob_group  # draw the whole course
        opt = mujoco.MjvOption()
        opt.geomgroup[2] = 1
        self._chase.update_scene(self.data, camera="chase", scene_option=opt)
        img = self._chase.render()
        self.model.geom_group[self._ob_ids] = groups
        return img

    def close(self):
        for r in (self._renderer, self._chase):
            if r is not None:
                r.close()
        self._chase = None
