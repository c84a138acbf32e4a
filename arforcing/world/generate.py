"""Generate datasets of the embedded world in exactly the GNM/NWM format.

For every environment `E` of the run, under ROOT::

    E/<traj>/0.jpg ... (T-1).jpg, traj_data.pkl         frames (4:3, height `size`) and poses
    data_splits/E/train/traj_names.txt                   (empty for a held-out environment)
    data_splits/E/test/traj_names.txt
    data_splits/E/test/rollout_traj_names.txt            test trajectories of the rollout/navigation indices
    data_splits/E/test/{time,rollout,navigation_eval}.pkl
    config/{data_config,eval_config,data_hyperparams_plan}.yaml   NWM's configs for every E of ROOT
    datasets.yaml                                        E registered with its spacing
    world/manifest.json, world/E/layout_<k>.npy          how it was made, and the exact maps

Eval index entries are `(traj_name, curr_time, min_goal, max_goal)` with NWM's semantics:
context frames are `curr_time-3..curr_time` (context 4), so `curr_time >= 3`; goal offsets run
from `min_goal = max(-64, -curr_time)` to `max_goal = min(64, T - 1 - curr_time)`.
- time, rollout: `curr_time` every `eval_stride` frames with `curr_time + eval_horizon <= T - 1`,
  so every entry has `eval_horizon` future frames (the horizon the evaluation rolls out to);
- navigation_eval: `min_goal = max_goal = nav_horizon`: the goal is the frame `nav_horizon`
  steps ahead (planning from the current frame to that goal image).
A held-out environment has an empty train split: it is never trained on (zero-shot evaluation).

NWM's scripts (train.py, isolated_nwm_infer.py, planning_eval.py) open the world unmodified when
run with ROOT as the working directory: they read `config/*.yaml` and
`data_splits/<E>/test/<kind>.pkl` relative to it. `write_nwm_configs` writes those configs with
the world's spacings, horizons and CEM priors (see docs/world.md).

Safety: every argument is checked, and the estimated disk and memory use compared with what is
free, before anything is written. The datasets are generated into a hidden staging directory
under ROOT and renamed into place only when all of them are complete, so a failure (or Ctrl-C)
leaves an existing world as it was. Frames are streamed to disk one at a time. The manifest is
merged: environments of ROOT that this run does not generate keep their entries (their world
settings must then equal this run's, since one ROOT holds one world setting).

Everything is a function of the seed (no clock, no global RNG, no absolute paths in the files),
so the same arguments give byte-identical files. Trajectory i of environment E draws from
`default_rng([seed, key(E), 3, i])` and lives in map `i % n_layouts`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from arforcing.data.format import DatasetPaths, write_eval_index, write_split, write_trajectory
from arforcing.data.registry import ACTION_MAX, ACTION_MIN, DatasetSpec, load_registered, register_dataset
from arforcing.data.split import rollout_names_file
from arforcing.utils.io import atomic_path, atomic_write_json, atomic_write_text
from arforcing.world.drive import Driver, RoutePlanner
from arforcing.world.presets import Preset, get_env, get_preset
from arforcing.world.render import Camera
from arforcing.world.sim import ASPECT, build_layout, build_textures, env_key, frame_shape, make_renderer

CONTEXT = 4  # NWM's context size: curr_time >= CONTEXT - 1
NWM_MIN_GOAL, NWM_MAX_GOAL = -64, 64


@dataclass
class GenerateConfig:
    """One `world generate` run. Unset fields (None) come from the preset."""

    out: Path
    preset: str = "smoke"
    envs: tuple[str, ...] | None = None
    trajectories: int | None = None  # per training environment
    frames: int | None = None
    size: int | None = None  # frame height; width = round(4/3 * size)
    seed: int = 0
    fov_deg: float = 90.0
    supersample: int = 2
    quality: int = 95
    # World knobs for learnability experiments: step length (and so the registered
    # spacing), turn rates, and the frequency of the texture patterns.
    step_scale: float = 1.0
    turn_scale: float = 1.0
    texture_detail: int = 1
    overwrite: bool = False
    progress: bool = True
    resolved: Preset = field(init=False)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        base = get_preset(self.preset)
        heldout = base.heldout_trajectories
        if self.trajectories is not None:
            if self.trajectories < 1:
                raise ValueError(f"--trajectories must be >= 1, got {self.trajectories}")
            # Keep the preset's held-out : train ratio (at least 2 held-out trajectories).
            heldout = max(2, math.ceil(self.trajectories * base.heldout_trajectories / base.trajectories))
        self.resolved = get_preset(self.preset, envs=tuple(self.envs) if self.envs else None,
                                   trajectories=self.trajectories, heldout_trajectories=heldout,
                                   frames=self.frames, size=self.size)
        p = self.resolved
        for name in p.envs:
            get_env(name)  # unknown names fail here, before anything is written
        need = CONTEXT - 1 + max(p.eval_horizon, p.nav_horizon) + 1
        if p.frames < need:
            raise ValueError(f"--frames {p.frames} is too short: eval indices need >= {need} frames per trajectory")
        if not 1 <= self.quality <= 100:
            raise ValueError(f"JPEG quality must be in 1..100, got {self.quality}")
        if self.texture_detail not in (1, 2, 3, 4):
            raise ValueError(f"texture_detail must be 1..4, got {self.texture_detail}")
        get_env(p.envs[0]).scaled(self.step_scale, self.turn_scale)  # validates the scales
        height, width = frame_shape(p.size, ASPECT)
        Camera(width=width, height=height, fov_deg=self.fov_deg, supersample=self.supersample)  # --fov, size


def eval_entries(name: str, n_frames: int, horizon: int, stride: int, *, fixed_goal: bool = False) -> list[tuple]:
    """Index entries of one test trajectory (see module docstring)."""
    out = []
    for curr in range(CONTEXT - 1, n_frames - horizon, stride):
        if fixed_goal:
            out.append((name, curr, horizon, horizon))
        else:
            out.append((name, curr, max(NWM_MIN_GOAL, -curr), min(NWM_MAX_GOAL, n_frames - 1 - curr)))
    return out


# Disk: 0.8 bytes per pixel bounds the world's JPEG q95 frames (measured sizes: docs/world.md, "Presets and
# measured cost") and each file takes at least one 4 KiB block. Memory: ~300 MB of layouts and textures,
# the supersampled float32 render buffers, and the poses of one trajectory (driver intermediates x4).
JPEG_BYTES_PER_PIXEL, BLOCK, BASE_RAM = 0.8, 4096, 300 * 2**20


def estimate_resources(cfg: GenerateConfig) -> dict[str, float]:
    """{"disk_bytes", "ram_bytes", "frames"} a run will need (upper estimates, see the constants)."""
    p = cfg.resolved
    height, width = frame_shape(p.size, ASPECT)
    n_traj = sum(p.heldout_trajectories if get_env(n).heldout else p.trajectories for n in p.envs)
    frame_file = BLOCK * math.ceil(JPEG_BYTES_PER_PIXEL * height * width / BLOCK)
    pose_file = BLOCK * math.ceil((24 * p.frames + 512) / BLOCK)
    disk = n_traj * (p.frames * frame_file + pose_file)
    ram = BASE_RAM + cfg.supersample ** 2 * height * width * 48 + p.frames * 24 * 4
    return {"disk_bytes": float(disk), "ram_bytes": float(ram), "frames": float(n_traj * p.frames)}


def _available_ram() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _gib(n: float) -> str:
    """A size for a message: GiB from 1 GiB on, MiB below (never "0.00 GiB")."""
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def check_resources(cfg: GenerateConfig) -> dict[str, float]:
    """Refuse a run whose estimated disk or memory use exceeds what is free (the message gives both)."""
    est = estimate_resources(cfg)
    p = cfg.resolved
    height, width = frame_shape(p.size, ASPECT)
    what = f"{int(est['frames'])} frames of {width}x{height} px ({len(p.envs)} envs, {p.frames} frames/trajectory)"
    existing = next(d for d in (cfg.out, *cfg.out.parents) if d.exists())
    free = shutil.disk_usage(existing).free
    if est["disk_bytes"] > free:
        raise ValueError(f"world generate: {what} need about {_gib(est['disk_bytes'])} of disk, but only "
                         f"{_gib(free)} are free under {existing}; lower --trajectories, --frames or --size")
    ram = _available_ram()
    if ram is not None and est["ram_bytes"] > ram:
        raise ValueError(f"world generate: {what} need about {_gib(est['ram_bytes'])} of memory, but only "
                         f"{_gib(ram)} are available; lower --size or --frames")
    return est


def _read_manifest(root: Path) -> dict | None:
    path = root / "world" / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err}); move it away or use another --out") from err
    if not isinstance(manifest, dict) or manifest.get("generator") != "arforcing.world" \
            or not isinstance(manifest.get("envs"), dict):
        raise FileExistsError(f"{path}: exists and was not written by `arforcing world generate`; it would be "
                              "overwritten. Use another --out")
    return manifest


def _settings(manifest: dict) -> dict:
    return {k: v for k, v in manifest.items() if k != "envs"}


def merge_manifest(old: dict | None, new: dict, path: Path) -> dict:
    """`new` plus the environments of `old` it does not regenerate (their settings must match)."""
    if old is None:
        return new
    kept = {k: v for k, v in old["envs"].items() if k not in new["envs"]}
    if kept:
        a, b = _settings(old), _settings(new)
        differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        if differ:
            raise ValueError(
                f"{path}: {', '.join(sorted(kept))} were generated with other settings "
                f"({', '.join(f'{k}: {a.get(k)!r} there, {b.get(k)!r} now' for k in differ)}); one root holds one "
                f"world setting. Regenerate them too (--envs {' '.join(sorted({*kept, *new['envs']}))}) or use "
                "another --out")
    return {**new, "envs": {**kept, **new["envs"]}}


def _check_targets(cfg: GenerateConfig, root: Path) -> None:
    """Every refusal that depends on what is already in ROOT, before anything is written."""
    if root.exists() and not root.is_dir():
        raise FileExistsError(f"--out {root}: is a file, not a directory")
    registered = load_registered(root) if root.is_dir() else {}
    for name in NWM_CONFIGS:
        path = root / NWM_CONFIG_DIR / name
        if path.exists() and not _ours(path):
            raise FileExistsError(f"{path}: exists and was not written by `arforcing world generate`; it would be "
                                  "overwritten (NWM reads it from the working directory). Move it or use another --out")
    for name in cfg.resolved.envs:
        paths = DatasetPaths(root, name)
        for d in (paths.data_dir, paths.splits_dir, root / "world" / name):
            if d.exists() and any(d.iterdir()) and not cfg.overwrite:
                raise FileExistsError(f"{d}: already exists and is not empty (pass --overwrite to regenerate)")
        spacing = get_env(name).scaled(cfg.step_scale, cfg.turn_scale).spacing
        old = registered.get(name)
        if old is not None and old.metric_waypoint_spacing != spacing and not cfg.overwrite:
            raise FileExistsError(f"{root / 'datasets.yaml'}: {name!r} is registered with spacing "
                                  f"{old.metric_waypoint_spacing}, this run gives {spacing} (pass --overwrite)")


def _install(staging: Path, root: Path, names: tuple[str, ...]) -> None:
    """Rename the staged datasets into ROOT; replaced ones go to staging/.old (removed with it)."""
    old = staging / ".old"
    for name in names:
        staged, final = DatasetPaths(staging, name), DatasetPaths(root, name)
        pairs = [(staged.data_dir, final.data_dir), (staged.splits_dir, final.splits_dir),
                 (staging / "world" / name, root / "world" / name)]
        for src, dst in pairs:
            if dst.exists():
                aside = old / dst.relative_to(root)
                aside.parent.mkdir(parents=True, exist_ok=True)
                os.replace(dst, aside)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)


# ------------------------------------------------------------------------- NWM's configs
# NWM's scripts open these relative to their working directory: datasets.py and misc.py read
# config/data_config.yaml (`[dataset]["metric_waypoint_spacing"]`, `["action_stats"]`);
# train.py, isolated_nwm_infer.py and planning_eval.py read config/eval_config.yaml as the
# defaults their --config/--exp file updates (`eval_datasets`, `datasets`, horizons);
# planning_eval.py reads config/data_hyperparams_plan.yaml (`[dataset]["mu"]`, `["var_scale"]`).
NWM_CONFIG_DIR = "config"
NWM_CONFIGS = ("data_config.yaml", "eval_config.yaml", "data_hyperparams_plan.yaml")
_NWM_HEADER = "# Written by `arforcing world generate` for NWM's scripts; run them with this folder as the working directory.\n"


def _ours(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8") as f:
            return f.readline() == _NWM_HEADER
    except (OSError, UnicodeDecodeError):
        return False


def nwm_configs(manifest: dict, *, eval_stride: int) -> dict[str, dict]:
    """NWM's three config files (as plain dicts) for every environment of a world manifest.

    The horizons are the world's: NWM's EvalDataset loads `eval_len_traj_pred` future frames of
    every time/rollout entry (the world guarantees `eval_horizon`), and planning_eval.py rolls
    out `trajectory_eval_len_traj_pred` steps to goals `trajectory_eval_distance` ahead (the
    world's `nav_horizon`). Paths are relative to ROOT, the working directory NWM must run in.
    """
    from arforcing.planning.parameterization import plan_prior  # torch: imported only here

    envs = manifest["envs"]
    context, horizon, nav = int(manifest["context_size"]), int(manifest["eval_horizon"]), int(manifest["nav_horizon"])
    data_config: dict = {"action_stats": {"min": [float(v) for v in ACTION_MIN], "max": [float(v) for v in ACTION_MAX]}}
    plan: dict = {}
    eval_datasets, train_datasets = {}, {}
    for name in sorted(envs):
        entry = envs[name]
        spacing = float(entry["metric_waypoint_spacing"])
        data_config[name] = {"metric_waypoint_spacing": spacing}
        prior = plan_prior(name, DatasetSpec(name, spacing))
        plan[name] = {"mu": [float(v) for v in prior.mean], "var_scale": [float(v) for v in prior.std]}
        test = f"data_splits/{name}/test/"
        eval_datasets[name] = {"data_folder": name, "test": test, "goals_per_obs": 4}
        if entry.get("role") != "heldout":  # never trained on
            train_datasets[name] = {"data_folder": name, "train": f"data_splits/{name}/train/", "test": test,
                                    "goals_per_obs": 4}
    eval_config = {
        "trajectory_eval_distance": {"min_dist_cat": nav, "max_dist_cat": nav},
        "trajectory_eval_len_traj_pred": nav,
        "trajectory_eval_context_size": context,
        "traj_stride": int(eval_stride),
        "eval_distance": {"eval_min_dist_cat": NWM_MIN_GOAL, "eval_max_dist_cat": NWM_MAX_GOAL},
        "eval_len_traj_pred": horizon,
        "eval_context_size": context,
        "normalize": True,  # actions in spacing units, min-max normalised (NWM's setting)
        "eval_datasets": eval_datasets,
        "datasets": train_datasets,
    }
    return {"data_config.yaml": data_config, "eval_config.yaml": eval_config, "data_hyperparams_plan.yaml": plan}


def write_nwm_configs(root: Path, manifest: dict, *, eval_stride: int) -> list[Path]:
    """Write ROOT/config/{data_config,eval_config,data_hyperparams_plan}.yaml (atomic, deterministic)."""
    out = []
    for name, content in nwm_configs(manifest, eval_stride=eval_stride).items():
        path = root / NWM_CONFIG_DIR / name
        atomic_write_text(path, _NWM_HEADER + yaml.safe_dump(content, sort_keys=False, default_flow_style=None))
        out.append(path)
    return out


def _save_layout(path: Path, grid: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, grid.astype(np.int32), allow_pickle=False)


def generate(cfg: GenerateConfig) -> dict:
    """Write the datasets; returns the manifest (also saved as ROOT/world/manifest.json)."""
    root = cfg.out
    _check_targets(cfg, root)
    old_manifest = _read_manifest(root)
    # a root holds one world setting: refuse a conflict before generating anything
    merge_manifest(old_manifest, {**_manifest_settings(cfg), "envs": {e: {} for e in cfg.resolved.envs}},
                   root / "world" / "manifest.json")
    estimate = check_resources(cfg)
    created = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".world-generate-", suffix=".tmp", dir=root))
    try:
        manifest, total_frames, elapsed = _generate_into(staging, cfg)
        merged = merge_manifest(old_manifest, manifest, root / "world" / "manifest.json")
        _install(staging, root, cfg.resolved.envs)
        for name, entry in manifest["envs"].items():
            register_dataset(DatasetSpec(name, entry["metric_waypoint_spacing"],
                                         description=f"embedded world: {get_env(name).description}"),
                             root=root, overwrite=cfg.overwrite)
        atomic_write_json(root / "world" / "manifest.json", merged)
        write_nwm_configs(root, merged, eval_stride=cfg.resolved.eval_stride)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created and not any(root.iterdir()):
            root.rmdir()
        raise
    shutil.rmtree(staging, ignore_errors=True)
    merged["elapsed_s"] = elapsed  # reported, not written: files stay deterministic
    merged["total_frames"] = total_frames
    merged["estimate"] = estimate
    return merged


def _manifest_settings(cfg: GenerateConfig) -> dict:
    """The world settings a manifest records (its `envs` still empty)."""
    p = cfg.resolved
    height, width = frame_shape(p.size, ASPECT)
    return {
        "generator": "arforcing.world", "format_version": 1, "preset": p.name, "seed": cfg.seed,
        "size": [height, width], "fov_deg": cfg.fov_deg, "supersample": cfg.supersample,
        "jpeg_quality": cfg.quality, "step_scale": cfg.step_scale, "turn_scale": cfg.turn_scale,
        "texture_detail": cfg.texture_detail, "frames": p.frames, "context_size": CONTEXT,
        "eval_horizon": p.eval_horizon, "nav_horizon": p.nav_horizon, "envs": {},
    }


def _generate_into(root: Path, cfg: GenerateConfig) -> tuple[dict, int, float]:
    """Write every dataset of the run under `root` (the staging directory); no registry entries."""
    p = cfg.resolved
    all_paths = {name: DatasetPaths(root, name) for name in p.envs}
    counts = {n: (p.heldout_trajectories if get_env(n).heldout else p.trajectories) for n in p.envs}
    manifest = _manifest_settings(cfg)
    height = manifest["size"][0]
    started, total_frames = time.perf_counter(), 0
    bar = tqdm(total=sum(counts.values()), desc="world generate", unit="traj", disable=not cfg.progress)
    for name in p.envs:
        env, paths = get_env(name).scaled(cfg.step_scale, cfg.turn_scale), all_paths[name]
        textures = build_textures(env, cfg.seed, height, cfg.texture_detail)
        layouts = [build_layout(env, cfg.seed, k, textures) for k in range(env.n_layouts)]
        planners = [RoutePlanner(lay, env.motion.radius) for lay in layouts]
        renderers = [make_renderer(env, lay, textures, p.size, cfg.fov_deg, cfg.supersample) for lay in layouts]
        for k, lay in enumerate(layouts):
            _save_layout(root / "world" / name / f"layout_{k}.npy", lay.grid)
        short = name.removeprefix("world_")
        names, layout_of, steps = [], {}, []
        for i in range(counts[name]):
            traj = f"{short}_{i:04d}"
            k = i % env.n_layouts
            rng = np.random.default_rng([cfg.seed, env_key(env), 3, i])
            pos, yaw = Driver(planners[k], env.motion, rng).run(p.frames)
            frames = (renderers[k].render(x, y, a) for (x, y), a in zip(pos, yaw))  # streamed to disk
            write_trajectory(paths.traj_dir(traj), frames, pos, yaw, quality=cfg.quality)
            names.append(traj)
            layout_of[traj] = k
            steps.append(np.linalg.norm(np.diff(pos, axis=0), axis=1))
            total_frames += p.frames
            bar.update(1)
        test = _split(names, env.heldout, p.test_fraction, np.random.default_rng([cfg.seed, env_key(env), 4]))
        train = [n for n in names if n not in set(test)]
        write_split(paths.split_file("train"), train)  # empty for a held-out environment
        write_split(paths.split_file("test"), test)
        index = {
            "time": [e for n in test for e in eval_entries(n, p.frames, p.eval_horizon, p.eval_stride)],
            "rollout": [e for n in test for e in eval_entries(n, p.frames, p.eval_horizon, p.eval_stride)],
            "navigation_eval": [e for n in test for e in eval_entries(n, p.frames, p.nav_horizon, p.eval_stride,
                                                                       fixed_goal=True)],
        }
        for kind, entries in index.items():
            write_eval_index(paths.eval_index("test", kind), entries)
        indexed = {e[0] for kind in ("rollout", "navigation_eval") for e in index[kind]}
        write_split(rollout_names_file(paths), [n for n in test if n in indexed])  # NWM's planning list
        step = np.concatenate(steps)
        manifest["envs"][name] = {
            "role": "heldout" if env.heldout else "train",
            "trajectories": len(names), "train": len(train), "test": len(test),
            "metric_waypoint_spacing": env.spacing, "mean_step": round(float(step.mean()), 4),
            "texture_set": env.texture_set, "wall_materials": textures.n_walls, "layout_style": env.layout.style, "n_layouts": env.n_layouts,
            "eval_entries": {k: len(v) for k, v in index.items()}, "layout_of": layout_of,
        }
    bar.close()
    return manifest, total_frames, time.perf_counter() - started


def _split(names: list[str], heldout: bool, fraction: float, rng: np.random.Generator) -> list[str]:
    """Test trajectories: all of a held-out environment, else a seeded `fraction` (>= 1)."""
    if heldout:
        return list(names)
    n_test = min(len(names) - 1, max(1, round(len(names) * fraction))) if len(names) > 1 else 0
    pick = set(rng.permutation(len(names))[:n_test].tolist())
    return [n for i, n in enumerate(names) if i in pick]
