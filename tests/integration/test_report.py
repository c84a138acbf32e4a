"""The HTML report from stand-in evaluation JSON: structure (html.parser) and headless Chromium."""

from __future__ import annotations

import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from arforcing.report import write_report

HORIZONS = [1, 2, 4, 8, 16]
CHROMIUM = next((p for p in ("/usr/bin/chromium", shutil.which("chromium") or "") if p and Path(p).is_file()), None)


def _rows(base: float, slope: float, n: int = 12):
    out = []
    for h in HORIZONS:
        m = base + slope * np.log2(h)
        out.append({"horizon_s": h, "mean": m, "ci_low": m - 0.01, "ci_high": m + 0.01, "n": n})
    return out


def _result(base: float, slope: float, fid: bool = True) -> dict:
    res = {
        "psnr": {"per_horizon": _rows(20 + base, -slope * 10), "drift_per_doubling": {"mean": -slope * 10, "ci_low": -slope * 11,
                 "ci_high": -slope * 9, "n": 12},
                 "training_length_split": {"inside": {"mean": 20.0, "ci_low": 19.0, "ci_high": 21.0, "n": 12},
                                           "beyond": {"mean": 18.0, "ci_low": 17.0, "ci_high": 19.0, "n": 12},
                                           "beyond_minus_inside": {"mean": -2.0, "ci_low": -2.5, "ci_high": -1.5, "n": 12}}},
        "lpips": None,
    }
    res["lpips"] = {"per_horizon": _rows(0.2 + base / 100, slope), "drift_per_doubling": None, "training_length_split": None}
    if fid:
        res["fid"] = {"per_horizon": [{"horizon_s": h, "mean": 40.0 + 3 * i, "ci_low": None, "ci_high": None, "n": 12}
                                      for i, h in enumerate(HORIZONS)], "drift_per_doubling": None, "training_length_split": None}
    return res


def _frames(n: int, size: int, rng) -> np.ndarray:
    """Smooth stand-in frames (a moving gradient plus a little noise), uint8 (n, size, size, 3)."""
    y, x = np.mgrid[:size, :size] / size
    out = [np.stack([x + 0.1 * k, y, (x + y) / 2], -1) * 200 + rng.normal(0, 4, (size, size, 3)) for k in range(n)]
    return np.clip(out, 0, 255).astype(np.uint8)


def _example(path: Path, uid: str, n: int, size: int, *, counterfactual: bool, seed: int = 0, n_context: int = 2) -> None:
    """An example file as arforcing/evaluation/visual.py writes it (with the counterfactual rollouts or not)."""
    rng = np.random.default_rng(seed)
    gt = _frames(n, size, rng)
    extra = {"model_mirrored": gt[:, :, ::-1].copy(), "model_zero": np.repeat(gt[:1], n, 0)} if counterfactual else {}
    np.savez(path, uid=np.array(uid), context=_frames(n_context, size, rng), gt=gt,
             model=np.clip(gt.astype(int) + 20, 0, 255).astype(np.uint8),
             labels=np.array([f"{k + 1}s" for k in range(n)]), **extra)


def _visual_json(run_dir: Path, dataset: str, label: str, shift: float, lpips_ok: bool) -> None:
    uids = [f"t{i}:{4 + i}:{i}" for i in range(12)]
    rng = np.random.default_rng(int(shift * 10))
    per_sample = {"uids": uids}
    for stream, b in (("model", shift), ("copy_last", 1.0), ("mean_frame", 2.0)):
        per_sample[stream] = {"psnr": (20 + b + rng.normal(0, 0.2, (12, 5))).tolist()}
    models = {
        "model": {"kind": "model", "label": label, "checkpoint": f"/runs/{label}", "checkpoint_sha256": "ab" * 32,
                  "results": _result(shift, 0.02)},
        "copy_last": {"kind": "baseline", "label": "copy last context frame", "results": _result(1.0, 0.04)},
        "mean_frame": {"kind": "baseline", "label": "mean training frame", "results": _result(2.0, 0.0)},
    }
    metrics = {"psnr": {"status": "ok", "higher_is_better": True}, "fid": {"status": "ok", "higher_is_better": False}}
    skipped = {}
    if lpips_ok:
        metrics["lpips"] = {"status": "ok", "higher_is_better": False}
    else:
        metrics["lpips"] = {"status": "skipped", "reason": "LPIPS AlexNet weights not found offline: put ..."}
        skipped["lpips"] = metrics["lpips"]["reason"]
        for m in models.values():
            m["results"].pop("lpips")
    examples_dir = run_dir / "work" / f"{dataset}_rollout_4fps" / "examples"
    examples_dir.mkdir(parents=True)
    _example(examples_dir / "t0_4_0.npz", uids[0], 3, 16, counterfactual=shift > 0, seed=int(shift * 10))
    data = {
        "schema": "arforcing.eval.visual/1", "dataset": dataset, "mode": "rollout", "mode_name": "rollout_4fps",
        "split": "test", "dataset_fps": 4, "rollout_fps": 4, "horizons_s": HORIZONS, "horizon_frames": [4, 8, 16, 32, 64],
        "horizon_steps": [4, 8, 16, 32, 64], "len_traj_pred": 16, "inside_training_length": [True, True, True, False, False],
        "n_observations": 12, "goals_per_obs": 1, "index": {"source": "rollout.pkl"}, "metrics": metrics,
        "skipped_metrics": skipped, "models": models,
        "comparisons": {"model-copy_last": {"psnr": [{"horizon_s": h, "mean": 0.5, "ci_low": 0.2, "ci_high": 0.8, "n": 12,
                                                     "excludes_zero": True, "verdict": "A better"} for h in HORIZONS]}},
        "seeds": {"sample_seed": 0}, "config": {"steps": 10}, "command": f"arforcing eval visual --checkpoint /runs/{label}",
        "examples": [str((examples_dir / "t0_4_0.npz").relative_to(run_dir))], "per_sample": per_sample,
    }
    (run_dir / f"visual_{dataset}_rollout_4fps.json").write_text(json.dumps(data))


