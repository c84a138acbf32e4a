"""Dataset registry: per-dataset waypoint spacing and action statistics.

Built-ins are the datasets NWM trains on, with GNM/NWM's `metric_waypoint_spacing` (mean distance
between consecutive 4 fps frames, metres) and NWM's global action statistics (min (-2.5, -4),
max (5, 4) in spacing units). New datasets (the synthetic world's, a user's own) are registered
without editing code in `ROOT/datasets.yaml`, a mapping `name -> fields`::

    my_robot:
      metric_waypoint_spacing: 0.3
      action_min: [-2.5, -4]     # optional, these are the defaults
      action_max: [5, 4]
      fps: 4
      description: "my robot, 2025 recordings"
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import yaml

from arforcing.utils.io import atomic_write_text
from arforcing.utils.paths import check_component

DATASETS_FILE = "datasets.yaml"
ACTION_MIN = (-2.5, -4.0)
ACTION_MAX = (5.0, 4.0)


class UnknownDatasetError(ValueError):
    """A dataset name that is neither built in nor registered; the message lists the known names."""


@dataclass(frozen=True)
class DatasetSpec:
    """What the action conditioning needs to know about a dataset.

    metric_waypoint_spacing: metres per unit of the action xy (GNM's average step length).
    action_min / action_max: (x, y) bounds, in spacing units, of the min-max map to [-1, 1].
    fps: frame rate of the processed trajectories (GNM/NWM: 4).
    """

    name: str
    metric_waypoint_spacing: float
    action_min: tuple[float, float] = ACTION_MIN
    action_max: tuple[float, float] = ACTION_MAX
    fps: float = 4
    description: str = ""

    def __post_init__(self) -> None:
        where = f"dataset {self.name!r}"
        check_component(self.name, "dataset name")  # it becomes ROOT/<name> and data_splits/<name>
        if any(c in self.name for c in " \n"):
            raise ValueError(f"{where}: name must be a non-empty string without '/', '\\\\' or spaces")
        object.__setattr__(self, "metric_waypoint_spacing", _positive(self.metric_waypoint_spacing, where, "metric_waypoint_spacing"))
        object.__setattr__(self, "fps", _positive(self.fps, where, "fps"))
        lo = _pair(self.action_min, where, "action_min")
        hi = _pair(self.action_max, where, "action_max")
        if not (lo[0] < hi[0] and lo[1] < hi[1]):
            raise ValueError(f"{where}: action_min {lo} must be below action_max {hi} in both x and y")
        object.__setattr__(self, "action_min", lo)
        object.__setattr__(self, "action_max", hi)
        object.__setattr__(self, "description", str(self.description))

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("name")
        d["action_min"] = list(self.action_min)
        d["action_max"] = list(self.action_max)
        return d


def _positive(value: object, where: str, field: str) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {field} = {value!r}, expected a positive number") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{where}: {field} = {value!r}, expected a positive finite number")
    return v


def _pair(value: object, where: str, field: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {field} = {value!r}, expected two numbers [x, y]") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{where}: {field} = {value!r}, expected finite numbers")
    return (x, y)


BUILTIN_DATASETS: dict[str, DatasetSpec] = {
    s.name: s
    for s in (
        DatasetSpec("recon", 0.25, description="RECON (Jackal, off-road)"),
        DatasetSpec("scand", 0.38, description="SCAND (socially compliant navigation)"),
        DatasetSpec("tartan_drive", 0.72, description="TartanDrive (ATV, off-road)"),
        DatasetSpec("sacson", 0.255, description="SACSoN a.k.a. HuRoN (indoor, human-robot interaction)"),
        DatasetSpec("go_stanford", 0.12, description="Go Stanford (indoor, TurtleBot)"),
    )
}
# Other names the same data goes by: HuRoN is SACSoN's other name; NWM's frames folder for
# TartanDrive is `data/tartan` (its splits are under `data_splits/tartan_drive`).
ALIASES = {"huron": "sacson", "tartan": "tartan_drive"}


def _registry_file(root: str | os.PathLike) -> Path:
    return Path(root) / DATASETS_FILE


def load_registered(root: str | os.PathLike) -> dict[str, DatasetSpec]:
    """The datasets in `ROOT/datasets.yaml` ({} if the file does not exist)."""
    path = _registry_file(root)
    if not path.is_file():
        return {}
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not valid YAML ({err})") from err
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping dataset name -> fields, got {type(raw).__name__}")
    known = {f.name for f in fields(DatasetSpec)} - {"name"}
    specs = {}
    for name, entry in raw.items():
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: entry {name!r} is {entry!r}, expected a mapping of fields")
        extra = set(entry) - known
        if extra:
            raise ValueError(f"{path}: entry {name!r} has unknown field(s) {sorted(extra)}; allowed: {sorted(known)}")
        if "metric_waypoint_spacing" not in entry:
            raise ValueError(f"{path}: entry {name!r} lacks the required field 'metric_waypoint_spacing'")
        try:
            specs[str(name)] = DatasetSpec(name=str(name), **entry)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
    return specs


def list_datasets(root: str | os.PathLike | None = None) -> dict[str, DatasetSpec]:
    """All known datasets: built-ins, then those registered under `root`."""
    out = dict(BUILTIN_DATASETS)
    if root is not None:
        for name, spec in load_registered(root).items():
            if name in ALIASES:
                raise ValueError(f"{_registry_file(root)}: {name!r} is an alias of built-in {ALIASES[name]!r}; pick another name")
            if name in BUILTIN_DATASETS and spec != BUILTIN_DATASETS[name]:
                raise ValueError(
                    f"{_registry_file(root)}: entry {name!r} differs from the built-in dataset of that name "
                    f"({BUILTIN_DATASETS[name]}); pick another name"
                )
            out[name] = spec
    return out


def get_dataset(name: str, root: str | os.PathLike | None = None) -> DatasetSpec:
    """Look up a dataset by name or alias (built-ins first, then `ROOT/datasets.yaml`)."""
    known = list_datasets(root)
    key = ALIASES.get(name, name)
    if key in known:
        return known[key]
    where = f" or in {_registry_file(root)}" if root is not None else " (no dataset root given)"
    raise UnknownDatasetError(
        f"unknown dataset {name!r}: not built in{where}. Known: {', '.join(sorted(known))} "
        f"(aliases: {', '.join(f'{a}={t}' for a, t in sorted(ALIASES.items()))}). Register a new one with "
        f"`arforcing data register ROOT --name NAME --spacing METRES` or in ROOT/{DATASETS_FILE}"
    )


def aliases_of(name: str) -> list[str]:
    """Other names a dataset goes by (e.g. 'tartan' for 'tartan_drive')."""
    return sorted(a for a, target in ALIASES.items() if target == name)


def other_names(name: str) -> list[str]:
    """The dataset's canonical name and aliases other than `name` ('tartan' -> ['tartan_drive'])."""
    canonical = ALIASES.get(name, name)
    return [n for n in [canonical, *aliases_of(canonical)] if n != name]


def register_dataset(spec: DatasetSpec, root: str | os.PathLike | None = None, *, overwrite: bool = False) -> Path:
    """Add `spec` to `ROOT/datasets.yaml` (merging with what is there; atomic write).

    Re-registering an identical spec is a no-op; changing an existing entry needs `overwrite=True`
    (the spacing changes every action, so it must not change silently). Built-in names can not be
    redefined. Returns the registry file's path.
    """
    if root is None:
        raise ValueError("register_dataset needs the dataset root (ROOT/datasets.yaml is where entries live)")
    if spec.name in ALIASES or (spec.name in BUILTIN_DATASETS and spec != BUILTIN_DATASETS[spec.name]):
        raise ValueError(f"dataset {spec.name!r} is built in; register yours under another name")
    path = _registry_file(root)
    current = load_registered(root)
    old = current.get(spec.name)
    if old is not None and old != spec and not overwrite:
        raise ValueError(f"{path}: dataset {spec.name!r} is already registered as {old}; replace it with "
                         "`arforcing data register --force` (Python: overwrite=True)")
    if old == spec:
        return path
    current[spec.name] = spec
    atomic_write_text(path, _updated_text(path, spec, current))
    return path


def _updated_text(path: Path, spec: DatasetSpec, expected: dict[str, DatasetSpec]) -> str:
    """The registry file with `spec` added or its entry replaced, keeping the user's comments and order.

    Top-level entries start in column 0; an entry's block runs to the next such line. If the edited
    text does not parse back to `expected` (an unusual layout), the file is rewritten plainly."""
    block = yaml.safe_dump({spec.name: spec.to_dict()}, sort_keys=False)
    old_text = path.read_text(encoding="utf-8") if path.is_file() else ""
    lines = old_text.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if re.match(rf"^['\"]?{re.escape(spec.name)}['\"]?\s*:", line)),
                 None)
    if start is None:
        text = old_text + ("" if not old_text or old_text.endswith("\n") else "\n") + block
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].strip() and lines[i][:1] not in " \t"),
                   len(lines))
        while end > start + 1 and not lines[end - 1].strip():  # blank lines before the next entry stay
            end -= 1
        text = "".join(lines[:start]) + block + "".join(lines[end:])
    try:
        parsed = yaml.safe_load(text) or {}
        same = {n: DatasetSpec(name=str(n), **e) for n, e in parsed.items()} == expected
    except (yaml.YAMLError, TypeError, ValueError, AttributeError):
        same = False
    if same:
        return text
    return yaml.safe_dump({n: s.to_dict() for n, s in sorted(expected.items())}, sort_keys=False)
