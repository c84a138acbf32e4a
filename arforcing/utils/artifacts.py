"""What a directory of arforcing is: its kind, its manifest, its weights (docs/design.md, "Artifacts").

Every directory arforcing writes and reads back has one manifest, a JSON object whose `"format"` is
`"arforcing.<kind>/<version>"` and whose `"files"` record the SHA-256 of the other files (checked by
`utils.digest.verify_weights`). `KINDS` names each kind's manifest and the versions read.

`resolve(path, kinds)` takes an artifact directory or a file in it; a run directory, its
`checkpoints/`, `latest` or a step directory (the newest complete step), whose config.json makes it
a `cdit` or `policy` (kind `checkpoint` without one); or a hub repository id `owner/name` of a `cdit`
or `policy` directory (its cached snapshot). Anything else is refused with what was looked for.

arforcing 0.1 wrote config.json as `{"format": "arforcing-cdit" | "arforcing-policy", "version": 1}`
and state.json without `"format"`, with the content of version 1: they are read as that.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

MODEL_FILE, EMA_FILE, STATE_FILE = "model.safetensors", "ema.safetensors", "state.json"
STEP_DIR = re.compile(r"^step_(\d{8})$")  # a run's numbered checkpoints: DIR/checkpoints/step_00001000/
_FORMAT = re.compile(r"^arforcing\.([a-z][a-z0-9-]*)/(\d+)$")
_LEGACY = {"arforcing-cdit": "cdit", "arforcing-policy": "policy"}  # 0.1: {"format": name, "version": N}
RUN_KINDS = ("checkpoint", "cdit", "policy")  # what a training run's step directories hold


class CheckpointError(ValueError):
    """An artifact that cannot be read or used; the message names the file and the problem."""


class NotAnArtifactError(CheckpointError, FileNotFoundError):
    """A path that is none of the artifacts asked for; the message lists what was looked for."""


@dataclass(frozen=True)
class Kind:
    manifest: str
    noun: str  # "not an arforcing <noun>"
    what: str  # "this is <what>, not ..."
    versions: tuple[int, ...]  # the versions read; the last is the one written
    make: str = ""  # how to get one, for a path that is none
    use: str = ""  # how to pass one, for a command given it in another's place


KINDS: dict[str, Kind] = {
    "checkpoint": Kind(STATE_FILE, "training checkpoint", "a training checkpoint", (1,)),
    "cdit": Kind("config.json", "model directory", "a world model (CDiT)", (1,),
                 use="pass it with --checkpoint"),
    "policy": Kind("config.json", "policy directory", "a policy (GNM / NoMaD)", (1,),
                   use="pass it with --policy (or --propose), not --checkpoint"),
    "learned-vae": Kind("tokenizer.json", "learned-VAE directory", "a learned VAE", (1,),
                        make="train one with `arforcing tokenizer train --out DIR`"),
    "world-metrics": Kind("world_metrics.json", "world-metrics directory", "world metric models", (1,),
                          make="train them with `arforcing metrics train --data ROOT --datasets A,B --out DIR`"),
}
# the manifests a directory is recognised by, in this order (a learned VAE also holds diffusers' config.json)
_MANIFESTS = ("tokenizer.json", "world_metrics.json", "config.json")


def format_string(kind: str, version: int | None = None) -> str:
    """`arforcing.<kind>/<version>`, by default the version this code writes."""
    return f"arforcing.{kind}/{KINDS[kind].versions[-1] if version is None else version}"


def manifest(kind: str, /, **fields: Any) -> dict[str, Any]:
    """A manifest of `kind` at the version written now: `{"format": ..., **fields}`."""
    return {"format": format_string(kind), **fields}


def _parsed(doc: Any) -> tuple[str, Any] | None:
    """(kind, version) a manifest names, 0.1's spelling included; None where it names none."""
    fmt = doc.get("format") if isinstance(doc, dict) else None
    if fmt in _LEGACY:
        return _LEGACY[fmt], doc.get("version")
    m = _FORMAT.match(fmt) if isinstance(fmt, str) else None
    return (m.group(1), int(m.group(2))) if m else None


