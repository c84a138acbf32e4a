"""`arforcing demo`: summary statistics on synthetic evaluation JSONs, profiles, stage markers, and a
slow end-to-end run of the `mini` profile (with a resume that must skip every stage)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from arforcing.config import ConfigError
from arforcing.demo.profile_files import get_profile
from arforcing.demo.stages import StagePlan, StageRunner
from arforcing.demo.summary import EvalRun, build_summary
from arforcing.evaluation.stats import hierarchical_bootstrap
from arforcing.demo.table import format_summary

H = [1.0, 2.0]


def _visual(dataset: str, model: np.ndarray, copy_last: np.ndarray, *, mode: str = "time") -> dict:
    uids = [f"{dataset}_t{i}:3:{i}" for i in range(len(model))]
    return {
        "schema": "arforcing.eval.visual/1", "dataset": dataset, "mode_name": mode, "horizons_s": H,
        "metrics": {"psnr": {"status": "ok"}, "lpips": {"status": "skipped", "reason": "no AlexNet weights"}},
        "per_sample": {"uids": uids, "model": {"psnr": model.tolist()}, "copy_last": {"psnr": copy_last.tolist()}},
    }


def _write_run(path: Path, model: np.ndarray, copy_last: np.ndarray, ate: list[float], success: list[float]) -> None:
    path.mkdir(parents=True)
    (path / "visual_world_a_time.json").write_text(json.dumps(_visual("world_a", model, copy_last)))
    plan = {"schema": "arforcing.eval.plan/1", "dataset": {"name": "world_a"},
            "samples": [{"index": i, "frames": 8, "metrics": {"ate": v}} for i, v in enumerate(ate)]}
    (path / "plan_world_a.json").write_text(json.dumps(plan))
    closed = {"schema": "arforcing.eval.closed_loop/1", "dataset": {"name": "world_a"},
              "episodes": [{"index": i, "goal_frames": 8, "metrics": {"success": v}} for i, v in enumerate(success)]}
    (path / "closed_loop_world_a.json").write_text(json.dumps(closed))
    # a partial file must be ignored
    (path / "plan_world_a.partial.json").write_text("{not json")


def test_summary_on_synthetic_runs(tmp_path):
    rng = np.random.default_rng(0)
    n = 40
    base = rng.normal(20.0, 2.0, size=(n, 2))
    copy = base - 3.0  # the model beats copy_last by 3 dB on every sample
    _write_run(tmp_path / "parallel_s0", base, copy, [1.0] * n, [0.0] * n)
    ar = base + np.array([0.0, 1.5]) + rng.normal(0, 0.1, size=(n, 2))  # no gain at 1 s, +1.5 dB at 2 s
    _write_run(tmp_path / "ar_s0", ar, copy, [0.5] * n, [1.0] * n)
    runs = [EvalRun("parallel", 0, tmp_path / "parallel_s0"), EvalRun("ar", 0, tmp_path / "ar_s0")]
    s = build_summary(runs, {"world_a": ["world_a"]}, n_boot=500, extra={"profile": {"name": "synthetic"}})

    assert s["profile"] == {"name": "synthetic"}
    rows = s["visual"]["parallel"]["world_a"]["time"]["psnr"]["per_horizon"]
    for h, r in enumerate(rows):
        assert r["mean"] == pytest.approx(base[:, h].mean())
        assert r["ci_low"] < r["mean"] < r["ci_high"] and r["n"] == n and r["n_seeds"] == 1
    # a metric without weights is absent (with its reason), never a number
    assert s["absent_metrics"] == {"lpips": "no AlexNet weights"}
    assert s["visual"]["ar"]["world_a"]["time"]["lpips"] == {"status": "absent", "reason": "no AlexNet weights"}
    # paired difference AR - parallel: ~0 at 1 s (CI contains 0 is not guaranteed, but it is tiny), +1.5 at 2 s
    d = s["differences"]["ar-parallel"]["world_a"]["time"]["psnr"]
    assert d[0]["mean"] == pytest.approx((ar - base)[:, 0].mean())
    assert abs(d[0]["mean"]) < 0.1
    assert d[1]["mean"] == pytest.approx((ar - base)[:, 1].mean())
    assert d[1]["excludes_zero"] and d[1]["verdict"] == "A better" and d[1]["ci_low"] > 1.0
    # baselines: present, from the same samples; model - copy_last = +3 exactly
    cl = s["baselines"]["copy_last"]["world_a"]["time"]["psnr"]["per_horizon"]
    assert cl[0]["mean"] == pytest.approx(copy[:, 0].mean())
    vs = s["vs_baselines"]["parallel-copy_last"]["world_a"]["time"]["psnr"]
    assert vs[0]["mean"] == pytest.approx(3.0) and vs[0]["excludes_zero"]
    # planning (lower is better) and closed loop (higher is better), paired by sample
    assert s["planning"]["ar"]["world_a"]["2"]["ate"]["mean"] == pytest.approx(0.5)
    pd = s["planning_differences"]["ar-parallel"]["world_a"]["2"]["ate"]
    assert pd["mean"] == pytest.approx(-0.5) and pd["verdict"] == "A better"
    cd = s["closed_loop_differences"]["ar-parallel"]["world_a"]["2"]["success"]
    assert cd["mean"] == pytest.approx(1.0) and cd["verdict"] == "A better"
    # too few paired samples: the numbers are reported, no significance is claimed
    few = tmp_path / "few"
    _write_run(few / "parallel_s0", base[:3], copy[:3], [1.0] * 3, [0.0] * 3)
    _write_run(few / "ar_s0", base[:3] + 5.0, copy[:3], [0.5] * 3, [1.0] * 3)
    s_few = build_summary([EvalRun("parallel", 0, few / "parallel_s0"), EvalRun("ar", 0, few / "ar_s0")],
                          {"world_a": ["world_a"]}, n_boot=200)
    d_few = s_few["differences"]["ar-parallel"]["world_a"]["time"]["psnr"][0]
    assert d_few["mean"] == pytest.approx(5.0) and not d_few["excludes_zero"] and "too few" in d_few["verdict"]
    text = format_summary(s)
    assert "ar - parallel" in text and "[copy_last]" in text and "lpips" in text

    # the report's demo section renders these numbers, not others
    from arforcing.report.summary_section import summary_section

    page = summary_section(s)
    assert 'id="summary"' in page and "world_a · time" in page
    assert f"{rows[0]['mean']:.3f} " in page  # the parallel arm's 1 s mean
    assert f"{d[1]['mean']:+.3f} " in page and 'class="better"' in page  # AR − parallel at 2 s, significant
    assert f"{vs[0]['mean']:+.3f} " in page and "arm − baseline" in page
    assert f"{pd['mean']:+.3f} " in page and "Closed loop in the world" in page
    assert "lpips absent: no AlexNet weights" in page
    assert summary_section({"visual": {}}) == ""


def test_contrasts_lead_the_differences_with_the_seed_spread(tmp_path):
    rng = np.random.default_rng(3)
    n = 20
    runs = []
    for seed, shift in enumerate((0.5, 1.0, 1.5)):  # the control's gap varies between seeds
        base = rng.normal(20.0, 1.0, size=(n, 2))
        for arm, offset in (("parallel", 0.0), ("ctrl", 1.0), ("ar", 1.0 + shift)):
            _write_run(tmp_path / f"{arm}_s{seed}", base + offset, base - 3.0, [1.0 - offset / 4] * n, [0.0] * n)
            runs.append(EvalRun(arm, seed, tmp_path / f"{arm}_s{seed}"))
    s = build_summary(runs, {"world_a": ["world_a"]}, contrasts=[("ar", "ctrl"), ("ghost", "ar")], n_boot=300)
    # the contrast comes first, an arm that was not evaluated is left out, then every arm - parallel
    assert list(s["differences"]) == ["ar-ctrl", "ctrl-parallel", "ar-parallel"]
    assert s["statistics"]["contrasts"] == ["ar-ctrl", "ctrl-parallel", "ar-parallel"]
    d = s["differences"]["ar-ctrl"]["world_a"]["time"]["psnr"][0]
    assert d["mean"] == pytest.approx(1.0) and d["n_seeds"] == 3
    assert d["seed_means"] == pytest.approx([0.5, 1.0, 1.5]) and d["seed_sd"] == pytest.approx(0.5)
    assert s["planning_differences"]["ar-ctrl"]["world_a"]["2"]["ate"]["mean"] == pytest.approx(-0.25)
    # each arm's mean carries its seeds' spread too; the report and the terminal show it
    assert len(s["visual"]["ar"]["world_a"]["time"]["psnr"]["per_horizon"][0]["seed_means"]) == 3
    assert "ar - ctrl" in format_summary(s) and " sd 0.500" in format_summary(s)
    from arforcing.report.summary_section import summary_section

    assert "sd<sub>seeds</sub> 0.500" in summary_section(s)


def test_hierarchical_bootstrap_counts_seed_variation():
    rng = np.random.default_rng(1)
    # three seeds whose means differ a lot, small noise inside each seed
    groups = [rng.normal(mu, 0.1, size=(30, 1)) for mu in (0.0, 1.0, 2.0)]
    two_level = hierarchical_bootstrap(groups, seed=0, n_boot=1000)[0]
    pooled = hierarchical_bootstrap([np.concatenate(groups)], seed=0, n_boot=1000)[0]
    assert two_level["mean"] == pytest.approx(np.mean([g.mean() for g in groups]))
    assert two_level["n_seeds"] == 3 and two_level["n"] == 90
    # resampling seeds exposes the seed-to-seed spread the pooled bootstrap hides
    assert (two_level["ci_high"] - two_level["ci_low"]) > 3 * (pooled["ci_high"] - pooled["ci_low"])
    # unequal sample counts: each seed weighs the same
    uneven = hierarchical_bootstrap([np.zeros((2, 1)), np.ones((50, 1))], seed=0, n_boot=200)[0]
    assert uneven["mean"] == pytest.approx(0.5)
    # a single sample has no interval
    single = hierarchical_bootstrap([np.array([[3.0]])], seed=0, n_boot=100)[0]
    assert single["mean"] == 3.0 and single["ci_low"] is None and single["ci_high"] is None
    with pytest.raises(ValueError, match="NaN"):
        hierarchical_bootstrap([np.array([[math.nan], [1.0]])], seed=0, n_boot=10)


def test_profile_overrides_and_validation():
    with pytest.raises(ConfigError, match="contrasts entry"):
        get_profile("quick", ["contrasts=[[ar_L8, nope]]"])
    assert get_profile("control").contrasts == (("ar_L8", "ar_L8_gt_context"),)
    p = get_profile("quick", ["train.lr=3e-4", "arms.ar_L8.objective.len_traj_pred=4", "eval.horizons_s=[1,2]"],
                    seeds=2)
    assert p.train.lr == 3e-4 and p.arm("ar_L8").overrides[-1] == "objective.len_traj_pred=4"
    assert p.eval.horizons_s == (1.0, 2.0) and p.seeds == 2
    with pytest.raises(ValueError, match="unknown field 'lrr'"):
        get_profile("quick", ["train.lrr=1"])
    with pytest.raises(ValueError, match="no arm"):
        get_profile("quick", ["arms.nope.objective.len_traj_pred=4"])
    with pytest.raises(ValueError, match="do not divide the 32 frames"):
        get_profile("quick", ["arms.ar_L8.objective.len_traj_pred=7"])
    with pytest.raises(ValueError, match="unknown field objective.len_trj for objective 'ar_forcing'"):
        get_profile("quick", ["arms.ar_L8.objective.len_trj=7"])
    with pytest.raises(ValueError, match="unknown demo profile"):
        get_profile("huge")
    full, levers = get_profile("full"), get_profile("full_levers")
    core = {"parallel", "ar_L8", "ar_L8_sampler", "ar_L8_gt_context", "nwm_offsets"}
    assert {a.name for a in full.arms_for_seed(0)} == {a.name for a in full.arms_for_seed(1)} == core
    assert {a.name for a in levers.arms_for_seed(0)} > {a.name for a in levers.arms_for_seed(1)} == core
    # full_levers extends a full run: full's arms first, unchanged
    assert levers.arms[: len(full.arms)] == full.arms


def test_shared_pretraining_and_planned_arms(tmp_path):
    """`full` forks every seed's arms from one pretraining and plans only the arms it names."""
    from arforcing.demo.pipeline import Demo

    full = get_profile("full", ["shared_pretrain=true"])
    demo = Demo(tmp_path / "d", full, progress=False)
    runs = demo.run_names()
    pretrains = [n for n, _, a in runs if a is None]
    assert pretrains == ["pretrain_s0"] and [demo.pretrain_of(s) for s in (0, 1, 2)] == ["pretrain_s0"] * 3
    assert {n for n, s, a in runs if a is not None and a.name == "parallel"} == {"parallel_s0", "parallel_s1",
                                                                                  "parallel_s2"}
    own = Demo(tmp_path / "e", get_profile("full_levers"), progress=False)
    assert [n for n, _, a in own.run_names() if a is None] == ["pretrain_s0", "pretrain_s1", "pretrain_s2"]
    assert own.pretrain_of(2) == "pretrain_s2"
    # an arm forked from another arm trains after it, from its run of the same seed
    names = [n for n, _, _ in own.run_names()]
    assert names.index("ode_L8_s0") < names.index("self_forcing_L8_s0")
    assert own._parent_run(0, own.p.arm("self_forcing_L8")) == "ode_L8_s0"
    assert own._parent_run(2, own.p.arm("ar_L8")) == "pretrain_s2" and own._parent_run(0, None) == ""
    # sampler variants: ARM@VARIANT_sSEED evaluates the run ARM_sSEED
    evals = own.eval_names()
    assert {"ar_L8@trailing4_s2", "pretrain@trailing4_s0", "self_forcing_L8@ddim2_s0"} <= set(evals)
    assert own._arm_of("pretrain@trailing4_s0") == "pretrained@trailing4" and own._arm_of("pretrain_s1") == "pretrained"
    assert "ar_L8@ddpm250_s1" not in evals and "pretrain@ddpm250_s0" not in evals  # seeds: 1, its arms
    assert own._split("ar_L8@ddpm250_s0")[0] == "ar_L8_s0" and own._split("ar_L8_s0") == ("ar_L8_s0", None)
    assert set(full.eval.plan_arms) < {a.name for a in full.arms}
    with pytest.raises(ValueError, match="eval.plan_arms names \\['nope'\\]"):
        get_profile("full", ["eval.plan_arms=[parallel, nope]"])


