"""Demo profiles: every size, step count and evaluation budget of `arforcing demo`, as frozen dataclasses.

These dataclasses are a profile's schema: top-level keys of a profile file are `DemoProfile`'s fields, a
section (world, tokenizer, model, diffusion, train, eval) holds its dataclass's fields, and `arms` maps each
arm's name to its `ArmSpec` fields. Reading the files (`base:` chains, types, overrides, validation) is
`profile_files.py`; `get_profile(name_or_path, overrides)` there is the entry point. Every run is a
trainer config: the profile's base run (the pretraining) plus, for an arm, the arm's overlay of
`section.field=value` trainer overrides (`ArmSpec.overrides`); trainer options without a profile field go
through `train.trainer_overrides`. `budget_s` is each stage group's wall-time budget in seconds on the
reference machine (measured times: benchmarks/RESULTS.md, "Demo").
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from arforcing.config import DiffusionConfig, ModelConfig


@dataclass(frozen=True)
class WorldSpec:
    """`arforcing.world.generate.GenerateConfig` fields (None = the preset's value)."""

    preset: str = "quick"
    envs: tuple[str, ...] | None = None
    trajectories: int | None = None  # per training environment (held-out keeps the preset's ratio)
    frames: int | None = None
    size: int | None = None  # rendered frame height (width 4/3 of it)
    seed: int = 0


@dataclass(frozen=True)
class TokenizerSpec:
    name: str = "pixel"  # pixel | learned-vae
    image_size: int = 32  # square images fed to the tokenizer (after the 4:3 centre crop)
    resolution: int | None = None  # pixel: latent resolution (None = image_size)
    # learned-vae: `arforcing tokenizer train` options
    vae_channels: tuple[int, ...] = (32, 64, 128)
    vae_latent_channels: int = 4
    vae_steps: int = 1000
    vae_batch_size: int = 16
    vae_lr: float = 1e-3
    vae_kl_weight: float = 1e-4
    vae_edge_weight: float = 0.0
    vae_max_frames: int = 20000
    cache_dtype: str = "float16"


@dataclass(frozen=True)
class TrainSpec:
    """Optimisation shared by pretraining and every arm (an arm's overlay changes the rest).

    Defaults: the CPU recipe's optimiser (lr 2e-3, EMA 0.99) with NWM's parallel supervision:
    4 goals per context at offsets in [-16, 16] frames (4 s each way: NWM's +-64 frames scaled to
    the world's 100-frame trajectories), rel_t = offset / 128 as NWM computes it; 8 contexts x 4
    goals = 32 supervised frames per optimizer step.
    """

    lr: float = 2e-3
    warmup_steps: int = 100
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.99
    ema_warmup: bool = False
    batch_size: int = 8  # parallel: observations per optimizer step
    goals_per_obs: int = 4  # parallel: targets per observation -> batch_size * goals_per_obs frames
    min_goal: int = -16
    max_goal: int = 16
    pretrain_steps: int = 400
    fork_steps: int = 200  # optimizer steps of every forked arm (equal across arms)
    checkpoint_every: int = 100
    num_threads: int = 1  # the 2-core VM delivers about one core of throughput: 2 threads oversubscribe it
    # `section.field=value` overrides of the trainer config of every run (pretraining and arms), so
    # a recipe that needs a trainer option this profile has no field for drops in unchanged
    trainer_overrides: tuple[str, ...] = ()

    @property
    def frames_per_step(self) -> int:
        """Supervised target frames (gradient forwards) per optimizer step; every arm gets this many."""
        return self.batch_size * self.goals_per_obs


# metadata of a schema field added after runs were made with the schema: while it holds its default it is
# left out of stage digests and of a run directory's pinned profile, so those runs resume unchanged
ADDED = {"added": True}


@dataclass(frozen=True)
class ArmSpec:
    """One training arm: a trainer-config overlay on the profile's base run.

    overrides: `section.field=value` trainer overrides (objective, data sampling, model options).
    init: "pretrain" (forked from the seed's pretraining), "scratch", or the name of an earlier arm
        (forked from that arm's run of the same seed, e.g. Self Forcing from its ODE-regression warm
        start; a teacher the schedule builds from `init` then comes from the seed's pretraining).
    budget: "forwards" (the same model forwards as every other arm: a schedule with extra no-grad
        forwards runs fewer optimizer steps), "optimizer_steps" (the fork's steps, whatever they
        cost) or "generator_updates" (as many generator updates as the fork's steps: Self Forcing,
        whose generator steps on every `objective.generator_every`-th optimizer step).
    eval_context_noise_t: the context-noise level generated frames get during this arm's rollouts
        (0 = clean); a model trained with context noise is evaluated at a level it was trained on.
    eval_sampler / eval_steps: the sampler and chain this arm is evaluated with ("" = the profile's);
        a schedule trained for its own few-step sampler (Self Forcing's renoise) is evaluated with it.
    """

    name: str
    overrides: tuple[str, ...] = ()
    init: str = "pretrain"
    budget: str = field(default="forwards", metadata=ADDED)  # forwards | optimizer_steps | generator_updates
    role: str = "core"  # core (every seed) | ablation | lever (first `extra_seeds` seeds)
    label: str = ""
    eval_context_noise_t: int = 0
    eval_sampler: str = ""
    eval_steps: str = ""


@dataclass(frozen=True)
class EvalSpec:
    horizons_s: tuple[float, ...] = (1, 2, 4, 8, 16)
    modes: tuple[str, ...] = ("time", "rollout")
    rollout_fps: int = 4
    samples: int = 8  # observations per environment and mode
    goals_per_obs: int = 1  # time mode generations per observation
    metrics: tuple[str, ...] = ("psnr", "ssim", "lpips", "dreamsim", "fid")
    sampler: str = "ddim"
    steps: str = "trailing2"  # respaced chain: "trailing2" (t = 999, 499), "10", "250"; see diffusion.respace
    clip_denoised: bool = True  # clip x0 to [-1, 1] while sampling (the recipe; pixels live there)
    batch_size: int = 16
    n_boot: int = 2000
    video_samples: int = 2
    # open-loop planning
    plan_horizons_s: tuple[float, ...] = (2, 4)
    plan_samples: int = 4
    plan_cost: str = "auto"  # auto (lpips if its AlexNet weights are available, else latent) | latent | lpips
    plan_candidates: int = 16
    plan_elites: int = 4
    plan_repeats: int = 1
    plan_iters: int = 1
    plan_steps: str = "trailing2"  # sampler chain inside planning rollouts
    # closed loop in the world
    closed_loop_goals_s: tuple[float, ...] = (2,)  # goal distances (the goal = the pose k frames ahead)
    closed_loop_episodes: int = 2  # per environment and goal distance
    # arms that get planning and closed loop (() = every arm; the visual evaluation covers every arm)
    plan_arms: tuple[str, ...] = ()
    closed_loop_execute: int = 4  # planned steps executed before re-planning
    closed_loop_budget_factor: float = 2.0  # step budget = factor x goal frames
    # metric models that do not reward blur (arforcing.metrics.world_metrics), trained once per
    # world on the training environments' real frames: optimizer steps (0: not trained, not scored)
    world_metrics_steps: int = 1000
    # navigation policies beside the world model (arforcing.demo.policies): optimizer steps of the
    # CPU-sized GNM and NoMaD (0: no policy rows) and the NoMaD proposal counts ranked by the world model
    policy_steps: int = 0
    policy_proposals: tuple[int, ...] = (16, 32)
    # counterfactual-action rollouts (mirrored, zero motion) up to this horizon, s (0 = every horizon)
    action_response_max_s: float = 8.0
    eval_fork_point: bool = False  # also evaluate the pretrained checkpoint the arms start from
    heldout: bool = True  # also evaluate on the held-out environment(s)


@dataclass(frozen=True)
class SamplerVariant:
    """A second evaluation of trained runs under another sampler, in rollout mode, without planning: each
    evaluated arm A becomes `A@name`, paired with the other arms under the same variant."""

    name: str
    sampler: str = ""  # "" = eval.sampler
    steps: str = ""  # "" = eval.steps
    samples: int = 0  # observations per environment (0 = eval.samples)
    max_horizon_s: float = 0.0  # the horizons up to this (0 = every horizon)
    arms: tuple[str, ...] = ()  # () = the core arms and, when evaluated, the pretrained fork point
    seeds: int = 0  # the first N seeds (0 = every seed)


@dataclass(frozen=True)
class DemoProfile:
    name: str
    description: str
    world: WorldSpec
    tokenizer: TokenizerSpec
    model: ModelConfig
    diffusion: DiffusionConfig
    train: TrainSpec
    arms: tuple[ArmSpec, ...]
    eval: EvalSpec
    seeds: int = 1
    extra_seeds: int = 1  # seeds that also run the ablation / lever arms
    # one pretraining (seed 0) that every seed's arms fork from, as the paper fine-tunes the one NWM
    # checkpoint: seeds then vary the fine-tuning only (its data order and noise), not the base
    shared_pretrain: bool = False
    # paired differences A - B that lead the verdict, before every arm - parallel (A, B: arm names or
    # "pretrained"), e.g. AR Forcing against its ground-truth-context twin
    contrasts: tuple[tuple[str, str], ...] = ()
    # the same runs evaluated again under other samplers (sampler sensitivity); adding one extends a run
    sampler_variants: tuple[SamplerVariant, ...] = ()
    budget_s: dict[str, float] = field(default_factory=dict)

    def arm(self, name: str) -> ArmSpec:
        for a in self.arms:
            if a.name == name:
                return a
        raise ValueError(f"profile {self.name!r} has no arm {name!r}; arms: {[a.name for a in self.arms]}")

    def arms_for_seed(self, seed_index: int) -> tuple[ArmSpec, ...]:
        return tuple(a for a in self.arms if a.role == "core" or seed_index < self.extra_seeds)


# the stage groups of a run, the keys of `budget_s`
STAGE_GROUPS = ("world", "tokenizer", "latents", "world_metrics", "pretrain", "arms", "eval", "policies", "report")


def profile_dict(p: DemoProfile) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(p)))


def _added_at_default(obj, f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("added")) and getattr(obj, f.name) == f.default


def _digest_value(value) -> str:
    """How a dataclass inside a stage's inputs enters its digest: its repr, without the fields added to the
    schema later that hold their default (the repr the runs made before them were digested with)."""
    if dataclasses.is_dataclass(value):
        shown = [f for f in dataclasses.fields(value) if f.repr and not _added_at_default(value, f)]
        return f"{type(value).__qualname__}({', '.join(f'{f.name}={getattr(value, f.name)!r}' for f in shown)})"
    return str(value)


def pinned_dict(obj) -> dict:
    """`dataclasses.asdict` without the later-added fields that hold their default, at any depth."""
    out = {}
    for f in dataclasses.fields(obj):
        if _added_at_default(obj, f):
            continue
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            value = pinned_dict(value)
        elif isinstance(value, (list, tuple)):
            value = [pinned_dict(v) if dataclasses.is_dataclass(v) else v for v in value]
        out[f.name] = value
    return json.loads(json.dumps(out))


def section_digest(obj) -> str:
    """Short hash of a (nested) dataclass or JSON-able value: the fingerprint of a stage's inputs."""
    data = dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=_digest_value).encode()).hexdigest()[:16]
