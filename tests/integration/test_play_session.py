"""The play session without a browser: simulator and recording modes, readouts, re-sync, planning,
and a session opened from a checkpoint the way `arforcing play` opens it."""

import numpy as np
import pytest
import torch

from arforcing.data.format import DatasetPaths
from arforcing.data.registry import get_dataset
from arforcing.evaluation.closed_loop import world_factory_for
from arforcing.evaluation.planning_data import split_trajectories
from arforcing.planning.cem import CEMConfig
from arforcing.planning.costs import LatentMSECost
from arforcing.play.planner import GoalPlanner
from arforcing.play.session import PlaySession
from test_planning import make_toy_dataset, save_tiny_checkpoint, tiny_planning_model

DATASET = "world_office"
SIZE = 16


class ShiftPredictor:
    """A deterministic stand-in world model that follows its actions: each step shifts the last
    context frame sideways by the turn (10 px per radian: a 0.2 rad key turn moves the scene 2 px,
    left and right the opposite ways) and fades it towards grey with the (normalised) forward motion."""

    image_size, context_size, len_traj_pred = SIZE, 4, None

    def identity(self) -> dict:
        return {"label": "shift-stub"}

    def rollout(self, x_cond, actions, rel_t, generators, keep=None):
        frames, last = [], x_cond[:, -1]
        for k in range(actions.shape[1]):
            out = []
            for b in range(x_cond.shape[0]):
                dx, _, dyaw = (float(v) for v in actions[b, k])
                frame = torch.roll(last[b], shifts=int(round(dyaw * 10)), dims=-1)
                out.append(frame * (1 - 0.05 * (dx + 1)))
            last = torch.stack(out)
            frames.append(last)
        out = torch.stack(frames, dim=1)
        return out if keep is None else out[:, list(keep)]


def make_session(root, dataset=DATASET, *, simulator=True, planner=True, idm=None):
    spec = get_dataset(dataset, root=root)
    trajs = split_trajectories(DatasetPaths(root, dataset), "test")
    plan = None
    if planner:
        plan = GoalPlanner(tiny_planning_model(image_size=SIZE), LatentMSECost(), CEMConfig(6, 2, 1, 1), dataset, spec)
    world_for = world_factory_for(root, dataset) if simulator else None
    return PlaySession(ShiftPredictor(), spec, trajs, world_for=world_for, seed=0, planner=plan, idm=idm)


def first_start(session):
    name = sorted(session.trajs)[0]
    return name, session.start_frames(name)[0] + 2


def test_simulator_steps_follow_commands_and_readouts_update(smoke_world):
    s = make_session(smoke_world)
    name, frame = first_start(s)
    st = s.start(name, frame)
    assert st["mode"] == "simulator" and st["horizon_steps"] == 0 and st["psnr"] is None
    assert st["images"]["true"].shape == st["images"]["imagined"].shape == (3, SIZE, SIZE)
    start_img = st["images"]["imagined"].clone()
    st = s.step(key="forward")
    assert st["horizon_steps"] == 1 and st["horizon_s"] == 0.25 and np.isfinite(st["psnr"])
    assert st["idm_error"] is None and not st["idm_available"]
    assert not torch.equal(st["images"]["imagined"], start_img)
    # one spacing unit forward, in world coordinates, unless a wall stopped it
    moved = np.hypot(*(np.array(st["true_path"][-1]) - st["true_path"][0]))
    assert moved == pytest.approx(s.spacing, abs=1e-6) or st["collided"]
    assert st["commanded_path"][-1] == pytest.approx(
        (np.array(st["true_path"][0]) + s.spacing * np.array([np.cos(st["pose"][2]), np.sin(st["pose"][2])])).tolist())

    s.start(name, frame)
    left = s.step(key="left")
    s.start(name, frame)
    right = s.step(key="right")
    assert not torch.equal(left["images"]["imagined"], right["images"]["imagined"])
    assert not torch.equal(left["images"]["true"], right["images"]["true"])  # the simulator turned too
    assert left["pose"][2] - right["pose"][2] == pytest.approx(2 * s.keys["left"][2])
    s.start(name, frame)
    again = s.step(key="left")  # same start, same keys: the same frames
    assert torch.equal(again["images"]["imagined"], left["images"]["imagined"])


