"""Memory estimates of a training run and of an evaluation's sampling, made before anything is built or written.

`check_training_memory(cfg)` refuses a config whose estimate exceeds the memory available, naming
the fields that make it up, instead of a run that grows until the kernel kills it with no message.
The estimate is a lower bound (float32 values the run cannot do without), so it refuses only
what cannot fit:

- one batch: train.batch_size x (model.context_size + targets per sample) frames, each
  model.in_channels x model.input_size^2 latent values, or 3 x data.image_size^2 pixels when JPEGs
  are encoded on the fly; targets are data.goals_per_obs (parallel) or the schedule's rollout
  length; held once per data-loader process (data.num_workers + 1);
- decoded frames kept per process: data.cache_frames x 3 x data.image_size^2 (on the fly only);
- activations kept for the backward pass: batch x targets backpropagated at once (all of
  data.goals_per_obs for parallel supervision, one step for a rollout schedule) x (context + 1)
  frames x tokens per frame x hidden width x depth, at least 4 values each.

`check_sampling_memory` does the same for an evaluation's rollouts at once (`eval plan` /
`closed-loop`: batch x candidates x repeats rows, or --max-batch; `eval visual`: --batch-size):
the latents of each row and one transformer block's activations.

On CUDA the memory available is the device's free memory, elsewhere MemAvailable of /proc/meminfo
(no estimate where neither can be read).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from arforcing.config import Config, ConfigError

BYTES = 4  # float32
SAVED_PER_TOKEN = 4  # tensors a transformer block keeps per token and width for the backward pass


@dataclass(frozen=True)
class MemoryEstimate:
    parts: dict[str, int]  # what -> bytes

    @property
    def total(self) -> int:
        return sum(self.parts.values())


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**27 else f"{n / 2**20:.1f} MiB"


def targets_per_sample(cfg: Config) -> int:
    from arforcing.training.objectives import objective_class

    if cfg.objective.name == "parallel":
        return cfg.data.goals_per_obs
    return max(1, int(objective_class(cfg.objective.name).horizon(cfg.objective)))


def estimate_training_memory(cfg: Config) -> MemoryEstimate:
    from arforcing.models.registry import CDIT_SIZES

    m, d = cfg.model, cfg.data
    targets = targets_per_sample(cfg)
    on_the_fly = not d.latent_cache
    latent = m.in_channels * m.input_size**2
    pixels = 3 * d.image_size**2
    frame = max(latent, pixels) if on_the_fly else latent
    processes = d.num_workers + 1
    parts = {
        "batch (train.batch_size x (model.context_size + targets) frames, per data-loader process)":
            cfg.train.batch_size * (m.context_size + targets) * frame * BYTES * processes,
    }
    if on_the_fly and d.cache_frames:
        parts["decoded-frame cache (data.cache_frames, per process)"] = d.cache_frames * pixels * BYTES * processes
    size = CDIT_SIZES.get(m.name)
    if size:
        tokens = (m.input_size // size["patch_size"]) ** 2
        # parallel supervision backpropagates every target at once; a rollout schedule frees each
        # step's graph with its own backward, so one step's activations are alive at a time
        at_once = cfg.data.goals_per_obs if cfg.objective.name == "parallel" else 1
        parts["activations (train.batch_size x targets at once x (model.context_size + 1) frames)"] = (
            cfg.train.batch_size * at_once * (m.context_size + 1) * tokens * size["hidden_size"] * size["depth"]
            * SAVED_PER_TOKEN * BYTES)
    return MemoryEstimate(parts)


def available_memory(device: str) -> tuple[int, str] | None:
    """(bytes, what) of the memory a run on `device` can use, or None when it cannot be read."""
    if device in ("cuda", "auto"):
        try:
            import torch

            if torch.cuda.is_available():  # this rank's device under torchrun (no context on another GPU)
                free, _ = torch.cuda.mem_get_info(int(os.environ.get("LOCAL_RANK", "0")))
                return int(free), "free CUDA memory"
        except (ImportError, RuntimeError):
            pass
        if device == "cuda":
            return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable"
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_training_memory(cfg: Config, available: tuple[int, str] | None = None) -> MemoryEstimate:
    """Refuse (ConfigError naming the fields) a run whose lower-bound estimate exceeds the memory available."""
    estimate = estimate_training_memory(cfg)
    available = available if available is not None else available_memory(cfg.train.device)
    if available is None or estimate.total <= available[0]:
        return estimate
    biggest = max(estimate.parts, key=estimate.parts.get)
    lines = "\n".join(f"  {what}: {_gib(n)}" for what, n in estimate.parts.items())
    raise ConfigError(
        f"the run needs at least {_gib(estimate.total)} of memory, more than the {_gib(available[0])} available "
        f"({available[1]}):\n{lines}\nmost of it is the {biggest.split(' (')[0]}: lower train.batch_size, "
        f"data.goals_per_obs (now {cfg.data.goals_per_obs}), data.cache_frames or data.num_workers "
        "(the estimate is a lower bound; docs/reliability.md, Resources)")




def estimate_sampling_memory(checkpoint, rows: int, frames_per_row: int) -> MemoryEstimate | None:
    """A lower bound of the memory of sampling `rows` rollouts at once from `checkpoint` (a run or
    model directory), each holding its context plus `frames_per_row` latents: the latents, and one
    transformer block's activations (no gradients are kept). None when the architecture is unknown."""
    from arforcing.models.checkpoint import cdit_config
    from arforcing.utils.artifacts import resolve

    source = resolve(checkpoint, ("cdit", "checkpoint"))
    if source.kind != "cdit":
        return None  # a checkpoint written before config.json: the check is skipped
    c = cdit_config(source)
    tokens = (c.input_size // c.patch_size) ** 2
    latent = c.in_channels * c.input_size**2
    return MemoryEstimate({
        "latents (rows x (context + predicted) frames)": rows * (c.context_size + frames_per_row) * latent * BYTES,
        "activations of one block (rows x (context + 1) frames)":
            rows * (c.context_size + 1) * tokens * c.hidden_size * SAVED_PER_TOKEN * BYTES,
    })


def check_sampling_memory(checkpoint, rows: int, frames_per_row: int, device: str, fields: str,
                          available: tuple[int, str] | None = None) -> MemoryEstimate | None:
    """Refuse (ValueError naming the options in `fields`) sampling that cannot fit the memory available."""
    estimate = estimate_sampling_memory(checkpoint, rows, frames_per_row)
    available = available if available is not None else available_memory(device)
    if estimate is None or available is None or estimate.total <= available[0]:
        return estimate
    lines = "\n".join(f"  {what}: {_gib(n)}" for what, n in estimate.parts.items())
    raise ValueError(
        f"{rows} rollouts at once need at least {_gib(estimate.total)} of memory, more than the {_gib(available[0])} "
        f"available ({available[1]}):\n{lines}\nlower {fields} (the estimate is a lower bound; docs/reliability.md, "
        "Resources)")


__all__ = ["MemoryEstimate", "available_memory", "check_sampling_memory", "check_training_memory",
           "estimate_sampling_memory", "estimate_training_memory"]
