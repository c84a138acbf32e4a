"""`arforcing eval visual|compare` (and `eval plan` etc. when the planning modules provide them).

    arforcing eval visual --checkpoint DIR --data ROOT --dataset NAME [--mode time|rollout] [--fps 4|1]
        [--horizons 1,2,4,8,16] [--goals-per-obs 4] [--metrics psnr,ssim,lpips,dreamsim,fid]
        [--sampler ddim --steps 10] [--clip-denoised] [--seed S] [--baselines copy_last,mean_frame]
        [--world-metrics DIR] --out DIR
    arforcing eval compare A.json B.json --out C.json

Under `torchrun --nproc_per_node N -m arforcing eval visual|plan|closed-loop ...` the ranks share the
index and rank 0 writes the merged JSON (arforcing.evaluation.sharding).
"""

from __future__ import annotations

import argparse
import json
import shlex

from arforcing.commands._eval_plan import (
    SAMPLER_CHOICES, SAMPLER_HELP, STEPS_HELP, add_context_update_args, add_world_model_args, register_plan,
)


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from err


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("eval", help="evaluate a world model (visual quality, planning)",
                              description="Evaluation subcommands; each writes JSON that `arforcing report` renders.")
    sub = p.add_subparsers(dest="eval_command", metavar="EVAL")
    _register_visual(sub)
    _register_compare(sub)
    register_plan(sub)  # eval plan, eval closed-loop
    for name in ("visual", "plan", "closed-loop"):  # these shard their index under torchrun
        if name in sub.choices:
            sub.choices[name].set_defaults(func=_in_process_group(sub.choices[name].get_default("func")))
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _in_process_group(func):
    """Run an evaluation command inside torchrun's process group, if launched by torchrun."""

    def run(args: argparse.Namespace) -> int:
        from arforcing.evaluation.sharding import eval_process_group

        with eval_process_group(args.device):
            return func(args)

    return run


