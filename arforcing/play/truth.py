"""The true view of a play session: what the robot really sees after each commanded step.

Two sources, one interface:

- `SimulatorTruth`: the embedded world's simulator (`arforcing.world.sim.World`, a dataset made
  by `arforcing world generate`). A step drives the simulator with the same normalised action the
  model is fed (`World.step(action, normalized=True)`, which stops the robot at walls) and its
  render goes through the image pipeline (`pil_to_model`), exactly how the visual evaluation's
  action-response check re-renders counterfactual ground truth
  (`evaluation.action_response.world_path_renderer`). Any action can be commanded.
- `RecordingTruth`: a dataset without a simulator. The recorded frames are the truth and the
  recorded actions are the only ones with a true view, so a step plays the next recorded action
  whatever was commanded (the keys step through the recording).

Poses are world coordinates `[x, y, yaw]` (metres, radians) of the recording.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from arforcing.data.actions import step_actions
from arforcing.data.format import Trajectory
from arforcing.data.images import load_frame, pil_to_model
from arforcing.data.registry import DatasetSpec


def recorded_pose(traj: Trajectory, i: int) -> np.ndarray:
    return np.array([traj.position[i, 0], traj.position[i, 1], traj.yaw[i]], dtype=np.float64)


class RecordingTruth:
    """The recording as the true view: frame `index` of `traj`, advanced `stride` frames per step."""

    has_simulator = False

    def __init__(self, traj: Trajectory, spec: DatasetSpec, image_size: int, stride: int = 1):
        self.traj, self.spec, self.image_size, self.stride = traj, spec, int(image_size), int(stride)
        self.index = 0

    def start(self, index: int) -> tuple[torch.Tensor, np.ndarray]:
        """Place the robot at recorded frame `index` -> (image (3, S, S), pose)."""
        self.index = int(index)
        return load_frame(self.traj.frame_path(self.index), self.image_size), recorded_pose(self.traj, self.index)

    def steps_left(self) -> int:
        return (self.traj.n_frames - 1 - self.index) // self.stride

    def next_action(self) -> np.ndarray:
        """The recorded normalised step action from the current frame (what the model is fed)."""
        if self.steps_left() < 1:
            raise ValueError(f"trajectory {self.traj.name!r} ends at frame {self.traj.n_frames - 1}: no recorded step "
                             f"after frame {self.index}; pick another start frame")
        window = slice(self.index, self.index + self.stride + 1)
        return step_actions(self.traj.position[window], self.traj.yaw[window], self.spec, stride=self.stride)[0]

    def step(self, action: np.ndarray) -> tuple[torch.Tensor, np.ndarray, bool]:
        """Advance one recorded step (`action` must be `next_action()`) -> (image, pose, collided=False)."""
        image, pose = self.start(self.index + self.stride)
        return image, pose, False

    def goal_image(self, index: int) -> torch.Tensor:
        return load_frame(self.traj.frame_path(int(index)), self.image_size)


class SimulatorTruth(RecordingTruth):
    """The simulator as the true view, starting from a recorded pose (see the module docstring)."""

    has_simulator = True

    def __init__(self, traj: Trajectory, spec: DatasetSpec, image_size: int, world):
        super().__init__(traj, spec, image_size, stride=1)  # the simulator steps one frame (4 fps data)
        self.world = world

    def start(self, index: int) -> tuple[torch.Tensor, np.ndarray]:
        # the start context is the recording's (as in the evaluation); the simulator takes over from its pose
        image, pose = super().start(index)
        self.world.reset(start_pose=pose)
        return image, pose

    def step(self, action: np.ndarray) -> tuple[torch.Tensor, np.ndarray, bool]:
        frame, pose, collided = self.world.step(np.asarray(action, np.float64), normalized=True)
        return pil_to_model(Image.fromarray(frame), self.image_size), pose, bool(collided)

    def render(self, pose) -> torch.Tensor:
        return pil_to_model(Image.fromarray(self.world.render(pose)), self.image_size)

    def is_free(self, pose) -> bool:
        return self.world.is_free(pose)

    def layout(self) -> dict:
        """The map for the page: occupancy grid rows (1 = wall), cell size and extent in metres."""
        lay = self.world.layout
        width, height = lay.extent
        return {"grid": (lay.grid > 0).astype(int).tolist(), "cell_size": float(lay.cell_size),
                "width_m": float(width), "height_m": float(height)}
