"""Test-only training schedules, registered by the `test_objective` fixture (tests/conftest.py),
never at import: the registry of the library stays as shipped."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from arforcing.config import ObjectiveConfig
from arforcing.context import condition
from arforcing.training.objectives import ForwardCount, Objective

@dataclass
class RegressionConfig(ObjectiveConfig):
    name: str = "test_regression"


class Regression(Objective):
    """A deterministic objective (no random draws): predicted eps at t=0 should equal the target.

    Registered only while a test asks for the `test_objective` fixture (tests/conftest.py)."""

    name = "test_regression"
    Config = RegressionConfig

    @classmethod
    def build_samples(cls, cfg, source, spec, names, common):
        from arforcing.data.samples import ParallelSamples  # next-frame targets: one per context

        return ParallelSamples(source, spec, names, goals_per_obs=1, min_dist=1, max_dist=1, len_traj_pred=1,
                               **common)

    @classmethod
    def forward_passes(cls, cfg):
        return ForwardCount(grad=float(cfg.train.batch_size))

    def step(self, model, diffusion, batch, ctx):
        x0 = batch["x_target"][:, 0]
        with ctx.micro_step(final=True):
            cond = condition(model, batch["x_cond"], batch["y"][:, 0], batch["rel_t"][:, 0])
            out = model(x0, torch.zeros(x0.shape[0], dtype=torch.long), cond)
            loss = ((out[:, : x0.shape[1]] - x0) ** 2).mean()
            ctx.backward(loss)
        return {"loss": loss.detach(), "frames": torch.tensor(float(x0.shape[0])),
                "samples": torch.tensor(float(x0.shape[0]))}


def predict(model, x, t, y, x_cond, rel_t, **condition):
    """One prediction from raw inputs: `model(x, t, model.condition(x_cond, y, rel_t, **condition))`."""
    return model(x, t, model.condition(x_cond, y, rel_t, **condition))


def perturbed_cdit(seed: int, name: str = "CDiT-N/2", **kwargs) -> torch.nn.Module:
    """A CDiT whose weights are all drawn N(0, 0.05) (away from the adaLN-zero init), in eval mode."""
    from arforcing.models import CDiT_models

    g = torch.Generator().manual_seed(seed)
    model = CDiT_models[name](generator=g, **kwargs)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05, generator=g)
    return model.eval()


def load_benchmark(name: str):
    """The module `benchmarks/<name>.py` (benchmarks are scripts, not a package), imported once."""
    import importlib.util
    import sys
    from pathlib import Path

    if name in sys.modules:
        return sys.modules[name]
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    spec.loader.exec_module(module)
    return module
