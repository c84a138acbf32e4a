"""`world show`: a PNG with a top-down map of one trajectory and a contact sheet of its frames.

Works on any dataset in the GNM format; the map (walls, landmarks) is drawn when the dataset was
made by `world generate` (ROOT/world/<dataset>/layout_<k>.npy), otherwise only the path is drawn.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from arforcing.data.format import DatasetPaths, load_trajectory, read_split


def _pick_trajectory(paths: DatasetPaths, traj: str | int | None) -> str:
    names: list[str] = []
    for split in ("test", "train"):
        if paths.split_file(split).is_file():
            names += [n for n in read_split(paths.split_file(split)) if n not in names]
    names = sorted(names) or paths.trajectory_names()
    if not names:
        raise FileNotFoundError(f"{paths.data_dir}: no trajectories")
    if traj is None:
        return names[0]
    if isinstance(traj, int) or str(traj).isdigit():
        i = int(traj)
        if not 0 <= i < len(names):
            raise ValueError(f"--traj {i} out of range: {paths.dataset} has {len(names)} trajectories (0..{len(names) - 1})")
        return names[i]
    if not paths.traj_dir(str(traj)).is_dir():
        raise FileNotFoundError(f"{paths.traj_dir(str(traj))}: no such trajectory (known: {', '.join(names[:5])} ...)")
    return str(traj)


def _layout_grid(root: Path, dataset: str, traj: str) -> tuple[np.ndarray, int] | None:
    """(grid, number of wall materials) of the map `traj` was driven in, if saved."""
    manifest = root / "world" / "manifest.json"
    if not manifest.is_file():
        return None
    env = json.loads(manifest.read_text(encoding="utf-8")).get("envs", {}).get(dataset)
    if not env or traj not in env.get("layout_of", {}):
        return None
    path = root / "world" / dataset / f"layout_{env['layout_of'][traj]}.npy"
    return (np.load(path, allow_pickle=False), int(env["wall_materials"])) if path.is_file() else None


def show(root: str | Path, dataset: str, traj: str | int | None = None, out: str | Path | None = None,
         n_frames: int = 12) -> Path:
    """Write the PNG and return its path (default ROOT/world/show_<dataset>_<traj>.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    paths = DatasetPaths(root, dataset)
    name = _pick_trajectory(paths, traj)
    tr = load_trajectory(paths.traj_dir(name))
    idx = np.unique(np.linspace(0, tr.n_frames - 1, min(n_frames, tr.n_frames)).round().astype(int))
    frames = [np.asarray(Image.open(tr.frame_path(int(i))).convert("RGB")) for i in idx]
    cols = 4
    rows = int(np.ceil(len(frames) / cols))
    fig = plt.figure(figsize=(4 + 2.2 * cols, max(4.0, 1.9 * rows)))
    grid_spec = fig.add_gridspec(rows, cols + 2)
    ax = fig.add_subplot(grid_spec[:, :2])
    saved = _layout_grid(root, dataset, name)
    if saved is not None:
        grid, n_walls = saved
        img = np.where(grid[..., None] > 0, 0.35, 0.95) * np.ones(3)  # walls grey, floor white
        img[grid > n_walls] = (0.85, 0.2, 0.2)  # landmarks red
        ax.imshow(img, origin="lower", extent=(0, grid.shape[1], 0, grid.shape[0]), interpolation="nearest")
    ax.plot(tr.position[:, 0], tr.position[:, 1], "-", color="tab:blue", lw=1.5)
    ax.plot(*tr.position[0], "o", color="tab:green", label="start")
    ax.plot(*tr.position[-1], "s", color="tab:orange", label="end")
    for k, i in enumerate(idx):
        x, y, yaw = tr.position[i, 0], tr.position[i, 1], tr.yaw[i]
        ax.annotate("", xy=(x + 0.8 * np.cos(yaw), y + 0.8 * np.sin(yaw)), xytext=(x, y),
                    arrowprops=dict(arrowstyle="->", color="black", lw=1))
        ax.text(x, y, str(k), fontsize=7, color="black")
    ax.set_aspect("equal")
    length = float(np.sum(np.linalg.norm(np.diff(tr.position, axis=0), axis=1)))
    ax.set_title(f"{dataset} / {name}\n{tr.n_frames} frames, {length:.1f} m driven", fontsize=10)
    ax.legend(loc="upper right", fontsize=7)
    for k, (i, frame) in enumerate(zip(idx, frames)):
        a = fig.add_subplot(grid_spec[k // cols, 2 + k % cols])
        a.imshow(frame, interpolation="nearest")
        a.set_title(f"[{k}] t={i}", fontsize=8)
        a.axis("off")
    fig.tight_layout()
    out = Path(out) if out is not None else root / "world" / f"show_{dataset}_{name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
