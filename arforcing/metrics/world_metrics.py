"""Metrics that do not reward blur, from models trained on one world's real training frames.

PSNR and SSIM prefer the average of the possible futures: a blurred frame, or the mean training
frame, scores higher than a sharp but slightly wrong one. Two metrics that do not:

- *Action fidelity*: an inverse-dynamics model (IDM, `inverse_dynamics`) trained on real
  consecutive frame pairs predicts the step action from a generated pair (frame k-1, frame k).
  Its error against the commanded action, in standard deviations of the training actions averaged
  over (dx, dy, dyaw), says whether the frames move as commanded. A still or blurred pair shows no
  motion and scores badly. The same error on the true future is the floor (the IDM's own error).
- *Distribution distance per horizon*: Fréchet and unbiased kernel distances (`feature_distance`)
  between generated and true frames, in the IDM encoder's feature space (standardised by the
  training frames' features). `idm_fd_ctx` compares (last context frame, frame) pairs. Blur
  and the mean frame leave the real frames' distribution. Copy-last frames are real, so the plain
  distance barely sees them, but as a continuation of their context they are wrong.

The models are trained once per world and stored with the run (`world_metrics.safetensors` +
`world_metrics.json`). They are versioned by `world_digest` (the world manifest, the training
datasets' registry entries, train splits and trajectories), and a metric model is refused on
another world:

    wm = train_world_metrics(root, ["world_office"], out_dir, seed=0)
    wm = load_world_metrics(out_dir, expected_digest=world_digest(root, wm.datasets))
    scores = wm.score_rollouts(generated, true, context_last, actions, spec)   # per horizon
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from arforcing.data.format import DatasetPaths, read_split
from arforcing.data.latent_cache import cache_trajectories, trajectories_digests
from arforcing.data.registry import DatasetSpec, get_dataset
from arforcing.metrics.feature_distance import frechet_distance, kernel_distance
from arforcing.metrics.inverse_dynamics import (
    IDMConfig,
    IDMTrainConfig,
    InverseDynamicsNet,
    build_pairs,
    normalized_to_metric,
    train_idm,
)
from arforcing.metrics.pixel import dequantize, quantize
from arforcing.utils import artifacts
from arforcing.utils.digest import sha256_file, verify_weights
from arforcing.utils.io import atomic_path, atomic_write_json

WEIGHTS_FILE, META_FILE = "world_metrics.safetensors", "world_metrics.json"
ACTION_ERROR, ACTION_FLOOR = "idm_action_error", "idm_action_floor"
# the same on (true frame s-1, generated frame s): does one generated step show the commanded motion from
# where the robot really was, without the rollout's earlier errors in the pair
ACTION_ERROR_COND = "idm_action_error_cond"
SET_METRICS = ("idm_fd", "idm_kid", "idm_fd_ctx")
_CHUNK = 256  # frames per forward pass when scoring


class WorldMismatchError(ValueError):
    """A metric model trained on one world is asked to score another."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr)


def _training_trajectories(root, datasets: Sequence[str], splits_dir=None, split: str = "train"):
    """[(trajectory, spec)] of every dataset's `split`, validated; errors name the file."""
    out = []
    for name in datasets:
        paths = DatasetPaths(root, name, splits_dir)
        split_file = paths.split_file(split)
        if not split_file.is_file():
            raise FileNotFoundError(f"{split_file}: the {split} split of dataset {name!r} does not exist")
        spec = get_dataset(name, root=root)
        out += [(t, spec) for t in cache_trajectories(paths, read_split(split_file))]
    return out


