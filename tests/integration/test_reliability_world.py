"""`world generate` never destroys a world it fails to replace, refuses sizes that cannot fit, streams
frames, and merges the manifest and the registry instead of replacing them."""

from __future__ import annotations

import hashlib
import json

import pytest

from arforcing.cli import main
from arforcing.world import generate as gen
from arforcing.world.generate import GenerateConfig, generate

TINY = dict(trajectories=2, frames=24, size=24, progress=False)


def hashes(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture()
def office(tmp_path):
    root = tmp_path / "w"
    generate(GenerateConfig(out=root, envs=("world_office",), **TINY))
    return root


def test_invalid_camera_with_overwrite_leaves_the_old_world_intact(office):
    before = hashes(office)
    with pytest.raises(ValueError, match="fov_deg must be in"):
        generate(GenerateConfig(out=office, envs=("world_office",), fov_deg=5, overwrite=True, **TINY))
    assert hashes(office) == before


def test_failure_midway_leaves_the_old_world_intact_and_no_staging(office, monkeypatch):
    before = hashes(office)
    calls = []

    def fail_on_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("simulated crash while writing")
        return real(*args, **kwargs)

    real = gen.write_trajectory
    monkeypatch.setattr(gen, "write_trajectory", fail_on_second)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate(GenerateConfig(out=office, envs=("world_office",), seed=3, overwrite=True, **TINY))
    assert hashes(office) == before
    assert not [p for p in office.iterdir() if p.name.startswith(".")]


def test_overwrite_replaces_the_world_completely(office):
    generate(GenerateConfig(out=office, envs=("world_office",), seed=3, overwrite=True, **TINY))
    manifest = json.loads((office / "world" / "manifest.json").read_text())
    assert manifest["seed"] == 3 and list(manifest["envs"]) == ["world_office"]
    assert not [p for p in office.iterdir() if p.name.startswith(".")]


def test_frames_are_streamed_to_disk_not_stacked(tmp_path, monkeypatch):
    seen = []

    def spy(traj_dir, frames, position, yaw, quality=95):
        seen.append(type(frames))
        return real(traj_dir, frames, position, yaw, quality=quality)

    real = gen.write_trajectory
    monkeypatch.setattr(gen, "write_trajectory", spy)
    generate(GenerateConfig(out=tmp_path / "w", envs=("world_office",), **TINY))
    assert seen and all(not hasattr(t, "__len__") for t in seen)  # a lazy iterator, one frame at a time


@pytest.mark.parametrize("kwargs, what", [
    (dict(frames=1_000_000_000), "of memory|of disk"),
    (dict(trajectories=100_000_000), "of disk"),
    (dict(size=100_000), "of memory|of disk"),
])
def test_sizes_beyond_free_disk_or_memory_are_refused_with_the_estimate(tmp_path, kwargs, what):
    root = tmp_path / "big"
    cfg = GenerateConfig(out=root, envs=("world_office",), progress=False, **kwargs)
    with pytest.raises(ValueError, match=rf"need about [\d.]+ GiB ({what}), but only [\d.]+ GiB"):
        generate(cfg)
    assert not root.exists()  # nothing written, not even the root


def test_estimate_bounds_a_real_run(tmp_path):
    root = tmp_path / "w"
    m = generate(GenerateConfig(out=root, envs=("world_office",), **TINY))
    used = sum(p.stat().st_size for p in (root / "world_office").rglob("*") if p.is_file())
    assert 0 < used <= m["estimate"]["disk_bytes"]


def test_generating_another_env_merges_the_manifest(office):
    generate(GenerateConfig(out=office, envs=("world_garden",), **TINY))
    manifest = json.loads((office / "world" / "manifest.json").read_text())
    assert sorted(manifest["envs"]) == ["world_garden", "world_office"]
    from arforcing.world.sim import World

    World.from_root(office, "world_office")  # later commands on the first environment still work
    assert main(["data", "check", str(office), "--dataset", "world_office", "--horizon", "8"]) == 0


def test_other_settings_for_another_env_are_refused(office, monkeypatch):
    import arforcing.world.generate as gen

    before = hashes(office)

    def must_not_run(*a, **k):
        raise AssertionError("the conflict must be found before any trajectory is generated")

    monkeypatch.setattr(gen, "_generate_into", must_not_run)
    with pytest.raises(ValueError, match=r"world_office were generated with other settings \(.*size"):
        generate(GenerateConfig(out=office, envs=("world_garden",), **{**TINY, "size": 32}))
    assert hashes(office) == before


def test_small_sizes_in_messages_are_not_zero_gib():
    from arforcing.world.generate import _gib

    assert _gib(3 * 2**20) == "3.0 MiB" and _gib(5 * 2**30) == "5.00 GiB"


def test_unrelated_directory_keeps_its_manifest_and_registry_comments(tmp_path):
    root = tmp_path / "mine"
    (root / "world").mkdir(parents=True)
    (root / "world" / "manifest.json").write_text('{"project": "someone else"}')
    with pytest.raises(FileExistsError, match="not written by `arforcing world generate`"):
        generate(GenerateConfig(out=root, envs=("world_office",), **TINY))
    assert (root / "world" / "manifest.json").read_text() == '{"project": "someone else"}'
    (root / "world" / "manifest.json").unlink()
    registry = "# my robots: spacing measured by hand\nbot:\n  metric_waypoint_spacing: 0.2  # metres\n"
    (root / "datasets.yaml").write_text(registry)
    generate(GenerateConfig(out=root, envs=("world_office",), **TINY))
    text = (root / "datasets.yaml").read_text()
    assert text.startswith(registry) and "world_office:" in text


def test_cli_input_error_exits_2_without_traceback(office, capsys):
    assert main(["world", "generate", "--out", str(office), "--envs", "world_office", "--fov", "5",
                 "--overwrite", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "fov_deg must be in [10, 170], got 5.0" in err and "Traceback" not in err
