"""The command line of the planning evaluations: `arforcing eval plan` and `arforcing eval closed-loop`.

`register_plan` (called by `arforcing.commands.eval`) adds both subcommands. This module imports
only the standard library at import time -- building the parser for `arforcing --help` must not
load torch -- and the evaluations (`planning`, `closed_loop`) are imported when a command runs.
"""

from __future__ import annotations

import argparse
import math
import shlex
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from arforcing.planning.cem import CEMConfig
    from arforcing.planning.parameterization import PlanPrior
    from arforcing.planning.planner import PlanningModel


# arforcing.rollout.SAMPLERS, spelled out here so building the parser does not import torch
SAMPLER_CHOICES = ("ddim", "ddpm", "renoise")
SAMPLER_HELP = ("per-frame sampler: ddim, ddpm (ancestral), or renoise (Self Forcing's few-step sampler: predict "
                "x0, re-noise it with fresh noise to the next step; use it with --steps trailing4)")

STEPS_HELP = ("sampling chain per frame: a count (10, 25, 250: both ends, from t = T-1), trailingN (N steps "
              "from T-1), or IDDPM/NWM's leadingN = ddimN (never visits T-1); NWM evaluates with ddpm 250")


def add_context_update_args(p) -> None:
    """How generated frames enter the rollout context (arforcing.context.ContextUpdate)."""
    p.add_argument("--pixel-roundtrip", action="store_true", default=None,
                   help="decode -> clip -> encode each generated frame before it enters the context (NWM's evaluation)")
    p.add_argument("--context-noise-t", type=int, default=0,
                   help="noise generated context frames to this level and label them so (models trained with "
                        "context noise; must lie in the trained range 0..objective.context_noise_max_t)")
    p.add_argument("--clip-denoised", action="store_true",
                   help="clip the predicted x0 to [-1, 1] in every denoising step (default off, as NWM)")


def add_world_model_args(p) -> None:
    """Which weights to load and where to run them (eval visual, plan, closed-loop)."""
    p.add_argument("--which", choices=("ema", "model"), default="ema", help="weights to evaluate")
    p.add_argument("--device", default="auto", help="auto (cuda if available, else cpu), cpu or cuda")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model for sampling (pays on GPU; see benchmarks/RESULTS.md for CPU)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op CPU threads (default: torch's; 1 is fastest on a 2-core VM)")
    p.add_argument("--tokenizer", default=None, help="model dirs without a training config only")
    p.add_argument("--tokenizer-path", default=None, help="model dirs without a training config only")
    p.add_argument("--image-size", type=int, default=None, help="model dirs without a training config only")


def context_update_of(args):
    from arforcing.context import ContextUpdate

    return ContextUpdate(pixel_roundtrip=bool(args.pixel_roundtrip), noise_t=args.context_noise_t)


def parse_floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = ()
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    return values


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None,
                   help="world model: training run / checkpoint dir or a model dir (config.json); "
                        "required unless a policy plans alone (--policy)")
    p.add_argument("--data", required=True, help="dataset root (GNM/NWM format)")
    p.add_argument("--dataset", required=True, help="dataset name under ROOT")
    p.add_argument("--out", required=True, help="output directory (JSON; partial results for resuming)")
    p.add_argument("--cost", choices=("lpips", "latent"), default="lpips",
                   help="terminal cost: LPIPS to the goal image (paper; needs AlexNet weights) or latent MSE")
    p.add_argument("--alexnet-weights", default=None, help="torchvision alexnet-owt-7be5be79.pth for LPIPS")
    p.add_argument("--protocol", choices=("nwm",), default=None,
                   help="set every option NWM's planning evaluation fixes (ddpm/250, pixel_roundtrip, its CEM sizes, "
                        "bf16 on CUDA); explicit flags still win")
    p.add_argument("--precision", choices=("fp32", "bf16"), default=None,
                   help="bf16 autocast of the world model on CUDA (default fp32; protocol nwm: bf16)")
    p.add_argument("--param", choices=("nwm", "per_step"), default=None,
                   help="action parameterisation searched (default nwm)")
    p.add_argument("--candidates", type=int, default=None, help="default 120")
    p.add_argument("--elites", type=int, default=None, help="default 5")
    p.add_argument("--repeats", type=int, default=None, help="rollouts per candidate, costs averaged (default 3)")
    p.add_argument("--iters", type=int, default=None, help="CEM iterations (default 1, NWM's planning command)")
    p.add_argument("--max-batch", type=int, default=None, help="split the candidate batch into chunks of N rows")
    p.add_argument("--prior-mean", type=parse_floats, default=None, help="x,y,yaw initial mean (NWM sample space)")
    p.add_argument("--prior-std", type=parse_floats, default=None, help="x,y,yaw initial std")
    p.add_argument("--sampler", choices=SAMPLER_CHOICES, default=None, help=SAMPLER_HELP + " (default ddim)")
    p.add_argument("--steps", default=None, help=STEPS_HELP + " (default 10)")
    add_context_update_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="test")
    p.add_argument("--splits", default=None, help="splits folder (NWM checkout layout); default ROOT/data_splits")
    add_world_model_args(p)
    p.add_argument("--no-progress", action="store_true")


