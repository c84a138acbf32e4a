"""Training configuration: typed dataclasses, YAML files and dotted `key=value` overrides.

A config file is a YAML mapping whose top-level keys are the sections of `Config` (model, diffusion,
data, objective, optim, ema, init, train, checkpoint, log). A file may name `base: other.yaml`
(relative to itself); the base is loaded first and the file's values override it, section by
section. Every field can be overridden from the command line as `section.field=value`, the value
being parsed as YAML (`train.seed=3`, `objective.len_traj_pred_choices=[4,8]`).

An unknown section or field, or a value of the wrong type, raises `ConfigError` naming the
offending key and listing the valid ones, so a typo never silently trains with the default.
"""

from __future__ import annotations

import dataclasses
from types import UnionType
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A config file or override that does not match the schema (names the key and the valid ones)."""


@dataclass
class ModelConfig:
    """A registered CDiT size plus every constructor argument the size does not fix: the same
    option fields as `arforcing.models.CDiTConfig` (a test holds the two equal), with the defaults
    of NWM's training config rather than of its constructor."""

    name: str = "CDiT-XL/2"  # key of arforcing.models.CDiT_models
    input_size: int = 28  # latent height/width (224 px / 8 for the SD-VAE)
    in_channels: int = 4
    context_size: int = 4  # K ground-truth context frames
    learn_sigma: bool = True
    # per-context-frame noise-level embedding (zero-initialised; needed by context-noise training)
    context_noise_embed: bool = False
    # x0 = last context frame + network output (no parameters; needs diffusion.parameterization = x0)
    x0_residual: bool = False
    # actions are multiplied by this before NWM's sinusoidal embedding (1 = NWM's function)
    action_scale: float = 1.0
    # training zeroes the action embedding of this share of samples, for classifier-free guidance on the
    # action at sampling time (0 = NWM)
    action_dropout: float = 0.0
    # rel_t is multiplied by this before NWM's sinusoidal embedding (1 = NWM's function)
    time_scale: float = 1.0

    def options(self) -> dict:
        """The CDiT constructor arguments besides the size's architecture."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "name"}


@dataclass
class DiffusionConfig:
    diffusion_steps: int = 1000
    noise_schedule: str = "linear"
    parameterization: str = "eps"  # eps (NWM) | x0 | v


@dataclass
class DataConfig:
    root: str = "data"  # dataset root in GNM/NWM format (one folder per dataset)
    datasets: list[str] = field(default_factory=lambda: ["recon"])
    split: str = "train"
    # folder with <dataset>/<split>/traj_names.txt ("" = ROOT/data_splits); NWM's `data_splits` checkout works
    splits: str = ""
    image_size: int = 224
    tokenizer: str = "sd-vae"  # arforcing.tokenizers.get_tokenizer name: sd-vae | pixel | learned-vae
    tokenizer_path: str = ""  # sd-vae: local weights dir or Hub id ("" = default); learned-vae: its dir
    pixel_resolution: int = 0  # pixel tokenizer: latent side (0 = the image size)
    # folder with one latent cache per dataset (<latent_cache>/<dataset>); "" encodes JPEGs on the fly
    latent_cache: str = ""
    goals_per_obs: int = 4  # parallel: targets per context
    min_goal: int = -64  # parallel: target offsets in [min_goal, max_goal]
    max_goal: int = 64
    # parallel: the share of targets drawn at offset +1 (the rollout's transition) instead of uniformly
    # from [min_goal, max_goal]; 0 = NWM's sampling
    next_frame_share: float = 0.0
    traj_stride: int = 1  # spacing of the context end times enumerated per trajectory
    skip_short: bool = False  # leave out (and log) trajectories too short for any sample
    cache_frames: int = 0  # decoded JPEG frames kept per process (on-the-fly encoding only)
    num_workers: int = 0


@dataclass
class ObjectiveConfig:
    """The `objective` section: `name` selects the training schedule, whose own dataclass (a subclass
    of this one, `Objective.Config` in arforcing.training.objectives) declares the other fields."""

    name: str = "parallel"  # a registered objective: parallel | ar_forcing | ...

    def __setattr__(self, key: str, value: Any) -> None:
        # the schedule's name decides the dataclass: renaming in place would leave the old schedule's fields
        if key == "name" and "name" in self.__dict__ and value != self.name:
            raise ConfigError(f"objective.name {self.name!r} -> {value!r}: switch schedules through the config engine "
                              f"(apply_overrides(cfg, ['objective.name={value}'])), which gives the section "
                              "that schedule's fields")
        super().__setattr__(key, value)

    def validate(self, cfg: "Config") -> None:
        """Cross-field checks of the schedule's settings (raise ConfigError)."""