def world_digest(root, datasets: Sequence[str], splits_dir=None) -> str:
    """16 hex digits naming the data a metric model is trained on.

    It covers ROOT/world/manifest.json if present (the embedded world: seed, sizes, knobs, every
    environment, held-out ones too), and per training dataset its registry entry, train split and
    trajectories (names, lengths, poses, frame file sizes and times: the latent cache's digest).
    """
    if not datasets:
        raise ValueError("world_digest needs at least one training dataset")
    h = hashlib.sha256()
    manifest = Path(root) / "world" / "manifest.json"
    if manifest.is_file():
        h.update(json.dumps(json.loads(manifest.read_text(encoding="utf-8")), sort_keys=True).encode())
    for name in sorted(set(datasets)):
        paths = DatasetPaths(root, name, splits_dir)
        spec = get_dataset(name, root=root)
        trajs = [t for t, _ in _training_trajectories(root, [name], splits_dir)]
        h.update(json.dumps([name, spec.metric_waypoint_spacing, list(spec.action_min),
                             list(spec.action_max), spec.fps], default=str).encode())
        h.update(paths.split_file("train").read_bytes())
        h.update(trajectories_digests(trajs)[0].encode())
    return h.hexdigest()[:16]


class WorldMetrics:
    """A trained IDM with its action and feature statistics, and the scores built on it."""

    def __init__(self, net: InverseDynamicsNet, stats: dict[str, torch.Tensor], meta: dict, path: Path | None = None):
        self.net, self.meta, self.path = net.eval(), meta, path
        self.action_mean, self.action_std = stats["action_mean"].double(), stats["action_std"].double()
        self.feature_mean, self.feature_std = stats["feature_mean"].double(), stats["feature_std"].double()

    @property
    def world_digest(self) -> str:
        return self.meta["world_digest"]

    @property
    def datasets(self) -> tuple[str, ...]:
        return tuple(self.meta["datasets"])

    @property
    def image_size(self) -> int:
        return int(self.meta["idm"]["image_size"])

    @property
    def stride(self) -> int:
        return int(self.meta["idm"]["stride"])

    def identity(self) -> dict:
        """What the evaluation JSON records about the metric model."""
        keys = ("format", "world_digest", "datasets", "seed", "idm", "train", "weights_sha256", "validation")
        return {"dir": str(self.path) if self.path else None, **{k: self.meta.get(k) for k in keys}}

    def check_world(self, root, splits_dir=None) -> None:
        """Refuse data whose world digest differs from the one the metric model was trained on."""
        try:
            found = world_digest(root, self.datasets, splits_dir)
        except (FileNotFoundError, ValueError) as err:
            raise WorldMismatchError(f"world metrics {self.path}: trained on datasets {', '.join(self.datasets)} "
                                     f"(world digest {self.world_digest}), which {root} does not hold: {err}") from err
        if found != self.world_digest:
            raise WorldMismatchError(
                f"world metrics {self.path}: trained on world digest {self.world_digest} (datasets "
                f"{', '.join(self.datasets)}), but {root} has digest {found}; train metric models for this world "
                f"with `arforcing metrics train --data {root} --datasets {','.join(self.datasets)} --out DIR`")

    def _frames(self, images: torch.Tensor, what: str) -> torch.Tensor:
        s = self.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (3, s, s):
            raise ValueError(f"world metrics: {what} must be (N, 3, {s}, {s}) images in [-1, 1] (the resolution the "
                             f"metric model was trained at); got {tuple(images.shape)}")
        return dequantize(quantize(images.cpu()))  # 8-bit levels, as every other metric sees them

    @torch.no_grad()
    def predict_actions(self, prev: torch.Tensor, cur: torch.Tensor) -> np.ndarray:
        """(N, 3) metric step actions (metres, radians) the IDM reads from frame pairs `(N, 3, S, S)`."""
        prev, cur = self._frames(prev, "previous frames"), self._frames(cur, "frames")
        if len(prev) != len(cur):
            raise ValueError(f"world metrics: {len(prev)} previous frames for {len(cur)} frames")
        z = torch.cat([self.net(prev[i : i + _CHUNK], cur[i : i + _CHUNK]).double()
                       for i in range(0, len(cur), _CHUNK)])
        return (z * self.action_std + self.action_mean).numpy()

    def action_error(self, prev: torch.Tensor, cur: torch.Tensor, actions: np.ndarray | torch.Tensor,
                     spec: DatasetSpec) -> np.ndarray:
        """(N,) mean over (dx, dy, dyaw) of |IDM action - commanded action| / training std.

        `actions (N, 3)` are normalised step actions of `spec`'s dataset (what the model was fed).
        """
        commanded = normalized_to_metric(actions, spec).reshape(-1, 3)
        if len(commanded) != len(cur):
            raise ValueError(f"world metrics: {len(commanded)} actions for {len(cur)} frame pairs")
        diff = np.abs(self.predict_actions(prev, cur) - commanded) / self.action_std.numpy()
        return diff.mean(axis=1)

    @torch.no_grad()
    def features(self, images: torch.Tensor) -> np.ndarray:
        """(N, D) standardised encoder features of images `(N, 3, S, S)` (float64)."""
        x = self._frames(images, "images")
        feats = torch.cat([self.net.embed(x[i : i + _CHUNK]).double() for i in range(0, len(x), _CHUNK)]) \
            if len(x) else torch.zeros(0, self.net.feature_dim, dtype=torch.float64)
        return ((feats - self.feature_mean) / self.feature_std).numpy()

    def score_rollouts(self, generated: torch.Tensor, true: torch.Tensor, context_last: torch.Tensor,
                       actions: np.ndarray | torch.Tensor, spec: DatasetSpec,
                       steps: Sequence[int] | None = None) -> dict[str, list[float]]:
        """Every world metric at each of `steps` (1-based, default all) of B rollouts.

        generated, true (B, N, 3, S, S): the frames after steps 1..N; context_last (B, 3, S, S): the
        frame before step 1; actions (B, N, 3) the commanded normalised step actions. Returns
        {metric: [value per step]}: the action errors are means over the B rollouts.
        """
        b, n = true.shape[:2]
        if generated.shape != true.shape or tuple(context_last.shape) != (b, *true.shape[2:]):
            raise ValueError(f"score_rollouts: generated {tuple(generated.shape)}, true {tuple(true.shape)} and "
                             f"context_last {tuple(context_last.shape)} do not match (B, N, 3, S, S) / (B, 3, S, S)")
        steps = list(steps or range(1, n + 1))
        acts = torch.as_tensor(np.asarray(actions), dtype=torch.float64)
        ctx = self.features(context_last)
        out: dict[str, list[float]] = {name: [] for name in (ACTION_ERROR, ACTION_ERROR_COND, ACTION_FLOOR,
                                                             *SET_METRICS)}
        for s in steps:
            # (previous frame, frame): generated after generated, generated after true, true after true
            for name, before, frames in ((ACTION_ERROR, generated, generated), (ACTION_ERROR_COND, true, generated),
                                         (ACTION_FLOOR, true, true)):
                prev = context_last if s == 1 else before[:, s - 2]
                out[name].append(float(self.action_error(prev, frames[:, s - 1], acts[:, s - 1], spec).mean()))
            dist = set_distances(self.features(true[:, s - 1]), ctx, self.features(generated[:, s - 1]), ctx)
            for name in SET_METRICS:
                out[name].append(dist[name])
        return out


