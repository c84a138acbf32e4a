"""Distances between two sets of feature vectors: Fréchet distance and the unbiased kernel distance.

Both are set statistics (one number per pair of sets), computed in float64 numpy, deterministic.

- `frechet_distance(a, b)`: ||mu_a - mu_b||^2 + Tr(S_a + S_b - 2 (S_a S_b)^(1/2)), the distance of
  FID, for any feature space. The trace of the matrix square root is taken as the sum of the square
  roots of the eigenvalues of the symmetric PSD matrix S_a^(1/2) S_b S_a^(1/2) (same spectrum as
  S_a S_b), which is stable for the rank-deficient covariances of small sets.
- `kernel_distance(a, b)`: the unbiased estimate of the squared MMD with KID's polynomial kernel
  k(x, y) = (x.y / D + 1)^3 over the whole sets (no subsets), so it has no bias from the set size
  and can be slightly negative when both sets come from one distribution.
- `kid_against_floor(real, fake)`: the kernel distance of a generated set next to its floor, the
  distance between two halves of the real set at the same sample size, over random half splits of
  the observations (see its docstring). A set distance from a few dozen samples is dominated by
  its sampling noise; only its difference from that floor says anything.
"""

from __future__ import annotations

import numpy as np


def _check_sets(a: np.ndarray, b: np.ndarray, what: str, minimum: int) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"{what} needs two (N, D) feature arrays with the same D; got {a.shape} and {b.shape}")
    if len(a) < minimum or len(b) < minimum:
        raise ValueError(f"{what} needs at least {minimum} vectors per set; got {len(a)} and {len(b)}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError(f"{what}: the features contain NaN or inf")
    return a, b


def _psd_sqrt(s: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(s)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to `a (N, D)` and `b (M, D)` (N, M >= 2)."""
    a, b = _check_sets(a, b, "Fréchet distance", 2)
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    s_a, s_b = np.cov(a, rowvar=False).reshape(a.shape[1], -1), np.cov(b, rowvar=False).reshape(b.shape[1], -1)
    root_a = _psd_sqrt(s_a)
    middle = root_a @ s_b @ root_a
    tr_sqrt = np.sqrt(np.clip(np.linalg.eigvalsh((middle + middle.T) / 2), 0.0, None)).sum()
    value = float(((mu_a - mu_b) ** 2).sum() + np.trace(s_a) + np.trace(s_b) - 2.0 * tr_sqrt)
    # a set against itself is 0 up to rounding; rounding must not make a distance negative
    return max(value, 0.0)


def kernel_distance(a: np.ndarray, b: np.ndarray, degree: int = 3) -> float:
    """Unbiased squared MMD between `a (N, D)` and `b (M, D)` with k(x, y) = (x.y / D + 1)^degree."""
    a, b = _check_sets(a, b, "kernel distance", 2)
    d = a.shape[1]
    k_aa = (a @ a.T / d + 1.0) ** degree
    k_bb = (b @ b.T / d + 1.0) ** degree
    k_ab = (a @ b.T / d + 1.0) ** degree
    n, m = len(a), len(b)
    within_a = (k_aa.sum() - np.trace(k_aa)) / (n * (n - 1))
    within_b = (k_bb.sum() - np.trace(k_bb)) / (m * (m - 1))
    return float(within_a + within_b - 2.0 * k_ab.mean())


def kid_against_floor(real: np.ndarray, fake: np.ndarray, *, splits: int = 200, seed: int = 0,
                      level: float = 0.95, degree: int = 3) -> dict:
    """KID of `fake` against `real` beside the real-vs-real floor, at the same sample size.

    real, fake: `(n, D)`, row i of each from the same observation (the true future and the generated
    frame). Each of `splits` random half splits of the n observations into A and B (seeded) gives
        model = KID(real[A], fake[B])      floor = KID(real[A], real[B])
    both n/2 against n/2 and never pairing an observation with itself, so the floor is what a perfect
    sampler scores at this n. Returns {"model", "floor", "model_minus_floor"}: each the mean over the
    splits with the percentile interval of the split-to-split spread, plus n and splits. A set no
    better than the real one has model_minus_floor >= 0; "better than the floor" (below 0 beyond its
    interval) means a set closer to the real halves than they are to each other, which a set of
    blurred means can reach only when the features reward it.
    """
    real, fake = _check_sets(real, fake, "kid_against_floor", 4)
    if len(real) != len(fake):
        raise ValueError(f"kid_against_floor pairs rows by observation: got {len(real)} real and {len(fake)} generated")
    rng = np.random.default_rng(seed)
    n, half = len(real), len(real) // 2
    model, floor = [], []
    for _ in range(int(splits)):
        perm = rng.permutation(n)
        a, b = perm[:half], perm[half: 2 * half]
        model.append(kernel_distance(real[a], fake[b], degree))
        floor.append(kernel_distance(real[a], real[b], degree))
    model, floor = np.asarray(model), np.asarray(floor)
    alpha = (1.0 - level) / 2.0

    def row(values: np.ndarray) -> dict:
        lo, hi = np.quantile(values, [alpha, 1.0 - alpha])
        return {"mean": float(values.mean()), "ci_low": float(lo), "ci_high": float(hi)}

    return {"model": row(model), "floor": row(floor), "model_minus_floor": row(model - floor), "n": int(n),
            "n_per_half": int(half), "splits": int(splits)}


__all__ = ["frechet_distance", "kernel_distance", "kid_against_floor"]
