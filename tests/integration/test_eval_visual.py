"""Visual evaluation on a tiny dataset written by the test, with a stand-in predictor.

The stand-in predictor is deterministic given its per-sample generators, so the tests can check
resumption, independence from the batch size and the baselines against direct computations.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from arforcing.data.format import DataFormatError, DatasetPaths, write_eval_index, write_split, write_trajectory
from arforcing.data.images import load_frame
from arforcing.data.registry import DatasetSpec, register_dataset
from arforcing.evaluation.visual import VisualEvalConfig, run_visual_eval
from arforcing.metrics import MetricSuite

DATASET = "tinyworld"
SIZE = 16  # model input size; frames on disk are 32x24


class _Features(torch.nn.Module):
    """Stand-in FID feature extractor (random conv, 8-d)."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.weight = torch.nn.Parameter(torch.randn(8, 3, 3, 3, generator=g), requires_grad=False)
        self.num_features = 8

    def forward(self, x_u8):
        return torch.nn.functional.conv2d(x_u8.float() / 255.0, self.weight).mean(dim=(2, 3))


class StandInPredictor:
    """Predicts the last context frame, darkened, plus generator noise; counts what it is asked."""

    image_size = SIZE
    len_traj_pred = 8

    def __init__(self, context_size=2, fail_after=None):
        self.context_size = context_size
        self.calls = []
        self.fail_after = fail_after

    def identity(self):
        return {"label": "stand-in", "checkpoint": None, "checkpoint_sha256": "0" * 64}

    def _noise(self, gens, shape):
        return torch.stack([torch.randn(shape, generator=g) for g in gens])

    def _tick(self, **info):
        if self.fail_after is not None and len(self.calls) >= self.fail_after:
            raise KeyboardInterrupt("simulated interruption")
        self.calls.append(info)

    def predict_time(self, x_cond, y, rel_t, generators):
        self._tick(kind="time", batch=x_cond.shape[0], rel_t=rel_t.clone(), y=y.clone())
        base = x_cond[:, -1] * 0.8 + 0.1 * y[:, :1, None, None]
        return (base + 0.05 * self._noise(generators, x_cond.shape[2:])).clamp(-1, 1)

    def rollout(self, x_cond, actions, rel_t, generators, keep=None):
        self._tick(kind="rollout", batch=x_cond.shape[0], steps=actions.shape[1], rel_t=rel_t.clone(), keep=keep)
        n = actions.shape[1]
        frames = [x_cond[:, -1] * (0.97 ** (k + 1)) for k in range(n)]
        out = torch.stack(frames, dim=1) + 0.02 * self._noise(generators, (n, *x_cond.shape[2:]))
        out = out.clamp(-1, 1)
        return out if keep is None else out[:, list(keep)]


def _frames(seed: int, n: int) -> np.ndarray:
    """A drifting colour pattern (so copy-last is imperfect) as uint8 (n, 24, 32, 3)."""
    yy, xx = np.mgrid[0:24, 0:32]
    phase = np.random.default_rng(seed).uniform(0, 6)
    out = []
    for t in range(n):
        r = 127 + 120 * np.sin(0.3 * xx + 0.25 * t + phase)
        g = 127 + 120 * np.cos(0.2 * yy - 0.15 * t)
        b = 127 + 60 * np.sin(0.1 * (xx + yy) + 0.1 * t)
        out.append(np.stack([r, g, b], axis=-1).clip(0, 255).astype(np.uint8))
    return np.stack(out)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    register_dataset(DatasetSpec(name=DATASET, metric_waypoint_spacing=0.5), root=root)
    paths = DatasetPaths(root, DATASET)
    names = {"train": ["tr0", "tr1"], "test": ["te0", "te1"]}
    for i, name in enumerate(names["train"] + names["test"]):
        n = 24
        t = np.arange(n, dtype=np.float64)
        position = np.stack([0.4 * t, 0.05 * t**1.2], axis=1)
        yaw = 0.03 * t * (1 if i % 2 else -1)
        write_trajectory(paths.traj_dir(name), _frames(i, n), position, yaw)
    for split, ns in names.items():
        write_split(paths.split_file(split), ns)
    # 2 context frames + 8 future frames (2 s at 4 fps) must fit: curr in [1, 15]
    write_eval_index(paths.eval_index("test", "time"), [("te0", 1, -1, 22), ("te0", 9, -9, 14), ("te1", 5, -5, 18)])
    write_eval_index(paths.eval_index("test", "rollout"), [("te0", 3, -3, 20), ("te1", 7, -7, 16), ("te1", 11, -11, 12)])
    return root


