"""`arforcing demo`: the whole experiment on the embedded world, stage by stage, resumable.

Layout of the run directory DIR::

    demo.json              the profile the directory was made with (a different one is refused)
    data/                  the world's datasets (GNM/NWM format, splits, eval indices, world/ maps)
    tokenizer/             the learned VAE (only when the profile's tokenizer is learned-vae)
    latents/<env>/         latent cache of every environment
    world_metrics/         inverse-dynamics and feature models of the evaluation (real training frames only)
    configs/<run>.yaml     the trainer config of every run (`arforcing train --config` reproduces it)
    runs/pretrain_s<k>/    parallel pretraining of seed k (the "NWM checkpoint" of the fork; only
                           pretrain_s0 when the profile shares one pretraining across seeds)
    runs/<arm>_s<k>/       every arm, forked from pretrain_s<k> or pretrain_s0 (or from scratch)
    eval/<run>/            visual_*.json, plan_*.json, closed_loop_*.json of each evaluated run
    stages/*.json          stage markers (see stages.py)
    summary.json           means, CIs and paired differences (see summary.py); per-stage timing
    report.html            the HTML report (arforcing.report)

Stages: world -> tokenizer -> latents -> world_metrics -> pretrain (per seed) -> arms (per seed) -> eval (per run)
-> summary -> report. Each stage is skipped when its marker is valid (stages.py) and resumes
inside when it was interrupted (trainer checkpoints, evaluation shards, latent-cache flags).
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Callable

import torch

from arforcing.demo import training as tr
from arforcing.demo.evaluate import EvalTarget, build_suite, evaluate_run, plan_cost_name
from arforcing.demo.profiles import DemoProfile, profile_dict
from arforcing.demo.run_dir import check_run_dir
from arforcing.demo.stages import StagePlan, StageRunner
from arforcing.demo.summary import TRAIN_GROUP, EvalRun, build_summary
from arforcing.utils.io import atomic_write_json



def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def environments(p: DemoProfile) -> tuple[list[str], list[str]]:
    """(training environments, held-out environments) of the profile's world."""
    from arforcing.world.presets import get_env, get_preset

    names = list(p.world.envs or get_preset(p.world.preset).envs)
    return [n for n in names if not get_env(n).heldout], [n for n in names if get_env(n).heldout]


