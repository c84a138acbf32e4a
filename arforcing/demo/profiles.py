"""Demo profiles: every size, step count and evaluation budget of `arforcing demo` in one place.

A profile is a tree of frozen dataclasses. `get_profile(name, overrides)` returns a profile with
dotted overrides applied (`--set train.lr=3e-4 --set model.name=CDiT-T/4`), parsed and type-checked
by the trainer's config engine (`arforcing.config.coerce`): one override syntax everywhere.
Trainer options without a profile field go through `train.trainer_overrides`.

Every run is a trainer config: the profile's base run (the pretraining: NWM-style parallel
supervision) plus, for an arm, the arm's overlay of `section.field=value` trainer overrides
(`ArmSpec.overrides`), the way `configs/paper/` overlays its base. The demo never names a
training schedule itself: an arm's objective is whatever its overlay selects. The run directory pins the profile (DIR/demo.json): resuming with a
different one is refused; `section_digest` fingerprints each stage's inputs.

Budgets: `budget_s` maps each stage group to its wall-time budget in seconds on the reference
machine (2-core CPU VM, no GPU; it delivers about one core of throughput, hence one intra-op
thread). Step counts come from measured step times (`benchmarks/demo_step_times.py --residual`:
CPU seconds per optimizer step of 32 supervised frames with the recipe model CDiT-M/8: parallel
0.119, AR Forcing L=8 0.202, L=16 0.301; inside the trainer ~0.14 / 0.21 with data loading). The
pipeline records wall and CPU time of every stage in summary.json and says when a stage overruns.
Measured on the old protocol (next-frame base, `ddim2`; seconds, wall / CPU, machine load ~1; see
benchmarks/RESULTS.md):

    stage group   mini budget  mini measured   quick budget  quick measured   full budget  full measured
    world              10         1 / 1             30          22 / 22          80          43 / 43
    latents             5         2 / 2             10           8 / 8           20          15 / 14
    pretrain           15         1 / 1            390         388 / 387       1700        2127 / 1659
    arms               20         1 / 1            250         244 / 243       4100        3961 / 3930
    eval               60         5 / 5            180         187 / 186       1200        1248 / 1245
    report             15         4 / 4             30          26 / 26          60         118 / 117
    total             126        14 / 14           891         875 / 872       7161        7511 / 7009

On the current protocol (NWM-style base, `trailing2`, world metrics, policies), on an idle VM (wall / CPU, s):
    quick: world 20/20, latents 9/9, world_metrics 51/50, pretrain 288/268, arms 223/218, eval 144/141,
           report 50/34; 785 s of stages (a clean-clone `make demo`: 16 min 7 s with the install, sharing
           the VM with `full`; on an idle VM 748 s of stages).
    full:  world 54/45, latents 28/19, world_metrics 77/70, pretrain 309/272, arms 1841/1786,
           eval 1723/1667, policies 622/574 (1,000 policy steps each), report 201/133; 4,854 s
           (1 h 21 min), sharing the VM with other jobs. The previous VM: 5,322 s with 400 policy steps.

(+ ~4 s of start-up per invocation. Under load ~8 from other jobs mini took 33 s. full's pretraining
shared the VM with another job, hence its wall > CPU; on an idle VM full needs about its CPU time.)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass, field, replace

from arforcing.config import DiffusionConfig, ModelConfig, coerce, parse_value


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


# The recipe's model and diffusion (docs/RESULTS.md, configs/world/recipe.yaml), as the trainer's own
# config sections; model.input_size / in_channels 0 = the tokenizer's latent geometry.
RECIPE_MODEL = ModelConfig(name="CDiT-M/8", input_size=0, in_channels=0, context_size=4, learn_sigma=False,
                           x0_residual=True)
RECIPE_DIFFUSION = DiffusionConfig(diffusion_steps=1000, noise_schedule="linear", parameterization="x0")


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


@dataclass(frozen=True)
class ArmSpec:
    """One training arm: a trainer-config overlay on the profile's base run.

    overrides: `section.field=value` trainer overrides (objective, data sampling, model options).
    init: "pretrain" (forked from the seed's pretraining) or "scratch".
    eval_context_noise_t: the context-noise level generated frames get during this arm's rollouts
        (0 = clean); a model trained with context noise is evaluated at a level it was trained on.
    eval_sampler / eval_steps: the sampler and chain this arm is evaluated with ("" = the profile's);
        a schedule trained for its own few-step sampler (Self Forcing's renoise) is evaluated with it.
    """

    name: str
    overrides: tuple[str, ...] = ()
    init: str = "pretrain"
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
    eval_fork_point: bool = False  # also evaluate the pretrained checkpoint the arms start from
    heldout: bool = True  # also evaluate on the held-out environment(s)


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
    budget_s: dict[str, float] = field(default_factory=dict)

    def arm(self, name: str) -> ArmSpec:
        for a in self.arms:
            if a.name == name:
                return a
        raise ValueError(f"profile {self.name!r} has no arm {name!r}; arms: {[a.name for a in self.arms]}")

    def arms_for_seed(self, seed_index: int) -> tuple[ArmSpec, ...]:
        return tuple(a for a in self.arms if a.role == "core" or seed_index < self.extra_seeds)


# ------------------------------------------------------------------------------- the profiles
AR = ("objective.name=ar_forcing",)
# the next-frame teacher-forcing schedule: one target per context, exactly one frame ahead
NEXT_FRAME = ("data.goals_per_obs=1", "data.min_goal=1", "data.max_goal=1")
# the context the evaluation feeds: its own chain (trailing 2-step DDIM), x0 clipped in every step
SAMPLER_CONTEXT = ("objective.context_source=sampler", "objective.sampler_chain=trailing2",
                   "objective.sampler_clip=true")

CORE_ARMS = (
    ArmSpec("parallel", label="continued NWM-style parallel"),
    ArmSpec("ar_L8", AR + ("objective.len_traj_pred=8",), label="AR Forcing L=8 (x0 at the training t)"),
)
FULL_CORE_ARMS = CORE_ARMS + (
    ArmSpec("ar_L8_sampler", AR + ("objective.len_traj_pred=8",) + SAMPLER_CONTEXT,
            label="AR Forcing L=8, sampler context"),
    ArmSpec("next_frame", NEXT_FRAME, label="next-frame teacher forcing"),
)
FULL_EXTRA_ARMS = (
    ArmSpec("ar_L4", AR + ("objective.len_traj_pred=4",), role="ablation", label="AR Forcing L=4"),
    ArmSpec("ar_L16", AR + ("objective.len_traj_pred=16",), role="ablation", label="AR Forcing L=16"),
    ArmSpec("ar_scratch_L8", AR + ("objective.len_traj_pred=8",), init="scratch", role="ablation",
            label="AR Forcing L=8 from scratch"),
    ArmSpec("ar_L8_capped", AR + ("objective.len_traj_pred=8", "objective.context_source=x0_capped_t"),
            role="lever", label="AR Forcing L=8, x0 at t<=150"),
    # trained with generated frames noised to t_c ~ U{0..100}; rolled out at the middle of that range
    ArmSpec("ar_L8_ctxnoise", AR + ("objective.len_traj_pred=8", "objective.context_noise_max_t=100",
                                    "model.context_noise_embed=true"),
            role="lever", label="AR Forcing L=8, context noise t<=100", eval_context_noise_t=50),
    # Self Forcing (DMD) from the same base at the same forward-pass compute, evaluated with its own
    # few-step sampler (configs/world/self_forcing.yaml holds the CPU learning rates)
    ArmSpec("self_forcing_L8", ("objective.name=self_forcing", "objective.len_traj_pred=8",
                                "objective.critic_lr=1e-4", "optim.lr=5e-5", "optim.betas=[0.0, 0.999]",
                                "optim.weight_decay=0.01"),
            role="lever", label="Self Forcing L=8 (DMD)", eval_sampler="renoise", eval_steps="trailing4"),
)

MINI = DemoProfile(
    name="mini",
    description="tiny sizes for the slow-marked end-to-end test (< 3 min on the 2-core VM)",
    world=WorldSpec(preset="smoke", trajectories=4, frames=40, size=32),
    tokenizer=TokenizerSpec(image_size=16),
    model=replace(RECIPE_MODEL, name="CDiT-N/4"),
    diffusion=replace(RECIPE_DIFFUSION, diffusion_steps=100),
    train=TrainSpec(batch_size=4, goals_per_obs=2, min_goal=-8, max_goal=8, pretrain_steps=12, fork_steps=6,
                    warmup_steps=2, checkpoint_every=6, ema_decay=0.9),
    arms=(ArmSpec("parallel", label="continued NWM-style parallel"),
          ArmSpec("ar_L2", AR + ("objective.len_traj_pred=2",), label="AR Forcing L=2")),
    eval=EvalSpec(horizons_s=(1, 2), samples=3, batch_size=4, n_boot=200, video_samples=1, world_metrics_steps=20,
                  plan_horizons_s=(2,), plan_samples=2, plan_candidates=4, plan_elites=2,
                  closed_loop_episodes=1, closed_loop_execute=8, closed_loop_budget_factor=1.0),
    budget_s={"world": 10, "tokenizer": 1, "latents": 5, "world_metrics": 10, "pretrain": 15, "arms": 20, "eval": 60,
              "report": 15},
)

QUICK = DemoProfile(
    name="quick",
    description="the README default: the whole pipeline and the trend in <= 15 min on 2 CPU cores, one seed",
    world=WorldSpec(preset="quick", trajectories=40, frames=100, size=48),
    tokenizer=TokenizerSpec(image_size=32),
    model=RECIPE_MODEL,
    diffusion=RECIPE_DIFFUSION,
    train=TrainSpec(pretrain_steps=2400, fork_steps=700),
    arms=CORE_ARMS,
    eval=EvalSpec(samples=12, video_samples=1, world_metrics_steps=700, plan_horizons_s=(2, 4), plan_samples=3,
                  plan_candidates=32, closed_loop_episodes=2),
    budget_s={"world": 40, "tokenizer": 1, "latents": 15, "world_metrics": 70, "pretrain": 300, "arms": 250,
              "eval": 170, "report": 40},
)

FULL = DemoProfile(
    name="full",
    description="the run whose statistics count: 3 seeds, the len_traj_pred ablation, scratch and the levers (<= 2 h)",
    world=WorldSpec(preset="quick", trajectories=80, frames=100, size=48),
    tokenizer=TokenizerSpec(image_size=32),
    model=RECIPE_MODEL,
    diffusion=RECIPE_DIFFUSION,
    train=TrainSpec(pretrain_steps=2400, fork_steps=500),
    arms=FULL_CORE_ARMS + FULL_EXTRA_ARMS,
    # Planning power at this budget: one planning pair at 2, 4 and 8 s costs ~4.4 CPU-s with 32
    # candidates and a closed-loop episode ~3 CPU-s, so planning the three arms that decide the
    # question on 4 pairs per environment (x 3 training environments x 3 seeds = 36 pairs per arm
    # and horizon, plus 12 held out) and 2 episodes per environment and goal distance costs ~1,100
    # CPU-s. Measured SD of paired ATE differences at 4 s: 1.7 spacing units (~0.48 m), so 36 pairs
    # detect (1.96 + 0.84) * 1.7 / sqrt(36) = 0.78 units ~ 0.22 m at 80% power and alpha 0.05
    # (docs/RESULTS.md, `experiments/results_tables.py`); at 8 s, 27 pairs detect ~0.55 m.
    eval=EvalSpec(samples=16, video_samples=1, plan_horizons_s=(2, 4, 8), plan_samples=4, plan_candidates=32,
                  closed_loop_goals_s=(2, 4), closed_loop_episodes=2,
                  plan_arms=("parallel", "ar_L8", "ar_L8_sampler"), policy_steps=1000),
    seeds=3,
    extra_seeds=1,
    shared_pretrain=True,
    budget_s={"world": 80, "tokenizer": 1, "latents": 20, "world_metrics": 100, "pretrain": 400, "arms": 2700,
              "eval": 2100, "policies": 900, "report": 100},
)

# The search for an arm that beats both baselines (copy-last, the mean frame) on the metrics that do
# not reward blur: quick's world, base and budget, one seed, and the levers that fit its fork (the
# sampler the arm is evaluated with, the context source, L). The learned latent is the same search
# on another tokenizer: `--profile quick --set tokenizer.name=learned-vae` (docs/RESULTS.md).
VARIANTS = replace(
    QUICK,
    name="variants",
    description="quick's world and budget with the AR Forcing levers, one seed: the search for an arm that beats "
                "copy-last and the mean frame (~35 min)",
    arms=CORE_ARMS + (
        ArmSpec("ar_L8_trailing4", AR + ("objective.len_traj_pred=8",), role="lever", eval_steps="trailing4",
                label="AR Forcing L=8, evaluated with DDIM trailing4"),
        ArmSpec("ar_L8_ctxnoise", AR + ("objective.len_traj_pred=8", "objective.context_noise_max_t=100",
                                        "model.context_noise_embed=true"),
                role="lever", label="AR Forcing L=8, context noise t<=100", eval_context_noise_t=50),
        ArmSpec("ar_L16", AR + ("objective.len_traj_pred=16",), role="lever", label="AR Forcing L=16"),
    ),
    budget_s={**QUICK.budget_s, "arms": 800, "eval": 450},
)

PROFILES: dict[str, DemoProfile] = {p.name: p for p in (MINI, QUICK, FULL, VARIANTS)}
STAGE_GROUPS = ("world", "tokenizer", "latents", "world_metrics", "pretrain", "arms", "eval", "policies", "report")


# ------------------------------------------------------------------------------- overrides
def apply_override(profile: DemoProfile, text: str) -> DemoProfile:
    """`section.field=value` (value parsed as YAML) on a frozen profile.

    Arms: `arms.NAME.field=v` sets an ArmSpec field; `arms.NAME.section.field=v` appends the trainer
    override `section.field=v` to the arm's overlay (`--set arms.ar_L8.objective.len_traj_pred=4`).
    """
    if "=" not in text:
        raise ValueError(f"profile override {text!r}: expected section.field=value")
    key, raw = text.split("=", 1)
    value = parse_value(raw, text)
    parts = key.strip().split(".")
    if parts[0] == "arms" and len(parts) == 4:
        arm = profile.arm(parts[1])
        new = replace(arm, overrides=arm.overrides + (f"{parts[2]}.{parts[3]}={raw}",))
        return replace(profile, arms=tuple(new if a.name == arm.name else a for a in profile.arms))
    if parts[0] == "arms" and len(parts) == 3:
        arm = profile.arm(parts[1])
        new = _replace_field(arm, parts[2], value, key)
        return replace(profile, arms=tuple(new if a.name == arm.name else a for a in profile.arms))
    if len(parts) == 1:
        if parts[0] in ("name", "description", "arms", "budget_s"):
            raise ValueError(f"profile override {text!r}: {parts[0]} cannot be overridden")
        return _replace_field(profile, parts[0], value, key)
    if len(parts) == 2:
        section = getattr(profile, parts[0], None)
        if not dataclasses.is_dataclass(section):
            raise ValueError(f"profile override {text!r}: unknown section {parts[0]!r}; valid: "
                             "world, tokenizer, model, diffusion, train, eval, arms.NAME")
        return replace(profile, **{parts[0]: _replace_field(section, parts[1], value, key)})
    raise ValueError(f"profile override {text!r}: expected section.field=value or arms.NAME.field=value")


def _replace_field(obj, name: str, value, key: str):
    hints = typing.get_type_hints(type(obj))
    if name not in hints:
        raise ValueError(f"profile override {key}: unknown field {name!r}; valid: {', '.join(hints)}")
    return replace(obj, **{name: coerce(value, hints[name], key, "profile override")})


def get_profile(name: str, overrides: typing.Sequence[str] = (), seeds: int | None = None) -> DemoProfile:
    if name not in PROFILES:
        raise ValueError(f"unknown demo profile {name!r}; expected one of {', '.join(PROFILES)}")
    profile = PROFILES[name]
    for text in overrides:
        profile = apply_override(profile, text)
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {seeds}")
        profile = replace(profile, seeds=int(seeds))
    validate_profile(profile)
    return profile


def validate_profile(p: DemoProfile) -> None:
    names = [a.name for a in p.arms]
    if len(set(names)) != len(names):
        raise ValueError(f"profile {p.name!r}: arm names must be unique, got {names}")
    unknown = [n for n in p.eval.plan_arms if n not in names + ["pretrained"]]
    if unknown:
        raise ValueError(f"profile {p.name!r}: eval.plan_arms names {unknown}, which are not arms of the profile; "
                         f"arms: {names}")
    core = [a.name for a in p.arms if a.role == "core"]
    if "parallel" not in core or len(core) < 2:
        raise ValueError(f"profile {p.name!r}: needs a core 'parallel' arm (the reference) and another core arm")
    for a in p.arms:
        if a.init not in ("pretrain", "scratch"):
            raise ValueError(f"arm {a.name}: init {a.init!r}, expected pretrain or scratch")
        if a.role not in ("core", "ablation", "lever"):
            raise ValueError(f"arm {a.name}: role {a.role!r}, expected core, ablation or lever")
        if a.eval_context_noise_t < 0:
            raise ValueError(f"arm {a.name}: eval_context_noise_t {a.eval_context_noise_t}, expected >= 0")
    from arforcing.demo.training import check_arm_configs

    check_arm_configs(p)  # every overlay parses and its compute can be matched


def profile_dict(p: DemoProfile) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(p)))


def section_digest(obj) -> str:
    """Short hash of a (nested) dataclass or JSON-able value: the fingerprint of a stage's inputs."""
    data = dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]
