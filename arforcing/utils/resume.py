"""Resumable results: finished units of work kept as shards in a work directory pinned to its run.

    store = ResumeStore(out / "plan_recon.work", fingerprint)            # JSON records
    store = ResumeStore(work, fingerprint, NPZ, shard_dir=work / "shards")  # numpy arrays per key
    todo = [k for k in keys if k not in store]
    store.add({key: record, ...})                                        # one shard, written atomically
    store.records[key]

The work directory holds `run.json`, the fingerprint of the run (everything that determines its
numbers). A directory pinned to a different fingerprint is refused with the differing fields named,
so results of two configurations are never mixed. Every `add` writes one shard atomically, named by
a hash of its keys, so a kill at any instant loses at most the batch in flight and processes that
share the directory (sharded evaluation) never need to agree on shard numbers; `reload` reads the
shards other processes wrote since. The payload is a codec's: `JSON` (a shard is one object of
records by key) or `NPZ` (a shard is one `.npz` of its records' arrays stacked, keys in `uids`).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any, Mapping, Protocol

import numpy as np

from arforcing.utils.io import atomic_path, atomic_write_json

RUN_FILE = "run.json"
_MISSING = object()


def differing_fields(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields in which two JSON objects differ (nested objects are descended into;
    a field present in one only counts, even when the other's is null)."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, _MISSING), new.get(key, _MISSING)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += differing_fields(a, b, f"{prefix}{key}.")
        else:
            out.append(f"{prefix}{key}")
    return out


def read_pin(path: Path) -> dict | None:
    """The JSON object pinned in `path`, or None when there is none yet (errors say how to start over)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        old = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path}: unreadable ({err}); expected the JSON object the directory was pinned "
                         f"with: delete {path.parent} to start over") from err
    if not isinstance(old, dict):
        raise ValueError(f"{path}: expected a JSON object (the run's fingerprint), found {type(old).__name__}; "
                         f"delete {path.parent} to start over")
    return old


def pin_fingerprint(path: Path, fingerprint: dict) -> list[str]:
    """Pin `fingerprint` (a JSON object) in `path`: written atomically when the file is absent.
    Returns the fields in which the one already pinned there differs ([] when it is the same)."""
    new = json.loads(json.dumps(fingerprint))  # what the file will hold: tuples as lists etc.
    old = read_pin(path)
    if old is None:
        atomic_write_json(Path(path), new)
        return []
    return differing_fields(old, new)


class Codec(Protocol):
    """How a shard's records are written and read back; `load` raises ValueError for a malformed file."""

    suffix: str

    def save(self, path: Path, records: Mapping[str, Any]) -> None: ...

    def load(self, path: Path) -> dict[str, Any]: ...


class JsonCodec:
    """A shard is one JSON object {key: record}; records are JSON values."""

    suffix = ".json"

    def save(self, path: Path, records: Mapping[str, Any]) -> None:
        atomic_write_json(path, dict(records), indent=None)  # one line: shards are many and only read back

    def load(self, path: Path) -> dict[str, Any]:
        records = json.loads(path.read_text())
        if not isinstance(records, dict):
            raise ValueError(f"expected a JSON object of records by key, found {type(records).__name__}")
        return records


class NpzCodec:
    """A shard is one `.npz`: every array name of the records stacked over them (first axis, in key
    order) and the keys as the string array `uids`; records are {name: np.ndarray}, all with the
    same names and shapes within one shard. Loading never unpickles (allow_pickle=False)."""

    suffix = ".npz"
    KEYS = "uids"

    def save(self, path: Path, records: Mapping[str, Mapping[str, Any]]) -> None:
        rows = list(records.values())
        if any(self.KEYS in row for row in rows):
            raise ValueError(f"{path}: {self.KEYS!r} is the name of the keys array, not a record field")
        arrays = {name: np.stack([np.asarray(row[name]) for row in rows]) for name in rows[0]}
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **{self.KEYS: np.array(list(records))}, **arrays)

    def load(self, path: Path) -> dict[str, Any]:
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {name: z[name] for name in z.files}
        except (OSError, EOFError, KeyError, zipfile.BadZipFile) as err:  # what a damaged zip raises
            raise ValueError(str(err) or type(err).__name__) from err
        keys = arrays.pop(self.KEYS, None)
        if keys is None or keys.ndim != 1 or any(a.shape[:1] != keys.shape for a in arrays.values()):
            raise ValueError(f"expected a 1-d {self.KEYS!r} array and one row per key in every array")
        return {str(k): {name: a[i] for name, a in arrays.items()} for i, k in enumerate(keys)}


JSON, NPZ = JsonCodec(), NpzCodec()


class ResumeStore:
    """The finished records of one run, by key (see the module docstring).

    work_dir: holds `run.json`; shard_dir: where the shards go (default: the work directory itself;
    a run that keeps other files there gives its shards a folder of their own). A damaged shard is
    refused with its path rather than skipped: atomic writes never leave one, so it means the
    directory was altered, and silently recomputing would hide that.
    """

    def __init__(self, work_dir: str | Path, fingerprint: dict, codec: Codec = JSON,
                 shard_dir: str | Path | None = None) -> None:
        self.dir = Path(work_dir)
        self.shard_dir = Path(shard_dir) if shard_dir is not None else self.dir
        self.codec = codec
        diff = pin_fingerprint(self.dir / RUN_FILE, fingerprint)
        if diff:
            raise ValueError(f"{self.dir}: partial results of a different run (differs in: {', '.join(diff)}); "
                             "resuming would mix a different evaluation's results into this one: use another "
                             "--out directory or delete it to start over")
        self.records: dict[str, Any] = {}
        self._read: set[str] = set()
        self.reload()

    def reload(self) -> None:
        """Read the shards not read yet (those other processes wrote since, under sharded evaluation)."""
        for path in sorted(self.shard_dir.glob(f"shard_*{self.codec.suffix}")):
            if path.name in self._read:
                continue
            try:
                records = self.codec.load(path)
            except ValueError as err:
                raise ValueError(f"{path}: unreadable result shard ({err}); delete it to recompute its "
                                 f"records, or delete {self.dir} to start over") from err
            self.records.update(records)
            self._read.add(path.name)

    def __contains__(self, key: str) -> bool:
        return key in self.records

    def add(self, records: Mapping[str, Any]) -> None:
        """Write `records` as one shard (atomically) and count them finished."""
        if not records:
            raise ValueError("a shard needs at least one record")
        name = hashlib.sha256("|".join(sorted(records)).encode()).hexdigest()[:16]
        path = self.shard_dir / f"shard_{name}{self.codec.suffix}"
        self.codec.save(path, records)
        self.records.update(records)
        self._read.add(path.name)
