"""Reading demo profiles: YAML files (built-in: arforcing/configs/demo/<name>.yaml) into the schema of
profiles.py, dotted overrides, and the checks a profile must pass before any stage runs.

`base: other.yaml` (relative to the file, or a built-in profile's name) is read first and the file states
only what differs: sections, `budget_s` and each arm merge field by field, `NAME: null` under `arms` drops
an arm, every other value (lists included) replaces the base's. A profile's name is its file's name.
Values are type-checked by the trainer's config engine (`arforcing.config.coerce`); an unknown field or a
wrong type is an error naming the file and the field. `get_profile(name_or_path, overrides)` reads a
profile and applies `--set train.lr=3e-4 --set arms.ar_L8.objective.len_traj_pred=4`.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from dataclasses import replace
from pathlib import Path

import yaml

from arforcing.config import ConfigError, coerce, parse_value
from arforcing.demo.profiles import STAGE_GROUPS, ArmSpec, DemoProfile, SamplerVariant

PROFILE_DIR = Path(__file__).resolve().parent.parent / "configs" / "demo"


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