def _plan_json(run_dir: Path, dataset: str) -> None:
    horizons = {str(s): {"frames": 4 * s, "decisions": s // 2, "n": 3,
                         "metrics": {m: {"mean": 1.0 + s, "ci_low": 0.5 + s, "ci_high": 1.5 + s, "n": 3}
                                     for m in ("ate", "rpe", "pos_err", "yaw_err")}} for s in (2, 4)}
    samples = [{"index": 0, "traj": "t0", "curr": 3, "frames": 8, "metrics": {"ate": 1.2},
                "plan": {"positions": [[0.1 * k, 0.02 * k * k] for k in range(8)], "yaw": [0.0] * 8},
                "gt": {"positions": [[0.1 * k, 0.0] for k in range(8)], "yaw": [0.0] * 8}}]
    data = {"schema": "arforcing.eval.plan/1", "mode": "cem", "dataset": {"name": dataset}, "horizons": horizons,
            "samples": samples, "command": "arforcing eval plan ...", "config": {"cem": {}}}
    (run_dir / f"plan_{dataset}.json").write_text(json.dumps(data))


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)

    def find(self, tag, cls=None):
        return [a for t, a in self.tags if t == tag and (cls is None or cls in a.get("class", "").split())]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    a, b = base / "parallel", base / "arforcing"
    a.mkdir(), b.mkdir()
    _visual_json(a, "recon", "parallel", 0.0, lpips_ok=True)
    _visual_json(b, "recon", "arforcing", 1.5, lpips_ok=False)
    _plan_json(b, "recon")
    out = base / "report.html"
    write_report([a, b], out, title="test report")
    return out


def test_report_structure(report):
    page = report.read_text()
    parser = _Collector()
    parser.feed(page)
    text = " ".join(parser.text)
    # self-contained: no stylesheets, scripts or images from elsewhere; one inline script (the slider)
    assert not parser.find("link") and len(parser.find("script")) == 1 and not parser.find("script")[0]
    for tag, attrs in parser.tags:
        for key in ("src", "href"):
            value = attrs.get(key)
            if value is not None:
                assert value.startswith(("data:", "#")), (tag, key, value[:40])
    plots = parser.find("img", "metric-plot")
    assert {p["data-metric"] for p in plots} == {"psnr", "lpips", "fid"}
    assert all(p["src"].startswith("data:image/png;base64,") for p in plots)
    # one rollout figure: context, ground truth, each run's prediction, the counterfactuals of the run
    # whose example file has them, all stepped by one slider
    (figure,) = parser.find("figure", "rollout-video")
    assert json.loads(figure["data-labels"]) == ["1s", "2s", "3s"]
    (slider,) = parser.find("input", "rollout-slider")
    assert slider["type"] == "range" and (slider["min"], slider["max"]) == ("0", "2")
    strips = parser.find("img", "strip")
    assert [a["alt"] for a in strips] == ["ground truth", "parallel", "arforcing", "arforcing: mirrored actions",
                                          "arforcing: no motion"]
    assert all(a["src"].startswith(("data:image/png;base64,", "data:image/jpeg;base64,")) for a in strips)
    assert len(parser.find("img", "context-strip")) == 1 and "data:image/gif" not in page
    assert len(parser.find("img", "trajectory-plot")) == 1
    # every results table lists both baselines; LPIPS absent in run 'arforcing' is said so
    tables = parser.find("table", "results")
    assert len(tables) == 3
    assert page.count('<tr class="baseline"><td class="label">copy_last</td>') == 3
    assert page.count('<tr class="baseline"><td class="label">mean_frame</td>') == 3
    absent = parser.find("p", "absent")
    assert len(absent) == 1 and "arforcing" in text and "LPIPS AlexNet weights not found" in text
    assert "absent (metric skipped" in text  # and its row in the LPIPS table says so, with no number
    # the paper's RECON numbers beside ours for LPIPS and FID (not for PSNR, which the paper lacks)
    assert page.count('<tr class="paper">') >= 4 and "paper: AR Forcing" in text and "0.261" in text
    # a paired run comparison was computed from per-sample values, and the commands are listed
    assert "parallel − arforcing" in text
    assert len(parser.find("pre", "command")) == 3
    assert "arforcing eval visual --checkpoint /runs/parallel" in text
    assert parser.find("table", "planning") and "pos_err" in text and "PosErr_4s" in text


