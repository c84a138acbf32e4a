"""`arforcing data check`: validate a whole dataset against the format and report every problem.

Unlike the loaders (which stop at the first error), the check collects all problems in one pass:
missing/extra frames, corrupt or truncated JPEGs, bad or missing `traj_data.pkl`, NaN/inf poses,
pose/frame count mismatches, trajectories too short for any sample, split files naming missing
trajectories, eval index entries outside their trajectory, and an unknown dataset name.

Problems have a severity: errors make the check fail; warnings (e.g. step length far from the
registered spacing, no split files yet, a trajectory too short for a single sample, frames smaller
than the tokenizer's input) do not. Yaw must be in radians: a median turn of more than
`MAX_MEDIAN_TURN` rad per frame is an error (degrees read as radians turn ~57x too fast), and yaw
beyond +-2 pi is a warning (legitimate for unwrapped radians, typical for degrees). A trajectory whose
frames have different sizes gets a warning (every frame is resized to one shape when loaded). With
`skip_bad`, per-trajectory and per-entry
errors become "skipped" (they would be dropped by a loader run with the same flag) and are
counted in the summary instead of failing the check.
"""

from __future__ import annotations

import os
import unicodedata
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from arforcing.data.format import (
    EVAL_KINDS,
    TRAJ_DATA,
    DataFormatError,
    DatasetPaths,
    frame_indices,
    read_eval_index,
    read_split,
    read_traj_data,
    verify_jpeg,
)
from arforcing.data.registry import DatasetSpec, UnknownDatasetError, aliases_of, get_dataset
from arforcing.utils.paths import PathEscapeError

SPLITS = ("train", "test")
SPACING_WARN_RATIO = 2.0  # warn when the median step is more than 2x off the registered spacing
# 0.5 rad/frame is 115 deg/s at 4 fps: no ground robot's median turn; 1 deg/frame read as radians exceeds it
MAX_MEDIAN_TURN = 0.5
NWM_IMAGE_SIZE = 224  # the SD-VAE's input at NWM's setting


@dataclass
class Problem:
    # missing_frame, corrupt_jpeg, traj_data, length_mismatch, too_short, split, eval_index, dataset, spacing,
    # resolution, yaw_units, path (a trajectory directory that links outside the dataset)
    kind: str
    where: str  # file, directory or "index entry" the problem is about
    message: str
    trajectory: str | None = None
    severity: str = "error"  # "error" | "warning"
    skippable: bool = True  # can a loader drop the trajectory / entry instead of failing?
    skipped: bool = False

    def __str__(self) -> str:
        tag = "skipped" if self.skipped else self.severity
        return f"[{tag}] {self.kind}: {self.where}: {self.message}"


@dataclass
class SplitSummary:
    name: str
    listed: int = 0
    usable_trajectories: int = 0
    frames: int = 0
    usable_samples: int = 0


