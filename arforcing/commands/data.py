"""`arforcing data ...`: import, check, split and register datasets in the GNM/NWM format (docs/data.md)."""

from __future__ import annotations

import argparse
import os
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("data", help="import, check, split and register datasets (GNM/NWM format)")
    sub = parser.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    splits_help = (
        "folder that holds <dataset>/{train,test}/traj_names.txt (NWM checkout: its data_splits/); "
        "default ROOT/data_splits"
    )
    check = sub.add_parser("check", help="validate a dataset and print a summary; exit 1 on errors")
    check.add_argument("root", help="dataset root: ROOT/<dataset>/<traj>/{0.jpg..,traj_data.pkl}")
    check.add_argument("--dataset", required=True, help="dataset name (built-in or in ROOT/datasets.yaml)")
    check.add_argument("--splits", default=None, help=splits_help)
    check.add_argument("--context-size", type=int, default=4, help="context frames a sample needs (default 4)")
    check.add_argument("--horizon", type=int, default=1,
                       help="future frames a sample needs after the current one (default 1; e.g. 16 for AR windows)")
    check.add_argument("--skip-bad", action="store_true",
                       help="count bad trajectories / index entries as skipped instead of failing")
    check.add_argument("--no-decode", action="store_true", help="do not decode every JPEG (faster, misses corrupt files)")
    check.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="threads for JPEG decoding")
    check.add_argument("--image-size", type=int, default=None,
                       help="the tokenizer's input side in pixels; smaller frames get a warning (default 224, NWM's "
                            "SD-VAE; for an embedded world, whose frames are rendered for its own tokenizer, only when "
                            "given)")
    check.set_defaults(func=_check)

    split = sub.add_parser("split", help="write reproducible train/test splits")
    split.add_argument("root")
    split.add_argument("--dataset", required=True)
    split.add_argument("--test-fraction", type=float, required=True, help="fraction of trajectories in test, in [0, 1]")
    split.add_argument("--seed", type=int, required=True)
    split.add_argument("--splits", default=None, help=splits_help)
    split.add_argument("--skip-bad", action="store_true", help="leave invalid trajectories out (their count is printed)")
    split.add_argument("--force", action="store_true", help="replace existing split files")
    split.set_defaults(func=_split)

    reg = sub.add_parser("register", help="register a dataset in ROOT/datasets.yaml")
    reg.add_argument("root")
    reg.add_argument("--name", required=True)
    reg.add_argument("--spacing", type=float, required=True, help="metric_waypoint_spacing in metres")
    reg.add_argument("--action-min", type=float, nargs=2, default=None, metavar=("X", "Y"))
    reg.add_argument("--action-max", type=float, nargs=2, default=None, metavar=("X", "Y"))
    reg.add_argument("--fps", type=float, default=4)
    reg.add_argument("--description", default="")
    reg.add_argument("--force", action="store_true", help="replace an existing entry of that name")
    reg.set_defaults(func=_register)

    _register_import(sub)

    lst = sub.add_parser("list", help="list known datasets (built-ins and ROOT/datasets.yaml)")
    lst.add_argument("root", nargs="?", default=None)
    lst.set_defaults(func=_list)


def _register_import(sub) -> None:
    imp = sub.add_parser("import", help="convert robot recordings (ROS bags, RECON HDF5) to the GNM/NWM format")
    kinds = imp.add_subparsers(dest="import_kind", metavar="KIND")
    imp.set_defaults(func=lambda args: (imp.print_help(), 2)[1])

    def common(p, size_default):
        p.add_argument("--out", required=True, metavar="ROOT", help="dataset root; writes ROOT/<dataset>/ and ROOT/data_splits/")
        p.add_argument("--size", default=size_default, metavar="WxH",
                       help=f"frame size after a centre crop to its aspect ratio (default {size_default or 'keep'})")
        p.add_argument("--test-fraction", type=float, default=0.1, help="share of new trajectories for test (default 0.1)")
        p.add_argument("--seed", type=int, default=0, help="seed of the train/test split (default 0)")
        p.add_argument("--overwrite", action="store_true", help="replace trajectories of the same name")

    bag = kinds.add_parser("rosbag", help="ROS 1 .bag files or ROS 2 bag directories (no ROS install needed)")
    bag.add_argument("bags", nargs="+", metavar="BAG", help="each bag is one recording; trajectories are <bag>_<i>")
    bag.add_argument("--dataset", required=True, help="dataset name (registered, built in, or new: see --spacing)")
    bag.add_argument("--image-topic", required=True, help="sensor_msgs/Image or sensor_msgs/CompressedImage topic")
    bag.add_argument("--odom-topic", required=True,
                     help="nav_msgs/Odometry, geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic")
    bag.add_argument("--rate", type=float, default=None, help="frames per second (default: the dataset's fps, 4)")
    bag.add_argument("--spacing", type=float, default=None,
                     help="metric_waypoint_spacing in metres to register a new dataset with (default: the measured mean step)")
    bag.add_argument("--clock", choices=("header", "bag"), default="header",
                     help="message times: header stamps (default) or the bag's receive times")
    bag.add_argument("--max-gap", type=float, default=0.5, help="odometry gap in seconds that cuts a trajectory (default 0.5)")
    bag.add_argument("--min-frames", type=int, default=5, help="drop pieces shorter than this (default 5 = 4 context + 1)")
    bag.add_argument("--yaw-offset", type=float, default=0.0, help="radians added to every yaw (GNM: pi/2 for TartanDrive)")
    common(bag, "320x240")
    bag.set_defaults(func=_import_rosbag)

    rec = kinds.add_parser("recon", help="RECON's HDF5 release (recon_release/*.hdf5)")
    rec.add_argument("h5_dir", metavar="H5_DIR", help="folder with the .hdf5 files (or with recon_release/)")
    rec.add_argument("--dataset", default="recon", help="dataset name (default recon)")
    rec.add_argument("--skip-bad", action="store_true", help="leave unreadable files out (they are listed) instead of failing")
    common(rec, None)
    rec.set_defaults(func=_import_recon)


