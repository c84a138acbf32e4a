"""Run logging on rank 0: DIR/metrics.jsonl, TensorBoard scalars under DIR/tb, a tqdm bar with ETA.

metrics.jsonl holds one JSON object per optimizer step (`step`, `loss`, `mse`, `vb`, per-AR-step
`loss_step_XX`, `grad_norm`, `lr`, `samples_per_s`, `frames_per_s`, ...). On resume, lines past
the checkpoint's step (written by the interrupted run after its last checkpoint) are dropped, so
the file lists every step exactly once.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from arforcing.utils.io import atomic_write_text

# metrics that are rates or bookkeeping rather than training signals go under their own TB group
_TB_GROUPS = {
    "lr": "opt/lr",
    "grad_norm": "opt/grad_norm",
    "samples_per_s": "speed/samples_per_s",
    "frames_per_s": "speed/frames_per_s",
    "len_traj_pred": "train/len_traj_pred",
}


def truncate_metrics(path: Path, last_step: int) -> None:
    """Keep only the lines of metrics.jsonl with step <= last_step (atomic rewrite)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill mid-write
            continue
        if record.get("step", math.inf) <= last_step:
            kept.append(line)
    atomic_write_text(path, "".join(f"{line}\n" for line in kept))


def read_metrics(path: str | Path) -> list[dict]:
    """All records of a metrics.jsonl file."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


class RunLogger:
    """Writes metrics for each optimizer step; inert on ranks other than 0."""

    def __init__(self, out_dir: Path, *, enabled: bool, start_step: int, max_steps: int,
                 tensorboard: bool = True, progress: bool = True):
        self.enabled = enabled
        self.tb = None
        self.bar = None
        if not enabled:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = out_dir / "metrics.jsonl"
        truncate_metrics(self.metrics_path, start_step)
        self.file = open(self.metrics_path, "a", encoding="utf-8")
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step hides events a killed run wrote past the checkpoint
            self.tb = SummaryWriter(str(out_dir / "tb"), purge_step=start_step + 1)
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=max_steps, initial=start_step, unit="step", dynamic_ncols=True)

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        record = {"step": step, **metrics}
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for key, value in metrics.items():
                if key.startswith("loss_step_"):
                    tag = f"ar/{key}"
                else:
                    tag = _TB_GROUPS.get(key, f"train/{key}")
                self.tb.add_scalar(tag, value, step)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{metrics['loss']:.4f}", refresh=False)

    def close(self) -> None:
        if not self.enabled:
            return
        self.file.close()
        if self.tb is not None:
            self.tb.close()
        if self.bar is not None:
            self.bar.close()