@dataclass
class CheckReport:
    dataset: str
    spec: DatasetSpec | None
    paths: DatasetPaths
    context_size: int
    horizon: int
    trajectories: int = 0
    good_trajectories: int = 0
    frames: int = 0
    median_step: float | None = None
    mean_step: float | None = None
    median_turn: float | None = None  # median |yaw change| per frame, radians (wrap-around steps excluded)
    yaw_range: tuple[float, float] | None = None
    splits: dict[str, SplitSummary] = field(default_factory=dict)
    eval_indices: dict[str, tuple[int, int]] = field(default_factory=dict)  # kind -> (entries, bad)
    problems: list[Problem] = field(default_factory=list)
    image_size: int = NWM_IMAGE_SIZE
    resolutions: dict[tuple[int, int], int] = field(default_factory=dict)  # (width, height) -> trajectories

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error" and not p.skipped]

    @property
    def ok(self) -> bool:
        return not self.errors

    def format(self) -> str:
        """Human-readable summary (what `arforcing data check` prints)."""
        p = self.paths
        lines = [
            f"dataset {self.dataset!r}: data {p.data_dir}, splits {p.splits_dir}",
            f"trajectories: {self.trajectories} found, {self.good_trajectories} valid; frames: {self.frames}",
            f"samples need {self.context_size} context frame(s) + {self.horizon} future frame(s)",
        ]
        for s in self.splits.values():
            lines.append(
                f"split {s.name}: {s.listed} listed, {s.usable_trajectories} usable, {s.frames} frames, "
                f"{s.usable_samples} usable samples"
            )
        for kind, (n, bad) in self.eval_indices.items():
            lines.append(f"eval index {kind}: {n} entries, {bad} bad")
        if self.resolutions:
            sizes = ", ".join(f"{w}x{h} ({n} traj)" for (w, h), n in sorted(self.resolutions.items()))
            against = (f"the tokenizer's input is {self.image_size}x{self.image_size}" if self.image_size else
                       "an embedded world, rendered for its own tokenizer (--image-size N checks against one)")
            lines.append(f"frame resolution: {sizes}; {against}")
        if self.median_step is not None:
            spacing = f"{self.spec.metric_waypoint_spacing:g} m" if self.spec else "unknown (dataset not registered)"
            ratio = f" (median/spacing = {self.median_step / self.spec.metric_waypoint_spacing:.2f})" if self.spec else ""
            lines.append(
                f"step length: median {self.median_step:.4g} m, mean {self.mean_step:.4g} m; "
                f"registered metric_waypoint_spacing {spacing}{ratio}"
            )
        if self.median_turn is not None and self.yaw_range is not None:
            lines.append(f"yaw: median |change| {self.median_turn:.4g} rad/frame, range "
                         f"[{self.yaw_range[0]:.4g}, {self.yaw_range[1]:.4g}] (radians expected)")
        skipped = [q for q in self.problems if q.skipped]
        n_traj = len({q.trajectory for q in skipped if q.kind not in ("split", "eval_index")})
        n_split = sum(q.kind == "split" for q in skipped)
        n_index = sum(q.kind == "eval_index" for q in skipped)
        if skipped:
            lines.append(
                f"skipped (--skip-bad): {n_traj} trajectories, {n_split} split entries, {n_index} eval index entries"
            )
        n_err = len(self.errors)
        n_warn = sum(1 for q in self.problems if q.severity == "warning")
        lines.append(f"problems: {n_err} error(s), {n_warn} warning(s), {sum(q.skipped for q in self.problems)} skipped")
        lines.extend(f"  {q}" for q in self.problems)
        lines.append("OK" if self.ok else "FAILED")
        return "\n".join(lines)


def _first_existing(base: Path, names: Iterable[str]) -> str | None:
    for n in names:
        if (base / n).is_dir():
            return n
    return None


def resolve_paths(root: str | os.PathLike, dataset: str, splits: str | os.PathLike | None, spec: DatasetSpec | None) -> DatasetPaths:
    """DatasetPaths whose data and split folders exist under any of the dataset's names.

    NWM's checkout names some folders differently (TartanDrive's frames are under `tartan`, its
    splits under `tartan_drive`), so the given name, the canonical name and the aliases are tried
    in that order.
    """
    names = [dataset] + ([spec.name] + aliases_of(spec.name) if spec else [])
    names = list(dict.fromkeys(names))
    probe = DatasetPaths(root, dataset, splits)
    data_name = _first_existing(probe.root, names) or dataset
    split_name = _first_existing(probe.splits_root, names) or data_name
    return DatasetPaths(root, data_name, splits, split_name=split_name)


def _span(indices: list[int]) -> str:
    return f"{indices[0]}.jpg" if len(indices) == 1 else f"{indices[0]}.jpg..{indices[-1]}.jpg"


