"""`arforcing train --config FILE --out DIR [section.field=value ...]`: train (or resume) a run.

Re-running the same command continues from DIR/checkpoints/latest, after checking that no other
trainer uses DIR, that the checkpoint is intact and that the config is the one it was trained with
(see docs/reliability.md). Under torchrun
(`torchrun --nproc_per_node N -m arforcing train ...`) every rank runs this command.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a world model (parallel or AR Forcing schedule); re-run to resume",
        description=(
            "Train with the schedule of the config's `objective.name` (parallel | ar_forcing). "
            "Writes DIR/metrics.jsonl, DIR/checkpoints/ (latest + numbered keeps) and DIR/tb. "
            "Re-running the same command resumes exactly from DIR/checkpoints/latest."
        ),
    )
    p.add_argument("--config", required=True, help="YAML config (see configs/ and docs/training.md)")
    p.add_argument("--out", required=True, help="run directory (created; resumed if it holds a checkpoint)")
    p.add_argument("--restart", action="store_true",
                   help="start again from step 0; the old metrics.jsonl, checkpoints/, tb/ and config.yaml are "
                        "moved to DIR/previous/<time>/")
    p.add_argument("--allow-config-change", action="store_true",
                   help="resume even though the config differs from the checkpoint's (the change is recorded "
                        "with its step in state.json); model.* can never change")
    p.add_argument("--resume-from", choices=("latest", "previous-valid"), default="latest",
                   help="latest (default): resume from checkpoints/latest and stop if it is damaged; "
                        "previous-valid: fall back to the newest intact checkpoint")
    p.add_argument("overrides", nargs="*", metavar="section.field=value",
                   help="config overrides, e.g. train.max_steps=100 objective.len_traj_pred=8 (before, between or "
                        "after the options)")
    p.set_defaults(func=run, overrides_anywhere=True)  # arforcing.cli joins overrides given after options


def run(args: argparse.Namespace) -> int:
    from arforcing.config import load_config
    from arforcing.training.build import build_components
    from arforcing.training.trainer import NonFiniteLossError, Trainer

    cfg = load_config(args.config, args.overrides)
    components = build_components(cfg)
    trainer = Trainer(cfg, out_dir=args.out, restart=args.restart, allow_config_change=args.allow_config_change,
                      resume_from=args.resume_from, **components)
    try:
        result = trainer.fit()
    except NonFiniteLossError as err:
        print(f"arforcing train: error: {err}", file=sys.stderr)
        return 1
    if getattr(trainer, "env", None) is None or trainer.env.is_main:
        where = result.checkpoint if result.checkpoint else "(no checkpoint)"
        loss = result.last_metrics.get("loss")
        tail = f", last loss {loss:.4f}" if loss is not None else ""
        print(f"arforcing train: step {result.step}/{cfg.train.max_steps}{tail}; checkpoint {where}")
    return 0
