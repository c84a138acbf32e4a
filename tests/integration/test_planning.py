"""CEM planner, parameterisations and costs (stand-in world models; no network weights)."""

import math

import pytest
import torch
from safetensors.torch import load_file

from arforcing.planning.cem import CEMConfig, cem_plan, score_candidates
from arforcing.planning.costs import LatentMSECost, LPIPSCost
from arforcing.planning.parameterization import (
    NWMParameterization,
    PerStepParameterization,
    PlanPrior,
    compose_poses,
    get_parameterization,
    integrate_steps,
    plan_prior,
)
from arforcing.data.actions import unnormalize_xy


# ----------------------------------------------------------------------------- parameterisations
def test_nwm_parameterization_matches_reference(fixtures_dir):
    ref = load_file(str(fixtures_dir / "nwm_data" / "data_actions.safetensors"))
    p = NWMParameterization(8)
    sample = ref["plan.sample"]
    torch.testing.assert_close(p.actions(sample), ref["plan.deltas"], atol=1e-6, rtol=1e-6)
    pos, yaw = p.poses(sample)
    torch.testing.assert_close(pos, ref["plan.pred_positions"], atol=1e-5, rtol=1e-6)
    torch.testing.assert_close(yaw[:, -1], ref["plan.pred_yaw_sum"], atol=1e-6, rtol=1e-6)


def test_nwm_parameterization_applies_pi_once():
    p = NWMParameterization(4)
    fwd = 2 * (1.0 + 2.5) / 7.5 - 1.0  # normalised x of one spacing unit forward; y=0 is normalised 0
    z = torch.tensor([[fwd, 0.0, 0.5]])
    a = p.actions(z)
    assert a[0, :, 2].tolist() == pytest.approx([0.0, 0.0, 0.0, math.pi / 2])
    pos, yaw = p.poses(z)
    assert pos[0, -1].tolist() == pytest.approx([4.0, 0.0], abs=1e-6)
    assert yaw[0, -1].item() == pytest.approx(math.pi / 2)


def test_per_step_round_trip_and_integration():
    p = PerStepParameterization(3)
    # one unit forward, turn +90 deg, one unit forward (now along +y), no turn, one unit forward
    fwd = 2 * (1.0 + 2.5) / 7.5 - 1.0
    z = torch.tensor([[fwd, 0.0, math.pi / 2, fwd, 0.0, 0.0, fwd, 0.0, 0.0]])
    assert torch.equal(p.actions(z).reshape(1, -1), z)
    pos, yaw = p.poses(z)
    torch.testing.assert_close(pos[0], torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]]), atol=1e-5, rtol=0)
    assert yaw[0].tolist() == pytest.approx([math.pi / 2] * 3)


def test_per_step_initial_distribution_and_shapes():
    prior = plan_prior("recon")
    p = get_parameterization("per_step", 8)
    mean, std = p.initial(prior)
    assert mean.shape == std.shape == (24,)
    assert mean[0::3].tolist() == pytest.approx([-0.1] * 8)
    assert std[2].item() == pytest.approx(0.1 * math.pi / math.sqrt(8))
    with pytest.raises(ValueError, match=r"\(B, 24\)"):
        p.actions(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="unknown parameterisation"):
        get_parameterization("spline", 8)


def test_plan_prior_fallback_is_one_unit_forward():
    prior = plan_prior("my_new_dataset")
    xy = unnormalize_xy(torch.tensor(prior.mean[:2]), (-2.5, -4.0), (5.0, 4.0))
    assert xy.tolist() == pytest.approx([1.0, 0.0], abs=1e-6)
    assert plan_prior("recon").mean == (-0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match="std"):
        PlanPrior((0.0, 0.0, 0.0), (-1.0, 0.1, 0.1))


def test_compose_poses():
    local = torch.tensor([[[1.0, 0.0], [1.0, 1.0]]])
    pos, yaw = compose_poses(torch.tensor([[2.0, 3.0]]), torch.tensor([math.pi / 2]), local, torch.tensor([[0.0, 0.5]]))
    torch.testing.assert_close(pos[0], torch.tensor([[2.0, 4.0], [1.0, 4.0]]), atol=1e-6, rtol=0)
    assert yaw[0].tolist() == pytest.approx([math.pi / 2, math.pi / 2 + 0.5])
    # integrate_steps of two steps equals composing the second with the first
    steps = torch.tensor([[[1.0, 0.5], [0.3, -0.2]]])
    turns = torch.tensor([[0.4, -0.1]])
    p_all, y_all = integrate_steps(steps, turns)
    p2, y2 = compose_poses(p_all[:, 0], y_all[:, 0], steps[:, 1:], turns[:, 1:])
    torch.testing.assert_close(p_all[:, 1:], p2)
    torch.testing.assert_close(y_all[:, 1:], y2)