class Demo:
    """One demo run; `run()` executes the stages (see module docstring)."""

    def __init__(self, out: str | Path, p: DemoProfile, *, progress: bool = True, log: Callable[[str], None] = _log):
        self.out, self.p, self.progress, self.log = Path(out), p, progress, log
        self.root, self.latents = self.out / "data", self.out / "latents"
        self.train_envs, self.heldout_envs = environments(p)
        if not self.train_envs:
            raise ValueError(f"profile {p.name!r}: the world has no training environment")
        self.seeds = list(range(p.seeds))
        self._suite = None

    # ------------------------------------------------------------------ stage list and budgets
    def run_names(self) -> list[tuple[str, int, object]]:
        """(run name, seed, arm or None) of every trained run, in training order."""
        runs = [(f"pretrain_s{s}", s, None) for s in self.pretrain_seeds()]
        for k, s in enumerate(self.seeds):
            runs += [(f"{a.name}_s{s}", s, a) for a in self.p.arms_for_seed(k)]
        return runs

    def eval_names(self) -> list[str]:
        """Evaluation directories: `ARM_sSEED` (`pretrain_sSEED` for the fork point), then under each sampler
        variant `ARM@VARIANT_sSEED` (the run ARM_sSEED evaluated with the variant's sampler)."""
        names = [n for n, _, a in self.run_names() if a is not None]
        if self.p.eval.eval_fork_point:
            names = [f"pretrain_s{s}" for s in self.pretrain_seeds()] + names
        core = [a.name for a in self.p.arms if a.role == "core"] + ["pretrained"]
        variants = []
        for v in self.p.sampler_variants:
            seeds = self.seeds[:v.seeds] if v.seeds else self.seeds
            for n in names:
                run, seed = n.rsplit("_s", 1)
                if int(seed) in seeds and self._arm_of(n) in (v.arms or core):
                    variants.append(f"{run}@{v.name}_s{seed}")
        return names + variants

    def _split(self, name: str):
        """An evaluation name -> (its run's name, its sampler variant or None)."""
        run, seed = name.rsplit("_s", 1)
        if "@" not in run:
            return name, None
        run, variant = run.split("@", 1)
        return f"{run}_s{seed}", next(v for v in self.p.sampler_variants if v.name == variant)

    def pretrain_seeds(self) -> list[int]:
        return self.seeds[:1] if self.p.shared_pretrain else self.seeds

    def pretrain_of(self, seed: int) -> str:
        """The pretraining run that seed `seed`'s arms fork from."""
        return f"pretrain_s{self.seeds[0] if self.p.shared_pretrain else seed}"

    def plans(self) -> list[StagePlan]:
        b = self.p.budget_s
        runs = self.run_names()
        arm_runs = [(n, a) for n, _, a in runs if a is not None]
        weight = {n: (self.p.train.pretrain_steps + self.p.train.fork_steps if a.init == "scratch"
                      else self.p.train.fork_steps) for n, a in arm_runs}
        total_w = sum(weight.values()) or 1
        evals = self.eval_names()
        plans = [StagePlan("world", "world", b.get("world", 60)),
                 StagePlan("tokenizer", "tokenizer", b.get("tokenizer", 1)),
                 StagePlan("latents", "latents", b.get("latents", 30)),
                 StagePlan("world_metrics", "world_metrics", b.get("world_metrics", 100))]
        pretrain_share = b.get("pretrain", 60) / len(self.pretrain_seeds())
        plans += [StagePlan(f"train_{n}", "pretrain", pretrain_share) for n, _, a in runs if a is None]
        plans += [StagePlan(f"train_{n}", "arms", b.get("arms", 60) * weight[n] / total_w) for n, _ in arm_runs]
        plans += [StagePlan(f"eval_{n}", "eval", b.get("eval", 60) / len(evals)) for n in evals]
        if self.p.eval.policy_steps > 0:
            plans += [StagePlan("train_policies", "policies", b.get("policies", 600) * 2 / 3),
                      StagePlan("eval_policies", "policies", b.get("policies", 600) / 3)]
        report = b.get("report", 10)
        plans += [StagePlan("summary", "report", report / 2), StagePlan("report", "report", report / 2)]
        return plans

    # ------------------------------------------------------------------ stages
    def _world(self) -> tuple[dict, list]:
        from arforcing.data.check import check_dataset
        from arforcing.world.generate import GenerateConfig, generate

        w = self.p.world
        cfg = GenerateConfig(out=self.root, preset=w.preset, envs=w.envs, trajectories=w.trajectories, frames=w.frames,
                             size=w.size, seed=w.seed, overwrite=True, progress=self.progress)
        manifest_file = self.root / "world" / "manifest.json"
        reused = manifest_file.is_file() and _manifest_matches(json.loads(manifest_file.read_text()), cfg)
        if reused:
            self.log(f"world: {self.root} already holds these datasets; checking them")
        else:
            generate(cfg)
        manifest = json.loads(manifest_file.read_text())
        problems = []
        for env in manifest["envs"]:
            report = check_dataset(self.root, env, context_size=self.p.model.context_size, horizon=1)
            if not report.ok:
                problems.append(report.format())
        if problems:
            raise ValueError(f"{self.root}: the generated datasets fail `data check`:\n" + "\n".join(problems))
        envs = {k: {f: v[f] for f in ("role", "train", "test", "eval_entries")} for k, v in manifest["envs"].items()}
        # (whether the datasets were reused is logged, not returned: later stages' inputs must not change)
        return {"envs": envs, "eval_horizon": manifest["eval_horizon"], "size": manifest["size"]}, [manifest_file]

    def tokenizer(self):
        from arforcing.tokenizers import get_tokenizer

        t = self.p.tokenizer
        if t.name == "pixel":
            return get_tokenizer("pixel", resolution=t.resolution)
        return get_tokenizer(t.name, path=str(self.out / "tokenizer"))

    def _tokenizer_stage(self) -> tuple[dict, list]:
        t = self.p.tokenizer
        if t.name == "pixel":
            return {"name": "pixel", "identity": self.tokenizer().identity(), "path": ""}, []
        if t.name != "learned-vae":
            raise ValueError(f"tokenizer.name = {t.name!r}: the demo supports pixel or learned-vae")
        from arforcing.tokenizers.learned_vae import LearnedVAEConfig
        from arforcing.tokenizers.train_vae import VAETrainConfig, train_learned_vae

        # the same call as `arforcing tokenizer train --data DIR/data --datasets <train envs> --out DIR/tokenizer
        # --size S --steps N --batch-size B --lr LR --seed 0 --channels C --latent-channels L --kl-weight K
        # --edge-weight E --max-frames M --force` with the profile's values
        model_cfg = LearnedVAEConfig(block_out_channels=tuple(t.vae_channels), latent_channels=t.vae_latent_channels,
                                     layers_per_block=1, norm_num_groups=8)
        cfg = VAETrainConfig(steps=t.vae_steps, batch_size=t.vae_batch_size, lr=t.vae_lr, seed=0,
                             kl_weight=t.vae_kl_weight, edge_weight=t.vae_edge_weight)
        train_learned_vae(self.root, self.train_envs, self.out / "tokenizer", size=t.image_size, model_cfg=model_cfg,
                          cfg=cfg, max_frames=t.vae_max_frames, force=True, log=self.log)
        tok = self.tokenizer()
        return {"name": t.name, "identity": tok.identity(), "path": str(self.out / "tokenizer")}, [self.out / "tokenizer"]

    def _latents_stage(self) -> tuple[dict, list]:
        from arforcing.data.format import DatasetPaths
        from arforcing.data.latent_cache import build_latent_cache

        tok = self.tokenizer()
        outs, frames = [], 0
        for env in self.train_envs + self.heldout_envs:
            cache = build_latent_cache(DatasetPaths(self.root, env), tok, self.p.tokenizer.image_size, self.latents / env,
                                       dtype=self.p.tokenizer.cache_dtype, progress=self.progress, log=self.log)
            frames += cache.meta["n_frames"]
            outs.append(self.latents / env / "meta.json")
        return {"frames": frames, "latent_shape": list(tok.latent_shape(self.p.tokenizer.image_size)),
                "tokenizer": tok.identity()}, outs

    def _train_stage(self, name: str, seed: int, arm) -> tuple[dict, list]:
        tok = self.tokenizer()
        pretrain = str(self.out / "runs" / self.pretrain_of(seed))
        init = self._parent_run(seed, arm)
        cfg = tr.run_config(self.p, arm=arm, seed=seed, root=self.root, latents=self.latents,
                            tokenizer_path=str(self.out / "tokenizer") if self.p.tokenizer.name != "pixel" else "",
                            latent_shape=tr.latent_geometry(self.p, tok), train_envs=self.train_envs,
                            init_path=str(self.out / "runs" / init) if init else "", pretrain_path=pretrain,
                            progress=self.progress)
        run_dir = self.out / "runs" / name
        result = tr.train_run(cfg, run_dir, self.out / "configs" / f"{name}.yaml")
        return result, [run_dir / "checkpoints" / "latest"]

    def _parent_run(self, seed: int, arm) -> str:
        """The run an arm forks from: the seed's pretraining, another arm's run of the seed, or none."""
        if arm is None or arm.init == "scratch":
            return ""
        return self.pretrain_of(seed) if arm.init == "pretrain" else f"{arm.init}_s{seed}"

    def _world_metrics_stage(self) -> tuple[dict, list]:
        """The inverse-dynamics and feature models of the evaluation, trained on the training environments."""
        steps = self.p.eval.world_metrics_steps
        if steps <= 0:
            return {"digest": ""}, []
        from arforcing.metrics.world_metrics import train_world_metrics

        out = self.out / "world_metrics"
        wm = train_world_metrics(self.root, self.train_envs, out, seed=0, image_size=self.p.tokenizer.image_size,
                                 stride=4 // self.p.eval.rollout_fps, steps=steps, log=self.log)
        return {"digest": wm.world_digest}, [out / "world_metrics.json"]

    def _world_metrics_dir(self) -> str:
        return str(self.out / "world_metrics") if self.world_metrics.get("digest") else ""

    def suite(self):
        if self._suite is None:
            self._suite = build_suite(self.p)
        return self._suite

    def targets(self, eval_horizon: int) -> list[EvalTarget]:
        envs = [(e, False) for e in self.train_envs]
        if self.p.eval.heldout:
            envs += [(e, True) for e in self.heldout_envs]
        return [EvalTarget(e, h, eval_horizon, tuple(self.train_envs) if h else ()) for e, h in envs]

    def _eval_stage(self, name: str, seed: int, eval_horizon: int) -> tuple[dict, list]:
        from arforcing.context import ContextUpdate

        eval_dir = self.out / "eval" / name
        run, variant = self._split(name)
        arm_name = self._arm_of(run)
        arm = self.p.arm(arm_name) if arm_name != "pretrained" else None
        update = ContextUpdate(noise_t=arm.eval_context_noise_t if arm else 0)
        plan = not self.p.eval.plan_arms or arm_name in self.p.eval.plan_arms
        p, sampler, steps = self.p, arm.eval_sampler if arm else "", arm.eval_steps if arm else ""
        if variant is not None:  # the same run in rollout mode under the variant's sampler, no planning
            e = p.eval
            horizons = tuple(h for h in e.horizons_s if not variant.max_horizon_s or h <= variant.max_horizon_s)
            p = replace(p, eval=replace(e, modes=("rollout",), horizons_s=horizons, samples=variant.samples or e.samples,
                                        action_response_max_s=min(e.action_response_max_s or max(horizons),
                                                                  max(horizons))))
            plan, sampler, steps = False, variant.sampler or e.sampler, variant.steps or e.steps
        result = evaluate_run(p, self.out / "runs" / run, eval_dir, self.root, self.targets(eval_horizon), seed,
                              self.suite(), update=update, plan=plan, sampler=sampler, steps=steps,
                              world_metrics=self._world_metrics_dir(), progress=self.progress,
                              command=f"arforcing demo --out {self.out} --profile {self.p.name} --seeds {self.p.seeds}")
        return result, [eval_dir / f for f in result["files"]]

    # ------------------------------------------------------------------ the run
    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        check_run_dir(self.out, self.p)
        torch.set_num_threads(self.p.train.num_threads)
        runner = StageRunner(self.out, self.plans(), log=self.log)
        world = runner.run("world", {"world": self.p.world}, self._world)
        tok = runner.run("tokenizer", {"tokenizer": self.p.tokenizer, "world": world}, self._tokenizer_stage)
        lat = runner.run("latents", {"tokenizer": tok, "world": world, "dtype": self.p.tokenizer.cache_dtype},
                         self._latents_stage)
        metrics_inputs = {"world": world, "steps": self.p.eval.world_metrics_steps,
                          "image_size": self.p.tokenizer.image_size, "fps": self.p.eval.rollout_fps}
        self.world_metrics = runner.run("world_metrics", metrics_inputs, self._world_metrics_stage)
        trained: dict[str, dict] = {}
        for name, seed, arm in self.run_names():
            parent = trained.get(self._parent_run(seed, arm), {})
            inputs = {"model": self.p.model, "train": self.p.train, "arm": arm, "seed": seed, "latents": lat,
                      "parent": parent.get("checkpoint")}
            trained[name] = runner.run(f"train_{name}", inputs,
                                       lambda n=name, s=seed, a=arm: self._train_stage(n, s, a))
        evaluated = {}
        for name in self.eval_names():
            seed = int(name.rsplit("_s", 1)[1])
            run, variant = self._split(name)
            inputs = {"eval": self.p.eval, "trained": trained[run], "world": world,
                      "world_metrics": self.world_metrics}
            if variant is not None:
                inputs["sampler_variant"] = variant
            evaluated[name] = runner.run(f"eval_{name}", inputs,
                                         lambda n=name, s=seed: self._eval_stage(n, s, world["eval_horizon"]))
        if self.p.eval.policy_steps > 0:
            evaluated["policies"] = self._policy_stages(runner, world, trained)
        summary_inputs = {"evaluated": evaluated, "trained": trained, "contrasts": self.p.contrasts}
        runner.run("summary", summary_inputs,
                   lambda: self._summary_stage(trained, runner, evaluated.get("policies")))
        runner.run("report", summary_inputs, self._report_stage)
        summary = json.loads((self.out / "summary.json").read_text())
        if any(r.status == "ran" for r in runner.records.values()):
            summary["timing"] = runner.timing()  # now including the report stage
            atomic_write_json(self.out / "summary.json", summary)
        return summary

    def _policy_stages(self, runner: StageRunner, world: dict, trained: dict) -> dict:
        from arforcing.demo import policies

        pol_dir, ref = self.out / "policies", f"parallel_s{self.seeds[0]}"
        pol = runner.run("train_policies", {"steps": self.p.eval.policy_steps, "world": world},
                         lambda: policies.train_policies(self.p, self.root, pol_dir, self.train_envs,
                                                         progress=self.progress))
        envs = [t.dataset for t in self.targets(world["eval_horizon"])]
        inputs = {"eval": self.p.eval, "policies": pol, "world_model": trained[ref]}
        return runner.run("eval_policies", inputs, lambda: policies.evaluate_policies(
            self.p, self.root, pol_dir, self.out / "runs" / ref, self.out / "eval" / "policies", envs,
            plan_cost_name(self.p, self.suite()), progress=self.progress))

    def _arm_of(self, name: str) -> str:
        """The arm of a run or evaluation name: `ar_L8_s0` -> ar_L8, `pretrain@trailing4_s0` -> pretrained@trailing4."""
        run, _, variant = name.rsplit("_s", 1)[0].partition("@")
        arm = "pretrained" if run == "pretrain" else run
        return f"{arm}@{variant}" if variant else arm

    def _summary_stage(self, trained: dict, runner: StageRunner, policies: dict | None = None) -> tuple[dict, list]:
        runs = [EvalRun(self._arm_of(n), int(n.rsplit("_s", 1)[1]), self.out / "eval" / n) for n in self.eval_names()]
        groups = {e: [e] for e in self.train_envs}
        if len(self.train_envs) > 1:
            groups[TRAIN_GROUP] = list(self.train_envs)
        if self.p.eval.heldout:
            groups.update({e: [e] for e in self.heldout_envs})
        from arforcing.diffusion.respace import chain_timesteps

        steps = self.p.diffusion.diffusion_steps
        summary = build_summary(runs, groups, reference="parallel", contrasts=self.p.contrasts, seed=0,
                                n_boot=self.p.eval.n_boot,
                                extra={"profile": profile_dict(self.p), "arms": self._arms_block(trained),
                                       # the model timesteps of one frame's sampler, first to last
                                       "sampler_timesteps": chain_timesteps(steps, self.p.eval.steps),
                                       "plan_sampler_timesteps": chain_timesteps(steps, self.p.eval.plan_steps),
                                       "timing": runner.timing(), "notes": self._notes()})
        if policies:  # the 2 s table's policy rows (GNM, NoMaD, NWM + NoMaD xN)
            from arforcing.demo.policies import policy_rows

            where = self.out / "eval" / "policies"
            summary["policy_planning"] = {"world_model": policies["world_model"],
                                          "rows": policy_rows(where, policies["files"])}
            if policies.get("closed_loop_files"):  # each policy driving the simulator
                summary["policy_closed_loop"] = policy_rows(where, policies["closed_loop_files"])
        atomic_write_json(self.out / "summary.json", summary)
        return {"runs": len(runs)}, [self.out / "summary.json"]

    def _notes(self) -> list[str]:
        """What a reader of the numbers must know about how they were made."""
        p, notes = self.p, []
        trained_s = max(abs(p.train.min_goal), abs(p.train.max_goal)) / 4
        beyond = [h for h in p.eval.horizons_s if h > trained_s]
        if "time" in p.eval.modes and beyond:
            notes.append(f"time mode at {', '.join(f'{h:g}' for h in beyond)} s is beyond the parallel training "
                         f"offsets (|goal| <= {trained_s:g} s = train.max_goal frames at 4 fps): extrapolation")
        if self.heldout_envs and p.eval.heldout:
            notes.append(f"held-out {', '.join(self.heldout_envs)}: no training split of its own; its mean_frame "
                         f"baseline is the pooled mean frame of the training environments ({', '.join(self.train_envs)})")
        notes.append(f"{p.eval.samples} observations per environment and mode, {p.eval.plan_samples} planning "
                     f"samples and {p.eval.closed_loop_episodes} closed-loop episode(s) per environment and horizon "
                     f"per seed; {p.seeds} seed(s)")
        if p.shared_pretrain and p.seeds > 1:
            notes.append("one pretraining (seed 0) is the fork point of every seed's arms, as the paper fine-tunes "
                         "one NWM checkpoint: the CIs over seeds cover the fine-tuning's variation, not the base's")
        if p.eval.plan_arms:
            notes.append(f"planning and closed loop for {', '.join(p.eval.plan_arms)} only")
        manifest = self.root / "world" / "manifest.json"
        needed = int(round(max(p.eval.horizons_s) * 4))
        guaranteed = json.loads(manifest.read_text())["eval_horizon"] if manifest.is_file() else needed
        if guaranteed < needed:
            notes.append(f"the world's eval index guarantees {guaranteed} future "
                         f"frames, fewer than the {needed} the {max(p.eval.horizons_s):g} s horizon needs: the visual "
                         "evaluation uses a generated index instead (every 16th frame of each test trajectory with "
                         "that many future frames)")
        return notes

    def _arms_block(self, trained: dict) -> dict:
        out: dict = {}
        for name, seed, arm in self.run_names():
            key = arm.name if arm is not None else "pretrained"
            entry = out.setdefault(key, {"label": arm.label if arm else "pretraining (fork point)",
                                         "spec": profile_dict(arm) if arm else None, "runs": {}})
            entry["runs"][f"s{seed}"] = trained[name]
        forked = [r for n, _, a in self.run_names() if a is not None and a.init == "pretrain" and a.budget == "forwards"
                  for r in [trained[n]]]
        out["_matched_compute"] = {
            "forward_passes": sorted({r["forward_passes"] for r in forked}),
            "frames_per_step_equal": len({r["frames_per_step"] for r in forked}) <= 1,
            "note": "forked arms: the same supervised frames per optimizer step, and the same model forwards in all "
                    "(gradient + no-grad, as each objective counts them): a schedule with extra no-grad forwards "
                    "runs fewer steps; CPU-seconds per run are in timing. Arms budgeted otherwise (ArmSpec.budget: "
                    "optimizer steps, generator updates) or forked from another arm are left out of this set",
        }
        return out

    def _report_stage(self) -> tuple[dict, list]:
        from arforcing.report.html import write_report

        names = self.eval_names()
        labels = [f"{self._arm_of(n)} s{n.rsplit('_s', 1)[1]}" for n in names]
        # paired per-run comparisons: each run against its own seed's continued-parallel run
        # (all pairs would be quadratic in the 12 runs of `full`)
        pairs = [(lab, f"parallel{'@' + v.name if v else ''} s{n.rsplit('_s', 1)[1]}")
                 for n, lab in zip(names, labels) for v in [self._split(n)[1]]
                 if self._arm_of(self._split(n)[0]) != "parallel"]
        # the training image log of every run whose schedule shows frames (AR Forcing, Self Forcing)
        logged = [n for n, _, _ in self.run_names() if (self.out / "runs" / n / "images").is_dir()]
        path = write_report([self.out / "eval" / n for n in names] + [self.out / "runs" / n for n in logged],
                            self.out / "report.html", labels=labels + [f"{n} (training)" for n in logged],
                            title=f"arforcing demo: profile {self.p.name}, {self.p.seeds} seed(s)",
                            summary=self.out / "summary.json", pairs=pairs)
        return {"report": str(path)}, [path]


def _manifest_matches(manifest: dict, cfg) -> bool:
    """Does the world on disk have exactly the sizes `cfg` asks for?"""
    r = cfg.resolved
    try:
        same = (manifest.get("seed") == cfg.seed and manifest.get("frames") == r.frames
                and manifest.get("size", [None])[0] == r.size and sorted(manifest["envs"]) == sorted(r.envs))
        for name, e in manifest["envs"].items():
            want = r.heldout_trajectories if e["role"] == "heldout" else r.trajectories
            same = same and e["trajectories"] == want
    except (KeyError, TypeError):
        return False
    return bool(same)


def run_demo(out: str | Path, profile: DemoProfile, *, progress: bool = True, log: Callable[[str], None] = _log) -> dict:
    """Run (or resume) the demo into `out`; returns the summary dict (also DIR/summary.json)."""
    return Demo(out, profile, progress=progress, log=log).run()
