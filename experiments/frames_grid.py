"""One rollout example of several demo evaluations as a PNG grid: the true frames, then per run the rollout
under the true actions and under the mirrored ones, at a few horizons (columns).

    python experiments/frames_grid.py runs/control/eval docs/control_frames.png \
        --runs parallel_s0,ar_L8_gt_context_s0,ar_L8_s0,self_forcing_L8_s0 --env world_office

The frames are the evaluation's saved examples (`work/<env>_rollout_4fps/examples/*.npz`: gt, model,
model_mirrored), the first example of the environment, enlarged without interpolation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("eval_dir", type=Path, help="a demo run's eval/ directory")
    ap.add_argument("out", type=Path, help="the PNG written")
    ap.add_argument("--runs", required=True, help="comma-separated evaluation names (eval/<name>)")
    ap.add_argument("--env", default="world_office")
    ap.add_argument("--steps", default="1,4,8,16,32,64", help="rollout steps shown (4 per second)")
    ap.add_argument("--scale", type=int, default=4)
    args = ap.parse_args(argv)
    steps = [int(s) - 1 for s in args.steps.split(",")]
    runs = args.runs.split(",")
    folder = f"work/{args.env}_rollout_4fps/examples"
    files = sorted((args.eval_dir / runs[0] / folder).glob("*.npz"))
    if not files:
        raise SystemExit(f"{args.eval_dir / runs[0] / folder}: no saved rollout examples")
    rows = []
    for k, run in enumerate(runs):
        path = args.eval_dir / run / folder / files[0].name
        if not path.is_file():
            raise SystemExit(f"{path}: missing (every run must have the same example)")
        d = np.load(path)
        if k == 0:
            rows.append(np.concatenate([d["gt"][s] for s in steps], axis=1))
        rows += [np.concatenate([d[key][s] for s in steps], axis=1) for key in ("model", "model_mirrored")]
    grid = np.concatenate(rows, axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grid).resize((grid.shape[1] * args.scale, grid.shape[0] * args.scale), Image.NEAREST).save(args.out)
    print(f"{args.out}: {files[0].stem}, rows: truth, then per run true / mirrored actions: {', '.join(runs)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
