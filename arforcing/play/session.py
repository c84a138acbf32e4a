"""The state machine behind `arforcing play`: a world model imagining next to the true view.

A session starts at a recorded frame t of a trajectory: the context is the recorded frames
t-K+1..t (as in the visual evaluation) and the true view is `truth` (the simulator or the
recording, `arforcing.play.truth`). Every step takes one action in the dataset's units
(dx, dy in spacing units -- one unit is the dataset's average 4 fps step -- and dyaw in radians),
normalises it as the data layer does, and

    true view   truth.step(action)                   the simulator (or the next recorded frame)
    imagined    predictor.rollout(context, action)   one autoregressive step, rel_t = stride / 128
    context     drop the oldest frame, append the imagined one (the model's own predictions)

so after the start the model sees only what it imagined. `resync` puts the last K true frames back
into the context (the horizon starts again at 0); `reset` returns to the start frame.

The readout after each step: the horizon (steps since the last sync, and seconds at the rollout
rate), the PSNR of the imagined frame against the true view, and, with world metrics, the
inverse-dynamics action error of the imagined pair (previous imagined frame, imagined frame)
against the commanded action (`WorldMetrics.action_error`, the evaluation's `idm_action_error`).
Randomness: step k after a start draws its noise from a generator seeded by (seed, trajectory,
start frame, k), so the same keys from the same start give the same frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from arforcing.data.actions import normalize_xy, relative_time, unnormalize_xy
from arforcing.data.format import Trajectory
from arforcing.data.images import load_frames
from arforcing.data.registry import DatasetSpec
from arforcing.evaluation.planning_data import seed_for
from arforcing.metrics.pixel import psnr
from arforcing.play.truth import RecordingTruth, SimulatorTruth, recorded_pose

DEFAULT_TURN_RAD = 0.2  # the embedded world's turn-rate limit per 4 fps frame (MotionConfig.max_turn)


def key_actions(turn: float) -> dict[str, tuple[float, float, float]]:
    """Named one-step commands in dataset units (dx, dy spacing units; dyaw radians, left positive)."""
    return {"forward": (1.0, 0.0, 0.0), "back": (-1.0, 0.0, 0.0), "left": (0.0, 0.0, turn),
            "right": (0.0, 0.0, -turn), "forward_left": (1.0, 0.0, turn), "forward_right": (1.0, 0.0, -turn),
            "stay": (0.0, 0.0, 0.0)}


def compose(pose: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """pose [x, y, yaw] moved by motion [dx, dy, dyaw] (metres, radians) given in the pose's frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([pose[0] + c * motion[0] - s * motion[1], pose[1] + s * motion[0] + c * motion[1],
                     pose[2] + motion[2]])


@dataclass
class StepReadout:
    horizon_steps: int = 0
    psnr: float | None = None
    idm_error: float | None = None
    collided: bool = False


@dataclass
class _State:
    traj: str
    start: int
    context: torch.Tensor  # (K, 3, S, S) what the model conditions on next
    true_frames: list[torch.Tensor]  # every true view since the start, the start context first
    true_path: list[np.ndarray]  # true poses since the start frame
    commanded_path: list[np.ndarray]  # the start pose moved by each commanded action (no walls)
    imagined: torch.Tensor  # the last imagined frame (the last context frame right after a sync)
    steps: int = 0  # steps since the start
    readout: StepReadout = field(default_factory=StepReadout)
    plan: dict | None = None
    plan_actions: list[np.ndarray] = field(default_factory=list)  # planned steps not driven yet