def register_plan(eval_subparsers) -> None:
    """Add `eval plan` and `eval closed-loop` (called by arforcing.commands.eval)."""
    p = eval_subparsers.add_parser(
        "plan", help="open-loop planning: CEM with the world model, ATE/RPE/PosErr/YawErr per horizon",
        description="Plan on the split's navigation_eval.pkl (or a generated index) for horizons of 2-16 s; "
                    "longer horizons chain 8-frame decisions in imagination. Resumable: rerun to continue.")
    add_common_args(p)
    # None = planning.DEFAULT_HORIZONS_S, filled in by run_plan_command (importing it here would load torch)
    p.add_argument("--horizons", type=parse_floats, default=None,
                   help="seconds, multiples of 2 (at 4 fps)")
    p.add_argument("--index", default=None, help="planning index pickle or 'generate' (default: navigation_eval.pkl)")
    p.add_argument("--limit", type=int, default=None, help="evenly spaced subset of N samples")
    p.add_argument("--batch-size", type=int, default=1, help="samples planned together (paper: 1)")
    p.add_argument("--proposals", default=None,
                   help="score candidate trajectories from FILE (.json/.npz) instead of CEM")
    p.add_argument("--policy", default=None,
                   help="plan with a GNM / NoMaD policy alone (a `policy train` run or policy dir); 2 s horizon")
    p.add_argument("--propose", default=None,
                   help="a NoMaD policy whose samples the world model (--checkpoint) ranks by the final-frame cost")
    p.add_argument("--samples", type=parse_floats, default=None,
                   help="with --propose: proposals per sample, comma-separated, one JSON per value (default 16,32)")
    p.set_defaults(func=run_plan_command)
    add_closed_loop_parser(eval_subparsers)


def add_closed_loop_parser(eval_subparsers) -> None:
    """`eval closed-loop` (added by `register_plan`)."""
    c = eval_subparsers.add_parser(
        "closed-loop", help="closed-loop planning in the embedded world: success rate, SPL, final distance",
        description="Plan, execute in the world simulator, observe, re-plan until the goal pose (from a held-out "
                    "trajectory, k frames after the start) is reached or the step budget runs out.")
    add_common_args(c)
    c.add_argument("--goals", type=parse_floats, default=(2, 4, 8, 16), help="goal distances in seconds")
    c.add_argument("--episodes", type=int, default=8, help="episodes per goal distance")
    c.add_argument("--execute", type=int, default=8, help="planned steps executed before re-planning (1-8)")
    c.add_argument("--budget-factor", type=float, default=2.0, help="step budget = factor x goal frames")
    c.add_argument("--pos-tol", type=float, default=2.0, help="goal position tolerance (spacing units)")
    c.add_argument("--yaw-tol", type=float, default=math.pi / 6, help="goal yaw tolerance (radians)")
    c.add_argument("--policy", default=None, help="a GNM / NoMaD policy drives instead of CEM (no --checkpoint)")
    c.set_defaults(func=run_closed_loop_command)


