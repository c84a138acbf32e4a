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
from typing import NamedTuple

import numpy as np

from arforcing.data.actions import unnormalize_xy
from arforcing.data.registry import DatasetSpec
from arforcing.world.drive import Driver, RoutePlanner, wrap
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


def goal_reached(pose, goal, pos_tol: float = 0.5, yaw_tol: float = np.pi / 6) -> bool:
    """True if `pose` is within `pos_tol` metres and `yaw_tol` radians (wrapped) of `goal`."""
    pose, goal = np.asarray(pose, np.float64), np.asarray(goal, np.float64)
    close = float(np.hypot(*(pose[:2] - goal[:2]))) <= pos_tol
    return bool(close and abs(float(wrap(pose[2] - goal[2]))) <= yaw_tol)


class StepResult(NamedTuple):
    """What `World.step` returns; unpacks as `frame, pose, collided = world.step(action)`."""

    frame: np.ndarray  # uint8 (H, W, 3)
    pose: np.ndarray  # [x, y, yaw]
    collided: bool


class World:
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
    def spacing(self) -> float:
        return self.spec.metric_waypoint_spacing

    @property
    def planner(self) -> RoutePlanner:
        if self._planner is None:
            self._planner = RoutePlanner(self.layout, self.radius)
        return self._planner

    def render(self, pose) -> np.ndarray:
        """uint8 (H, W, 3) frame seen from `pose` = [x, y, yaw]."""
        x, y, yaw = (float(v) for v in pose)
        return self.renderer.render(x, y, yaw)

    def is_free(self, pose) -> bool:
        return bool(self.layout.clearance(np.asarray(pose, np.float64)[None, :2])[0] >= self.radius)

    goal_reached = staticmethod(goal_reached)

    # ------------------------------------------------------------------------------ control

    def reset(self, seed: int | None = None, start_pose=None) -> tuple[np.ndarray, np.ndarray]:
        """Place the robot at `start_pose` or at a random free pose -> (frame, pose)."""
        if start_pose is not None:
            pose = np.asarray(start_pose, np.float64).reshape(3).copy()
            if not self.is_free(pose):
                raise ValueError(f"start pose {pose.tolist()} is within {self.radius} m of a wall")
        else:
            rng = self._rng if seed is None else np.random.default_rng([int(seed), env_key(self.env), 6])
            pts = self.planner.points[self.planner.clearance >= self.radius + 0.3]
            xy = pts[rng.integers(len(pts))] + rng.uniform(-0.1, 0.1, 2)
            pose = np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])
        pose[2] = float(wrap(pose[2]))
        self.pose = pose
        return self.render(pose), pose.copy()

    def action_to_motion(self, action, normalized: bool = False) -> np.ndarray:
        """Action -> [dx, dy, dyaw] in metres/radians in the robot's current frame."""
        a = np.asarray(action, np.float64).reshape(3)
        xy = unnormalize_xy(a[:2], self.spec.action_min, self.spec.action_max) if normalized else a[:2]
        return np.array([xy[0] * self.spacing, xy[1] * self.spacing, a[2]])

    def relative_action(self, pose_from, pose_to, normalized: bool = False) -> np.ndarray:
        """The action that moves `pose_from` to `pose_to` (inverse of `step` without collisions)."""
        a, b = np.asarray(pose_from, np.float64), np.asarray(pose_to, np.float64)
        c, s = np.cos(a[2]), np.sin(a[2])
        d = b[:2] - a[:2]
        xy = np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c]) / self.spacing
        if normalized:
            lo, hi = np.asarray(self.spec.action_min), np.asarray(self.spec.action_max)
            xy = (xy - lo) / (hi - lo) * 2 - 1
        return np.array([xy[0], xy[1], float(wrap(b[2] - a[2]))])

    def step(self, action, normalized: bool = False) -> StepResult:
        """Apply one action (see module docstring) -> StepResult(frame, pose, collided)."""
        m = self.action_to_motion(action, normalized)
        x, y, yaw = self.pose
        c, s = np.cos(yaw), np.sin(yaw)
        start = np.array([x, y])
        target = start + np.array([m[0] * c - m[1] * s, m[0] * s + m[1] * c])
        end, collided = self._sweep(start, target)
        self.pose = np.array([end[0], end[1], float(wrap(yaw + m[2]))])
        return StepResult(self.render(self.pose), self.pose.copy(), collided)

    def _sweep(self, start: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """Move the disc from `start` towards `target`; stop before the first contact."""
        length = float(np.hypot(*(target - start)))
        if length == 0.0:
            return start, False
        n = max(2, int(np.ceil(length / 0.02)) + 1)
        f = np.linspace(0.0, 1.0, n)
        samples = start[None] + f[:, None] * (target - start)[None]
        ok = self.layout.clearance(samples) >= self.radius
        if ok.all():
            return target, False
        bad = int(np.argmin(ok))  # first sample in contact
        lo, hi = (f[bad - 1] if bad > 0 else 0.0), f[bad]
        if bad == 0:
            return start, True  # already in contact (only possible from a forced pose)
        for _ in range(12):  # bisection: the last safe point to ~1 mm
            mid = (lo + hi) / 2
            if self.layout.clearance((start + mid * (target - start))[None])[0] >= self.radius:
                lo = mid
            else:
                hi = mid
        return start + lo * (target - start), True

    # ------------------------------------------------------------------------------ episodes

    def episode(self, n_steps: int, seed: int | None = None) -> np.ndarray:
        """A driver route of `n_steps` steps: poses (n_steps + 1, 3). Its last pose is a natural
        goal for closed-loop navigation from its first pose (the route shows it is reachable)."""
        rng = self._rng if seed is None else np.random.default_rng([int(seed), env_key(self.env), 7])
        pos, yaw = Driver(self.planner, self.env.motion, rng).run(n_steps + 1)
        return np.concatenate([pos, yaw[:, None]], axis=1)