def _suite(names="psnr,ssim,fid"):
    return MetricSuite(names, fid_feature=_Features(), verbose=False)


def _cfg(root, **kw):
    base = dict(root=str(root), dataset=DATASET, horizons=(1, 2), metrics=("psnr", "ssim", "fid"), n_boot=200,
                batch_size=2, video_samples=1)
    base.update(kw)
    return VisualEvalConfig(**base)


def _strip(result):
    return {k: v for k, v in result.items() if k not in ("created", "config")}


def test_time_mode_json_and_baselines_match_direct_computation(dataset, tmp_path):
    pred = StandInPredictor()
    res = run_visual_eval(pred, _cfg(dataset, mode="time", goals_per_obs=3), tmp_path, suite=_suite(), progress=False)
    on_disk = json.loads((tmp_path / f"visual_{DATASET}_time.json").read_text())
    assert on_disk["per_sample"] == res["per_sample"]
    assert res["schema"] == "arforcing.eval.visual/1" and res["mode_name"] == "time"
    assert res["horizon_frames"] == [4, 8] and res["n_observations"] == 3 and res["goals_per_obs"] == 3
    assert set(res["models"]) == {"model", "copy_last", "mean_frame"}
    # one predict_time call per horizon with B x G samples, rel_t = k / 128, y = target pose
    assert [c["batch"] for c in pred.calls] == [6, 6, 3, 3]
    assert pytest.approx(pred.calls[1]["rel_t"][0].item()) == 8 / 128
    for name in ("model", "copy_last", "mean_frame"):
        rows = res["models"][name]["results"]["psnr"]["per_horizon"]
        assert [r["horizon_s"] for r in rows] == [1.0, 2.0] and all(r["n"] == 3 for r in rows)
        assert all(r["ci_low"] <= r["mean"] <= r["ci_high"] for r in rows)
        fid = res["models"][name]["results"]["fid"]["per_horizon"]
        assert all(isinstance(r["mean"], float) and r["ci_low"] is None for r in fid)

    # copy-last PSNR recomputed by hand from the JPEG frames (8-bit rounding, as the metrics do)
    paths = DatasetPaths(dataset, DATASET)

    def u8(x):
        return np.round((x.numpy().clip(-1, 1) + 1) / 2 * 255) / 255

    def psnr(a, b):
        return 10 * np.log10(1 / np.mean((u8(a) - u8(b)) ** 2))

    obs = [("te0", 1), ("te0", 9), ("te1", 5)]
    train = [load_frame(paths.traj_dir(n) / f"{i}.jpg", SIZE) for n in ("tr0", "tr1") for i in range(24)]
    mean = torch.stack(train).double().mean(0).float()
    for h, k in enumerate((4, 8)):
        direct_copy, direct_mean = [], []
        for traj, curr in obs:
            target = load_frame(paths.traj_dir(traj) / f"{curr + k}.jpg", SIZE)
            direct_copy.append(psnr(load_frame(paths.traj_dir(traj) / f"{curr}.jpg", SIZE), target))
            direct_mean.append(psnr(mean, target))
        per_sample = np.array(res["per_sample"]["copy_last"]["psnr"])[:, h]
        np.testing.assert_allclose(per_sample, direct_copy, rtol=1e-6)
        np.testing.assert_allclose(np.array(res["per_sample"]["mean_frame"]["psnr"])[:, h], direct_mean, rtol=1e-5)
    assert res["models"]["mean_frame"]["mean_frame"]["n_frames_used"] == 48
    assert set(res["comparisons"]) == {"model-copy_last", "model-mean_frame"}
    entry = res["comparisons"]["model-copy_last"]["psnr"][0]
    assert {"mean", "ci_low", "ci_high", "excludes_zero", "verdict"} <= set(entry)
    assert res["inside_training_length"] is None  # time mode: not a rollout
    assert len(res["examples"]) == 1


