"""`--protocol nwm` resolves to NWM's evaluation settings; `--device auto` on every eval command."""

import json

import pytest
import torch

from arforcing.cli import build_parser, main
from arforcing.commands._eval_plan import apply_protocol_to_args
from arforcing.evaluation.protocols import resolve_device, resolve_protocol, under_autocast

NWM_VISUAL = {"sampler": "ddpm", "steps": "250", "actions": "nwm_compat", "pixel_roundtrip": True,
              "clip_denoised": False, "goals_per_obs": 1, "precision": "bf16"}
NWM_PLAN = {"sampler": "ddpm", "steps": "250", "pixel_roundtrip": True, "clip_denoised": False,
            "param": "nwm", "candidates": 120, "elites": 5, "repeats": 3, "iters": 1, "precision": "bf16"}


def test_nwm_protocol_resolves_to_nwms_settings():
    assert resolve_protocol("nwm", "visual", {}, "cuda").settings == NWM_VISUAL
    assert resolve_protocol("nwm", "plan", {}, "cuda:0").settings == NWM_PLAN
    assert resolve_protocol("nwm", "closed-loop", {}, "cuda").settings == NWM_PLAN
    cpu = resolve_protocol("nwm", "visual", {}, "cpu")
    assert cpu.settings["precision"] == "fp32" and "CUDA only" in cpu.notes[0]  # bf16 only on CUDA
    plain = resolve_protocol(None, "visual", {}, "cpu").settings
    assert (plain["sampler"], plain["steps"], plain["actions"], plain["pixel_roundtrip"]) == ("ddim", "10", "train", False)
    with pytest.raises(ValueError, match="unknown protocol 'dreamer'; known: nwm"):
        resolve_protocol("dreamer", "visual", {}, "cpu")


def test_explicit_flags_win_and_are_recorded():
    r = resolve_protocol("nwm", "visual", {"steps": "25", "sampler": "ddpm"}, "cuda")
    assert r.settings["steps"] == "25" and r.overridden == {"steps": "250"}  # same value is no override
    assert "steps given explicitly (protocol: 250)" in r.describe()
    assert r.record()["settings"]["actions"] == "nwm_compat"


def test_cli_args_resolve_and_device_auto():
    parser = build_parser()
    base = ["--checkpoint", "c", "--data", "d", "--dataset", "recon", "--out", "o"]
    args = parser.parse_args(["eval", "visual", *base, "--protocol", "nwm"])
    assert args.device == "auto"
    resolved = apply_protocol_to_args(args, "visual")
    want_device = "cuda" if torch.cuda.is_available() else "cpu"
    assert args.device == resolved.device == want_device == resolve_device("auto")
    assert (args.sampler, args.steps, args.actions, args.pixel_roundtrip, args.goals_per_obs) == (
        "ddpm", "250", "nwm_compat", True, 1)
    for cmd in ("plan", "closed-loop"):
        a = parser.parse_args(["eval", cmd, *base, "--protocol", "nwm", "--candidates", "8"])
        assert a.device == "auto"
        apply_protocol_to_args(a, cmd)
        assert (a.sampler, a.steps, a.candidates, a.elites, a.repeats) == ("ddpm", "250", 8, 5, 3)
    plain = parser.parse_args(["eval", "plan", *base])
    apply_protocol_to_args(plain, "plan")
    assert (plain.sampler, plain.steps, plain.param, plain.precision) == ("ddim", "10", "nwm", "fp32")


def test_under_autocast_is_identity_off_cuda():
    fn = lambda x: x * 2  # noqa: E731
    assert under_autocast(fn, "bf16", "cpu") is fn and under_autocast(fn, "fp32", "cuda") is fn


def test_eval_visual_records_the_protocol_in_its_json(tmp_path, capsys):
    from test_eval_visual import DATASET, _tiny_checkpoint  # the tiny checkpoint of the visual-eval tests

    root = tmp_path / "data"
    _write_tiny_dataset(root)
    ckpt = _tiny_checkpoint(tmp_path / "ckpt")
    argv = ["eval", "visual", "--checkpoint", str(ckpt), "--data", str(root), "--dataset", DATASET, "--mode",
            "rollout", "--horizons", "1", "--metrics", "psnr", "--baselines", "none", "--n-boot", "20",
            "--no-progress", "--video-samples", "0", "--protocol", "nwm", "--steps", "2", "--out", str(tmp_path / "o")]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "protocol nwm (visual, device " in printed and "actions=nwm_compat" in printed
    res = json.loads((tmp_path / "o" / f"visual_{DATASET}_rollout_4fps.json").read_text())
    model = res["models"]["model"]
    assert model["protocol"]["name"] == "nwm" and model["protocol"]["overridden"] == {"steps": "250"}
    assert model["sampler"] == "ddpm" and model["pixel_roundtrip"] is True and model["steps"] == 2
    assert "--sampler ddpm" in res["command"] and "--actions nwm_compat" in res["command"]


def _write_tiny_dataset(root):
    import numpy as np

    from arforcing.data.format import DatasetPaths, write_eval_index, write_split, write_trajectory
    from arforcing.data.registry import DatasetSpec, register_dataset
    from test_eval_visual import DATASET, _frames

    register_dataset(DatasetSpec(name=DATASET, metric_waypoint_spacing=0.5), root=root)
    paths = DatasetPaths(root, DATASET)
    for i, name in enumerate(["tr0", "te0"]):
        t = np.arange(12, dtype=np.float64)
        write_trajectory(paths.traj_dir(name), _frames(i, 12), np.stack([0.4 * t, 0.02 * t], 1), 0.03 * t)
    write_split(paths.split_file("train"), ["tr0"])
    write_split(paths.split_file("test"), ["te0"])
    write_eval_index(paths.eval_index("test", "rollout"), [("te0", 3, -3, 8)])
