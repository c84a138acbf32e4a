"""`arforcing play --checkpoint RUN --data ROOT --dataset ENV [--port 8000] [--host 127.0.0.1]`.

A local web page to drive a world model with the keyboard next to the world's true view
(arforcing/play, docs/play.md). Needs the optional extra `arforcing[play]`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

PLAY_EXTRA = "pip install 'arforcing[play]'"
WEB_MODULES = ("starlette", "uvicorn")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "play", help="drive a world model in the browser next to the world's true view (local web page)",
        description="Serves a local page (no internet needed): the world's simulator at the true pose next to the "
                    "model's imagination, rolled out from its own frames; arrow keys / WASD command one step each; "
                    "a readout of horizon, PSNR and (with --world-metrics) the IDM action error; a map; CEM "
                    f"planning to a goal. Needs the optional web dependencies: {PLAY_EXTRA}.")
    p.add_argument("--checkpoint", required=True, help="training run dir (or its checkpoints/step_*) or model dir")
    p.add_argument("--data", type=Path, required=True, help="dataset root (GNM/NWM format)")
    p.add_argument("--dataset", required=True, help="dataset name under ROOT, e.g. world_office")
    p.add_argument("--split", default="test", help="split whose trajectories give the start frames (default test)")
    p.add_argument("--world-metrics", default=None, metavar="DIR",
                   help="metric models (`arforcing metrics train` output) for the IDM action error readout")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 picks a free one)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--profile", default="quick",
                   help="demo profile whose evaluation settings are used (sampler, chain, clipping, CEM budget)")
    p.add_argument("--steps", default=None, help="sampler chain, e.g. trailing2 or 10 (default: the profile's)")
    p.add_argument("--cost", dest="plan_cost", choices=("auto", "lpips", "latent"), default=None,
                   help="planning cost (default: the profile's; auto = lpips if its weights are available)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def missing_web_modules() -> list[str]:
    import importlib

    missing = []
    for name in WEB_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    return missing


def run(args: argparse.Namespace) -> int:
    from arforcing.commands import CLIError

    missing = missing_web_modules()
    if missing:  # before any model loads: say at once what to install
        raise CLIError(f"the web app needs {', '.join(missing)}, which is not installed; install the optional "
                       f"dependencies with: {PLAY_EXTRA}")
    if not 0 <= args.port <= 65535:
        raise CLIError(f"--port {args.port}: expected 0..65535")
    from arforcing.play.server import serve
    from arforcing.play.setup import PlaySettings, open_session

    settings = PlaySettings.from_profile(args.profile, steps=args.steps, plan_cost=args.plan_cost, seed=args.seed)
    session = open_session(args.checkpoint, args.data, args.dataset, split=args.split,
                           world_metrics=args.world_metrics, device=args.device, settings=settings)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"note: listening on {args.host}: other machines can drive this session", flush=True)
    serve(session, args.host, args.port,
          on_ready=lambda url: print(f"arforcing play: {url} (Ctrl-C stops)", flush=True))
    return 0