def test_report_refuses_empty_or_bad_runs(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_report([tmp_path / "missing"], tmp_path / "r.html")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no evaluation JSON"):
        write_report([tmp_path / "empty"], tmp_path / "r.html")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "visual_x.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        write_report([tmp_path / "bad"], tmp_path / "r.html")


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install chromium); "
                                              "the structural checks above still ran")
def test_report_renders_in_headless_chromium(report, tmp_path):
    profile = tmp_path / "profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
           "--enable-logging=stderr", "--v=0", "--dump-dom", report.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    assert "<h1>test report</h1>" in dom
    assert dom.count('class="metric-plot"') == 3 and dom.count('class="rollout-video"') == 1
    # the slider script ran: it placed every strip at step 1 and wrote the step into the output
    assert dom.count("transform: translate(0px, 0px)") == 5 and "1s (step 1 of 3)" in dom
    assert 'class="trajectory-plot"' in dom
    console = [line for line in proc.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]
    assert not console, console


def test_training_image_log_is_embedded_first_last_and_between(tmp_path):
    import base64

    import torch

    from arforcing.training.visuals import write_visuals

    run = tmp_path / "run"
    for step in range(1, 7):
        write_visuals(run, step, {"target": [torch.full((3, 4, 4), step / 10.0)]})
    out = write_report([run], tmp_path / "r.html", labels=["ar run"])
    page = out.read_text()
    assert 'id="training-images"' in page and "6 logged steps" in page
    shown = [c.split("<")[0] for c in page.split("<figcaption>step ")[1:]]
    assert shown == ["1", "3", "4", "6"]  # first, last and two evenly spaced between
    first = page.split('class="training-image"')[1].split('src="data:image/png;base64,')[1].split('"')[0]
    assert base64.b64decode(first) == (run / "images" / "step_0000001.png").read_bytes()
    (run / "images").rename(tmp_path / "moved")
    with pytest.raises(ValueError, match="no image log"):
        write_report([run], tmp_path / "r2.html")


def test_report_stores_each_rollout_frame_once_at_its_own_size(tmp_path):
    """The page is bounded by its content: each frame of each rollout stored once, not enlarged, not
    repeated per step (as a GIF of side-by-side frames is). Without the counterfactuals: no such rows."""
    from arforcing.report.video import display_size

    run = tmp_path / "run"
    run.mkdir()
    _visual_json(run, "recon", "parallel", 0.0, lpips_ok=True)
    data = json.loads((run / "visual_recon_rollout_4fps.json").read_text())
    examples = run / "work" / "recon_rollout_4fps" / "examples"
    n, size, n_context = 64, 32, 4
    rels = []
    for i, cf in enumerate((True, False)):
        _example(examples / f"e{i}.npz", f"t{i}:4:0", n, size, counterfactual=cf, seed=i, n_context=n_context)
        rels.append(str((examples / f"e{i}.npz").relative_to(run)))
    data["examples"] = rels
    (run / "visual_recon_rollout_4fps.json").write_text(json.dumps(data))
    page = write_report([run], tmp_path / "r.html", max_videos=2).read_bytes()
    bare = write_report([run], tmp_path / "bare.html", max_videos=0).read_bytes()
    rollouts = (1 + 1 + 2) + (1 + 1)  # ground truth, model, (mirrored actions, no motion) per example
    raw = rollouts * n * size * size * 3 + 2 * n_context * size * size * 3
    images = rollouts + 2
    # base64 of each image at most its raw pixels (+1 % zlib/PNG framing, 2 KiB headers), 1 KiB of markup per image
    bound = len(bare) + 4 / 3 * (1.01 * raw + 2048 * images) + 1024 * images + 4096
    assert len(page) <= bound, (len(page), bound)
    print(f"report {len(page)} bytes, {len(bare)} without rollouts, bound {bound:.0f}")
    assert display_size(size, size) == (128, 128)  # shown 4x: a GIF at the shown size would be 16x the pixels
    text = page.decode()
    assert text.count('class="strip"') == rollouts and text.count('class="rollout-slider"') == 2
    assert text.count('alt="model: mirrored actions"') == 1 and text.count('alt="model: no motion"') == 1
