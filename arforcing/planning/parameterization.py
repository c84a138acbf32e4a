"""Action-sequence parameterisations searched by the planner.

A parameterisation maps a flat decision vector z (B, D) -- what CEM samples -- to
  * `actions(z) -> (B, N, 3)`: the per-step conditioning fed to the world model's rollout, and
  * `poses(z) -> positions (B, N, 2), yaw (B, N)`: the N future poses the plan implies, in the
    frame of the robot at planning time, positions in spacing units (what ATE/RPE compare).

Two are provided:

`NWMParameterization` (D = 3) reproduces NWM's planner (tests/fixtures/REFERENCE_README.md
section 4, `plan.*`; computed by `arforcing.data.actions.nwm_plan_deltas`): z = (x, y, yaw) where
(x, y) is one min-max normalised per-step displacement repeated for all N steps and yaw is a turn
in units of pi applied on the last step.
The per-step yaw conditioning is the heading change of the unnormalised displacement (non-zero on
the first step only) plus z_yaw * pi on the last step; the implied positions are the cumulative sum
of the unnormalised displacements in the start frame (NWM's `get_action_torch`), the final yaw the
sum of the yaw deltas. NWM multiplies the last-step yaw by pi a second time in its final rollout
(its CEM refits the mean to the already-scaled radians); here the CEM distribution lives in z
space, so pi is applied exactly once, in candidates and in the final plan alike.

`PerStepParameterization` (D = 3N) searches N free per-step actions in the training convention
of `arforcing.data.actions.step_actions`: action k = pose k in the frame of pose k-1, xy divided
by the spacing and min-max normalised, yaw the heading change in radians. Its poses are the SE(2)
composition of the steps.

External proposals (`load_proposals`, `proposal_actions`) are plans given as explicit poses, e.g.
NoMaD samples to be ranked by the world model; they are converted to per-step actions in the same
training convention.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from arforcing.data.actions import normalize_xy, nwm_plan_deltas, step_actions, unnormalize_xy
from arforcing.data.registry import ACTION_MAX, ACTION_MIN, DatasetSpec

# NWM's per-dataset CEM initialisation (config/data_hyperparams_plan.yaml in NWM): mean and std of
# the 3-D sample (normalised per-step x, y; last-step yaw / pi). HuRoN is stored as "sacson".
NWM_PLAN_PRIORS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "recon": ((-0.1, 0.0, 0.0), (0.02, 0.1, 0.1)),
    "tartan_drive": ((0.5, 0.0, 0.0), (0.07, 0.1, 0.1)),
    "scand": ((-0.25, 0.0, 0.0), (0.04, 0.1, 0.1)),
    "sacson": ((-0.33, 0.0, 0.0), (0.03, 0.1, 0.1)),
}


@dataclass(frozen=True)
class PlanPrior:
    """Initial CEM distribution in NWM's 3-D sample space (x, y normalised per step; yaw / pi)."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    source: str = "nwm"

    def __post_init__(self) -> None:
        if len(self.mean) != 3 or len(self.std) != 3:
            raise ValueError(f"plan prior needs 3 means and 3 stds, got {self.mean} / {self.std}")
        if any(not (s >= 0 and math.isfinite(s)) for s in self.std):
            raise ValueError(f"plan prior std must be finite and >= 0, got {self.std}")


def plan_prior(dataset: str, spec: DatasetSpec | None = None) -> PlanPrior:
    """NWM's prior for the four datasets it tuned; otherwise one spacing unit forward per step.

    One spacing unit per frame is the average step of every dataset by construction of the
    spacing normalisation, so it is the natural default for new datasets (e.g. the embedded world).
    The fallback std (0.04 normalised in x, 0.1 in y and yaw) is the middle of NWM's values.
    """
    if dataset in NWM_PLAN_PRIORS:
        mean, std = NWM_PLAN_PRIORS[dataset]
        return PlanPrior(mean, std, source=f"nwm:{dataset}")
    action_min, action_max = _bounds(spec)
    x_unit, y_zero = (float(v) for v in normalize_xy([1.0, 0.0], action_min, action_max))
    return PlanPrior((x_unit, y_zero, 0.0), (0.04, 0.1, 0.1), source="default:unit-step-forward")


def _bounds(spec: DatasetSpec | None) -> tuple[tuple[float, float], tuple[float, float]]:
    return (spec.action_min, spec.action_max) if spec is not None else (ACTION_MIN, ACTION_MAX)


