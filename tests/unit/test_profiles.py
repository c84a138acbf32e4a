"""Demo profiles as YAML files: the built-in files give the pinned values, a user's file works, and a
typo is an error naming the file and the field."""

from __future__ import annotations

import fnmatch
import json
import sys
import tomllib
from pathlib import Path

import pytest

from arforcing.config import ConfigError
from arforcing.demo.profile_files import PROFILE_DIR, get_profile, load_profile, profile_names
from arforcing.demo.profiles import profile_dict

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "demo_profiles.json"
UPDATE = f"{sys.executable} tests/unit/test_profiles.py --update"


def _pinned(got, expected):
    """`got` restricted to the fields `expected` has: a field added to the schema later (with its
    default) does not count, every pinned value does."""
    if isinstance(expected, dict) and isinstance(got, dict):
        return {k: _pinned(got[k], v) if k in got else "<missing>" for k, v in expected.items()}
    if isinstance(expected, list) and isinstance(got, list) and len(got) == len(expected):
        return [_pinned(g, e) for g, e in zip(got, expected)]
    return got


def test_builtin_profiles_give_the_pinned_values():
    expected = json.loads(FIXTURE.read_text())
    assert profile_names() == sorted(expected) == ["control", "full", "full_levers", "mini", "paper_regime", "quick", "self_forcing", "variants"]
    for name in profile_names():
        got = _pinned(profile_dict(load_profile(name)), expected[name])
        diff = sorted(k for k in expected[name] if got[k] != expected[name][k])
        assert not diff, f"profile {name}: {diff} differ from {FIXTURE.name} (if intended: {UPDATE})"
    full, quick = load_profile("full"), load_profile("quick")
    assert [a.name for a in full.arms[:2]] == [a.name for a in quick.arms]  # the base's arms first
    assert [a.name for a in load_profile("mini").arms] == ["parallel", "ar_L2"]  # `ar_L8: null` dropped it


def test_builtin_profiles_validate_and_are_package_data():
    for name in profile_names():
        assert get_profile(name).name == name
    pyproject = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["arforcing"]
    package = PROFILE_DIR.parents[1]  # arforcing/
    for path in PROFILE_DIR.glob("*.yaml"):
        rel = path.relative_to(package).as_posix()
        assert any(fnmatch.fnmatch(rel, p) for p in patterns), f"{rel} is not package data"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_user_profile_file(tmp_path, capsys):
    recipe = _write(tmp_path / "my_recipe.yaml", """\
base: quick            # a built-in profile by name
description: quick with a lower learning rate and L=16
train: {lr: 1.0e-3}
arms:
  ar_L8: {label: "AR L=8, relabelled"}
  ar_L16:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=16]
    role: lever
budget_s: {arms: 400}
""")
    p = get_profile(recipe)
    quick = load_profile("quick")
    assert p.name == "my_recipe" and p.description.startswith("quick with")
    assert p.train.lr == 1e-3 and p.train.fork_steps == quick.train.fork_steps  # a section merges field by field
    assert [a.name for a in p.arms] == ["parallel", "ar_L8", "ar_L16"]
    assert p.arm("ar_L8").overrides == quick.arm("ar_L8").overrides  # an arm too
    assert p.arm("ar_L16").role == "lever" and p.arm("ar_L16").init == "pretrain"
    assert p.budget_s == {**quick.budget_s, "arms": 400.0}
    assert p.world == quick.world and p.model == quick.model and p.eval == quick.eval

    # a base next to the file, and the --set overrides on top of a file
    _write(tmp_path / "child.yaml", "base: my_recipe.yaml\neval: {horizons_s: [1, 2]}\n")
    child = get_profile(tmp_path / "child.yaml", ["train.fork_steps=50", "arms.ar_L16.objective.len_traj_pred=8"])
    assert child.train.lr == 1e-3 and child.train.fork_steps == 50 and child.eval.horizons_s == (1.0, 2.0)
    assert child.arm("ar_L16").overrides[-1] == "objective.len_traj_pred=8"

    from arforcing.cli import main

    assert main(["demo", "--out", str(tmp_path / "run"), "--profile", str(recipe), "--show-profile"]) == 0
    assert json.loads(capsys.readouterr().out) == profile_dict(p)


@pytest.mark.parametrize("text, message", [
    ("base: quick\ntrain: {lrr: 1.0e-3}\n", r"unknown field train\.lrr; valid fields of train: lr, "),
    ("base: quick\nevals: {samples: 3}\n", r"unknown field 'evals'"),
    ("base: quick\narms: {ar_L8: {overides: []}}\n", r"unknown field arms\.ar_L8\.overides"),
    ("base: quick\neval: {samples: many}\n", r"eval\.samples = 'many' \(str\): expected int"),
    ("base: quick\nbudget_s: {pretrian: 10}\n", r"budget_s\.pretrian: not a stage group"),
    ("base: quick\narms: {ar_L4: null}\n", r"arms\.ar_L4: null drops an arm of the base, which has no arm"),
    ("base: quick\nname: other\n", r"name: a profile's name is its file's name"),
    ("base: quik\n", r"base = 'quik': no such file next to it and no built-in profile"),
    ("base: bad.yaml\n", r"circular `base:` chain"),
    ("base: quick\ntrain: {lr: 1e-3\n", r"bad\.yaml:3:1: not valid YAML"),
    ("base: quick\narms: {ar_L8: {role: lever2}}\n", r"arm ar_L8: role 'lever2', expected core, ablation or lever"),
    ("base: quick\narms: {ar_L8: {overrides: [objective.len_trj=7]}}\n", r"unknown field objective\.len_trj"),
    ("train: {lr: 1.0e-3}\n", r"description is missing"),
])
def test_an_error_names_the_file_and_the_field(tmp_path, text, message):
    path = _write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError, match=message) as info:
        get_profile(path)
    assert str(path.resolve()) in str(info.value)


def test_unknown_names_and_missing_files():
    with pytest.raises(ValueError, match="unknown demo profile 'huge'; expected one of control, full, full_levers, mini, paper_regime, quick, self_forcing, variants"):
        get_profile("huge")
    with pytest.raises(FileNotFoundError, match="demo profile file not found"):
        get_profile("no/such/recipe.yaml")


if __name__ == "__main__" and sys.argv[1:] == ["--update"]:  # re-pin the built-in profiles' values
    FIXTURE.write_text(json.dumps({n: profile_dict(load_profile(n)) for n in profile_names()}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")


def test_fields_added_later_keep_older_runs_resumable():
    """A schema field added after runs were made leaves their stage digests and pinned profile unchanged
    while it holds its default: the digest of an arm is the repr it had before the field existed."""
    import dataclasses
    import hashlib

    from arforcing.demo.profiles import ArmSpec, pinned_dict, section_digest

    before = ("ArmSpec(name='ar', overrides=('objective.name=ar_forcing',), init='pretrain', role='core', label='', "
              "eval_context_noise_t=0, eval_sampler='', eval_steps='')")
    arm = ArmSpec(name="ar", overrides=("objective.name=ar_forcing",))
    old_digest = hashlib.sha256(json.dumps({"arm": before, "seed": 0}, sort_keys=True).encode()).hexdigest()[:16]
    assert section_digest({"arm": arm, "seed": 0}) == old_digest
    assert "budget" not in pinned_dict(arm)
    # set away from its default, the field enters both
    changed = dataclasses.replace(arm, budget="optimizer_steps")
    assert section_digest({"arm": changed, "seed": 0}) != old_digest
    assert pinned_dict(changed)["budget"] == "optimizer_steps"
    assert "budget" not in pinned_dict(load_profile("quick"))["arms"][0]