def _check_frames(
    traj_dir: Path, name: str, n_poses: int | None, decode: bool, pool: ThreadPoolExecutor | None
) -> tuple[list[Problem], int]:
    """Problems with the frame files of one trajectory, and how many frame files it has."""
    out: list[Problem] = []
    found = frame_indices(traj_dir)
    if n_poses is not None:
        present = set(found)
        missing = [i for i in range(n_poses) if i not in present]
        for i in missing:
            out.append(Problem("missing_frame", str(traj_dir / f"{i}.jpg"), f"frame missing ({TRAJ_DATA} has {n_poses} poses, so 0.jpg..{n_poses - 1}.jpg are expected)", name))
        extra = [i for i in found if i >= n_poses]
        if extra:
            out.append(
                Problem("length_mismatch", str(traj_dir), f"{len(found)} frames but {TRAJ_DATA} has {n_poses} poses "
                        f"(no pose for {_span(extra)}); expected one pose per frame", name)
            )
    elif found and found[-1] + 1 != len(found):
        gaps = sorted(set(range(found[-1] + 1)) - set(found))
        out.extend(Problem("missing_frame", str(traj_dir / f"{i}.jpg"), "frame missing (gap in numbering)", name) for i in gaps)
    if decode and found:
        def verify(i: int) -> Problem | None:
            try:
                verify_jpeg(traj_dir / f"{i}.jpg")
            except (DataFormatError, FileNotFoundError) as err:
                return Problem("corrupt_jpeg", str(traj_dir / f"{i}.jpg"), str(err).split(": ", 1)[-1], name)
            return None

        results = pool.map(verify, found) if pool else map(verify, found)
        out.extend(p for p in results if p is not None)
        sizes = _frame_sizes(traj_dir, found)
        if len(sizes) > 1:
            listed = ", ".join(f"{w}x{h} (e.g. {i}.jpg)" for (w, h), i in sorted(sizes.items())[:4])
            out.append(Problem("frame_size", str(traj_dir), f"frames of {len(sizes)} different sizes: {listed}; "
                               "they are resized to one shape when loaded, so the content is scaled unevenly",
                               name, severity="warning", skippable=False))
    return out, len(found)


def _frame_sizes(traj_dir: Path, found: list[int]) -> dict[tuple[int, int], int]:
    """{(width, height): first frame index of that size} from the JPEG headers (no decoding)."""
    from PIL import Image

    sizes: dict[tuple[int, int], int] = {}
    for i in found:
        try:
            with Image.open(traj_dir / f"{i}.jpg") as img:
                sizes.setdefault(img.size, i)
        except OSError:  # reported as corrupt_jpeg
            continue
    return sizes


def _turns(yaw: np.ndarray) -> np.ndarray:
    """|yaw change| per frame, leaving out the jumps of a yaw wrapped to +-pi (|change| near 2 pi)."""
    d = np.abs(np.diff(yaw))
    return d[np.abs(d - 2 * np.pi) > 0.5]


def _yaw_problems(turns: list[np.ndarray], yaw_min: float, yaw_max: float, where: str) -> list[Problem]:
    all_turns = np.concatenate(turns) if turns else np.zeros(0)
    out = []
    if all_turns.size and float(np.median(all_turns)) > MAX_MEDIAN_TURN:
        med = float(np.median(all_turns))
        out.append(Problem("yaw_units", where, f"median yaw change {med:.3g} per frame is {med / MAX_MEDIAN_TURN:.0f}x "
                           f"the plausible maximum {MAX_MEDIAN_TURN} rad/frame (yaw range [{yaw_min:.4g}, "
                           f"{yaw_max:.4g}]); yaw must be in radians: is it in degrees? (convert with np.deg2rad)",
                           skippable=False))
    elif max(abs(yaw_min), abs(yaw_max)) > 2 * np.pi + 1e-6:
        out.append(Problem("yaw_units", where, f"yaw reaches [{yaw_min:.4g}, {yaw_max:.4g}], beyond +-2 pi: fine for "
                           "unwrapped radians, wrong if these are degrees", severity="warning", skippable=False))
    return out


