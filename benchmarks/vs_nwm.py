"""Our code next to NWM's own code: same weights, same inputs, one process, interleaved repeats.

    python benchmarks/vs_nwm.py --nwm-src DIR [--json] [--device cpu|cuda] [--size cpu|xl]

DIR is a checkout of facebookresearch/nwm (CC BY-NC 4.0). It is imported at run time from DIR
(`sys.path`), never copied into this repository; it needs `timm` (NWM's layers), `lpips`,
`diffusers`, `evo`, `torcheval`, `matplotlib` and `pyyaml` importable (`pip install timm evo torcheval`;
`dreamsim`, which NWM imports for a metric the planner never calls, is replaced by a placeholder
that raises on use when it is not installed).

Rows (one JSON line each with --json; `ratio` = ours_s / nwm_s, below 1 = we are faster; wall
medians, and the same for process CPU time in `ours_cpu_s` / `nwm_cpu_s` / `cpu_ratio`):
- `forward`: one CDiT forward, NWM's `models.CDiT` against ours holding its state_dict.
- `frame`: one generated frame from pixel context: NWM's `isolated_nwm_infer.model_forward_wrapper`
  (VAE-encode the context, `p_sample_loop`, decode, clip) against our encode -> `rollout` -> decode,
  at NWM's DDPM-250, and our default DDIM-10 next to the same NWM number.
- `plan`: one CEM decision (120 candidates, top 5, 3 repeats, 8 frames, 1 iteration) plus the
  rollout of the chosen plan and its LPIPS: NWM's `planning_eval.WM_Planning_Evaluator.
  generate_actions` against our `plan_open_loop`. NWM's evaluator constructor needs its torchrun
  launcher, a checkpoint on disk and hub downloads, so we build the object without it
  (`object.__new__`) and set the attributes `generate_actions` reads: the model (plain, no DDP or
  torch.compile), its diffusion, the VAE and the LPIPS module; `generate_actions` itself and
  everything it calls (`autoregressive_rollout`, `model_forward_wrapper`, `p_sample_loop`) run
  unmodified. Both sides use the same pixel-roundtrip context update as NWM.
- `plan_error`: the equal-error condition. The goal image is the model's own prediction for a
  known decision z* (the prior mean plus one prior std in every coordinate); both planners (equal
  sampler settings, then ours at our defaults) plan towards it over several seeds, and the row
  reports each one's final-position error to z*'s endpoint, next to the error of not planning
  (the prior mean's endpoint: `prior_mean_error`).
  NWM draws from the global RNG (seeded per repeat); ours from an explicit generator with the
  same seed, so the two see different noise: "match" means the errors agree within their spread.

Weights are random (speed does not depend on their values), drawn N(0, 0.02^2) everywhere because
NWM's init zeroes the output layer (every candidate would then cost the same). The VAE is a
diffusers AutoencoderKL with random weights: on CPU a small 4-level one (8x downsampling like
SD's), on CUDA SD-VAE's architecture (`--vae-path DIR` loads real weights instead). The LPIPS
module is `lpips.LPIPS(net="alex")` with a random AlexNet trunk (the real cost's compute), shared
by both sides. On CUDA both sides run under bf16 autocast, as NWM's scripts do.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from argparse import Namespace
from pathlib import Path
from types import SimpleNamespace

import torch

SIZES = {  # model; latent side of the forward row and of the frame/plan rows; plan sampler steps
    "cpu": dict(depth=2, hidden=128, heads=4, forward_latent=16, latent=4, forward_batch=8, plan_steps=10,
                vae="tiny"),
    "xl": dict(depth=28, hidden=1152, heads=16, forward_latent=28, latent=28, forward_batch=16, plan_steps=25,
               vae="sd"),
}
CONTEXT = 4


def load_nwm(src: str | Path) -> SimpleNamespace:
    """Import NWM's modules from a checkout (their config files are read relative to its root)."""
    src = Path(src).resolve()
    if not (src / "planning_eval.py").is_file() or not (src / "models.py").is_file():
        raise FileNotFoundError(f"--nwm-src {src}: not a facebookresearch/nwm checkout "
                                "(no models.py / planning_eval.py)")
    sys.path.insert(0, str(src))
    stubs = _stub_unused_imports()
    cwd = os.getcwd()
    os.chdir(src)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mods = {name: importlib.import_module(name)
                    for name in ("models", "diffusion", "isolated_nwm_infer", "planning_eval")}
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(f"--nwm-src {src}: NWM's code needs the package {err.name!r} "
                                  f"(pip install {err.name})") from err
    finally:
        os.chdir(cwd)
        for name in stubs:
            del sys.modules[name]
    for name, mod in mods.items():
        if not str(Path(mod.__file__).resolve()).startswith(str(src)):
            raise ImportError(f"module {name!r} resolved to {mod.__file__}, not to the NWM checkout {src}")
    return SimpleNamespace(src=src, **mods)


