"""Latent cache: a dataset's frames encoded once by a tokenizer, read by training and evaluation.

Layout of a cache directory::

    meta.json     format, dataset, image size, tokenizer name + identity, latent shape, dtype,
                  seed, batch size, a digest of the trajectories (names, lengths, poses, each frame
                  file's size and modification time) and one per trajectory, complete
    index.json    {traj_name: [start, length]}: rows of the arrays below, in trajectory order
    latents.npy   (N_frames, C, h, w) float16 (default) or float32, a numpy memmap
    poses.npy     (N_frames, 3) float64 [x, y, yaw]: training never needs the JPEG folder
    done.npy      (N_trajectories,) uint8: 1 once a trajectory's latents are on disk

Why float16 by default: SD latents (x 0.18215) and pixel latents have magnitudes of a few units,
where float16's relative precision (2^-11 ~ 5e-4) is far below both the diffusion noise and the
VAE's own posterior noise (and below 1/8 of a uint8 grey level for pixel latents), while halving
disk space and read bandwidth. Choose float32 for exact round trips.

Resuming: a trajectory's latents are written and flushed, then its `done` byte is set and
flushed, so after an interruption (exception, SIGKILL) a re-run re-encodes only the trajectories
not marked done. Stochastic encoders draw their noise from a generator seeded by (seed,
trajectory position, batch start) with the batch size recorded in meta.json, so an interrupted
and resumed build equals an uninterrupted one bit for bit.

Staleness: a cache built with another tokenizer identity, image size, latent shape, dtype or
another set of trajectories is refused (`StaleCacheError` names both values and how to rebuild).
Opening a cache re-computes the digest from the dataset folder it was built from (when that folder
is present), so training never reads latents of frames or poses that have changed since.

Why frame size + mtime rather than a hash of each JPEG: it costs one `stat` per frame, so opening
a million-frame cache stays a matter of seconds, while hashing would read the whole dataset on
every training start. Any tool that rewrites a frame changes its mtime. What it misses: a replacement
that keeps both size and mtime (`cp -p`, `rsync -t` of a same-size file); what it over-reports: a
copy of the dataset that does not preserve times makes the cache stale (rebuild it once).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from arforcing.data.format import TRAJ_DATA, DataFormatError, DatasetPaths, Trajectory, load_trajectory
from arforcing.data.images import load_frames
from arforcing.utils.io import atomic_write_json

CACHE_FORMAT = "arforcing.latent-cache/1"
META, INDEX, LATENTS, POSES, DONE = "meta.json", "index.json", "latents.npy", "poses.npy", "done.npy"
DTYPES = ("float16", "float32")
# what must agree between a cache on disk and a build request; `refused if different`
_CHECKED = ("format", "dataset", "tokenizer_identity", "image_size", "latent_shape", "dtype", "trajectories_digest")


class StaleCacheError(ValueError):
    """A cache on disk does not match the tokenizer / image size / data it is asked for."""


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def cache_trajectories(paths: DatasetPaths, names: Sequence[str] | None = None) -> list[Trajectory]:
    """The trajectories to cache: `names`, or every folder of the dataset holding a traj_data.pkl.

    Each is validated (poses, frame files); all problems are reported together.
    """
    if names is None:
        names = [n for n in paths.trajectory_names() if (paths.traj_dir(n) / TRAJ_DATA).is_file()]
    out, bad = [], []
    for name in names:
        try:
            out.append(load_trajectory(paths.traj_dir(name)))
        except (DataFormatError, FileNotFoundError) as err:
            bad.append(str(err))
    if bad:
        raise DataFormatError(f"cannot cache {paths.data_dir}: {len(bad)} invalid trajectories:\n  " + "\n  ".join(bad))
    if not out:
        raise DataFormatError(f"{paths.data_dir}: no trajectories (folders with {TRAJ_DATA}) to cache")
    return out


def trajectory_digest(t: Trajectory) -> str:
    """Name, length, poses and every frame file's (size, mtime) of one trajectory (see the module doc)."""
    h = hashlib.sha256()
    h.update(f"{t.name}:{t.n_frames};".encode())
    h.update(np.ascontiguousarray(t.position, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(t.yaw, dtype=np.float64).tobytes())
    for i in range(t.n_frames):
        st = t.frame_path(i).stat()
        h.update(f"{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def trajectories_digests(trajs: Sequence[Trajectory]) -> tuple[str, dict[str, str]]:
    each = {t.name: trajectory_digest(t) for t in trajs}
    h = hashlib.sha256("".join(f"{n}={d};" for n, d in each.items()).encode())
    return h.hexdigest()[:16], each


def _changed_message(path: Path, data_dir: Path, meta: dict, new: dict[str, str]) -> str:
    old = meta.get("trajectory_digests")
    if old:
        changed = sorted(n for n in set(old) | set(new) if old.get(n) != new.get(n))
        what = f"{len(changed)} trajectories changed ({', '.join(changed[:5])}{', ...' if len(changed) > 5 else ''})"
    else:
        what = "the trajectories differ (the cache records no per-trajectory digests)"
    return (f"latent cache {path} is stale: since it was built from {data_dir}, {what}: their poses, frame count "
            f"or frame files (size or modification time) are not the ones encoded (trajectories_digest "
            f"{meta.get('trajectories_digest')!r} on disk). Rebuild it (`rm -r {path}`, "
            f"then `arforcing tokenizer encode ... --out {path}`) or pass another --out.")


def _stale_message(path: Path, key: str, on_disk: object, wanted: object) -> str:
    return (
        f"latent cache {path} is stale: it was built with {key} = {on_disk!r}, but this run uses "
        f"{key} = {wanted!r}. Rebuild it (delete the folder, `rm -r {path}`, then run "
        f"`arforcing tokenizer encode ... --out {path}` again) or pass another --out."
    )


def build_latent_cache(
    paths: DatasetPaths,
    tokenizer,
    image_size: int,
    out: str | Path,
    batch_size: int = 64,
    *,
    dtype: str = "float16",
    seed: int = 0,
    trajectories: Sequence[str] | None = None,
    workers: int = 0,
    progress: bool = False,
    log: Callable[[str], None] = _stderr,
) -> "LatentCache":
    """Encode every frame of `paths`' trajectories with `tokenizer` into the cache `out`.

    Resumes a partial cache; returns the open, complete cache. `workers` decodes JPEGs in threads.
    """
    if dtype not in DTYPES:
        raise ValueError(f"latent cache dtype must be one of {DTYPES}, got {dtype!r}")
    out = Path(out)
    trajs = cache_trajectories(paths, trajectories)
    digest, per_trajectory = trajectories_digests(trajs)
    wanted = {
        "format": CACHE_FORMAT,
        "dataset": paths.dataset,
        "root": str(paths.root),
        "tokenizer": tokenizer.name,
        "tokenizer_identity": tokenizer.identity(),
        "image_size": int(image_size),
        "latent_shape": list(tokenizer.latent_shape(int(image_size))),
        "dtype": dtype,
        "seed": int(seed),
        "batch_size": int(batch_size),
        "trajectories_digest": digest,
        "trajectory_digests": per_trajectory,
        "n_trajectories": len(trajs),
        "n_frames": int(sum(t.n_frames for t in trajs)),
        "complete": False,
    }
    meta_file = out / META
    if meta_file.is_file():
        meta = _read_json(meta_file)
        for key in _CHECKED:
            if meta.get(key) != wanted[key]:
                if key == "trajectories_digest":
                    raise StaleCacheError(_changed_message(out, paths.data_dir, meta, per_trajectory))
                raise StaleCacheError(_stale_message(out, key, meta.get(key), wanted[key]))
        if meta.get("complete"):
            log(f"latent cache {out} is complete ({meta['n_frames']} frames) and matches the data; nothing to do")
            return LatentCache.open(out, verify_data=False)
        if meta["batch_size"] != batch_size:
            log(f"resuming {out} with its recorded batch size {meta['batch_size']} (asked: {batch_size})")
        meta = {**wanted, "batch_size": meta["batch_size"], "seed": meta["seed"]}
    else:
        meta = wanted
        _create_arrays(out, trajs, meta)
        atomic_write_json(meta_file, meta)  # written last: its presence means the arrays exist

    index = _read_json(out / INDEX)
    latents = _map(out / LATENTS, "r+")
    done = _map(out / DONE, "r+")
    todo = [i for i in range(len(trajs)) if not done[i]]
    if len(todo) < len(trajs):
        log(f"resuming latent cache {out}: {len(trajs) - len(todo)} of {len(trajs)} trajectories already encoded")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(trajs[i].n_frames for i in todo), unit="frame", desc=f"encode {paths.dataset}")
    bs = meta["batch_size"]
    for ti in todo:
        traj = trajs[ti]
        start, length = index[traj.name]
        for b in range(0, length, bs):
            frame_ids = range(b, min(b + bs, length))
            images = load_frames([traj.frame_path(i) for i in frame_ids], int(image_size), workers=workers)
            gen = torch.Generator().manual_seed(_batch_seed(meta["seed"], ti, b))
            z = tokenizer.encode(images, generator=gen)
            latents[start + b : start + b + len(frame_ids)] = z.cpu().numpy().astype(dtype)
            if bar is not None:
                bar.update(len(frame_ids))
        latents.flush()  # the latents reach the disk before the trajectory is marked done
        done[ti] = 1
        done.flush()
    if bar is not None:
        bar.close()
    del latents, done
    atomic_write_json(meta_file, {**meta, "complete": True})
    return LatentCache.open(out, verify_data=False)


def _verify_data(path: Path, meta: dict, names: list[str], paths: DatasetPaths | None,
                 log: Callable[[str], None]) -> None:
    paths = paths or DatasetPaths(meta["root"], meta["dataset"])
    if not paths.data_dir.is_dir():
        log(f"latent cache {path}: its dataset folder {paths.data_dir} is not here, so the cache cannot be "
            "checked against the frames and poses it was built from")
        return
    try:
        digest, each = trajectories_digests(cache_trajectories(paths, names))
    except (DataFormatError, FileNotFoundError) as err:
        raise StaleCacheError(f"latent cache {path} is stale: the data it was built from changed: {err}") from err
    if digest != meta.get("trajectories_digest"):
        raise StaleCacheError(_changed_message(path, paths.data_dir, meta, each))


def _read_json(path: Path) -> dict:
    """A cache's JSON file; a garbled or cut one is named, with the way out."""
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing; the latent cache {path.parent} is incomplete: rebuild it with "
                                "`arforcing tokenizer encode`") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataFormatError(f"{path}: not valid JSON ({err}); the latent cache {path.parent} is damaged: delete it "
                              "and run `arforcing tokenizer encode` again") from None
    if not isinstance(doc, dict):
        raise DataFormatError(f"{path}: expected a JSON object, got {type(doc).__name__}; the latent cache "
                              f"{path.parent} is damaged: delete it and run `arforcing tokenizer encode` again")
    return doc