def integrate_steps(steps_xy: torch.Tensor, steps_yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Compose SE(2) steps given in the previous pose's frame.

    steps_xy (B, N, 2) spacing units, steps_yaw (B, N) radians -> positions (B, N, 2), yaw (B, N)
    in the start frame (yaw not wrapped, so a total turn stays readable).
    """
    positions, yaws = [], []
    pos = torch.zeros_like(steps_xy[:, 0])
    yaw = torch.zeros_like(steps_yaw[:, 0])
    for k in range(steps_xy.shape[1]):
        c, s = torch.cos(yaw), torch.sin(yaw)
        dx, dy = steps_xy[:, k, 0], steps_xy[:, k, 1]
        pos = pos + torch.stack((c * dx - s * dy, s * dx + c * dy), dim=-1)
        yaw = yaw + steps_yaw[:, k]
        positions.append(pos)
        yaws.append(yaw)
    return torch.stack(positions, 1), torch.stack(yaws, 1)


def compose_poses(
    base_pos: torch.Tensor, base_yaw: torch.Tensor, local_pos: torch.Tensor, local_yaw: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Express poses given in the frame of `base` in base's parent frame.

    base_pos (B, 2), base_yaw (B,), local_pos (B, N, 2), local_yaw (B, N) -> (B, N, 2), (B, N).
    """
    c, s = torch.cos(base_yaw)[:, None], torch.sin(base_yaw)[:, None]
    x, y = local_pos[..., 0], local_pos[..., 1]
    pos = base_pos[:, None] + torch.stack((c * x - s * y, s * x + c * y), dim=-1)
    return pos, base_yaw[:, None] + local_yaw


class Parameterization(ABC):
    """Decision vector z (B, D) <-> per-step model actions and implied poses (see module doc)."""

    name: str

    def __init__(self, horizon: int, spec: DatasetSpec | None = None) -> None:
        if horizon < 1:
            raise ValueError(f"planning horizon must be >= 1 step, got {horizon}")
        self.horizon = int(horizon)
        self.spec = spec  # action_min / action_max of the min-max map (NWM's defaults if None)
        self.action_min, self.action_max = _bounds(spec)

    @property
    @abstractmethod
    def dim(self) -> int:
        """Size D of the decision vector."""

    @abstractmethod
    def initial(self, prior: PlanPrior) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial CEM mean and std, each (D,) float32."""

    @abstractmethod
    def actions(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, D) -> per-step rollout conditioning (B, N, 3)."""

    @abstractmethod
    def poses(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z (B, D) -> positions (B, N, 2) in spacing units and yaw (B, N), start frame."""

    def _check(self, z: torch.Tensor) -> None:
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"{self.name}: decision vectors must be (B, {self.dim}), got {tuple(z.shape)}")


class NWMParameterization(Parameterization):
    """NWM's 3-D straight-line plan: constant per-step displacement, turn on the last step."""

    name = "nwm"

    @property
    def dim(self) -> int:
        return 3

    def initial(self, prior: PlanPrior) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor(prior.mean, dtype=torch.float32), torch.tensor(prior.std, dtype=torch.float32)

    def actions(self, z: torch.Tensor) -> torch.Tensor:
        self._check(z)
        return nwm_plan_deltas(z, self.horizon, self.spec)[0]  # pi applied once (see module doc)

    def poses(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check(z)
        deltas, positions, _ = nwm_plan_deltas(z, self.horizon, self.spec)
        return positions, deltas[..., 2].cumsum(dim=1)


class PerStepParameterization(Parameterization):
    """N free per-step actions (normalised xy of pose k in frame k-1, yaw change in radians)."""

    name = "per_step"

    @property
    def dim(self) -> int:
        return 3 * self.horizon

    def initial(self, prior: PlanPrior) -> tuple[torch.Tensor, torch.Tensor]:
        # Same per-step speed prior as NWM's; the total turn spread sqrt(N) * s matches NWM's single
        # last-step turn of std prior.std[2] * pi.
        yaw_std = prior.std[2] * math.pi / math.sqrt(self.horizon)
        mean = torch.tensor([prior.mean[0], prior.mean[1], 0.0], dtype=torch.float32).repeat(self.horizon)
        std = torch.tensor([prior.std[0], prior.std[1], yaw_std], dtype=torch.float32).repeat(self.horizon)
        return mean, std

    def actions(self, z: torch.Tensor) -> torch.Tensor:
        self._check(z)
        return z.reshape(z.shape[0], self.horizon, 3)

    def poses(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.actions(z)
        steps_xy = unnormalize_xy(a[..., :2], self.action_min, self.action_max)
        return integrate_steps(steps_xy, a[..., 2])


PARAMETERIZATIONS = {"nwm": NWMParameterization, "per_step": PerStepParameterization}


def get_parameterization(name: str, horizon: int, spec: DatasetSpec | None = None) -> Parameterization:
    """Build a parameterisation by name (`nwm` or `per_step`)."""
    if name not in PARAMETERIZATIONS:
        raise ValueError(f"unknown parameterisation {name!r}; expected one of {sorted(PARAMETERIZATIONS)}")
    return PARAMETERIZATIONS[name](horizon, spec)


# ----------------------------------------------------------------------------- external proposals
PROPOSALS_FORMAT = "arforcing-plan-proposals"


@dataclass
class Proposals:
    """Candidate trajectories for P samples (trajectory `trajs[i]`, context ending at frame
    `currs[i]`): positions (P, M, N, 2) spacing units and yaw (P, M, N) radians, in the robot frame
    at `curr` (x forward, y left), poses of frames curr+1..curr+N."""

    trajs: list[str]
    currs: list[int]
    positions: np.ndarray
    yaw: np.ndarray
    yaw_given: bool


def _heading_yaw(positions: np.ndarray) -> np.ndarray:
    """Yaw of each pose = heading of the segment that reaches it (kept through zero-length steps)."""
    prev = np.concatenate([np.zeros_like(positions[..., :1, :]), positions[..., :-1, :]], axis=-2)
    d = positions - prev
    yaw = np.arctan2(d[..., 1], d[..., 0])
    still = np.hypot(d[..., 0], d[..., 1]) < 1e-9
    for k in range(yaw.shape[-1]):
        before = yaw[..., k - 1] if k else np.zeros_like(yaw[..., 0])
        yaw[..., k] = np.where(still[..., k], before, yaw[..., k])
    return yaw


def load_proposals(path: str | Path, dataset: str | None = None) -> Proposals:
    """Read candidate trajectories from JSON or NPZ.

    JSON: {"format": "arforcing-plan-proposals", "version": 1, "dataset": NAME (optional),
           "samples": [{"traj": NAME, "curr": T, "positions": [[[x, y] x N] x M], "yaw": [[.. N] x M]}]}
    NPZ:  traj (P,) str, curr (P,) int, positions (P, M, N, 2), optional yaw (P, M, N).
    `yaw` is optional; without it each pose faces along the segment that reaches it. Every sample
    must have the same M and N.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: proposals file does not exist")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("traj", "curr", "positions") if k not in z]
            if missing:
                raise ValueError(f"{path}: missing array(s) {missing}; expected traj, curr, positions[, yaw]")
            trajs, currs = [str(t) for t in z["traj"]], [int(c) for c in z["curr"]]
            pos = np.asarray(z["positions"], dtype=np.float64)
            yaw = np.asarray(z["yaw"], dtype=np.float64) if "yaw" in z else None
    else:
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
        if not isinstance(doc, dict) or doc.get("format") != PROPOSALS_FORMAT or doc.get("version") != 1:
            raise ValueError(f"{path}: expected {{'format': {PROPOSALS_FORMAT!r}, 'version': 1, 'samples': [...]}}")
        if dataset is not None and doc.get("dataset", dataset) != dataset:
            raise ValueError(f"{path}: proposals are for dataset {doc['dataset']!r}, evaluating {dataset!r}")
        samples = doc.get("samples")
        if not isinstance(samples, list) or not samples:
            raise ValueError(f"{path}: 'samples' must be a non-empty list")
        try:
            trajs = [str(s["traj"]) for s in samples]
            currs = [int(s["curr"]) for s in samples]
            pos = np.asarray([s["positions"] for s in samples], dtype=np.float64)
            has_yaw = ["yaw" in s for s in samples]
            if any(has_yaw) and not all(has_yaw):
                raise ValueError("give 'yaw' for every sample or for none")
            yaw = np.asarray([s["yaw"] for s in samples], dtype=np.float64) if all(has_yaw) else None
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: bad sample ({err}); each needs traj, curr, positions (M, N, 2) "
                             "with the same M, N") from err
    if pos.ndim != 4 or pos.shape[-1] != 2 or pos.shape[0] != len(trajs) or len(currs) != len(trajs):
        raise ValueError(f"{path}: positions have shape {pos.shape}, expected (P={len(trajs)}, M, N, 2)")
    if yaw is not None and yaw.shape != pos.shape[:3]:
        raise ValueError(f"{path}: yaw has shape {yaw.shape}, expected {pos.shape[:3]}")
    if not np.isfinite(pos).all() or (yaw is not None and not np.isfinite(yaw).all()):
        raise ValueError(f"{path}: proposals contain NaN or inf")
    return Proposals(trajs, currs, pos, yaw if yaw is not None else _heading_yaw(pos), yaw is not None)


def proposal_actions(positions: np.ndarray, yaw: np.ndarray, spec: DatasetSpec) -> np.ndarray:
    """Poses (..., N, 2) / (..., N) in spacing units -> per-step actions (..., N, 3) in the
    training convention (`step_actions`: pose k in the frame of pose k-1, normalised)."""
    flat_p = positions.reshape(-1, *positions.shape[-2:])
    flat_y = yaw.reshape(-1, yaw.shape[-1])
    out = []
    for p, y in zip(flat_p, flat_y):
        p0 = np.concatenate([np.zeros((1, 2)), p])
        y0 = np.concatenate([np.zeros(1), y])
        out.append(step_actions(p0, y0, 1.0, spec))  # already in spacing units: spacing 1
    return np.stack(out).reshape(*positions.shape[:-1], 3)
