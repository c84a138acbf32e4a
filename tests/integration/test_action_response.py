"""Action response in the visual evaluation: counterfactual rollouts from the same context and noise.

A model that ignores its action must score exactly 0 (same noise, same frames); the world's own
re-render of the mirrored path must score far above it on turning observations.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arforcing.data.registry import DatasetSpec
from arforcing.evaluation.action_response import COUNTERFACTUALS, counterfactual_actions, cumulative_turn
from arforcing.evaluation.visual import VisualEvalConfig, run_visual_eval
from arforcing.metrics import MetricSuite

SIZE = 16


class IgnoresAction:
    """Last context frame, faded, plus per-sample noise: the action never enters."""

    image_size, context_size, len_traj_pred = SIZE, 4, 8

    def identity(self):
        return {"label": "ignores its action", "checkpoint": None, "checkpoint_sha256": "0" * 64}

    def rollout(self, x_cond, actions, rel_t, generators, keep=None):
        n = actions.shape[1]
        noise = torch.stack([torch.randn((n, *x_cond.shape[2:]), generator=g) for g in generators])
        out = (torch.stack([x_cond[:, -1] * 0.97 ** (k + 1) for k in range(n)], dim=1) + 0.05 * noise).clamp(-1, 1)
        return out if keep is None else out[:, list(keep)]


class ShiftsWithYaw(IgnoresAction):
    """Rolls the last frame sideways by the cumulative commanded yaw: it responds to the action."""

    def identity(self):
        return {"label": "shifts with yaw", "checkpoint": None, "checkpoint_sha256": "1" * 64}

    def rollout(self, x_cond, actions, rel_t, generators, keep=None):
        turn = torch.cumsum(actions[..., 2], dim=1)
        frames = []
        for b in range(x_cond.shape[0]):
            frames.append(torch.stack([torch.roll(x_cond[b, -1], int(round(float(a) * 5)), dims=-1) for a in turn[b]]))
        out = torch.stack(frames)
        return out if keep is None else out[:, list(keep)]


def _run(pred, root, tmp_path, **kw):
    cfg = VisualEvalConfig(root=str(root), dataset="world_office", mode="rollout", fps=4, horizons=(1, 2),
                           metrics=("psnr",), steps=2, n_boot=200, video_samples=1, max_samples=6, **kw)
    return run_visual_eval(pred, cfg, tmp_path, suite=MetricSuite("psnr", verbose=False), progress=False)


def test_counterfactual_actions_mirror_and_stop():
    spec = DatasetSpec("w", 0.25)
    y = torch.tensor([[[0.1, 0.05, 0.2], [-0.2, -0.1, -0.05]]])
    m = counterfactual_actions(y, "mirrored", spec)
    assert torch.allclose(m[..., 0], y[..., 0]) and torch.allclose(m[..., 2], -y[..., 2])
    # dy is mirrored in spacing units: the default bounds (-4, 4) are symmetric, so normalised dy flips sign
    assert torch.allclose(m[..., 1], -y[..., 1], atol=1e-6)
    assert torch.allclose(counterfactual_actions(m, "mirrored", spec), y, atol=1e-6)
    z = counterfactual_actions(y, "zero", spec)
    lo, hi = spec.action_min, spec.action_max
    assert torch.allclose(z[..., 0], torch.tensor((0 - lo[0]) / (hi[0] - lo[0]) * 2 - 1))
    assert torch.count_nonzero(z[..., 1:]) == 0
    with pytest.raises(ValueError, match="unknown counterfactual"):
        counterfactual_actions(y, "reversed", spec)
    assert cumulative_turn(y, [0, 1])[0].tolist() == pytest.approx([0.2, 0.15])


def test_a_model_that_ignores_its_action_scores_zero_and_the_world_scores_high(smoke_world, tmp_path):
    res = _run(IgnoresAction(), smoke_world, tmp_path)
    resp = res["action_response"]
    model, world = resp["model"], resp["world"]
    for kind in COUNTERFACTUALS:
        for row in model[kind]["psnr_true_minus_cf_all"]:
            assert row["mean"] == 0.0 and row["ci_low"] == 0.0 and row["ci_high"] == 0.0
        assert all(r["mean"] == 0.0 for r in model[kind]["output_difference"])
    assert all(r["mean"] > 0 for r in model["frame_change"])  # it still "moves": the fade and the noise
    # the simulator's re-render along the true path matches the recorded frames up to JPEG; along the
    # mirrored path it does not, wherever the robot turns
    assert world is not None and resp["world_reference"]
    turning = [r for r in world["mirrored"]["psnr_true_minus_cf_turning"] if r["n"] > 0]
    all_rows = world["mirrored"]["psnr_true_minus_cf_all"]
    assert all_rows[-1]["mean"] > 5.0 and all_rows[-1]["ci_low"] > 0
    assert all(r["mean"] > 5.0 for r in turning)
    assert all(r["mean"] > 0.01 for r in world["mirrored"]["output_difference"])
    assert all(r["mean"] > 5.0 for r in world["zero"]["psnr_true_minus_cf_all"])
    # per-sample arrays for pooling over environments and seeds, and the report's counterfactual frames
    block = resp["per_sample"]
    assert len(block["uids"]) == res["n_observations"] and np.shape(block["psnr_mirrored"]) == (res["n_observations"], 2)
    example = np.load(tmp_path / res["examples"][0])
    assert example["model_mirrored"].shape == example["model"].shape == example["model_zero"].shape


def test_a_model_that_follows_its_yaw_responds(smoke_world, tmp_path):
    res = _run(ShiftsWithYaw(), smoke_world, tmp_path)
    model = res["action_response"]["model"]
    assert any(abs(r["mean"]) > 0.1 for r in model["mirrored"]["psnr_true_minus_cf_all"])
    assert all(r["mean"] > 0.01 for r in model["mirrored"]["output_difference"])
    assert all(r["mean"] > 0.01 for r in model["zero"]["output_difference"])


def test_action_response_is_skipped_with_a_reason(smoke_world, tmp_path):
    res = _run(IgnoresAction(), smoke_world, tmp_path, action_response=False)
    assert res["action_response"] == {"skipped": "turned off (action_response = False)"}


def test_counterfactuals_cover_only_the_horizons_asked_for(smoke_world, tmp_path):
    class Counting(IgnoresAction):
        lengths: list = []

        def rollout(self, x_cond, actions, rel_t, generators, keep=None):
            self.lengths.append(actions.shape[1])
            return super().rollout(x_cond, actions, rel_t, generators, keep)

    pred = Counting()
    res = _run(pred, smoke_world, tmp_path, action_response_max_s=1.0)
    resp = res["action_response"]
    assert resp["horizons_s"] == [1.0] and len(resp["model"]["mirrored"]["psnr_true_minus_cf_all"]) == 1
    assert np.shape(resp["per_sample"]["psnr_zero"]) == (res["n_observations"], 1)
    # the true rollout runs 8 steps (2 s); the counterfactuals of the scored batch only 4 (1 s)
    assert 8 in pred.lengths and pred.lengths.count(4) == 2
    with pytest.raises(ValueError, match="action_response_max_s"):
        _run(IgnoresAction(), smoke_world, tmp_path / "x", action_response_max_s=0.5)
