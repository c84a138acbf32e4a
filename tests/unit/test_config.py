"""Config files, `base:` inheritance and CLI overrides; bad keys and types are errors that name them."""

from __future__ import annotations

from pathlib import Path

import pytest

import arforcing.training.objectives  # noqa: F401  (registers the schedules the configs below name)
from arforcing.config import Config, ConfigError, apply_overrides, config_from_dict, dump_config, load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_defaults_are_the_paper_hyperparameters():
    cfg = Config()
    assert cfg.optim.lr == 8e-5 and cfg.optim.weight_decay == 0.0 and cfg.optim.grad_clip == 10.0
    assert cfg.ema.decay == 0.9999 and cfg.train.batch_size == 16
    assert cfg.model.context_size == 4 and cfg.model.learn_sigma and cfg.diffusion.diffusion_steps == 1000
    assert cfg.objective.name == "parallel"
    ar = apply_overrides(Config(), ["objective.name=ar_forcing"]).objective
    assert ar.len_traj_pred == 16 and ar.context_source == "x0_same_t"


def test_objective_name_is_switched_by_the_engine_only():
    """Renaming the section in place would keep the old schedule's dataclass: refused, naming the way."""
    cfg = Config()
    with pytest.raises(ConfigError, match=r"apply_overrides\(cfg, \['objective.name=ar_forcing'\]\)"):
        cfg.objective.name = "ar_forcing"
    assert type(apply_overrides(cfg, ["objective.name=ar_forcing"]).objective).__name__ == "ARForcingConfig"


def test_objective_name_selects_the_fields():
    """A schedule's own dataclass parses the section; switching drops the other schedule's fields."""
    cfg = load_config(CONFIGS / "smoke.yaml")
    assert (cfg.objective.name, cfg.objective.len_traj_pred) == ("ar_forcing", 4)
    par = load_config(CONFIGS / "smoke.yaml", ["objective.name=parallel"])
    assert par.objective.name == "parallel" and not hasattr(par.objective, "len_traj_pred")
    with pytest.raises(ConfigError, match=r"objective.len_traj_pred for objective 'parallel' \(a field of "
                                          r"objective ar_forcing[^;]*; set objective.name first\)"):
        apply_overrides(Config(), ["objective.len_traj_pred=4"])
    with pytest.raises(ConfigError, match="objective.name = 'nope': expected one of ar_forcing, ode_regression, parallel, self_forcing"):
        apply_overrides(Config(), ["objective.name=nope"])


def test_yaml_float_without_dot_and_overrides(tmp_path):
    f = write(tmp_path / "a.yaml", "optim:\n  lr: 8e-5\ntrain:\n  seed: 3\n")
    cfg = load_config(f, ["train.seed=4", "objective.len_traj_pred_choices=[4, 8]", "data.split=123",
                          "objective.name=ar_forcing", "optim.lr=1e-4"])
    assert cfg.optim.lr == pytest.approx(1e-4) and isinstance(cfg.optim.lr, float)
    assert cfg.train.seed == 4
    assert cfg.objective.len_traj_pred_choices == [4, 8]
    assert cfg.data.split == "123"  # string fields take the raw text
    assert cfg.objective.name == "ar_forcing"


def test_base_chain_and_roundtrip(tmp_path):
    write(tmp_path / "base.yaml", "train:\n  seed: 1\n  batch_size: 8\nobjective:\n  name: parallel\n")
    child = write(tmp_path / "child.yaml", "base: base.yaml\ntrain:\n  seed: 2\n")
    cfg = load_config(child)
    assert (cfg.train.seed, cfg.train.batch_size, cfg.objective.name) == (2, 8, "parallel")
    import yaml

    assert config_from_dict(yaml.safe_load(dump_config(cfg))) == cfg
    write(tmp_path / "loop.yaml", "base: loop.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(tmp_path / "loop.yaml")


@pytest.mark.parametrize("text, needle", [
    ("trian:\n  seed: 1\n", "unknown section 'trian'.*valid sections: model"),
    ("train:\n  sed: 1\n", r"unknown field train.sed; valid fields of train: seed, batch_size"),
    ("train:\n  seed: one\n", r"train.seed = 'one'.*expected int"),
    ("train:\n  seed: 1.5\n", r"train.seed = 1.5.*expected int"),
    ("log:\n  tensorboard: 1\n", r"log.tensorboard = 1.*expected bool"),
    ("objective:\n  name: ar_forcing\n  context_source: magic\n",
     r"objective.context_source = 'magic': expected one of x0_same_t"),
    ("objective:\n  name: ar_forcing\n  len_traj_pred_choices: 4\n", r"expected a list of int"),
    ("train:\n  batch_size: 0\n", r"train.batch_size = 0: expected a positive integer"),
    ("objective:\n  name: ar_forcing\n  len_traj_pred: 4\n  len_traj_pred_choices: [8]\n",
     r"len_traj_pred_choices contains 8"),
    ("objective:\n  name: ar_forcing\n  context_noise_max_t: 10\n", r"model.context_noise_embed"),
    ("init:\n  kind: nwm\n", r"init.path"),
    ("data:\n  next_frame_share: 1.5\n", r"data.next_frame_share = 1.5: expected a share in \[0, 1\]"),
    ("model:\n  action_scale: 0.0\n", r"model.action_scale = 0.0: expected a finite number > 0"),
    ("model:\n  time_scale: .nan\n", r"model.time_scale = nan: expected a finite number > 0"),
    ("model:\n  action_dropout: 1.0\n", r"model.action_dropout = 1.0: expected a probability in \[0, 1\)"),
])
def test_bad_files_name_the_field(tmp_path, text, needle):
    f = write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError, match=needle) as err:
        load_config(f)
    assert str(err.value).startswith(str(f.resolve()))


@pytest.mark.parametrize("override, needle", [
    ("train.nope=1", "unknown field train.nope; valid fields of train"),
    ("nope.seed=1", "unknown section 'nope'"),
    ("train.seed=abc", r"train.seed = 'abc'.*expected int"),
    ("seed=1", "section.field"),
    ("train.seed", "section.field=value"),
    ("optim.lr=fast", "expected float"),
])
def test_bad_overrides_name_the_key(override, needle):
    with pytest.raises(ConfigError, match=needle):
        apply_overrides(Config(), [override])


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


def test_shipped_configs_load():
    files = sorted(p for p in CONFIGS.rglob("*.yaml") if "policies" not in p.parts)  # world-model configs
    assert any(p.name == "smoke.yaml" for p in files)
    assert sum(1 for p in files if p.parent.name == "paper") >= 2
    for path in files:
        cfg = load_config(path)
        if path.parent.name == "paper":
            assert cfg.model.name == "CDiT-XL/2" and cfg.train.batch_size == 16
            assert set(cfg.data.datasets) == {"recon", "scand", "tartan_drive", "sacson"}
            # Self Forcing keeps its own paper's generator lr (2e-6); the other schedules the appendix's
            assert cfg.optim.lr == (2e-6 if cfg.objective.name == "self_forcing" else 8e-5)
            assert cfg.optim.grad_clip == 10.0 and cfg.model.learn_sigma
