"""The driver: trajectories that look like a real robot's 4 fps logs.

A route planner finds clearance-seeking shortest paths on a lattice (0.5 m) over the layout's
free space; a pure-pursuit controller follows them. Behaviour, per frame:
- always forward (never backward; it may stop and turn in place only when blocked), speed =
  `step` x an AR(1) noise factor, slowed in sharp turns;
- turn rate limited (`max_turn`) and rate-of-change limited (`turn_accel`): smooth turns, plus
  AR(1) turn-rate noise;
- stays in the middle of corridors (the path cost grows near walls), keeps `radius` clearance
  (every pose of a trajectory is collision-free, asserted by the tests);
- after reaching a goal picks the next one `goal_range` metres away along the free space, with
  probability `revisit` a place it passed before, so trajectories contain loops that revisit
  landmarks.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from arforcing.world.layout import Layout
from arforcing.world.presets import MotionConfig


_FRACTIONS = np.array([1.0, 0.5, 0.25])


def _clamp(x: float, limit: float) -> float:
    return min(limit, max(-limit, x))


def wrap(angle):
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


class RoutePlanner:
    """Shortest clearance-weighted paths between lattice nodes of one layout."""

    def __init__(self, layout: Layout, radius: float, resolution: float = 0.5, margin: float = 0.15) -> None:
        self.layout, self.radius, self.res = layout, radius, resolution
        w, h = layout.extent
        xs = np.arange(resolution, w - resolution / 2, resolution)
        ys = np.arange(resolution, h - resolution / 2, resolution)
        gx, gy = np.meshgrid(xs, ys, indexing="xy")
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        clear = layout.clearance(pts, reach=3)
        ok = clear >= radius + margin
        if not ok.any():
            raise ValueError(f"layout ({layout.style}) has no free space for a robot of radius {radius}")
        self.points, self.clearance = pts[ok], clear[ok]
        self._shape = gy.shape
        index = -np.ones(gx.size, np.int64)
        index[ok] = np.arange(ok.sum())
        lat = index.reshape(self._shape)
        rows, cols, wts = [], [], []
        # Cost per metre grows near walls, so routes keep to the middle of passages.
        cost = 1.0 + 0.6 / np.minimum(self.clearance, 1.5) ** 2
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            r0, r1 = max(0, -dy), lat.shape[0] - max(0, dy)
            c0, c1 = max(0, -dx), lat.shape[1] - max(0, dx)
            a, b = lat[r0:r1, c0:c1], lat[r0 + dy: r1 + dy, c0 + dx: c1 + dx]  # node and neighbour
            m = (a >= 0) & (b >= 0)
            ia, ib = a[m], b[m]
            length = resolution * np.hypot(dx, dy)
            if dx and dy:  # a diagonal must not clip a corner
                mid = (self.points[ia] + self.points[ib]) / 2
                keep = layout.clearance(mid, reach=2) >= radius
                ia, ib = ia[keep], ib[keep]
            wt = length * (cost[ia] + cost[ib]) / 2
            rows += [ia, ib]
            cols += [ib, ia]
            wts += [wt, wt]
        n = len(self.points)
        self.graph = csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))

    def nearest(self, p: np.ndarray) -> int:
        return int(np.argmin(((self.points - p) ** 2).sum(axis=1)))

    def tree(self, source: int) -> tuple[np.ndarray, np.ndarray]:
        """Distances (weighted) and predecessors from `source` to every node."""
        dist, pred = dijkstra(self.graph, indices=source, return_predecessors=True)
        return dist, pred

    def path(self, pred: np.ndarray, goal: int) -> np.ndarray:
        """(M, 2) points from the tree's source to `goal`, lightly smoothed."""
        ids = [goal]
        while pred[ids[-1]] >= 0:
            ids.append(int(pred[ids[-1]]))
        pts = self.points[ids[::-1]]
        if len(pts) >= 5:  # a 3-tap moving average rounds the lattice's 45 degree kinks
            inner = (pts[:-2] + pts[1:-1] + pts[2:]) / 3
            pts = np.concatenate([pts[:1], inner, pts[-1:]])
        return pts


