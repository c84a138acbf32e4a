"""The first run on a GPU: every CUDA path the project has, timed, in one command and one JSON file.

    benchmarks/gpu_check.sh [--dry-run] [--out FILE] [--nwm-src DIR] [--peak-tflops T] [--budget-s S]

Sections (each records status ok / failed / skipped with the error, so one failure does not hide
the others; the JSON is rewritten after every section, so a run cut short keeps what it measured):
- `train_parallel`, `train_ar_forcing_L4`: the real Trainer step (objective, backward, clip, AdamW,
  EMA) of CDiT-XL/2 on 4x28x28 latents in bf16 autocast; step time, frames/s, peak memory and MFU
  = FLOPs of one step counted by torch.utils.flop_counter.FlopCounterMode / step time / peak.
- `fsdp_one_gpu`: the same parallel step with the model sharded by FSDP2 over a world of one
  (nccl process group), its loss next to the unsharded one of the same seed.
- `import_nwm_rollout`: a random-weight XL checkpoint written in NWM's layout (`.pth.tar` with
  `model`/`ema`), imported with `arforcing model import-nwm`, then one rollout frame from four
  224 px context images through the SD-VAE tokenizer (weights from the local Hugging Face cache
  when present, else SD-VAE's architecture with random weights saved to a local directory and
  loaded from there), with DDIM-10 and DDPM-250, in bf16 autocast.
- `policies`: one training step (loss, backward, AdamW) of the published GNM and NoMaD sizes at
  batch 32 (benchmarks/policy_steps.py), fp32: step time and samples/s.
- `vs_nwm`: the rows of benchmarks/vs_nwm.py when --nwm-src is given.

`--dry-run` runs the same code paths on CPU at tiny sizes (CDiT-N/2, 4x4 latents, 1 timed step,
DDIM-2 / DDPM-3 frames, gloo instead of nccl, a 4-level VAE at 32 px, the tiny policies); CI runs it
(tests/integration/test_gpu_check.py).
Without --dry-run it refuses to start unless CUDA is available. Budget: the sections are sized for
an H100 to finish in about 5 minutes; one that would start after --budget-s is skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from train_throughput import SyntheticItems, step_flops  # noqa: E402

from arforcing.utils.io import atomic_write_json  # noqa: E402

PEAK_BF16_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0, "L40S": 362.0}  # dense, SXM parts
FULL = dict(model="CDiT-XL/2", latent=28, batch=8, goals=4, warmup=2, steps=5, vae="sd", device="cuda",
            samplers=(("ddim", 10), ("ddpm", 250)), policies=("gnm", "nomad"), policy_batch=32)
TINY = dict(model="CDiT-N/2", latent=4, batch=2, goals=2, warmup=0, steps=1, vae="tiny", device="cpu",
            samplers=(("ddim", 2), ("ddpm", 3)), policies=("gnm-tiny", "nomad-tiny"), policy_batch=2)


def peak_tflops(override: float | None) -> float | None:
    if override:
        return override
    if not torch.cuda.is_available():
        return None
    name = torch.cuda.get_device_name()
    return next((v for k, v in PEAK_BF16_TFLOPS.items() if k in name), None)


# ------------------------------------------------------------------------------------- training
def _trainer(sizes: dict, objective: str, mode: str, out: str):
    from arforcing.config import Config, apply_overrides
    from arforcing.diffusion import create_diffusion
    from arforcing.models import CDiT_models
    from arforcing.training.distributed import setup_distributed
    from arforcing.training.trainer import Trainer

    extra = ["objective.len_traj_pred=4"] if objective != "parallel" else []
    cfg = apply_overrides(Config(), [f"objective.name={objective}", *extra], source="gpu_check")
    cfg.model.name, cfg.model.input_size, cfg.model.in_channels = sizes["model"], sizes["latent"], 4
    cfg.train.batch_size, cfg.train.device, cfg.train.distributed = sizes["batch"], sizes["device"], mode
    cfg.log.tensorboard = cfg.log.progress = False
    kind = "parallel" if objective == "parallel" else "ar_window"
    n_targets = sizes["goals"] if kind == "parallel" else 4
    n_steps = sizes["warmup"] + sizes["steps"] + 1
    data = SyntheticItems(sizes["batch"] * n_steps, kind, 4, n_targets, 4, sizes["latent"])
    model = CDiT_models[sizes["model"]](input_size=sizes["latent"], context_size=4, in_channels=4,
                                        generator=torch.Generator().manual_seed(0))
    trainer = Trainer(cfg, model, create_diffusion(""), data, out)
    trainer.setup(setup_distributed(mode, sizes["device"]))
    return trainer


def train_section(sizes: dict, objective: str, peak: float | None, mode: str = "none") -> dict:
    cuda = sizes["device"] == "cuda"
    with tempfile.TemporaryDirectory() as out:
        trainer = _trainer(sizes, objective, mode, out)
        try:
            for _ in range(sizes["warmup"]):
                trainer.train_step()
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
            frames, losses, t0 = 0.0, [], time.perf_counter()
            for _ in range(sizes["steps"]):
                m = trainer.train_step()
                frames += m["frames"]
                losses.append(m["loss"])
            if cuda:
                torch.cuda.synchronize()
            step_s = (time.perf_counter() - t0) / sizes["steps"]
            flops = step_flops(trainer)
        finally:
            from arforcing.training.distributed import cleanup

            cleanup(trainer.env)
    achieved = flops / step_s / 1e12
    return {"objective": objective, "len_traj_pred": 4 if objective != "parallel" else None,
            "distributed": mode, "model": sizes["model"], "latent": [4, sizes["latent"], sizes["latent"]],
            "batch": sizes["batch"], "precision": "bf16 autocast" if cuda else "fp32",
            "step_s": step_s, "frames_per_s": frames / sizes["steps"] / step_s, "losses": losses,
            "flops_per_step": flops, "tflops_per_s": achieved, "peak_tflops": peak,
            "mfu": achieved / peak if peak else None,
            "peak_mem_gb": torch.cuda.max_memory_allocated() / 2**30 if cuda else None}


def fsdp_section(sizes: dict, peak: float | None) -> dict:
    """FSDP2 over a world of one: the process group torchrun would have made, made here."""
    env = {"MASTER_ADDR": "127.0.0.1", "RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0"}
    saved = {k: os.environ.get(k) for k in [*env, "MASTER_PORT"]}
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        env["MASTER_PORT"] = str(s.getsockname()[1])
    os.environ.update(env)
    try:
        sharded = train_section(sizes, "parallel", peak, mode="fsdp")
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return sharded


# ------------------------------------------------------------------------------ import + rollout
def _sd_vae_dir(kind: str, work: Path) -> tuple[str, str]:
    """A local AutoencoderKL directory: the cached SD-VAE if on disk, else random weights."""
    from diffusers import AutoencoderKL

    if kind == "sd":
        try:
            vae = AutoencoderKL.from_pretrained("stabilityai/sd-vae-ft-ema", local_files_only=True)
            source = "stabilityai/sd-vae-ft-ema from the local Hugging Face cache"
        except Exception:  # not on disk: build the architecture (diffusers' defaults for sd-vae-ft-ema)
            torch.manual_seed(0)
            vae = AutoencoderKL(block_out_channels=(128, 256, 512, 512), layers_per_block=2, latent_channels=4,
                                down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4)
            source = "SD-VAE architecture, random weights created locally"
    else:
        torch.manual_seed(0)
        vae = AutoencoderKL(block_out_channels=(4, 4, 4, 4), layers_per_block=1, latent_channels=4,
                            norm_num_groups=4, down_block_types=("DownEncoderBlock2D",) * 4,
                            up_block_types=("UpDecoderBlock2D",) * 4)
        source = "4-level VAE (8x downsampling), random weights created locally"
    path = work / "vae"
    vae.save_pretrained(path)
    return str(path), source


def import_rollout_section(sizes: dict) -> dict:
    from arforcing.cli import main as cli
    from arforcing.diffusion import create_diffusion
    from arforcing.models import CDiT_models
    from arforcing.models.checkpoint import load_model
    from arforcing.rollout import rollout
    from arforcing.tokenizers import get_tokenizer

    device = torch.device(sizes["device"])
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        model = CDiT_models[sizes["model"]](input_size=sizes["latent"], context_size=4, in_channels=4,
                                            generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            for p in model.parameters():  # NWM's init zeroes the output layer; random everywhere instead
                p.normal_(0.0, 0.02)
        sd = model.state_dict()  # NWM's train.py saves the DDP-wrapped model ('module.' prefixes) and the EMA
        torch.save({"model": {f"module.{k}": v for k, v in sd.items()}, "ema": sd, "train_steps": 0},
                   work / "nwm.pth.tar")
        t0 = time.perf_counter()
        rc = cli(["model", "import-nwm", str(work / "nwm.pth.tar"), "--out", str(work / "imported")])
        import_s = time.perf_counter() - t0
        if rc != 0:
            raise RuntimeError(f"arforcing model import-nwm exited {rc}")
        imported, _ = load_model(work / "imported", device=device)
        same = all(torch.equal(a.cpu(), b) for a, b in zip(imported.state_dict().values(), model.state_dict().values()))
        vae_dir, vae_source = _sd_vae_dir(sizes["vae"], work)
        tok = get_tokenizer("sd-vae", path=vae_dir, device=device)
        image = sizes["latent"] * 8
        g = torch.Generator(device=device).manual_seed(0)
        obs = torch.rand(4, 3, image, image, generator=g, device=device) * 2 - 1
        amp = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")
        out, diffusion = {}, create_diffusion("")
        for sampler, steps in sizes["samplers"]:
            _sync()
            t0 = time.perf_counter()
            with torch.no_grad(), amp:
                x_cond = tok.encode(obs, generator=g)[None]
                lat = rollout(imported.eval(), diffusion, x_cond, torch.zeros(1, 1, 3, device=device), 1 / 128,
                              sampler=sampler, steps=steps, generator=g, return_all=False)
                frame = tok.decode(lat).clamp(-1, 1)
            _sync()
            out[f"frame_s_{sampler}{steps}"] = time.perf_counter() - t0
            if not torch.isfinite(frame).all():
                raise RuntimeError(f"{sampler}-{steps} frame has non-finite values")
    return {"model": sizes["model"], "image": image, "import_s": import_s, "weights_equal_after_import": same,
            "vae": vae_source, "frame_shape": list(frame.shape), **out}


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


# ------------------------------------------------------------------------------------- policies
def policy_section(sizes: dict) -> dict:
    from policy_steps import time_steps

    from arforcing.policies.registry import build_policy, count_parameters, get_policy_config

    rows = {}
    for name in sizes["policies"]:
        config = get_policy_config(name)
        b = sizes["policy_batch"]
        _, wall = time_steps(config, b, sizes["steps"], device=sizes["device"])
        rows[name] = {"parameters": count_parameters(build_policy(config)), "batch": b, "step_s": wall,
                      "samples_per_s": b / wall,
                      "peak_memory_gb": (torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available()
                                         and sizes["device"] == "cuda" else None)}
    return {"rows": rows}


# ------------------------------------------------------------------------------------- vs NWM
def vs_nwm_section(nwm_src: str, dry_run: bool, timeout: float) -> dict:
    cmd = [sys.executable, str(HERE / "vs_nwm.py"), "--nwm-src", nwm_src, "--json"]
    cmd += (["--device", "cpu", "--size", "cpu", "--rows", "forward", "--repeats", "1"] if dry_run else
            ["--device", "cuda", "--size", "xl", "--plan-steps", "10", "--repeats", "2", "--plan-repeats", "1",
             "--error-seeds", "1"])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=max(timeout, 1))
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0:
        raise RuntimeError(f"vs_nwm.py exited {proc.returncode}: {proc.stderr[-2000:]}")
    return {"command": " ".join(cmd), "rows": rows}


# ------------------------------------------------------------------------------------- driver
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dry-run", action="store_true", help="same code paths, tiny sizes, CPU")
    ap.add_argument("--out", default="gpu_check.json", help="the JSON file to write")
    ap.add_argument("--nwm-src", default=None, help="a facebookresearch/nwm checkout: adds the vs-NWM rows")
    ap.add_argument("--peak-tflops", type=float, default=None, help="device peak bf16 TFLOP/s (default: by name)")
    ap.add_argument("--budget-s", type=float, default=420.0,
                    help="skip sections that would start after this many seconds (vs_nwm gets what is left)")
    args = ap.parse_args(argv)
    if not args.dry_run and not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run it on a GPU machine, or pass --dry-run for the CPU check",
              file=sys.stderr)
        return 2
    sizes = TINY if args.dry_run else FULL
    peak = peak_tflops(args.peak_tflops)
    start = time.perf_counter()
    report = {"dry_run": args.dry_run, "sizes": sizes, "python": platform.python_version(), "torch": torch.__version__,
              "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() and not args.dry_run else None,
              "cuda": torch.version.cuda, "peak_tflops": peak, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "sections": {}}
    sections = [("train_parallel", lambda: train_section(sizes, "parallel", peak)),
                ("train_ar_forcing_L4", lambda: train_section(sizes, "ar_forcing", peak)),
                ("fsdp_one_gpu", lambda: fsdp_section(sizes, peak)),
                ("import_nwm_rollout", lambda: import_rollout_section(sizes)),
                ("policies", lambda: policy_section(sizes))]
    if args.nwm_src:
        sections.append(("vs_nwm", lambda: vs_nwm_section(args.nwm_src, args.dry_run,
                                                          args.budget_s - (time.perf_counter() - start))))
    failed = 0
    for name, run in sections:
        elapsed = time.perf_counter() - start
        if elapsed > args.budget_s:
            entry = {"status": "skipped", "reason": f"budget of {args.budget_s:g} s spent ({elapsed:.0f} s)"}
        else:
            t0 = time.perf_counter()
            try:
                entry = {"status": "ok", **run()}
            except Exception as err:  # record and go on: the other sections still say something
                failed += 1
                entry = {"status": "failed", "error": f"{type(err).__name__}: {err}",
                         "traceback": traceback.format_exc()[-4000:]}
            entry["seconds"] = time.perf_counter() - t0
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
        report["sections"][name] = entry
        report["total_s"] = time.perf_counter() - start
        atomic_write_json(args.out, report)
        print(f"{name}: {entry['status']} ({entry.get('seconds', 0):.1f} s)"
              + (f" {entry['error']}" if "error" in entry else ""), file=sys.stderr, flush=True)
    print(f"wrote {args.out} ({report['total_s']:.0f} s, {failed} failed)", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
