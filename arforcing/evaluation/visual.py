"""Visual long-horizon evaluation (NWM "time" and "rollout" modes) with trivial baselines.

    result = run_visual_eval(predictor, VisualEvalConfig(root=..., dataset=..., mode="rollout"), out_dir)

writes `out_dir/visual_<dataset>_<mode>.json` (schema in docs/evaluation.md) and returns it as a
dict. The model is anything implementing `Predictor` (a checkpoint: `CheckpointPredictor`); the
baselines `copy_last` and `mean_frame` are scored on exactly the same observations and horizons.

Order of work, so bad input fails fast: metric/baseline names -> horizons -> split and eval index
(every entry checked) -> checkpoint vs data compatibility -> metric weights -> mean training frame
-> the long loop. The loop writes one shard per batch (`utils.resume`; arrays in visual_results) and
skips observations already scored, so an interrupted run resumes where it stopped; a work directory
whose recorded configuration differs from the current one is refused instead of silently mixed.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import torch

from arforcing.data.format import DatasetPaths
from arforcing.data.registry import get_dataset
from arforcing.evaluation import action_response as ar
from arforcing.evaluation import visual_results as vr
from arforcing.evaluation.baselines import BASELINE_LABELS, copy_last, parse_baselines, pooled_mean_frame
from arforcing.evaluation.sharding import current_shard
from arforcing.evaluation.visual_samples import BatchBuilder, EvalBatch, frame_size, load_observations, make_plan
from arforcing.metrics import DEFAULT_METRICS, MetricSuite, MetricWeights, parse_metric_names
from arforcing.metrics.pixel import quantize
from arforcing.utils.io import atomic_path, atomic_write_json
from arforcing.utils.resume import NPZ, ResumeStore

SCHEMA = "arforcing.eval.visual/1"


class Predictor(Protocol):
    """A world model as the evaluation sees it (images in [-1, 1], one generator per sample)."""

    image_size: int
    context_size: int
    len_traj_pred: int | None  # training rollout length in frames; None = unknown

    def identity(self) -> dict: ...

    def predict_time(self, x_cond: torch.Tensor, y: torch.Tensor, rel_t: torch.Tensor,
                     generators: list[torch.Generator]) -> torch.Tensor:
        """x_cond (B, K, 3, S, S), y (B, 3), rel_t (B,) -> (B, 3, S, S)."""

    def rollout(self, x_cond: torch.Tensor, actions: torch.Tensor, rel_t: torch.Tensor,
                generators: list[torch.Generator], keep: Sequence[int] | None = None) -> torch.Tensor:
        """x_cond (B, K, 3, S, S), actions (B, N, 3), rel_t (1,) -> (B, len(keep) or N, 3, S, S)."""


@dataclass
class VisualEvalConfig:
    root: str
    dataset: str
    mode: str = "time"  # time | rollout
    fps: int = 4  # rollout frame rate (rollout mode)
    horizons: tuple[float, ...] = (1, 2, 4, 8, 16)  # seconds
    goals_per_obs: int | None = None  # generations per observation; None: 4 (time) / 1 (rollout)
    metrics: tuple[str, ...] = DEFAULT_METRICS
    baselines: tuple[str, ...] = ("copy_last", "mean_frame")
    sampler: str = "ddim"
    steps: int = 10
    seed: int = 0
    batch_size: int = 8  # observations per batch (and per shard)
    split: str = "test"
    splits_dir: str | None = None
    index: str | None = None  # None: the split's time.pkl/rollout.pkl if present, else generated
    index_stride: int = 16
    max_samples: int | None = None
    actions: str = "train"  # train | nwm_compat (rollout mode)
    n_boot: int = 2000
    save_images: bool = False
    video_samples: int = 2  # observations whose full prediction is kept for the report
    mean_frame_max: int = 4000
    # datasets (under `root`) whose train splits give the mean_frame baseline; () = the evaluated
    # dataset itself. A zero-shot environment has no train split: pass the training datasets.
    mean_frame_from: tuple[str, ...] = ()
    strict_metrics: bool = False  # a metric without weights is an error instead of being skipped
    world_metrics: str | None = None  # dir of `arforcing metrics train` models: IDM action error, feature distances
    # rollout mode: also roll out mirrored and zero-motion actions from the same context and noise
    # (evaluation.action_response), up to this horizon in seconds (0 = every horizon); each
    # counterfactual costs one more rollout of that length
    action_response: bool = True
    action_response_max_s: float = 0.0
    weights: MetricWeights = field(default_factory=MetricWeights)

    def goals(self) -> int:
        g = self.goals_per_obs if self.goals_per_obs is not None else (4 if self.mode == "time" else 1)
        if g < 1:
            raise ValueError(f"goals_per_obs must be >= 1, got {g}")
        return g


def sample_generators(seed: int, keys: Sequence[str]) -> list[torch.Generator]:
    """One generator per sample, seeded from (seed, key): results do not depend on batching."""
    gens = []
    for key in keys:
        digest = hashlib.sha256(f"{seed}|{key}".encode()).digest()
        gens.append(torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1)))
    return gens


def _fingerprint(obj: dict) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _uint8_hwc(images: torch.Tensor) -> np.ndarray:
    return quantize(images).permute(0, 2, 3, 1).numpy()


class _Evaluator:
    """State of one evaluation run; `run()` does the work (see module docstring)."""

    def __init__(self, predictor: Predictor, cfg: VisualEvalConfig, out_dir: Path, suite: MetricSuite | None,
                 command: str | None, progress: bool, device: str = "cpu"):
        self.p, self.cfg, self.out, self.command, self.progress = predictor, cfg, Path(out_dir), command, progress
        metric_names = parse_metric_names(cfg.metrics)  # unknown names fail before anything loads
        self.baselines = parse_baselines(cfg.baselines)
        self.spec = get_dataset(cfg.dataset, root=cfg.root)
        self.plan = make_plan(cfg.mode, cfg.horizons, self.spec.fps, cfg.fps if cfg.mode == "rollout" else None)
        self.goals = cfg.goals()
        self.paths = DatasetPaths(cfg.root, cfg.dataset, cfg.splits_dir)
        self.obs, self.trajs, self.index_info = load_observations(
            self.paths, self.plan, predictor.context_size, split=cfg.split, index=cfg.index,
            index_stride=cfg.index_stride, max_samples=cfg.max_samples)
        self._check_resolution()
        self.suite = suite if suite is not None else MetricSuite(metric_names, weights=cfg.weights, device=device)
        if cfg.strict_metrics and self.suite.skipped:
            raise ValueError("strict metrics: " + "; ".join(f"{k}: {v}" for k, v in self.suite.skipped.items()))
        if tuple(self.suite.names) != metric_names:
            raise ValueError(f"metric suite has {self.suite.names}, config asks for {metric_names}")
        self.work = self.out / "work" / f"{cfg.dataset}_{self.plan.name}"
        self.builder = BatchBuilder(self.spec, self.plan, self.trajs, predictor.image_size, predictor.context_size,
                                    cfg.actions)
        self.mean_frame = self.mean_info = None
        if "mean_frame" in self.baselines:
            sources = [DatasetPaths(cfg.root, d, cfg.splits_dir) for d in cfg.mean_frame_from or (cfg.dataset,)]
            self.mean_frame, self.mean_info = pooled_mean_frame(
                sources, predictor.image_size, max_frames=cfg.mean_frame_max, cache_dir=self.out / "work")
        self.streams = [vr.MODEL, *self.baselines]
        self.world = None
        if cfg.world_metrics:
            from arforcing.evaluation.visual_world_metrics import RolloutWorldMetrics

            self.world = RolloutWorldMetrics(cfg.world_metrics, cfg, self.plan, self.spec, predictor.image_size)
        self.response, self.response_skipped = None, None
        if not cfg.action_response:
            self.response_skipped = "turned off (action_response = False)"
        elif self.plan.mode != "rollout":
            self.response_skipped = "rollout mode only"
        elif cfg.actions != "train":
            self.response_skipped = (f"the {cfg.actions!r} actions are not the true step motion, so there is no "
                                     "motion to mirror; use --actions train")
        else:
            render, why = ar.world_path_renderer(cfg.root, cfg.dataset, self.trajs, self.plan, predictor.image_size)
            covered = [s - 1 for s, h in zip(self.plan.steps, self.plan.horizons_s)
                       if not cfg.action_response_max_s or h <= cfg.action_response_max_s]
            if not covered:
                raise ValueError(f"action_response_max_s = {cfg.action_response_max_s:g} is shorter than every "
                                 f"horizon {list(self.plan.horizons_s)}; pass 0 for every horizon")
            self.response = ar.ActionResponse(self.spec, covered, render, why)

    def _check_resolution(self) -> None:
        width, height = frame_size(next(iter(self.trajs.values())))
        s = self.p.image_size
        if width < s and height < s:
            raise ValueError(f"dataset {self.cfg.dataset!r} frames are {width}x{height}, smaller than the "
                             f"checkpoint's {s}x{s} input: evaluating would upsample every frame")

    # ------------------------------------------------------------------ resumability
    def _run_record(self) -> dict:
        cfg = asdict(self.cfg)
        for key in ("batch_size", "n_boot", "save_images", "video_samples", "strict_metrics", "weights",
                    "world_metrics"):
            cfg.pop(key)
        cfg["root"] = str(Path(cfg["root"]).resolve())
        # the weights hash identifies the model; where its files are spelled does not matter
        model = {k: v for k, v in self.p.identity().items() if k not in ("label", "checkpoint", "weights_file")}
        record = {"config": cfg, "model": model, "uids": [o.uid for o in self.obs],
                  "metrics": self.suite.describe(), "goals": self.goals}
        if self.world is not None:  # absent otherwise: work dirs of runs without world metrics stay valid
            record["world_metrics"] = self.world.record()
        return record

    def _open_store(self) -> ResumeStore:
        record = self._run_record()
        # the run.json files written so far carry this digest next to the record: keeping it keeps them resumable
        return ResumeStore(self.work, {"fingerprint": _fingerprint(record), **record}, NPZ,
                           shard_dir=self.work / "shards")

    # ------------------------------------------------------------------ one batch
    def _predict(self, batch: EvalBatch, keep_all: bool) -> tuple[torch.Tensor, torch.Tensor | None,
                                                                    torch.Tensor | None]:
        """Model images at every horizon `(B, G, H, 3, S, S)`, if keep_all all rollout steps, and
        with world metrics the frames one step before each horizon (rollout mode)."""
        b, g, plan = len(batch.observations), self.goals, self.plan
        x, keys = self._expanded(batch.x_cond), self._keys(batch.observations)
        if plan.mode == "time":
            per_h = []
            for h, sec in enumerate(plan.horizons_s):
                gens = sample_generators(self.cfg.seed, [f"{k}|{sec:g}s" for k in keys])
                y = self._expanded(batch.y[:, h])
                per_h.append(self.p.predict_time(x, y, batch.rel_t[h].expand(b * g), gens))
            return torch.stack(per_h, dim=1).unflatten(0, (b, g)), None, None
        steps = [s - 1 for s in plan.steps]
        keep = None if keep_all else (self.world.keep_steps(steps) if self.world else steps)
        out = self._rollout_fn(batch)(x, self._expanded(batch.y), keep)
        if self.world is not None:
            scored, prev = self.world.split_kept(out, keep, steps, x[:, -1])
        else:
            scored, prev = (out[:, steps] if keep_all else out), None
        return (scored.unflatten(0, (b, g)), (out.unflatten(0, (b, g)) if keep_all else None),
                prev.unflatten(0, (b, g)) if prev is not None else None)

    def _score(self, pred: torch.Tensor, target: torch.Tensor) -> dict[str, np.ndarray]:
        """pred (B, G, H, 3, S, S) vs target (B, H, 3, S, S) -> {metric: (B, G, H)}."""
        b, g, h = pred.shape[:3]
        tgt = target.unsqueeze(1).expand(b, g, *target.shape[1:])
        scores = self.suite.score_pairs(pred.flatten(0, 2), tgt.flatten(0, 2))
        return {k: v.reshape(b, g, h) for k, v in scores.items()}

    def _run_batch(self, batch: EvalBatch, video_uids: set[str]) -> None:
        uids = [o.uid for o in batch.observations]
        want_video = self.plan.mode == "rollout" and bool(video_uids.intersection(uids))
        pred, all_steps, prev = self._predict(batch, want_video)
        arrays: dict[str, np.ndarray] = {}
        streams = {vr.MODEL: pred}
        h = len(self.plan.horizons_s)
        if "copy_last" in self.baselines:
            streams["copy_last"] = copy_last(batch.x_cond)[:, None, None].expand(-1, 1, h, -1, -1, -1)
        if "mean_frame" in self.baselines:
            streams["mean_frame"] = self.mean_frame.expand(len(uids), 1, h, *self.mean_frame.shape)
        for name, images in streams.items():
            for metric, values in self._score(images, batch.targets).items():
                arrays[f"metric/{name}/{metric}"] = values
        if self.suite.fid_active:
            b = len(uids)
            arrays["feat/gt"] = self.suite.fid_features(batch.targets.flatten(0, 1)).reshape(b, h, -1)
            arrays["feat/model"] = self.suite.fid_features(pred.flatten(0, 2)).reshape(b, self.goals, h, -1)
            arrays["feat/copy_last"] = self.suite.fid_features(copy_last(batch.x_cond))
        if self.world is not None:
            arrays.update(self.world.batch_arrays(batch, self.builder, pred, prev, self.mean_frame, self.baselines))
        counterfactual_videos = {}
        if self.response is not None:
            arrays.update(self.response.batch_arrays(self._rollout_fn(batch), self._expanded(batch.x_cond),
                                                     self._expanded(batch.y), pred, batch.targets, batch.observations))
            if all_steps is not None:
                counterfactual_videos = self._counterfactual_videos(batch, video_uids)
        self._save_examples(batch, pred, all_steps, video_uids, counterfactual_videos)
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        self.store.add({uid: {k: v[i] for k, v in arrays.items()} for i, uid in enumerate(uids)})

    def _expanded(self, t: torch.Tensor) -> torch.Tensor:
        return t.repeat_interleave(self.goals, dim=0)

    def _keys(self, observations) -> list[str]:
        return [f"{o.uid}|g{j}" for o in observations for j in range(self.goals)]

    def _rollout_fn(self, batch: EvalBatch):
        """`(x, y, keep) ->` a rollout from the batch's context with the true rollout's noise (fresh
        generators, the same seeds)."""
        keys = self._keys(batch.observations)
        return lambda x, y, keep: self.p.rollout(x, y, batch.rel_t, sample_generators(self.cfg.seed, keys), keep)

    def _counterfactual_videos(self, batch: EvalBatch, video_uids: set[str]) -> dict[str, dict[str, np.ndarray]]:
        """uid -> {counterfactual: every rollout step of goal 0 (uint8)} for the report's videos."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for i, o in enumerate(batch.observations):
            if o.uid not in video_uids:
                continue
            one = EvalBatch([o], batch.x_cond[i : i + 1], batch.targets[i : i + 1], batch.y[i : i + 1], batch.rel_t)
            fn = self._rollout_fn(one)
            x, y = self._expanded(one.x_cond), self._expanded(one.y)
            out[o.uid] = {f"model_{kind}": _uint8_hwc(fn(x, ar.counterfactual_actions(y, kind, self.spec), None)[0])
                          for kind in ar.COUNTERFACTUALS}
        return out

    def _save_examples(self, batch: EvalBatch, pred: torch.Tensor, all_steps: torch.Tensor | None,
                       video_uids: set[str], counterfactual_videos: dict | None = None) -> None:
        """Keep context, GT and goal-0 predictions of the chosen observations (uint8) for the report
        (and, in rollout mode with action response, the goal-0 rollouts under the counterfactual actions)."""
        for i, o in enumerate(batch.observations):
            if o.uid in video_uids:
                if all_steps is not None:
                    gt_all = self.builder.build([o], with_rollout_frames=True).rollout_frames[0]
                    frames, model = gt_all, all_steps[i, 0]
                    labels = [f"{(k + 1) / self.plan.rollout_fps:g}s" for k in range(len(gt_all))]
                else:
                    frames, model = batch.targets[i], pred[i, 0]
                    labels = [f"{s:g}s" for s in self.plan.horizons_s]
                path = self.work / "examples" / f"{o.uid.replace(':', '_')}.npz"
                path.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(path) as tmp, open(tmp, "wb") as f:
                    np.savez(f, uid=np.array(o.uid), context=_uint8_hwc(batch.x_cond[i]), gt=_uint8_hwc(frames),
                             model=_uint8_hwc(model), labels=np.array(labels),
                             **(counterfactual_videos or {}).get(o.uid, {}))
            if self.cfg.save_images:
                from PIL import Image

                folder = self.out / "images" / f"{self.cfg.dataset}_{self.plan.name}" / o.uid.replace(":", "_")
                folder.mkdir(parents=True, exist_ok=True)
                for h, sec in enumerate(self.plan.horizons_s):
                    Image.fromarray(_uint8_hwc(batch.targets[i, h : h + 1])[0]).save(folder / f"{sec:g}s_gt.png")
                    for g in range(pred.shape[1]):
                        Image.fromarray(_uint8_hwc(pred[i, g, h : h + 1])[0]).save(folder / f"{sec:g}s_model_g{g}.png")

    # ------------------------------------------------------------------ the run
    def run(self) -> dict:
        """Under torchrun, batch k of the remaining work is rank k mod world_size's (evaluation.sharding)."""
        shard = current_shard()
        self.store = self._open_store()
        todo = [o for o in self.obs if o.uid not in self.store]
        video_uids = {o.uid for o in self.obs[: self.cfg.video_samples]}
        bs = max(1, self.cfg.batch_size)
        n_batches = (len(todo) + bs - 1) // bs
        if len(todo) < len(self.obs) and shard.is_main:
            print(f"resuming {self.work}: {len(self.obs) - len(todo)} of {len(self.obs)} observations already scored",
                  file=sys.stderr)
        from tqdm import tqdm

        show = self.progress and shard.is_main
        # a predictor that reports its rollout steps moves the bar per generated frame (a batch of
        # rollouts takes long); otherwise it moves per observation when a batch is done
        per_frame = show and self.plan.mode == "rollout" and hasattr(self.p, "on_frame")
        counterfactual = (self.response.steps[-1] + 1) * len(ar.COUNTERFACTUALS) if self.response else 0
        frames_per_obs = self.goals * (self.plan.n_steps + counterfactual)
        scale = frames_per_obs if per_frame else 1
        bar = tqdm(total=len(self.obs) * scale, initial=(len(self.obs) - len(todo)) * scale,
                   unit="frame" if per_frame else "obs", disable=not show,
                   desc=f"eval {self.cfg.dataset} {self.plan.name}", file=sys.stderr)
        if per_frame:
            self.p.on_frame = bar.update
        # batches are numbered over `todo`: every rank must have read the same finished observations
        # before any rank writes a shard
        shard.barrier()
        with torch.no_grad():
            for k in range(n_batches):
                if not shard.owns(k):
                    continue
                chunk = todo[k * bs : (k + 1) * bs]
                done = bar.n
                self._run_batch(self.builder.build(chunk), video_uids)
                bar.update(done + len(chunk) * scale - bar.n)  # exact at each batch's end (videos run extra frames)
        bar.close()
        if per_frame:
            self.p.on_frame = None
        shard.barrier()  # all shards are on disk; every rank merges them, rank 0 writes the JSON
        if shard.active:
            self.store.reload()
        result = self._finish(write=shard.is_main)
        shard.barrier()
        return result

    def _finish(self, write: bool = True) -> dict:
        cfg, plan = self.cfg, self.plan
        merged = vr.collect(self.store.records, [o.uid for o in self.obs])
        inside = plan.inside_training_length(self.p.len_traj_pred)
        mean_feat = None
        if self.suite.fid_active and self.mean_frame is not None:
            mean_feat = self.suite.fid_features(self.mean_frame[None])[0]
        results, comparisons = vr.aggregate(
            merged, horizons_s=plan.horizons_s, inside=inside, fid=self.suite.fid_active, mean_frame_feat=mean_feat,
            stream_names=self.streams, seed=cfg.seed, n_boot=cfg.n_boot)
        if self.world is not None:
            for stream, extra in self.world.set_results(merged, self.streams, self.mean_frame, plan.horizons_s).items():
                results[stream].update(extra)
        models = {vr.MODEL: {"kind": "model", **self.p.identity(), "results": results[vr.MODEL]}}
        response = {"skipped": self.response_skipped}
        if self.response is not None:
            response = {**self.response.describe(),
                        "horizons_s": list(plan.horizons_s[: len(self.response.steps)]),
                        **ar.results(merged, plan.horizons_s[: len(self.response.steps)], seed=cfg.seed,
                                     n_boot=cfg.n_boot),
                        "per_sample": ar.per_sample(merged)}
        for base in self.baselines:
            entry = {"kind": "baseline", "label": BASELINE_LABELS[base], "results": results[base]}
            if base == "mean_frame":
                entry["mean_frame"] = asdict(self.mean_info)
            models[base] = entry
        out = {
            "schema": SCHEMA,
            "dataset": cfg.dataset,
            "mode": plan.mode,
            "mode_name": plan.name,
            "split": cfg.split,
            "dataset_fps": plan.dataset_fps,
            "rollout_fps": plan.rollout_fps,
            # the model timesteps of one frame's sampler, first to last (the first should be T - 1)
            "sampler_timesteps": models[vr.MODEL].get("sampler_timesteps"),
            "horizons_s": list(plan.horizons_s),
            "horizon_frames": list(plan.frame_offsets),
            "horizon_steps": list(plan.steps),
            "len_traj_pred": self.p.len_traj_pred,
            "inside_training_length": inside,
            "n_observations": len(self.obs),
            "goals_per_obs": self.goals,
            "index": self.index_info,
            "metrics": {**self.suite.describe(), **(self.world.metric_entries() if self.world else {})},
            "world_metrics": self.world.describe() if self.world else None,
            "skipped_metrics": dict(self.suite.skipped),
            "models": models,
            "comparisons": comparisons,
            "action_response": response,
            # the world metrics' frame features per observation (goal 0), for distances pooled over
            # environments and seeds (summary.json's `distances`)
            "features": None if self.world is None else {
                "uids": [str(u) for u in merged["uids"]],
                "idm": {"gt": np.round(merged["idmfeat/gt"], 5).tolist(),
                        "model": np.round(merged["idmfeat/model"][:, 0], 5).tolist(),
                        "context": np.round(merged["idmfeat/context"], 5).tolist()}},
            "seeds": {"sample_seed": cfg.seed, "bootstrap_seed": cfg.seed, "n_boot": cfg.n_boot,
                      "per_sample_generators": "sha256(seed|uid|g<goal>[|<horizon>s]) -> torch.Generator"},
            "config": {**asdict(cfg), "goals_per_obs": self.goals},
            "command": self.command,
            "examples": sorted(str(p.relative_to(self.out)) for p in (self.work / "examples").glob("*.npz")),
            "versions": _versions(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "per_sample": vr.per_sample_block(merged, self.streams),
        }
        if write:
            atomic_write_json(self.out / f"visual_{cfg.dataset}_{plan.name}.json", out)
        return out


def _versions() -> dict:
    import platform

    import arforcing

    return {"arforcing": arforcing.__version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


def run_visual_eval(predictor: Predictor, cfg: VisualEvalConfig, out_dir: str | Path, *,
                    suite: MetricSuite | None = None, command: str | None = None, progress: bool = True,
                    device: str = "cpu") -> dict:
    """Evaluate `predictor` and the baselines; write and return the result dict (see module docstring).

    `suite` replaces the metric suite built from `cfg.metrics` (tests inject stand-in networks).
    """
    return _Evaluator(predictor, cfg, Path(out_dir), suite, command, progress, device).run()
