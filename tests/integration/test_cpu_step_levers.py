"""benchmarks/cpu_step_levers.py runs (--quick, a subset without compiling) and its rows hold what RESULTS.md reads."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "cpu_step_levers.py"


def test_quick_rows_have_rates_ratios_and_the_matmul_share():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--json", "--configs",
                           "matmul_1t,baseline,adamw_fused"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {r["config"]: r for r in map(json.loads, proc.stdout.splitlines())}
    assert set(rows) == {"matmul_1t", "baseline", "adamw_fused"}
    assert rows["matmul_1t"]["gflop_per_s"] > 0
    base, fused = rows["baseline"], rows["adamw_fused"]
    assert base["speedup"] == 1.0 and base["frames_per_step"] == 32 and base["batch"] == 32
    from arforcing.assemble import build_model
    from arforcing.config import load_config

    recipe = build_model(load_config(str(SCRIPT.parents[1] / "configs" / "world" / "recipe.yaml")))
    assert abs(base["parameters_m"] - sum(p.numel() for p in recipe.parameters()) / 1e6) < 1e-3  # the recipe's model
    for row in (base, fused):
        assert row["ms_per_step"] > 0 and row["frames_per_s"] > 0 and row["timed_steps"] == 2
        assert row["step_gflop"] > 0.1 and 0 < row["of_matmul"]
    assert abs(fused["loss"] - base["loss"]) < 1e-3  # the same training, another AdamW kernel
