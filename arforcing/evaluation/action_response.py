"""Action response: does a rollout depend on the motion it is commanded?

A navigation world model answers "what will I see if I do this?". The visual evaluation therefore
rolls the model out, from the same context and with the same noise, under the true per-step
actions and under counterfactual ones:

    mirrored   dy -> -dy, dyaw -> -dyaw (in spacing units, then normalised again): a left turn
               becomes the same right turn; forward motion is unchanged
    zero       no motion at all (dx = dy = dyaw = 0)

and stores per observation and horizon (`B` observations, `G` goals, `H` horizons):

    ar/psnr/true, ar/psnr/<cf>           (B, G, H)  PSNR of each rollout against the true future
    ar/out_diff/<cf>                     (B, G, H)  mean |rollout(true) - rollout(cf)|
    ar/frame_change                      (B, G, H)  mean |rollout(true) - last context frame|
    ar/turn                              (B, H)     |sum of dyaw| from the context to the horizon (rad)

The response to a counterfactual is the paired difference PSNR(true) - PSNR(cf): 0 for a model that
ignores its action (same noise, same frames), large for one that follows it. It is reported on all
observations and on the turning ones (|sum dyaw| > `TURN_THRESHOLD_RAD` at that horizon), since a
mirrored straight drive is the same drive. `out_diff` next to `frame_change` says how much of the
motion the model shows depends on the action.

Where the dataset was made by `arforcing world generate`, the simulator drives each action sequence
from the observation's pose and renders what the robot sees (`ar/world_*`, `(B, H)`): the score a
model that followed its actions exactly would get, through the same image pipeline (the renders are
not JPEG-compressed, the ground truth is, so the true path's PSNR is high but finite). The simulator
stops the robot at walls, as it would stop a real one; the true actions replay the recorded path.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from arforcing.data.registry import DatasetSpec
from arforcing.evaluation import stats
from arforcing.metrics.pixel import psnr

COUNTERFACTUALS = ("mirrored", "zero")
TURN_THRESHOLD_RAD = 0.3
PREFIX = "ar/"


def counterfactual_actions(y: torch.Tensor, kind: str, spec: DatasetSpec) -> torch.Tensor:
    """Normalised per-step actions `(..., 3)` -> the `kind` counterfactual, normalised the same way."""
    lo = torch.as_tensor(spec.action_min, dtype=y.dtype)
    hi = torch.as_tensor(spec.action_max, dtype=y.dtype)
    xy = (y[..., :2] + 1) / 2 * (hi - lo) + lo  # spacing units
    yaw = y[..., 2:]
    if kind == "mirrored":
        xy = torch.stack([xy[..., 0], -xy[..., 1]], dim=-1)
        yaw = -yaw
    elif kind == "zero":
        xy, yaw = torch.zeros_like(xy), torch.zeros_like(yaw)
    else:
        raise ValueError(f"unknown counterfactual {kind!r}; expected one of {', '.join(COUNTERFACTUALS)}")
    return torch.cat([(xy - lo) / (hi - lo) * 2 - 1, yaw], dim=-1)


def cumulative_turn(y: torch.Tensor, steps: Sequence[int]) -> np.ndarray:
    """|sum of dyaw| over rollout steps 0..s for every scored step s: `(B, N, 3) -> (B, H)` radians."""
    total = torch.cumsum(y[..., 2].double(), dim=1)
    return total[:, list(steps)].abs().numpy()


def _mean_abs(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Mean absolute difference per image over the trailing (3, S, S) dims."""
    return (a.double() - b.double()).abs().mean(dim=(-3, -2, -1)).numpy()


def _psnr(pred: torch.Tensor, target: torch.Tensor) -> np.ndarray:
    """pred (..., 3, S, S) vs target of the same shape -> PSNR (...)."""
    lead = pred.shape[:-3]
    return psnr(pred.reshape(-1, *pred.shape[-3:]), target.reshape(-1, *target.shape[-3:])).reshape(lead).numpy()