# ----------------------------------------------------------------------------- stand-in world model
class PoseWorld:
    """Predictor whose latent frame k encodes the pose after step k plus noise.

    Channel 0/1/2 = x, y (spacing units) and yaw. `geometry` says how actions move the robot:
    "nwm" (NWM's planner: displacements summed in the start frame) or "se2" (per-step actions in
    the previous pose's frame). The noise comes from the generator, so repeats differ. Records the
    batch size of every call.
    """

    def __init__(self, noise: float = 0.05, geometry: str = "nwm"):
        self.noise = noise
        self.geometry = geometry
        self.calls: list[int] = []

    def poses(self, actions):
        if self.geometry == "se2":
            return PerStepParameterization(actions.shape[1]).poses(actions.reshape(actions.shape[0], -1))
        unnorm = unnormalize_xy(actions[..., :2], (-2.5, -4.0), (5.0, 4.0))
        return unnorm.cumsum(1), actions[..., 2].cumsum(1)

    def encode(self, pos, yaw):  # (B, 2), (B,) -> (B, 3, 2, 2)
        return torch.cat((pos, yaw[:, None]), dim=1)[:, :, None, None].expand(-1, -1, 2, 2).clone()

    def __call__(self, x_cond, actions, generator):
        self.calls.append(actions.shape[0])
        pos, yaw = self.poses(actions)
        frames = torch.stack([self.encode(pos[:, k], yaw[:, k]) for k in range(actions.shape[1])], 1)
        noise = torch.randn(frames.shape, generator=generator)
        return frames + self.noise * noise + 0.0 * x_cond[:, -1:].mean()


def _goal_for(world, param, z):
    pos, yaw = world.poses(param.actions(z))
    return world.encode(pos[:, -1], yaw[:, -1])


def test_cem_batches_all_candidates_and_repeats_in_one_call():
    world, param = PoseWorld(), NWMParameterization(8)
    cfg = CEMConfig(candidates=12, elites=3, repeats=2, iters=2)
    x_cond = torch.zeros(3, 4, 3, 2, 2)
    goal = _goal_for(world, param, torch.tensor([[-0.1, 0.05, 0.1]] * 3))
    res = cem_plan(world, LatentMSECost(), param, x_cond, goal, cfg, torch.Generator().manual_seed(0),
                   plan_prior("recon"))
    assert world.calls == [3 * 2 * 12, 3 * 2 * 12]
    assert res.z.shape == (3, 3) and res.actions.shape == (3, 8, 3)
    assert res.positions.shape == (3, 8, 2) and res.yaw.shape == (3, 8)
    assert res.best_cost.shape == (2, 3) and res.rollout_frames == 2 * 3 * 2 * 12 * 8
    chunked = PoseWorld()
    cem_plan(chunked, LatentMSECost(), param, x_cond, goal, CEMConfig(12, 3, 2, 1, max_batch=20),
             torch.Generator().manual_seed(0), plan_prior("recon"))
    assert chunked.calls == [20, 20, 20, 12]


@pytest.mark.parametrize("name", ["nwm", "per_step"])
def test_cem_finds_the_goal_and_improves_with_iterations(name):
    world = PoseWorld(noise=0.01, geometry="nwm" if name == "nwm" else "se2")
    param = get_parameterization(name, 8)
    true_z = torch.tensor([[-0.1, 0.03, 0.15]])
    goal = _goal_for(world, NWMParameterization(8), true_z)
    x_cond = torch.zeros(1, 4, 3, 2, 2)
    prior = PlanPrior((-0.1, 0.0, 0.0), (0.03, 0.05, 0.1))
    costs = []
    for iters in (1, 6):
        res = cem_plan(world, LatentMSECost(), param, x_cond, goal, CEMConfig(60, 6, 2, iters),
                       torch.Generator().manual_seed(1), prior)
        costs.append(res.elite_cost[-1].item())
    assert costs[1] < costs[0]
    true_pos, true_yaw = world.poses(NWMParameterization(8).actions(true_z))
    assert torch.linalg.norm(res.positions[0, -1] - true_pos[0, -1]).item() < 0.3
    assert abs(res.yaw[0, -1].item() - true_yaw[0, -1].item()) < 0.1


