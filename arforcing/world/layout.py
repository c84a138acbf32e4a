"""Seeded procedural layouts: a grid of solid and free cells with wall materials and landmarks.

A `Layout` is `grid (rows = y, cols = x) int32`: 0 = free floor, k >= 1 = a solid block faced with
material k - 1 (wall materials first, then landmark materials). One cell is `cell_size` metres.
Styles (all enclosed by a solid border, all with cycles so trajectories can loop):

- "rooms":  rooms of random size on a coarse lattice, joined by 2-cell corridors (office);
- "maze":   a braided maze of `corridor`-wide passages (hedge garden, catacombs);
- "aisles": a hall with rows of shelf blocks and cross aisles (warehouse);
- "open":   an open plaza with scattered pillars and blocks (park).

Wall materials are assigned per zone (a block of cells) so an area has a consistent look, and
landmarks (distinct high-contrast materials) are placed on solid cells that face free space,
kept apart, so a trajectory that loops sees the same landmark again.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

STYLES = ("rooms", "maze", "aisles", "open")


@dataclass(frozen=True)
class LayoutConfig:
    """How to generate one family of layouts."""

    style: str
    width: int = 24  # cells along x
    height: int = 24  # cells along y
    corridor: int = 2  # passage width in cells (maze, rooms' corridors)
    loops: float = 0.3  # fraction of extra openings that create cycles
    zone: int = 6  # side of the zones that share a wall material, in cells
    n_landmarks: int = 6
    cell_size: float = 1.0

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"LayoutConfig.style = {self.style!r}; expected one of {STYLES}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"layout must be at least 8 x 8 cells, got {self.width} x {self.height}")
        if self.corridor < 1 or not 0.0 <= self.loops <= 1.0 or self.cell_size <= 0:
            raise ValueError(f"invalid LayoutConfig {self}")


@dataclass(frozen=True)
class Layout:
    """A generated map. `grid[iy, ix]` covers x in [ix, ix+1), y in [iy, iy+1) cells."""

    grid: np.ndarray
    cell_size: float
    style: str

    @property
    def free(self) -> np.ndarray:
        return self.grid == 0

    @property
    def extent(self) -> tuple[float, float]:
        """(width, height) in metres."""
        return self.grid.shape[1] * self.cell_size, self.grid.shape[0] * self.cell_size

    @cached_property
    def _solid_padded(self) -> np.ndarray:
        """Solid mask padded by `_PAD` solid cells: outside the map counts as wall."""
        return np.pad(self.grid > 0, _PAD, constant_values=True)

    def clearance(self, points: np.ndarray, reach: int = 2) -> np.ndarray:
        """Exact distance (metres) from each point (N, 2) to the nearest solid cell, capped at
        `reach` cells (enough for collision checks). Points inside a solid cell give 0."""
        if not 1 <= reach < _PAD:
            raise ValueError(f"clearance reach must be in 1..{_PAD - 1} cells, got {reach}")
        pts = np.atleast_2d(np.asarray(points, np.float64)) / self.cell_size
        rows, cols = self.grid.shape
        # Points are clamped to half a cell around the map (the padding is solid, so a point
        # outside the map gets 0 either way) to keep every index inside the padded array.
        x = np.minimum(np.maximum(pts[:, :1], -0.5), cols + 0.5)
        y = np.minimum(np.maximum(pts[:, 1:], -0.5), rows + 0.5)
        ox, oy = _offsets(reach)
        cx, cy = np.floor(x).astype(np.int64) + ox, np.floor(y).astype(np.int64) + oy  # (N, K)
        solid = self._solid_padded[cy + _PAD, cx + _PAD]
        # Distance from the point to the square [cx, cx+1] x [cy, cy+1].
        gx = np.maximum(np.abs(cx + 0.5 - x) - 0.5, 0.0)
        gy = np.maximum(np.abs(cy + 0.5 - y) - 0.5, 0.0)
        d2 = np.where(solid, gx * gx + gy * gy, float(reach * reach))
        return np.sqrt(d2.min(axis=1)) * self.cell_size


_PAD = 5


@lru_cache(maxsize=None)
def _offsets(reach: int) -> tuple[np.ndarray, np.ndarray]:
    off = np.arange(-reach, reach + 1)
    ox, oy = np.meshgrid(off, off, indexing="xy")
    return ox.reshape(1, -1), oy.reshape(1, -1)


# ----------------------------------------------------------------------------------- carving


def _maze(rng: np.random.Generator, cfg: LayoutConfig) -> np.ndarray:
    """Braided maze: passages `c` cells wide separated by 1-cell walls; `loops` of the remaining
    internal walls are knocked out so the maze has cycles."""
    c = cfg.corridor
    nx, ny = max(2, (cfg.width - 1) // (c + 1)), max(2, (cfg.height - 1) // (c + 1))
    solid = np.ones((ny * (c + 1) + 1, nx * (c + 1) + 1), bool)

    def carve_node(i, j):
        solid[1 + j * (c + 1): 1 + j * (c + 1) + c, 1 + i * (c + 1): 1 + i * (c + 1) + c] = False

    def carve_edge(i, j, i2, j2):
        if i2 != i:  # horizontal neighbour: open the wall column between them
            x = 1 + max(i, i2) * (c + 1) - 1
            solid[1 + j * (c + 1): 1 + j * (c + 1) + c, x] = False
        else:
            y = 1 + max(j, j2) * (c + 1) - 1
            solid[y, 1 + i * (c + 1): 1 + i * (c + 1) + c] = False

    for i in range(nx):
        for j in range(ny):
            carve_node(i, j)
    visited = np.zeros((nx, ny), bool)
    stack = [(int(rng.integers(nx)), int(rng.integers(ny)))]
    visited[stack[0]] = True
    edges = set()
    while stack:  # randomised depth-first spanning tree
        i, j = stack[-1]
        nbrs = [(i + a, j + b) for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= i + a < nx and 0 <= j + b < ny and not visited[i + a, j + b]]
        if not nbrs:
            stack.pop()
            continue
        n = nbrs[int(rng.integers(len(nbrs)))]
        visited[n] = True
        edges.add(((i, j), n))
        carve_edge(i, j, *n)
        stack.append(n)
    for i in range(nx):
        for j in range(ny):
            for n in ((i + 1, j), (i, j + 1)):
                if n[0] < nx and n[1] < ny and ((i, j), n) not in edges and ((n, (i, j))) not in edges:
                    if rng.random() < cfg.loops:
                        carve_edge(i, j, *n)
    return _fit(solid, cfg)


def _rooms(rng: np.random.Generator, cfg: LayoutConfig) -> np.ndarray:
    """Rooms on a coarse lattice of slots, joined by corridors along a spanning tree plus loops."""
    nx, ny = max(2, round((cfg.width - 2) / 8)), max(2, round((cfg.height - 2) / 8))
    sx, sy = (cfg.width - 2) // nx, (cfg.height - 2) // ny  # slot size, ~8 cells
    solid = np.ones((cfg.height, cfg.width), bool)
    centres = {}
    for i in range(nx):
        for j in range(ny):
            # A room fills half to all but one cell of its slot: the last column/row stays wall.
            w, h = int(rng.integers(sx // 2, sx - 1)), int(rng.integers(sy // 2, sy - 1))
            x0 = 1 + i * sx + int(rng.integers(0, sx - w))
            y0 = 1 + j * sy + int(rng.integers(0, sy - h))
            solid[y0:y0 + h, x0:x0 + w] = False
            centres[i, j] = (y0 + h // 2, x0 + w // 2)
    c = cfg.corridor

    def corridor(a, b):
        (ya, xa), (yb, xb) = centres[a], centres[b]
        if rng.random() < 0.5:  # L-shaped: along x first, then along y (or the other way round)
            solid[ya:ya + c, min(xa, xb):max(xa, xb) + c] = False
            solid[min(ya, yb):max(ya, yb) + c, xb:xb + c] = False
        else:
            solid[min(ya, yb):max(ya, yb) + c, xa:xa + c] = False
            solid[yb:yb + c, min(xa, xb):max(xa, xb) + c] = False

    order = [(int(rng.integers(nx)), int(rng.integers(ny)))]
    seen = {order[0]}
    edges = set()
    while len(seen) < nx * ny:  # random spanning tree over the lattice (Prim-like growth)
        i, j = order[int(rng.integers(len(order)))]
        a, b = ((1, 0), (-1, 0), (0, 1), (0, -1))[int(rng.integers(4))]
        n = (i + a, j + b)
        if 0 <= n[0] < nx and 0 <= n[1] < ny and n not in seen:
            seen.add(n)
            order.append(n)
            edges.add(frozenset(((i, j), n)))
            corridor((i, j), n)
    for i in range(nx):
        for j in range(ny):
            for n in ((i + 1, j), (i, j + 1)):
                if n in centres and frozenset(((i, j), n)) not in edges and rng.random() < cfg.loops:
                    corridor((i, j), n)
    solid[[0, -1], :] = True
    solid[:, [0, -1]] = True
    return _fit(solid, cfg)


def _aisles(rng: np.random.Generator, cfg: LayoutConfig) -> np.ndarray:
    """A hall with parallel shelf rows (1 cell deep) broken by cross aisles."""
    solid = np.zeros((cfg.height, cfg.width), bool)
    aisle = cfg.corridor + 1
    horizontal = rng.random() < 0.5
    length = cfg.width if horizontal else cfg.height
    across = cfg.height if horizontal else cfg.width
    for r in range(1 + aisle, across - aisle - 1, aisle + 1):
        x = 1 + aisle
        while x < length - aisle - 1:
            seg = int(rng.integers(3, 8))
            end = min(x + seg, length - aisle - 1)
            if horizontal:
                solid[r, x:end] = True
            else:
                solid[x:end, r] = True
            x = end + int(rng.integers(2, 4)) if rng.random() < 0.5 + cfg.loops / 2 else end + 1
    _border(solid)
    return solid


def _open(rng: np.random.Generator, cfg: LayoutConfig) -> np.ndarray:
    """An open area with scattered 1x1 pillars and 2x2 blocks, kept >= corridor cells apart."""
    solid = np.zeros((cfg.height, cfg.width), bool)
    n = int(cfg.width * cfg.height / 28)
    gap = cfg.corridor + 1
    for _ in range(n * 4):
        if n <= 0:
            break
        s = 1 if rng.random() < 0.6 else 2
        x, y = int(rng.integers(gap, cfg.width - gap - s)), int(rng.integers(gap, cfg.height - gap - s))
        if not solid[y - gap:y + s + gap, x - gap:x + s + gap].any():
            solid[y:y + s, x:x + s] = True
            n -= 1
    _border(solid)
    return solid


def _border(solid: np.ndarray) -> None:
    solid[[0, -1], :] = True
    solid[:, [0, -1]] = True


def _fit(solid: np.ndarray, cfg: LayoutConfig) -> np.ndarray:
    """Crop or pad (with solid) to exactly (height, width)."""
    out = np.ones((cfg.height, cfg.width), bool)
    h, w = min(cfg.height, solid.shape[0]), min(cfg.width, solid.shape[1])
    out[:h, :w] = solid[:h, :w]
    _border(out)
    return out


_CARVERS = {"maze": _maze, "rooms": _rooms, "aisles": _aisles, "open": _open}


def _largest_component(free: np.ndarray) -> np.ndarray:
    """Keep only the largest 4-connected free region, so every free cell is reachable."""
    from scipy import ndimage

    labels, n = ndimage.label(free)
    if n <= 1:
        return free
    sizes = ndimage.sum(free, labels, index=np.arange(1, n + 1))
    return labels == (1 + int(np.argmax(sizes)))


def generate_layout(cfg: LayoutConfig, rng: np.random.Generator, n_walls: int, n_landmarks: int) -> Layout:
    """A layout with wall materials 1..n_walls and landmark materials n_walls+1..n_walls+n_landmarks."""
    if n_walls < 1:
        raise ValueError(f"need at least one wall material, got {n_walls}")
    free = _largest_component(~_CARVERS[cfg.style](rng, cfg))
    rows, cols = free.shape
    zones = rng.integers(1, n_walls + 1, size=(rows // cfg.zone + 1, cols // cfg.zone + 1))
    yy, xx = np.mgrid[0:rows, 0:cols]
    grid = np.where(free, 0, zones[yy // cfg.zone, xx // cfg.zone]).astype(np.int32)
    _place_landmarks(grid, rng, min(cfg.n_landmarks, n_landmarks), n_walls)
    return Layout(grid=grid, cell_size=cfg.cell_size, style=cfg.style)


def _place_landmarks(grid: np.ndarray, rng: np.random.Generator, count: int, n_walls: int) -> None:
    """Give `count` solid cells that face free space a distinct landmark material each, in random
    places kept apart (at least ~half the mean spacing of `count` points over the map)."""
    if count <= 0:
        return
    free = grid == 0
    faces = np.zeros(free.shape, np.int32)  # number of free 4-neighbours: visible faces
    faces[1:] += free[:-1]
    faces[:-1] += free[1:]
    faces[:, 1:] += free[:, :-1]
    faces[:, :-1] += free[:, 1:]
    cand = np.argwhere((grid > 0) & (faces > 0))
    if len(cand) == 0:
        return
    min_gap = 0.5 * np.sqrt(grid.size / count)
    chosen: list[np.ndarray] = []
    for i in rng.permutation(len(cand)):
        if all(np.abs(cand[i] - c).sum() >= min_gap for c in chosen):
            chosen.append(cand[i])
            if len(chosen) == count:
                break
    for k, (y, x) in enumerate(chosen):
        grid[y, x] = n_walls + 1 + k