def set_distances(real: np.ndarray, real_ctx: np.ndarray, fake: np.ndarray, fake_ctx: np.ndarray) -> dict[str, float]:
    """Fréchet and kernel distances of frame features, and the Fréchet distance of (context, frame) pairs.

    real (N, D) with its contexts real_ctx (N, D); fake (M, D) with fake_ctx (M, D).
    """
    pair_real, pair_fake = np.concatenate([real_ctx, real], axis=1), np.concatenate([fake_ctx, fake], axis=1)
    return {"idm_fd": frechet_distance(real, fake), "idm_kid": kernel_distance(real, fake),
            "idm_fd_ctx": frechet_distance(pair_real, pair_fake)}


def _feature_scale(feats: torch.Tensor) -> torch.Tensor:
    """Per-dimension std of the training features, floored at a tenth of the median std.

    A unit that is (almost) never active on training frames would otherwise be divided by ~0 and
    dominate every distance the first time an unusual frame activates it.
    """
    std = feats.std(dim=0)
    return std.clamp_min(max(0.1 * float(std.median()), 1e-6))


def _validation(wm: WorldMetrics, root, datasets, splits_dir, image_size: int, stride: int, max_pairs: int) -> dict:
    """IDM error on the test splits of the training datasets, next to predicting the mean action."""
    try:
        trajs = _training_trajectories(root, datasets, splits_dir, split="test")
        pairs = build_pairs(trajs, image_size, stride, max_pairs)
    except (FileNotFoundError, ValueError) as err:
        return {"status": "skipped", "reason": str(err)}
    prev, cur = dequantize(pairs.frames[pairs.first]), dequantize(pairs.frames[pairs.second])
    z_true = (pairs.actions.double() - wm.action_mean) / wm.action_std
    pred = torch.from_numpy(wm.predict_actions(prev, cur))
    err = ((pred - pairs.actions.double()).abs() / wm.action_std).mean(dim=1)
    still = torch.from_numpy(wm.predict_actions(cur, cur))  # the pair a copy-last rollout shows
    err_still = ((still - pairs.actions.double()).abs() / wm.action_std).mean(dim=1)
    return {"status": "ok", "split": "test", "n_pairs": len(pairs), "action_error": float(err.mean()),
            "action_error_per_component": ((pred - pairs.actions).abs() / wm.action_std).mean(dim=0).tolist(),
            "mean_action_error": float(z_true.abs().mean()), "still_pair_action_error": float(err_still.mean())}