def set_threads(threads: int | None) -> None:
    """`--threads` of the eval commands: torch's intra-op thread count (None leaves torch's default)."""
    if threads is None:
        return
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    import torch

    torch.set_num_threads(threads)


def setup_from_args(args: argparse.Namespace) -> tuple[CEMConfig, PlanPrior | None, PlanningModel]:
    """Cheap checks first (nothing loaded yet), then the checkpoint."""
    from arforcing.evaluation.planning import planning_model
    from arforcing.planning.cem import CEMConfig
    from arforcing.planning.costs import check_cost_available
    from arforcing.planning.parameterization import PlanPrior, plan_prior

    set_threads(args.threads)
    if args.checkpoint is None:
        raise ValueError("--checkpoint (the world model) is required unless a policy plans alone (--policy)")
    cem = CEMConfig(args.candidates, args.elites, args.repeats, args.iters, args.max_batch)
    check_cost_available(args.cost, args.alexnet_weights)
    prior = None
    if args.prior_mean is not None or args.prior_std is not None:
        base = plan_prior(args.dataset)
        prior = PlanPrior(tuple(args.prior_mean or base.mean), tuple(args.prior_std or base.std), source="command line")
    steps = int(args.steps) if str(args.steps).isdigit() else args.steps
    from arforcing.utils.artifacts import locate

    args.checkpoint = str(locate(args.checkpoint))  # a hub id `user/repo`: its cached snapshot
    from arforcing.training.memory import check_sampling_memory

    rows = max(1, getattr(args, "batch_size", 1) or 1) * cem.candidates * cem.repeats
    rows = min(rows, cem.max_batch or rows)
    check_sampling_memory(args.checkpoint, rows, 8, args.device, "--candidates, --repeats or --batch-size, or "
                          "split the batch with --max-batch")  # one 8-frame decision per row
    model = planning_model(args.checkpoint, which=args.which, device=args.device, sampler=args.sampler, steps=steps,
                           update=context_update_of(args), tokenizer=args.tokenizer,
                           tokenizer_path=args.tokenizer_path, image_size=args.image_size,
                           clip_denoised=args.clip_denoised, compile=args.compile)
    return cem, prior, model


