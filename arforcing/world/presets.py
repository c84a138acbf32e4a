"""Environments of the embedded world (named like datasets) and generation presets.

An environment fixes a layout style, a texture set, the lighting, the camera height and the
robot's motion (step length per 4 fps frame, which becomes the dataset's
`metric_waypoint_spacing`, turn rates and noise). `world_heldout` is a separate family (its own
texture set and lighting, layout style mixed from the others) that must never be used for
training: it plays Go Stanford's role in NWM, zero-shot evaluation.

Motion is tuned so that at 32-64 px consecutive frames differ visibly but predictably: a step
of 0.22-0.32 m with walls 1-4 m away zooms the view by 5-25 % per frame, and turn rates up to
0.22 rad/frame shift the image by at most ~1/7 of its width (90 degree field of view).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from arforcing.world.layout import LayoutConfig
from arforcing.world.render import Lighting


@dataclass(frozen=True)
class MotionConfig:
    """The driver's behaviour (see `drive.py`). Lengths in metres, angles in radians per frame."""

    step: float = 0.25  # nominal forward motion per frame = metric_waypoint_spacing
    speed_noise: float = 0.08  # std of the AR(1) speed factor around 1
    max_turn: float = 0.2  # turn-rate limit per frame
    turn_accel: float = 0.06  # limit on the change of turn rate per frame (smooth turns)
    turn_noise: float = 0.015  # std of the turn-rate noise per frame
    lookahead: float = 1.4  # pure-pursuit lookahead distance
    radius: float = 0.25  # robot radius: the trajectory keeps this clearance from walls
    revisit: float = 0.35  # probability that the next goal is a place visited before (loops)
    goal_range: tuple[float, float] = (6.0, 16.0)  # geodesic distance of the next goal

    def __post_init__(self) -> None:
        if not (0 < self.step <= 1.5 and 0 < self.max_turn <= 0.8 and 0 < self.radius < 0.5):
            raise ValueError(f"implausible MotionConfig {self}")


@dataclass(frozen=True)
class EnvSpec:
    """One environment of the world: what it looks like and how the robot drives in it."""

    name: str
    layout: LayoutConfig
    texture_set: str
    lighting: Lighting
    motion: MotionConfig
    n_layouts: int = 4  # distinct maps ("buildings") the trajectories are spread over
    eye_height: float = 0.45
    wall_height: float = 1.0
    heldout: bool = False
    description: str = ""

    @property
    def spacing(self) -> float:
        """The dataset's metric_waypoint_spacing: the nominal step length."""
        return self.motion.step

    def scaled(self, step_scale: float = 1.0, turn_scale: float = 1.0) -> "EnvSpec":
        """This environment with longer/shorter steps and faster/slower turns (world knobs for
        learnability experiments; the spacing scales with the step)."""
        if step_scale == 1.0 and turn_scale == 1.0:
            return self
        if not (0.2 <= step_scale <= 4.0 and 0.2 <= turn_scale <= 3.0):
            raise ValueError(f"step_scale must be in [0.2, 4] and turn_scale in [0.2, 3], got {step_scale}, {turn_scale}")
        m = self.motion
        motion = replace(m, step=round(m.step * step_scale, 6), max_turn=m.max_turn * turn_scale,
                         turn_accel=m.turn_accel * turn_scale, turn_noise=m.turn_noise * turn_scale)
        return replace(self, motion=motion)


ENVIRONMENTS: dict[str, EnvSpec] = {
    e.name: e
    for e in (
        EnvSpec(
            "world_office",
            LayoutConfig("rooms", 26, 26, corridor=2, loops=0.4, zone=5),
            "office",
            Lighting(fog_color=(0.78, 0.78, 0.76), fog_distance=10.0, brightness=1.0, side_contrast=0.2),
            MotionConfig(step=0.25, max_turn=0.2),
            description="offices: rooms joined by corridors, pastel panels, carpet tiles, ceiling lamps",
        ),
        EnvSpec(
            "world_warehouse",
            LayoutConfig("aisles", 28, 24, corridor=2, loops=0.5, zone=7),
            "warehouse",
            Lighting(fog_color=(0.2, 0.2, 0.22), fog_distance=8.0, brightness=0.95, side_contrast=0.25),
            MotionConfig(step=0.32, max_turn=0.16, lookahead=1.7),
            eye_height=0.5,
            wall_height=1.4,
            description="warehouse: shelf aisles in a dim hall, concrete floor",
        ),
        EnvSpec(
            "world_garden",
            LayoutConfig("maze", 25, 25, corridor=2, loops=0.35, zone=8),
            "garden",
            Lighting(fog_color=(0.75, 0.82, 0.9), fog_distance=12.0, brightness=1.0, side_contrast=0.15),
            MotionConfig(step=0.28, max_turn=0.22),
            description="hedge garden: a braided hedge maze under the sky, grass",
        ),
        EnvSpec(
            "world_heldout",
            LayoutConfig("maze", 26, 26, corridor=3, loops=0.45, zone=4),
            "catacomb",
            Lighting(fog_color=(0.16, 0.12, 0.1), fog_distance=7.0, brightness=1.05, side_contrast=0.22),
            MotionConfig(step=0.22, max_turn=0.18),
            n_layouts=3,
            eye_height=0.4,
            heldout=True,
            description="HELD OUT (never train on it): catacombs with wide passages, brick and stone, warm torchlight",
        ),
    )
}
TRAIN_ENVS = tuple(n for n, e in ENVIRONMENTS.items() if not e.heldout)
HELDOUT_ENVS = tuple(n for n, e in ENVIRONMENTS.items() if e.heldout)


def get_env(name: str) -> EnvSpec:
    if name not in ENVIRONMENTS:
        raise ValueError(f"unknown world environment {name!r}; expected one of {', '.join(ENVIRONMENTS)}")
    return ENVIRONMENTS[name]


@dataclass(frozen=True)
class Preset:
    """Sizes of one generation run. `size` is the frame height; frames are 4:3 (see generate.py)."""

    name: str
    envs: tuple[str, ...]
    trajectories: int  # per training environment
    heldout_trajectories: int  # per held-out environment (all of them are test data)
    frames: int  # per trajectory
    size: int
    test_fraction: float = 0.2
    eval_horizon: int = 16  # frames the time/rollout indices guarantee after curr_time
    nav_horizon: int = 8  # goal offset of navigation_eval entries
    eval_stride: int = 8  # spacing of curr_time between eval entries of one trajectory


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        # Tests: a train environment plus the held-out one, a few seconds.
        Preset("smoke", ("world_office", "world_heldout"), 6, 4, 40, 48, test_fraction=0.34,
               eval_horizon=16, nav_horizon=8, eval_stride=8),
        # CPU demo: 3 training environments + held-out, 64x48 frames (the demo trains at 32 px).
        Preset("quick", TRAIN_ENVS + HELDOUT_ENVS, 160, 40, 100, 48, eval_horizon=32, nav_horizon=8, eval_stride=16),
        # Longer CPU runs / a first GPU run: more and longer trajectories, 128x96 frames.
        Preset("full", TRAIN_ENVS + HELDOUT_ENVS, 500, 100, 160, 96, eval_horizon=64, nav_horizon=16, eval_stride=16),
    )
}


def get_preset(name: str, **overrides) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown world preset {name!r}; expected one of {', '.join(PRESETS)}")
    given = {k: v for k, v in overrides.items() if v is not None}
    return replace(PRESETS[name], **given)