@dataclass
class ParallelConfig(ObjectiveConfig):
    """NWM's parallel supervision, the default schedule. No settings of its own: the targets per context
    and their offsets are `data.goals_per_obs`, `data.min_goal` and `data.max_goal`, which the
    evaluation's time mode shares."""

    name: str = "parallel"


# objective.name -> the dataclass of its section. A schedule's module registers its own when imported
# (`arforcing.training.objectives.register_objective`); the default schedule's is here, so that `Config()`
# and a file naming no other schedule need nothing beyond this module.
OBJECTIVE_CONFIGS: dict[str, type[ObjectiveConfig]] = {"parallel": ParallelConfig}


def register_objective_config(name: str, cls: type[ObjectiveConfig]) -> None:
    """Make `objective.name = name` parse its section with the dataclass `cls`."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls) and issubclass(cls, ObjectiveConfig)):
        raise TypeError(f"objective {name!r}: its config must be a dataclass deriving from ObjectiveConfig")
    OBJECTIVE_CONFIGS[name] = cls


@dataclass
class OptimConfig:
    lr: float = 8e-5
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    warmup_steps: int = 0  # linear warm-up to lr, then constant
    grad_clip: float = 10.0  # 0 disables clipping
    grad_accum: int = 1  # micro-batches per optimizer step
    # AdamW's fused kernel (torch.optim.AdamW(fused=True)); false: torch's default implementation
    fused: bool = False


@dataclass
class EMAConfig:
    decay: float = 0.9999
    # effective decay min(decay, (1 + n) / (10 + n)) at update n: lets short runs have a useful EMA
    warmup: bool = False


@dataclass
class InitConfig:
    kind: str = "scratch"  # scratch | ours (a checkpoint of this trainer) | nwm (NWM .pth.tar)
    path: str = ""


@dataclass
class TrainConfig:
    seed: int = 0
    batch_size: int = 16  # per rank and micro-batch
    max_steps: int = 50_000  # optimizer steps
    device: str = "auto"  # auto | cpu | cuda
    precision: str = "auto"  # auto (bf16 on CUDA, fp32 on CPU) | fp32 | bf16
    distributed: str = "auto"  # auto (ddp when launched by torchrun) | none | ddp | fsdp
    num_threads: int = 0  # torch intra-op threads on CPU; 0 keeps torch's default
    eval_every: int = 0  # held-out diffusion loss every N optimizer steps (training/validation.py); 0: never
    # torch.compile the training model in place (Module.compile: state_dict keys unchanged; not the EMA copy)
    compile: bool = False


@dataclass
class CheckpointConfig:
    every: int = 1000  # write `latest` every N optimizer steps (and at the end)
    keep_every: int = 10_000  # numbered checkpoints kept forever at multiples of N (0: none)


@dataclass
class LogConfig:
    tensorboard: bool = True
    progress: bool = True  # tqdm bar on rank 0
    # every N optimizer steps, DIR/images/step_N.png: the frames the objective shows (AR Forcing's
    # fed-back contexts, Self Forcing's generator / teacher / critic x̂0); 0 = never
    image_every: int = 0


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    data: DataConfig = field(default_factory=DataConfig)
    objective: ObjectiveConfig = field(default_factory=ParallelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    ema: EMAConfig = field(default_factory=EMAConfig)
    init: InitConfig = field(default_factory=InitConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)


_CHOICES = {
    ("diffusion", "parameterization"): ("eps", "x0", "v"),
    ("init", "kind"): ("scratch", "ours", "nwm"),
    ("train", "device"): ("auto", "cpu", "cuda"),
    ("train", "precision"): ("auto", "fp32", "bf16"),
    ("train", "distributed"): ("auto", "none", "ddp", "fsdp"),
}


def coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check `value` against the annotation `tp` (int, float, bool, str, list[...], tuple[...], X | None);
    return it typed. The one type check of every config and override (training, evaluation, demo)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, UnionType):
        if value is None and type(None) in args:
            return None
        (tp,) = [a for a in args if a is not type(None)]
        origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (list, tuple):
        item_tp = args[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: {key} = {value!r}: expected a list of {getattr(item_tp, '__name__', item_tp)}")
        items = [coerce(v, item_tp, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return items if origin is list else tuple(items)
    if tp is dict:
        if isinstance(value, dict):
            return dict(value)
    elif tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML reads `8e-5` (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif tp is str:
        if isinstance(value, str):
            return value
    raise ConfigError(
        f"{source}: {key} = {value!r} ({type(value).__name__}): expected {getattr(tp, '__name__', tp)}"
    )


def parse_value(raw: str, text: str) -> Any:
    """The YAML value of an override's right-hand side (empty = "")."""
    try:
        return yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"override {text!r}: value is not valid YAML ({err})") from err


