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
    res = cem_plan(world, LatentMSECost(), param, x_cond, goal, cfg, torch.Generator().manual_seed(0), plan_prior("recon"))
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