def check_format(doc: Any, kinds: str | Iterable[str], path: str | Path) -> str:
    """The kind of manifest `doc` (read from `path`) if it is one of `kinds` at a version read here.

    Otherwise a CheckpointError naming the file, the field, what it holds and what was expected;
    a manifest of another known kind says what it is and how to pass one of those."""
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    expected = " or ".join(repr(format_string(k)) for k in kinds)
    found = _parsed(doc)
    if found is None:
        got = repr(doc.get("format")) if isinstance(doc, dict) else f"absent (a JSON {type(doc).__name__})"
        raise CheckpointError(f"{path}: field 'format' is {got}, expected {expected}")
    kind, version = found
    if kind not in kinds:
        if kind in KINDS:
            use = f": {KINDS[kind].use}" if KINDS[kind].use else ""
            raise CheckpointError(f"{path}: this is {KINDS[kind].what}, not "
                                  f"{' or '.join(KINDS[k].what for k in kinds)}{use}")
        raise CheckpointError(f"{path}: field 'format' is {doc['format']!r}, expected {expected}")
    if version not in KINDS[kind].versions:
        known = ", ".join(repr(format_string(kind, v)) for v in KINDS[kind].versions)
        newer = isinstance(version, int) and version > KINDS[kind].versions[-1]
        raise CheckpointError(f"{path}: field 'format' names version {version!r} of {kind}; this arforcing reads "
                              f"{known}" + ("; it was written by a newer arforcing: upgrade to read it" if newer else ""))
    return kind


