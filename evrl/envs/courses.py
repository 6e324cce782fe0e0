"""Procedural obstacle courses (poles, cones, gates) built with MuJoCo's MjSpec from a seed.

A course is a set of parallel lanes along +x, each ``length`` metres long between two side walls (invisible
geofences: they collide but are not drawn), with
obstacle density increasing from lane to lane, plus one held-out lane (its own layout, medium density)
for evaluation. Variants change the obstacles' **texture** (checkerboard instead of plain), their **shape**
(triangular / elliptical prisms instead of round poles and posts, pyramids instead of cones), or both; the
**moving texture** (the paper's appendix F case) spins each round, checkered obstacle about its vertical axis, so its
texture moves while its shape stays where it is (the env turns it, :class:`~evrl.envs.drone.DroneObstacleEnv`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from evrl.envs._mujoco import mujoco

COURSES = ("poles", "cones", "gates", "empty")
VARIANTS = ("train", "texture", "shape", "texture_shape", "moving_texture")

#: obstacles per training lane (100 m x 10 m), by course; the held-out lane uses ``HELDOUT_DENSITY``.
LANE_DENSITY = {"poles": (8, 14, 20, 26), "cones": (6, 10, 14, 18), "gates": (4, 7, 10, 13), "empty": (0, 0, 0, 0)}
HELDOUT_DENSITY = {"poles": 17, "cones": 12, "gates": 8, "empty": 0}
#: the band along each lane wall (m) that no obstacle centre is placed in, by course. Env v1 kept 1.2 m for every
#: course, which left poles and cones an obstacle-free corridor along each wall: the blind control (the lateral
#: offset alone, no camera) learnt to fly it and scored like the camera policies (docs/results/blind_corridor.md).
#: Gates keep 1.2 m: a gate's posts stand 1.3 m either side of its centre, so gates always reached the walls.
WALL_MARGIN = {"poles": 0.0, "cones": 0.0, "gates": 1.2, "empty": 0.0}

OBSTACLE_RGBA = (0.85, 0.35, 0.2, 1.0)
WALL_RGBA = (0.55, 0.55, 0.6, 1.0)
FLOOR_RGBA = (0.35, 0.42, 0.35, 1.0)
SKY_RGB = (0.6, 0.75, 0.9)
#: what an obstacle part is: the code of ``CourseLayout.obstacle_kind``, of the env's ``"hit_kind"`` and of the
#: privileged entry's kind column (``"none"`` and ``"wall"`` are only hits: nothing, or a lane's side wall)
OBSTACLE_KINDS = ("none", "wall", "pole", "cone", "gate post", "gate bar", "extra pole")
#: the drone's collision radius (m): the swept capsule's
DRONE_RADIUS = 0.2


@dataclass
class CourseLayout:
    """What was placed: one row per obstacle part (``x, y`` centre, ``lane``, obstacle index within its lane,
    -1 for ``extra_obstacles``), each part's kind (an index into :data:`OBSTACLE_KINDS`) and footprint radius, and
    the lanes' centres. ``obstacle_xy`` is the centre of the obstacle a part belongs to; ``obstacle_offset`` is where
    the part stands from it (:attr:`part_xy`).

    ``obstacle_radius`` bounds the part's horizontal cross-section over the drone's altitude band
    (``altitude +- DRONE_RADIUS``): a drone centre farther than ``radius + DRONE_RADIUS`` from the part's centre
    cannot touch it (a cone's radius where the band is widest, a prism's farthest vertex, a post's corner). It is
    NaN for a part that does not reach the band (a gate's top bar, which the drone flies under).
    """

    lane_y: np.ndarray
    obstacle_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    obstacle_lane: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    obstacle_geoms: list[str] = field(default_factory=list)
    obstacle_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    obstacle_kind: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    obstacle_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obstacle_offset: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def part_xy(self) -> np.ndarray:
        """Each part's own centre: its obstacle's centre plus the part's offset (a gate's posts stand beside it)."""
        return self.obstacle_xy + self.obstacle_offset


@dataclass
class CourseSpec:
    """Course parameters.

    Args:
        course: ``"poles"``, ``"cones"``, ``"gates"`` or ``"empty"``.
        variant: ``"train"``, ``"texture"``, ``"shape"``, ``"texture_shape"`` or ``"moving_texture"`` (poles and
            cones only: a round obstacle turned about its axis keeps its shape, so only its texture moves).
        seed: layout seed (same seed, same course).
        length: course length in metres (the goal line is at ``x = length``).
        lane_width: distance between a lane's side walls (m).
        lane_spacing: distance between lane centres (m).
        altitude: flight altitude (m).
        density: obstacles per training lane (defaults to ``LANE_DENSITY[course]``).
        heldout_density: obstacles in the held-out lane.
        extra_obstacles: ``(x, y, radius)`` poles added to lane 0 (tests, custom layouts).
        wall_margin: the band (m) along each wall that no obstacle centre is placed in (defaults to
            ``WALL_MARGIN[course]``; ``1.2`` gives env v1's layouts, whose walls had obstacle-free corridors).
        spin_hz: turns per second of the ``"moving_texture"`` obstacles (1: a 0.35 m pole's surface moves at
            2.2 m/s, a tenth of the drone's default speed).
    """

    course: str = "poles"
    variant: str = "train"
    seed: int = 0
    length: float = 100.0
    lane_width: float = 10.0
    lane_spacing: float = 14.0
    altitude: float = 2.0
    density: tuple[int, ...] | None = None
    heldout_density: int | None = None
    extra_obstacles: tuple[tuple[float, float, float], ...] = ()
    spin_hz: float = 1.0
    wall_margin: float | None = None

    def __post_init__(self):
        if self.course not in COURSES:
            raise ValueError(f"course must be one of {COURSES}, got {self.course!r}.")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}.")
        if self.variant == "moving_texture" and self.course == "gates":
            raise ValueError("variant='moving_texture' turns each obstacle about its vertical axis, which moves only "
                             "the texture of round obstacles (poles, cones); course='gates' has square posts and a "
                             "bar, whose shape would turn too.")
        if not self.spin_hz >= 0:
            raise ValueError(f"spin_hz must be >= 0 turns per second, got {self.spin_hz!r}.")
        if self.length <= 0 or self.lane_width <= 1 or self.lane_spacing < self.lane_width:
            raise ValueError(
                f"need length > 0, lane_width > 1 and lane_spacing >= lane_width; got {self.length}, "
                f"{self.lane_width}, {self.lane_spacing}."
            )
        if self.density is None:
            self.density = LANE_DENSITY[self.course]
        if self.heldout_density is None:
            self.heldout_density = HELDOUT_DENSITY[self.course]
        if self.wall_margin is None:
            self.wall_margin = WALL_MARGIN[self.course]
        if not 0 <= self.wall_margin < self.lane_width / 2:
            raise ValueError(f"wall_margin must be in [0, lane_width / 2 = {self.lane_width / 2}) m, got "
                             f"{self.wall_margin!r}.")
        if any(int(n) < 0 for n in self.density):
            raise ValueError(f"density must hold non-negative counts per lane, got {self.density}.")

    @property
    def num_lanes(self) -> int:
        """Training lanes plus the held-out lane (the last one)."""
        return len(self.density) + 1

    @property
    def textured(self) -> bool:
        return "texture" in self.variant

    @property
    def shaped(self) -> bool:
        return "shape" in self.variant

    @property
    def spinning(self) -> bool:
        """Whether the obstacles turn about their vertical axes (``"moving_texture"``)."""
        return self.variant == "moving_texture"


def _prism(points_xy: np.ndarray, half_height: float) -> list[float]:
    top = np.c_[points_xy, np.full(len(points_xy), half_height)]
    bottom = np.c_[points_xy, np.full(len(points_xy), -half_height)]
    return np.concatenate([top, bottom]).ravel().tolist()


def _polygon(n: int, rx: float, ry: float, phase: float = 0.0) -> np.ndarray:
    a = phase + np.arange(n) * 2 * math.pi / n
    return np.c_[rx * np.cos(a), ry * np.sin(a)]


def place_obstacles(cs: CourseSpec, rng: np.random.Generator, n: int) -> np.ndarray:
    """Centres (lane frame: ``y`` from the lane's centre line) for ``n`` of the course's obstacles in one lane."""
    return _place(rng, int(n), cs.length, cs.lane_width / 2 - cs.wall_margin,
                  min_gap=3.0 if cs.course != "gates" else 5.0)


def _place(rng: np.random.Generator, n: int, length: float, half_width: float, min_gap: float) -> np.ndarray:
    """``n`` points in ``[10, length - 2] x [-half_width, half_width]`` at least ``min_gap`` apart."""
    pts = np.zeros((0, 2))
    tries = 0
    while len(pts) < n:
        tries += 1
        if tries > 200:
            raise ValueError(f"could not place {n} obstacles {min_gap} m apart in a {length} m lane; lower density.")
        cand = np.c_[rng.uniform(10.0, length - 2.0, 4 * n), rng.uniform(-half_width, half_width, 4 * n)]
        for c in cand:  # a handful of obstacles per lane, not a hot path
            if len(pts) == n:
                break
            if len(pts) == 0 or np.min(np.hypot(*(pts - c).T)) >= min_gap:
                pts = np.vstack([pts, c])
    return pts


def build_course(cs: CourseSpec, camera_size: tuple[int, int] = (64, 64), fovy: float = 90.0,
                 offscreen_size: int = 64, drone_radius: float = DRONE_RADIUS,
                 step_length: float = 0.1) -> tuple[mujoco.MjSpec, CourseLayout]:
    """Build the course as an ``MjSpec`` (compile it with ``spec.compile()``), with its layout.

    The drone is a kinematic free-joint body ``"drone"`` with a forward camera ``"fpv"``. Collisions use a
    second kinematic body ``"drone_sweep"``: a capsule of the drone's radius and of the step's length that
    the env lays over each step's path, so collisions are swept (no tunnelling at any control rate; the
    geometry never changes size, so MuJoCo's precomputed bounding volumes stay valid). Obstacles and walls
    collide with the sweep only.
    """
    rng = np.random.default_rng(cs.seed)
    spec = mujoco.MjSpec()
    spec.modelname = f"{cs.course}_{cs.variant}"
    q = spec.visual.quality
    q.shadowsize, q.offsamples, q.numslices, q.numstacks, q.numquads = 0, 0, 12, 2, 1
    spec.visual.global_.offwidth = max(offscreen_size, camera_size[0])
    spec.visual.global_.offheight = max(offscreen_size, camera_size[1])
    spec.visual.map.znear = 0.002  # x extent 60 m: 0.12 m, nearer than anything the camera can touch
    spec.visual.map.zfar = 4.0
    spec.stat.extent = 60.0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]

    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=list(SKY_RGB), rgb2=[0.95, 0.95, 1.0], width=32, height=32)
    checker = spec.add_texture(name="checker", type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                               builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.95, 0.9, 0.2],
                               rgb2=[0.15, 0.1, 0.35], width=64, height=64)
    mat = spec.add_material(name="obstacle", rgba=list(OBSTACLE_RGBA))
    if cs.textured:
        mat.rgba = [1, 1, 1, 1]
        mat.texrepeat = [4, 4]
        mat.texuniform = True
        tex = [""] * int(mujoco.mjtTextureRole.mjNTEXROLE)
        tex[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = checker.name
        mat.textures = tex

    world = spec.worldbody
    n_lanes = cs.num_lanes
    lane_y = np.arange(n_lanes) * cs.lane_spacing
    span_y = lane_y[-1] + cs.lane_spacing
    mid_y = lane_y[-1] / 2
    # finite floor (a box, not an infinite plane: planes are drawn as many quads and cost ~10x here)
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[cs.length / 2 + 30, span_y / 2 + 10, 0.05],
                   pos=[cs.length / 2, mid_y, -0.05], rgba=list(FLOOR_RGBA), contype=0, conaffinity=0)
    wall_h = 6.0
    for i, y in enumerate(lane_y):
        for side in (-1, 1):
            world.add_geom(name=f"wall_{i}_{'l' if side > 0 else 'r'}", type=mujoco.mjtGeom.mjGEOM_BOX,
                           size=[cs.length / 2 + 10, 0.05, wall_h / 2],
                           pos=[cs.length / 2 - 5, y + side * cs.lane_width / 2, wall_h / 2],
                           rgba=list(WALL_RGBA), contype=0, conaffinity=1, group=3)

    layout = CourseLayout(lane_y=lane_y)
    xy, lanes, names, index, kinds, radii, offsets = [], [], [], [], [], [], []
    counts = list(cs.density) + [cs.heldout_density]
    mesh_id = 0
    for lane, n in enumerate(counts):
        lane_rng = np.random.default_rng([cs.seed, lane])
        pts = place_obstacles(cs, lane_rng, n)
        for j, (x, y) in enumerate(pts):
            y = y + lane_y[lane]
            parts = _obstacle(spec, world, cs, lane_rng, f"ob_{lane}_{j}", x, y, mesh_id, drone_radius)
            mesh_id += 1
            for name, kind, radius, offset in parts:
                xy.append((x, y))
                offsets.append(offset)
                lanes.append(lane)
                names.append(name)
                index.append(j)
                kinds.append(OBSTACLE_KINDS.index(kind))
                radii.append(radius)
    for j, (x, y, r) in enumerate(cs.extra_obstacles):
        world.add_geom(name=f"extra_{j}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, 6.0, 0], pos=[x, y, 6.0],
                       material="obstacle", contype=0, conaffinity=1)
        xy.append((x, y))
        lanes.append(0)
        names.append(f"extra_{j}")
        index.append(-1)
        kinds.append(OBSTACLE_KINDS.index("extra pole"))
        radii.append(float(r))
        offsets.append((0.0, 0.0))
    layout.obstacle_xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    layout.obstacle_lane = np.asarray(lanes, dtype=int)
    layout.obstacle_geoms = names
    layout.obstacle_index = np.asarray(index, dtype=int)
    layout.obstacle_kind = np.asarray(kinds, dtype=int)
    layout.obstacle_radius = np.asarray(radii, dtype=np.float64)
    layout.obstacle_offset = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    del rng

    drone = world.add_body(name="drone", pos=[0, 0, cs.altitude])
    drone.add_freejoint(name="drone_free")
    drone.add_geom(name="drone_body", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.15, 0.3, 0.05], rgba=[0.1, 0.3, 1.0, 1],
                   contype=0, conaffinity=0, group=2, mass=1.0)
    sweep = world.add_body(name="drone_sweep", pos=[0, 0, -50])
    sweep.add_freejoint(name="sweep_free")
    sweep.add_geom(name="drone_sweep", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[drone_radius, step_length / 2, 0],
                   contype=1, conaffinity=0, group=4, mass=1.0, rgba=[1, 0, 0, 0.2])
    # camera looks along +x (MuJoCo cameras look along their -z; xyaxes gives the image x and y axes)
    drone.add_camera(name="fpv", pos=[0.2, 0, 0], xyaxes=[0, -1, 0, 0, 0, 1], fovy=fovy)
    drone.add_camera(name="chase", pos=[-3.5, 0, 1.8], xyaxes=[0, -1, 0, 0.45, 0, 0.9], fovy=70,
                     mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACK)  # follows the drone, world-aligned
    world.add_light(name="sun", pos=[cs.length / 2, mid_y, 50], dir=[0.3, 0.2, -1],
                    type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=0, diffuse=[0.6, 0.6, 0.6])
    return spec, layout


def _obstacle(spec, world, cs: CourseSpec, rng, name, x, y, mesh_id, drone_radius: float
              ) -> list[tuple[str, str, float, tuple[float, float]]]:
    """Add one obstacle (one or more geoms); return ``(geom name, kind, footprint radius, offset)`` of each part (the
    radius bounds the part's cross-section over the drone's altitude band, :class:`CourseLayout`; the offset is
    the part's centre from the obstacle's)."""
    kw = dict(material="obstacle", contype=0, conaffinity=1)
    if cs.course == "poles":
        r, h = rng.uniform(0.25, 0.45), 6.0
        if cs.shaped:
            triangle = mesh_id % 2 == 0
            pts = _polygon(3, r * 1.3, r * 1.3, rng.uniform(0, 2 * math.pi)) if triangle else \
                _polygon(16, r * 1.4, r * 0.7, rng.uniform(0, math.pi))
            spec.add_mesh(name=f"m_{name}", uservert=_prism(pts, h))
            world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m_{name}", pos=[x, y, h], **kw)
            return [(name, "pole", r * (1.3 if triangle else 1.4), (0.0, 0.0))]
        world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, h, 0], pos=[x, y, h], **kw)
        return [(name, "pole", r, (0.0, 0.0))]
    if cs.course == "cones":
        r, h = rng.uniform(0.9, 1.3), 6.0
        n = 4 if cs.shaped else 16
        base = np.c_[_polygon(n, r, r, rng.uniform(0, math.pi)), np.zeros(n)]
        verts = np.vstack([base, [[0.0, 0.0, h]]]).ravel().tolist()
        spec.add_mesh(name=f"m_{name}", uservert=verts)
        world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m_{name}", pos=[x, y, 0.0], **kw)
        low = max(cs.altitude - drone_radius, 0.0)  # the band's lowest point, where the cone is widest
        return [(name, "cone", r * max(1.0 - low / h, 0.0), (0.0, 0.0))]
    if cs.course == "gates":
        half_open, post, top = 1.3, 0.15, 3.4
        parts = []
        for side, tag in ((-1, "r"), (1, "l")):
            pname = f"{name}_{tag}"
            if cs.shaped:
                pts = _polygon(3, post * 1.6, post * 1.6, math.pi / 2 * side)
                spec.add_mesh(name=f"m_{pname}", uservert=_prism(pts, top / 2))
                world.add_geom(name=pname, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m_{pname}",
                               pos=[x, y + side * half_open, top / 2], **kw)
                radius = post * 1.6
            else:
                world.add_geom(name=pname, type=mujoco.mjtGeom.mjGEOM_BOX, size=[post, post, top / 2],
                               pos=[x, y + side * half_open, top / 2], **kw)
                radius = post * math.sqrt(2.0)
            parts.append((pname, "gate post", radius, (0.0, side * half_open)))
        world.add_geom(name=f"{name}_top", type=mujoco.mjtGeom.mjGEOM_BOX, size=[post, half_open + post, post],
                       pos=[x, y, top + post], **kw)
        reaches = top - drone_radius <= cs.altitude  # the bar's underside against the band's top
        parts.append((f"{name}_top", "gate bar", (half_open + post) * math.sqrt(2.0) if reaches else math.nan,
                      (0.0, 0.0)))
        return parts
    return []