def _progress(desc: str, unit: str):
    from tqdm import tqdm

    return lambda items, total: tqdm(items, total=total, desc=desc, unit=unit, file=sys.stderr,
                                     disable=not sys.stderr.isatty())


def _import_rosbag(args: argparse.Namespace) -> int:
    from arforcing.data.importers import import_rosbags
    from arforcing.data.importers.staging import parse_size

    report = import_rosbags(
        args.bags, args.out, args.dataset, args.image_topic, args.odom_topic, rate=args.rate,
        size=parse_size(args.size), clock=args.clock, max_gap=args.max_gap, min_frames=args.min_frames,
        yaw_offset=args.yaw_offset, spacing=args.spacing, test_fraction=args.test_fraction, seed=args.seed,
        overwrite=args.overwrite, progress=_progress("frames", "frame"),
    )
    print(report.format())
    return 0


def _import_recon(args: argparse.Namespace) -> int:
    from arforcing.data.importers import import_recon
    from arforcing.data.importers.staging import parse_size

    report = import_recon(
        args.h5_dir, args.out, dataset=args.dataset, size=parse_size(args.size) if args.size else None,
        skip_bad=args.skip_bad, test_fraction=args.test_fraction, seed=args.seed, overwrite=args.overwrite,
        progress=_progress("files", "file"),
    )
    print(report.format())
    return 0


def _check(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from arforcing.data.check import check_dataset

    def progress(names):
        return tqdm(names, desc="checking", unit="traj", file=sys.stderr, disable=not sys.stderr.isatty())

    report = check_dataset(
        args.root, args.dataset, args.splits, context_size=args.context_size, horizon=args.horizon,
        skip_bad=args.skip_bad, decode=not args.no_decode, workers=args.workers, progress=progress,
        image_size=args.image_size,
    )
    print(report.format())
    return 0 if report.ok else 1


def _split(args: argparse.Namespace) -> int:
    from arforcing.data.split import split_dataset

    try:
        train, test, files = split_dataset(
            args.root, args.dataset, args.test_fraction, args.seed, args.splits,
            skip_bad=args.skip_bad, overwrite=args.force,
        )
    except FileExistsError as err:  # not among the errors cli.main reports for us
        print(f"arforcing data: error: {err}", file=sys.stderr)
        return 2
    print(f"train: {len(train)} trajectories -> {files[0]}")
    print(f"test: {len(test)} trajectories -> {files[1]}")
    return 0


def _register(args: argparse.Namespace) -> int:
    from arforcing.data.registry import ACTION_MAX, ACTION_MIN, DatasetSpec, register_dataset

    spec = DatasetSpec(
        args.name, args.spacing, tuple(args.action_min or ACTION_MIN), tuple(args.action_max or ACTION_MAX),
        args.fps, args.description,
    )
    path = register_dataset(spec, root=args.root, overwrite=args.force)
    print(f"registered {spec} in {path}")
    return 0


def _list(args: argparse.Namespace) -> int:
    from arforcing.data.registry import list_datasets

    for name, spec in sorted(list_datasets(args.root).items()):
        print(f"{name}: spacing {spec.metric_waypoint_spacing:g} m, action_min {spec.action_min}, "
              f"action_max {spec.action_max}, fps {spec.fps:g}  {spec.description}")
    return 0
