"""`arforcing model`: import NWM checkpoints (files or the Hugging Face hub) into our format, inspect checkpoints."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser("model", help="CDiT checkpoints: import NWM weights, inspect a checkpoint")
    sub = parser.add_subparsers(dest="model_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: parser.print_help() or 2)

    imp = sub.add_parser("import-nwm", help="convert an NWM .pth.tar checkpoint (a file or facebook/nwm) to our format")
    imp.add_argument("path", help="NWM checkpoint file (torch.save dict with 'model'/'ema'), or a hub repository "
                                  "id such as facebook/nwm (downloaded into the hub cache; HF_HUB_OFFLINE honoured)")
    imp.add_argument("--file", default=None,
                     help="file in the hub repository (default cdit_xl_100000.pth.tar, NWM's CDiT-XL/2)")
    imp.add_argument("--revision", default=None, help="hub revision (branch, tag or commit)")
    imp.add_argument("--out", type=Path, required=True, help="output model directory")
    imp.add_argument("--weights", choices=("ema", "model"), default="ema",
                     help="which weights to import (default: ema, what NWM evaluates)")
    imp.add_argument("--trust-pickle", action="store_true",
                     help="allow full unpickling if weights_only loading fails (runs code from the file: "
                          "only for files you trust)")
    imp.add_argument("--num-heads", type=int, default=None,
                     help="attention heads, for an architecture that is not a registered size")
    imp.add_argument("--force", action="store_true", help="overwrite an existing model directory")
    imp.set_defaults(func=_import_nwm)

    info = sub.add_parser("info", help="size on disk, parameter count and config of a checkpoint")
    info.add_argument("path", type=Path, help="our model directory (or a file in it), a training run directory "
                                              "(its latest checkpoint) or an NWM checkpoint")
    info.add_argument("--trust-pickle", action="store_true", help="as for import-nwm")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_info)


def _import_nwm(args: argparse.Namespace) -> int:
    from arforcing.models.checkpoint import CONFIG_FILE, load_nwm_checkpoint, save_model
    from arforcing.models.hub import NWM_DEFAULT_FILE, nwm_checkpoint_file

    if (args.out / CONFIG_FILE).exists() and not args.force:
        raise ValueError(f"{args.out} already holds a model; pass --force to overwrite it")
    path = nwm_checkpoint_file(args.path, args.file or NWM_DEFAULT_FILE, revision=args.revision)
    model, config, info = load_nwm_checkpoint(path, args.weights, allow_unsafe_pickle=args.trust_pickle,
                                              num_heads=args.num_heads)
    if str(path) != args.path:
        info["hub"] = {"repo_id": args.path, "file": args.file or NWM_DEFAULT_FILE, "revision": args.revision}
    save_model(args.out, model, config, ema_is_model=args.weights == "ema", metadata={"imported_from_nwm": info})
    n_params = sum(p.numel() for p in model.parameters())
    print(f"imported {args.weights} weights of {path} ({n_params:,} parameters) -> {args.out}")
    return 0


def _human(n_bytes: int) -> str:
    size, unit = float(n_bytes), "B"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if size < 1024 or unit == "TiB":
            break
        size /= 1024
    return f"{n_bytes} B" if unit == "B" else f"{size:.1f} {unit}"


def _describe(path: Path, trust_pickle: bool) -> dict:
    from arforcing.models import size_name
    from arforcing.models.checkpoint import (
        CONFIG_FILE, count_safetensors_params, infer_config, nwm_weights, read_torch_checkpoint,
    )

    if path.is_dir() or path.name in (CONFIG_FILE, "model.safetensors", "ema.safetensors"):
        from arforcing.models.checkpoint import cdit_config, check_weights_header
        from arforcing.utils.artifacts import resolve
        from arforcing.utils.digest import verify_weights

        # a model directory, or a training run (its latest checkpoint), as `eval --checkpoint` takes
        artifact = resolve(path, "cdit")
        directory, config, raw = artifact.directory, cdit_config(artifact), artifact.meta
        files = {p.name: p.stat().st_size for p in sorted(directory.iterdir()) if p.is_file()}
        weights = [directory / "model.safetensors"] + ([directory / raw["ema_file"]] if raw.get("ema_file") else [])
        digests = {}
        for file in dict.fromkeys(weights):
            digests[file.name] = verify_weights(file)  # a damaged file is refused, naming its record
            check_weights_header(config, file)  # an edited config.json that contradicts the weights
        return {
            "path": str(directory), "format": raw["format"], "model": raw.get("model"),
            "size_bytes": sum(files.values()), "files": files, "sha256": digests,
            "n_params": count_safetensors_params(directory / "model.safetensors"),
            "ema_file": raw.get("ema_file"), "config": config.to_dict(), "metadata": raw.get("metadata", {}),
        }
    ckpt = read_torch_checkpoint(path, allow_unsafe_pickle=trust_pickle)
    present = [w for w in ("ema", "model") if isinstance(ckpt, dict) and w in ckpt] or ["ema"]
    weights = nwm_weights(ckpt, present[0], source=str(path))
    config = infer_config(weights, ckpt.get("args") if isinstance(ckpt, dict) else None, source=str(path))
    out = {
        "path": str(path), "format": "nwm", "model": size_name(config), "size_bytes": path.stat().st_size,
        "weights_present": present, "n_params": sum(v.numel() for v in weights.values()),
        "config": config.to_dict(),
    }
    if isinstance(ckpt, dict):
        out.update({k: ckpt[k] for k in ("train_steps", "epoch") if isinstance(ckpt.get(k), int)})
    return out


def _info(args: argparse.Namespace) -> int:
    if not args.path.exists():
        raise FileNotFoundError(f"no such checkpoint: {args.path}")
    info = _describe(args.path, args.trust_pickle)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    rows = [("path", info["path"]), ("format", info["format"]), ("model", info["model"] or "custom CDiT"),
            ("size", f"{_human(info['size_bytes'])} on disk"), ("parameters", f"{info['n_params']:,}")]
    labels = {"ema_file": "ema weights", "weights_present": "weights", "train_steps": "train steps",
              "epoch": "epoch"}
    rows += [(label, ", ".join(info[key]) if isinstance(info[key], list) else info[key])
             for key, label in labels.items() if key in info]
    rows.append(("config", ", ".join(f"{k}={v}" for k, v in info["config"].items())))
    if info.get("metadata"):
        rows.append(("metadata", json.dumps(info["metadata"])))
    for label, value in rows:
        print(f"{label + ':':<13}{value}")
    return 0