def command_line(args: argparse.Namespace, name: str) -> str:
    """The full command with every option spelled out, to reproduce a run."""
    parts = ["arforcing", "eval", name]
    for key, value in vars(args).items():
        if key in {"func", "command", "eval_command", "no_progress", "protocol"} or value is None or value is False:
            continue
        parts.append("--" + key.replace("_", "-"))
        if value is not True:
            parts.append(",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else str(value))
    return " ".join(shlex.quote(p) for p in parts)


def apply_protocol_to_args(args: argparse.Namespace, command: str):
    """Resolve `args.protocol` / `args.device` and write the settings back into `args` (so the
    recorded command line spells them out). Returns the `ResolvedProtocol`."""
    from arforcing.evaluation.protocols import DEFAULTS, resolve_device, resolve_protocol

    args.device = resolve_device(args.device)
    given = {k: getattr(args, k, None) for k in DEFAULTS[command]}
    resolved = resolve_protocol(getattr(args, "protocol", None), command, given, args.device)
    for key, value in resolved.settings.items():
        setattr(args, key, value)
    return resolved


def _resolve_protocol(args: argparse.Namespace, command: str):
    """`--protocol` / `--device auto` resolved into `args` (before anything reads them), printed."""
    resolved = apply_protocol_to_args(args, command)
    print(resolved.describe())
    return resolved


def _with_protocol(model: PlanningModel, resolved) -> PlanningModel:
    from arforcing.evaluation.protocols import protocol_planning_model

    return protocol_planning_model(model, resolved)


def _world_model_planner(args: argparse.Namespace, protocol):
    """The planner of `eval plan` / `eval closed-loop` with a world model: CEM, or with
    `--proposals FILE` that file's candidates ranked by the world model (then also its samples)."""
    from arforcing.evaluation.planning import cem_planner, model_cost

    cem, prior, model = setup_from_args(args)
    model = _with_protocol(model, protocol)
    if not getattr(args, "proposals", None):
        return cem_planner(model, args.dataset, root=args.data, param=args.param, cost=args.cost, cem=cem,
                           prior=prior, alexnet_weights=args.alexnet_weights), None
    from arforcing.data.format import DatasetPaths
    from arforcing.data.registry import get_dataset
    from arforcing.evaluation.planning import proposal_samples
    from arforcing.planning.parameterization import load_proposals
    from arforcing.planning.proposals import FileProposals, RankedProposals

    props = load_proposals(args.proposals, args.dataset)
    samples = proposal_samples(DatasetPaths(args.data, args.dataset, args.splits), props, args.proposals,
                               model.context_size, split=args.split, limit=args.limit)
    ranker = RankedProposals(FileProposals(props, str(args.proposals)), model,
                             model_cost(model, args.cost, alexnet_weights=args.alexnet_weights),
                             props.positions.shape[1], repeats=cem.repeats, max_batch=cem.max_batch,
                             spec=get_dataset(args.dataset, root=args.data))
    return ranker, samples


def run_plan_command(args: argparse.Namespace) -> int:
    from arforcing.data.registry import get_dataset
    from arforcing.evaluation.planning import DEFAULT_HORIZONS_S, PlanEvalConfig, evaluate_plan, horizon_frames

    protocol = _resolve_protocol(args, "plan")
    if args.policy or args.propose:
        return run_policy_plan_command(args)
    if args.horizons is None:
        args.horizons = DEFAULT_HORIZONS_S  # before command_line(), which spells out every option
    cfg = PlanEvalConfig(args.horizons, args.seed, args.batch_size)
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    for s in args.horizons:
        horizon_frames(s, get_dataset(args.dataset, root=args.data).fps)
    planner, samples = _world_model_planner(args, protocol)
    result = evaluate_plan(planner, args.data, args.dataset, args.out, cfg, splits=args.splits, split=args.split,
                           index=args.index, limit=args.limit, samples=samples, command=command_line(args, "plan"),
                           progress=not args.no_progress)
    for h, entry in result["horizons"].items():
        cells = " ".join(f"{k}={v['mean']:.4g}" for k, v in entry["metrics"].items() if v)
        print(f"{args.dataset} plan {h}s ({entry['n']} samples): {cells}")
    print(f"wrote {Path(args.out) / f'plan_{args.dataset}.json'}")
    return 0


def run_closed_loop_command(args: argparse.Namespace) -> int:
    from arforcing.evaluation.closed_loop import ClosedLoopConfig, evaluate_closed_loop

    protocol = _resolve_protocol(args, "closed-loop")
    cfg = ClosedLoopConfig(args.goals, args.episodes, args.execute, args.budget_factor, args.pos_tol, args.yaw_tol,
                           seed=args.seed)
    if args.policy:
        return run_policy_closed_loop_command(args, cfg)
    planner, _ = _world_model_planner(args, protocol)
    result = evaluate_closed_loop(planner, args.data, args.dataset, args.out, cfg, splits=args.splits,
                                  split=args.split, command=command_line(args, "closed-loop"),
                                  progress=not args.no_progress)
    for g, entry in result["horizons"].items():
        cells = " ".join(f"{k}={v['mean']:.3g}" for k, v in entry["metrics"].items() if v)
        print(f"{args.dataset} closed-loop {g}s ({entry['n']} episodes): {cells}")
    print(f"wrote {Path(args.out) / f'closed_loop_{args.dataset}.json'}")
    return 0


# ---------------------------------------------------------------------- policies (arforcing.policies)
def _print(result: dict, out_dir: str | Path) -> None:
    for file, doc in result.items():
        for h, entry in doc["horizons"].items():
            cells = " ".join(f"{k}={v['mean']:.4g}" for k, v in entry["metrics"].items() if v)
            print(f"{doc['dataset']['name']} {doc['mode']} {file} {h}s ({entry['n']} samples): {cells}")
        print(f"wrote {Path(out_dir) / file}")


def run_policy_plan_command(args) -> int:
    """`eval plan --policy RUN` / `eval plan --propose RUN --checkpoint WM --samples 16,32`."""
    from arforcing.demo.policies import policy_alone, policy_proposals
    from arforcing.evaluation.planning import model_cost
    from arforcing.evaluation.policy_planning import PolicyPlanner

    set_threads(args.threads)
    if args.policy and args.propose:
        raise ValueError("give --policy (the policy alone) or --propose (its samples ranked by the world model), "
                         "not both")
    if args.proposals:
        raise ValueError("--proposals FILE and --policy / --propose exclude each other")
    if args.horizons not in (None, (2.0,)):
        raise ValueError(f"--horizons {args.horizons}: policies plan the 2 s horizon only (8 steps at 4 fps)")
    if args.samples and not args.propose:
        raise ValueError("--samples goes with --propose (NoMaD samples ranked by the world model)")
    common = dict(seed=args.seed, batch_size=args.batch_size, split=args.split, splits=args.splits, index=args.index,
                  limit=args.limit, progress=not args.no_progress)
    if not args.propose:
        result = policy_alone(PolicyPlanner(args.policy, device=args.device), args.data, args.dataset, args.out,
                              command=command_line(args, "plan"), **common)
    else:
        args.samples = args.samples or (16.0, 32.0)  # before command_line(), which spells out every option
        samples = tuple(int(n) for n in args.samples)
        if any(n != s or n < 1 for n, s in zip(samples, args.samples)):
            raise ValueError(f"--samples must be positive integers, got {args.samples}")
        cem, _, world = setup_from_args(args)
        planner = PolicyPlanner(args.propose, device=args.device)
        if planner.kind != "nomad":
            raise ValueError("--propose needs a NoMaD policy (its samples are ranked)")
        cost = model_cost(world, args.cost, alexnet_weights=args.alexnet_weights)
        result = policy_proposals(planner, world, cost, samples, args.data, args.dataset, args.out,
                                  repeats=cem.repeats, max_batch=cem.max_batch, command=command_line(args, "plan"),
                                  **common)
    _print(result, args.out)
    return 0


def run_policy_closed_loop_command(args, cfg) -> int:
    """`eval closed-loop --policy RUN`: the policy drives the simulator."""
    from arforcing.evaluation.closed_loop import evaluate_closed_loop
    from arforcing.evaluation.policy_planning import PolicyPlanner

    set_threads(args.threads)
    planner = PolicyPlanner(args.policy, device=args.device)
    result = evaluate_closed_loop(planner, args.data, args.dataset, args.out, cfg, splits=args.splits,
                                  split=args.split, command=command_line(args, "closed-loop"),
                                  progress=not args.no_progress)
    for g, entry in result["horizons"].items():
        cells = " ".join(f"{k}={v['mean']:.3g}" for k, v in entry["metrics"].items() if v)
        print(f"{args.dataset} closed-loop (policy) {g}s ({entry['n']} episodes): {cells}")
    print(f"wrote {Path(args.out) / f'closed_loop_{args.dataset}.json'}")
    return 0
