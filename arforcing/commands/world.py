"""`arforcing world`: generate datasets of the embedded synthetic world and look at them."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    from arforcing.world.presets import ENVIRONMENTS, PRESETS

    parser = subparsers.add_parser("world", help="the embedded synthetic navigation world: generate, show")
    sub = parser.add_subparsers(dest="world_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: parser.print_help() or 2)

    gen = sub.add_parser(
        "generate", help="write world datasets in the GNM/NWM format (frames, poses, splits, eval indices)",
        description="Presets: " + "; ".join(
            f"{p.name}: {len(p.envs)} envs x {p.trajectories} traj ({p.heldout_trajectories} held-out) x "
            f"{p.frames} frames at height {p.size}" for p in PRESETS.values()),
    )
    gen.add_argument("--out", type=Path, required=True, help="dataset root ROOT")
    gen.add_argument("--preset", choices=sorted(PRESETS), default="smoke", help="sizes (default: smoke)")
    gen.add_argument("--envs", nargs="+", choices=sorted(ENVIRONMENTS), default=None,
                     help="environments to generate (default: the preset's)")
    gen.add_argument("--trajectories", type=int, default=None,
                     help="trajectories per training environment (held-out keeps the preset's ratio)")
    gen.add_argument("--frames", type=int, default=None, help="frames per trajectory")
    gen.add_argument("--size", type=int, default=None, help="frame height in pixels; frames are 4:3 (width = 4/3 size)")
    gen.add_argument("--seed", type=int, default=0, help="world seed: same seed, same bytes (default 0)")
    gen.add_argument("--fov", type=float, default=90.0, help="horizontal field of view in degrees (default 90)")
    gen.add_argument("--quality", type=int, default=95, help="JPEG quality (default 95)")
    gen.add_argument("--step-scale", type=float, default=1.0,
                     help="multiply every environment's step length (and registered spacing) by this")
    gen.add_argument("--turn-scale", type=float, default=1.0, help="multiply turn rates and turn noise by this")
    gen.add_argument("--texture-detail", type=int, default=1, choices=(1, 2, 3, 4),
                     help="texture pattern frequency (1 = coarse, for 32-64 px models)")
    gen.add_argument("--overwrite", action="store_true", help="replace existing datasets of the same names")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.set_defaults(func=_generate)

    show = sub.add_parser("show", help="PNG of a trajectory: top-down map and a contact sheet of its frames")
    show.add_argument("root", type=Path, help="dataset root")
    show.add_argument("--dataset", required=True, help="dataset name, e.g. world_office")
    show.add_argument("--traj", default=None, help="trajectory name or index in the sorted list (default: first)")
    show.add_argument("--frames", type=int, default=12, help="frames on the sheet (default 12)")
    show.add_argument("--out", type=Path, default=None, help="PNG path (default ROOT/world/show_<dataset>_<traj>.png)")
    show.set_defaults(func=_show)

    mw = sub.add_parser("miniworld", help="optional: write a MiniWorld dataset in the same format "
                                          "(needs `pip install 'arforcing[miniworld]'` and EGL)")
    mw.add_argument("--out", type=Path, required=True, help="dataset root ROOT")
    mw.add_argument("--env", default="MiniWorld-FourRooms-v0", help="MiniWorld gymnasium id")
    mw.add_argument("--trajectories", type=int, default=10)
    mw.add_argument("--frames", type=int, default=60)
    mw.add_argument("--size", type=int, default=48, help="frame height; frames are 4:3")
    mw.add_argument("--spacing", type=float, default=0.25, help="step length per frame = metric_waypoint_spacing")
    mw.add_argument("--seed", type=int, default=0)
    mw.add_argument("--no-progress", action="store_true")
    mw.set_defaults(func=_miniworld)


def _generate(args: argparse.Namespace) -> int:
    from arforcing.world.generate import GenerateConfig, generate

    cfg = GenerateConfig(
        out=args.out, preset=args.preset, envs=tuple(args.envs) if args.envs else None,
        trajectories=args.trajectories, frames=args.frames, size=args.size, seed=args.seed,
        fov_deg=args.fov, quality=args.quality, step_scale=args.step_scale, turn_scale=args.turn_scale,
        texture_detail=args.texture_detail, overwrite=args.overwrite, progress=not args.no_progress,
    )
    m = generate(cfg)
    h, w = m["size"]
    for name, e in m["envs"].items():
        print(f"{name:16s} {e['role']:8s} {e['trajectories']:4d} traj (train {e['train']}, test {e['test']}), "
              f"spacing {e['metric_waypoint_spacing']} m (mean step {e['mean_step']} m)")
    print(f"wrote {m['total_frames']} frames ({w}x{h}) to {args.out} in {m['elapsed_s']:.1f} s "
          f"({m['total_frames'] / max(m['elapsed_s'], 1e-9):.0f} frames/s)")
    return 0


def _show(args: argparse.Namespace) -> int:
    from arforcing.world.show import show

    out = show(args.root, args.dataset, args.traj, args.out, n_frames=args.frames)
    print(f"wrote {out}")
    return 0


def _miniworld(args: argparse.Namespace) -> int:
    from arforcing.commands import CLIError
    from arforcing.world.miniworld_backend import generate_miniworld

    try:
        info = generate_miniworld(args.out, args.env, trajectories=args.trajectories, frames=args.frames,
                                  size=args.size, seed=args.seed, spacing=args.spacing,
                                  progress=not args.no_progress)
    except ImportError as err:
        raise CLIError(str(err)) from None
    print(f"wrote {info['trajectories']} trajectories of {info['frames']} frames as dataset "
          f"{info['dataset']!r} to {args.out}")
    return 0
