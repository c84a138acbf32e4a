"""Named texture sets: the look of each environment (walls, landmarks, floor, ceiling or sky).

`build_texture_set(name, seed, size, detail)` is a pure function of its arguments. The held-out
set ("catacomb") uses colours and patterns that no training set uses (warm stone, dark wood,
sandstone floor, vaulted dark ceiling), so zero-shot evaluation on it tests generalisation to an
unseen look as well as unseen layouts.
"""

from __future__ import annotations

import numpy as np

from arforcing.world import textures as tx
from arforcing.world.textures import TextureSet


def _landmarks(rng: np.random.Generator, t: int, n: int, colors) -> np.ndarray:
    shapes = tx.LANDMARK_SHAPES
    return np.stack([tx.landmark(rng, t, colors[k % len(colors)], shapes[k % len(shapes)]) for k in range(n)])


def _office(rng, t, d, n_lm):
    walls = [
        tx.panels(rng, t, tx._jitter(rng, (0.86, 0.8, 0.68)), d),
        tx.panels(rng, t, tx._jitter(rng, (0.62, 0.74, 0.86)), d),
        tx.blocks(rng, t, tx._jitter(rng, (0.72, 0.84, 0.7)), d),
        tx.stripes(rng, t, tx._jitter(rng, (0.78, 0.72, 0.86)), d),
        tx.panels(rng, t, tx._jitter(rng, (0.8, 0.8, 0.8)), d),
    ]
    floor = tx.tiles(rng, t, (0.42, 0.44, 0.52), (0.32, 0.34, 0.42), d)
    ceiling = tx.ceiling_panels(rng, t, (0.82, 0.82, 0.8), (1.0, 0.98, 0.88), d)
    return walls, floor, ceiling, "texture", 2.0, 2.4, tx.LANDMARK_COLORS


def _warehouse(rng, t, d, n_lm):
    walls = [
        tx.stripes(rng, t, tx._jitter(rng, (0.55, 0.58, 0.62)), d),
        tx.planks(rng, t, tx._jitter(rng, (0.72, 0.5, 0.28)), d),
        tx.blocks(rng, t, tx._jitter(rng, (0.6, 0.6, 0.55)), d),
        tx.planks(rng, t, tx._jitter(rng, (0.35, 0.45, 0.7)), d),
    ]
    floor = tx.ground(rng, t, (0.5, 0.5, 0.48), d, seams=2)
    ceiling = tx.ceiling_panels(rng, t, (0.28, 0.28, 0.3), (0.95, 0.9, 0.7), d)
    return walls, floor, ceiling, "texture", 2.0, 3.0, tx.LANDMARK_COLORS[::-1]


def _garden(rng, t, d, n_lm):
    walls = [
        tx.foliage(rng, t, tx._jitter(rng, (0.22, 0.48, 0.2)), d),
        tx.foliage(rng, t, tx._jitter(rng, (0.3, 0.55, 0.18)), d),
        tx.bricks(rng, t, tx._jitter(rng, (0.62, 0.6, 0.55)), d),
    ]
    floor = tx.ground(rng, t, (0.42, 0.5, 0.26), d)
    sky = tx.sky(rng, t, horizon=(0.78, 0.85, 0.92), zenith=(0.38, 0.56, 0.85))
    return walls, floor, sky, "sky", 2.0, 2.0, tx.LANDMARK_COLORS[1:] + tx.LANDMARK_COLORS[:1]


def _catacomb(rng, t, d, n_lm):
    walls = [
        tx.bricks(rng, t, tx._jitter(rng, (0.6, 0.36, 0.26)), d),
        tx.marble(rng, t, tx._jitter(rng, (0.76, 0.7, 0.6)), d),
        tx.planks(rng, t, tx._jitter(rng, (0.4, 0.26, 0.16)), d),
    ]
    floor = tx.tiles(rng, t, (0.66, 0.56, 0.4), (0.54, 0.44, 0.3), d, grout=0.1)
    ceiling = tx.ceiling_panels(rng, t, (0.25, 0.2, 0.18), (0.75, 0.55, 0.35), d)
    colors = ((0.95, 0.85, 0.1), (0.1, 0.8, 0.3), (0.9, 0.2, 0.5), (0.2, 0.6, 0.95), (1.0, 0.5, 0.2), (0.6, 0.3, 0.9))
    return walls, floor, ceiling, "texture", 1.5, 2.0, colors


_SETS = {"office": _office, "warehouse": _warehouse, "garden": _garden, "catacomb": _catacomb}
TEXTURE_SETS = tuple(_SETS)


def build_texture_set(name: str, seed: int | tuple[int, ...], size: int = 32, detail: int = 1,
                      n_landmarks: int = 6) -> TextureSet:
    """Texture set `name` ({office, warehouse, garden, catacomb}) with T = `size` texels.

    `seed` is an int or a tuple of ints (e.g. (world seed, environment key))."""
    if name not in _SETS:
        raise ValueError(f"unknown texture set {name!r}; expected one of {TEXTURE_SETS}")
    if size < 8 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two >= 8, got {size}")
    rng = np.random.default_rng([*np.atleast_1d(np.asarray(seed, dtype=np.int64)).tolist(), 0x7E57])
    walls, floor, ceiling, mode, floor_tile, ceil_tile, colors = _SETS[name](rng, size, detail, n_landmarks)
    return TextureSet(
        name=name,
        walls=np.stack(walls).astype(np.float32),
        landmarks=_landmarks(rng, size, n_landmarks, colors).astype(np.float32),
        floor=floor.astype(np.float32),
        ceiling=np.asarray(ceiling, np.float32),
        ceiling_mode=mode,
        floor_tile=floor_tile,
        ceiling_tile=ceil_tile,
    )