def test_resync_reset_and_bad_commands(smoke_world):
    s = make_session(smoke_world)
    name, frame = first_start(s)
    s.start(name, frame)
    for key in ("forward", "forward_left", "forward"):
        st = s.step(key=key)
    assert st["horizon_steps"] == st["steps"] == 3
    st = s.resync()
    assert st["horizon_steps"] == 0 and st["steps"] == 3 and st["psnr"] is None
    assert torch.equal(s.s.context[-1], s.s.true_frames[-1])  # the true view is the context now
    st = s.step(action=[1.0, 0.0, 0.1])
    assert st["horizon_steps"] == 1 and st["steps"] == 4
    st = s.reset()
    assert st["steps"] == 0 and st["start"] == frame and len(st["true_path"]) == 1
    with pytest.raises(ValueError, match="unknown command 'jump'"):
        s.step(key="jump")
    lo, hi = s.start_frames(name)
    with pytest.raises(ValueError, match=rf"start frame {hi + 1} .* expected {lo}\.\.{hi}"):
        s.start(name, hi + 1)
    with pytest.raises(ValueError, match="no trajectory 'nope'"):
        s.start("nope", 5)


def test_recording_mode_plays_the_recorded_actions(tmp_path):
    make_toy_dataset(tmp_path, length=12)
    s = make_session(tmp_path, "toy", simulator=False, planner=False)
    st = s.start("traj_0", 3)
    assert st["mode"] == "recording" and st["frame"] == 3 and st["steps_left"] == 8
    st = s.step(key="left")  # any key: the next recorded step
    assert st["frame"] == 4 and st["pose"] == pytest.approx([*s.trajs["traj_0"].position[4], s.trajs["traj_0"].yaw[4]])
    assert st["commanded_path"][-1] == pytest.approx(st["true_path"][-1], abs=1e-9)
    for _ in range(7):
        st = s.step(key="forward")
    assert st["steps_left"] == 0
    with pytest.raises(ValueError, match="ends at frame 11"):
        s.step(key="forward")
    with pytest.raises(ValueError, match="planning is not available"):
        s.plan(frame=10)


def test_plan_to_a_goal_frame_and_a_map_point(smoke_world):
    s = make_session(smoke_world)
    name, frame = first_start(s)
    s.start(name, frame)
    st = s.plan(frame=frame + 8)
    plan = st["plan"]
    assert plan["goal"] == f"frame {frame + 8}" and plan["remaining"] == plan["steps"] == 8
    assert len(plan["path"]) == 8 and plan["frames"].shape == (8, 3, SIZE, SIZE)
    assert plan["candidates"] == 6 and plan["cost"] == "latent" and np.isfinite(plan["best_cost"])
    st = s.drive_plan(steps=3)
    assert st["plan"]["remaining"] == 5 and st["steps"] == 3
    st = s.drive_plan()
    assert st["plan"]["remaining"] == 0 and st["steps"] == 8
    with pytest.raises(ValueError, match="no plan to drive"):
        s.drive_plan()
    target = s.trajs[name].position[frame + 12]  # a free point: the robot was recorded there
    st = s.plan(point=target.tolist())
    assert st["plan"]["goal"].startswith("point (") and st["plan"]["goal_pose"][:2] == pytest.approx(target.tolist())
    with pytest.raises(ValueError, match="inside or too close to a wall"):
        s.plan(point=[-5.0, -5.0])
    with pytest.raises(ValueError, match="exactly one goal"):
        s.plan()


def test_session_from_a_checkpoint_with_world_metrics(smoke_world, tmp_path):
    """`open_session` as the command calls it: the evaluation's loader, the simulator, the IDM readout."""
    from arforcing.metrics.world_metrics import train_world_metrics
    from arforcing.play.setup import PlaySettings, open_session

    ckpt = save_tiny_checkpoint(tmp_path / "ckpt", latent=SIZE)  # pixel latents: 16 px images
    wm_dir = tmp_path / "wm"
    train_world_metrics(smoke_world, [DATASET], wm_dir, image_size=SIZE, steps=2, max_pairs=64, log=lambda m: None)
    settings = PlaySettings(cem=CEMConfig(4, 2, 1, 1), plan_cost="latent")
    s = open_session(ckpt, smoke_world, DATASET, world_metrics=wm_dir, settings=settings, log=lambda m: None)
    assert s.has_simulator and s.p.identity()["steps"] == "trailing2" and s.p.clip_denoised
    assert s.keys["left"][2] == pytest.approx(s.world_for(sorted(s.trajs)[0]).env.motion.max_turn)
    st = s.start(rng=np.random.default_rng(0))
    st = s.step(key="forward_left")
    assert st["idm_available"] and np.isfinite(st["idm_error"]) and np.isfinite(st["psnr"])
    st = s.plan(frame=min(st["start"] + 8, st["n_frames"] - 1))
    assert len(st["plan"]["path"]) == 8
    with pytest.raises(ValueError, match="trained at 16px but the model runs at 32px"):
        from arforcing.play.setup import load_idm

        load_idm(wm_dir, smoke_world, 32, 1)