class PlaySession:
    """See the module docstring. `predictor` is the visual evaluation's `Predictor`
    (`CheckpointPredictor` for a checkpoint); `world_for(traj)` gives the simulator a trajectory was
    recorded in (None: a dataset without one); `idm` a `WorldMetrics`; `planner` a `GoalPlanner`."""

    def __init__(self, predictor, spec: DatasetSpec, trajs: dict[str, Trajectory], *,
                 world_for: Callable[[str], object] | None = None, rollout_fps: int = 4, seed: int = 0,
                 idm=None, planner=None, turn: float = DEFAULT_TURN_RAD):
        if not trajs:
            raise ValueError(f"dataset {spec.name!r}: no trajectories to play")
        fps = int(round(spec.fps))
        if rollout_fps < 1 or fps % rollout_fps:
            raise ValueError(f"rollout fps {rollout_fps} must divide the dataset fps {spec.fps:g}")
        self.stride = fps // rollout_fps
        self.p, self.spec, self.trajs, self.rollout_fps, self.seed = predictor, spec, trajs, rollout_fps, seed
        self.k, self.size = predictor.context_size, predictor.image_size
        self.has_simulator = world_for is not None and self.stride == 1  # the simulator steps one frame
        self.world_for, self.idm, self.planner = world_for, idm, planner
        self.keys = key_actions(turn)
        self._rel_t = torch.tensor(relative_time(self.stride), dtype=torch.float32).reshape(1)
        self.truth: RecordingTruth | None = None
        self.s: _State | None = None

    # ------------------------------------------------------------------ starting points
    def start_frames(self, traj: str) -> tuple[int, int]:
        """First and last start frame of `traj`: a full context before, one step after."""
        t = self._traj(traj)
        return (self.k - 1) * self.stride, t.n_frames - 1 - self.stride

    def _traj(self, name: str) -> Trajectory:
        if name not in self.trajs:
            raise ValueError(f"no trajectory {name!r} in dataset {self.spec.name!r}; has {sorted(self.trajs)[:8]}"
                             + (" ..." if len(self.trajs) > 8 else ""))
        return self.trajs[name]

    def start(self, traj: str | None = None, frame: int | None = None, rng: np.random.Generator | None = None) -> dict:
        """Start at `frame` of `traj` (random where not given: from `rng`)."""
        rng = rng or np.random.default_rng()
        name = traj if traj is not None else sorted(self.trajs)[int(rng.integers(len(self.trajs)))]
        t = self._traj(name)
        lo, hi = self.start_frames(name)
        if hi < lo:
            raise ValueError(f"trajectory {name!r} has {t.n_frames} frames: too short for a context of {self.k} "
                             f"frames and one step")
        frame = int(rng.integers(lo, hi + 1)) if frame is None else int(frame)
        if not lo <= frame <= hi:
            raise ValueError(f"start frame {frame} of trajectory {name!r}: expected {lo}..{hi} (a context of {self.k} "
                             f"frames before it, one step after)")
        self.truth = (SimulatorTruth(t, self.spec, self.size, self.world_for(name)) if self.has_simulator
                      else RecordingTruth(t, self.spec, self.size, self.stride))
        _, pose = self.truth.start(frame)
        context = load_frames([t.frame_path(frame - (self.k - 1 - i) * self.stride) for i in range(self.k)], self.size)
        self.s = _State(name, frame, context.clone(), list(context), [pose], [pose], context[-1])
        return self.state()

    def reset(self) -> dict:
        s = self._require()
        return self.start(s.traj, s.start)

    def resync(self) -> dict:
        """Feed the last K true frames back as the context; the horizon starts again."""
        s = self._require()
        s.context = torch.stack(s.true_frames[-self.k:])
        s.imagined = s.context[-1]
        s.readout = StepReadout()
        return self.state()

    def _require(self) -> _State:
        if self.s is None:
            raise ValueError("no session started: start one first")
        return self.s

    # ------------------------------------------------------------------ stepping
    def normalized(self, action) -> np.ndarray:
        """[dx, dy, dyaw] in dataset units -> the model's normalised action."""
        a = np.asarray(action, np.float64).reshape(3)
        return np.array([*normalize_xy(a[:2], self.spec.action_min, self.spec.action_max), a[2]])

    def command(self, key: str) -> np.ndarray:
        if key not in self.keys:
            raise ValueError(f"unknown command {key!r}; expected one of {', '.join(self.keys)}")
        return np.asarray(self.keys[key], np.float64)

    def step(self, action=None, *, key: str | None = None) -> dict:
        """One step: `action` [dx, dy, dyaw] in dataset units, or a named `key` (see `key_actions`).
        A recording plays its next recorded action whatever is commanded."""
        s = self._require()
        if self.has_simulator:
            y = self.normalized(self.command(key) if key is not None else action)
        else:
            y = self.truth.next_action()
        self._advance(y)
        return self.state()

    def _advance(self, y: np.ndarray) -> None:
        s = self.s
        true, pose, collided = self.truth.step(y)
        gen = torch.Generator().manual_seed(seed_for(self.seed, "play", s.traj, s.start, s.steps))
        actions = torch.as_tensor(y, dtype=torch.float32).reshape(1, 1, 3)
        with torch.no_grad():
            imagined = self.p.rollout(s.context[None], actions, self._rel_t, [gen])[0, 0].float().cpu()
        prev = s.imagined
        s.context = torch.cat([s.context[1:], imagined[None]])
        s.imagined = imagined
        s.true_frames.append(true)
        s.true_path.append(pose)
        motion = np.array([*unnormalize_xy(y[:2], self.spec.action_min, self.spec.action_max) * self.spacing, y[2]])
        s.commanded_path.append(compose(s.commanded_path[-1], motion))
        s.steps += 1
        r = s.readout
        r.horizon_steps += 1
        r.collided = collided
        r.psnr = float(psnr(imagined[None], true[None])[0])
        if self.idm is not None:
            r.idm_error = float(self.idm.action_error(prev[None], imagined[None], y[None], self.spec)[0])

    @property
    def spacing(self) -> float:
        return self.spec.metric_waypoint_spacing

    # ------------------------------------------------------------------ planning
    def plan(self, *, frame: int | None = None, point=None) -> dict:
        """Plan one decision towards recorded frame `frame` of the trajectory or, with a simulator,
        towards the view at map `point` [x, y] (metres) facing away from the robot."""
        s = self._require()
        if self.planner is None:
            raise ValueError("planning is not available in this session (no planning model)")
        if (frame is None) == (point is None):
            raise ValueError("plan: give exactly one goal, a frame index or a map point")
        here = s.true_path[-1]
        if frame is not None:
            t = self.trajs[s.traj]
            if not 0 <= int(frame) < t.n_frames:
                raise ValueError(f"goal frame {frame}: trajectory {s.traj!r} has frames 0..{t.n_frames - 1}")
            goal_pose, goal = recorded_pose(t, int(frame)), self.truth.goal_image(int(frame))
            label = f"frame {int(frame)}"
        else:
            if not self.has_simulator:
                raise ValueError("a map goal needs a simulator to render the view there; pick a goal frame instead")
            x, y = (float(v) for v in point)
            goal_pose = np.array([x, y, math.atan2(y - here[1], x - here[0])])
            if not self.truth.is_free(goal_pose):
                raise ValueError(f"map point ({x:.2f}, {y:.2f}) m is inside or too close to a wall")
            goal, label = self.truth.render(goal_pose), f"point ({x:.2f}, {y:.2f}) m"
        gen = torch.Generator().manual_seed(seed_for(self.seed, "plan", s.traj, s.start, s.steps))
        path = self.planner.plan(torch.stack(s.true_frames[-self.k:]), goal, gen)
        # the planned poses are in the robot's frame at planning time, x/y in spacing units
        world = [compose(here, np.array([p[0] * self.spacing, p[1] * self.spacing, yaw]))
                 for p, yaw in zip(path.positions, path.yaw)]
        s.plan = {"goal": label, "goal_pose": goal_pose.tolist(), "goal_image": goal, "best_cost": path.cost, "origin": here[:2].tolist(),
                  "path": [w[:2].tolist() for w in world], "frames": path.frames, **self.planner.describe()}
        s.plan_actions = list(path.actions)
        return self.state()

    def drive_plan(self, steps: int | None = None) -> dict:
        """Drive the planned actions not driven yet (all, or the next `steps`), each one step."""
        s = self._require()
        if not s.plan_actions:
            raise ValueError("no plan to drive: plan to a goal first")
        for _ in range(len(s.plan_actions) if steps is None else min(int(steps), len(s.plan_actions))):
            y = s.plan_actions.pop(0)
            if not self.has_simulator:  # a recording only plays its own actions
                y = self.truth.next_action()
            self._advance(np.asarray(y, np.float64))
        return self.state()

    # ------------------------------------------------------------------ what the page shows
    def state(self) -> dict:
        """Everything a view needs, images as (3, S, S) tensors in [-1, 1] (`server` encodes them)."""
        s = self._require()
        r = s.readout
        t = self.trajs[s.traj]
        return {
            "dataset": self.spec.name, "mode": "simulator" if self.has_simulator else "recording",
            "traj": s.traj, "start": s.start, "start_range": list(self.start_frames(s.traj)), "n_frames": t.n_frames,
            "frame": getattr(self.truth, "index", None) if not self.has_simulator else None,
            "steps": s.steps, "horizon_steps": r.horizon_steps, "horizon_s": r.horizon_steps / self.rollout_fps,
            "psnr": r.psnr, "idm_error": r.idm_error, "idm_available": self.idm is not None,
            "collided": r.collided, "steps_left": None if self.has_simulator else self.truth.steps_left(),
            "pose": s.true_path[-1].tolist(),
            "true_path": [p[:2].tolist() for p in s.true_path],
            "commanded_path": [p[:2].tolist() for p in s.commanded_path],
            "recorded_path": t.position.tolist(),
            "images": {"true": s.true_frames[-1], "imagined": s.imagined},
            "plan": None if s.plan is None else {**s.plan, "remaining": len(s.plan_actions)},
        }
