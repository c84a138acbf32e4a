"""The kernel distance against its real-vs-real floor: a real set scores at the floor, a blurred one above it."""

from __future__ import annotations

import numpy as np
import pytest

from arforcing.metrics.feature_distance import kernel_distance, kid_against_floor


def _anisotropic(rng, n, d=48):
    scale = np.geomspace(3.0, 0.1, d)  # a few dominant directions, as encoder features have
    return rng.normal(size=(n, d)) * scale


def test_two_real_sets_score_at_the_floor_and_a_blurred_set_above_it():
    rng = np.random.default_rng(0)
    real, other_real = _anisotropic(rng, 120), _anisotropic(rng, 120)
    same = kid_against_floor(real, other_real, splits=100, seed=1)
    d = same["model_minus_floor"]
    assert d["ci_low"] < 0 < d["ci_high"] and abs(d["mean"]) < 0.5 * (d["ci_high"] - d["ci_low"])
    # blur: every sample pulled halfway to the mean, an under-dispersed set (it lowers the raw FD at small n)
    blurred = 0.5 * real + 0.5 * real.mean(axis=0)
    worse = kid_against_floor(real, blurred, splits=100, seed=1)
    assert worse["model_minus_floor"]["ci_low"] > 0 and worse["model"]["mean"] > same["model"]["mean"]
    # the floor is the same for both: it depends on the real set only
    assert worse["floor"] == same["floor"] and same["n_per_half"] == 60


def test_a_set_of_the_real_frames_themselves_is_not_below_the_floor():
    rng = np.random.default_rng(3)
    real = _anisotropic(rng, 80)
    res = kid_against_floor(real, real.copy(), splits=50)
    # halves never pair an observation with itself, so copying the truth is a perfect sampler, not better
    assert res["model"] == res["floor"] and res["model_minus_floor"]["mean"] == 0.0
    assert kernel_distance(real, real) == pytest.approx(kernel_distance(real, real.copy()))


def test_it_refuses_unpaired_sets():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="pairs rows by observation"):
        kid_against_floor(rng.normal(size=(10, 4)), rng.normal(size=(12, 4)))