def _stub_unused_imports() -> list[str]:
    """`planning_eval` imports `isolated_nwm_eval`, which imports `dreamsim` at module level for a
    metric the planner never calls; when it is not installed, a placeholder that raises on use
    stands in while NWM's modules are imported."""
    import importlib.util
    from types import ModuleType

    stubs = []
    if importlib.util.find_spec("dreamsim") is None:
        mod = ModuleType("dreamsim")

        def dreamsim(*args, **kwargs):
            raise RuntimeError("dreamsim is not installed (a placeholder stood in for NWM's unused import)")

        mod.dreamsim = dreamsim
        sys.modules["dreamsim"] = mod
        stubs.append("dreamsim")
    return stubs


def build_models(nwm, size: dict, device: torch.device, latent: int, seed: int = 0):
    """NWM's CDiT with random weights and ours holding the same state_dict."""
    from arforcing.models.cdit import CDiT

    torch.manual_seed(seed)
    kw = dict(input_size=latent, context_size=CONTEXT, patch_size=2, in_channels=4,
              hidden_size=size["hidden"], depth=size["depth"], num_heads=size["heads"])
    theirs = nwm.models.CDiT(**kw)
    with torch.no_grad():
        for p in theirs.parameters():
            p.normal_(0.0, 0.02)
    ours = CDiT(**kw)
    ours.load_state_dict(theirs.state_dict(), strict=True)
    return theirs.to(device).eval(), ours.to(device).eval()


def build_vae(kind: str, device: torch.device, path: str | None = None, seed: int = 0):
    from diffusers import AutoencoderKL

    if path:
        return AutoencoderKL.from_pretrained(path).to(device).eval()
    torch.manual_seed(seed)
    if kind == "sd":  # SD-VAE's architecture (diffusers' defaults for sd-vae-ft-ema)
        vae = AutoencoderKL(block_out_channels=(128, 256, 512, 512), layers_per_block=2, latent_channels=4,
                            down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4)
    else:
        vae = AutoencoderKL(block_out_channels=(4, 4, 4, 4), layers_per_block=1, latent_channels=4, norm_num_groups=4,
                            down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4)
    return vae.to(device).eval().requires_grad_(False)


def lpips_module(device: torch.device):
    import lpips

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return lpips.LPIPS(net="alex", pretrained=True, pnet_rand=True, verbose=False).to(device).eval()


def interleaved(fns: dict, repeats: int, warmup: bool = True) -> dict[str, float]:
    """Median wall seconds (`name`) and process CPU seconds (`name/cpu`) of each function over
    `repeats` rounds, alternating the order each round. On a shared CPU machine the CPU time is
    the load-independent number (one intra-op thread: CPU time = compute time)."""
    names, times = list(fns), {n: [] for n in fns}
    cpu = {n: [] for n in fns}
    for n in names if warmup else ():
        fns[n]()
    for r in range(repeats):
        for n in (names if r % 2 == 0 else names[::-1]):
            _sync()
            t0, c0 = time.perf_counter(), time.process_time()
            fns[n]()
            _sync()
            times[n].append(time.perf_counter() - t0)
            cpu[n].append(time.process_time() - c0)
    out = {n: statistics.median(v) for n, v in times.items()}
    out.update({f"{n}/cpu": statistics.median(v) for n, v in cpu.items()})
    return out


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


