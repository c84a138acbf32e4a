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
    p.add_argument("--summary", default=None, metavar="SUMMARY_JSON",
                   help="a demo's summary.json: rendered first (all arms pooled over seeds, paired differences)")
    p.add_argument("--pairs", default=None, metavar="A:B,...",
                   help="run-label pairs whose paired differences to show (default: every pair)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from arforcing.report import write_report

    labels = [s.strip() for s in args.labels.split(",")] if args.labels else None
    pairs = None
    if args.pairs:
        pairs = []
        for item in args.pairs.split(","):
            a, sep, b = item.partition(":")
            if not sep or not a.strip() or not b.strip():
                raise ValueError(f"--pairs item {item!r}: expected LABEL_A:LABEL_B")
            pairs.append((a.strip(), b.strip()))
    path = write_report(args.runs, args.out, labels=labels, title=args.title, max_videos=args.max_videos,
                        summary=args.summary, pairs=pairs)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)")
    return 0
