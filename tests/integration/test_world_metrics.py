"""World metrics: the inverse-dynamics action error and the feature-space distances.

The fixture is a tiny embedded world (one environment, 5 trajectories of 40 frames at 48x36) and an
IDM trained on its 3 training trajectories for 300 steps at 24 px (~10 CPU-s). So few pairs do not
make an IDM that generalises: the blur test therefore scores the training trajectories, where the
IDM is accurate, and asks whether the metrics then rank degraded predictions below the truth. How
the IDM does on held-out trajectories of a larger world is measured in docs/evaluation.md.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import scipy.linalg
import torch

from arforcing.data.format import DatasetPaths, read_split, write_split
from arforcing.metrics import WORLD_METRICS, parse_metric_names
from arforcing.metrics.feature_distance import frechet_distance, kernel_distance
from arforcing.metrics.world_metrics import (
    ACTION_ERROR,
    WorldMismatchError,
    load_world_metrics,
    train_world_metrics,
    world_digest,
)
from arforcing.metrics.world_probe import probe_world_metrics

ENV = "world_office"
SIZE = 24


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from arforcing.world.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("world")
    generate(GenerateConfig(out=root, preset="smoke", envs=(ENV,), trajectories=5, frames=40, size=36, progress=False))
    return root


@pytest.fixture(scope="module")
def metric_dir(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("metrics")
    train_world_metrics(world, [ENV], out, seed=0, image_size=SIZE, steps=300, batch_size=32, log=lambda m: None)
    return out


# --------------------------------------------------------------------------- distances
def _scipy_frechet(a, b):
    mu_a, mu_b = a.mean(0), b.mean(0)
    s_a, s_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = scipy.linalg.sqrtm(s_a @ s_b).real
    return float(((mu_a - mu_b) ** 2).sum() + np.trace(s_a + s_b - 2 * covmean))


def test_frechet_matches_scipy_and_a_set_is_at_distance_zero_from_itself():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 5))
    b = rng.normal(size=(30, 5)) @ rng.normal(size=(5, 5)) + 0.7
    assert frechet_distance(a, b) == pytest.approx(_scipy_frechet(a, b), rel=1e-7)
    assert frechet_distance(a, a) == pytest.approx(0.0, abs=1e-9)
    # rank-deficient covariances (fewer vectors than dimensions), as for small evaluation sets
    c, d = rng.normal(size=(6, 10)), rng.normal(size=(7, 10)) + 0.3
    assert frechet_distance(c, d) == pytest.approx(_scipy_frechet(c, d), rel=1e-5)
    with pytest.raises(ValueError, match="same D"):
        frechet_distance(a, c)


def test_kernel_distance_is_the_unbiased_mmd_and_near_zero_for_one_distribution():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(7, 3)), rng.normal(size=(5, 3)) + 0.5

    def k(x, y):
        return (x @ y / 3 + 1) ** 3

    xx = np.mean([k(a[i], a[j]) for i in range(7) for j in range(7) if i != j])
    yy = np.mean([k(b[i], b[j]) for i in range(5) for j in range(5) if i != j])
    xy = np.mean([k(x, y) for x in a for y in b])
    assert kernel_distance(a, b) == pytest.approx(xx + yy - 2 * xy, rel=1e-10)
    same = [kernel_distance(rng.normal(size=(50, 3)), rng.normal(size=(50, 3))) for _ in range(20)]
    shifted = kernel_distance(rng.normal(size=(50, 3)), rng.normal(size=(50, 3)) + 1.0)
    assert abs(np.mean(same)) < 0.1 * shifted


# --------------------------------------------------------------------------- the blur test
def test_blur_mean_frame_and_copy_last_score_worse_than_the_true_future(world, metric_dir):
    wm = load_world_metrics(metric_dir)
    res = probe_world_metrics(wm, world, ENV, steps=(1, 4, 8), split="train", every=1, blur_sigma=1.0)
    s = res["streams"]
    assert res["n_observations"] >= 60 and res["horizons_s"] == [0.25, 1.0, 2.0]
    # PSNR ranks the blurred frame and the mean frame above copy-last at 2 s: it rewards blur
    assert s["blurred"]["psnr"][2] > s["mean_frame"]["psnr"][2] > s["copy_last"]["psnr"][2]
    margin = {"idm_fd": 5.0, "idm_kid": 0.5, "idm_fd_ctx": 5.0}  # features have unit variance per dimension
    for k in range(3):
        floor = s["true_future"][ACTION_ERROR][k]
        for stream in ("blurred", "mean_frame", "copy_last", "other_future"):
            assert s[stream][ACTION_ERROR][k] > 2 * floor, (stream, k, s[stream][ACTION_ERROR][k], floor)
        for metric, m in margin.items():
            for stream in ("blurred", "mean_frame"):
                assert s[stream][metric][k] > s["true_future"][metric][k] + m, (metric, stream, k)
        assert s["true_future"]["idm_fd"][k] == pytest.approx(0, abs=1e-6)
        # real frames of the wrong moment: the plain distances cannot see it, the context pairs can
        assert s["other_future"]["idm_fd"][k] == pytest.approx(0, abs=1e-6)
        for stream in ("copy_last", "other_future"):
            assert s[stream]["idm_fd_ctx"][k] > margin["idm_fd_ctx"], (stream, k)


def test_score_rollouts_gives_every_metric_per_step_with_the_truth_at_the_floor(world, metric_dir):
    from arforcing.data.actions import step_actions
    from arforcing.data.format import load_trajectory
    from arforcing.data.images import load_frames
    from arforcing.data.registry import get_dataset

    wm, spec, paths = load_world_metrics(metric_dir), get_dataset(ENV, root=world), DatasetPaths(world, ENV)
    trajs = [load_trajectory(paths.traj_dir(n)) for n in read_split(paths.split_file("train"))]
    starts = [(t, c) for t in trajs for c in (0, 10, 20)]
    frames = torch.stack([load_frames([t.frame_path(c + k) for k in range(5)], SIZE) for t, c in starts])
    actions = np.stack([step_actions(t.position[c : c + 5], t.yaw[c : c + 5], spec) for t, c in starts])
    true, last = frames[:, 1:], frames[:, 0]
    exact = wm.score_rollouts(true, true, last, actions, spec)
    frozen = wm.score_rollouts(last[:, None].expand_as(true), true, last, actions, spec, steps=[2, 4])
    assert set(exact) == set(WORLD_METRICS) and all(len(v) == 4 for v in exact.values())
    assert exact["idm_action_error"] == exact["idm_action_floor"] == exact["idm_action_error_cond"]
    assert max(exact["idm_fd"]) == pytest.approx(0, abs=1e-6)
    # a frozen rollout seen after the true previous frame: the pair shows motion backwards, not the commanded one
    assert all(a > 2 * f for a, f in zip(frozen["idm_action_error_cond"], frozen["idm_action_floor"]))
    assert len(frozen["idm_fd_ctx"]) == 2
    assert all(a > 2 * f for a, f in zip(frozen["idm_action_error"], frozen["idm_action_floor"]))
    assert all(d > 1.0 for d in frozen["idm_fd_ctx"])
    with pytest.raises(ValueError, match=f"\\(N, 3, {SIZE}, {SIZE}\\)"):
        wm.features(torch.zeros(2, 3, SIZE + 4, SIZE + 4))


# --------------------------------------------------------------------------- determinism and storage
def test_same_seed_gives_bitwise_the_same_weights_and_scores(world, tmp_path):
    kw = dict(image_size=SIZE, steps=6, batch_size=8, log=lambda m: None)
    a = train_world_metrics(world, [ENV], tmp_path / "a", seed=3, **kw)
    b = train_world_metrics(world, [ENV], tmp_path / "b", seed=3, **kw)
    c = train_world_metrics(world, [ENV], tmp_path / "c", seed=4, **kw)
    assert (tmp_path / "a" / "world_metrics.safetensors").read_bytes() == (tmp_path / "b" / "world_metrics.safetensors").read_bytes()
    assert a.meta["weights_sha256"] != c.meta["weights_sha256"]
    x = torch.rand(4, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(0)) * 2 - 1
    y = torch.rand(4, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(1)) * 2 - 1
    np.testing.assert_array_equal(a.predict_actions(x, y), b.predict_actions(x, y))
    np.testing.assert_array_equal(a.features(x), b.features(x))
    meta = json.loads((tmp_path / "a" / "world_metrics.json").read_text())
    assert meta["world_digest"] == world_digest(world, [ENV]) and meta["train"]["seed"] == 3
    # the same request again reuses the stored models; other settings are refused without force
    again = train_world_metrics(world, [ENV], tmp_path / "a", seed=3, **kw)
    assert again.meta["weights_sha256"] == a.meta["weights_sha256"]
    with pytest.raises(FileExistsError, match="force"):
        train_world_metrics(world, [ENV], tmp_path / "a", seed=5, **kw)


def test_a_metric_model_is_refused_on_another_world(world, metric_dir, tmp_path):
    wm = load_world_metrics(metric_dir, expected_digest=world_digest(world, [ENV]))
    with pytest.raises(WorldMismatchError, match="world digest"):
        load_world_metrics(metric_dir, expected_digest="0" * 16)
    other = tmp_path / "other"
    shutil.copytree(world, other)
    paths = DatasetPaths(other, ENV)
    write_split(paths.split_file("train"), read_split(paths.split_file("train"))[:-1])  # other training data
    with pytest.raises(WorldMismatchError, match="arforcing metrics train"):
        wm.check_world(other)
    # a tampered weights file is refused
    broken = tmp_path / "broken"
    shutil.copytree(metric_dir, broken)
    data = bytearray((broken / "world_metrics.safetensors").read_bytes())
    data[-1] ^= 1
    (broken / "world_metrics.safetensors").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        load_world_metrics(broken)


def test_world_metric_names_are_not_suite_metrics():
    with pytest.raises(ValueError, match="--world-metrics"):
        parse_metric_names("psnr,idm_fd")
    assert set(WORLD_METRICS) == {"idm_action_error", "idm_action_error_cond", "idm_action_floor", "idm_fd", "idm_kid",
                                  "idm_fd_ctx"}


# --------------------------------------------------------------------------- in the visual evaluation
class _FadingPredictor:
    """A rollout that fades the last context frame a little more at every step (no model)."""

    image_size, context_size, len_traj_pred = SIZE, 2, 4

    def __init__(self):
        self.keeps = []

    def identity(self):
        return {"label": "fading stand-in", "checkpoint": None, "checkpoint_sha256": "0" * 64}

    def rollout(self, x_cond, actions, rel_t, generators, keep=None):
        self.keeps.append(keep)
        out = torch.stack([x_cond[:, -1] * 0.95 ** (k + 1) for k in range(actions.shape[1])], dim=1)
        return out if keep is None else out[:, list(keep)]


def test_visual_rollout_eval_reports_world_metrics_for_the_model_and_both_baselines(world, metric_dir, tmp_path):
    from arforcing.evaluation.visual import VisualEvalConfig, run_visual_eval
    from arforcing.metrics import MetricSuite

    # the train split: where the fixture's IDM is accurate (see the module docstring)
    cfg = VisualEvalConfig(root=str(world), dataset=ENV, mode="rollout", horizons=(1, 2), metrics=("psnr",),
                           n_boot=100, batch_size=2, video_samples=1, split="train", index="generate",
                           index_stride=6, world_metrics=str(metric_dir))
    pred = _FadingPredictor()
    res = run_visual_eval(pred, cfg, tmp_path, suite=MetricSuite("psnr", verbose=False), progress=False)
    assert res["world_metrics"]["world_digest"] == world_digest(world, [ENV])
    assert res["world_metrics"]["evaluated_dataset_in_training"] is True
    # the true rollout keeps each scored step and the one before; the counterfactual-action rollouts
    # (action response) only the scored steps
    keeps = [k for k in pred.keeps if k is not None]
    assert [2, 3, 6, 7] in keeps and all(k in ([2, 3, 6, 7], [3, 7]) for k in keeps)
    assert set(WORLD_METRICS) <= set(res["metrics"])
    n = res["n_observations"]
    for stream in ("model", "copy_last", "mean_frame"):
        results = res["models"][stream]["results"]
        for name in ("idm_action_error", "idm_fd", "idm_kid", "idm_fd_ctx"):
            rows = results[name]["per_horizon"]
            assert [r["horizon_s"] for r in rows] == [1.0, 2.0] and all(np.isfinite(r["mean"]) for r in rows)
        assert results["idm_action_error"]["per_horizon"][0]["n"] == n
    floor = res["models"]["model"]["results"]["idm_action_floor"]["per_horizon"]
    still = res["models"]["copy_last"]["results"]["idm_action_error"]["per_horizon"]
    assert all(f["mean"] < s["mean"] for f, s in zip(floor, still))
    assert "idm_action_error" in res["comparisons"]["model-copy_last"]
    # the same run with world metrics from another world is refused before any prediction
    other = tmp_path / "other_world"
    shutil.copytree(world, other)
    write_split(DatasetPaths(other, ENV).split_file("train"), read_split(DatasetPaths(other, ENV).split_file("train"))[:-1])
    with pytest.raises(WorldMismatchError):
        run_visual_eval(_FadingPredictor(), VisualEvalConfig(**{**cfg.__dict__, "root": str(other)}), tmp_path / "x",
                        suite=MetricSuite("psnr", verbose=False), progress=False)
    with pytest.raises(ValueError, match="rollout"):
        run_visual_eval(_FadingPredictor(), VisualEvalConfig(**{**cfg.__dict__, "mode": "time"}), tmp_path / "y",
                        suite=MetricSuite("psnr", verbose=False), progress=False)