def _section_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _field_choices(section: Any, sec_name: str, key: str, table: dict) -> tuple | None:
    """Valid values of a field: from `table[(section, field)]` or the field's `metadata["choices"]`."""
    if (sec_name, key) in table:
        return table[(sec_name, key)]
    for f in dataclasses.fields(section):
        if f.name == key:
            return f.metadata.get("choices")
    return None


def _select_objective(cfg: "Config", name: Any, source: str) -> None:
    """Switch `cfg.objective` to the config class of objective `name`, keeping the shared fields."""
    if not isinstance(name, str) or name not in OBJECTIVE_CONFIGS:
        raise ConfigError(f"{source}: objective.name = {name!r}: expected one of {', '.join(sorted(OBJECTIVE_CONFIGS))} "
                          "(a schedule is known once its module is imported; `import arforcing.training.objectives` "
                          "registers the built-in ones)")
    cls = OBJECTIVE_CONFIGS[name]
    if type(cfg.objective) is cls:
        return
    old = cfg.objective
    kept = {f.name: getattr(old, f.name) for f in dataclasses.fields(old)
            if f.name != "name" and f.name in cls.__dataclass_fields__}
    cfg.objective = cls(**kept, name=name)  # fields of the previous schedule that this one lacks are dropped


def _objective_field_check(cfg: "Config", key: str, source: str) -> None:
    """An objective field unknown to the selected schedule: name the schedule and its fields."""
    section = cfg.objective
    types = _section_types(type(section))
    if key in types:
        return
    owners = sorted(n for n, c in OBJECTIVE_CONFIGS.items() if key in c.__dataclass_fields__)
    hint = f" (a field of objective {', '.join(owners)}; set objective.name first)" if owners else ""
    raise ConfigError(f"{source}: unknown field objective.{key} for objective {section.name!r}{hint}; "
                      f"valid fields: {', '.join(types)}")


