"""The GNM/NWM on-disk trajectory format: readers, writers and validation.

Layout of one dataset (what GNM's processing scripts produce and NWM reads)::

    <data_dir>/<traj_name>/0.jpg ... (T-1).jpg
    <data_dir>/<traj_name>/traj_data.pkl      {"position": (T, 2) metres, "yaw": (T,) or (T, 1) radians}
    <splits_dir>/<dataset>/{train,test}/traj_names.txt           one trajectory name per line
    <splits_dir>/<dataset>/test/{time,rollout,navigation_eval}.pkl  [(traj_name, curr_time, min_goal, max_goal)]

Frames are at 4 fps. `min_goal` / `max_goal` in an eval index are goal *offsets* relative to
`curr_time` (NWM builds them as max(min_dist, -curr_time) and min(max_dist, T - curr_time - 1)).

Every reader validates what it reads and raises `DataFormatError` naming the file, the field and
what was expected. Every writer is atomic (a reader sees the old or the new state, never half).
"""

from __future__ import annotations

import io
import os
import pickle
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np
from PIL import Image, UnidentifiedImageError

from arforcing.utils.io import atomic_write_pickle, atomic_write_text
from arforcing.utils.paths import PathEscapeError, check_component, child

TRAJ_DATA = "traj_data.pkl"
FRAME_EXT = ".jpg"
SPLIT_FILE = "traj_names.txt"
EVAL_KINDS = ("time", "rollout", "navigation_eval")
_FRAME_RE = re.compile(r"^(\d+)\.jpg$")


class DataFormatError(ValueError):
    """A file or value does not follow the trajectory format; the message names it."""