def read_json(path: str | Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: not valid JSON ({err}); the file is truncated or garbled") from err


def read_manifest(path: str | Path, kinds: str | Iterable[str]) -> dict[str, Any]:
    """The manifest at `path`, checked to be one of `kinds` (`check_format`)."""
    doc = read_json(path)
    check_format(doc, kinds, path)
    return doc


def read_state(step_dir: str | Path) -> dict[str, Any]:
    """state.json of a training checkpoint (0.1's, without "format", included)."""
    path = Path(step_dir) / STATE_FILE
    state = read_json(path)
    if not isinstance(state, dict) or "step" not in state:
        raise CheckpointError(f"{path}: expected a JSON object with 'step', got {str(state)[:80]!r}")
    if "format" in state:
        check_format(state, "checkpoint", path)
    return state


# ----------------------------------------------------------------------------- a run's checkpoints
def step_dir_name(step: int) -> str:
    return f"step_{step:08d}"


def complete_checkpoints(ckpt_root: Path) -> list[tuple[int, Path]]:
    """(step, dir) of every complete numbered checkpoint, oldest first."""
    if not ckpt_root.is_dir():
        return []
    found = []
    for entry in ckpt_root.iterdir():
        m = STEP_DIR.match(entry.name)
        if m and entry.is_dir() and (entry / STATE_FILE).is_file():
            found.append((int(m.group(1)), entry))
    return sorted(found)


def _step_dir(p: Path) -> Path | None:
    if (p / STATE_FILE).is_file():
        return p
    for root in (p / "checkpoints", p):
        latest = root / "latest"
        if latest.exists() and (latest / STATE_FILE).is_file():
            # the step directory `latest` points to, in the caller's form (relative stays relative:
            # results recorded from a fresh and from a resumed run then name the same path)
            return root / os.readlink(latest) if latest.is_symlink() else latest
        found = complete_checkpoints(root)
        if found:
            return found[-1][1]
    return None


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory from: a run dir, its checkpoints/ dir, `latest` or a step dir."""
    step = _step_dir(Path(path))
    if step is None:
        raise NotAnArtifactError(f"no complete checkpoint under {path} (expected {STATE_FILE}, checkpoints/latest "
                                 "or step_*)")
    return step


# ----------------------------------------------------------------------------- any artifact
@dataclass(frozen=True)
class Artifact:
    """A directory of one kind: its manifest's content, and its weights by role ("model", "ema")."""

    kind: str
    directory: Path
    meta: dict[str, Any]
    files: dict[str, Path]
    state: dict[str, Any] | None = None  # a training checkpoint's state.json

    @property
    def manifest(self) -> Path:
        return self.directory / KINDS[self.kind].manifest

    def weights(self, which: str) -> Path:
        """The "model" or "ema" weights file; an error naming the directory if it has none."""
        if which not in ("ema", "model"):
            raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
        file = self.files.get(which)
        if file is None:
            raise CheckpointError(f"{self.directory}: saved without EMA weights; use which='model'")
        if not file.is_file():
            raise FileNotFoundError(f"{file}: weights file listed in {self.manifest} is missing")
        return file


def _weight_files(kind: str, meta: dict, directory: Path) -> dict[str, Path]:
    if kind == "cdit":
        names = {"model": MODEL_FILE, "ema": meta.get("ema_file")}
    elif kind == "world-metrics":
        names = {"model": "world_metrics.safetensors"}
    elif kind == "learned-vae":
        names = {}  # diffusers reads its own files; the manifest's "files" records them
    else:  # a policy, or the plain weights of a training checkpoint
        has_ema = EMA_FILE in (meta.get("files") or {}) or (directory / EMA_FILE).is_file()
        names = {"model": MODEL_FILE, "ema": EMA_FILE if has_ema else None}
    return {role: directory / name for role, name in names.items() if name}


def _not_found(path: Path, kinds: tuple[str, ...], why: str) -> NotAnArtifactError:
    in_run = bool(set(kinds) & set(RUN_KINDS))
    nouns = (["run"] if in_run else []) + [KINDS[k].noun for k in kinds if k != "checkpoint"]
    looked = [f"{KINDS[k].manifest} with 'format': {format_string(k)!r}" for k in kinds if k != "checkpoint"]
    if in_run:
        looked.append(f"a run's {STATE_FILE} (a step directory), checkpoints/latest, latest or step_NNNNNNNN/")
    make = "".join(f"; {KINDS[k].make}" for k in kinds if KINDS[k].make)
    return NotAnArtifactError(f"{path}: {why} {' or '.join(nouns)}; looked for {', '.join(looked)}{make}")


def locate(source: str | os.PathLike, kinds: Iterable[str] = ("cdit",), *, revision: str | None = None,
           cache_dir: str | os.PathLike | None = None) -> Path:
    """The local path of `source`: itself, or for a hub repository id `owner/name` (no such local path)
    its cached snapshot, once its config.json and the weights that names are downloaded."""
    from arforcing.utils.hub import HubUnavailableError, hub_file, looks_like_repo_id

    path = Path(source)
    on_hub = [k for k in kinds if KINDS[k].manifest == "config.json"]  # what a hub repository holds
    if path.exists() or not on_hub or not looks_like_repo_id(str(source)):
        return path
    repo, hint = str(source), "pass DIR as the model"
    try:
        config = hub_file(repo, "config.json", revision=revision, cache_dir=cache_dir, local_hint=hint)
    except HubUnavailableError as err:
        raise HubUnavailableError(f"{source}: no such local directory, and as a hub repository: {err}") from err
    meta = read_json(config)
    for file in _weight_files(check_format(meta, on_hub, config), meta, config.parent).values():
        hub_file(repo, file.name, revision=revision, cache_dir=cache_dir, local_hint=hint)
    return config.parent


def resolve(path: str | os.PathLike, kinds: str | Iterable[str]) -> Artifact:
    """The artifact of one of `kinds` at `path` (module docstring); errors name what was looked for."""
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    p = locate(path, kinds)
    if not p.exists():
        raise _not_found(p, kinds, "no such")
    if p.is_file():  # config.json, model.safetensors, ...: the directory holding it
        p = p.parent
    step = _step_dir(p) if set(kinds) & set(RUN_KINDS) else None
    directory = step or p
    state = read_state(directory) if step is not None else None
    for name in _MANIFESTS:
        if (directory / name).is_file():
            meta = read_json(directory / name)
            kind = check_format(meta, kinds, directory / name)
            break
    else:
        if state is None or "checkpoint" not in kinds:
            raise _not_found(p, kinds, "not an arforcing")
        kind, meta = "checkpoint", state
    return Artifact(kind, directory, meta, _weight_files(kind, meta, directory), state)

