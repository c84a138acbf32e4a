"""Held-out diffusion loss during training (`train.eval_every`).

Every `eval_every` optimizer steps the model being trained is scored on a fixed set of held-out
samples: the standard diffusion loss (mse + vb, as in training) of each target frame given its
ground-truth context, at fixed timesteps and with fixed noise, so two runs' curves measure the
same thing and differ only by their weights:

- samples: up to `VAL_ITEMS` items, evenly spaced, of the parallel-supervision samples of the
  `test` split (NWM's sample definition: context + goal frames at the configured goal range),
  drawn with seed `VAL_SEED` whatever `train.seed` is. The same samples whatever the objective
  (AR Forcing's windows carry per-step actions, which a teacher-forced loss cannot use);
- timesteps: `VAL_BUCKETS` strata of [0, T), every target scored at the middle of each stratum,
  so the curve is not dominated by whichever t a random draw picked;
- noise: a function of (target index, stratum) only.

The result goes into the step's record in metrics.jsonl (and TensorBoard, under train/):
`val_loss` (mean over strata) and `val_loss_t<lo>_<hi>` per stratum.
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from arforcing.context import condition

VAL_SPLIT = "test"
VAL_ITEMS = 64
VAL_BUCKETS = 8
VAL_SEED = 0


def bucket_timesteps(num_timesteps: int, buckets: int = VAL_BUCKETS) -> list[tuple[int, int, int]]:
    """[(lo, hi, t)] strata [lo, hi) of [0, T) with t their middle timestep."""
    edges = [round(i * num_timesteps / buckets) for i in range(buckets + 1)]
    return [(lo, hi, (lo + hi - 1) // 2) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]


def metric_key(lo: int, hi: int) -> str:
    return f"val_loss_t{lo:03d}_{hi - 1:03d}"


def held_out_dataset(cfg: Any) -> Any:
    """Parallel-supervision samples of the test split, seeded with VAL_SEED (built like training's)."""
    from arforcing.config import apply_overrides
    from arforcing.training.data import build_dataset

    val_cfg = apply_overrides(copy.deepcopy(cfg), ["objective.name=parallel"], source="validation samples")
    val_cfg.data.split = VAL_SPLIT
    val_cfg.train.seed = VAL_SEED
    try:
        return build_dataset(val_cfg)["dataset"]
    except (FileNotFoundError, ValueError) as err:
        raise type(err)(f"train.eval_every = {cfg.train.eval_every} needs held-out samples from the "
                        f"{VAL_SPLIT!r} split: {err}") from err


class Validator:
    """Scores a model on a fixed held-out set; see the module docstring.

    dataset: map-style, parallel items `x_cond (K,C,H,W)`, `x_target (G,C,H,W)`, `y (G,3)`,
    `rel_t (G,)` (images when `tokenizer` is given: they are encoded once, with a fixed generator).
    """

    def __init__(self, dataset: Any, diffusion: Any, device: torch.device, *, batch_size: int,
                 tokenizer: Any = None, autocast_dtype: torch.dtype | None = None, max_items: int = VAL_ITEMS):
        if hasattr(dataset, "set_epoch"):
            dataset.set_epoch(0)
        n = len(dataset)
        if n == 0:
            raise ValueError("train.eval_every: the held-out set has no samples")
        count = min(n, max_items)
        self.indices = sorted({round(i * (n - 1) / max(count - 1, 1)) for i in range(count)})
        self.dataset, self.diffusion, self.device = dataset, diffusion, device
        self.batch_size, self.tokenizer, self.autocast_dtype = batch_size, tokenizer, autocast_dtype
        self.buckets = bucket_timesteps(diffusion.num_timesteps)
        self._items: list[dict] | None = None

    def _load(self) -> list[dict]:
        """The items as model inputs on the device (encoded once: the tokenizer does not train)."""
        if self._items is None:
            gen = torch.Generator(self.device).manual_seed(VAL_SEED)
            items = []
            for i in self.indices:
                item = {k: v.to(self.device) for k, v in self.dataset[i].items() if isinstance(v, torch.Tensor)}
                if self.tokenizer is not None:
                    for key in ("x_cond", "x_target"):
                        with torch.no_grad():
                            item[key] = self.tokenizer.encode(item[key], generator=gen)
                items.append(item)
            self._items = items
        return self._items

    @torch.no_grad()
    def evaluate(self, model: torch.nn.Module) -> dict[str, float]:
        """{"val_loss": mean, "val_loss_t<lo>_<hi>": per stratum} of `model` (left in its mode)."""
        items = self._load()
        was_training = model.training
        model.eval()
        sums = torch.zeros(len(self.buckets), dtype=torch.float64)
        count = 0
        try:
            for start in range(0, len(items), self.batch_size):
                chunk = items[start:start + self.batch_size]
                x_cond = torch.stack([c["x_cond"] for c in chunk])
                x0 = torch.cat([c["x_target"] for c in chunk])  # (N, C, H, W), N = sum of goals
                goals = [c["x_target"].shape[0] for c in chunk]
                with self._autocast():  # one conditioning serves every stratum
                    cond = condition(model, x_cond.repeat_interleave(torch.tensor(goals, device=self.device), dim=0),
                                     torch.cat([c["y"] for c in chunk]), torch.cat([c["rel_t"] for c in chunk]))
                kwargs = {"cond": cond}
                for b, (_, _, t) in enumerate(self.buckets):
                    noise = torch.cat([self._noise(start + j, b, c["x_target"].shape) for j, c in enumerate(chunk)])
                    tt = torch.full((x0.shape[0],), t, dtype=torch.long, device=self.device)
                    with self._autocast():
                        out = self.diffusion.training_losses(model, x0, tt, model_kwargs=kwargs, noise=noise)
                    sums[b] += out["loss"].double().sum().cpu()
                count += x0.shape[0]
        finally:
            model.train(was_training)
        per_bucket = (sums / count).tolist()
        metrics = {"val_loss": float(sum(per_bucket) / len(per_bucket))}
        metrics.update({metric_key(lo, hi): v for (lo, hi, _), v in zip(self.buckets, per_bucket)})
        return metrics

    def _noise(self, item: int, bucket: int, shape: torch.Size) -> torch.Tensor:
        # one stream per (held-out item, stratum): fixed whatever the model, the run or the batch size
        gen = torch.Generator().manual_seed(VAL_SEED * 1_000_003 + item * 1_009 + bucket)
        return torch.randn(tuple(shape), generator=gen).to(self.device)

    def _autocast(self):
        if self.autocast_dtype is None:
            return torch.autocast(self.device.type, enabled=False)
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)


def build_validator(trainer: Any) -> Validator:
    """The trainer's Validator: its `val_dataset` if it was given one, else the config's test split."""
    dataset = getattr(trainer, "val_dataset", None)
    if dataset is None:
        dataset = held_out_dataset(trainer.cfg)
    tokenizer = trainer.tokenizer if trainer.encode_frames else None
    return Validator(dataset, trainer.diffusion, trainer.env.device, batch_size=trainer.cfg.train.batch_size,
                     tokenizer=tokenizer, autocast_dtype=trainer.ctx.autocast_dtype)