def test_cem_is_deterministic_given_a_generator():
    param = NWMParameterization(8)
    x_cond = torch.zeros(2, 4, 3, 2, 2)
    goal = _goal_for(PoseWorld(), param, torch.tensor([[-0.1, 0.0, 0.2], [0.0, 0.1, -0.1]]))
    cfg = CEMConfig(16, 4, 3, 2)

    def run(seed):
        return cem_plan(PoseWorld(), LatentMSECost(), param, x_cond, goal, cfg,
                        torch.Generator().manual_seed(seed), plan_prior("recon")).z

    assert torch.equal(run(5), run(5))
    assert not torch.equal(run(5), run(6))


def test_score_candidates_averages_repeats_with_different_noise():
    world = PoseWorld(noise=1.0)
    actions = NWMParameterization(2).actions(torch.tensor([[-0.1, 0.0, 0.0], [0.2, 0.1, 0.3]]))[None]
    x_cond, goal = torch.zeros(1, 4, 3, 2, 2), torch.zeros(1, 3, 2, 2)
    cost = LatentMSECost()
    got = score_candidates(world, cost, x_cond, goal, actions, 3, torch.Generator().manual_seed(3))
    # redo by hand with the same generator stream: one batch in (repeat, candidate) order
    pred = PoseWorld(noise=1.0)(x_cond.expand(6, -1, -1, -1, -1), actions[0].repeat(3, 1, 1),
                                torch.Generator().manual_seed(3))
    per = cost(pred[:, -1], goal.expand(6, -1, -1, -1)).reshape(3, 2)
    torch.testing.assert_close(got[0], per.mean(0))
    assert per[0, 0] != per[1, 0]  # repeats saw different noise


def test_cem_config_validation():
    with pytest.raises(ValueError, match="elites"):
        CEMConfig(candidates=4, elites=5)
    with pytest.raises(ValueError, match="repeats"):
        CEMConfig(repeats=0)


# ----------------------------------------------------------------------------- costs
def test_latent_cost():
    a, b = torch.zeros(2, 4, 3, 3), torch.ones(2, 4, 3, 3)
    b[1] = 2.0
    assert LatentMSECost()(a, b).tolist() == [1.0, 4.0]
    with pytest.raises(ValueError, match="goal"):
        LatentMSECost()(a, b[:, :3])


def test_lpips_cost_decodes_and_chunks():
    lpips = pytest.importorskip("lpips")
    torch.manual_seed(0)  # stand-in LPIPS: random AlexNet trunk, shipped linear heads (no download)
    net = lpips.LPIPS(net="alex", pretrained=True, pnet_rand=True, verbose=False).eval()
    decoded = []

    def decode(lat):
        decoded.append(lat.shape[0])
        return torch.tanh(lat[:, :3].repeat_interleave(16, -1).repeat_interleave(16, -2))

    cost = LPIPSCost(lambda x, y: net(x, y), decode, batch_size=2)
    lat = torch.randn(5, 4, 4, 4, generator=torch.Generator().manual_seed(0))
    goal = cost.goal_from_latent(lat)
    assert goal.shape == (5, 3, 64, 64)
    c = cost(lat, goal)
    assert c.shape == (5,) and torch.allclose(c, torch.zeros(5), atol=1e-6)
    assert max(decoded) <= 2
    other = cost(lat.flip(0), goal)
    assert (other[[0, 1, 3, 4]] > 1e-4).all()


# ----------------------------------------------------------------------------- open-loop evaluation
import json  # noqa: E402

import numpy as np  # noqa: E402

from arforcing.data.format import write_eval_index, write_split, write_trajectory  # noqa: E402
from arforcing.data.registry import DatasetSpec, register_dataset  # noqa: E402
from arforcing.data.format import DatasetPaths  # noqa: E402
from arforcing.data.registry import get_dataset  # noqa: E402
from arforcing.evaluation import planning as ep  # noqa: E402
from arforcing.planning.parameterization import load_proposals  # noqa: E402
from arforcing.planning.proposals import FileProposals, RankedProposals  # noqa: E402