class ActionResponse:
    """The counterfactual rollouts of one rollout-mode evaluation.

    steps: the 0-based rollout steps of the scored horizons this covers (the first H' of the
        evaluation's horizons; a longer rollout is not run for the counterfactuals).
    rollout: `(x_cond (B*G, K, ...), actions (B*G, n, 3), keep) -> (B*G, len(keep), 3, S, S)`, with
        the evaluation's own noise (the caller passes fresh generators seeded exactly as for the
        true rollout).
    world_paths: optional `(observations, actions (B, n, 3), steps) -> (B, len(steps), 3, S, S)`:
        the simulator driven by those normalised actions from each observation's pose, rendered at
        the given 0-based steps.
    """

    def __init__(self, spec: DatasetSpec, steps: Sequence[int],
                 world_paths: Callable[[list, str], torch.Tensor] | None = None, world_note: str = ""):
        self.spec, self.steps, self.world_paths, self.world_note = spec, list(steps), world_paths, world_note

    def describe(self) -> dict:
        return {"counterfactuals": {"mirrored": "dy -> -dy and dyaw -> -dyaw in spacing units (a left turn becomes a "
                                                "right turn)", "zero": "no motion (dx = dy = dyaw = 0)"},
                "response": "PSNR(rollout under the true actions) - PSNR(rollout under the counterfactual), paired "
                            "(same context, same noise), both against the true future",
                "turning": f"|sum of dyaw| > {TURN_THRESHOLD_RAD} rad from the context to the horizon",
                "turn_threshold_rad": TURN_THRESHOLD_RAD,
                "world_reference": "simulator re-render of each path" if self.world_paths else None,
                "world_reference_note": self.world_note or None}

    def batch_arrays(self, rollout: Callable, x: torch.Tensor, y: torch.Tensor, pred: torch.Tensor,
                     targets: torch.Tensor, observations: list) -> dict[str, np.ndarray]:
        """x, y: the true rollout's inputs (goal-expanded, B*G rows); pred (B, G, H, 3, S, S) its frames;
        targets (B, H, 3, S, S) the true future."""
        b, g = pred.shape[:2]
        tgt = targets.unsqueeze(1).expand_as(pred)
        last = x[:, -1].unflatten(0, (b, g)).unsqueeze(2).expand_as(pred)
        h = len(self.steps)
        pred, tgt, last, targets = pred[:, :, :h], tgt[:, :, :h], last[:, :, :h], targets[:, :h]
        out = {f"{PREFIX}psnr/true": _psnr(pred, tgt), f"{PREFIX}frame_change": _mean_abs(pred, last),
               f"{PREFIX}turn": cumulative_turn(y.unflatten(0, (b, g))[:, 0], self.steps)}
        n = self.steps[-1] + 1
        for kind in COUNTERFACTUALS:
            cf = rollout(x, counterfactual_actions(y[:, :n], kind, self.spec), self.steps).unflatten(0, (b, g))
            out[f"{PREFIX}psnr/{kind}"] = _psnr(cf, tgt)
            out[f"{PREFIX}out_diff/{kind}"] = _mean_abs(pred, cf)
        if self.world_paths is not None:
            y_obs = y[::g, :n]
            true = self.world_paths(observations, y_obs, self.steps)
            out[f"{PREFIX}world_psnr/true"] = _psnr(true, targets)
            out[f"{PREFIX}world_frame_change"] = _mean_abs(true, x[::g, -1].unsqueeze(1).expand_as(true))
            for kind in COUNTERFACTUALS:
                cf = self.world_paths(observations, counterfactual_actions(y_obs, kind, self.spec), self.steps)
                out[f"{PREFIX}world_psnr/{kind}"] = _psnr(cf, targets)
                out[f"{PREFIX}world_out_diff/{kind}"] = _mean_abs(true, cf)
        return out


# ------------------------------------------------------------------------------ aggregation
def _goal_mean(a: np.ndarray) -> np.ndarray:
    """(n, G, H) -> (n, H); (n, H) passes through."""
    return a.mean(axis=1) if a.ndim == 3 else a


def per_sample(merged: dict[str, np.ndarray]) -> dict | None:
    """Per-observation arrays (goal-averaged), for pooling across environments and seeds."""
    keys = [k for k in merged if k.startswith(PREFIX)]
    if not keys:
        return None
    return {"uids": [str(u) for u in merged["uids"]],
            **{k[len(PREFIX):].replace("/", "_"): _goal_mean(merged[k]).tolist() for k in sorted(keys)}}


def _row(values: np.ndarray, seed: int, n_boot: int) -> dict:
    if values.size == 0:
        return {"mean": None, "ci_low": None, "ci_high": None, "n": 0}
    return stats.bootstrap_means(values[:, None], seed=seed, n_boot=n_boot)[0].to_dict()


