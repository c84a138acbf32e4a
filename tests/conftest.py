import os
from pathlib import Path

import pytest

# Offline by construction: no test may reach a model hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session", autouse=True)
def _torch_threads():
    # The CI machine has 2 (noisy) cores; one intra-op thread is faster and deterministic.
    try:
        import torch
    except ImportError:  # pragma: no cover
        return
    torch.set_num_threads(1)


@pytest.fixture
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture
def test_objective(monkeypatch):
    """Registers the test-only `test_regression` schedule for one test (tests/toys.py)."""
    from toys import Regression

    from arforcing.config import OBJECTIVE_CONFIGS
    from arforcing.training.objectives import OBJECTIVES

    monkeypatch.setitem(OBJECTIVES, Regression.name, Regression)
    monkeypatch.setitem(OBJECTIVE_CONFIGS, Regression.name, Regression.Config)
    return Regression


@pytest.fixture(scope="session")
def smoke_world(tmp_path_factory):
    """A tiny embedded world (one environment, 3 trajectories of 40 frames at 24 px), made once."""
    from arforcing.world.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("smoke_world")
    generate(GenerateConfig(out=root, preset="smoke", envs=("world_office",), trajectories=3, frames=40, size=24,
                            progress=False))
    return root


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """Untrained tiny GNM and NoMaD checkpoints predicting the 8 steps of the 2 s horizon: {kind: directory}."""
    from arforcing.policies import build_policy, get_policy_config
    from arforcing.policies.checkpoint import save_policy

    root = tmp_path_factory.mktemp("policies")
    out = {}
    for kind in ("gnm", "nomad"):
        config = get_policy_config(f"{kind}-tiny", len_traj_pred=8)
        out[kind] = save_policy(root / kind, build_policy(config, seed=1), config)
    return out