def _apply_mapping(cfg: Config, data: dict, source: str) -> None:
    sections = _section_types(Config)
    for sec_name, values in data.items():
        if sec_name not in sections:
            raise ConfigError(
                f"{source}: unknown section {sec_name!r}; valid sections: {', '.join(sections)}"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section {sec_name!r} must be a mapping, got {values!r}")
        if sec_name == "objective":  # the schedule's name decides which fields exist
            values = dict(values)
            if "name" in values:
                _select_objective(cfg, values.pop("name"), source)
            for key in values:
                _objective_field_check(cfg, key, source)
        section = getattr(cfg, sec_name)
        for key, value in values.items():
            set_field(section, sec_name, key, value, source)


def set_field(section: Any, sec_name: str, key: str, value: Any, source: str,
              choices: dict[tuple[str, str], tuple] | None = None) -> None:
    """Type-check `value` for field `key` of the dataclass `section` (named `sec_name`) and set it.

    `choices` maps (section, field) to its valid values (default: the training config's); a field's
    `metadata["choices"]` counts too. Errors name `source`, the key and what was expected."""
    types = _section_types(type(section))
    if key not in types:
        raise ConfigError(
            f"{source}: unknown field {sec_name}.{key}; valid fields of {sec_name}: {', '.join(types)}"
        )
    full = f"{sec_name}.{key}"
    typed = coerce(value, types[key], full, source)
    valid = _field_choices(section, sec_name, key, _CHOICES if choices is None else choices)
    if valid is not None and typed not in valid:
        raise ConfigError(f"{source}: {full} = {typed!r}: expected one of {', '.join(valid)}")
    setattr(section, key, typed)


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[dict, str]]:
    """The mappings of `path` and its `base:` chain, base first."""
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: circular `base:` chain")
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8-sig"))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"{where}: not valid YAML ({problem})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})") from None
    if data is None or data == {}:
        raise ConfigError(f"{path}: the config is empty; name at least the model and data sections (all "
                          "defaults would build CDiT-XL/2 on the SD-VAE), e.g. start from configs/smoke.yaml")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a YAML mapping of sections, got {type(data).__name__}")
    base = data.pop("base", None)
    chain: list[tuple[dict, str]] = []
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(f"{path}: base = {base!r}: expected a relative file name")
        chain = _read_yaml(path.parent / base, seen + (path,))
    return chain + [(data, str(path))]


def parse_override(text: str) -> tuple[str, str, Any]:
    """`section.field=value` -> (section, field, value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected section.field=value")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"override {text!r}: key must be section.field (e.g. train.seed=1)")
    value = parse_value(raw, text)
    return parts[0], parts[1], (raw if isinstance(value, (str, type(None))) else value)


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...], source: str = "config") -> Config:
    """Apply CLI overrides in place, validate, return `cfg`. String fields take the raw text.

    `objective.name=...` is applied first, whatever its position: it decides the section's fields."""
    sections = _section_types(Config)
    selects = [t for t in overrides if t.split("=", 1)[0].strip() == "objective.name"]
    for text in selects + [t for t in overrides if t not in selects]:
        sec, key, value = parse_override(text)
        if sec not in sections:
            raise ConfigError(
                f"override {text!r}: unknown section {sec!r}; valid sections: {', '.join(sections)}"
            )
        if sec == "objective" and key == "name":
            _select_objective(cfg, value, f"override {text!r}")
        elif sec == "objective":
            _objective_field_check(cfg, key, f"override {text!r}")
        section = getattr(cfg, sec)
        types = _section_types(type(section))
        if types.get(key) is str:
            value = text.split("=", 1)[1]
        set_field(section, sec, key, value, f"override {text!r}")
    validate(cfg, source)
    return cfg


