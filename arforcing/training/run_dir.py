"""The run directory of `train`: one trainer at a time, and a resume that continues the same run.

Before the trainer writes anything into DIR, `start_run`:
1. checks that DIR is (or can be made) a writable directory, not a file;
2. takes `DIR/train.lock`: an exclusive `flock` held for the whole run, the file naming the holder's
   pid, host and start time. The kernel drops the lock when its process dies (kill -9 included), so a
   lock file left behind is stale and the next trainer takes it over, saying whose it was;
3. picks the checkpoint to resume from and reads it, every file checked against the SHA-256 recorded
   in its state.json. A damaged `latest` stops the run, naming the file; with
   `resume_from="previous-valid"` the newest intact earlier checkpoint is used instead, and each
   damaged one is renamed `step_XXXXXXXX.corrupt` (kept for inspection, never pruned or resumed);
4. refuses a directory that has a training record (metrics.jsonl) but no checkpoint: resuming is
   impossible there and a fresh start would overwrite that record. `restart=True` starts from step 0
   after moving metrics.jsonl, checkpoints/, tb/ and config.yaml to `DIR/previous/<UTC time>/`.
   A run killed before its first checkpoint was due (every recorded step is before the first
   multiple of `checkpoint.every` and before `train.max_steps`) lost nothing a checkpoint would
   have kept: it starts again from step 0, moving its record aside the same way, and says so;
5. compares the config with the checkpoint's. Fields that do not change what is trained
   (`RESUMABLE_FIELDS`) may differ; any other difference is refused with the list of changed fields,
   unless `allow_config_change=True`: then the change is recorded, with its step, in the
   `config_changes` list of every later state.json. `model.*` never changes on resume (the
   checkpoint's weights have the old shapes).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from arforcing.config import Config, config_to_dict
from arforcing.utils.artifacts import CheckpointError
from arforcing.training import checkpoint as ckpt
from arforcing.utils.digest import CorruptWeightsError

LOCK_NAME = "train.lock"
RESUME_CHOICES = ("latest", "previous-valid")
# fields that change how the run is executed or logged, never what it computes (init.* is only
# applied at step 0, so it cannot matter on resume)
RESUMABLE_FIELDS = frozenset({
    "train.max_steps", "train.num_threads", "checkpoint.every", "checkpoint.keep_every",
    "log.tensorboard", "log.progress", "data.num_workers", "init.kind", "init.path",
})


class RunDirError(ValueError):
    """A run directory that cannot be used as asked; the message names what is wrong and the way out."""


class DamagedCheckpointError(RunDirError):
    """The checkpoint to resume from has a file whose digest differs from its record (exit 1)."""

    exit_code = 1


class RunLockedError(RunDirError):
    """Another live trainer holds the run directory's lock."""


def _describe(holder: dict) -> str:
    if not holder:
        return "holder unknown"
    since = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(since)) if isinstance(since, (int, float)) else "?"
    return f"pid {holder.get('pid')} on host {holder.get('host')}, since {when}"


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class RunLock:
    """An exclusive lock on a run directory (see the module docstring)."""

    def __init__(self, out_dir: Path):
        self.path = Path(out_dir) / LOCK_NAME
        self.fd: int | None = None

    def _holder(self, fd: int) -> dict:
        try:
            data = json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "{}")
        except (ValueError, UnicodeDecodeError):
            return {}
        return data if isinstance(data, dict) else {}

    def acquire(self) -> str | None:
        """Take the lock; returns a note when a stale lock was taken over. Raises RunLockedError."""
        for _ in range(5):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                os.close(fd)
                raise RunLockedError(
                    f"{self.path.parent}: another trainer is using this run directory ({_describe(holder)}, "
                    f"lock {self.path}); two trainers on one directory would interleave metrics.jsonl and "
                    "overwrite each other's checkpoints. Wait for it to finish, stop it, or use another --out"
                ) from None
            except OSError as err:
                if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    os.close(fd)
                    raise
                # a file system without flock: fall back to the recorded pid on this host
                holder = self._holder(fd)
                if holder.get("host") == socket.gethostname() and holder.get("pid") != os.getpid() \
                        and _pid_alive(holder.get("pid")):
                    os.close(fd)
                    raise RunLockedError(f"{self.path.parent}: another trainer is using this run directory "
                                         f"({_describe(holder)}, lock {self.path})") from None
            try:  # a holder that just finished unlinks the file: our lock would be on a dead inode
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            previous = self._holder(fd)
            me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                  "argv": sys.argv[:8]}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(me) + "\n").encode("utf-8"), 0)
            os.fsync(fd)
            self.fd = fd
            if previous:
                return (f"took over the stale lock {self.path} of a trainer that is no longer running "
                        f"({_describe(previous)})")
            return None
        raise RunDirError(f"{self.path}: could not take the lock (the file kept being replaced)")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        os.close(self.fd)
        self.fd = None


