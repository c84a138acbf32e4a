"""`arforcing policy train|import|info`: navigation policies (GNM, NoMaD) beside the world model.

    arforcing policy train --config configs/policies/gnm_world.yaml --out RUN [section.field=value ...]
    arforcing policy import PATH --kind gnm|nomad --out DIR
    arforcing policy info PATH_OR_SIZE
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("policy", help="navigation policies (GNM, NoMaD): train, import published weights",
                              description="Goal-conditioned navigation policies beside the world model "
                                          "(docs/policies.md).")
    sub = p.add_subparsers(dest="policy_command", metavar="POLICY")
    t = sub.add_parser("train", help="train (or resume) a policy on GNM-format datasets",
                       description="Writes RUN/metrics.jsonl and RUN/checkpoints/ (latest + numbered keeps); "
                                   "re-running the same command resumes from RUN/checkpoints/latest.")
    t.add_argument("--config", required=True, help="YAML config (configs/policies/*.yaml)")
    t.add_argument("--out", required=True, help="run directory (created; resumed if it holds a checkpoint)")
    t.add_argument("overrides", nargs="*", metavar="section.field=value",
                   help="config overrides, e.g. train.max_steps=100 data.root=/tmp/w")
    t.set_defaults(func=run_train, overrides_anywhere=True)  # arforcing.cli joins overrides given after options
    i = sub.add_parser("import", help="load a published GNM (gnm_large.pth) or NoMaD (nomad.pth) checkpoint strictly",
                       description="GNM pickles are read without running their code (restricted unpickler); "
                                   "NoMaD state dicts with torch.load(weights_only=True). Writes a policy directory.")
    i.add_argument("path", help="the checkpoint file")
    i.add_argument("--kind", required=True, choices=("gnm", "nomad"))
    i.add_argument("--out", required=True, help="policy directory to write (config.json, model.safetensors)")
    i.set_defaults(func=run_import)
    n = sub.add_parser("info", help="architecture and parameter count of a size name or a policy directory / run")
    n.add_argument("what", help="a size (gnm, gnm-cpu, nomad, nomad-cpu, ...) or a policy directory / run")
    n.set_defaults(func=run_info)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_train(args: argparse.Namespace) -> int:
    from arforcing.policies.train import train_policy
    from arforcing.policies.train_config import load_policy_train_config

    cfg = load_policy_train_config(args.config, args.overrides)
    try:
        result = train_policy(cfg, args.out)
    except FloatingPointError as err:
        print(f"arforcing policy train: error: {err}", file=sys.stderr)
        return 1
    loss = result.last_metrics.get("loss")
    tail = f", last loss {loss:.4f}" if loss is not None else ""
    print(f"arforcing policy train: step {result.step}/{cfg.train.max_steps}{tail}; checkpoint {result.checkpoint}")
    return 0


def run_import(args: argparse.Namespace) -> int:
    from arforcing.policies.checkpoint import import_policy

    out, config, n = import_policy(args.path, args.kind, args.out)
    print(f"imported {args.kind} ({n:,} parameters, context {config.context_size}, {config.len_traj_pred} steps, "
          f"{config.image_width}x{config.image_height}) from {args.path} into {out}")
    return 0


def run_info(args: argparse.Namespace) -> int:
    import json

    from arforcing.policies import POLICY_SIZES, build_policy, count_parameters, get_policy_config
    from arforcing.policies.checkpoint import load_policy

    if args.what in POLICY_SIZES:
        config = get_policy_config(args.what)
        n = count_parameters(build_policy(config))
    else:
        model, config, directory = load_policy(args.what)
        n = count_parameters(model)
        print(f"policy directory {directory}")
    print(json.dumps({**config.to_dict(), "parameters": n}, indent=2))
    return 0