def check_dataset(
    root: str | os.PathLike,
    dataset: str,
    splits: str | os.PathLike | None = None,
    *,
    context_size: int = 4,
    horizon: int = 1,
    skip_bad: bool = False,
    decode: bool = True,
    workers: int = 0,
    progress: Callable[[Iterable], Iterable] | None = None,
    image_size: int | None = None,
) -> CheckReport:
    """Validate one dataset and return a `CheckReport` listing every problem found.

    A usable sample needs `context_size` frames up to the current one and `horizon` frames after
    it, so a trajectory of T frames gives max(0, T - context_size - horizon + 1) samples.
    `decode=False` skips decoding every JPEG (much faster; corrupt files are then not detected).
    `image_size` is the tokenizer's input side: frames that would have to be upsampled to it get a
    warning. None: 224 (the SD-VAE at NWM's setting), except for an environment of the embedded world
    (listed in ROOT/world/manifest.json), whose frames are rendered at the size its own tokenizer
    uses: no resolution warning unless a size is given.
    """
    if image_size is None:
        image_size = 0 if _embedded_world(root, dataset) else NWM_IMAGE_SIZE
    if context_size < 1 or horizon < 0:
        raise ValueError(f"context_size must be >= 1 and horizon >= 0, got {context_size}, {horizon}")
    problems: list[Problem] = []
    try:
        spec = get_dataset(dataset, root=root)
    except UnknownDatasetError as err:
        spec = None
        problems.append(Problem("dataset", dataset, str(err), skippable=False))
    except ValueError as err:  # a broken datasets.yaml
        spec = None
        problems.append(Problem("dataset", str(Path(root) / "datasets.yaml"), str(err), skippable=False))
    paths = resolve_paths(root, dataset, splits, spec)
    report = CheckReport(dataset, spec, paths, context_size, horizon, problems=problems, image_size=image_size)
    if not paths.data_dir.is_dir():
        problems.append(Problem("dataset", str(paths.data_dir), "dataset directory does not exist", skippable=False))
        return _finish(report, skip_bad)

    lengths: dict[str, int] = {}  # valid trajectories only
    steps: list[np.ndarray] = []
    turns: list[np.ndarray] = []
    yaw_min, yaw_max = np.inf, -np.inf
    names = paths.trajectory_names()
    report.trajectories = len(names)
    if not names:
        problems.append(Problem("dataset", str(paths.data_dir), "holds no trajectories (no sub-directories with "
                                "frames and traj_data.pkl): nothing to train or evaluate on", skippable=False))
    min_len = context_size + horizon
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 0 else None
    try:
        for name in progress(names) if progress else names:
            try:
                traj_dir = paths.traj_dir(name)
            except PathEscapeError as err:
                problems.append(Problem("path", str(paths.data_dir / name), str(err), name))
                continue
            n_problems = len(problems)
            n_poses = None
            try:
                position, yaw = read_traj_data(traj_dir / TRAJ_DATA)
                n_poses = len(position)
            except (DataFormatError, FileNotFoundError) as err:
                problems.append(Problem("traj_data", str(traj_dir / TRAJ_DATA), str(err).split(": ", 1)[-1], name))
            else:
                own = _turns(yaw)
                if own.size and float(np.median(own)) > MAX_MEDIAN_TURN:  # this trajectory alone in degrees
                    med = float(np.median(own))
                    problems.append(Problem("yaw_units", str(traj_dir / TRAJ_DATA), f"median yaw change {med:.3g} per "
                                            f"frame is {med / MAX_MEDIAN_TURN:.0f}x the plausible maximum "
                                            f"{MAX_MEDIAN_TURN} rad/frame (yaw range [{float(yaw.min()):.4g}, "
                                            f"{float(yaw.max()):.4g}]); yaw must be in radians: is it in degrees? "
                                            "(convert with np.deg2rad)", name))
            frame_problems, n_found = _check_frames(traj_dir, name, n_poses, decode, pool)
            problems.extend(frame_problems)
            report.frames += n_found
            if len(problems) == n_problems:
                lengths[name] = n_poses  # type: ignore[assignment]
                steps.append(np.linalg.norm(np.diff(position, axis=0), axis=1))
                turns.append(_turns(yaw))
                if len(yaw):
                    yaw_min, yaw_max = min(yaw_min, float(yaw.min())), max(yaw_max, float(yaw.max()))
                if n_found:
                    size = _frame_size(traj_dir)
                    report.resolutions[size] = report.resolutions.get(size, 0) + 1
            if n_poses is not None and n_poses < min_len:
                problems.append(
                    Problem("too_short", str(traj_dir), f"{n_poses} frames, a sample needs at least {min_len} "
                            f"({context_size} context + {horizon} future): it gives no sample", name,
                            severity="warning", skippable=False)
                )
    finally:
        if pool:
            pool.shutdown()
    report.good_trajectories = len(lengths)
    if image_size:
        problems.extend(_resolution_problems(report.resolutions, image_size, paths.data_dir))
    if steps:
        all_steps = np.concatenate(steps)
        if all_steps.size:
            report.median_step, report.mean_step = float(np.median(all_steps)), float(all_steps.mean())
            if spec is not None:
                ratio = report.median_step / spec.metric_waypoint_spacing
                if not 1 / SPACING_WARN_RATIO <= ratio <= SPACING_WARN_RATIO:
                    problems.append(
                        Problem("spacing", str(paths.data_dir), f"median step {report.median_step:.4g} m is {ratio:.2f}x "
                                f"the registered metric_waypoint_spacing {spec.metric_waypoint_spacing:g} m; "
                                "wrong dataset name or units?", severity="warning", skippable=False)
                    )

    if turns and np.isfinite(yaw_min):
        all_turns = np.concatenate(turns)
        report.median_turn = float(np.median(all_turns)) if all_turns.size else 0.0
        report.yaw_range = (yaw_min, yaw_max)
        problems.extend(_yaw_problems(turns, yaw_min, yaw_max, str(paths.data_dir)))

    all_names = set(names)
    split_members: dict[str, list[str]] = {}
    for split in SPLITS:
        split_file = paths.split_file(split)
        summary = report.splits.setdefault(split, SplitSummary(split))
        try:
            listed = read_split(split_file)
        except FileNotFoundError:
            problems.append(Problem("split", str(split_file), "no split file (write one with `arforcing data split`)",
                                    severity="warning", skippable=False))
            continue
        except DataFormatError as err:
            problems.append(Problem("split", str(split_file), str(err).split(": ", 1)[-1], skippable=False))
            continue
        split_members[split] = listed
        summary.listed = len(listed)
        nfc_names = {unicodedata.normalize("NFC", a): a for a in all_names}
        for n in listed:
            if n not in all_names:
                twin = nfc_names.get(unicodedata.normalize("NFC", n))
                why = (f"; a directory {twin!r} exists whose name looks the same but is in another Unicode "
                       f"normal form ({_form(n)} in the split file, {_form(twin)} on disk): rewrite the split "
                       "file with the directory's name" if twin else "")
                problems.append(Problem("split", str(split_file), f"names trajectory {n!r}, but {paths.traj_dir(n)} "
                                        f"does not exist{why}", n))
            elif n in lengths:
                summary.usable_trajectories += 1
                summary.frames += lengths[n]
                summary.usable_samples += max(0, lengths[n] - min_len + 1)
    if "train" in split_members and "test" in split_members:
        both = sorted(set(split_members["train"]) & set(split_members["test"]))
        if both:
            problems.append(Problem("split", str(paths.splits_dir), f"{len(both)} trajectories in both train and test "
                                    f"(e.g. {both[0]!r})", severity="warning", skippable=False))

    for kind in EVAL_KINDS:
        index_file = paths.eval_index("test", kind)
        if not index_file.is_file():
            continue
        try:
            entries = read_eval_index(index_file)
        except DataFormatError as err:
            problems.append(Problem("eval_index", str(index_file), str(err).split(": ", 1)[-1], skippable=False))
            continue
        bad = 0
        for i, e in enumerate(entries):
            msg = _entry_problem(e, lengths, all_names, context_size)
            if msg:
                bad += 1
                problems.append(Problem("eval_index", f"{index_file} entry {i} {tuple(e)}", msg, None))
        test = set(split_members.get("test", ()))
        outside = sorted({e.traj_name for e in entries if e.traj_name in all_names} - test) if test else []
        if outside:
            problems.append(Problem("eval_index", str(index_file), f"{len(outside)} trajectories it indexes are not in "
                                    f"the test split (e.g. {outside[0]!r}): an index of an older split?",
                                    severity="warning", skippable=False))
        report.eval_indices[kind] = (len(entries), bad)
    return _finish(report, skip_bad)


