"""Optional backend: MiniWorld (Farama, Apache-2.0) behind the same simulator interface.

Install with `pip install 'arforcing[miniworld]'`. MiniWorld renders with OpenGL; headless it
needs EGL, selected by `PYOPENGL_PLATFORM=egl` and `pyglet.options["headless"] = True` *before*
miniworld is imported (done here, lazily, on first use). Nothing in the package imports this
module unless asked to, so the default install needs neither OpenGL nor a display.

Coordinates: MiniWorld's ground plane is (x, z) with y up and heading `dir` such that forward is
(cos dir, 0, -sin dir). We use (x, y) = (x, -z) and yaw = dir, so forward is (cos yaw, sin yaw)
as everywhere else in the package. The robot disc is the agent's radius (0.4 m by default);
`fits` uses MiniWorld's own wall/entity intersection test.

`generate_miniworld(...)` drives a reactive wanderer (forward, smooth noisy turns, turns away
from walls it probes ahead) and writes the same GNM/NWM format as `world generate`.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np

from arforcing.data.registry import DatasetSpec
from arforcing.world.control import Simulator
from arforcing.world.drive import wrap

DEFAULT_ENV = "MiniWorld-FourRooms-v0"


def import_miniworld():
    """Import miniworld headless (EGL). Raises ImportError with what to install or set."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import pyglet

        pyglet.options["headless"] = True
        import gymnasium
        import miniworld  # noqa: F401  (registers the MiniWorld-* gymnasium ids)
    except Exception as err:  # ImportError, or pyglet/EGL failing at import time
        raise ImportError(
            f"the MiniWorld backend needs `pip install 'arforcing[miniworld]'` and a working EGL "
            f"(libEGL, e.g. Mesa) for headless rendering: {type(err).__name__}: {err}"
        ) from err
    return gymnasium


def dataset_name(env_id: str) -> str:
    """'MiniWorld-FourRooms-v0' -> 'miniworld_fourrooms'."""
    core = env_id.split("-")[1] if env_id.count("-") >= 2 else env_id
    return f"miniworld_{core.lower()}"