def make_toy_dataset(root, n_traj=2, length=40, size=16, dataset="toy"):
    """Trajectories driving forward ~1 spacing unit per frame with a slow turn; frames encode the pose."""
    register_dataset(DatasetSpec(dataset, 0.25), root=root)
    names = []
    for i in range(n_traj):
        t = np.arange(length)
        yaw = 0.03 * t * (1 if i % 2 == 0 else -1)
        pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
        frames = np.zeros((length, size, size, 3), np.uint8)
        frames[..., 0] = (t[:, None, None] * 6) % 256
        frames[..., 1] = np.linspace(0, 255, size)[None, None, :].astype(np.uint8)
        frames[..., 2] = 40 * i
        name = f"traj_{i}"
        write_trajectory(root / dataset / name, frames, pos, yaw)
        names.append(name)
    write_split(root / "data_splits" / dataset / "test" / "traj_names.txt", names)
    return names


def tiny_planning_model(context_size=4, image_size=16, latent=8, steps=2, calls=None):
    from arforcing.diffusion import create_diffusion
    from arforcing.models.cdit import CDiT
    from arforcing.planning.cem import rollout_predictor
    from arforcing.tokenizers import get_tokenizer

    torch.manual_seed(0)
    model = CDiT(input_size=latent, context_size=context_size, patch_size=2, in_channels=3, hidden_size=32,
                 depth=1, num_heads=2).eval()
    for p_ in model.parameters():  # NWM's init zeroes the output layer; make predictions depend on inputs
        torch.nn.init.normal_(p_, std=0.05)
    inner = rollout_predictor(model, create_diffusion(""), sampler="ddim", steps=steps)

    def predict(x_cond, actions, generator):
        if calls is not None:
            calls.append(tuple(actions.shape))
        return inner(x_cond, actions, generator)

    return ep.PlanningModel(predict, get_tokenizer("pixel", resolution=latent), image_size, context_size,
                            (3, latent, latent), torch.device("cpu"), {"name": "tiny-test-cdit"})


SMALL = ep.PlanEvalConfig(horizons_s=(2, 4), seed=3)


def small_cem(model, root, param="nwm", cost="latent", dataset="toy"):
    """CEM with 6 candidates, 2 elites, 2 repeats under the weight-free latent cost."""
    return ep.cem_planner(model, dataset, root=root, param=param, cost=cost, cem=CEMConfig(6, 2, 2, 1))


def test_eval_plan_end_to_end_and_resume(tmp_path):
    make_toy_dataset(tmp_path)
    calls = []
    model = small_cem(tiny_planning_model(calls=calls), tmp_path)
    out = ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "out", SMALL, limit=3, progress=False)
    doc = json.loads((tmp_path / "out" / "plan_toy.json").read_text())
    assert doc["schema"] == "arforcing.eval.plan/1" and doc == json.loads(json.dumps(out))
    assert set(doc["horizons"]) == {"2", "4"}
    h2, h4 = doc["horizons"]["2"], doc["horizons"]["4"]
    assert (h2["frames"], h2["decisions"], h4["frames"], h4["decisions"]) == (8, 1, 16, 2)
    assert h2["n"] == 3 and set(h2["metrics"]) == {"ate", "rpe", "pos_err", "yaw_err"}
    assert h2["metrics"]["ate"]["ci_low"] <= h2["metrics"]["ate"]["mean"] <= h2["metrics"]["ate"]["ci_high"]
    s = next(r for r in doc["samples"] if r["frames"] == 16)
    assert len(s["plan"]["positions"]) == 16 and len(s["gt"]["positions"]) == 16 and len(s["final_cost"]) == 2
    assert doc["config"]["prior"]["source"].startswith("default")
    assert doc["index"]["source"].startswith("generated")
    # one CEM batch (S*R*M = 12 rows) + one imagined rollout of the chosen plan per decision
    assert calls.count((12, 8, 3)) == 3 * (1 + 2) and calls.count((1, 8, 3)) == 3 * (1 + 2)
    # rerun: nothing is recomputed, same numbers
    calls.clear()
    again = ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "out", SMALL, limit=3, progress=False)
    assert calls == [] and again["samples"] == out["samples"]
    # a different configuration is refused instead of mixed in
    with pytest.raises(ValueError, match="different run.*config"):
        ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "out", ep.PlanEvalConfig(**{**SMALL.__dict__, "seed": 4}),
                         limit=3, progress=False)


