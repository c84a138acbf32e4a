"""GNM / NoMaD architectures, sizes, checkpoint reading and waypoint conventions."""

from __future__ import annotations

import os
import sys
import types

import numpy as np
import pytest
import torch

from arforcing.data.actions import relative_poses, step_actions
from arforcing.data.registry import DatasetSpec
from arforcing.planning.parameterization import proposal_actions
from arforcing.policies import build_policy, count_parameters, get_policy_config
from arforcing.policies import waypoints as wp
from arforcing.policies.checkpoint import import_policy, load_policy, read_pickled_module, save_policy
from arforcing.utils.artifacts import CheckpointError


def test_published_gnm_size_and_keys():
    model = build_policy(get_policy_config("gnm"))
    assert count_parameters(model) == 8_663_797
    keys = model.state_dict().keys()
    assert len(keys) == 638
    assert "obs_mobilenet.0.0.weight" in keys and "goal_mobilenet.18.1.num_batches_tracked" in keys
    assert model.obs_mobilenet[0][0].weight.shape == (32, 18, 3, 3)  # 6 frames stacked
    assert model.goal_mobilenet[0][0].weight.shape == (32, 21, 3, 3)  # + the goal


def test_published_nomad_size_and_keys():
    model = build_policy(get_policy_config("nomad"))
    assert count_parameters(model) == 19_049_675
    sd = model.state_dict()
    assert len(sd) == 645
    assert sd["vision_encoder.positional_encoding.pos_enc"].shape == (1, 5, 256)
    assert "noise_pred_net.up_modules.1.2.conv.weight" in sd and "dist_pred_net.network.4.weight" in sd


@pytest.mark.parametrize("size", ["gnm-cpu", "nomad-cpu"])
def test_cpu_sizes_are_small(size):
    n = count_parameters(build_policy(get_policy_config(size)))
    assert 100_000 <= n <= 1_200_000


def test_first_stage_stride_keeps_the_weights_and_quarters_the_feature_maps():
    """nomad-cpu's stride-2 first stage: the same state dict (keys, shapes) as stride 1, so only the
    computation changes; every later block sees half the height and width."""
    one = build_policy(get_policy_config("nomad-cpu", first_stage_stride=1))
    two = build_policy(get_policy_config("nomad-cpu"))
    assert get_policy_config("nomad-cpu").first_stage_stride == 2
    assert {k: v.shape for k, v in one.state_dict().items()} == {k: v.shape for k, v in two.state_dict().items()}
    two.load_state_dict(one.state_dict(), strict=True)
    x = torch.rand(1, 3, 48, 64)
    sizes = {}
    for name, model in (("one", one), ("two", two)):
        net = model.vision_encoder.obs_encoder
        h = net._swish(net._bn0(net._conv_stem(x)))  # the stem (its norm is a GroupNorm here)
        sizes[name] = tuple(net._blocks[0](h).shape[-2:])
    assert sizes == {"one": (24, 32), "two": (12, 16)}
    with pytest.raises(ValueError, match="first_stage_stride 3"):
        build_policy(get_policy_config("nomad-cpu", first_stage_stride=3))


def test_tiny_forward_shapes():
    g = get_policy_config("gnm-tiny")
    gnm = build_policy(g)
    obs = torch.rand(2, 3 * (g.context_size + 1), g.image_height, g.image_width) * 2 - 1
    goal = torch.rand(2, 3, g.image_height, g.image_width) * 2 - 1
    dist, way = gnm(obs, goal)
    assert dist.shape == (2, 1) and way.shape == (2, g.len_traj_pred, 4)
    assert torch.allclose(way[..., 2:].norm(dim=-1), torch.ones(2, g.len_traj_pred), atol=1e-5)
    n = get_policy_config("nomad-tiny")
    nomad = build_policy(n).eval()
    obs = torch.rand(2, 3 * (n.context_size + 1), n.image_height, n.image_width) * 2 - 1
    goal = torch.rand(2, 3, n.image_height, n.image_width) * 2 - 1
    masked = nomad.encode(obs, goal, torch.ones(2))
    assert masked.shape == (2, n.encoding_size)
    # a hidden goal cannot influence the condition
    assert torch.allclose(masked, nomad.encode(obs, -goal, torch.ones(2)), atol=1e-5)
    assert not torch.allclose(nomad.encode(obs, goal, torch.zeros(2)), nomad.encode(obs, -goal, torch.zeros(2)))
    a = nomad.sample_actions(masked, 3, torch.Generator().manual_seed(0))
    assert a.shape == (2, 3, n.len_traj_pred, 2) and a.abs().max() <= 1.0


