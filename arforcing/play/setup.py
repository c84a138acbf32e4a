"""A play session from files: a checkpoint, a dataset root and optional world metrics.

The model loads through the evaluation's one loader (`load_world_model` + `CheckpointPredictor`)
and samples as the demo evaluates it (`PlaySettings` defaults come from a demo profile's `eval`
section: DDIM on the "trailing2" chain with x̂0 clipped). Planning uses the same weights through
the planner's rollout engine (`cem.rollout_predictor`, as `evaluation.planning.planning_model`
builds it) with the profile's CEM budget and cost ("auto": LPIPS where its AlexNet weights are
available, else the latent distance).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from arforcing.planning.cem import CEMConfig


@dataclass(frozen=True)
class PlaySettings:
    sampler: str = "ddim"
    steps: str = "trailing2"
    clip_denoised: bool = True
    rollout_fps: int = 4
    plan_cost: str = "auto"  # auto | lpips | latent
    cem: CEMConfig = CEMConfig(candidates=32, elites=4, repeats=1, iters=1)
    seed: int = 0

    @classmethod
    def from_profile(cls, name: str = "quick", **overrides) -> "PlaySettings":
        """The sampler, chain, clipping, rollout rate and planning budget a demo profile evaluates with."""
        from arforcing.demo.profile_files import get_profile

        e = get_profile(name).eval
        cem = CEMConfig(candidates=e.plan_candidates, elites=e.plan_elites, repeats=e.plan_repeats,
                        iters=e.plan_iters)
        base = dict(sampler=e.sampler, steps=str(e.steps), clip_denoised=e.clip_denoised, rollout_fps=e.rollout_fps,
                    plan_cost=e.plan_cost, cem=cem)
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**base)


def _chain(steps: str) -> int | str:
    """"10" -> 10 (an evenly spaced chain), "trailing2" stays a name (see diffusion.respace)."""
    return int(steps) if str(steps).isdigit() else str(steps)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr)


def load_idm(path, root, image_size: int, stride: int):
    """World metrics for the readout, refused where they do not fit this world or model."""
    from arforcing.metrics.world_metrics import load_world_metrics

    wm = load_world_metrics(path)
    wm.check_world(root)
    if wm.image_size != image_size:
        raise ValueError(f"world metrics {path} were trained at {wm.image_size}px but the model runs at {image_size}px; "
                         f"train them with `arforcing metrics train --image-size {image_size}`")
    if wm.stride != stride:
        raise ValueError(f"world metrics {path}: the IDM was trained on frame pairs {wm.stride} frame(s) apart, but a "
                         f"play step spans {stride}; train it with `--stride {stride}`")
    return wm


def build_planner(wm, predictor, dataset: str, spec, settings: PlaySettings, device, log=_log):
    """A `GoalPlanner` over the loaded world model (no second load of the weights)."""
    import torch

    from arforcing.context import ContextUpdate
    from arforcing.planning.planner import PlanningModel
    from arforcing.evaluation.world_model import clip_applies
    from arforcing.planning.costs import CostUnavailableError, build_cost
    from arforcing.planning.cem import rollout_predictor
    from arforcing.play.planner import GoalPlanner

    predict = rollout_predictor(wm.model, wm.diffusion, sampler=settings.sampler, steps=_chain(settings.steps),
                                update=ContextUpdate(), tokenizer=wm.tokenizer,
                                clip_denoised=clip_applies(wm.tokenizer, settings.clip_denoised))
    m = wm.config.model
    model = PlanningModel(predict, wm.tokenizer, wm.image_size, wm.context_size,
                          (m.in_channels, m.input_size, m.input_size), torch.device(device), predictor.identity())
    name = settings.plan_cost
    decode = lambda z: wm.tokenizer.decode(z, size=wm.image_size)  # noqa: E731
    try:
        cost = build_cost("lpips" if name == "auto" else name, decode=decode, device=device)
    except CostUnavailableError as err:
        if name != "auto":
            raise
        log(f"play: planning with the latent cost ({err})")
        cost = build_cost("latent")
    return GoalPlanner(model, cost, settings.cem, dataset, spec)


def open_session(checkpoint, root, dataset: str, *, split: str = "test", world_metrics=None, device: str = "cpu",
                 settings: PlaySettings = PlaySettings(), log=_log):
    """Load everything and return a `PlaySession` (not started yet)."""
    from arforcing.data.format import DatasetPaths
    from arforcing.data.registry import get_dataset
    from arforcing.evaluation.closed_loop import world_factory_for
    from arforcing.evaluation.planning_data import split_trajectories
    from arforcing.evaluation.world_model import CheckpointPredictor, load_world_model
    from arforcing.play.session import DEFAULT_TURN_RAD, PlaySession

    root = Path(root)
    spec = get_dataset(dataset, root=root)
    trajs = split_trajectories(DatasetPaths(root, dataset), split)
    wm = load_world_model(checkpoint, which="ema", device=device)
    predictor = CheckpointPredictor(wm, sampler=settings.sampler, steps=_chain(settings.steps), checkpoint=checkpoint,
                                    device=device, clip_denoised=settings.clip_denoised)
    stride = int(round(spec.fps)) // settings.rollout_fps
    try:
        world_for = world_factory_for(root, dataset)
    except (FileNotFoundError, ValueError) as err:
        world_for = None
        log(f"play: no simulator, the keys step through the recording ({err})")
    turn = DEFAULT_TURN_RAD
    if world_for is not None:
        turn = float(world_for(next(iter(trajs))).env.motion.max_turn)  # the world's own turn-rate limit
    idm = load_idm(world_metrics, root, wm.image_size, stride) if world_metrics else None
    planner = build_planner(wm, predictor, dataset, spec, settings, device, log)
    return PlaySession(predictor, spec, trajs, world_for=world_for, rollout_fps=settings.rollout_fps,
                       seed=settings.seed, idm=idm, planner=planner, turn=turn)