def train_world_metrics(data_root, datasets: Sequence[str], out_dir, seed: int = 0, *, image_size: int = 32,
                        stride: int = 1, steps: int = 1000, batch_size: int = 64, lr: float = 2e-3,
                        max_pairs: int = 40000, splits_dir=None, force: bool = False,
                        log: Callable[[str], None] = _log) -> WorldMetrics:
    """Train the metric models on `datasets`' train splits under `data_root`; store them in `out_dir`.

    A complete model already in `out_dir` for the same world digest and settings is loaded, not
    retrained; a different one is refused unless `force`.
    """
    datasets = tuple(dict.fromkeys(d.strip() for d in datasets if d.strip()))
    idm = IDMConfig(image_size=image_size, stride=stride)
    train = IDMTrainConfig(steps=steps, batch_size=batch_size, lr=lr, seed=seed, max_pairs=max_pairs)
    if steps < 1 or batch_size < 1 or stride < 1:
        raise ValueError(f"steps, batch_size and stride must be >= 1; got {steps}, {batch_size}, {stride}")
    digest = world_digest(data_root, datasets, splits_dir)
    out = Path(out_dir)
    wanted = {"world_digest": digest, "datasets": list(datasets), "idm": asdict(idm), "train": asdict(train)}
    if (out / META_FILE).is_file() and (out / WEIGHTS_FILE).is_file():
        old = json.loads((out / META_FILE).read_text())
        same = {k: old.get(k) for k in wanted} == json.loads(json.dumps(wanted))
        if same and not force:
            log(f"world metrics: {out} already holds these models (world digest {digest}); loading them")
            return load_world_metrics(out, expected_digest=digest)
        if not force:
            raise FileExistsError(f"{out}: holds world metrics of other data or settings (world digest "
                                  f"{old.get('world_digest')}); pass force=True / --force to replace them")
    started = time.process_time()
    pairs = build_pairs(_training_trajectories(data_root, datasets, splits_dir), image_size, stride, max_pairs)
    log(f"world metrics: training the IDM on {len(pairs)} frame pairs of {', '.join(datasets)} at {image_size}px")
    net, record = train_idm(pairs, idm, train, log=log)
    with torch.no_grad():
        x = dequantize(pairs.frames)
        feats = torch.cat([net.embed(x[i : i + _CHUNK]).double() for i in range(0, len(x), _CHUNK)])
    stats = {"action_mean": torch.tensor(record["action_mean"], dtype=torch.float64),
             "action_std": torch.tensor(record["action_std"], dtype=torch.float64),
             "feature_mean": feats.mean(dim=0), "feature_std": _feature_scale(feats)}
    meta = {**artifacts.manifest("world-metrics"), **wanted, "seed": seed, "training": {k: record[k] for k in ("n_pairs", "n_frames",
            "final_train_l1")}, "action_units": "metres, metres, radians (pose of frame k in frame k-1)",
            "cpu_seconds": round(time.process_time() - started, 1), "torch_threads": torch.get_num_threads()}
    wm = WorldMetrics(net, stats, meta, out)
    meta["validation"] = _validation(wm, data_root, datasets, splits_dir, image_size, stride, 4000)
    save_world_metrics(wm, out)
    return load_world_metrics(out, expected_digest=digest)