def _form(name: str) -> str:
    for form in ("NFC", "NFD"):
        if unicodedata.normalize(form, name) == name:
            return form
    return "mixed"


def _frame_size(traj_dir: Path) -> tuple[int, int]:
    """(width, height) of a trajectory's first frame (its JPEG header only)."""
    from PIL import Image

    first = frame_indices(traj_dir)[0]
    try:
        with Image.open(traj_dir / f"{first}.jpg") as img:
            return img.size
    except OSError:  # reported as corrupt_jpeg when decoding; the size is then unknown
        return (0, 0)


def _embedded_world(root, dataset: str) -> bool:
    """Whether `dataset` is an environment `arforcing world generate` wrote under `root`."""
    import json

    manifest = Path(root) / "world" / "manifest.json"
    try:
        return dataset in json.loads(manifest.read_text(encoding="utf-8")).get("envs", {})
    except (OSError, ValueError, AttributeError):
        return False


def _resolution_problems(resolutions: dict[tuple[int, int], int], image_size: int, where: Path) -> list[Problem]:
    """Warnings for frames smaller than the tokenizer's input, saying what each command does then.

    The image pipeline centre-crops to 4:3 and resizes to (S, S): a crop shorter than S is
    upsampled by training and latent encoding; evaluation refuses frames below S in both sides.
    """
    out = []
    for (w, h), n in sorted(resolutions.items()):
        if (w, h) == (0, 0):
            continue
        crop_h = h if w * 3 >= h * 4 else int(w * 3 / 4)
        if w < image_size and h < image_size:
            msg = (f"{n} trajectories have {w}x{h} frames, smaller than the {image_size}x{image_size} the tokenizer "
                   "needs: `eval` refuses them, training and latent encoding upsample them")
        elif crop_h < image_size:
            msg = (f"{n} trajectories have {w}x{h} frames whose 4:3 crop is {crop_h} px high, below the tokenizer's "
                   f"{image_size}: training and latent encoding upsample them")
        else:
            continue
        out.append(Problem("resolution", str(where), msg, severity="warning", skippable=False))
    return out