def test_eval_plan_is_deterministic_and_resume_matches_fresh(tmp_path):
    make_toy_dataset(tmp_path)
    model = small_cem(tiny_planning_model(), tmp_path, param="per_step")
    cfg = ep.PlanEvalConfig(**{**SMALL.__dict__, "horizons_s": (2,)})
    full = ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "a", cfg, limit=2, progress=False)
    # simulate an interrupted run: only the first sample finished
    first = ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "b", cfg, limit=1, progress=False)
    shards = list((tmp_path / "b" / "plan_toy.work").glob("shard_*.json"))
    assert len(shards) == 1 and first["samples"][0] == full["samples"][0]
    # resuming that directory with the full subset computes only the missing sample
    resumed = ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "b", cfg, limit=2, progress=False)
    assert resumed["samples"] == full["samples"]
    assert len(list((tmp_path / "b" / "plan_toy.work").glob("shard_*.json"))) == 2


def test_eval_plan_bad_input(tmp_path):
    names = make_toy_dataset(tmp_path)
    model = small_cem(tiny_planning_model(), tmp_path)
    index = tmp_path / "data_splits" / "toy" / "test" / "navigation_eval.pkl"
    write_eval_index(index, [(names[0], 10, 8, 8), (names[1], 35, 8, 8)])  # 35 + 8 > 39
    with pytest.raises(ValueError, match=r"entry 1 \('traj_1', curr_time 35.*frames 0..39"):
        ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "out", SMALL, progress=False)
    write_eval_index(index, [(names[0], 1, 8, 8)])  # context of 4 frames needs curr >= 3
    with pytest.raises(ValueError, match="context 4"):
        ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "out", SMALL, progress=False)
    index.unlink()
    with pytest.raises(ValueError, match="smaller than the checkpoint's 32x32"):
        ep.evaluate_plan(small_cem(tiny_planning_model(image_size=32, latent=8), tmp_path), tmp_path, "toy",
                         tmp_path / "o", SMALL, progress=False)
    with pytest.raises(ValueError, match="do not match the checkpoint"):
        bad = tiny_planning_model()
        bad.latent_shape = (4, 8, 8)
        ep.evaluate_plan(small_cem(bad, tmp_path), tmp_path, "toy", tmp_path / "o", SMALL, progress=False)
    with pytest.raises(ValueError, match="multiple of the 8-frame"):
        ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "o", ep.PlanEvalConfig(horizons_s=(3,)), progress=False)
    write_split(tmp_path / "data_splits" / "toy" / "test" / "traj_names.txt", [])
    with pytest.raises(ValueError, match="split .* is empty"):
        ep.evaluate_plan(model, tmp_path, "toy", tmp_path / "o", SMALL, progress=False)


def test_eval_plan_lpips_unavailable_says_so(tmp_path, monkeypatch):
    make_toy_dataset(tmp_path)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no_weights"))
    with pytest.raises(ValueError, match="--cost latent"):
        small_cem(tiny_planning_model(), tmp_path, cost="lpips")


def test_proposals_are_ranked_and_scored(tmp_path):
    names = make_toy_dataset(tmp_path)
    model = tiny_planning_model()
    fwd = np.cumsum(np.tile([[1.0, 0.0]], (8, 1)), axis=0)
    left = np.cumsum(np.tile([[0.7, 0.7]], (8, 1)), axis=0)
    doc = {"format": "arforcing-plan-proposals", "version": 1, "dataset": "toy",
           "samples": [{"traj": names[0], "curr": 5, "positions": [left.tolist(), fwd.tolist()]},
                       {"traj": names[1], "curr": 12, "positions": [fwd.tolist(), left.tolist()]}]}
    path = tmp_path / "props.json"
    path.write_text(json.dumps(doc))

    def ranked(file):
        props = load_proposals(file, "toy")
        ranker = RankedProposals(FileProposals(props, str(file)), model, ep.model_cost(model, "latent"), 2,
                                 repeats=2, spec=get_dataset("toy", root=tmp_path))
        return ranker, ep.proposal_samples(DatasetPaths(tmp_path, "toy"), props, file, model.context_size)

    ranker, samples = ranked(path)
    out = ep.evaluate_plan(ranker, tmp_path, "toy", tmp_path / "out", SMALL, samples=samples, progress=False)
    assert out["mode"] == "proposals" and list(out["horizons"]) == ["2"]
    for rec in out["samples"]:
        assert rec["chosen"] == int(np.argmin(rec["cost"])) == rec["ranking"][0]
        assert rec["plan"]["positions"] == rec["proposals"]["positions"][rec["chosen"]]
        assert rec["metrics_oracle"]["ate"] <= min(rec["metrics"]["ate"], rec["metrics_first"]["ate"])
    assert set(out["horizons"]["2"]) >= {"metrics", "metrics_first", "metrics_oracle"}
    # the same file as NPZ gives the same scores
    npz = tmp_path / "props.npz"
    np.savez(npz, traj=np.array(names[:2]), curr=np.array([5, 12]),
             positions=np.array([[left, fwd], [fwd, left]]))
    ranker, samples = ranked(npz)
    out2 = ep.evaluate_plan(ranker, tmp_path, "toy", tmp_path / "out2", SMALL, samples=samples, progress=False)
    assert [r["cost"] for r in out2["samples"]] == [r["cost"] for r in out["samples"]]
    bad = dict(doc, samples=[{"traj": names[0], "curr": 35, "positions": [fwd.tolist()]}])
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="sample 0"):
        ranked(path)


