"""`arforcing demo --out DIR [--profile NAME|FILE.yaml] [--seeds N] [--set key=value ...]`.

Runs the whole experiment on the embedded world (see arforcing/demo/pipeline.py); re-running the
same command skips the finished stages and resumes an interrupted one. A profile is a YAML file:
the built-in ones are arforcing/configs/demo/<name>.yaml (see arforcing/demo/profiles.py).
"""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    from arforcing.demo.profile_files import PROFILE_DIR, load_profile, profile_names

    names = profile_names()
    p = subparsers.add_parser(
        "demo", help="AR Forcing vs continued parallel training on the embedded world, end to end (resumable)",
        description="Profiles: " + "; ".join(f"{n}: {_describe(n, load_profile)}" for n in names)
        + f" ({PROFILE_DIR}/<name>.yaml). A profile of your own is a YAML file, usually `base: quick` plus the "
        "fields that differ. Writes DIR/summary.json and DIR/report.html; re-run the same command to resume.",
    )
    p.add_argument("--out", required=True, help="run directory (created; resumed if it holds a demo)")
    p.add_argument("--profile", default="quick", metavar="NAME|FILE.yaml",
                   help=f"sizes and budgets: a built-in profile ({', '.join(names)}; default quick) or a "
                        "profile YAML file")
    p.add_argument("--seeds", type=int, default=None, help="training seeds (default: the profile's; full has 3)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a profile field, e.g. --set train.lr=3e-4 --set arms.ar_L8.objective.len_traj_pred=4 "
                        "(an arm's trainer override; repeatable; see arforcing/demo/profiles.py)")
    p.add_argument("--show-profile", action="store_true", help="print the resolved profile as JSON and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _describe(name: str, load_profile) -> str:
    try:  # every command's parser is built: a broken profile file must fail only `demo` itself
        return load_profile(name).description
    except (OSError, ValueError) as err:
        return f"(unreadable: {err})"


def run(args: argparse.Namespace) -> int:
    from arforcing.demo import format_summary, get_profile, run_demo
    from arforcing.demo.profiles import profile_dict

    profile = get_profile(args.profile, args.overrides, seeds=args.seeds)
    if args.show_profile:
        print(json.dumps(profile_dict(profile), indent=2))
        return 0
    summary = run_demo(args.out, profile, progress=not args.no_progress)
    print(format_summary(summary))
    print(f"\nsummary: {args.out}/summary.json\nreport:  {args.out}/report.html")
    return 0