def _map(path: Path, mode: str = "r") -> np.ndarray:
    """A cache array as a memmap; a truncated or garbled .npy is named, with the way out."""
    try:
        return np.load(path, mmap_mode=mode)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing; the latent cache {path.parent} is incomplete: rebuild it with "
                                "`arforcing tokenizer encode`") from None
    except (ValueError, OSError, EOFError) as err:
        raise DataFormatError(f"{path}: not a readable .npy array ({err}); it is truncated or garbled: delete "
                              f"{path.parent} and run `arforcing tokenizer encode` again") from None


def _batch_seed(seed: int, traj_pos: int, batch_start: int) -> int:
    words = np.random.SeedSequence([seed, traj_pos, batch_start]).generate_state(2, dtype=np.uint32)
    return int(words[0]) << 32 | int(words[1])


def _create_arrays(out: Path, trajs: Sequence[Trajectory], meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    index, start = {}, 0
    for t in trajs:
        index[t.name] = [start, t.n_frames]
        start += t.n_frames
    latents = np.lib.format.open_memmap(
        out / LATENTS, mode="w+", dtype=meta["dtype"], shape=(start, *meta["latent_shape"])
    )
    del latents
    poses = np.lib.format.open_memmap(out / POSES, mode="w+", dtype=np.float64, shape=(start, 3))
    for t in trajs:
        s, n = index[t.name]
        poses[s : s + n, :2] = t.position
        poses[s : s + n, 2] = t.yaw
    poses.flush()
    del poses
    done = np.lib.format.open_memmap(out / DONE, mode="w+", dtype=np.uint8, shape=(len(trajs),))
    done.flush()
    del done
    atomic_write_json(out / INDEX, index)


class LatentCache:
    """A complete latent cache, opened read-only (memory-mapped; picklable for DataLoader workers)."""

    def __init__(self, path: Path, meta: dict, index: dict[str, list[int]]):
        self.path = path
        self.meta = meta
        self._index = index
        self._latents: np.ndarray | None = None
        self._poses: np.ndarray | None = None

    @classmethod
    def open(cls, path: str | Path, tokenizer=None, image_size: int | None = None, *,
             paths: DatasetPaths | None = None, verify_data: bool = True,
             log: Callable[[str], None] = _stderr) -> "LatentCache":
        """Open a cache; with `tokenizer` / `image_size`, refuse it unless they match what built it.

        `verify_data`: re-compute the trajectories' digest from `paths` (default: the dataset folder
        recorded at build time) and refuse a stale cache; skipped, with a note, if that folder is gone.
        """
        path = Path(path)
        meta_file = path / META
        if not meta_file.is_file():
            raise FileNotFoundError(
                f"{path}: not a latent cache (no {META}); build one with `arforcing tokenizer encode ... --out {path}`"
            )
        meta = _read_json(meta_file)
        if meta.get("format") != CACHE_FORMAT:
            raise ValueError(f"{meta_file}: format {meta.get('format')!r}, expected {CACHE_FORMAT!r}")
        if not meta.get("complete"):
            raise ValueError(
                f"latent cache {path} is incomplete (an interrupted build); run the same "
                "`arforcing tokenizer encode` again to resume it"
            )
        if tokenizer is not None and tokenizer.identity() != meta["tokenizer_identity"]:
            raise StaleCacheError(_stale_message(path, "tokenizer_identity", meta["tokenizer_identity"], tokenizer.identity()))
        if image_size is not None and int(image_size) != meta["image_size"]:
            raise StaleCacheError(_stale_message(path, "image_size", meta["image_size"], int(image_size)))
        index = _read_json(path / INDEX)
        n_frames = meta.get("n_frames")
        for name, width in ((LATENTS, None), (POSES, 3)):  # a cut or replaced array is named now, not mid-run
            array = _map(path / name)
            if (isinstance(n_frames, int) and array.shape[0] != n_frames) or (width and array.shape[1:] != (width,)):
                raise DataFormatError(f"{path / name}: shape {array.shape}, but {meta_file} records {n_frames} frames; "
                                      f"the cache is damaged: rebuild it (delete {path} and run `arforcing tokenizer "
                                      "encode` again)")
        if verify_data:
            _verify_data(path, meta, list(index), paths, log)
        return cls(path, meta, index)

    # -- arrays are mapped lazily, so pickling (spawned workers) copies no data ------------------
    def __getstate__(self) -> dict:
        return {**self.__dict__, "_latents": None, "_poses": None}

    @property
    def latents(self) -> np.ndarray:
        if self._latents is None:
            self._latents = _map(self.path / LATENTS)
        return self._latents

    @property
    def poses(self) -> np.ndarray:
        if self._poses is None:
            self._poses = _map(self.path / POSES)
        return self._poses

    # -- the FrameSource-shaped API -------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self._index)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return tuple(self.meta["latent_shape"])

    @property
    def image_size(self) -> int:
        return int(self.meta["image_size"])

    @property
    def tokenizer_identity(self) -> str:
        return self.meta["tokenizer_identity"]

    def _span(self, name: str) -> tuple[int, int]:
        try:
            start, length = self._index[name]
        except KeyError:
            raise KeyError(f"trajectory {name!r} is not in the latent cache {self.path}") from None
        return start, length

    def n_frames(self, name: str) -> int:
        return self._span(name)[1]

    def trajectory(self, name: str) -> Trajectory:
        start, n = self._span(name)
        p = np.array(self.poses[start : start + n])
        traj_dir = Path(self.meta["root"]) / self.meta["dataset"] / name
        return Trajectory(name, np.ascontiguousarray(p[:, :2]), np.ascontiguousarray(p[:, 2]), n, traj_dir)

    def frames(self, name: str, indices: Sequence[int]) -> torch.Tensor:
        """Latents of frames `indices` of trajectory `name`: float32 (N, C, h, w)."""
        start, n = self._span(name)
        idx = np.asarray([int(i) for i in indices], dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"trajectory {name!r}: frame index out of range 0..{n - 1} in {idx.tolist()}")
        return torch.from_numpy(self.latents[start + idx].astype(np.float32))

    def __repr__(self) -> str:
        m = self.meta
        return f"LatentCache({str(self.path)!r}, {m['dataset']}, {m['tokenizer_identity']}, {m['image_size']} px)"