def _register_visual(sub) -> None:
    v = sub.add_parser("visual", help="NWM-style visual long-horizon evaluation with trivial baselines",
                       description="Predict future frames (time: one direct jump; rollout: autoregressive) on the "
                                   "eval index of a split and score them per horizon, next to copy-last and "
                                   "mean-frame baselines. Resumable: re-run the same command to continue.")
    v.add_argument("--checkpoint", required=True,
                   help="training run / checkpoint dir, a model dir (config.json) or a hub repository user/repo holding one")
    v.add_argument("--data", required=True, help="dataset root (GNM/NWM format)")
    v.add_argument("--dataset", required=True, help="dataset name under ROOT")
    v.add_argument("--out", required=True, help="output directory (JSON, work files, images)")
    v.add_argument("--mode", choices=("time", "rollout"), default="time")
    v.add_argument("--fps", type=int, default=4, help="rollout frame rate: 4 (64 steps to 16 s) or 1 (16 steps)")
    v.add_argument("--horizons", type=_floats, default=(1, 2, 4, 8, 16), help="seconds, comma-separated")
    v.add_argument("--goals-per-obs", type=int, default=None,
                   help="generations per observation (default 4 in time mode, 1 in rollout mode; protocol nwm: 1)")
    v.add_argument("--protocol", choices=("nwm",), default=None,
                   help="set every option below that NWM's evaluation fixes (sampler ddpm/250, actions nwm_compat, "
                        "pixel_roundtrip, goals per observation, bf16 on CUDA); explicit flags still win")
    v.add_argument("--precision", choices=("fp32", "bf16"), default=None,
                   help="bf16 autocast of generation on CUDA (default fp32; protocol nwm: bf16)")
    v.add_argument("--metrics", default="psnr,ssim,lpips,dreamsim,fid")
    v.add_argument("--baselines", default="copy_last,mean_frame", help="'none' for no baselines")
    v.add_argument("--mean-frame-from", default="", metavar="DATASETS",
                   help="comma-separated datasets under ROOT whose train splits give the mean_frame baseline "
                        "(default: the evaluated dataset; a zero-shot environment without a train split needs this)")
    v.add_argument("--sampler", choices=SAMPLER_CHOICES, default=None, help=SAMPLER_HELP + " (default ddim)")
    v.add_argument("--steps", default=None, help=STEPS_HELP + " (default 10)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--split", default="test")
    v.add_argument("--splits", default=None, help="splits folder (NWM checkout layout); default ROOT/data_splits")
    v.add_argument("--index", default=None,
                   help="eval index pickle, or 'generate'; default: the split's time.pkl/rollout.pkl if present")
    v.add_argument("--index-stride", type=int, default=16, help="stride of a generated index")
    v.add_argument("--max-samples", type=int, default=None, help="evenly spaced subset of the index")
    v.add_argument("--batch-size", type=int, default=8, help="observations per batch (and per result shard)")
    v.add_argument("--actions", choices=("train", "nwm_compat"), default=None,
                   help="rollout actions: training meaning (default) or NWM's public-eval deltas")
    add_context_update_args(v)
    add_world_model_args(v)
    v.add_argument("--alexnet-weights", default=None, help="torchvision alexnet-owt-7be5be79.pth (LPIPS)")
    v.add_argument("--inception-weights", default=None, help="weights-inception-2015-12-05-6726825d.pth (FID)")
    v.add_argument("--dreamsim-cache", default=None, help="DreamSim cache_dir with its weights")
    v.add_argument("--strict-metrics", action="store_true", help="fail instead of skipping a metric without weights")
    v.add_argument("--world-metrics", default=None, metavar="DIR",
                   help="metric models of this world (`arforcing metrics train`): adds IDM action error (and its "
                        "floor on the true future) and feature-space Frechet/kernel distances per horizon (rollout)")
    v.add_argument("--no-action-response", action="store_true",
                   help="rollout mode: skip the counterfactual rollouts (mirrored and zero motion from the same "
                        "context and noise) that score whether the model follows its actions; they triple the cost")
    v.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples")
    v.add_argument("--save-images", action="store_true", help="write PNGs of generated and ground-truth frames")
    v.add_argument("--video-samples", type=int, default=2, help="observations kept for the report's videos")
    v.add_argument("--no-progress", action="store_true")
    v.set_defaults(func=run_visual)


def _register_compare(sub) -> None:
    c = sub.add_parser("compare", help="paired comparison of two visual evaluations (A - B with CIs)")
    c.add_argument("a", help="visual_<dataset>_<mode>.json of model A")
    c.add_argument("b", help="the same file of model B (same dataset, mode, samples)")
    c.add_argument("--out", required=True, help="output JSON")
    c.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    c.add_argument("--n-boot", type=int, default=2000)
    c.set_defaults(func=run_compare)