@dataclass
class RunStart:
    """What `start_run` decided: where to resume from (None: step 0) and what to tell the user."""

    lock: RunLock | None
    checkpoint: Path | None = None
    saved: dict[str, Any] | None = None
    config_changes: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()


def open_run_dir(out_dir: Path) -> None:
    """Create `out_dir` if needed; a clear error if it is a file or cannot be written."""
    if out_dir.exists() and not out_dir.is_dir():
        raise RunDirError(f"--out {out_dir}: is a file, not a directory; pass a directory for the run")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunDirError(f"--out {out_dir}: cannot create the run directory ({err.strerror})") from err
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise RunDirError(f"--out {out_dir}: the run directory is not writable (permission denied)")


def history_steps(out_dir: Path) -> list[int]:
    """Steps recorded in DIR/metrics.jsonl (lines cut by a kill are skipped)."""
    path = out_dir / "metrics.jsonl"
    if not path.is_file():
        return []
    steps = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            steps.append(record["step"])
    return steps


def first_checkpoint_step(out_dir: Path, cfg: Config) -> int:
    """The step of the first checkpoint of the run in DIR: the first multiple of `checkpoint.every`,
    or `train.max_steps` if sooner, as recorded in DIR/config.yaml (the running config otherwise)."""
    every, max_steps = cfg.checkpoint.every, cfg.train.max_steps
    try:
        recorded = yaml.safe_load((out_dir / "config.yaml").read_text())
        every = int(recorded["checkpoint"]["every"])
        max_steps = int(recorded["train"]["max_steps"])
    except (OSError, ValueError, TypeError, KeyError, yaml.YAMLError):
        pass
    return max(1, min(every, max_steps))


def archive_previous(out_dir: Path) -> str | None:
    """Move the old record of a run to DIR/previous/<UTC time>/; returns a note, or None if nothing moved."""
    names = [n for n in ("metrics.jsonl", "checkpoints", "tb", "config.yaml") if (out_dir / n).exists()]
    if not names:
        return None
    dest = out_dir / "previous" / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    while dest.exists():
        dest = dest.with_name(dest.name + "_")
    dest.mkdir(parents=True)
    for name in names:
        os.replace(out_dir / name, dest / name)
    return f"restart: moved {', '.join(names)} to {dest}; training starts from step 0"


def _checkpoint_or_error(found: Path) -> dict[str, Any]:
    try:
        return ckpt.read_checkpoint(found)
    except (CheckpointError, CorruptWeightsError, FileNotFoundError) as err:
        earlier = [d.name for _, d in ckpt.complete_checkpoints(found.parent) if d.name != found.name]
        hint = (f"pass --resume-from previous-valid to resume from the newest intact earlier checkpoint "
                f"(present: {', '.join(earlier)})" if earlier else "no earlier checkpoint exists; pass --restart "
                "to start again from step 0 (the old record is kept under previous/)")
        cls = DamagedCheckpointError if isinstance(err, CorruptWeightsError) else RunDirError
        raise cls(f"cannot resume from {found}: {err}; {hint}") from err


def _previous_valid(ckpt_root: Path, notes: list[str]) -> tuple[Path | None, dict | None]:
    found = ckpt.complete_checkpoints(ckpt_root)
    for _, directory in reversed(found):
        try:
            saved = ckpt.read_checkpoint(directory)
        except (CheckpointError, CorruptWeightsError, FileNotFoundError) as err:
            aside = directory.with_name(directory.name + ".corrupt")
            os.replace(directory, aside)
            notes.append(f"skipped the damaged checkpoint {directory} ({err}); renamed it {aside.name}")
            continue
        notes.append(f"resuming from {directory} (step {saved['state']['step']}), the newest intact checkpoint")
        return directory, saved
    if found:
        raise RunDirError(f"{ckpt_root}: no intact checkpoint left ({len(found)} damaged, renamed *.corrupt); "
                          "pass --restart to start again from step 0")
    return None, None


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def saved_config(checkpoint: Path, state: dict) -> dict:
    if isinstance(state.get("config"), dict):
        return state["config"]
    path = checkpoint / "config.yaml"
    return yaml.safe_load(path.read_text()) if path.is_file() else {}


