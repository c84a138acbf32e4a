"""`arforcing report RUN_DIR... --out report.html`: one self-contained HTML page for runs or a comparison."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="render evaluation JSON of one or more runs as a self-contained HTML page",
        description="Each RUN is an `arforcing eval` output directory (visual_*.json, plan_*.json, closed_loop*.json) "
                    "or one such JSON file. Several runs are compared side by side (paired on common samples).")
    p.add_argument("runs", nargs="+", metavar="RUN", help="eval output directory or JSON file")
    p.add_argument("--out", required=True, help="HTML file to write")
    p.add_argument("--labels", default=None, help="comma-separated run labels (default: directory names)")
    p.add_argument("--title", default=None)
    p.add_argument("--max-videos", type=int, default=4, help="side-by-side videos per dataset and mode")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from arforcing.report import write_report

    labels = [s.strip() for s in args.labels.split(",")] if args.labels else None
    path = write_report(args.runs, args.out, labels=labels, title=args.title, max_videos=args.max_videos)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)")
    return 0
