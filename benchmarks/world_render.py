"""Benchmark the embedded world: renderer frames/s per size and end-to-end generation frames/s.

    .venv/bin/python benchmarks/world_render.py [--frames 500] [--repeats 5] [--no-generate]

Rendering is timed on poses of a driven trajectory (realistic views), single process, best of
`--repeats` rounds. Two clocks: frames per second of this process's CPU time ("per core": what
one core delivers, robust to other processes sharing the machine) and of wall time (what you
get on this machine right now). The generation figure is end-to-end (driving, rendering, JPEG
encoding, writing) for one environment of the `quick` preset. Prints markdown for
benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from arforcing.world.drive import Driver  # noqa: E402
from arforcing.world.presets import ENVIRONMENTS  # noqa: E402
from arforcing.world.sim import World, make_renderer  # noqa: E402

SIZES = [  # (label, height, width, supersample)
    ("32x32 (2x AA)", 32, 32, 2),
    ("64x64 (2x AA)", 64, 64, 2),
    ("64x64 (no AA)", 64, 64, 1),
    ("64x48 (2x AA, demo frames)", 48, 64, 2),
    ("128x128 (2x AA)", 128, 128, 2),
    ("224x224 (2x AA)", 224, 224, 2),
]


def render_fps(env: str, height: int, width: int, ss: int, n: int, repeats: int) -> tuple[float, float]:
    """(frames per CPU second, frames per wall second), best rounds."""
    w = World(env, size=height)
    r = make_renderer(w.env, w.layout, w.textures, height, supersample=ss, aspect=width / height)
    pos, yaw = Driver(w.planner, w.env.motion, np.random.default_rng(0)).run(n)
    poses = list(zip(pos[:, 0], pos[:, 1], yaw))
    r.render(*poses[0])
    cpu, wall = np.inf, np.inf
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        for p in poses:
            r.render(*p)
        cpu, wall = min(cpu, time.process_time() - c0), min(wall, time.perf_counter() - t0)
    return n / cpu, n / wall


def generation_fps(trajectories: int) -> tuple[float, float, int]:
    """(frames per CPU second, frames per wall second, frames) of one generate() run."""
    from arforcing.world.generate import GenerateConfig, generate

    with tempfile.TemporaryDirectory() as tmp:
        c0, t0 = time.process_time(), time.perf_counter()
        m = generate(GenerateConfig(out=tmp, preset="quick", envs=("world_office",), trajectories=trajectories,
                                    progress=False))
        n = m["total_frames"]
        return n / (time.process_time() - c0), n / (time.perf_counter() - t0), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-generate", action="store_true")
    args = ap.parse_args()
    print(f"machine: {platform.machine()} {os.cpu_count()} cpus, python {platform.python_version()}, "
          f"numpy {np.__version__}; {args.frames} frames x best of {args.repeats}")
    envs = list(ENVIRONMENTS)
    print("frames/s per CPU second (wall-clock frames/s in brackets)\n")
    print("| frame size | " + " | ".join(envs) + " |")
    print("| --- |" + " --- |" * len(envs))
    for label, h, w, ss in SIZES:
        n = args.frames if h * w <= 64 * 64 else max(50, args.frames // 5)
        fps = [render_fps(e, h, w, ss, n, args.repeats) for e in envs]
        print(f"| {label} | " + " | ".join(f"{c:,.0f} ({t:,.0f})" for c, t in fps) + " |")
    if not args.no_generate:
        cpu, wall, frames = generation_fps(40)
        print(f"\ngeneration end-to-end (world_office, quick preset, 64x48 frames, {frames} frames): "
              f"{cpu:,.0f} frames/CPU-s ({wall:,.0f} frames/s wall)")


if __name__ == "__main__":
    main()
