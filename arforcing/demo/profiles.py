"""Demo profiles: every size, step count and evaluation budget of `arforcing demo`.

A profile is a YAML file (the built-in ones: arforcing/configs/demo/<name>.yaml) read into the
frozen dataclasses below, which are its schema: top-level keys are `DemoProfile`'s fields, a section
(world, tokenizer, model, diffusion, train, eval) holds its dataclass's fields, and `arms` maps each
arm's name to its `ArmSpec` fields. `base: other.yaml` (relative to the file, or a built-in
profile's name) is read first and the file states only what differs: sections, `budget_s` and each
arm merge field by field, `NAME: null` under `arms` drops an arm, every other value (lists
included) replaces the base's. A profile's name is its file's name. Values are type-checked by the
trainer's config engine (`arforcing.config.coerce`); an unknown field or a wrong type is an error
naming the file and the field.

`get_profile(name_or_path, overrides)` reads a profile and applies dotted overrides
(`--set train.lr=3e-4 --set arms.ar_L8.objective.len_traj_pred=4`). Every run is a trainer config:
the profile's base run (the pretraining: NWM-style parallel supervision) plus, for an arm, the
arm's overlay of `section.field=value` trainer overrides (`ArmSpec.overrides`); trainer options
without a profile field go through `train.trainer_overrides`. `budget_s` is each stage group's
wall-time budget in seconds on the reference machine (measured times: benchmarks/RESULTS.md, "Demo").
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from arforcing.config import ConfigError, DiffusionConfig, ModelConfig, coerce, parse_value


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


# ------------------------------------------------------------------------------- the profile files
PROFILE_DIR = Path(__file__).resolve().parent.parent / "configs" / "demo"
STAGE_GROUPS = ("world", "tokenizer", "latents", "world_metrics", "pretrain", "arms", "eval", "policies", "report")


def profile_names() -> list[str]:
    """The built-in profiles (the YAML files of PROFILE_DIR)."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


def profile_path(profile: str | Path) -> Path:
    """The file of a built-in profile's name, or `profile` itself when it is a YAML file path."""
    text = str(profile)
    if text in profile_names():
        return PROFILE_DIR / f"{text}.yaml"
    path = Path(text).expanduser()
    if path.suffix in (".yaml", ".yml") or path.is_file():
        if not path.is_file():
            raise FileNotFoundError(f"demo profile file not found: {path}")
        return path
    raise ValueError(f"unknown demo profile {text!r}; expected one of {', '.join(profile_names())} "
                     "or a YAML file path")


def load_profile(profile: str | Path) -> DemoProfile:
    """Read a profile file (following `base:`) into the schema; not yet validated (see get_profile)."""
    path = profile_path(profile)
    merged: dict = {}
    for data, source in _read_chain(path):
        merged = _merge(merged, _typed_layer(data, source), source)
    return _build(merged, path.stem, str(path.resolve()))


def _read_chain(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[dict, str]]:
    """The mappings of `path` and its `base:` chain, base first, each with its file name."""
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: circular `base:` chain")
    data = dict(_read_yaml(path, path.stat().st_mtime_ns))
    base = data.pop("base", None)
    if base is None:
        return [(data, str(path))]
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base = {base!r}: expected a file name (relative to this file) or a profile name")
    base_path = path.parent / base
    if not base_path.is_file():
        if base not in profile_names():
            raise ConfigError(f"{path}: base = {base!r}: no such file next to it and no built-in profile of that "
                              f"name ({', '.join(profile_names())})")
        base_path = PROFILE_DIR / f"{base}.yaml"
    return _read_chain(base_path, seen + (path,)) + [(data, str(path))]


