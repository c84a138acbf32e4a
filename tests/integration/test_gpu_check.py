"""benchmarks/gpu_check.py --dry-run: every section of the GPU check runs on CPU at tiny sizes and
writes one JSON file with measured numbers (the CUDA run is the same code at XL sizes)."""

from __future__ import annotations

import json
import math

import pytest
from toys import load_benchmark


@pytest.mark.slow  # ~20 CPU-s: four trainer setups, a checkpoint import and two rollouts
def test_dry_run_writes_every_section(tmp_path, capsys):
    gpu_check = load_benchmark("gpu_check")

    out = tmp_path / "check.json"
    assert gpu_check.main(["--dry-run", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["dry_run"] is True and report["gpu"] is None
    sections = report["sections"]
    assert list(sections) == ["train_parallel", "train_ar_forcing_L4", "fsdp_one_gpu", "import_nwm_rollout", "policies"]
    assert all(s["status"] == "ok" for s in sections.values()), {k: s.get("error") for k, s in sections.items()}
    for name in ("train_parallel", "train_ar_forcing_L4", "fsdp_one_gpu"):
        s = sections[name]
        assert s["flops_per_step"] > 0 and s["step_s"] > 0 and all(math.isfinite(x) for x in s["losses"])
        assert s["mfu"] is None  # no peak known on CPU: no made-up MFU
    # AR Forcing L=4 supervises 4 frames per item in 4 sequential steps: ~2x parallel's 2 goals
    ratio = sections["train_ar_forcing_L4"]["flops_per_step"] / sections["train_parallel"]["flops_per_step"]
    assert 1.5 < ratio < 2.5, ratio
    # FSDP2 over one rank computes the same first step as the unsharded trainer (same seed, same data)
    assert sections["fsdp_one_gpu"]["distributed"] == "fsdp"
    assert sections["fsdp_one_gpu"]["losses"][0] == pytest.approx(sections["train_parallel"]["losses"][0], rel=1e-5)
    roll = sections["import_nwm_rollout"]
    assert roll["weights_equal_after_import"] is True and roll["frame_shape"] == [1, 3, 32, 32]
    assert roll["frame_s_ddim2"] > 0 and roll["frame_s_ddpm3"] > 0 and "random weights" in roll["vae"]
    policies = sections["policies"]["rows"]
    assert set(policies) == {"gnm-tiny", "nomad-tiny"}
    assert all(r["step_s"] > 0 and r["samples_per_s"] > 0 and r["parameters"] > 0 for r in policies.values())


def test_refuses_a_real_run_without_cuda(tmp_path, capsys):
    import torch

    gpu_check = load_benchmark("gpu_check")
    if torch.cuda.is_available():
        pytest.skip("a GPU is present: the real check would run")
    assert gpu_check.main(["--out", str(tmp_path / "x.json")]) == 2
    assert "no CUDA device" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