class Bench:
    """Everything both sides share: models, VAE, tokenizer, LPIPS, inputs."""

    def __init__(self, nwm, args, device: torch.device):
        from arforcing.tokenizers.sd_vae import SD_VAE_SCALE, AutoencoderKLTokenizer

        self.nwm, self.args, self.device = nwm, args, device
        self.size = dict(SIZES[args.size])
        self.theirs, self.ours = build_models(nwm, self.size, device, self.size["latent"])
        self.vae = build_vae(self.size["vae"], device, args.vae_path)
        self.tok = AutoencoderKLTokenizer(self.vae, name="bench-vae", scale=SD_VAE_SCALE, device=device,
                                          batch_size=512)
        self.lpips = lpips_module(device)
        self.image = self.size["latent"] * 8
        g = torch.Generator().manual_seed(1)
        self.obs = (torch.rand(1, CONTEXT, 3, self.image, self.image, generator=g) * 2 - 1).to(device)
        self.amp = (torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda"
                    else contextlib.nullcontext())

    def settings(self, latent: int | None = None, **extra) -> dict:
        s, latent = self.size, latent or self.size["latent"]
        return {"device": str(self.device), "model": f"CDiT depth {s['depth']} width {s['hidden']} heads {s['heads']}",
                "latent": [4, latent, latent], "image": latent * 8, "context": CONTEXT,
                "dtype": "bf16 autocast" if self.device.type == "cuda" else "float32",
                "threads": torch.get_num_threads(), "repeats": self.args.repeats, **extra}

    # ---------------------------------------------------------------- forward
    def forward_row(self) -> dict:
        n, b, d = self.size["forward_latent"], self.size["forward_batch"], self.device
        theirs, ours = build_models(self.nwm, self.size, d, n)
        g = torch.Generator().manual_seed(2)
        x = torch.randn(b, 4, n, n, generator=g).to(d)
        x_cond = torch.randn(b, CONTEXT, 4, n, n, generator=g).to(d)
        t = torch.randint(0, 1000, (b,), generator=g).to(d)
        y, rel_t = (torch.rand(b, 3, generator=g) * 2 - 1).to(d), torch.full((b,), 1 / 128, device=d)

        def run(model):
            with torch.no_grad(), self.amp:
                if model is ours:  # the same work: NWM's forward embeds the context and action too
                    return ours(x, t, ours.condition(x_cond, y, rel_t))
                return theirs(x, t, y, x_cond, rel_t)

        diff = (run(ours).float() - run(theirs).float()).abs().max().item()
        sec = interleaved({"ours": lambda: run(ours), "nwm": lambda: run(theirs)}, self.args.repeats)
        return _row("forward", sec, self.settings(latent=n, batch=b, max_abs_diff=diff))

    # ---------------------------------------------------------------- frame
    def nwm_frame(self, diffusion):
        delta = torch.zeros(1, 1, 3, device=self.device)
        return self.nwm.isolated_nwm_infer.model_forward_wrapper(
            (self.theirs, diffusion, self.vae), self.obs, delta, 1, self.size["latent"], self.device, CONTEXT)

    def our_frame(self, sampler: str, steps: int, diffusion):
        from arforcing.rollout import rollout

        g = torch.Generator(device=self.device).manual_seed(0)
        with torch.no_grad(), self.amp:
            x_cond = self.tok.encode(self.obs[0], generator=g)[None]
            lat = rollout(self.ours, diffusion, x_cond, torch.zeros(1, 1, 3, device=self.device), 1 / 128,
                          sampler=sampler, steps=steps, generator=g, return_all=False)
            return self.tok.decode(lat).clamp(-1, 1)

    def frame_rows(self) -> list[dict]:
        from arforcing.diffusion import create_diffusion

        theirs_250, ours_base = self.nwm.diffusion.create_diffusion("250"), create_diffusion("")
        sec = interleaved({"ours_ddpm": lambda: self.our_frame("ddpm", 250, ours_base),
                           "ours_ddim": lambda: self.our_frame("ddim", 10, ours_base),
                           "nwm": lambda: self.nwm_frame(theirs_250)}, self.args.repeats)
        return [_row("frame", _pick(sec, "ours_ddpm", "nwm"),
                     self.settings(batch=1, ours_sampler="ddpm-250", nwm_sampler="ddpm-250")),
                _row("frame", _pick(sec, "ours_ddim", "nwm"),
                     self.settings(batch=1, ours_sampler="ddim-10 (our default)", nwm_sampler="ddpm-250"))]

    # ---------------------------------------------------------------- plan
    def nwm_planner(self, steps: int, out_dir: str):
        pe = self.nwm.planning_eval
        ev = object.__new__(pe.WM_Planning_Evaluator)
        ev.args = Namespace(num_samples=120, rollout_stride=1, plot=False, save_preds=False, datasets="recon")
        ev.device, ev.model, ev.vae, ev.loss_fn = self.device, self.theirs, self.vae, self.lpips
        ev.diffusion = self.nwm.diffusion.create_diffusion(str(steps))
        ev.num_samples, ev.topk, ev.opt_steps, ev.num_repeat_eval = 120, 5, 1, 3
        ev.action_dim, ev.latent_size, ev.num_cond = 3, self.size["latent"], CONTEXT

        def plan(goal_image: torch.Tensor, seed: int) -> torch.Tensor:
            torch.manual_seed(seed)
            with torch.no_grad(), self.amp:
                pos, _ = ev.generate_actions(out_dir, "recon", torch.zeros(1, 1), self.obs, goal_image[:, None],
                                             torch.zeros(1, 8, 2), 8)
            return pos[0, -1].float().cpu()

        return plan

    def our_planner(self, sampler: str, steps: int, pixel_roundtrip: bool):
        from arforcing.context import ContextUpdate
        from arforcing.diffusion import create_diffusion
        from arforcing.planning.cem import CEMConfig, plan_open_loop, rollout_predictor
        from arforcing.planning.costs import build_cost
        from arforcing.planning.parameterization import get_parameterization, plan_prior

        predict = rollout_predictor(self.ours, create_diffusion(""), sampler=sampler, steps=steps,
                                    update=ContextUpdate(pixel_roundtrip=pixel_roundtrip), tokenizer=self.tok)
        cost = build_cost("lpips", decode=self.tok.decode, lpips_module=self.lpips, device=self.device,
                          batch_size=120)
        param, prior = get_parameterization("nwm", 8), plan_prior("recon")

        def plan(goal_image: torch.Tensor, seed: int) -> torch.Tensor:
            g = torch.Generator(device=self.device).manual_seed(seed)
            with torch.no_grad(), self.amp:
                x_cond = self.tok.encode(self.obs[0], generator=g)[None]
                goal = cost.goal_from_image(goal_image)[:, None]
                res = plan_open_loop(predict, cost, param, CEMConfig(120, 5, 3, 1), x_cond, goal, prior, g)
            return res.positions[0, -1].float().cpu()

        return plan

    def goal_for(self, z_star: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's own frame 8 for decision z* (NWM parameterisation) and z*'s endpoint."""
        from arforcing.context import ContextUpdate
        from arforcing.diffusion import create_diffusion
        from arforcing.planning.parameterization import get_parameterization
        from arforcing.rollout import rollout

        param = get_parameterization("nwm", 8)
        g = torch.Generator(device=self.device).manual_seed(123)
        with torch.no_grad(), self.amp:
            x_cond = self.tok.encode(self.obs[0], generator=g)[None]
            lat = rollout(self.ours, create_diffusion(""), x_cond, param.actions(z_star[None]).to(self.device),
                          1 / 128, sampler="ddpm", steps=steps, generator=g, update=ContextUpdate(pixel_roundtrip=True),
                          tokenizer=self.tok, return_all=False)
            image = self.tok.decode(lat).clamp(-1, 1).float()
        return image, param.poses(z_star[None])[0][0, -1]

    def plan_rows(self) -> list[dict]:
        from arforcing.planning.parameterization import get_parameterization, plan_prior

        steps = self.args.plan_steps or self.size["plan_steps"]
        # the target: one prior std away from the prior mean in every coordinate (reachable by one
        # CEM iteration); NWM sample space: x, y normalised, yaw / pi
        prior = plan_prior("recon")
        mean, std = torch.tensor(prior.mean), torch.tensor(prior.std)
        z_star = mean + std
        goal, end = self.goal_for(z_star, steps)
        prior_end = get_parameterization("nwm", 8).poses(mean[None])[0][0, -1]
        with tempfile.TemporaryDirectory() as tmp:
            planners = {"ours_equal": self.our_planner("ddpm", steps, True),
                        "ours_default": self.our_planner("ddim", 10, False),
                        "nwm": self.nwm_planner(steps, tmp)}
            seeds = range(1, 1 + self.args.error_seeds)  # these runs also warm every planner up
            errors = {n: [float(torch.linalg.norm(p(goal, s) - end)) for s in seeds] for n, p in planners.items()}
            sec = interleaved({n: (lambda p=p: p(goal, 0)) for n, p in planners.items()}, self.args.plan_repeats,
                              warmup=not seeds)
        cem = dict(candidates=120, elites=5, repeats=3, frames=8, iters=1, cost="LPIPS (random AlexNet trunk)")
        rows = [_row("plan", _pick(sec, "ours_equal", "nwm"),
                     self.settings(**cem, ours_sampler=f"ddpm-{steps}, pixel roundtrip",
                                   nwm_sampler=f"ddpm-{steps}, pixel roundtrip")),
                _row("plan", _pick(sec, "ours_default", "nwm"),
                     self.settings(**cem, ours_sampler="ddim-10, latent context (our default)",
                                   nwm_sampler=f"ddpm-{steps}, pixel roundtrip"))]
        if not seeds:
            return rows
        stats = {n: {"mean": statistics.mean(e), "std": statistics.stdev(e) if len(e) > 1 else 0.0,
                     "errors": [round(x, 4) for x in e]} for n, e in errors.items()}
        rows.append({"row": "plan_error", "target_decision": z_star.tolist(),
                     "target_endpoint": [round(v, 4) for v in end.tolist()], "seeds": list(seeds),
                     "prior_mean_error": round(float(torch.linalg.norm(prior_end - end)), 4),
                     "final_position_error": stats, "unit": "spacing units (NWM's unnormalised action space)",
                     **self.settings(**cem, equal_sampler=f"ddpm-{steps}, pixel roundtrip")})
        return rows


def _pick(sec: dict, ours: str, nwm: str) -> dict:
    return {"ours": sec[ours], "nwm": sec[nwm], "ours/cpu": sec[f"{ours}/cpu"], "nwm/cpu": sec[f"{nwm}/cpu"]}


def _row(name: str, sec: dict, settings: dict) -> dict:
    return {"row": name, "ours_s": round(sec["ours"], 5), "nwm_s": round(sec["nwm"], 5),
            "ratio": round(sec["ours"] / sec["nwm"], 4), "ours_cpu_s": round(sec["ours/cpu"], 5),
            "nwm_cpu_s": round(sec["nwm/cpu"], 5), "cpu_ratio": round(sec["ours/cpu"] / sec["nwm/cpu"], 4),
            **settings}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nwm-src", required=True, help="a checkout of facebookresearch/nwm (loaded, never copied)")
    ap.add_argument("--json", action="store_true", help="one JSON line per row")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--size", choices=sorted(SIZES), default=None, help="default: xl on cuda, cpu on cpu")
    ap.add_argument("--rows", default="forward,frame,plan", help="comma-separated subset of forward,frame,plan")
    ap.add_argument("--repeats", type=int, default=3, help="timed rounds per row (median reported)")
    ap.add_argument("--plan-steps", type=int, default=None, help="DDPM steps of the equal-settings planners")
    ap.add_argument("--plan-repeats", type=int, default=2, help="timed rounds of the plan rows")
    ap.add_argument("--error-seeds", type=int, default=2, help="seeds of the equal-error comparison")
    ap.add_argument("--vae-path", default=None, help="a local AutoencoderKL directory (default: random weights)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    args.size = args.size or ("xl" if device.type == "cuda" else "cpu")
    rows_wanted = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = set(rows_wanted) - {"forward", "frame", "plan"}
    if unknown:
        raise SystemExit(f"--rows: unknown {sorted(unknown)}; expected forward, frame, plan")
    bench = Bench(load_nwm(args.nwm_src), args, device)
    machine = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__,
               "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}
    rows = []
    for name in rows_wanted:
        new = {"forward": lambda: [bench.forward_row()], "frame": bench.frame_rows, "plan": bench.plan_rows}[name]()
        for r in new:
            r.update(machine)
            rows.append(r)
            print(json.dumps(r) if args.json else _text(r), flush=True)
    return 0


def _text(r: dict) -> str:
    if r["row"] == "plan_error":
        cells = ", ".join(f"{n} {v['mean']:.3f} ± {v['std']:.3f}" for n, v in r["final_position_error"].items())
        return f"plan_error (final position error, {len(r['seeds'])} seeds): {cells}"
    sampler = f" ours {r['ours_sampler']} / nwm {r['nwm_sampler']}" if "ours_sampler" in r else ""
    return (f"{r['row']}: ours {r['ours_s']:.4f} s, nwm {r['nwm_s']:.4f} s, ratio {r['ratio']:.3f} "
            f"(CPU time ratio {r['cpu_ratio']:.3f}){sampler}")


if __name__ == "__main__":
    sys.exit(main())