def save_world_metrics(wm: WorldMetrics, out_dir) -> None:
    """Weights and statistics as safetensors, then the JSON (whose presence marks a complete model)."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    tensors = {f"net.{k}": v.detach().contiguous() for k, v in wm.net.state_dict().items()}
    tensors.update({"stats.action_mean": wm.action_mean, "stats.action_std": wm.action_std,
                    "stats.feature_mean": wm.feature_mean, "stats.feature_std": wm.feature_std})
    (out / META_FILE).unlink(missing_ok=True)
    with atomic_path(out / WEIGHTS_FILE) as tmp:
        save_file(tensors, str(tmp))
    wm.meta["weights_sha256"] = sha256_file(out / WEIGHTS_FILE)
    atomic_write_json(out / META_FILE, wm.meta)


def load_world_metrics(path, expected_digest: str | None = None) -> WorldMetrics:
    """Load metric models from `path`; `expected_digest` (a `world_digest`) refuses another world's."""
    artifact = artifacts.resolve(path, "world-metrics")  # a path without world_metrics.json says how to train them
    path, meta, meta_file, weights_file = Path(path), artifact.meta, artifact.manifest, artifact.weights("model")
    if expected_digest is not None and meta.get("world_digest") != expected_digest:
        raise WorldMismatchError(f"{path}: these world metrics were trained on world digest "
                                 f"{meta.get('world_digest')} (datasets {meta.get('datasets')}), not on the expected "
                                 f"world {expected_digest}; train metric models for that world")
    from arforcing.models.checkpoint import read_safetensors

    if not isinstance(meta.get("weights_sha256"), str):
        raise ValueError(f"{meta_file}: no weights_sha256 record of {WEIGHTS_FILE} (a half-written model?); "
                         "train the metric models again")
    verify_weights(weights_file)  # against the weights_sha256 of META_FILE
    tensors = read_safetensors(weights_file)
    idm = meta["idm"]
    net = InverseDynamicsNet(IDMConfig(image_size=idm["image_size"], channels=tuple(idm["channels"]),
                                       head_channels=idm["head_channels"], stride=idm["stride"]))
    try:
        net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
    except RuntimeError as err:
        raise ValueError(f"{weights_file}: the weights do not fit the IDM described in {META_FILE} ({err})") from err
    stats = {k[6:]: v for k, v in tensors.items() if k.startswith("stats.")}
    return WorldMetrics(net, stats, meta, path)


__all__ = ["ACTION_ERROR", "ACTION_ERROR_COND", "ACTION_FLOOR", "SET_METRICS", "WorldMetrics", "WorldMismatchError", "load_world_metrics",
           "set_distances", "train_world_metrics", "world_digest"]
