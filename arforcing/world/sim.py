"""The closed-loop simulator: reset, render any pose, step with an action, detect collisions.

A pose is a float64 array `[x, y, yaw]` (metres, radians, yaw counter-clockwise from +x). An
action follows the data layer's per-step convention (`arforcing.data.actions.step_actions`):
`[dx, dy, dyaw]` = the pose of the next frame in the current frame's coordinates (x forward,
y left), dx/dy in units of the dataset's `metric_waypoint_spacing`, dyaw in radians. With
`normalized=True`, dx/dy are min-max normalised to [-1, 1] with the dataset's
action_min/action_max, exactly what `step_actions` returns and the model is conditioned on.

The robot is a disc of radius `MotionConfig.radius`. A step moves along the straight segment to
the target position; if that would bring the disc closer than `radius` to a wall, the robot
stops at the last position with clearance >= radius (found by bisection to 1 mm) and the step
reports `collided=True`. The yaw change is always applied (a disc can turn in place).

`World(env, seed, layout_index)` builds the same map as `world generate` with the same seed, so
closed-loop planning can run in the buildings a dataset was recorded in (or `World.from_root`
loads the exact saved map of a generated dataset).
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from arforcing.data.registry import DatasetSpec
from arforcing.world.control import Simulator, StepResult, goal_reached  # noqa: F401 (re-exported)
from arforcing.world.drive import Driver, RoutePlanner
from arforcing.world.layout import Layout, generate_layout
from arforcing.world.presets import EnvSpec, get_env
from arforcing.world.render import Camera, Renderer
from arforcing.world.texture_sets import build_texture_set
from arforcing.world.textures import TextureSet

ASPECT = 4 / 3  # frames are 4:3 like the real datasets', so the image pipeline's crop is a no-op


def env_key(env: EnvSpec) -> int:
    """A stable per-environment number for seeding (Python's hash() is salted per process)."""
    return zlib.crc32(env.name.encode("utf-8"))


def texture_size_for(height: int) -> int:
    """Texels per wall face: enough detail for the frame size without shimmering at low res."""
    return 32 if height <= 64 else 64


def build_textures(env: EnvSpec, seed: int, height: int, detail: int = 1) -> TextureSet:
    """The environment's texture set for this world seed; `detail` multiplies pattern frequency."""
    return build_texture_set(env.texture_set, seed=(int(seed), env_key(env)), size=texture_size_for(height),
                             detail=detail, n_landmarks=env.layout.n_landmarks)


def build_layout(env: EnvSpec, seed: int, index: int, textures: TextureSet) -> Layout:
    rng = np.random.default_rng([int(seed), env_key(env), 1, int(index)])
    return generate_layout(env.layout, rng, textures.n_walls, textures.n_landmarks)


def frame_shape(size: int, aspect: float = ASPECT) -> tuple[int, int]:
    """(height, width) of frames of height `size`."""
    if size < 8:
        raise ValueError(f"frame size (height) must be >= 8 px, got {size}")
    return int(size), int(round(size * aspect))


def make_renderer(env: EnvSpec, layout: Layout, textures: TextureSet, size: int,
                  fov_deg: float = 90.0, supersample: int = 2, aspect: float = ASPECT) -> Renderer:
    h, w = frame_shape(size, aspect)
    cam = Camera(width=w, height=h, fov_deg=fov_deg, supersample=supersample, eye_height=env.eye_height)
    return Renderer(layout.grid, textures, cam, env.lighting, cell_size=layout.cell_size, wall_height=env.wall_height)


class World(Simulator):
    """One environment map with a camera and a robot. See the module docstring."""

    def __init__(self, env: str | EnvSpec = "world_office", *, seed: int = 0, layout_index: int = 0,
                 size: int = 48, fov_deg: float = 90.0, supersample: int = 2, texture_detail: int = 1,
                 spec: DatasetSpec | None = None, layout: Layout | None = None) -> None:
        self.env = get_env(env) if isinstance(env, str) else env
        self.seed = int(seed)
        self.textures = build_textures(self.env, seed, size, texture_detail)
        self.layout = layout if layout is not None else build_layout(self.env, seed, layout_index, self.textures)
        self.renderer = make_renderer(self.env, self.layout, self.textures, size, fov_deg, supersample)
        self.spec = spec or DatasetSpec(self.env.name, self.env.spacing)
        self.radius = self.env.motion.radius
        self._rng = np.random.default_rng([self.seed, env_key(self.env), 5, int(layout_index)])
        self._planner: RoutePlanner | None = None
        self.pose = np.zeros(3)

    @classmethod
    def from_root(cls, root: str | Path, dataset: str, layout_index: int = 0, **kwargs) -> "World":
        """The world of a generated dataset: its saved map, seed, frame size and registered spacing."""
        from arforcing.data.registry import get_dataset

        root = Path(root)
        manifest = json.loads((root / "world" / "manifest.json").read_text(encoding="utf-8"))
        if dataset not in manifest["envs"]:
            raise ValueError(f"{root}/world/manifest.json: no environment {dataset!r}; has {sorted(manifest['envs'])}")
        grid = np.load(root / "world" / dataset / f"layout_{layout_index}.npy", allow_pickle=False)
        env = get_env(dataset).scaled(manifest.get("step_scale", 1.0), manifest.get("turn_scale", 1.0))
        layout = Layout(grid=grid, cell_size=env.layout.cell_size, style=env.layout.style)
        kwargs.setdefault("size", manifest["size"][0])
        kwargs.setdefault("fov_deg", manifest["fov_deg"])
        kwargs.setdefault("texture_detail", manifest.get("texture_detail", 1))
        return cls(env, seed=manifest["seed"], layout_index=layout_index, spec=get_dataset(dataset, root),
                   layout=layout, **kwargs)

    # ------------------------------------------------------------------------------ queries

    @property
    def planner(self) -> RoutePlanner:
        if self._planner is None:
            self._planner = RoutePlanner(self.layout, self.radius)
        return self._planner

    def render(self, pose) -> np.ndarray:
        """uint8 (H, W, 3) frame seen from `pose` = [x, y, yaw]."""
        x, y, yaw = (float(v) for v in pose)
        return self.renderer.render(x, y, yaw)

    def fits(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the robot's disc at each (N, 2) position keeps `radius` from every wall."""
        return self.layout.clearance(points) >= self.radius

    def random_pose(self, rng: np.random.Generator) -> np.ndarray:
        pts = self.planner.points[self.planner.clearance >= self.radius + 0.3]
        xy = pts[rng.integers(len(pts))] + rng.uniform(-0.1, 0.1, 2)
        return np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])

    def reset_rng(self, seed: int | None) -> np.random.Generator:
        return self._rng if seed is None else np.random.default_rng([int(seed), env_key(self.env), 6])

    # ------------------------------------------------------------------------------ episodes

    def episode(self, n_steps: int, seed: int | None = None) -> np.ndarray:
        """A driver route of `n_steps` steps: poses (n_steps + 1, 3). Its last pose is a natural
        goal for closed-loop navigation from its first pose (the route shows it is reachable)."""
        rng = self._rng if seed is None else np.random.default_rng([int(seed), env_key(self.env), 7])
        pos, yaw = Driver(self.planner, self.env.motion, rng).run(n_steps + 1)
        return np.concatenate([pos, yaw[:, None]], axis=1)