# ------------------------------------------------------------------------------ published pickles
def _fake_vint_module(monkeypatch):
    """A `vint_train.models.gnm.gnm` module with a GNM class shaped like the published one."""
    mod = types.ModuleType("vint_train.models.gnm.gnm")

    class GNM(torch.nn.Module):
        def __init__(self, source):
            super().__init__()
            self.context_size, self.len_trajectory_pred, self.learn_angle = 5, 5, True  # plain attributes
            for name, child in source.named_children():
                setattr(self, name, child)

    GNM.__module__ = mod.__name__
    GNM.__qualname__ = "GNM"
    mod.GNM = GNM
    for name in ("vint_train", "vint_train.models", "vint_train.models.gnm", "vint_train.models.gnm.gnm"):
        monkeypatch.setitem(sys.modules, name, mod if name.endswith(".gnm.gnm") else types.ModuleType(name))
    return GNM


def _pickle_fake_gnm(reference, path, monkeypatch):
    GNM = _fake_vint_module(monkeypatch)
    torch.save({"epoch": 7, "model": GNM(reference), "optimizer": {"lr": 1e-3}}, path)
    for name in [n for n in sys.modules if n.startswith("vint_train")]:
        monkeypatch.delitem(sys.modules, name)  # the loader must not need them


def test_fake_gnm_checkpoint_loads_without_its_classes(tmp_path, monkeypatch):
    reference = build_policy(get_policy_config("gnm-tiny"), seed=3)
    with torch.no_grad():
        reference.obs_mobilenet[1].conv[0][1].running_mean.uniform_()  # a buffer must survive too
    path = tmp_path / "gnm_large.pth"
    _pickle_fake_gnm(reference, path, monkeypatch)
    with pytest.raises(Exception):
        torch.load(path, weights_only=True)
    state = read_pickled_module(path)
    ref = reference.state_dict()
    assert state.keys() == ref.keys()
    assert all(torch.equal(state[k], ref[k]) for k in ref)


def test_data_parallel_checkpoint_with_numpy_scalars(tmp_path, monkeypatch):
    """The published training loop saves {epoch, model (maybe DataParallel), optimizer, np.mean(...), scheduler}."""
    reference = build_policy(get_policy_config("gnm-tiny"), seed=4)
    GNM = _fake_vint_module(monkeypatch)
    wrapped = torch.nn.DataParallel(GNM(reference), device_ids=[])
    optimizer = torch.optim.Adam(reference.parameters())
    path = tmp_path / "gnm_large.pth"
    torch.save({"epoch": 3, "model": wrapped, "optimizer": optimizer, "avg_total_test_loss": np.float64(0.25),
                "scheduler": None}, path)
    for name in [n for n in sys.modules if n.startswith("vint_train")]:
        monkeypatch.delitem(sys.modules, name)
    state = read_pickled_module(path)
    assert state.keys() == reference.state_dict().keys()