@functools.lru_cache(maxsize=32)
def _read_yaml(path: Path, mtime_ns: int) -> dict:
    """One profile file's mapping (cached per file version: `arforcing --help` lists every profile)."""
    try:
        data = yaml.load(path.read_text(encoding="utf-8-sig"), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        raise ConfigError(f"{where}: not valid YAML ({getattr(err, 'problem', None) or err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a YAML mapping of profile fields, got {type(data).__name__}")
    return data


def _typed_layer(data: dict, source: str) -> dict:
    """One file's mapping with every field checked against the schema and typed."""
    fields = _hints(DemoProfile)
    out: dict = {}
    for key, value in data.items():
        if key == "name":
            raise ConfigError(f"{source}: name: a profile's name is its file's name; remove the field")
        if key not in fields:
            raise ConfigError(f"{source}: unknown field {key!r}; valid fields: base, "
                              f"{', '.join(k for k in fields if k != 'name')}")
        tp = fields[key]
        if key == "arms":
            out[key] = _arms_layer(value, source)
        elif key == "sampler_variants":
            if not isinstance(value, list):
                raise ConfigError(f"{source}: sampler_variants must be a list of mappings, got {value!r}")
            out[key] = tuple(SamplerVariant(**{k: _typed_field(SamplerVariant, f"sampler_variants[{i}]", k, v, source)
                                               for k, v in _mapping(item, f"sampler_variants[{i}]", source).items()})
                             for i, item in enumerate(value))
        elif dataclasses.is_dataclass(tp):
            out[key] = {k: _typed_field(tp, key, k, v, source) for k, v in _mapping(value, key, source).items()}
        elif typing.get_origin(tp) is dict:
            value_tp = typing.get_args(tp)[1]
            out[key] = {str(k): coerce(v, value_tp, f"{key}.{k}", source)
                        for k, v in _mapping(value, key, source).items()}
            for group in out[key] if key == "budget_s" else ():
                if group not in STAGE_GROUPS:
                    raise ConfigError(f"{source}: budget_s.{group}: not a stage group; expected one of "
                                      f"{', '.join(STAGE_GROUPS)}")
        else:
            out[key] = coerce(value, tp, key, source)
    return out


def _arms_layer(value, source: str) -> dict:
    arms: dict = {}
    for name, spec in _mapping(value, "arms", source).items():
        if spec is None:  # drop the base's arm
            arms[str(name)] = None
            continue
        spec = _mapping(spec, f"arms.{name}", source)
        if "name" in spec:
            raise ConfigError(f"{source}: arms.{name}.name: an arm's name is its key under `arms`; remove the field")
        arms[str(name)] = {k: _typed_field(ArmSpec, f"arms.{name}", k, v, source) for k, v in spec.items()}
    return arms


def _mapping(value, key: str, source: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: {key} must be a mapping, got {value!r}")
    return value


@functools.cache
def _hints(cls: type) -> dict:
    """The field types of a schema dataclass."""
    return typing.get_type_hints(cls)


def _typed_field(cls: type, section: str, key: str, value, source: str):
    fields = _hints(cls)
    if key not in fields or (cls is ArmSpec and key == "name"):
        valid = [k for k in fields if not (cls is ArmSpec and k == "name")]
        raise ConfigError(f"{source}: unknown field {section}.{key}; valid fields of {section}: {', '.join(valid)}")
    return coerce(value, fields[key], f"{section}.{key}", source)


def _merge(base: dict, layer: dict, source: str) -> dict:
    """`layer` over `base`: mappings (sections, budget_s, each arm) field by field, other values replaced."""
    out = dict(base)
    for key, value in layer.items():
        if key == "arms":
            arms = dict(out.get("arms", {}))
            for name, spec in value.items():
                if spec is None:
                    if name not in arms:
                        raise ConfigError(f"{source}: arms.{name}: null drops an arm of the base, which has no "
                                          f"arm {name!r}; its arms: {', '.join(arms) or 'none'}")
                    del arms[name]
                else:
                    arms[name] = {**arms.get(name, {}), **spec}
            out[key] = arms
        elif isinstance(value, dict):
            out[key] = {**out.get(key, {}), **value}
        else:
            out[key] = value
    return out


def _build(merged: dict, name: str, source: str) -> DemoProfile:
    kwargs: dict = {"name": name}
    hints = _hints(DemoProfile)
    for f in dataclasses.fields(DemoProfile):
        tp = hints[f.name]
        if f.name == "name":
            continue
        if f.name == "arms":
            kwargs["arms"] = tuple(ArmSpec(name=n, **spec) for n, spec in merged.get("arms", {}).items())
        elif dataclasses.is_dataclass(tp):
            kwargs[f.name] = tp(**merged.get(f.name, {}))
        elif f.name in merged:
            kwargs[f.name] = merged[f.name]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{source}: {f.name} is missing (in this file and its `base:` chain)")
    return DemoProfile(**kwargs)


def __getattr__(name: str):
    if name == "PROFILES":  # the built-in profiles by name (read on use: each is a YAML file)
        return {n: load_profile(n) for n in profile_names()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
        if parts[0] in ("name", "description", "arms", "budget_s", "sampler_variants"):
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
    hints = _hints(type(obj))
    if name not in hints:
        raise ValueError(f"profile override {key}: unknown field {name!r}; valid: {', '.join(hints)}")
    return replace(obj, **{name: coerce(value, hints[name], key, "profile override")})


def get_profile(profile: str | Path, overrides: typing.Sequence[str] = (), seeds: int | None = None) -> DemoProfile:
    """A built-in profile by name (`quick`) or a profile YAML file path, with `section.field=value`
    overrides applied and validated."""
    path = profile_path(profile)
    profile = load_profile(path)
    for text in overrides:
        profile = apply_override(profile, text)
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {seeds}")
        profile = replace(profile, seeds=int(seeds))
    try:
        validate_profile(profile)
    except ValueError as err:  # name the file: the checks see only the resolved profile
        raise ConfigError(f"{path.resolve()}{' with overrides' if overrides else ''}: {err}") from None
    return profile


def validate_profile(p: DemoProfile) -> None:
    names = [a.name for a in p.arms]
    if len(set(names)) != len(names):
        raise ValueError(f"profile {p.name!r}: arm names must be unique, got {names}")
    unknown = [n for n in p.eval.plan_arms if n not in names + ["pretrained"]]
    if unknown:
        raise ValueError(f"profile {p.name!r}: eval.plan_arms names {unknown}, which are not arms of the profile; "
                         f"arms: {names}")
    evaluated = names + (["pretrained"] if p.eval.eval_fork_point else [])
    for pair in p.contrasts:
        if len(pair) != 2 or pair[0] == pair[1]:
            raise ValueError(f"profile {p.name!r}: contrasts entry {list(pair)}: expected [A, B], two different arms")
        # an arm under a sampler variant is named ARM@VARIANT
        missing = [n for n in pair if n.split("@", 1)[0] not in evaluated
                   or ("@" in n and n.split("@", 1)[1] not in [v.name for v in p.sampler_variants])]
        if missing:
            raise ValueError(f"profile {p.name!r}: contrasts entry {list(pair)} names {missing}, which are not "
                             f"evaluated arms of the profile; arms: {names}")
    variant_names = [v.name for v in p.sampler_variants]
    if len(set(variant_names)) != len(variant_names):
        raise ValueError(f"profile {p.name!r}: sampler_variants names must be unique, got {variant_names}")
    for v in p.sampler_variants:
        if not v.name or not v.name.replace("_", "").isalnum():
            raise ValueError(f"sampler_variants: name {v.name!r}: expected letters, digits and underscores")
        if v.sampler and v.sampler not in ("ddim", "ddpm", "renoise"):
            raise ValueError(f"sampler_variants.{v.name}: sampler {v.sampler!r}, expected ddim, ddpm or renoise")
        unknown = [n for n in v.arms if n not in names + ["pretrained"]]
        if unknown:
            raise ValueError(f"sampler_variants.{v.name}: arms {unknown} are not arms of the profile; arms: {names}")
        if v.samples < 0 or v.seeds < 0 or v.max_horizon_s < 0:
            raise ValueError(f"sampler_variants.{v.name}: samples, seeds and max_horizon_s must be >= 0")
        if v.max_horizon_s and not any(h <= v.max_horizon_s for h in p.eval.horizons_s):
            raise ValueError(f"sampler_variants.{v.name}: max_horizon_s {v.max_horizon_s:g} is below every horizon "
                             f"of eval.horizons_s {list(p.eval.horizons_s)}")
    for k, a in enumerate(p.arms):
        earlier = {b.name: b for b in p.arms[:k]}
        if a.init not in ("pretrain", "scratch") and a.init not in earlier:
            raise ValueError(f"arm {a.name}: init {a.init!r}, expected pretrain, scratch or an earlier arm "
                             f"({', '.join(earlier) or 'none'})")
        if a.init in earlier and a.role == "core" and earlier[a.init].role != "core":
            raise ValueError(f"arm {a.name}: a core arm runs on every seed, but its init arm {a.init!r} is a "
                             f"{earlier[a.init].role} arm (first extra_seeds seeds only)")
        if a.budget not in ("forwards", "optimizer_steps", "generator_updates"):
            raise ValueError(f"arm {a.name}: budget {a.budget!r}, expected forwards, optimizer_steps or "
                             "generator_updates")
        if a.role not in ("core", "ablation", "lever"):
            raise ValueError(f"arm {a.name}: role {a.role!r}, expected core, ablation or lever")
        if a.eval_context_noise_t < 0:
            raise ValueError(f"arm {a.name}: eval_context_noise_t {a.eval_context_noise_t}, expected >= 0")
    core = [a.name for a in p.arms if a.role == "core"]
    if "parallel" not in core or len(core) < 2:
        raise ValueError(f"profile {p.name!r}: needs a core 'parallel' arm (the reference) and another core arm")
    from arforcing.demo.training import check_arm_configs

    check_arm_configs(p)  # every overlay parses and its compute can be matched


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