def test_rollout_mode_steps_actions_and_training_length_split(dataset, tmp_path):
    pred = StandInPredictor()
    res = run_visual_eval(pred, _cfg(dataset, mode="rollout", fps=4, horizons=(1, 2, 3), metrics=("psnr",)), tmp_path,
                          suite=_suite("psnr"), progress=False)
    assert res["mode_name"] == "rollout_4fps" and res["horizon_steps"] == [4, 8, 12]
    # the batch holding the example observation decodes every step; the others only scored ones
    assert pred.calls[0]["keep"] is None and pred.calls[1]["keep"] == [3, 7, 11]
    assert all(c["steps"] == 12 for c in pred.calls)
    assert pytest.approx(pred.calls[0]["rel_t"].item()) == 1 / 128
    assert res["inside_training_length"] == [True, True, False]  # len_traj_pred 8 frames
    split = res["models"]["model"]["results"]["psnr"]["training_length_split"]
    assert split["beyond_minus_inside"] is not None
    drift = res["models"]["model"]["results"]["psnr"]["drift_per_doubling"]
    assert drift["mean"] < 0  # the stand-in fades: PSNR drops with horizon

    one = StandInPredictor()
    res1 = run_visual_eval(one, _cfg(dataset, mode="rollout", fps=1, horizons=(1, 2, 3), metrics=("psnr",)), tmp_path,
                           suite=_suite("psnr"), progress=False)
    assert res1["mode_name"] == "rollout_1fps" and res1["horizon_steps"] == [1, 2, 3]
    assert all(c["steps"] == 3 for c in one.calls) and pytest.approx(one.calls[0]["rel_t"].item()) == 4 / 128
    with np.load(tmp_path / res1["examples"][0]) as z:
        assert z["gt"].shape == (3, SIZE, SIZE, 3) and z["model"].shape == (3, SIZE, SIZE, 3)
        assert list(z["labels"]) == ["1s", "2s", "3s"]


def test_resume_skips_finished_samples_and_gives_the_same_json(dataset, tmp_path):
    cfg = _cfg(dataset, mode="time", goals_per_obs=2, batch_size=1, save_images=True)
    straight = run_visual_eval(StandInPredictor(), cfg, tmp_path / "a", suite=_suite(), progress=False)

    with pytest.raises(KeyboardInterrupt):  # dies in the 2nd batch (2 horizons per batch)
        run_visual_eval(StandInPredictor(fail_after=3), cfg, tmp_path / "b", suite=_suite(), progress=False)
    resumed_pred = StandInPredictor()
    resumed = run_visual_eval(resumed_pred, cfg, tmp_path / "b", suite=_suite(), progress=False)
    assert len(resumed_pred.calls) == 4  # 2 observations left x 2 horizons; the first is not redone
    assert _strip(resumed) == _strip(straight)
    assert (tmp_path / "b" / "images" / f"{DATASET}_time" / "te0_1_0" / "2s_model_g1.png").is_file()

    # a different batch size gives identical numbers (one generator per sample)
    other = run_visual_eval(StandInPredictor(), _cfg(dataset, mode="time", goals_per_obs=2, batch_size=3),
                            tmp_path / "c", suite=_suite(), progress=False)
    assert other["per_sample"] == straight["per_sample"]
    # a changed config in the same work dir is refused
    with pytest.raises(ValueError, match="different evaluation"):
        run_visual_eval(StandInPredictor(), _cfg(dataset, mode="time", goals_per_obs=2, seed=5), tmp_path / "a",
                        suite=_suite(), progress=False)


def test_bad_input_fails_before_any_prediction(dataset, tmp_path):
    pred = StandInPredictor()
    with pytest.raises(ValueError, match="valid metrics"):
        run_visual_eval(pred, _cfg(dataset, metrics=("psnr", "fidd")), tmp_path, progress=False)
    with pytest.raises(ValueError, match="valid baselines"):
        run_visual_eval(pred, _cfg(dataset, baselines=("copy_first",)), tmp_path, suite=_suite(), progress=False)
    # context 4 does not fit entry ('te0', 1): frames -2..1 do not exist
    with pytest.raises(DataFormatError, match="entry 0"):
        run_visual_eval(StandInPredictor(context_size=4), _cfg(dataset), tmp_path, suite=_suite(), progress=False)
    # 4 s at 4 fps = 16 frames past curr 9 is beyond a 24-frame trajectory
    with pytest.raises(DataFormatError, match="needs frames"):
        run_visual_eval(pred, _cfg(dataset, horizons=(1, 4)), tmp_path, suite=_suite(), progress=False)
    paths = DatasetPaths(dataset, DATASET)
    write_split(paths.split_file("empty"), [])
    with pytest.raises(ValueError, match="empty"):
        run_visual_eval(pred, _cfg(dataset, split="empty"), tmp_path, suite=_suite(), progress=False)
    with pytest.raises(ValueError, match="rollout fps 3"):
        run_visual_eval(pred, _cfg(dataset, mode="rollout", fps=3), tmp_path, suite=_suite(), progress=False)

    class Big(StandInPredictor):
        image_size = 64

    with pytest.raises(ValueError, match="upsample"):
        run_visual_eval(Big(), _cfg(dataset), tmp_path, suite=_suite(), progress=False)
    assert pred.calls == []