@pytest.mark.slow  # ~20 s: builds, pickles and reloads the 8.7 M-parameter published GNM three times
def test_published_size_gnm_pickle_imports_strictly(tmp_path, monkeypatch):
    reference = build_policy(get_policy_config("gnm"), seed=3)
    path = tmp_path / "gnm_large.pth"
    _pickle_fake_gnm(reference, path, monkeypatch)
    out, config, n = import_policy(path, "gnm", tmp_path / "imported")
    assert n == 8_663_797 and config.context_size == 5 and config.len_traj_pred == 5
    loaded, _, _ = load_policy(out)
    ref = reference.state_dict()
    assert all(torch.equal(loaded.state_dict()[k], ref[k]) for k in ref)


class _RunsCode:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickled_code_is_refused(tmp_path):
    evil = _RunsCode()
    evil.marker = tmp_path / "ran"
    path = tmp_path / "evil.pth"
    torch.save({"epoch": 0, "model": evil}, path)
    with pytest.raises(Exception, match="refusing to load global"):
        read_pickled_module(path)
    assert not (tmp_path / "ran").exists()


def test_nomad_state_dict_imports_strictly(tmp_path):
    reference = build_policy(get_policy_config("nomad"), seed=1)
    path = tmp_path / "nomad.pth"
    torch.save(reference.state_dict(), path)
    out, config, n = import_policy(path, "nomad", tmp_path / "nomad")
    assert n == 19_049_675 and config.context_size == 3
    broken = reference.state_dict()
    broken.pop("dist_pred_net.network.4.bias")
    torch.save(broken, path)
    with pytest.raises(CheckpointError, match="does not match"):
        import_policy(path, "nomad", tmp_path / "broken")
    with pytest.raises(CheckpointError, match="right --kind"):
        import_policy(path, "gnm", tmp_path / "wrong")


def test_policy_dir_round_trip(tmp_path):
    config = get_policy_config("gnm-tiny")
    model = build_policy(config, seed=5)
    save_policy(tmp_path / "p", model, config)
    loaded, cfg, _ = load_policy(tmp_path / "p")
    assert cfg == config
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))


# ------------------------------------------------------------------------------ waypoint conventions
def _trajectory(n=30, seed=0):
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.3, n))
    step = 0.2 + 0.05 * rng.random(n)
    pos = np.cumsum(np.stack([np.cos(yaw) * step, np.sin(yaw) * step], -1), axis=0)
    return pos, yaw


def test_waypoints_round_trip_against_data_actions():
    spec = DatasetSpec("synthetic", metric_waypoint_spacing=0.25)
    pos, yaw = _trajectory()
    curr, L = 10, 8
    poses = wp.future_poses(pos, yaw, curr, L, spec.metric_waypoint_spacing)
    assert np.allclose(poses, relative_poses(pos, yaw, curr, range(curr + 1, curr + L + 1), spec))
    # GNM labels -> output poses give back the poses
    p, y = wp.gnm_output_poses(torch.as_tensor(wp.gnm_targets(poses)))
    assert np.allclose(p.numpy(), poses[:, :2]) and np.allclose(y.numpy(), poses[:, 2])
    # NoMaD labels -> positions give back the positions
    nd = wp.nomad_targets(poses[:, :2], spec.action_min, spec.action_max)
    back = wp.nomad_output_positions(torch.as_tensor(nd), spec.action_min, spec.action_max)
    assert np.allclose(back.numpy(), poses[:, :2])
    # the poses become exactly the world model's per-step actions of the logged motion
    got = proposal_actions(poses[None, :, :2], poses[None, :, 2], spec)[0]
    want = step_actions(pos[curr : curr + L + 1], yaw[curr : curr + L + 1], spec)
    assert np.allclose(got, want, atol=1e-9)


def test_waypoints_clamp_at_trajectory_ends():
    assert wp.context_indices(2, 5) == [0, 0, 0, 0, 1, 2]
    assert wp.future_indices(27, 5, 30).tolist() == [28, 29, 29, 29, 29]
    yaw = wp.heading_yaw(torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]]))
    assert torch.allclose(yaw, torch.tensor([0.0, torch.pi / 2, torch.pi / 2]))