def test_run_configs_match_forward_passes():
    """Every forked arm supervises the same frames per step and does the same model forwards in all."""
    from arforcing.demo.training import forward_passes, run_config

    p = get_profile("full_levers", ["train.trainer_overrides=[optim.grad_clip=2.5]"])
    common = dict(seed=1, root=Path("/data"), latents=Path("/lat"), tokenizer_path="", latent_shape=(3, 32),
                  train_envs=["world_office"], init_path="/runs/pretrain_s1")
    pre = run_config(p, arm=None, **common)
    assert (pre.objective.name, pre.init.kind, pre.train.max_steps) == ("parallel", "scratch", p.train.pretrain_steps)
    # next-frame targets, 32 distinct contexts per step (NWM's multi-offset mix does not follow actions here)
    assert (pre.data.goals_per_obs, pre.data.min_goal, pre.data.max_goal, pre.train.batch_size) == (1, 1, 1, 32)
    assert pre.optim.grad_clip == 2.5 and pre.model.input_size == 32 and pre.model.in_channels == 3
    frames = p.train.batch_size * p.train.goals_per_obs
    budget = frames * p.train.fork_steps
    for arm in p.arms:
        cfg = run_config(p, arm=arm, **common)
        fp = forward_passes(cfg)
        assert fp.supervised == frames, arm.name  # every arm supervises the same frames per optimizer step
        assert cfg.optim.grad_clip == 2.5 and cfg.train.seed == 1
        if arm.init == "scratch":
            assert cfg.init.kind == "scratch" and cfg.train.max_steps == p.train.pretrain_steps + p.train.fork_steps
            continue
        if arm.budget != "forwards":
            continue  # below
        assert (cfg.init.kind, cfg.init.path) == ("ours", "/runs/pretrain_s1")
        assert abs(fp.total * cfg.train.max_steps - budget) <= fp.total / 2, arm.name  # forwards matched
        # the warm-up is the same share of every arm's own steps
        share = p.train.warmup_steps / p.train.fork_steps
        assert abs(cfg.optim.warmup_steps - share * cfg.train.max_steps) <= 0.5, arm.name
    # Self Forcing from its ODE-regression warm start: as many generator updates as AR Forcing's steps, the
    # teacher from the seed's pretraining; the warm start gets the fork's optimizer steps
    ode = run_config(p, arm=p.arm("ode_L8"), **common)
    assert (ode.objective.name, ode.train.max_steps, ode.init.path) == ("ode_regression", p.train.fork_steps,
                                                                        "/runs/pretrain_s1")
    sf = run_config(p, arm=p.arm("self_forcing_L8"), **{**common, "init_path": "/runs/ode_L8_s1",
                                                        "pretrain_path": "/runs/pretrain_s1"})
    assert sf.train.max_steps == p.train.fork_steps * sf.objective.generator_every
    assert (sf.init.path, sf.objective.teacher_init) == ("/runs/ode_L8_s1", "/runs/pretrain_s1")
    assert abs(sf.optim.warmup_steps - p.train.warmup_steps / p.train.fork_steps * sf.train.max_steps) <= 0.5
    with pytest.raises(ConfigError, match="budget generator_updates needs"):
        get_profile("full_levers", ["arms.ar_L8.budget=generator_updates"])
    with pytest.raises(ConfigError, match="init 'self_forcing_L8', expected pretrain, scratch or an earlier arm"):
        get_profile("full_levers", ["arms.ode_L8.init=self_forcing_L8"])
    ar = run_config(p, arm=p.arm("ar_L8"), **common)
    assert (ar.objective.name, ar.train.batch_size, ar.train.max_steps) == ("ar_forcing", frames // 8, p.train.fork_steps)
    capped = forward_passes(run_config(p, arm=p.arm("ar_L8_capped"), **common))
    assert capped.no_grad == (frames // 8) * 7
    # the sampler lever trains on the evaluation's own context: its chain, clipped to [-1, 1]
    sampler = run_config(p, arm=p.arm("ar_L8_sampler"), **common)
    assert sampler.objective.sampler_chain == p.eval.steps and sampler.objective.sampler_clip and p.eval.clip_denoised
    assert forward_passes(sampler).no_grad == (frames // 8) * 7 * 2
    assert sampler.train.max_steps < p.train.fork_steps / 2  # it pays for its extra forwards in steps
    assert sampler.optim.warmup_steps < p.train.warmup_steps / 2  # and warms up for as small a share of them
    noisy = run_config(p, arm=p.arm("ar_L8_ctxnoise"), **common)
    assert noisy.model.context_noise_embed and 0 < p.arm("ar_L8_ctxnoise").eval_context_noise_t <= 100
    control = run_config(p, arm=p.arm("ar_L8_gt_context"), **common)
    assert (control.objective.context_source, control.train.batch_size, control.train.max_steps) == \
        ("ground_truth", ar.train.batch_size, ar.train.max_steps)  # the same windows, steps and forwards
    nwm = run_config(p, arm=p.arm("nwm_offsets"), **common)
    assert (nwm.objective.name, nwm.data.goals_per_obs, nwm.data.min_goal, nwm.data.max_goal) == ("parallel", 4, -16, 16)
    assert nwm.train.batch_size == frames // 4  # NWM's 4 goals per context at the same 32 frames per step


def test_run_dir_pins_the_profile(tmp_path):
    from arforcing.demo.run_dir import check_run_dir

    check_run_dir(tmp_path, get_profile("quick"))
    assert json.loads((tmp_path / "demo.json").read_text())["profile"]["train"]["lr"] == get_profile("quick").train.lr
    check_run_dir(tmp_path, get_profile("quick", seeds=3))  # more seeds extend a run
    with pytest.raises(ValueError, match=r"different demo profile \(differs in: train\.lr\); use another --out"):
        check_run_dir(tmp_path, get_profile("quick", ["train.lr=1.234e-4"]))
    # an arm added after the pinned ones extends the run, and is pinned from then on
    extended = tmp_path / "more.yaml"
    extended.write_text("base: quick\narms:\n  ar_L4: {overrides: [objective.name=ar_forcing, objective.len_traj_pred=4]}\n")
    check_run_dir(tmp_path, get_profile(extended))  # a profile file of another name
    assert [a["name"] for a in json.loads((tmp_path / "demo.json").read_text())["profile"]["arms"]][-1] == "ar_L4"
    check_run_dir(tmp_path, get_profile(extended))
    # dropping it again, or changing a pinned arm, is refused
    with pytest.raises(ValueError, match="differs in: arms"):
        check_run_dir(tmp_path, get_profile("quick"))
    with pytest.raises(ValueError, match="differs in: arms"):
        check_run_dir(tmp_path, get_profile(extended, ["arms.ar_L8.label=changed"]))


def test_stage_markers_skip_and_invalidate(tmp_path):
    calls = []

    def work():
        calls.append(1)
        out = tmp_path / "a.txt"
        out.write_text("x")
        return {"value": len(calls)}, [out]

    plans = [StagePlan("a", "g", 1.0)]
    assert StageRunner(tmp_path, plans, log=lambda m: None).run("a", {"k": 1}, work) == {"value": 1}
    assert StageRunner(tmp_path, plans, log=lambda m: None).run("a", {"k": 1}, work) == {"value": 1}
    assert len(calls) == 1  # skipped: same inputs, output present
    StageRunner(tmp_path, plans, log=lambda m: None).run("a", {"k": 2}, work)
    assert len(calls) == 2  # inputs changed
    (tmp_path / "a.txt").unlink()
    runner = StageRunner(tmp_path, plans, log=lambda m: None)
    runner.run("a", {"k": 2}, work)
    assert len(calls) == 3  # output gone
    assert runner.timing()["stages"]["a"]["status"] == "ran"


def test_stage_markers_with_a_cwd_relative_run_dir(tmp_path, monkeypatch):
    """`--out runs/demo`: outputs under a relative run dir are found again on resume."""
    monkeypatch.chdir(tmp_path)
    out = Path("runs") / "demo"
    calls = []

    def work():
        calls.append(1)
        (out / "data").mkdir(parents=True, exist_ok=True)
        (out / "data" / "m.json").write_text("{}")
        return {}, [out / "data" / "m.json"]

    plans = [StagePlan("a", "g", 1.0)]
    StageRunner(out, plans, log=lambda m: None).run("a", {"k": 1}, work)
    marker = json.loads((out / "stages" / "a.json").read_text())
    assert marker["outputs"] == [str(Path("data") / "m.json")]  # relative to the run directory
    StageRunner(out, plans, log=lambda m: None).run("a", {"k": 1}, work)
    assert len(calls) == 1


@pytest.mark.slow
def test_mini_demo_end_to_end_and_resume(tmp_path, capsys):
    from arforcing.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--profile", "mini", "--no-progress"]) == 0
    first = capsys.readouterr()
    assert "ar_L2 - parallel" in first.out  # the terminal table
    s = json.loads((out / "summary.json").read_text())
    page = (out / "report.html").read_text()
    assert 'id="summary"' in page and "summary-differences" in page  # the pooled section comes first
    assert "ar_L2 s0 − parallel s0" in page  # per-run pairs: each arm vs its seed's parallel run
    # the image log of the AR Forcing run (the context it fed back), not of the parallel ones (nothing to show)
    assert 'id="training-images"' in page and "ar_L2_s0 (training)" in page and "parallel_s0 (training)" not in page
    assert set(s["visual"]) == {"pretrained", "parallel", "ar_L2"}  # the fork point is evaluated too
    envs = set(s["environments"])
    # every model's action response (counterfactual rollouts), pooled, with the world's reference and the gate
    following = s["action_following"]["groups"]["world_office"]["rollout_4fps"]
    assert set(following["arms"]) == {"pretrained", "parallel", "ar_L2"} and following["world"] is not None
    for entry in following["arms"].values():
        rows = entry["response"]["mirrored"]["response_all"]
        assert [r["horizon_s"] for r in rows] == [1.0, 2.0] and all(math.isfinite(r["mean"]) for r in rows)
        assert isinstance(entry["gate"]["passes"], bool) and len(entry["gate"]["checks"]) == 5
    assert all(r["mean"] > 5 for r in following["world"]["mirrored"]["response_all"])
    # the world-metric features pooled over environments: each arm's kernel distance beside its floor
    dist = s["distances"]["groups"]["world_heldout"]["rollout_4fps"]["parallel"]  # 4 observations (office has 3)
    assert [r["horizon_s"] for r in dist["model"]] == [1.0, 2.0]
    for row in dist["model"] + dist["copy_last"]:
        assert row["floor"]["ci_low"] <= row["floor"]["mean"] <= row["floor"]["ci_high"] and row["n"] >= 4
    assert "real-vs-real floor" in first.out
    assert "Action following" in page
    assert envs == {"world_office", "world_heldout"}
    n_checked = 0
    for arm, per_env in s["visual"].items():
        assert set(per_env) == envs
        for env, per_mode in per_env.items():
            assert set(per_mode) == {"time", "rollout_4fps"}
            for mode, per_metric in per_mode.items():
                assert per_metric["psnr"]["status"] == "ok" and per_metric["ssim"]["status"] == "ok"
                for metric, entry in per_metric.items():
                    if entry["status"] == "absent":
                        assert metric in s["absent_metrics"] and "per_horizon" not in entry
                        continue
                    for r in entry["per_horizon"]:
                        assert math.isfinite(r["mean"])
                        if metric in ("psnr", "ssim"):
                            assert r["ci_low"] <= r["mean"] <= r["ci_high"]
                            n_checked += 1
    assert n_checked == 3 * 2 * 2 * 2 * 2  # models x envs x modes x metrics x horizons
    # baselines everywhere; the held-out mean frame is the training environment's
    assert set(s["baselines"]["copy_last"]) == envs
    assert set(s["baselines"]["mean_frame"]) == envs
    held = json.loads((out / "eval" / "parallel_s0" / "visual_world_heldout_time.json").read_text())
    assert held["models"]["mean_frame"]["mean_frame"]["datasets"] == ["world_office"]
    diff = s["differences"]["ar_L2-parallel"]["world_heldout"]["rollout_4fps"]["psnr"]
    assert [r["horizon_s"] for r in diff] == [1.0, 2.0]
    assert all(isinstance(r["excludes_zero"], bool) and r["ci_low"] <= r["mean"] <= r["ci_high"] for r in diff)
    assert set(s["planning"]) >= {"parallel", "ar_L2"} and set(s["closed_loop"]) >= {"parallel", "ar_L2"}
    # matched compute: the same model forwards in all, the same supervised frames per step
    runs = {a: s["arms"][a]["runs"]["s0"] for a in ("parallel", "ar_L2")}
    assert runs["parallel"]["optimizer_steps"] == runs["ar_L2"]["optimizer_steps"] == 6
    assert runs["parallel"]["supervised_frames"] == runs["ar_L2"]["supervised_frames"]
    assert runs["parallel"]["forward_passes"] == runs["ar_L2"]["forward_passes"] == 6 * 8
    assert s["arms"]["_matched_compute"]["frames_per_step_equal"]
    assert s["arms"]["_matched_compute"]["forward_passes"] == [48.0]
    assert s["sampler_timesteps"][0] == 99  # the mini profile's 100-step table: the chain starts at T-1
    timing = s["timing"]["stages"]
    assert all(v["status"] == "ran" and v["elapsed_s"] >= 0 for v in timing.values())
    assert {"world", "latents", "train_pretrain_s0", "eval_ar_L2_s0", "report"} <= set(timing)

    # resume: every stage is skipped, nothing is retrained or re-evaluated
    markers = {p.name: p.read_text() for p in (out / "stages").glob("*.json")}
    metrics_before = (out / "runs" / "ar_L2_s0" / "metrics.jsonl").read_text()
    assert main(["demo", "--out", str(out), "--profile", "mini", "--no-progress"]) == 0
    second = capsys.readouterr()
    assert second.err.count("skipped") == len(markers) == len(timing)
    assert {p.name: p.read_text() for p in (out / "stages").glob("*.json")} == markers
    assert (out / "runs" / "ar_L2_s0" / "metrics.jsonl").read_text() == metrics_before
    # a lost world marker: the datasets on disk are checked and reused, nothing downstream re-runs
    (out / "stages" / "world.json").unlink()
    assert main(["demo", "--out", str(out), "--profile", "mini", "--no-progress"]) == 0
    third = capsys.readouterr()
    assert "already holds these datasets" in third.err and third.err.count("skipped") == len(markers) - 1
    # a different profile in the same directory is refused
    assert main(["demo", "--out", str(out), "--profile", "mini", "--set", "train.lr=1e-3", "--no-progress"]) == 2
    assert "different demo profile" in capsys.readouterr().err

    # a sampler variant and a contrast extend the run: only the new evaluations, the summary and the report run
    extended = tmp_path / "variant" / "mini.yaml"
    extended.parent.mkdir()
    extended.write_text("base: mini\ncontrasts: [[ar_L2, pretrained]]\n"
                        "sampler_variants:\n  - {name: t4, steps: trailing4, max_horizon_s: 1, arms: [parallel, ar_L2]}\n")
    assert main(["demo", "--out", str(out), "--profile", str(extended), "--no-progress"]) == 0
    fourth = capsys.readouterr()
    assert "eval_ar_L2@t4_s0: running" in fourth.err and "summary: running" in fourth.err
    assert fourth.err.count("skipped") == len(markers) - 2  # every stage of the first run but summary and report
    s = json.loads((out / "summary.json").read_text())
    variant = json.loads((out / "eval" / "ar_L2@t4_s0" / "visual_world_office_rollout_4fps.json").read_text())
    assert variant["horizons_s"] == [1.0] and not (out / "eval" / "ar_L2@t4_s0" / "plan_world_office.json").exists()
    # the contrast first; the variant's arms pair with each other and with themselves under the first sampler
    assert list(s["differences"])[0] == "ar_L2-pretrained" and "ar_L2-parallel" in s["differences"]
    assert {"ar_L2@t4-parallel@t4", "ar_L2@t4-ar_L2", "parallel@t4-parallel"} <= set(s["differences"])
    assert "pretrained@t4" not in s["visual"]
    d = s["differences"]["ar_L2@t4-parallel@t4"]["world_office"]["rollout_4fps"]["psnr"]
    assert [r["horizon_s"] for r in d] == [1.0]
    assert "time" not in s["visual"]["ar_L2@t4"]["world_office"]


@pytest.mark.slow
def test_mini_demo_with_the_navigation_policies(tmp_path, capsys):
    """eval.policy_steps > 0: GNM and NoMaD train, plan (alone and NoMaD ranked by the world model),
    drive the closed loop, and reach summary.json and the report."""
    from arforcing.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--profile", "mini", "--set", "eval.policy_steps=3", "--no-progress"]) == 0
    capsys.readouterr()
    s = json.loads((out / "summary.json").read_text())
    rows = s["policy_planning"]["rows"]
    assert s["policy_planning"]["world_model"] == "parallel_s0"
    assert set(rows) == set(s["environments"])
    for env, per_row in rows.items():
        assert set(per_row) == {"GNM", "NoMaD", "NWM + NoMaD x16", "NWM + NoMaD x32"}
        for horizons in per_row.values():
            assert all(math.isfinite(e["metrics"]["ate"]["mean"]) for e in horizons.values())
    closed = s["policy_closed_loop"]
    assert set(closed) == set(s["environments"]) and all(set(r) == {"GNM", "NoMaD"} for r in closed.values())
    goals = {str(g) for g in s["profile"]["eval"]["closed_loop_goals_s"]}
    assert all({str(int(float(h))) for h in r["GNM"]} == {str(int(float(g))) for g in goals} for r in closed.values())
    page = (out / "report.html").read_text()
    assert 'class="summary-policy-planning"' in page and 'class="summary-policy-closed-loop"' in page
    assert "NWM + NoMaD x16" in page