def _tiny_checkpoint(path):
    """A random nano CDiT on 16 px pixel latents, saved as a model dir with its training config."""
    from arforcing.config import Config, apply_overrides, dump_config
    from arforcing.models import CDiT_models
    from arforcing.models.checkpoint import save_model

    cfg = apply_overrides(Config(), ["objective.name=ar_forcing", "objective.len_traj_pred=4"])
    cfg.model.name, cfg.model.input_size, cfg.model.in_channels, cfg.model.context_size = "CDiT-N/2", SIZE, 3, 2
    cfg.data.tokenizer, cfg.data.image_size = "pixel", SIZE
    model = CDiT_models["CDiT-N/2"](input_size=SIZE, context_size=2, in_channels=3,
                                    generator=torch.Generator().manual_seed(0))
    save_model(path, model)
    (path / "config.yaml").write_text(dump_config(cfg))
    return path


def test_cli_eval_visual_compare_and_report_with_a_real_tiny_checkpoint(dataset, tmp_path, monkeypatch, capsys):
    from arforcing.cli import main

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no_weights"))  # LPIPS weights absent -> skipped
    ckpt = _tiny_checkpoint(tmp_path / "ckpt")
    common = ["eval", "visual", "--checkpoint", str(ckpt), "--data", str(dataset), "--dataset", DATASET,
              "--mode", "rollout", "--fps", "4", "--horizons", "1,2", "--metrics", "psnr,ssim,lpips",
              "--steps", "2", "--n-boot", "100", "--no-progress", "--video-samples", "1"]
    assert main(common + ["--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "metric lpips SKIPPED" in err and "alexnet-owt-7be5be79.pth" in err
    res = json.loads((tmp_path / "a" / f"visual_{DATASET}_rollout_4fps.json").read_text())
    assert "lpips" in res["skipped_metrics"] and "lpips" not in res["models"]["model"]["results"]
    assert res["models"]["model"]["checkpoint_sha256"] == __import__("hashlib").sha256(
        (ckpt / "model.safetensors").read_bytes()).hexdigest()
    assert res["len_traj_pred"] == 4 and res["inside_training_length"] == [True, False]
    assert res["command"].startswith("arforcing eval visual --checkpoint") and "--steps 2" in res["command"]
    assert main(common + ["--out", str(tmp_path / "b"), "--seed", "1"]) == 0

    assert main(["eval", "compare", str(tmp_path / "a" / f"visual_{DATASET}_rollout_4fps.json"),
                 str(tmp_path / "b" / f"visual_{DATASET}_rollout_4fps.json"), "--out", str(tmp_path / "c.json")]) == 0
    cmp = json.loads((tmp_path / "c.json").read_text())
    assert cmp["n_common"] == 3 and cmp["same_seed"] is False and set(cmp["a_minus_b"]) == {"psnr", "ssim"}

    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    assert page.count('class="metric-plot"') == 2 and 'class="rollout-video"' in page and "a − b" in page
    assert page.count("LPIPS (AlexNet) absent in run") == 2  # skipped metric: said so, no plot, no number

    # bad input through the CLI: clear message, exit code 2, before any prediction
    bad = [a if a != "psnr,ssim,lpips" else "psnr,foo" for a in common]
    assert main(bad + ["--out", str(tmp_path / "d")]) == 2
    assert "valid metrics" in capsys.readouterr().err


def test_conditioning_matches_nwm_reference_vectors(tmp_path, fixtures_dir):
    """Time-mode actions, NWM-compatible rollout actions and rel_t equal NWM's own (tests/fixtures/nwm_data)."""
    from safetensors.torch import load_file

    from arforcing.data.format import load_trajectory
    from arforcing.evaluation.visual_samples import BatchBuilder, Observation, make_plan

    ref = load_file(str(fixtures_dir / "nwm_data" / "data_actions.safetensors"))
    pos, yaw = ref["traj.position"].numpy(), ref["traj.yaw"].numpy()
    traj = write_trajectory(tmp_path / "t", np.zeros((len(pos), 12, 16, 3), np.uint8), pos, yaw)
    trajs = {"t": load_trajectory(traj.dir)}
    spec = DatasetSpec(name="fixture", metric_waypoint_spacing=0.25)
    obs = [Observation("t:3:0", "t", 3)]
    horizons = (1, 2, 4, 8, 16)

    time_batch = BatchBuilder(spec, make_plan("time", horizons, 4), trajs, 8, 4).build(obs)
    for h, s in enumerate(horizons):
        np.testing.assert_allclose(time_batch.y[0, h].numpy(), ref[f"eval.time.y_{s}s"][0].numpy(), rtol=1e-6, atol=1e-6)
        assert time_batch.rel_t[h].item() == pytest.approx(ref[f"eval.time.rel_t_{s}s"].item())
    assert time_batch.x_cond.shape == (1, 4, 3, 8, 8) and time_batch.targets.shape == (1, 5, 3, 8, 8)

    for fps, n in ((4, 64), (1, 16)):
        plan = make_plan("rollout", horizons, 4, fps)
        compat = BatchBuilder(spec, plan, trajs, 8, 4, action_mode="nwm_compat").build(obs)
        expected = ref[f"eval.rollout_{fps}fps.y_per_step"].numpy()
        assert compat.y.shape == (1, n, 3)
        np.testing.assert_allclose(compat.y[0].numpy(), expected, rtol=1e-5, atol=1e-6)
        assert compat.rel_t.item() == pytest.approx(ref[f"eval.rollout_{fps}fps.rel_t"].item())
        # the default (training meaning) agrees with NWM on the first step only (see REFERENCE_README 4)
        train = BatchBuilder(spec, plan, trajs, 8, 4).build(obs)
        np.testing.assert_allclose(train.y[0, 0].numpy(), expected[0], rtol=1e-5, atol=1e-6)
        assert not np.allclose(train.y[0, 1:].numpy(), expected[1:], atol=1e-3)


def test_mean_frame_pooled_from_training_datasets(dataset, tmp_path):
    """A zero-shot dataset's mean_frame comes from other datasets' train splits, weighted by frames."""
    from arforcing.data.mean_frame import pooled_mean_frame

    other = "tinyworld_b"
    register_dataset(DatasetSpec(name=other, metric_waypoint_spacing=0.5), root=dataset)
    paths_b = DatasetPaths(dataset, other)
    n = 10  # fewer frames than tinyworld's 2 x 24: the pooled mean must weigh by frames, not datasets
    t = np.arange(n, dtype=np.float64)
    write_trajectory(paths_b.traj_dir("trb"), _frames(7, n)[:, ::-1], np.stack([0.4 * t, 0 * t], 1), 0 * t)
    write_split(paths_b.split_file("train"), ["trb"])
    paths_a = DatasetPaths(dataset, DATASET)
    frames = [load_frame(paths_a.traj_dir(nm) / f"{i}.jpg", SIZE) for nm in ("tr0", "tr1") for i in range(24)]
    frames += [load_frame(paths_b.traj_dir("trb") / f"{i}.jpg", SIZE) for i in range(n)]
    direct = torch.stack(frames).double().mean(0).float()
    mean, info = pooled_mean_frame([paths_a, paths_b], SIZE, cache_dir=tmp_path / "cache")
    torch.testing.assert_close(mean, direct, rtol=0, atol=1e-6)
    assert info.datasets == (DATASET, other) and info.n_frames_used == 58 and info.n_trajectories == 3

    # in the visual evaluation: the baseline of `other`'s evaluation (no test split needed here: tinyworld's)
    res = run_visual_eval(StandInPredictor(), _cfg(dataset, mode="time", mean_frame_from=(DATASET, other),
                                                   metrics=("psnr",)),
                          tmp_path / "eval", suite=_suite("psnr"), progress=False)
    assert list(res["models"]["mean_frame"]["mean_frame"]["datasets"]) == [DATASET, other]
    target = load_frame(paths_a.traj_dir("te0") / "5.jpg", SIZE)  # observation (te0, curr 1), 1 s = 4 frames
    u8 = lambda x: np.round((x.numpy().clip(-1, 1) + 1) / 2 * 255) / 255  # noqa: E731
    want = 10 * np.log10(1 / np.mean((u8(direct) - u8(target)) ** 2))
    np.testing.assert_allclose(res["per_sample"]["mean_frame"]["psnr"][0][0], want, rtol=1e-5)
    with pytest.raises(ValueError, match="at least one dataset"):
        pooled_mean_frame([], SIZE)