def _entry_problem(e, lengths: dict[str, int], all_names: set[str], context_size: int) -> str | None:
    if e.traj_name not in all_names:
        return f"trajectory {e.traj_name!r} does not exist"
    if e.traj_name not in lengths:
        return f"trajectory {e.traj_name!r} is invalid (see its problems)"
    t = lengths[e.traj_name]
    if e.min_goal > e.max_goal:
        return f"min_goal {e.min_goal} > max_goal {e.max_goal}"
    if e.curr_time - context_size + 1 < 0:
        return f"curr_time {e.curr_time} leaves no room for {context_size} context frames (needs >= {context_size - 1})"
    if e.curr_time > t - 1 or e.curr_time + e.max_goal > t - 1:
        return (f"points past the trajectory's end: curr_time {e.curr_time} + max_goal {e.max_goal} = "
                f"{e.curr_time + e.max_goal}, but the trajectory has frames 0..{t - 1}")
    if e.curr_time + e.min_goal < 0:
        return f"curr_time {e.curr_time} + min_goal {e.min_goal} is before the trajectory's start"
    return None


def _finish(report: CheckReport, skip_bad: bool) -> CheckReport:
    if skip_bad:
        for p in report.problems:
            if p.severity == "error" and p.skippable:
                p.skipped = True
    return report