def run_visual(args: argparse.Namespace) -> int:
    from arforcing.evaluation.baselines import parse_baselines
    from arforcing.commands._eval_plan import apply_protocol_to_args, context_update_of, set_threads
    from arforcing.evaluation.protocols import ProtocolPredictor
    from arforcing.evaluation.visual import VisualEvalConfig, run_visual_eval
    from arforcing.evaluation.world_model import CheckpointPredictor, load_world_model
    from arforcing.metrics import MetricWeights, parse_metric_names

    set_threads(args.threads)
    protocol = apply_protocol_to_args(args, "visual")
    print(protocol.describe())
    metrics = parse_metric_names(args.metrics)  # cheap checks first: nothing is loaded yet
    baselines = parse_baselines(args.baselines)
    steps = int(args.steps) if args.steps.isdigit() else args.steps
    cfg = VisualEvalConfig(
        root=args.data, dataset=args.dataset, mode=args.mode, fps=args.fps, horizons=args.horizons,
        goals_per_obs=args.goals_per_obs, metrics=metrics, baselines=baselines, sampler=args.sampler, steps=steps,
        seed=args.seed, batch_size=args.batch_size, split=args.split, splits_dir=args.splits, index=args.index,
        index_stride=args.index_stride, max_samples=args.max_samples, actions=args.actions, n_boot=args.n_boot,
        save_images=args.save_images, video_samples=args.video_samples, strict_metrics=args.strict_metrics,
        mean_frame_from=tuple(d.strip() for d in args.mean_frame_from.split(",") if d.strip()),
        world_metrics=args.world_metrics, action_response=not args.no_action_response,
        weights=MetricWeights(args.alexnet_weights, args.inception_weights, args.dreamsim_cache))
    from arforcing.utils.artifacts import locate

    args.checkpoint = str(locate(args.checkpoint))  # a hub id `user/repo`: its cached snapshot
    from arforcing.training.memory import check_sampling_memory

    predicted = int(max(args.horizons) * (args.fps or 4)) if args.mode == "rollout" else 1
    check_sampling_memory(args.checkpoint, args.batch_size, predicted, args.device, "--batch-size")
    wm = load_world_model(args.checkpoint, which=args.which, device=args.device, tokenizer=args.tokenizer,
                          tokenizer_path=args.tokenizer_path, image_size=args.image_size)
    if args.compile:
        from arforcing.rollout import compile_for_sampling

        wm.model = compile_for_sampling(wm.model)
    predictor = CheckpointPredictor(wm, sampler=args.sampler, steps=steps, update=context_update_of(args),
                                    checkpoint=args.checkpoint, device=args.device, clip_denoised=args.clip_denoised)
    predictor = ProtocolPredictor(predictor, protocol)
    result = run_visual_eval(predictor, cfg, args.out, command=_command_of(args), progress=not args.no_progress,
                             device=args.device)
    _print_summary(result)
    return 0


def _command_of(args: argparse.Namespace) -> str:
    """The full command line, every option spelled out (defaults included), to reproduce the run."""
    skip = {"func", "command", "eval_command", "no_progress", "protocol"}  # its settings are spelled out
    parts = ["arforcing", "eval", "visual"]
    for key, value in vars(args).items():
        if key in skip or value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            parts.append(flag)
        else:
            parts += [flag, ",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else str(value)]
    return " ".join(shlex.quote(p) for p in parts)


def _print_summary(result: dict) -> None:
    horizons = result["horizons_s"]
    print(f"{result['dataset']} {result['mode_name']}: {result['n_observations']} observations")
    for metric, info in result["metrics"].items():
        if info["status"] != "ok":
            print(f"  {metric}: SKIPPED ({info['reason']})")
            continue
        for name, model in result["models"].items():
            rows = model["results"].get(metric, {}).get("per_horizon", [])
            if not rows:  # e.g. the IDM floor, which only the model stream carries
                continue
            cells = " ".join(f"{h:g}s={r['mean']:.4g}" if r["mean"] is not None else f"{h:g}s=absent"
                             for h, r in zip(horizons, rows))
            print(f"  {metric:8s} {name:11s} {cells}")
    for path in result["examples"]:
        print(f"  example: {path}")


def run_compare(args: argparse.Namespace) -> int:
    from arforcing.evaluation.visual_results import compare_results
    from arforcing.utils.io import atomic_write_json

    loaded = []
    for path in (args.a, args.b):
        try:
            with open(path, encoding="utf-8") as f:
                loaded.append(json.load(f))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
    result = compare_results(*loaded, seed=args.seed, n_boot=args.n_boot)
    result["a_file"], result["b_file"] = args.a, args.b
    atomic_write_json(args.out, result)
    for metric, rows in result["a_minus_b"].items():
        cells = " ".join(f"{r['horizon_s']:g}s={r['mean']:+.4g}[{r['ci_low']:+.3g},{r['ci_high']:+.3g}]" for r in rows)
        print(f"{metric:8s} A-B {cells}")
    print(f"wrote {args.out} ({result['n_common']} common observations)")
    return 0
