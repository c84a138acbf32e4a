"""A navigation policy (GNM, NoMaD) as a planner: `PolicyPlanner`.

It is a `planning.planner.Planner` (the policy alone: GNM regresses its waypoints, NoMaD draws one
sample) and a `planning.planner.Proposer` (NoMaD's samples, for `planning.proposals.RankedProposals`
to rank with a world model: the paper's "NWM + NoMaD xN"). The policy reads the K+1 frames
curr-K..curr at its own size, repeating the oldest frame where fewer exist (GNM takes 6 frames
where the planning index guarantees 4), and the final goal; it plans at most its `len_traj_pred`
steps (the published GNM predicts 5: train ours with len_traj_pred = 8 for the 2 s horizon).
Poses are in the robot frame at the current time, spacing units, as every planner's.

The open-loop and closed-loop evaluations take it like any planner; the policy rows of the paper's
planning table (the policy alone, xN from one ranking of max(N) samples) are `demo.policies`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from arforcing.planning.planner import Plan, PlanningInput
from arforcing.policies import waypoints as wp
from arforcing.policies.checkpoint import load_policy
from arforcing.policies.data import image_to_policy
from arforcing.policies.gnm import imagenet_normalize


class PolicyPlanner:
    """A trained or imported policy (a `policy train` run or policy dir) as a planner and proposer."""

    mode = "policy"
    cost = None

    def __init__(self, path: str | Path, *, which: str = "ema", device: str = "cpu"):
        self.model, self.config, self.directory = load_policy(path, which=which, device=device)
        self.device = torch.device(device)
        self.kind, self.context_size = self.config.kind, self.config.context_size
        weights = self.directory / f"{which}.safetensors"
        weights = weights if weights.is_file() else self.directory / "model.safetensors"
        self.identity = {"name": f"policy:{self.kind}", "checkpoint": str(path), "kind": self.kind, "which": which,
                         "weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
                         "parameters": sum(p.numel() for p in self.model.parameters()),
                         "architecture": self.config.to_dict()}

    def settings(self) -> dict:
        return {"param": "policy", "cost": "none"}

    def check_frames(self, width: int, height: int, source: str) -> None:
        """Any frame size: the policy resizes to its own."""

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, goal: torch.Tensor, n_samples: int, generator: torch.Generator
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, 3(K+1), H, W), goal (B, 3, H, W) in [-1, 1] -> positions (B, M, L, 2), yaw (B, M, L)
        in the current robot frame (spacing units, radians); M = 1 for GNM (deterministic)."""
        obs, goal = imagenet_normalize(obs.to(self.device)), imagenet_normalize(goal.to(self.device))
        if self.kind == "gnm":
            _, way = self.model(obs, goal)
            pos, yaw = wp.gnm_output_poses(way)
            return pos[:, None], yaw[:, None]
        cond = self.model.encode(obs, goal, torch.zeros(obs.shape[0], device=self.device))
        nd = self.model.sample_actions(cond, n_samples, generator)
        pos = wp.nomad_output_positions(nd, self.config.action_min, self.config.action_max)
        return pos, wp.heading_yaw(pos)

    def frames(self, images: list[np.ndarray]) -> torch.Tensor:
        """Frames (H, W, 3) uint8 -> (3 n, h, w) at the policy's size, stacked on channels."""
        return torch.cat([image_to_policy(Image.fromarray(f), self.config.image_width, self.config.image_height)
                          for f in images], dim=0)

    def _draw(self, inp: PlanningInput, n: int) -> tuple[np.ndarray, np.ndarray]:
        obs = torch.stack([self.frames(o.frames(self.context_size + 1)) for o in inp.observations])
        goal = torch.stack([self.frames(o.goals(1)) for o in inp.observations])
        pos, yaw = self.sample(obs, goal, n, inp.generator)
        return pos[:, :, :inp.horizon].double().cpu().numpy(), yaw[:, :, :inp.horizon].double().cpu().numpy()

    def plan(self, inp: PlanningInput) -> list[Plan]:
        """The policy alone: its (first) draw, at most `len_traj_pred` steps."""
        pos, yaw = self._draw(inp, 1)
        return [Plan(p[0], y[0]) for p, y in zip(pos, yaw)]

    def propose(self, inp: PlanningInput, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """n samples per observation (NoMaD; GNM is deterministic and refuses)."""
        if self.kind != "nomad":
            raise ValueError(f"{self.directory}: a {self.kind} policy is deterministic; proposals come from NoMaD")
        pos, yaw = self._draw(inp, n)
        return list(zip(pos, yaw))
