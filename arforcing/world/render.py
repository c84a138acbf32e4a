"""A vectorised numpy column raycaster: egocentric RGB frames from an exact continuous pose.

Geometry: the world is a grid of 1 x 1 cells (`cell_size` metres each); a cell with value k >= 1
is a solid block faced with material k - 1 and `wall_height` metres tall. The camera stands at
`eye_height`, looks along yaw (radians, counter-clockwise from +x, so image left = +yaw side) with
horizontal field of view `fov_deg` and square pixels. Walls, floor and ceiling are all textured;
floor and ceiling are perspective-correct, so forward motion streams their pattern past the camera.

Speed comes from doing everything per frame as a handful of whole-array operations:
- rays: for every column, the first `max_cells` crossings of x-grid lines and of y-grid lines are
  computed at once ((W, K) arrays); the first crossing that enters a solid cell is the hit, which
  is exact (no ray marching error);
- pixels: one flat index per pixel into a single *pre-shaded* texture atlas: every texel
  (walls | floor | ceiling or sky) is stored at `LEVELS` fog/light levels and both wall sides as
  packed RGBA uint8, so shading costs no per-pixel arithmetic: one gather of 32-bit words;
- anti-aliasing: render `supersample` x larger and box-average, so low-resolution frames show
  averaged structure instead of aliasing noise.
Light: colour * light(side) * att(d) + fog * (1 - att(d)) with att = exp(-d / fog_distance),
quantised to `LEVELS` steps (invisible after averaging and JPEG); the x- and y-facing walls get
different light so corners read as corners. Output is uint8; determinism is exact (integer
indexing of a fixed atlas), so the same pose gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arforcing.world.textures import TextureSet


@dataclass(frozen=True)
class Camera:
    """Output image and optics. `width`/`height` are output pixels (after supersampling)."""

    width: int = 64
    height: int = 64
    fov_deg: float = 90.0
    supersample: int = 2
    eye_height: float = 0.45  # metres; below the wall's mid-height, so more floor is visible

    def __post_init__(self) -> None:
        if self.width < 4 or self.height < 4:
            raise ValueError(f"Camera size must be >= 4 px, got {self.width}x{self.height}")
        if not 10.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"Camera.fov_deg must be in [10, 170], got {self.fov_deg}")
        if self.supersample not in (1, 2, 4):
            raise ValueError(f"Camera.supersample must be 1, 2 or 4, got {self.supersample}")


@dataclass(frozen=True)
class Lighting:
    """Per-environment light: fog colour and distance, ambient level, x/y wall contrast."""

    fog_color: tuple[float, float, float] = (0.6, 0.6, 0.62)
    fog_distance: float = 9.0  # metres at which att = 1/e
    brightness: float = 1.0
    side_contrast: float = 0.18  # y-facing walls are this much darker than x-facing walls


LEVELS = 64  # attenuation levels of the pre-shaded atlas


class Renderer:
    """Render frames of one grid world: `render(x, y, yaw) -> uint8 (height, width, 3)`.

    grid (rows = y cells, cols = x cells): 0 = free, k >= 1 = solid with material k - 1 of
    `textures.materials`. Positions are metres; cell (iy, ix) covers [ix, ix+1) x [iy, iy+1) cells.
    """

    def __init__(
        self,
        grid: np.ndarray,
        textures: TextureSet,
        camera: Camera,
        lighting: Lighting,
        *,
        cell_size: float = 1.0,
        wall_height: float = 1.0,
        max_cells: int = 24,
    ) -> None:
        grid = np.asarray(grid)
        n_mat = textures.n_walls + textures.n_landmarks
        if grid.ndim != 2 or grid.min() < 0 or grid.max() > n_mat:
            raise ValueError(
                f"grid must be 2-D with values in [0, {n_mat}], "
                f"got shape {grid.shape} range [{grid.min()}, {grid.max()}]"
            )
        if not (camera.eye_height > 0 and wall_height > camera.eye_height):
            raise ValueError(f"need 0 < eye_height < wall_height, got {camera.eye_height}, {wall_height}")
        self.grid = grid
        self.camera, self.lighting = camera, lighting
        self.cell_size, self.wall_height, self.max_cells = float(cell_size), float(wall_height), int(max_cells)
        # Pad the grid with solid cells (material 1) wide enough that no crossing within
        # max_cells can index outside it: then no per-ray bounds checks are needed.
        half_fov = np.radians(camera.fov_deg) / 2
        self._pad = int(np.ceil(self.max_cells / np.cos(half_fov))) + 2
        solid = np.pad(grid, self._pad, constant_values=1).astype(np.int32)
        self._rows, self._cols = solid.shape
        self._solid_flat = solid.ravel()
        self._build_atlas(textures)
        self._build_projection()

    # ------------------------------------------------------------------------------ set-up

    def _build_atlas(self, tex: TextureSet) -> None:
        mats = tex.materials
        t = mats.shape[1]
        if mats.shape[1:] != (t, t, 3) or tex.floor.shape != (t, t, 3) or t & (t - 1):
            raise ValueError(f"textures must be (T,T,3) with T a power of two, got {mats.shape[1:]}")
        self._sky = tex.ceiling_mode == "sky"
        want = (t, 4 * t, 3) if self._sky else (t, t, 3)
        if tex.ceiling.shape != want:
            raise ValueError(f"ceiling ({tex.ceiling_mode}) must be {want}, got {tex.ceiling.shape}")
        self._t = t
        base = np.concatenate([mats.reshape(-1, 3), tex.floor.reshape(-1, 3), tex.ceiling.reshape(-1, 3)])
        base = base.astype(np.float32) * self.lighting.brightness
        self._n_texels = base.shape[0]
        self._floor_off = mats.shape[0] * t * t
        self._ceil_off = self._floor_off + t * t
        att = (np.arange(LEVELS, dtype=np.float32) / (LEVELS - 1))[:, None, None]
        fog = np.asarray(self.lighting.fog_color, np.float32)
        shaded = []
        for light in (1.0, 1.0 - self.lighting.side_contrast):  # side 0: x-facing, 1: y-facing
            shaded.append(base[None] * (att * light) + (1.0 - att) * fog)
        rgb = np.clip(np.stack(shaded) * 255.0 + 0.5, 0, 255).astype(np.uint8)  # (2, L, N, 3)
        rgba = np.concatenate([rgb, np.full(rgb.shape[:-1] + (1,), 255, np.uint8)], axis=-1)
        self._atlas = np.ascontiguousarray(rgba).view(np.uint32).reshape(-1)
        self._floor_scale = t * self.cell_size / tex.floor_tile  # texels per cell unit
        self._ceil_scale = t * self.cell_size / tex.ceiling_tile

    def _level(self, att: np.ndarray) -> np.ndarray:
        return np.rint(np.clip(att, 0.0, 1.0) * (LEVELS - 1)).astype(np.int32)

    def _build_projection(self) -> None:
        cam, s = self.camera, self.camera.supersample
        w, h = cam.width * s, cam.height * s
        self._w, self._h = w, h
        focal = (w / 2) / np.tan(np.radians(cam.fov_deg) / 2)
        # tan of each column's ray angle, positive to the right of the optical axis.
        self._col_tan = (np.arange(w) + 0.5 - w / 2) / focal
        row_off = (np.arange(h) + 0.5 - h / 2) / focal  # positive below the horizon
        eye = cam.eye_height / self.cell_size
        top = (self.wall_height - cam.eye_height) / self.cell_size
        below = row_off > 0
        # Perpendicular distance (cell units) of the floor (below) or ceiling (above) per row.
        row_dist = np.where(below, eye, top) / np.abs(row_off)
        self._row_dist = row_dist
        t = self._t
        # Wall texel row of a pixel = (top + row_off * d) * texels_per_cell_height.
        tex_per_cell = t * self.cell_size / self.wall_height
        self._wall_row_a = np.float32(top * tex_per_cell)
        self._wall_row_b = (row_off * tex_per_cell).astype(np.float32)[:, None]
        # Floor/ceiling texel of a pixel: (p + dir * row_dist) * scale, per row.
        scale = np.where(below, self._floor_scale, self._ceil_scale)
        self._row_scale = scale
        self._row_step = (row_dist * scale).astype(np.float32)[:, None]
        att = np.exp(-row_dist * self.cell_size / self.lighting.fog_distance)
        level = self._level(att)
        if self._sky:
            level = np.where(below, level, LEVELS - 1)  # the sky is not fogged by distance
            self._col_angle = np.arctan(self._col_tan)
            rows = np.minimum(np.arange(h) * t // max(1, h // 2), t - 1)
            self._sky_base = (level * self._n_texels + self._ceil_off + rows * 4 * t).astype(np.int32)[:, None]
        self._below = below[:, None]
        self._row_base = (level * self._n_texels + np.where(below, self._floor_off, self._ceil_off))
        self._row_base = self._row_base.astype(np.int32)[:, None]
        self._k = np.arange(self.max_cells, dtype=np.float64)[None, :]
        self._ray_rows = np.arange(2 * w)
        # Flat-index strides of the (along-axis, other-axis) cell coordinates for the x-crossing
        # rays (first W) and the y-crossing rays (last W) of the batched cast.
        self._stride_p = np.concatenate([np.ones(w), np.full(w, self._cols)]).astype(np.int32)[:, None]
        self._stride_q = np.concatenate([np.full(w, self._cols), np.ones(w)]).astype(np.int32)[:, None]
        self._row_scale32 = self._row_scale.astype(np.float32)[:, None]
        self._shift = int(t).bit_length() - 1

    # ------------------------------------------------------------------------------- public

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the output frames."""
        return self.camera.height, self.camera.width

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        """uint8 (height, width, 3) frame seen from (x, y) metres, heading yaw radians."""
        px, py = x / self.cell_size + self._pad, y / self.cell_size + self._pad
        c, s = np.cos(yaw), np.sin(yaw)
        # Ray per column = forward + right * tan(angle), right = (s, -c). Not unit length on
        # purpose: the ray parameter is then the perpendicular (fisheye-free) distance.
        dx = c + s * self._col_tan
        dy = s - c * self._col_tan
        dist, mat, u, side = self._cast(px, py, dx, dy)
        return self._compose(px, py, yaw, dx, dy, dist, mat, u, side)

    # ----------------------------------------------------------------------------- internals

    def _cast(self, px, py, dx, dy):
        """Exact first solid hit per column: distance (W,), material (W,), face coordinate u,
        side (True: the face is normal to y).

        Both families of grid lines are handled in one (2W, K) batch: rows 0..W-1 walk the
        x = const lines (p = x, q = y), rows W..2W-1 the y = const lines (p = y, q = x).
        """
        w = self._w
        p = np.concatenate([np.full(w, px), np.full(w, py)])
        q = np.concatenate([np.full(w, py), np.full(w, px)])
        dp = np.concatenate([dx, dy])
        dq = np.concatenate([dy, dx])
        pos = dp > 0
        # A ray parallel to the lines never crosses them: a tiny direction *with the sign of the
        # step* puts every crossing far ahead (t ~ +1e12), never behind the camera.
        inv = 1.0 / np.where(np.abs(dp) < 1e-12, np.where(pos, 1e-12, -1e-12), dp)
        first = np.floor(p) + pos  # the first grid line ahead along p
        lines = first[:, None] + self._k * np.where(pos, 1.0, -1.0)[:, None]  # (2W, K)
        t = (lines - p[:, None]) * inv[:, None]
        cell_p = (lines - (~pos)[:, None]).astype(np.int32)  # the cell entered across the line
        # t is capped before locating q so a near-parallel ray stays inside the padding; hits
        # beyond max_cells are discarded below anyway.
        cell_q = (q[:, None] + np.minimum(t, self.max_cells) * dq[:, None]).astype(np.int32)
        vals = self._solid_flat.take(cell_p * self._stride_p + cell_q * self._stride_q)
        k = np.argmax(vals > 0, axis=1)
        t_hit, v_hit = t[self._ray_rows, k], vals[self._ray_rows, k]
        side = t_hit[w:] < t_hit[:w]
        dist = np.where(side, t_hit[w:], t_hit[:w])
        mat = np.where(side, v_hit[w:], v_hit[:w])
        # Coordinate along the face, mirrored so a texture reads left-to-right from either side.
        hx, hy = px + dist * dx, py + dist * dy
        u = np.where(side, hx - np.floor(hx), hy - np.floor(hy))
        u = np.where((side & (dy > 0)) | (~side & (dx < 0)), 1.0 - u, u)
        far = dist > self.max_cells  # nothing solid within range: the column shows fog
        return np.where(far, np.inf, dist), mat, u, side

    def _compose(self, px, py, yaw, dx, dy, dist, mat, u, side):
        t, sh = self._t, self._shift
        wall = dist[None, :] < self._row_dist[:, None]  # (H, W): the wall is nearer than the floor
        d = np.where(np.isfinite(dist), dist, 0.0)
        att = np.exp(-d * self.cell_size / self.lighting.fog_distance) * np.isfinite(dist)
        tcol = np.minimum((u * t).astype(np.int32), t - 1)
        level = self._level(att)
        col_base = ((side * LEVELS + level) * self._n_texels + (mat - 1) * (t * t) + tcol).astype(np.int32)
        trow = (self._wall_row_a + self._wall_row_b * d.astype(np.float32)[None, :]).astype(np.int32)
        wall_idx = (np.minimum(trow, t - 1) << sh) + col_base[None, :]
        # Floor and ceiling: the world point seen by each pixel, in texels (positive: padded).
        fx = (self._row_scale32 * np.float32(px) + self._row_step * dx.astype(np.float32)).astype(np.int32)
        fy = (self._row_scale32 * np.float32(py) + self._row_step * dy.astype(np.float32)).astype(np.int32)
        flat_idx = ((fy & (t - 1)) << sh) + (fx & (t - 1)) + self._row_base
        if self._sky:
            az = (yaw - self._col_angle) / (2 * np.pi)  # image right = smaller azimuth
            scol = ((az - np.floor(az)) * (4 * t)).astype(np.int32) % (4 * t)
            flat_idx = np.where(self._below, flat_idx, self._sky_base + scol[None, :])
        packed = self._atlas.take(np.where(wall, wall_idx, flat_idx))  # (H, W) RGBA words
        s = self.camera.supersample
        if s > 1:
            packed = _box_downsample(packed, s)
        return packed.view(np.uint8).reshape(self.camera.height, self.camera.width, 4)[..., :3].copy()


def _box_downsample(packed: np.ndarray, s: int) -> np.ndarray:
    """Average s x s blocks of packed RGBA uint32 pixels, (H, W) -> (H/s, W/s), with rounding.

    Channels are split into two words with 16-bit lanes (R,B and G,A); a lane holds the sum of
    up to 16 bytes without overflow, and for s a power of two the rounding shift followed by the
    byte mask divides each lane separately (bits shifted across lanes fall outside the mask).
    """
    mask = np.uint32(0x00FF00FF)
    out = []
    for lanes in (packed & mask, (packed >> np.uint32(8)) & mask):
        rows = sum(lanes[i::s] for i in range(s))  # rows first: contiguous slices are cheap
        acc = sum(rows[:, j::s] for j in range(s))
        half, shift = np.uint32((s * s // 2) * 0x00010001), np.uint32(2 * (s.bit_length() - 1))
        out.append(((acc + half) >> shift) & mask)
    return out[0] | (out[1] << np.uint32(8))