def test_proposal_actions_round_trip_with_per_step_poses():
    from arforcing.planning.parameterization import proposal_actions

    p = PerStepParameterization(5)
    z = torch.tensor([[-0.05, 0.02, 0.1, 0.0, -0.03, -0.2, -0.1, 0.0, 0.05, -0.07, 0.01, 0.0, -0.02, 0.0, 0.3]])
    pos, yaw = p.poses(z)
    actions = proposal_actions(pos.double().numpy(), yaw.double().numpy(), DatasetSpec("x", 1.0))
    np.testing.assert_allclose(actions[0], p.actions(z)[0].numpy(), atol=1e-5)


# ----------------------------------------------------------------------------- CLI
def save_tiny_checkpoint(path, context_size=4, latent=8):
    """A model dir (save_model) with a pixel-latent CDiT: load_world_model infers pixel latents at
    image size = input size."""
    from arforcing.models.cdit import CDiT
    from arforcing.models.checkpoint import save_model

    torch.manual_seed(0)
    model = CDiT(input_size=latent, context_size=context_size, patch_size=2, in_channels=3, hidden_size=32,
                 depth=1, num_heads=2)
    for p_ in model.parameters():
        torch.nn.init.normal_(p_, std=0.05)
    save_model(path, model, ema_is_model=True)
    return path


def test_cli_eval_plan(tmp_path, capsys, monkeypatch):
    from arforcing.cli import main

    make_toy_dataset(tmp_path)
    ckpt = save_tiny_checkpoint(tmp_path / "ckpt")
    args = ["eval", "plan", "--checkpoint", str(ckpt), "--data", str(tmp_path), "--dataset", "toy",
            "--out", str(tmp_path / "out"), "--cost", "latent", "--candidates", "4", "--elites", "2",
            "--repeats", "1", "--horizons", "2,4", "--limit", "2", "--steps", "2", "--no-progress"]
    assert main(args) == 0
    doc = json.loads((tmp_path / "out" / "plan_toy.json").read_text())
    assert doc["model"]["checkpoint_sha256"] and doc["model"]["steps"] == 2
    assert doc["config"]["cem"] == {"candidates": 4, "elites": 2, "repeats": 1, "iters": 1, "max_batch": None}
    assert "--candidates 4" in doc["command"] and "plan 2s (2 samples)" in capsys.readouterr().out
    assert main(args[:-3] + ["--horizons", "3", "--no-progress"]) == 2
    assert "multiple of the 8-frame decision stride" in capsys.readouterr().err
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no_weights"))
    lpips_args = [a if a != "latent" else "lpips" for a in args]
    assert main(lpips_args) == 2
    err = capsys.readouterr().err
    assert "alexnet-owt-7be5be79.pth" in err and "--cost latent" in err
    ctx8 = save_tiny_checkpoint(tmp_path / "ctx8", context_size=8)
    write_eval_index(tmp_path / "data_splits" / "toy" / "test" / "navigation_eval.pkl", [("traj_0", 3, 8, 8)])
    assert main(args[:2] + ["--checkpoint", str(ctx8)] + args[4:]) == 2
    assert "context 8" in capsys.readouterr().err