class Driver:
    """Drives one trajectory of `n_frames` poses through a layout (see module docstring)."""

    def __init__(self, planner: RoutePlanner, motion: MotionConfig, rng: np.random.Generator) -> None:
        self.pl, self.m, self.rng = planner, motion, rng

    def _choose_goal(self, pos, yaw, history) -> np.ndarray:
        pl, m, rng = self.pl, self.m, self.rng
        dist, pred = pl.tree(pl.nearest(pos))
        lo, hi = m.goal_range
        cand = np.flatnonzero((dist >= lo) & (dist <= hi * 1.8) & np.isfinite(dist))
        if len(history) > 40 and rng.random() < m.revisit:
            # A place passed at least 40 frames ago, reachable and not too close: a loop.
            old = np.asarray(history[: len(history) - 40])
            near = np.array([pl.nearest(p) for p in old[rng.integers(0, len(old), 6)]])
            near = near[np.isfinite(dist[near]) & (dist[near] >= lo)]
            if len(near):
                cand = near
        if len(cand) == 0:
            cand = np.flatnonzero(np.isfinite(dist) & (dist > 0))
        if len(cand) == 0:
            return np.asarray([pos])
        picks = cand[rng.integers(0, len(cand), min(6, len(cand)))]
        # Prefer goals whose route starts roughly ahead: real operators rarely reverse course.
        best, best_score = None, np.inf
        for g in picks:
            path = pl.path(pred, int(g))
            ahead = path[min(len(path) - 1, 3)] - pos
            turn = abs(float(wrap(np.arctan2(ahead[1], ahead[0]) - yaw))) if np.any(ahead) else 0.0
            score = turn + rng.random() * 0.8
            if score < best_score:
                best, best_score = path, score
        return best

    def _target(self, pos: np.ndarray, path: np.ndarray, k: int) -> np.ndarray:
        """Pure-pursuit target: the farthest path point within `lookahead` (arc length) that is
        in clear line of sight, so the robot cuts corners only where there is room to."""
        seg = np.linalg.norm(np.diff(path[k:], axis=0), axis=1)
        reach = int(np.searchsorted(np.cumsum(seg), self.m.lookahead))
        cand = path[k + 1: min(k + reach + 2, len(path))]
        if len(cand) == 0:
            return path[-1]
        f = np.linspace(0.0, 1.0, 8)[None, :, None]
        samples = pos[None, None] * (1 - f) + cand[:, None] * f  # (n, 8, 2) along each segment
        clear = self.pl.layout.clearance(samples.reshape(-1, 2)).reshape(len(cand), -1).min(axis=1)
        ok = np.flatnonzero(clear >= self.m.radius + 0.05)
        return cand[ok[-1]] if len(ok) else cand[0]

    def _clearance_gradient(self, pos: np.ndarray) -> tuple[float, np.ndarray]:
        """Clearance at `pos` and the unit direction in which it grows (central differences)."""
        h = 0.05
        probe = pos[None] + np.array([[0, 0], [h, 0], [-h, 0], [0, h], [0, -h]])
        c = self.pl.layout.clearance(probe)
        g = np.array([c[1] - c[2], c[3] - c[4]])
        return float(c[0]), g / (np.linalg.norm(g) + 1e-9)

    def run(self, n_frames: int, start: np.ndarray | None = None, start_yaw: float | None = None):
        """-> position (T, 2) metres, yaw (T,) radians. The first pose is the start."""
        pl, m, rng, lay = self.pl, self.m, self.rng, self.pl.layout
        if start is None:
            good = np.flatnonzero(pl.clearance >= m.radius + 0.3)
            good = good if len(good) else np.arange(len(pl.points))
            start = pl.points[good[rng.integers(len(good))]] + rng.uniform(-0.1, 0.1, 2)
        pos = np.asarray(start, np.float64)
        path = self._choose_goal(pos, 0.0 if start_yaw is None else start_yaw, [])
        if start_yaw is None:
            ahead = path[min(len(path) - 1, 2)] - pos
            start_yaw = float(np.arctan2(ahead[1], ahead[0])) + rng.normal(0, 0.15) if np.any(ahead) else 0.0
        yaw = float(wrap(start_yaw))
        omega, speed_f, turn_n = 0.0, 1.0, 0.0
        k, stuck = 0, 0
        positions, yaws = [], []
        for _ in range(n_frames):
            positions.append(pos.copy())
            yaws.append(yaw)
            # Progress along the path and the pure-pursuit target.
            win = path[k: k + 12]
            k += int(np.argmin(((win - pos) ** 2).sum(axis=1)))
            target = self._target(pos, path, k)
            if np.linalg.norm(path[-1] - pos) < 0.7 or stuck > 6:
                path, k, stuck = self._choose_goal(pos, yaw, positions), 0, 0
                target = path[min(2, len(path) - 1)]
            want = target - pos
            want = want / (np.linalg.norm(want) + 1e-9)
            # Near a wall, bend the wanted direction away from it (a potential field on clearance),
            # and when blocked turn towards open space.
            clear, grad = self._clearance_gradient(pos)
            near = m.radius + 0.15
            if clear < near or stuck:
                want = want + grad * (3.0 if stuck else 2.0 * (near - clear) / 0.15)
            err = float(wrap(math.atan2(want[1], want[0]) - yaw)) if np.any(want) else 0.0
            turn_n = 0.7 * turn_n + rng.normal(0, m.turn_noise)
            desired = _clamp(0.7 * err, m.max_turn) + turn_n
            omega = _clamp(omega + _clamp(desired - omega, m.turn_accel), m.max_turn)
            speed_f = 1.0 + 0.8 * (speed_f - 1.0) + rng.normal(0, m.speed_noise * 0.6)
            speed_f = min(1.4, max(0.6, speed_f))
            v = m.step * speed_f * min(1.0, max(0.15, 1.4 * math.cos(err)))
            heading = yaw + omega / 2
            # Never into a wall: take the longest of these step fractions that keeps clearance,
            # else turn in place.
            moves = pos[None] + (v * _FRACTIONS)[:, None] * np.array([math.cos(heading), math.sin(heading)])[None]
            ok = np.flatnonzero(lay.clearance(moves) >= m.radius)
            if len(ok):
                pos, stuck = moves[ok[0]], 0
            else:
                stuck += 1
            yaw = float(wrap(yaw + omega))
        return np.asarray(positions), np.asarray(yaws)
