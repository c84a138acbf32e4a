"""Pooled paired differences against a chosen reference run, with the demo's own statistics.

python experiments/pooled_pairs.py OUT.json REF_NAME=DIR NAME=DIR ... : every NAME minus REF_NAME (same observations and
noise: the demo's evaluation is seeded by (seed, observation)), per environment and with the training
environments pooled (arforcing.demo.summary.build_summary, bootstrap seed 0, 2000 replicates).
NAME@SEED=DIR gives a run of another training seed (default 0): the runs of one name over several seeds
are pooled the demo's way (seeds, then samples within each seed).
"""
import json
import sys
from pathlib import Path

from arforcing.demo.summary import EvalRun, build_summary

if len(sys.argv) < 3 or sys.argv[1] in ("-h", "--help") or any("=" not in a for a in sys.argv[2:]):
    print(__doc__)
    sys.exit(0 if len(sys.argv) > 1 and sys.argv[1] in ("-h", "--help") else 2)
out = sys.argv[1]
pairs = [a.split("=", 1) for a in sys.argv[2:]]
runs = []
for key, d in pairs:
    name, _, seed = key.partition("@")
    runs.append(EvalRun(name, int(seed or 0), Path(d)))
ref = runs[0].arm
train = ["world_office", "world_warehouse", "world_garden"]
groups = {e: [e] for e in train + ["world_heldout"]}
groups["train_envs"] = train
s = build_summary(runs, groups, reference=ref, seed=0, n_boot=2000)
Path(out).write_text(json.dumps(s, indent=1))
print(f"wrote {out}: reference {ref}")