# --------------------------------------------------------------------------- safe pickle loading
# traj_data.pkl and the eval index pickles come from other people. A plain pickle.load would run
# arbitrary code, so only numpy array/scalar reconstruction (plus builtin containers, which need no
# globals) is allowed. numpy<2 pickles name `numpy.core.*`, numpy>=2 `numpy._core.*`; accept both.
_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # protocol-2 pickles store raw bytes through it; it only builds bytes
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):  # noqa: D401 - pickle API
        canonical = module.replace("numpy._core", "numpy.core")
        if (canonical, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(
                f"refusing to load global '{module}.{name}' (only numpy arrays, numbers, strings and "
                "containers are allowed in trajectory/index pickles)"
            )
        if canonical.startswith("numpy.core") and int(np.__version__.split(".")[0]) >= 2:
            module = canonical.replace("numpy.core", "numpy._core")
        return super().find_class(module, name)


def load_pickle_safe(path: str | os.PathLike) -> object:
    """Unpickle `path` allowing only data (numpy arrays/scalars, builtin containers)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):
        raise
    except OSError as err:
        raise DataFormatError(f"{path}: cannot read file ({err})") from err
    try:
        return _SafeUnpickler(io.BytesIO(data)).load()
    except Exception as err:  # truncated, garbage or disallowed content
        raise DataFormatError(f"{path}: not a readable pickle ({type(err).__name__}: {err})") from err


# --------------------------------------------------------------------------- poses
def validate_poses(position: object, yaw: object, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Check and convert a trajectory's poses.

    Returns `position (T, 2) float64` and `yaw (T,) float64`; a `(T, 1)` yaw is flattened.
    Raises `DataFormatError` (naming `where` and the field) on a wrong shape, a non-numeric
    value, NaN/inf, or different lengths.
    """
    try:
        pos = np.asarray(position, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise DataFormatError(f"{where}: field 'position' is not numeric ({err})") from err
    try:
        yw = np.asarray(yaw, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise DataFormatError(f"{where}: field 'yaw' is not numeric ({err})") from err
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise DataFormatError(f"{where}: field 'position' has shape {pos.shape}, expected (T, 2)")
    if yw.ndim == 2 and yw.shape[1] == 1:
        yw = yw[:, 0]
    if yw.ndim != 1:
        raise DataFormatError(f"{where}: field 'yaw' has shape {yw.shape}, expected (T,) or (T, 1)")
    if len(yw) != len(pos):
        raise DataFormatError(
            f"{where}: 'position' has {len(pos)} poses but 'yaw' has {len(yw)}; expected equal lengths"
        )
    for field, arr in (("position", pos), ("yaw", yw)):
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            shown = ", ".join(str(r) for r in rows[:5]) + (" ..." if len(rows) > 5 else "")
            raise DataFormatError(
                f"{where}: field '{field}' has NaN/inf at index {shown} ({len(rows)} poses); expected finite values"
            )
    return np.ascontiguousarray(pos), np.ascontiguousarray(yw)


def read_traj_data(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read and validate one `traj_data.pkl` -> `position (T, 2)`, `yaw (T,)` (float64)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing {TRAJ_DATA} (expected a pickle with 'position' and 'yaw')")
    data = load_pickle_safe(path)
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: contains a {type(data).__name__}, expected a dict with 'position' and 'yaw'")
    missing = [k for k in ("position", "yaw") if k not in data]
    if missing:
        raise DataFormatError(
            f"{path}: missing field(s) {', '.join(repr(k) for k in missing)}; found keys {sorted(map(str, data))}"
        )
    return validate_poses(data["position"], data["yaw"], str(path))


# --------------------------------------------------------------------------- frames
def frame_indices(traj_dir: str | os.PathLike) -> list[int]:
    """Sorted indices `i` of the files `i.jpg` in `traj_dir`."""
    return sorted(int(m.group(1)) for f in os.listdir(traj_dir) if (m := _FRAME_RE.match(f)))


def _describe_missing(missing: Sequence[int]) -> str:
    shown = ", ".join(f"{i}{FRAME_EXT}" for i in missing[:5])
    return shown + (f" ... ({len(missing)} missing)" if len(missing) > 5 else "")


def check_frame_files(traj_dir: str | os.PathLike, n_poses: int) -> None:
    """Require exactly the frames `0.jpg .. (n_poses-1).jpg` in `traj_dir` (no gaps, no extras)."""
    traj_dir = Path(traj_dir)
    found = frame_indices(traj_dir)
    present = set(found)
    missing = [i for i in range(n_poses) if i not in present]
    if missing:
        raise DataFormatError(
            f"{traj_dir}: missing frame file(s) {_describe_missing(missing)}; "
            f"{TRAJ_DATA} has {n_poses} poses, so 0{FRAME_EXT}..{n_poses - 1}{FRAME_EXT} are expected"
        )
    if len(found) != n_poses:
        raise DataFormatError(
            f"{traj_dir}: {len(found)} frames (0{FRAME_EXT}..{found[-1]}{FRAME_EXT}) but {TRAJ_DATA} has "
            f"{n_poses} poses; expected one pose per frame"
        )


def verify_jpeg(path: str | os.PathLike) -> None:
    """Raise `DataFormatError` if `path` is not a fully decodable image (corrupt or truncated JPEG).

    `Image.verify()` checks the container structure without decoding; a truncated file only fails
    when the pixel data is decoded, so the image is re-opened and `load()`ed as well.
    """
    path = Path(path)
    try:
        with Image.open(path) as img:
            img.verify()
        with Image.open(path) as img:
            img.load()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing frame file") from None
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as err:
        raise DataFormatError(f"{path}: corrupt or truncated image ({err}); expected a decodable JPEG") from err


# --------------------------------------------------------------------------- trajectories
@dataclass
class Trajectory:
    """One trajectory: poses plus where its frames live.

    position (T, 2) float64 metres, yaw (T,) float64 radians; frame i is `dir / f"{i}.jpg"`.
    """

    name: str
    position: np.ndarray
    yaw: np.ndarray
    n_frames: int
    dir: Path

    def __len__(self) -> int:
        return self.n_frames

    def frame_path(self, i: int) -> Path:
        if not 0 <= i < self.n_frames:
            raise IndexError(f"trajectory {self.name!r}: frame {i} out of range 0..{self.n_frames - 1}")
        return self.dir / f"{i}{FRAME_EXT}"


def load_trajectory(traj_dir: str | os.PathLike, *, check_frames: bool = True) -> Trajectory:
    """Load and validate `traj_dir/traj_data.pkl` (and, by default, the frame file names).

    Frame *contents* are not decoded here (that is `verify_jpeg`, used by `data check`), so this
    stays cheap enough to call for every trajectory of a split.
    """
    traj_dir = Path(traj_dir)
    if not traj_dir.is_dir():
        raise FileNotFoundError(f"{traj_dir}: trajectory directory does not exist")
    position, yaw = read_traj_data(traj_dir / TRAJ_DATA)
    if check_frames:
        check_frame_files(traj_dir, len(position))
    return Trajectory(traj_dir.name, position, yaw, len(position), traj_dir)


def _to_pil(frame: object, index: int) -> Image.Image:
    if isinstance(frame, Image.Image):
        return frame.convert("RGB")
    arr = np.asarray(frame)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise DataFormatError(f"frame {index}: got array {arr.dtype} {arr.shape}, expected uint8 (H, W, 3)")
    return Image.fromarray(arr, "RGB")


def write_trajectory(
    traj_dir: str | os.PathLike,
    frames: np.ndarray | Iterable[object],
    position: object,
    yaw: object,
    quality: int = 95,
    *,
    overwrite: bool = False,
) -> Trajectory:
    """Write one trajectory in the GNM format: `0.jpg..(T-1).jpg` and `traj_data.pkl`.

    frames: uint8 `(T, H, W, 3)` or an iterable of PIL images / uint8 `(H, W, 3)` arrays.
    The pickle holds `position (T, 2) float64` and `yaw (T,) float64` numpy arrays, as GNM's.
    Everything is written into a hidden sibling directory which is renamed into place at the end,
    so an interrupted write leaves no half trajectory. An existing `traj_dir` is an error unless
    `overwrite=True`.
    """
    traj_dir = Path(traj_dir)
    pos, yw = validate_poses(position, yaw, f"write_trajectory({traj_dir})")
    if traj_dir.exists() and not overwrite:
        raise FileExistsError(f"{traj_dir}: already exists (pass overwrite=True to replace it)")
    traj_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{traj_dir.name}.", suffix=".tmp", dir=traj_dir.parent))
    try:
        n = 0
        for n, frame in enumerate(frames, start=1):
            if n > len(pos):
                break
            _to_pil(frame, n - 1).save(tmp / f"{n - 1}{FRAME_EXT}", format="JPEG", quality=quality)
        if n != len(pos):
            raise DataFormatError(
                f"write_trajectory({traj_dir}): got {f'more than {len(pos)}' if n > len(pos) else n} frames "
                f"for {len(pos)} poses; expected one frame per pose"
            )
        atomic_write_pickle(tmp / TRAJ_DATA, {"position": pos, "yaw": yw})
        if traj_dir.exists():
            old = traj_dir.with_name(f".{traj_dir.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(traj_dir, old)
            os.replace(tmp, traj_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, traj_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return Trajectory(traj_dir.name, pos, yw, len(pos), traj_dir)


# --------------------------------------------------------------------------- splits
def read_split(path: str | os.PathLike) -> list[str]:
    """Trajectory names of a `traj_names.txt` (one per line; blank lines ignored; a UTF-8 BOM is fine)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file does not exist (expected one trajectory name per line)")
    lines = [(i, line.strip()) for i, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1)]
    names = []
    for number, name in lines:
        if not name:
            continue
        try:  # an entry names one trajectory directory inside the dataset's folder
            names.append(check_component(name, "split entry"))
        except PathEscapeError as err:
            raise DataFormatError(f"{path}:{number}: {err}") from None
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise DataFormatError(f"{path}: trajectory {name!r} listed twice; expected unique names")
        seen.add(name)
    return names


def write_split(path: str | os.PathLike, names: Iterable[str]) -> None:
    """Atomically write a `traj_names.txt`."""
    names = list(names)
    for name in names:
        try:
            check_component(name, "trajectory name")
        except PathEscapeError as err:
            raise DataFormatError(f"{path}: invalid {err}") from None
        if "\n" in name:
            raise DataFormatError(f"{path}: invalid trajectory name {name!r} (no line breaks)")
    if len(set(names)) != len(names):
        raise DataFormatError(f"{path}: duplicate trajectory names; expected unique names")
    atomic_write_text(path, "".join(f"{n}\n" for n in names))


# --------------------------------------------------------------------------- eval indices
class EvalEntry(NamedTuple):
    """One evaluation sample: context ends at `curr_time`; goals at offsets min_goal..max_goal."""

    traj_name: str
    curr_time: int
    min_goal: int
    max_goal: int


def read_eval_index(path: str | os.PathLike) -> list[EvalEntry]:
    """Read an NWM eval index pickle: a list of `(traj_name, curr_time, min_goal, max_goal)`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: eval index does not exist")
    data = load_pickle_safe(path)
    if not isinstance(data, (list, tuple)):
        raise DataFormatError(f"{path}: contains a {type(data).__name__}, expected a list of 4-tuples")
    entries = []
    for i, item in enumerate(data):
        if not isinstance(item, (list, tuple)) or len(item) != 4:
            raise DataFormatError(f"{path}: entry {i} is {item!r}, expected (traj_name, curr_time, min_goal, max_goal)")
        name, *nums = item
        if not isinstance(name, str) or not all(isinstance(v, (int, np.integer)) for v in nums):
            raise DataFormatError(f"{path}: entry {i} is {item!r}, expected (str, int, int, int)")
        entries.append(EvalEntry(name, *(int(v) for v in nums)))
    return entries


def write_eval_index(path: str | os.PathLike, entries: Iterable[Sequence[object]]) -> None:
    """Atomically write an eval index as a list of plain `(str, int, int, int)` tuples (NWM-readable)."""
    out = []
    for i, e in enumerate(entries):
        if len(e) != 4 or not isinstance(e[0], str):
            raise DataFormatError(f"{path}: entry {i} is {e!r}, expected (traj_name, curr_time, min_goal, max_goal)")
        out.append((str(e[0]), int(e[1]), int(e[2]), int(e[3])))
    atomic_write_pickle(path, out)


# --------------------------------------------------------------------------- layout
class DatasetPaths:
    """Where one dataset's files are.

    Our layout: `ROOT/<dataset>/<traj>/...` and `ROOT/data_splits/<dataset>/...`.
    NWM's checkout layout: frames under `ROOT/<dataset>` and `splits=DIR`, the folder that holds
    `<dataset>/train/traj_names.txt` (e.g. the NWM repository's `data_splits`). NWM keeps
    TartanDrive's splits under `data_splits/tartan_drive` but its frames under `data/tartan`, so
    a folder that does not exist under the dataset's name is looked up under its other names
    (the registry's aliases). `split_name` fixes the folder name under the splits dir.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        dataset: str,
        splits: str | os.PathLike | None = None,
        split_name: str | None = None,
    ) -> None:
        self.root = Path(root)
        self.dataset = check_component(dataset, "dataset name")  # ROOT/<dataset>, <splits>/<dataset>
        self.splits_root = Path(splits) if splits is not None else self.root / "data_splits"
        self.split_name = split_name

    @property
    def data_dir(self) -> Path:
        return _named_folder(self.root, self.dataset)

    @property
    def splits_dir(self) -> Path:
        if self.split_name is not None:
            return self.splits_root / self.split_name
        return _named_folder(self.splits_root, self.dataset)

    def traj_dir(self, name: str) -> Path:
        """`data_dir/name`; a name that is not one component inside `data_dir` is refused (PathEscapeError)."""
        return child(self.data_dir, name, "trajectory")

    def split_file(self, split: str) -> Path:
        return self.splits_dir / split / SPLIT_FILE

    def eval_index(self, split: str, kind: str) -> Path:
        if kind not in EVAL_KINDS:
            raise ValueError(f"unknown eval index kind {kind!r}; expected one of {', '.join(EVAL_KINDS)}")
        return self.splits_dir / split / f"{kind}.pkl"

    def trajectory_names(self) -> list[str]:
        """Sorted names of the sub-directories of `data_dir` (candidates for trajectories)."""
        if not self.data_dir.is_dir():
            raise FileNotFoundError(f"{self.data_dir}: dataset directory does not exist")
        return sorted(p.name for p in self.data_dir.iterdir() if p.is_dir() and not p.name.startswith("."))

    def __repr__(self) -> str:
        return f"DatasetPaths(root={str(self.root)!r}, dataset={self.dataset!r}, splits_dir={str(self.splits_dir)!r})"


def _named_folder(base: Path, name: str) -> Path:
    """`base/name`, or `base/<other name of the dataset>` when only that one exists."""
    if (base / name).is_dir():
        return base / name
    from arforcing.data.registry import other_names  # the registry needs no format code: no cycle

    for other in other_names(name):
        if (base / other).is_dir():
            return base / other
    return base / name
