"""The world metrics (`arforcing.metrics.world_metrics`) inside the visual evaluation, rollout mode.

For every stream (the model and each baseline) and horizon step s, a batch stores:
    metric/<stream>/idm_action_error (B, G, H)  IDM error on the pair (frame s-1, frame s) vs the commanded action
    metric/<stream>/idm_action_error_cond       the same on (true frame s-1, the stream's frame s)
    metric/model/idm_action_floor    (B, 1, H)  the same on the true frames: the IDM's own error
    idmfeat/gt (B, H, D), idmfeat/model (B, G, H, D), idmfeat/context (B, D)   encoder features
so the per-sample errors are aggregated like every per-image metric (bootstrap CIs, paired
comparisons) and the set distances are computed per horizon from the stored features at the end,
as FID is. Frame s-1 of step 1 is the last context frame. A copy-last stream shows the pair
(last context, last context) at every horizon, the mean-frame stream (mean, mean).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from arforcing.data.images import load_frames
from arforcing.metrics import WORLD_METRICS
from arforcing.metrics.world_metrics import (
    ACTION_ERROR, ACTION_ERROR_COND, ACTION_FLOOR, SET_METRICS, load_world_metrics, set_distances,
)

MODEL = "model"


class RolloutWorldMetrics:
    """A world's metric models, checked against the evaluation they are used in."""

    def __init__(self, path, cfg, plan, spec, image_size: int):
        if plan.mode != "rollout":
            raise ValueError("--world-metrics needs --mode rollout: action fidelity scores consecutive generated "
                             "frames, which time mode does not produce")
        if cfg.actions != "train":
            raise ValueError("--world-metrics needs --actions train: the IDM reads the true step motion, which the "
                             f"{cfg.actions!r} actions do not command")
        self.wm = load_world_metrics(path)
        self.wm.check_world(cfg.root, cfg.splits_dir)
        if self.wm.image_size != image_size:
            raise ValueError(f"world metrics {path} were trained at {self.wm.image_size}px but the model is evaluated "
                             f"at {image_size}px; train them with --image-size {image_size}")
        if self.wm.stride != plan.stride:
            raise ValueError(f"world metrics {path}: the IDM was trained on frame pairs {self.wm.stride} frame(s) "
                             f"apart, but a rollout step at {plan.rollout_fps} fps spans {plan.stride}; train it with "
                             f"--stride {plan.stride}")
        self.plan, self.spec, self.dataset = plan, spec, cfg.dataset

    def describe(self) -> dict:
        return {**self.wm.identity(), "evaluated_dataset_in_training": self.dataset in self.wm.datasets}

    def record(self) -> dict:
        """What identifies the metric models for the resumable work directory."""
        return {"world_digest": self.wm.world_digest, "weights_sha256": self.wm.meta.get("weights_sha256")}

    def metric_entries(self) -> dict[str, dict]:
        source = f"world metrics {self.wm.path} (world {self.wm.world_digest})"
        return {name: {"higher_is_better": info.higher_is_better, "per_sample": info.per_sample, "label": info.label,
                       "status": "ok", "source": source} for name, info in WORLD_METRICS.items()}

    @staticmethod
    def keep_steps(steps: Sequence[int]) -> list[int]:
        """Rollout steps (0-based) to keep: the scored ones and the step before each."""
        return sorted({*steps, *(s - 1 for s in steps if s > 0)})

    @staticmethod
    def split_kept(out: torch.Tensor, keep: Sequence[int] | None, steps: Sequence[int],
                   last_context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(frames at `steps`, frames one step earlier) from a rollout `out (B, len(keep) or N, 3, S, S)`."""
        at = {k: i for i, k in enumerate(keep)} if keep is not None else {k: k for k in range(out.shape[1])}
        scored = out[:, [at[s] for s in steps]]
        prev = torch.stack([last_context if s == 0 else out[:, at[s - 1]] for s in steps], dim=1)
        return scored, prev

    def _errors(self, prev: torch.Tensor, cur: torch.Tensor, actions: torch.Tensor) -> np.ndarray:
        """prev, cur (B, G, H, 3, S, S), actions (B, H, 3) -> (B, G, H)."""
        b, g, h = cur.shape[:3]
        acts = actions[:, None].expand(b, g, h, 3).reshape(-1, 3)
        return self.wm.action_error(prev.flatten(0, 2), cur.flatten(0, 2), acts, self.spec).reshape(b, g, h)

    def batch_arrays(self, batch, builder, pred: torch.Tensor, prev: torch.Tensor,
                     mean_frame: torch.Tensor | None, baselines: Sequence[str]) -> dict[str, np.ndarray]:
        """Shard arrays of one batch (see the module docstring); pred, prev (B, G, H, 3, S, S)."""
        b, h, p = len(batch.observations), len(self.plan.steps), self.plan
        actions = batch.y[:, [s - 1 for s in p.steps]]
        files = [builder.trajs[o.traj].frame_path(o.curr_time + (s - 1) * p.stride)
                 for o in batch.observations for s in p.steps]
        true_prev = load_frames(files, builder.image_size).unflatten(0, (b, h))
        true, last = batch.targets[:, None], batch.x_cond[:, -1]
        out = {f"metric/{MODEL}/{ACTION_ERROR}": self._errors(prev, pred, actions),
               f"metric/{MODEL}/{ACTION_ERROR_COND}": self._errors(true_prev[:, None].expand_as(pred), pred, actions),
               f"metric/{MODEL}/{ACTION_FLOOR}": self._errors(true_prev[:, None], true, actions)}
        still = {"copy_last": last, "mean_frame": mean_frame}
        for name in baselines:
            frames = still[name].expand(b, *still[name].shape[-3:])[:, None, None].expand(b, 1, h, -1, -1, -1)
            out[f"metric/{name}/{ACTION_ERROR}"] = self._errors(frames, frames, actions)
            out[f"metric/{name}/{ACTION_ERROR_COND}"] = self._errors(true_prev[:, None], frames, actions)
        out["idmfeat/gt"] = self.wm.features(batch.targets.flatten(0, 1)).reshape(b, h, -1)
        out["idmfeat/model"] = self.wm.features(pred.flatten(0, 2)).reshape(b, pred.shape[1], h, -1)
        out["idmfeat/context"] = self.wm.features(last)
        return out

    def set_results(self, merged: dict[str, np.ndarray], streams: Sequence[str], mean_frame: torch.Tensor | None,
                    horizons_s: Sequence[float]) -> dict[str, dict]:
        """{stream: {set metric: {"per_horizon": [...], ...}}} from the features of every shard."""
        real, ctx = merged["idmfeat/gt"], merged["idmfeat/context"]
        n = len(real)
        fakes = {"copy_last": lambda k: (ctx, ctx)}
        if mean_frame is not None:
            mean_feat = self.wm.features(mean_frame[None])
            fakes["mean_frame"] = lambda k: (np.repeat(mean_feat, n, axis=0), ctx)
        model = merged["idmfeat/model"]  # (n, G, H, D)
        fakes[MODEL] = lambda k: (model[:, :, k].reshape(-1, model.shape[-1]), np.repeat(ctx, model.shape[1], axis=0))
        out: dict[str, dict] = {}
        for stream in streams:
            rows: dict[str, list] = {name: [] for name in SET_METRICS}
            for k, sec in enumerate(horizons_s):
                if n < 2:
                    for name in SET_METRICS:
                        rows[name].append({"horizon_s": sec, "mean": None, "ci_low": None, "ci_high": None, "n": n,
                                           "note": "set distances need >= 2 observations"})
                    continue
                fake, fake_ctx = fakes[stream](k)
                for name, value in set_distances(real[:, k], ctx, fake, fake_ctx).items():
                    rows[name].append({"horizon_s": sec, "mean": value, "ci_low": None, "ci_high": None, "n": n})
            out[stream] = {name: {"per_horizon": r, "drift_per_doubling": None, "training_length_split": None}
                           for name, r in rows.items()}
        return out
