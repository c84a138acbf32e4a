"""Pose control shared by every simulator backend: actions, collision-stopping steps, goal test.

A backend (the embedded `World`, the optional MiniWorld adapter) provides `render(pose)`,
`fits(points)` (does the robot's disc fit at these positions) and `random_pose(rng)`; this base
class turns actions into motion exactly as the data layer turns motion into actions
(`arforcing.data.actions.step_actions`), and stops a step at the first contact.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from arforcing.data.actions import normalize_xy, unnormalize_xy
from arforcing.data.registry import DatasetSpec
from arforcing.world.drive import wrap


def goal_reached(pose, goal, pos_tol: float = 0.5, yaw_tol: float = np.pi / 6) -> bool:
    """True if `pose` is within `pos_tol` metres and `yaw_tol` radians (wrapped) of `goal`."""
    pose, goal = np.asarray(pose, np.float64), np.asarray(goal, np.float64)
    close = float(np.hypot(*(pose[:2] - goal[:2]))) <= pos_tol
    return bool(close and abs(float(wrap(pose[2] - goal[2]))) <= yaw_tol)


class StepResult(NamedTuple):
    """What `step` returns; unpacks as `frame, pose, collided = sim.step(action)`."""

    frame: np.ndarray  # uint8 (H, W, 3)
    pose: np.ndarray  # [x, y, yaw]
    collided: bool


class Simulator:
    """Base class: a robot (disc of `radius` metres) at `pose` = [x, y, yaw] in some world.

    Subclasses set `spec` (a DatasetSpec: spacing and action bounds), `radius`, `pose`, and
    implement `render`, `fits`, `random_pose` and `reset_rng`.
    """

    spec: DatasetSpec
    radius: float
    pose: np.ndarray

    def render(self, pose) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def fits(self, points: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def random_pose(self, rng: np.random.Generator) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def reset_rng(self, seed: int | None) -> np.random.Generator:  # pragma: no cover - interface
        raise NotImplementedError

    goal_reached = staticmethod(goal_reached)

    @property
    def spacing(self) -> float:
        return self.spec.metric_waypoint_spacing

    def is_free(self, pose) -> bool:
        return bool(self.fits(np.asarray(pose, np.float64)[None, :2])[0])

    def reset(self, seed: int | None = None, start_pose=None) -> tuple[np.ndarray, np.ndarray]:
        """Place the robot at `start_pose` or at a random free pose (seeded) -> (frame, pose)."""
        if start_pose is not None:
            pose = np.asarray(start_pose, np.float64).reshape(3).copy()
            if not self.is_free(pose):
                raise ValueError(f"start pose {pose.tolist()} is within {self.radius} m of a wall")
        else:
            pose = np.asarray(self.random_pose(self.reset_rng(seed)), np.float64)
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
            xy = normalize_xy(xy, self.spec.action_min, self.spec.action_max)
        return np.array([xy[0], xy[1], float(wrap(b[2] - a[2]))])

    def step(self, action, normalized: bool = False) -> StepResult:
        """Apply one action -> StepResult(frame, pose, collided).

        action = [dx, dy, dyaw]: the next pose in the current robot frame (x forward, y left),
        dx/dy in spacing units (min-max normalised if `normalized`), dyaw in radians. The robot
        moves along the straight segment and stops at the last position where it fits (to ~1 mm);
        the yaw change always applies (a disc can turn in place).
        """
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
        ok = self.fits(start[None] + f[:, None] * (target - start)[None])
        if ok.all():
            return target, False
        bad = int(np.argmin(ok))  # first sample in contact
        if bad == 0:
            return start, True  # already in contact (only possible from a forced pose)
        lo, hi = f[bad - 1], f[bad]
        for _ in range(12):  # bisection: the last position that fits, to ~1 mm
            mid = (lo + hi) / 2
            if self.fits((start + mid * (target - start))[None])[0]:
                lo = mid
            else:
                hi = mid
        return start + lo * (target - start), True
