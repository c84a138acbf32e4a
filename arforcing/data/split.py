"""Splits: reproducible train/test splits (`arforcing data split`; GNM's own splitter is
unseeded) and loading the trajectories a split names.

The trajectory names are sorted before shuffling with `numpy.random.default_rng(seed)`, so the
same seed gives the same split on any machine and file system (directory listing order varies).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from arforcing.data.format import (
    EVAL_KINDS, DataFormatError, DatasetPaths, Trajectory, load_trajectory, read_split, write_split,
)
from arforcing.data.registry import get_dataset

# NWM's planning evaluation (planning_eval.py) builds its TrajectoryEvalDataset from
# `<split folder>/rollout_traj_names.txt` instead of `traj_names.txt`: a subset of the test split
# holding every trajectory of the rollout and navigation_eval indices.
NWM_ROLLOUT_NAMES = "rollout_traj_names.txt"


def rollout_names_file(paths: DatasetPaths) -> Path:
    """`<splits>/<dataset>/test/rollout_traj_names.txt` (same format as traj_names.txt)."""
    return paths.split_file("test").with_name(NWM_ROLLOUT_NAMES)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def load_split_trajectories(
    paths: DatasetPaths,
    split: str,
    *,
    min_length: int = 1,
    skip_bad: bool = False,
    log: Callable[[str], None] = _stderr,
) -> list[Trajectory]:
    """Load (and validate) every trajectory the split file names, in the file's order.

    A missing or invalid trajectory, or one shorter than `min_length` frames, is an error that
    lists all such trajectories; with `skip_bad` they are dropped and their count (and names) is
    logged -- never dropped silently.
    """
    out, bad = [], []
    for name in read_split(paths.split_file(split)):
        try:
            traj = load_trajectory(paths.traj_dir(name))
        except (DataFormatError, FileNotFoundError) as err:
            bad.append(f"{name}: {err}")
            continue
        if traj.n_frames < min_length:
            bad.append(f"{name}: {traj.dir} has {traj.n_frames} frames, fewer than the {min_length} a sample needs")
            continue
        out.append(traj)
    if bad and not skip_bad:
        raise DataFormatError(
            f"split {paths.split_file(split)}: {len(bad)} unusable trajectories (pass skip_bad / --skip-bad "
            "to leave them out):\n  " + "\n  ".join(bad)
        )
    if bad:
        log(f"split {split}: skipped {len(bad)} of {len(bad) + len(out)} trajectories:\n  " + "\n  ".join(bad))
    return out


def make_splits(names: Sequence[str], test_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Split `names` into (train, test), each sorted; test gets round(test_fraction * N) names.

    With 0 < test_fraction < 1 and at least two names, both splits get at least one name.
    """
    if not 0 <= test_fraction <= 1:
        raise ValueError(f"test fraction must be in [0, 1], got {test_fraction}")
    names = sorted(names)
    if len(set(names)) != len(names):
        raise ValueError("duplicate trajectory names")
    n = len(names)
    n_test = int(round(test_fraction * n))
    if 0 < test_fraction < 1 and n >= 2:
        n_test = min(max(n_test, 1), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    test = sorted(names[i] for i in perm[:n_test])
    train = sorted(names[i] for i in perm[n_test:])
    return train, test


def split_dataset(
    root: str | os.PathLike,
    dataset: str,
    test_fraction: float,
    seed: int,
    splits: str | os.PathLike | None = None,
    *,
    skip_bad: bool = False,
    overwrite: bool = False,
    log: Callable[[str], None] = _stderr,
) -> tuple[list[str], list[str], list[Path]]:
    """Write `<splits>/<dataset>/{train,test}/traj_names.txt` for the trajectories under ROOT/<dataset>,
    and `test/rollout_traj_names.txt` (the whole test split), which NWM's planning script opens.

    Every trajectory is validated first (poses and frame files; `data check` also decodes the
    JPEGs). An invalid one is an error listing all of them, unless `skip_bad`, which leaves them
    out of both splits and logs how many were skipped. Existing split files are only replaced with
    `overwrite=True`; eval indices of the old test split are then renamed `<kind>.pkl.old-split`
    (they index trajectories the new test split may not hold). Returns (train, test, written files:
    train, test and rollout names).
    """
    spec = get_dataset(dataset, root=root)  # unknown name -> error listing the known ones
    paths = DatasetPaths(root, dataset if (Path(root) / dataset).is_dir() else spec.name, splits)
    targets = [paths.split_file("train"), paths.split_file("test"), rollout_names_file(paths)]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"split files already exist: {', '.join(existing)} (pass --force to replace them)")
    good, bad = [], []
    for name in paths.trajectory_names():
        try:
            load_trajectory(paths.traj_dir(name))
            good.append(name)
        except (DataFormatError, FileNotFoundError) as err:
            bad.append(f"{name}: {err}")
    if bad and not skip_bad:
        raise DataFormatError(
            f"{len(bad)} invalid trajectories under {paths.data_dir} (fix them or pass --skip-bad):\n  " + "\n  ".join(bad)
        )
    if bad:
        log(f"skipped {len(bad)} invalid trajectories (--skip-bad):\n  " + "\n  ".join(bad))
    if not good:
        raise DataFormatError(f"{paths.data_dir}: no valid trajectories to split")
    train, test = make_splits(good, test_fraction, seed)
    stale = [paths.eval_index("test", kind) for kind in EVAL_KINDS if paths.eval_index("test", kind).is_file()]
    if stale and set(test) != set(read_split(targets[1]) if targets[1].is_file() else ()):
        for index in stale:
            os.replace(index, index.with_name(index.name + ".old-split"))
        log(f"renamed {len(stale)} eval indices of the old test split to *.old-split ({', '.join(p.name for p in stale)}); "
            "build new ones for the new test split")
    write_split(targets[0], train)
    write_split(targets[1], test)
    write_split(targets[2], test)
    return train, test, targets
