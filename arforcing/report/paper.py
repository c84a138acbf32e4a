"""The paper's published numbers (package data `paper_tables/*.csv`) looked up by dataset name."""

from __future__ import annotations

import csv
from functools import lru_cache
from pathlib import Path

TABLES_DIR = Path(__file__).parent / "paper_tables"

# our dataset names (registry built-ins and aliases) -> the paper's spelling
PAPER_DATASET = {
    "recon": "RECON",
    "tartan_drive": "TartanDrive",
    "tartan": "TartanDrive",
    "tartandrive": "TartanDrive",
    "scand": "SCAND",
    "sacson": "HuRoN",
    "huron": "HuRoN",
}
# our metric names -> the paper's column values
PAPER_METRIC = {"lpips": "LPIPS", "dreamsim": "DreamSim", "fid": "FID"}
PAPER_SOURCE = "AR Forcing paper, CDiT-XL/2 on the real dataset, 4 fps autoregressive rollout"


@lru_cache(maxsize=None)
def read_table(name: str) -> tuple[dict, ...]:
    path = TABLES_DIR / f"{name}.csv"
    with open(path, newline="", encoding="utf-8") as f:
        return tuple(csv.DictReader(f))


def paper_dataset(dataset: str) -> str | None:
    return PAPER_DATASET.get(dataset.lower())


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:  # '-' = not reported
        return None


def long_horizon_rows(dataset: str, metric: str, horizons_s) -> list[tuple[str, list[float | None]]]:
    """[(model label, value per horizon)] from tab:long_horizon (NWM, AR Forcing), or [] if no match."""
    name, col = paper_dataset(dataset), PAPER_METRIC.get(metric)
    if name is None or col is None:
        return []
    rows = []
    for row in read_table("long_horizon"):
        if row["dataset"] == name and row["metric"] == col:
            rows.append((f"paper: {row['model']}", [_number(row.get(f"{h:g}s", "-")) for h in horizons_s]))
    return rows


def planning_rows(dataset: str) -> list[dict]:
    """Rows of tab:A1_metrics (4/8/16 s) for the dataset, plus tab:ate_rte (2 s) for RECON."""
    name = paper_dataset(dataset)
    if name is None:
        return []
    rows = [dict(r) for r in read_table("planning_4s_8s_16s") if r["dataset"] == name]
    if name == "RECON":
        rows += [{"dataset": name, "model": r["model"], "ATE_2s": r["ATE"], "RPE_2s": r["RTE"],
                  "PosErr_2s": r["PosErr"], "YawErr_2s": r["YawErr"]} for r in read_table("planning_2s")]
    return rows