class MiniWorldSim(Simulator):
    """A MiniWorld environment as a `Simulator`: reset / render / step / goal_reached."""

    def __init__(self, env_id: str = DEFAULT_ENV, *, size: int = 48, seed: int = 0, spacing: float = 0.25,
                 name: str | None = None) -> None:
        gym = import_miniworld()
        self.env_id = env_id
        self._gym_env = gym.make(env_id, obs_width=int(round(size * 4 / 3)), obs_height=int(size))
        self.env = self._gym_env.unwrapped
        self.env.reset(seed=int(seed))  # builds the rooms (and, for some ids, random layout/objects)
        self.agent = self.env.agent
        self.radius = float(self.agent.radius)
        self.spec = DatasetSpec(name or dataset_name(env_id), spacing, description=f"MiniWorld {env_id}")
        self.seed = int(seed)
        self._rng = np.random.default_rng([self.seed, zlib.crc32(env_id.encode()), 5])
        self.pose = np.array([self.agent.pos[0], -self.agent.pos[2], float(self.agent.dir)])

    def close(self) -> None:
        self._gym_env.close()

    def render(self, pose) -> np.ndarray:
        """uint8 (H, W, 3) frame seen from `pose` = [x, y, yaw]."""
        x, y, yaw = (float(v) for v in pose)
        self.agent.pos = np.array([x, 0.0, -y])
        self.agent.dir = yaw
        return np.ascontiguousarray(self.env.render_obs())

    def fits(self, points: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(np.asarray(points, np.float64))
        inside = np.array([any(r.point_inside(np.array([x, 0.0, -y])) for r in self.env.rooms) for x, y in pts])
        free = np.array([not self.env.intersect(self.agent, np.array([x, 0.0, -y]), self.radius) for x, y in pts])
        return inside & free

    def random_pose(self, rng: np.random.Generator) -> np.ndarray:
        rooms = self.env.rooms
        area = np.array([(r.max_x - r.min_x) * (r.max_z - r.min_z) for r in rooms], np.float64)
        for _ in range(1000):
            r = rooms[int(rng.choice(len(rooms), p=area / area.sum()))]
            x, z = rng.uniform(r.min_x, r.max_x), rng.uniform(r.min_z, r.max_z)
            if self.fits(np.array([[x, -z]]))[0]:
                return np.array([x, -z, rng.uniform(-np.pi, np.pi)])
        raise RuntimeError(f"{self.env_id}: found no free start pose for a robot of radius {self.radius}")

    def reset_rng(self, seed: int | None) -> np.random.Generator:
        return self._rng if seed is None else np.random.default_rng([int(seed), zlib.crc32(self.env_id.encode()), 6])


def wander(sim: MiniWorldSim, n_frames: int, rng: np.random.Generator, max_turn: float = 0.2):
    """A reactive driver: forward at ~spacing per frame, AR(1) turn noise, turns away from walls
    probed 1 m ahead at +-0.5 rad, stops and turns in place when blocked. -> (position, yaw)."""
    _, pose = sim.reset(seed=int(rng.integers(1 << 31)))
    omega, positions, yaws = 0.0, [], []
    for _ in range(n_frames):
        positions.append(pose[:2].copy())
        yaws.append(float(pose[2]))
        probes = [pose[:2] + 1.0 * np.array([np.cos(pose[2] + a), np.sin(pose[2] + a)]) for a in (0.5, 0.0, -0.5)]
        left, ahead, right = sim.fits(np.array(probes))
        desired = 0.7 * omega + rng.normal(0, 0.05)
        if not ahead or not (left and right):
            desired = max_turn if (left and not right) or (not ahead and left) else -max_turn
        omega = float(np.clip(omega + np.clip(desired - omega, -0.08, 0.08), -max_turn, max_turn))
        speed = sim.spacing * float(np.clip(rng.normal(1.0, 0.08), 0.7, 1.3)) * (0.4 if not ahead else 1.0)
        heading = pose[2] + omega / 2
        target = pose[:2] + speed * np.array([np.cos(heading), np.sin(heading)])
        end, _ = sim._sweep(pose[:2], target)
        pose = np.array([end[0], end[1], float(wrap(pose[2] + omega))])
    return np.asarray(positions), np.asarray(yaws)


def generate_miniworld(out: str | Path, env_id: str = DEFAULT_ENV, *, trajectories: int = 10, frames: int = 60,
                       size: int = 48, seed: int = 0, spacing: float = 0.25, test_fraction: float = 0.2,
                       eval_horizon: int = 16, nav_horizon: int = 8, eval_stride: int = 8,
                       progress: bool = True, sim: MiniWorldSim | None = None) -> dict:
    """Write a MiniWorld dataset in the GNM/NWM format (frames, poses, splits, eval indices,
    ROOT/datasets.yaml entry), with the same index semantics as `world generate`.

    `sim` reuses an open simulator (its env id, size and spacing win): one OpenGL context per
    process is the most robust way to use pyglet's headless EGL."""
    from tqdm import tqdm

    from arforcing.data.format import DatasetPaths, write_eval_index, write_split, write_trajectory
    from arforcing.data.registry import register_dataset
    from arforcing.world.generate import CONTEXT, _split, eval_entries

    if frames < CONTEXT + max(eval_horizon, nav_horizon):
        raise ValueError(f"frames={frames} is too short for eval horizon {eval_horizon}")
    own = sim is None
    sim = sim or MiniWorldSim(env_id, size=size, seed=seed, spacing=spacing)
    env_id = sim.env_id
    paths = DatasetPaths(out, sim.spec.name)
    names = []
    for i in tqdm(range(trajectories), desc="miniworld generate", unit="traj", disable=not progress):
        pos, yaw = wander(sim, frames, np.random.default_rng([seed, zlib.crc32(env_id.encode()), 3, i]))
        name = f"traj_{i:04d}"
        write_trajectory(paths.traj_dir(name), [sim.render([*p, a]) for p, a in zip(pos, yaw)], pos, yaw)
        names.append(name)
    if own:
        sim.close()
    test = _split(names, False, test_fraction, np.random.default_rng([seed, 4]))
    write_split(paths.split_file("train"), [n for n in names if n not in set(test)])
    write_split(paths.split_file("test"), test)
    for kind, horizon, fixed in (("time", eval_horizon, False), ("rollout", eval_horizon, False),
                                 ("navigation_eval", nav_horizon, True)):
        write_eval_index(paths.eval_index("test", kind),
                         [e for n in test for e in eval_entries(n, frames, horizon, eval_stride, fixed_goal=fixed)])
    register_dataset(sim.spec, root=out)
    return {"dataset": sim.spec.name, "trajectories": len(names), "test": len(test), "frames": frames}