def config_from_dict(data: dict, source: str = "<dict>") -> Config:
    cfg = Config()
    _apply_mapping(cfg, data, source)
    validate(cfg, source)
    return cfg


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a YAML config (following `base:`), apply `section.field=value` overrides, validate."""
    cfg = Config()
    for data, source in _read_yaml(Path(path)):
        _apply_mapping(cfg, data, source)
    source = str(Path(path).resolve()) + (" with overrides" if overrides else "")
    return apply_overrides(cfg, overrides, source=source)


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def validate(cfg: Config, source: str = "config") -> None:
    """Cross-field checks that single-field typing cannot express; errors start with `source`."""
    try:
        _validate(cfg)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None


# a documented cap: one sample holds goals_per_obs target frames (docs/reliability.md, "Resources")
MAX_GOALS_PER_OBS = 4096


def _validate(cfg: Config) -> None:
    # integer fields and their lowest value: 1 (a count) or 0 (0: off or the default)
    bounded = {
        "train.batch_size": (cfg.train.batch_size, 1),
        "train.max_steps": (cfg.train.max_steps, 1),
        "optim.grad_accum": (cfg.optim.grad_accum, 1),
        "checkpoint.every": (cfg.checkpoint.every, 1),
        "model.context_size": (cfg.model.context_size, 1),
        "data.goals_per_obs": (cfg.data.goals_per_obs, 1),
        "data.traj_stride": (cfg.data.traj_stride, 1),
        "checkpoint.keep_every": (cfg.checkpoint.keep_every, 0),
        "data.cache_frames": (cfg.data.cache_frames, 0),
        "data.num_workers": (cfg.data.num_workers, 0),
        "data.pixel_resolution": (cfg.data.pixel_resolution, 0),
        "train.num_threads": (cfg.train.num_threads, 0),
        "optim.warmup_steps": (cfg.optim.warmup_steps, 0),
        "log.image_every": (cfg.log.image_every, 0),
    }
    for key, (value, lowest) in bounded.items():
        if value < lowest:
            raise ConfigError(f"{key} = {value}: " + ("expected a positive integer" if lowest else
                                                     "expected an integer >= 0 (0: off or the default)"))
    o = cfg.optim
    for key, value in (("optim.lr", o.lr), ("optim.eps", o.eps), ("model.action_scale", cfg.model.action_scale),
                       ("model.time_scale", cfg.model.time_scale)):
        if not 0.0 < value < float("inf"):  # also false for NaN
            raise ConfigError(f"{key} = {value}: expected a finite number > 0")
    for key, value in (("optim.weight_decay", o.weight_decay), ("optim.grad_clip", o.grad_clip)):
        if not 0 <= value < float("inf"):
            raise ConfigError(f"{key} = {value}: expected a finite number >= 0")
    if cfg.train.eval_every < 0:
        raise ConfigError(f"train.eval_every = {cfg.train.eval_every}: expected 0 (off) or a positive number of steps")
    if not 0.0 <= cfg.ema.decay <= 1.0:
        raise ConfigError(f"ema.decay = {cfg.ema.decay}: expected a value in [0, 1]")
    if not 0.0 <= cfg.data.next_frame_share <= 1.0:
        raise ConfigError(f"data.next_frame_share = {cfg.data.next_frame_share}: expected a share in [0, 1]")
    if not 0.0 <= cfg.model.action_dropout < 1.0:
        raise ConfigError(f"model.action_dropout = {cfg.model.action_dropout}: expected a probability in [0, 1)")
    if len(cfg.optim.betas) != 2:
        raise ConfigError(f"optim.betas = {cfg.optim.betas}: expected two values")
    for i, beta in enumerate(cfg.optim.betas):
        if not 0.0 <= beta < 1.0:  # also false for NaN; Adam's running averages need a decay in [0, 1)
            raise ConfigError(f"optim.betas = {cfg.optim.betas}: beta{i + 1} = {beta}: expected a value in [0, 1)")
    if cfg.data.image_size < 1:
        raise ConfigError(f"data.image_size = {cfg.data.image_size}: expected a positive number of pixels")
    if cfg.data.min_goal > cfg.data.max_goal:
        raise ConfigError(f"data.min_goal = {cfg.data.min_goal} > data.max_goal = {cfg.data.max_goal}: expected "
                          "min_goal <= max_goal")
    if cfg.data.goals_per_obs > MAX_GOALS_PER_OBS:
        raise ConfigError(f"data.goals_per_obs = {cfg.data.goals_per_obs}: at most {MAX_GOALS_PER_OBS} targets per "
                          "context (each is one more frame per sample in every batch)")
    from arforcing.utils.paths import PathEscapeError, check_component

    if not cfg.data.datasets:
        raise ConfigError("data.datasets is empty: name at least one dataset under data.root")
    for name in cfg.data.datasets:
        try:
            check_component(name, "dataset name")
        except PathEscapeError as err:
            raise ConfigError(f"data.datasets: {err}") from None
    cfg.objective.validate(cfg)
    if cfg.init.kind != "scratch" and not cfg.init.path:
        raise ConfigError(f"init.kind = {cfg.init.kind!r} needs init.path")
