"""One check for every weight file that is read: its SHA-256 against the digest recorded when it was written.

`verify_weights(path)` finds the record of `path` and compares; every reader of weights calls it
before it uses them (training resume and `init.path`, evaluation, `model info`, policies, VAEs,
world metrics, hub downloads). Where the record lives:

- a training checkpoint: `state.json` of the step directory, `"files": {relative path: {"sha256",
  "bytes"}}` (also covers `rng/` files);
- a model directory (`save_model`) or a policy directory (`save_policy`): `config.json` `"files"`;
- a learned VAE (`save_learned_vae`): `tokenizer.json` `"files"`;
- world metrics: `world_metrics.json` `"weights_sha256"`;
- the Hugging Face hub cache: `snapshots/<rev>/<file>` links to `blobs/<digest>`, the SHA-256 of an
  LFS file (weights) or the git blob SHA-1 of a small one.

A file without a record (written before digests were recorded, or by another tool) is not
checked. A mismatch raises `CorruptWeightsError`, which names the file, the record and what to
do; the CLI reports it as a run-time failure (exit 1): the file was damaged after it was written.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_HEX40 = re.compile(r"^[0-9a-f]{40}$")
CHECKPOINT_HINT = ("restore the file, or use an earlier checkpoint of the run (train: --resume-from previous-valid; "
                   "eval or init.path: DIR/checkpoints/step_N)")


class CorruptWeightsError(ValueError):
    """A weight file whose content differs from the digest recorded for it (names both and the way out)."""

    exit_code = 1  # arforcing.cli: a run-time failure, like an I/O error


@dataclass(frozen=True)
class DigestRecord:
    """What was recorded about one file: `sha256` (or a git blob `sha1`), its size when known, where."""

    manifest: Path
    sha256: str | None = None
    bytes: int | None = None
    git_sha1: str | None = None
    hint: str = "restore the file from a copy or write it again"


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _git_blob_sha1(path: Path) -> str:
    digest = hashlib.sha1(f"blob {path.stat().st_size}\0".encode())
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # an unreadable manifest is reported by the reader of that manifest


def _from_files(manifest: Path, rel: str, hint: str) -> DigestRecord | None:
    doc = _json(manifest)
    files = doc.get("files") if isinstance(doc, dict) else None
    entry = files.get(rel) if isinstance(files, dict) else None
    if isinstance(entry, dict) and isinstance(entry.get("sha256"), str):
        size = entry.get("bytes")
        return DigestRecord(manifest, sha256=entry["sha256"], bytes=size if isinstance(size, int) else None, hint=hint)
    return None


def recorded_digest(path: str | Path) -> DigestRecord | None:
    """The record of `path` (module docstring), or None when nothing recorded its digest."""
    path = Path(path)
    # a training checkpoint: state.json in the step directory (the file may sit in rng/)
    for depth, directory in enumerate(path.parents):
        if depth > 1:
            break
        state = directory / "state.json"
        if state.is_file():
            record = _from_files(state, path.relative_to(directory).as_posix(), CHECKPOINT_HINT)
            if record is not None:
                return record
    parent = path.parent
    for name, hint in (("config.json", "restore the file, or write the directory again (re-import or re-save it)"),
                       ("tokenizer.json", "restore the file, or train the VAE again (`arforcing tokenizer train`)")):
        if path.name != name and (parent / name).is_file():
            record = _from_files(parent / name, path.name, hint)
            if record is not None:
                return record
    meta = parent / "world_metrics.json"
    if path.name != meta.name and meta.is_file():
        doc = _json(meta)
        if isinstance(doc, dict) and isinstance(doc.get("weights_sha256"), str) and path.suffix == ".safetensors":
            return DigestRecord(meta, sha256=doc["weights_sha256"],
                                hint="restore the file (its record is world_metrics.json's weights_sha256), or train the metric "
                                     "models again (`arforcing metrics train`)")
    if path.is_symlink():  # the hub cache: snapshots/<rev>/<file> -> ../../blobs/<digest>
        blob = path.resolve()
        if blob.parent.name == "blobs" and "snapshots" in path.parts:
            hint = (f"delete {path} and {blob} and download it again (or `hf download ... --force-download`)")
            if _HEX64.match(blob.name):
                return DigestRecord(blob, sha256=blob.name, hint=hint)
            if _HEX40.match(blob.name):
                return DigestRecord(blob, git_sha1=blob.name, hint=hint)
    return None


def verify_weights(path: str | Path, record: DigestRecord | None = None, *, unrecorded: bool = True) -> str | None:
    """Check `path` against its recorded digest (found with `recorded_digest` unless given).

    Returns the file's SHA-256 (one read). A file without a record is hashed too (callers record
    the digest) unless `unrecorded=False`, which returns None for it without reading it (a 12 GB
    checkpoint from elsewhere). Raises FileNotFoundError for a missing file and
    `CorruptWeightsError` for a mismatch.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file missing")
    record = recorded_digest(path) if record is None else record
    if record is not None and record.bytes is not None:
        size = path.stat().st_size
        if size != record.bytes:
            raise CorruptWeightsError(f"{path}: {size} bytes, {record.manifest.name} records {record.bytes} "
                                      f"(truncated or replaced; record {record.manifest}); {record.hint}")
    if record is None and not unrecorded:
        return None
    sha = sha256_file(path)
    if record is None:
        return sha
    if record.git_sha1 is not None:
        ok = _git_blob_sha1(path) == record.git_sha1
    else:
        ok = sha == record.sha256
    if not ok:
        raise CorruptWeightsError(f"{path}: SHA-256 differs from the one recorded in {record.manifest.name} (the "
                                  f"file was corrupted after it was written; record {record.manifest}); {record.hint}")
    return sha


def file_record(path: str | Path) -> dict[str, Any]:
    """{"sha256", "bytes"} of a file, as the manifests above record it."""
    path = Path(path)
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


__all__ = ["CHECKPOINT_HINT", "CorruptWeightsError", "DigestRecord", "file_record", "recorded_digest", "sha256_file", "verify_weights"]