def response_rows(true: np.ndarray, cf: np.ndarray, turn: np.ndarray, horizons_s: Sequence[float], *,
                  seed: int, n_boot: int, turning_only: bool) -> list[dict]:
    """Per horizon: mean of PSNR(true) - PSNR(cf) with its bootstrap CI, over all or turning observations."""
    rows = []
    for h, sec in enumerate(horizons_s):
        keep = turn[:, h] > TURN_THRESHOLD_RAD if turning_only else np.ones(len(turn), dtype=bool)
        d = (true[:, h] - cf[:, h])[keep]
        rows.append({"horizon_s": sec, **_row(d[np.isfinite(d)], seed, n_boot)})
    return rows


def _mean_rows(values: np.ndarray, horizons_s: Sequence[float], seed: int, n_boot: int) -> list[dict]:
    return [{"horizon_s": sec, **_row(values[:, h], seed, n_boot)} for h, sec in enumerate(horizons_s)]


def results(merged: dict[str, np.ndarray], horizons_s: Sequence[float], *, seed: int, n_boot: int) -> dict | None:
    """The eval JSON's `action_response` results: the model's and, where rendered, the world's."""
    if f"{PREFIX}psnr/true" not in merged:
        return None
    turn = merged[f"{PREFIX}turn"]

    def block(prefix: str, change_key: str) -> dict:
        true = _goal_mean(merged[f"{PREFIX}{prefix}psnr/true"])
        out: dict = {"n_turning": [int((turn[:, h] > TURN_THRESHOLD_RAD).sum()) for h in range(len(horizons_s))]}
        for kind in COUNTERFACTUALS:
            cf = _goal_mean(merged[f"{PREFIX}{prefix}psnr/{kind}"])
            out[kind] = {
                "psnr_true_minus_cf_turning": response_rows(true, cf, turn, horizons_s, seed=seed, n_boot=n_boot,
                                                            turning_only=True),
                "psnr_true_minus_cf_all": response_rows(true, cf, turn, horizons_s, seed=seed, n_boot=n_boot,
                                                        turning_only=False),
                "output_difference": _mean_rows(_goal_mean(merged[f"{PREFIX}{prefix}out_diff/{kind}"]), horizons_s,
                                                seed, n_boot),
            }
        out["frame_change"] = _mean_rows(_goal_mean(merged[change_key]), horizons_s, seed, n_boot)
        return out

    res = {"model": block("", f"{PREFIX}frame_change")}
    res["world"] = block("world_", f"{PREFIX}world_frame_change") if f"{PREFIX}world_psnr/true" in merged else None
    return res


# ------------------------------------------------------------------------------ the world reference
def world_path_renderer(root, dataset: str, trajs: dict, plan, image_size: int
                        ) -> tuple[Callable[[list, torch.Tensor, Sequence[int]], torch.Tensor] | None, str]:
    """`(observations, actions, steps) -> (B, len(steps), 3, S, S)`: the dataset's simulator driven by
    each observation's normalised per-step actions from its recorded pose, or (None, why not) for a
    dataset that was not made by `arforcing world generate`."""
    from pathlib import Path

    from PIL import Image

    from arforcing.data.images import pil_to_model
    from arforcing.evaluation.closed_loop import world_factory_for

    if not (Path(root) / "world" / "manifest.json").is_file():
        return None, f"no simulator: {dataset!r} under {root} was not made by `arforcing world generate`"
    try:
        world_for = world_factory_for(root, dataset)
    except (ValueError, FileNotFoundError, KeyError) as err:
        return None, f"no simulator: {err}"
    if plan.stride != 1:
        return None, f"no simulator reference: a rollout step spans {plan.stride} frames, the simulator steps one"

    def render(observations: list, actions: torch.Tensor, steps: Sequence[int]) -> torch.Tensor:
        keep, frames = set(steps), []
        for o, acts in zip(observations, actions.double().numpy()):
            t, world = trajs[o.traj], world_for(o.traj)
            world.pose = np.array([*t.position[o.curr_time], float(t.yaw[o.curr_time])], dtype=np.float64)
            seen = []
            for k, a in enumerate(acts[: max(steps) + 1]):
                frame, _, _ = world.step(a, normalized=True)
                if k in keep:
                    seen.append(pil_to_model(Image.fromarray(frame), image_size))
            frames.append(torch.stack(seen))
        return torch.stack(frames)

    return render, ""