def config_diff(old: dict, new: dict) -> dict[str, tuple[Any, Any]]:
    """{dotted field: (old, new)} of every field that differs.

    A field the old config lacks (added to the schema since) counts as its default, so a checkpoint
    written by an older version resumes unless the new field is set; a field the schema no longer
    has cannot be set, so it is not compared."""
    a, b, defaults = _flat(old), _flat(new), _flat(config_to_dict(Config()))
    return {k: (a.get(k), b[k]) for k in sorted(b) if a.get(k, defaults.get(k)) != b[k]}


def check_config_change(checkpoint: Path, state: dict, cfg: Config, allow: bool) -> dict | None:
    """The change record of this resume (None: same config); raises RunDirError for a refused change."""
    diff = {k: v for k, v in config_diff(saved_config(checkpoint, state), config_to_dict(cfg)).items()
            if k not in RESUMABLE_FIELDS}
    if not diff:
        return None
    table = "\n".join(f"  {k}: {old!r} -> {new!r}" for k, (old, new) in diff.items())
    fixed = [k for k in diff if k.startswith("model.")]
    if fixed:
        raise RunDirError(
            f"cannot resume {checkpoint} with another model ({', '.join(fixed)}): its weights have the old "
            f"shapes. Changed fields:\n{table}\nStart a new run directory instead (init.kind=ours "
            f"init.path={checkpoint} starts from these weights only if the architecture matches)")
    if not allow:
        raise RunDirError(
            f"the config differs from the one {checkpoint} was trained with:\n{table}\nResuming would mix two "
            "configs in one run. Use the old values, start a new --out, or pass --allow-config-change to "
            "continue with the new values (the change is recorded with its step in state.json)")
    return {"step": int(state["step"]), "changes": {k: {"from": o, "to": n} for k, (o, n) in diff.items()}}


def start_run(out_dir: str | Path, cfg: Config, *, restart: bool = False, allow_config_change: bool = False,
              resume_from: str = "latest") -> RunStart:
    """Lock DIR and decide how the run starts (module docstring); nothing but the lock is written."""
    if resume_from not in RESUME_CHOICES:
        raise RunDirError(f"--resume-from {resume_from!r}: expected one of {', '.join(RESUME_CHOICES)}")
    out_dir = Path(out_dir)
    open_run_dir(out_dir)
    lock = RunLock(out_dir)
    start = RunStart(lock=None)
    note = lock.acquire()
    start.lock = lock
    if note:
        start.notes.append(note)
    try:
        _decide(start, out_dir, cfg, restart, allow_config_change, resume_from)
    except BaseException:
        lock.release()
        raise
    return start


def _decide(start: RunStart, out_dir: Path, cfg: Config, restart: bool, allow: bool, resume_from: str) -> None:
    ckpt_root = out_dir / "checkpoints"
    if restart:
        note = archive_previous(out_dir)
        if note:
            start.notes.append(note)
        return
    if resume_from == "previous-valid":
        start.checkpoint, start.saved = _previous_valid(ckpt_root, start.notes)
    else:
        start.checkpoint = ckpt.find_resume_checkpoint(ckpt_root)
        start.saved = _checkpoint_or_error(start.checkpoint) if start.checkpoint is not None else None
    if start.saved is None:
        steps = history_steps(out_dir)
        first = first_checkpoint_step(out_dir, cfg)
        if steps and max(steps) < first:
            note = archive_previous(out_dir)
            start.notes.append(f"no checkpoint was due yet (metrics.jsonl records steps up to {max(steps)}, the first "
                               f"checkpoint is at step {first}): starting again from step 0"
                               + (f" ({note.split('; ')[0].removeprefix('restart: ')})" if note else ""))
            return
        if steps:
            where = "is missing" if not ckpt_root.exists() else "holds no complete checkpoint"
            raise RunDirError(
                f"{out_dir}: metrics.jsonl records {len(steps)} steps (last step {max(steps)}) but {ckpt_root} "
                f"{where}, so the run cannot resume, and starting again would overwrite that record. Restore "
                "the checkpoints, use another --out, or pass --restart to start from step 0 (the old "
                "metrics.jsonl, tb/ and config.yaml are moved to previous/)")
        return
    state = start.saved["state"]
    if resume_from != "previous-valid":  # previous-valid already said which checkpoint it took
        start.notes.append(f"resuming from step {int(state['step'])} ({start.checkpoint})")
    start.config_changes = list(state.get("config_changes") or [])
    change = check_config_change(start.checkpoint, state, cfg, allow)
    if change is not None:
        start.config_changes.append(change)
        start.notes.append(f"config changed at step {change['step']} ({', '.join(change['changes'])}); "
                           "recorded under config_changes in every later state.json")

