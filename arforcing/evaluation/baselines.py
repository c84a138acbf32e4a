"""Trivial baselines, evaluated as "models" on exactly the samples the world model sees.

- `copy_last`: predict that nothing changes: every future frame = the last context frame.
- `mean_frame`: predict the average training image of the dataset (pixel mean of the train split
  at the evaluation resolution), the best constant prediction under squared error. A dataset
  without training frames (a zero-shot environment) takes the pooled mean of the datasets the
  model was trained on (`arforcing.data.mean_frame.pooled_mean_frame`): the constant prediction
  the training data supports.

A world model that does not beat both has not learned the dynamics; every table and
plot therefore shows them.
"""

from __future__ import annotations

from typing import Sequence

import torch

# the mean_frame baseline's prediction, a statistic of the training data (arforcing.data.mean_frame)
from arforcing.data.mean_frame import pooled_mean_frame  # noqa: F401

BASELINES = ("copy_last", "mean_frame")
BASELINE_LABELS = {"copy_last": "copy last context frame", "mean_frame": "mean training frame"}


def parse_baselines(names: str | Sequence[str]) -> tuple[str, ...]:
    """'copy_last,mean_frame' -> validated tuple; '' or 'none' -> (). Unknown names raise ValueError."""
    items = [n.strip().lower() for n in (names.split(",") if isinstance(names, str) else names)]
    items = [n for n in items if n and n != "none"]
    unknown = [n for n in items if n not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baseline(s) {', '.join(map(repr, unknown))}; valid baselines: {', '.join(BASELINES)}")
    return tuple(dict.fromkeys(items))


def copy_last(x_cond: torch.Tensor) -> torch.Tensor:
    """`x_cond (B, K, 3, H, W)` context images -> `(B, 3, H, W)` the prediction for every horizon."""
    if x_cond.dim() != 5:
        raise ValueError(f"copy_last expects context images (B, K, 3, H, W); got {tuple(x_cond.shape)}")
    return x_cond[:, -1]
