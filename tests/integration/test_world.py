"""The embedded world: renderer geometry, layouts, driver behaviour, simulator API."""

from __future__ import annotations

import numpy as np
import pytest

from arforcing.data.actions import step_actions
from arforcing.world.drive import Driver, wrap
from arforcing.world.layout import STYLES, LayoutConfig, generate_layout
from arforcing.world.presets import ENVIRONMENTS, HELDOUT_ENVS, TRAIN_ENVS, get_env
from arforcing.world.render import Camera, Lighting, Renderer
from arforcing.world.sim import World, goal_reached
from arforcing.world.textures import TextureSet


def _flat_textures(t: int = 8) -> TextureSet:
    """Uniform colours: walls red, floor green, ceiling blue (no texture, to measure geometry)."""
    def fill(c):
        return np.broadcast_to(np.asarray(c, np.float32), (t, t, 3)).copy()
    return TextureSet("flat", fill((1, 0, 0))[None], fill((1, 1, 0))[None], fill((0, 1, 0)), fill((0, 0, 1)),
                      "texture", 1.0, 1.0)


def _room(n: int = 12) -> np.ndarray:
    grid = np.zeros((n, n), np.int32)
    grid[[0, -1], :] = 1
    grid[:, [0, -1]] = 1
    return grid


NO_FOG = Lighting(fog_color=(0, 0, 0), fog_distance=1e9, brightness=1.0, side_contrast=0.0)


# ----------------------------------------------------------------------------------- renderer


@pytest.mark.parametrize("dist", [1.5, 3.0, 6.0])
def test_wall_height_matches_perspective_projection(dist):
    # Camera at x = 11 - dist facing +x towards the wall face at x = 11 (the east border).
    cam = Camera(width=33, height=96, fov_deg=90, supersample=1, eye_height=0.4)
    r = Renderer(_room(), _flat_textures(), cam, NO_FOG, wall_height=1.0)
    frame = r.render(11.0 - dist, 6.0, 0.0)
    column = frame[:, 16].astype(int)
    red_rows = np.flatnonzero((column[:, 0] > 200) & (column[:, 1] < 50))
    focal = (33 / 2) / np.tan(np.radians(45))
    offs = np.arange(96) + 0.5 - 48
    expected = np.flatnonzero((offs / focal >= -(1.0 - 0.4) / dist) & (offs / focal <= 0.4 / dist))
    assert abs(len(red_rows) - len(expected)) <= 1
    assert abs(red_rows.min() - expected.min()) <= 1 and abs(red_rows.max() - expected.max()) <= 1
    # Below the wall is floor (green), above it ceiling (blue).
    assert column[-1, 1] > 200 and column[-1, 0] < 50
    assert column[0, 2] > 200 and column[0, 0] < 50


def test_render_is_deterministic_and_shaped():
    env = get_env("world_office")
    w = World(env, size=24)
    pose = np.array([*w.planner.points[10], 0.7])
    a, b = w.render(pose), w.render(pose.copy())
    assert a.dtype == np.uint8 and a.shape == (24, 32, 3)
    assert np.array_equal(a, b)
    turned = w.render(pose + [0, 0, 0.3])
    assert np.abs(turned.astype(int) - a).mean() > 2  # turning changes the view


def test_turning_shifts_the_image_sideways():
    # A small left turn moves image content to the right: compare against shifted copies.
    w = World("world_garden", size=48, supersample=1)
    pose = np.array([*w.planner.points[len(w.planner.points) // 2], 0.3])
    a = w.render(pose).astype(float)
    focal = (64 / 2) / np.tan(np.radians(45))
    dyaw = np.arctan(4 / focal)  # ~4 px at the centre
    b = w.render(pose + [0, 0, dyaw]).astype(float)
    err = {s: np.abs(b[:, 8 + s: 56 + s] - a[:, 8:56]).mean() for s in range(-6, 7)}
    assert min(err, key=err.get) in (3, 4, 5)


def test_camera_validation():
    with pytest.raises(ValueError, match="fov"):
        Camera(fov_deg=200)
    with pytest.raises(ValueError, match="supersample"):
        Camera(supersample=3)
    with pytest.raises(ValueError, match="grid"):
        Renderer(np.full((5, 5), 9), _flat_textures(), Camera(), NO_FOG)


# ------------------------------------------------------------------------------------ layouts


@pytest.mark.parametrize("style", STYLES)
def test_layouts_are_enclosed_connected_and_seeded(style):
    from scipy import ndimage

    cfg = LayoutConfig(style, 22, 20, n_landmarks=5)
    lay = generate_layout(cfg, np.random.default_rng(3), n_walls=3, n_landmarks=5)
    again = generate_layout(cfg, np.random.default_rng(3), n_walls=3, n_landmarks=5)
    other = generate_layout(cfg, np.random.default_rng(4), n_walls=3, n_landmarks=5)
    g = lay.grid
    assert g.shape == (20, 22) and np.array_equal(g, again.grid) and not np.array_equal(g, other.grid)
    assert (g[[0, -1], :] > 0).all() and (g[:, [0, -1]] > 0).all()
    assert ndimage.label(g == 0)[1] == 1  # one connected free region
    assert 0.25 < (g == 0).mean() < 0.9
    landmarks = g[g > 3]
    assert len(landmarks) == len(np.unique(landmarks)) >= 3  # distinct, each used once


def test_clearance_is_exact_distance_to_nearest_wall():
    lay = generate_layout(LayoutConfig("maze", 16, 16), np.random.default_rng(0), 2, 2)
    pts = np.random.default_rng(1).uniform(0.5, 15.5, (200, 2))
    solid = np.argwhere(lay.grid > 0)  # (iy, ix)
    gx = np.maximum(np.abs(solid[None, :, 1] + 0.5 - pts[:, :1]) - 0.5, 0)
    gy = np.maximum(np.abs(solid[None, :, 0] + 0.5 - pts[:, 1:]) - 0.5, 0)
    brute = np.minimum(np.hypot(gx, gy).min(axis=1), 2.0)
    np.testing.assert_allclose(lay.clearance(pts), brute, atol=1e-12)
    far = np.array([[-30.0, 5.0], [5.0, 99.0], [16.4, 16.4], [-0.2, -0.2]])  # outside the map: in a wall
    np.testing.assert_array_equal(lay.clearance(far, reach=4), 0.0)


# ------------------------------------------------------------------------------------- driver


@pytest.mark.parametrize("name", list(ENVIRONMENTS))
def test_driver_moves_like_a_robot(name):
    w = World(name, size=24, seed=1)
    m = w.env.motion
    pos, yaw = Driver(w.planner, m, np.random.default_rng(7)).run(160)
    again = Driver(w.planner, m, np.random.default_rng(7)).run(160)
    assert np.array_equal(pos, again[0]) and np.array_equal(yaw, again[1])
    assert (w.layout.clearance(pos) >= m.radius - 1e-9).all()  # never touches a wall
    poses = np.concatenate([pos, yaw[:, None]], axis=1)
    rel = np.array([w.relative_action(a, b) for a, b in zip(poses[:-1], poses[1:])])  # spacing units
    assert (rel[:, 0] >= -1e-9).all()  # never backwards
    assert np.abs(rel[:, 1]).max() < 0.2 * np.abs(rel[:, 0]).max()  # no sideways motion
    assert np.abs(rel[:, 2]).max() <= m.max_turn + 1e-9  # bounded turn rate ...
    assert np.abs(np.diff(rel[:, 2])).max() <= 2 * m.turn_accel + 6 * m.turn_noise  # ... changing smoothly
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert 0.7 * m.step < step.mean() < 1.1 * m.step
    assert (step < 1e-9).mean() < 0.1 and step.std() > 0.02 * m.step  # mostly moving, speed noise


def test_driver_revisits_places():
    # Long trajectories loop back: some pose comes within 1 m of one >= 60 frames earlier.
    w = World("world_garden", size=24, seed=2)
    hits = 0
    for s in range(4):
        pos, _ = Driver(w.planner, w.env.motion, np.random.default_rng(s)).run(240)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        far_in_time = np.abs(np.arange(240)[:, None] - np.arange(240)[None]) >= 60
        hits += bool((d[far_in_time] < 1.0).any())
    assert hits >= 2


# ---------------------------------------------------------------------------------- simulator


def test_reset_is_seeded_and_collision_free():
    w = World("world_warehouse", size=24)
    f1, p1 = w.reset(seed=5)
    f2, p2 = w.reset(seed=5)
    _, p3 = w.reset(seed=6)
    assert np.array_equal(p1, p2) and np.array_equal(f1, f2) and not np.array_equal(p1, p3)
    assert w.is_free(p1)
    with pytest.raises(ValueError, match="wall"):
        w.reset(start_pose=[0.5, 0.5, 0.0])  # inside the border wall


def test_step_equals_render_of_integrated_pose():
    w = World("world_office", size=24)
    _, pose = w.reset(seed=0)
    w.reset(start_pose=pose)
    frame, new, collided = w.step([0.4, 0.1, 0.05])  # spacing units, radians; short: no wall
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.array([0.4, 0.1]) * w.spacing
    expect = np.array([pose[0] + c * d[0] - s * d[1], pose[1] + s * d[0] + c * d[1], wrap(pose[2] + 0.05)])
    assert not collided
    np.testing.assert_allclose(new, expect, atol=1e-12)
    assert np.array_equal(frame, w.render(expect))


def test_driving_into_a_wall_stops_at_the_margin_and_reports():
    w = World("world_office", size=24)
    lay = w.layout
    # Start in the free cell next to a wall on its east side, facing east.
    iy, ix = next((y, x) for y, x in np.argwhere(lay.grid == 0) if lay.grid[y, x + 1] > 0 and
                  w.is_free([x + 0.5, y + 0.5, 0]))
    w.reset(start_pose=[ix + 0.5, iy + 0.5, 0.0])
    collided_any = False
    for _ in range(6):
        _, pose, collided = w.step([2.0, 0.0, 0.0])  # 2 spacings per step: reaches the wall
        collided_any |= collided
    assert collided_any and collided  # keeps reporting while pushing into the wall
    assert abs(lay.clearance(pose[None, :2])[0] - w.radius) < 2e-3  # stopped at the margin
    assert abs(pose[0] - (ix + 1 - w.radius)) < 2e-3 and abs(pose[1] - (iy + 0.5)) < 1e-9
    _, back, collided = w.step([0.0, 0.0, np.pi])  # turning in place is always allowed
    assert not collided and abs(wrap(back[2] - np.pi)) < 1e-9


def test_normalized_step_actions_replay_a_driven_trajectory():
    # Actions from the data layer's step_actions (normalised, the model's convention) replayed
    # in the simulator reproduce the poses and the frames.
    w = World("world_garden", size=24, seed=3)
    poses = w.episode(30, seed=1)
    actions = step_actions(poses[:, :2], poses[:, 2], w.spec)
    w.reset(start_pose=poses[0])
    for k, a in enumerate(actions, start=1):
        frame, pose, collided = w.step(a, normalized=True)
        assert not collided
        np.testing.assert_allclose(pose[:2], poses[k, :2], atol=1e-9)
        assert abs(wrap(pose[2] - poses[k, 2])) < 1e-9
    assert np.array_equal(frame, w.render(poses[-1]))
    np.testing.assert_allclose(w.relative_action(poses[3], poses[4], normalized=True), actions[3], atol=1e-12)


def test_goal_reached_tolerances():
    g = [1.0, 2.0, 3.1]
    assert goal_reached([1.3, 2.0, -3.1], g, pos_tol=0.5, yaw_tol=0.2)  # yaw wraps across pi
    assert not goal_reached([1.6, 2.0, 3.1], g, pos_tol=0.5, yaw_tol=0.2)
    assert not goal_reached([1.0, 2.0, 2.5], g, pos_tol=0.5, yaw_tol=0.2)


def test_environment_roles():
    assert len(TRAIN_ENVS) >= 3 and HELDOUT_ENVS == ("world_heldout",)
    tex = {get_env(n).texture_set for n in TRAIN_ENVS}
    assert get_env("world_heldout").texture_set not in tex  # an unseen look
    assert len({get_env(n).spacing for n in ENVIRONMENTS}) == len(ENVIRONMENTS)


# --------------------------------------------------------------------------------- generation


def _hashes(root):
    import hashlib

    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def smoke_root(tmp_path_factory):
    from arforcing.cli import main

    root = tmp_path_factory.mktemp("world_smoke")
    assert main(["world", "generate", "--out", str(root), "--preset", "smoke", "--no-progress"]) == 0
    return root


def test_smoke_passes_the_data_checker(smoke_root, capsys):
    from arforcing.cli import main
    from arforcing.world.presets import PRESETS

    for env in PRESETS["smoke"].envs:
        assert main(["data", "check", str(smoke_root), "--dataset", env, "--horizon", "16"]) == 0, env
    out = capsys.readouterr().out
    assert out.count("OK") >= 2 and "FAILED" not in out


def test_smoke_layout_splits_indices_and_registry(smoke_root):
    import json

    from arforcing.data.format import DatasetPaths, load_trajectory, read_eval_index, read_split
    from arforcing.data.registry import get_dataset
    from arforcing.world.presets import PRESETS

    p = PRESETS["smoke"]
    manifest = json.loads((smoke_root / "world" / "manifest.json").read_text())
    assert manifest["size"] == [p.size, round(p.size * 4 / 3)]
    for name in p.envs:
        env, paths = get_env(name), DatasetPaths(smoke_root, name)
        assert get_dataset(name, smoke_root).metric_waypoint_spacing == env.spacing
        train, test = read_split(paths.split_file("train")), read_split(paths.split_file("test"))
        if env.heldout:
            assert train == [] and len(test) == p.heldout_trajectories  # never trained on
        else:
            assert len(train) + len(test) == p.trajectories and train and test and not set(train) & set(test)
        for traj in train + test:
            t = load_trajectory(paths.traj_dir(traj))
            assert t.n_frames == p.frames and t.position.dtype == np.float64
        from PIL import Image

        with Image.open(paths.traj_dir(test[0]) / "0.jpg") as im:
            assert im.size == (round(p.size * 4 / 3), p.size)
        for kind in ("time", "rollout", "navigation_eval"):
            entries = read_eval_index(paths.eval_index("test", kind))
            assert entries and {e.traj_name for e in entries} <= set(test)
            horizon = p.nav_horizon if kind == "navigation_eval" else p.eval_horizon
            for e in entries:
                assert 3 <= e.curr_time and e.curr_time + horizon <= p.frames - 1
                if kind == "navigation_eval":
                    assert e.min_goal == e.max_goal == horizon
                else:
                    assert e.min_goal == max(-64, -e.curr_time) and e.max_goal == min(64, p.frames - 1 - e.curr_time)
        # The saved map is the one the frames were rendered in.
        k = manifest["envs"][name]["layout_of"][test[0]]
        w = World.from_root(smoke_root, name, layout_index=k)
        t = load_trajectory(paths.traj_dir(test[0]))
        with Image.open(t.frame_path(5)) as im:
            jpeg = np.asarray(im.convert("RGB")).astype(int)
        assert np.abs(w.render([*t.position[5], t.yaw[5]]).astype(int) - jpeg).mean() < 4  # JPEG q95 noise only


def test_generation_is_deterministic(smoke_root, tmp_path):
    from arforcing.world.generate import GenerateConfig, generate

    generate(GenerateConfig(out=tmp_path / "again", preset="smoke", progress=False))
    generate(GenerateConfig(out=tmp_path / "seed1", preset="smoke", envs=("world_office",), seed=1, progress=False))
    a, b = _hashes(smoke_root), _hashes(tmp_path / "again")
    assert a == b and len(a) > 400
    c = _hashes(tmp_path / "seed1")
    assert c["world_office/office_0000/traj_data.pkl"] != a["world_office/office_0000/traj_data.pkl"]


def test_generate_refuses_to_clobber_and_validates(smoke_root, tmp_path):
    from arforcing.world.generate import GenerateConfig, generate

    with pytest.raises(FileExistsError, match="overwrite"):
        generate(GenerateConfig(out=smoke_root, preset="smoke", progress=False))
    with pytest.raises(ValueError, match="frames"):
        GenerateConfig(out=tmp_path, preset="smoke", frames=10)
    with pytest.raises(ValueError, match="environment"):
        GenerateConfig(out=tmp_path, preset="smoke", envs=("world_mars",))
    with pytest.raises(ValueError, match="step_scale"):
        GenerateConfig(out=tmp_path, preset="smoke", step_scale=10.0)
    # The learnability knobs: longer steps change the registered spacing; the simulator follows.
    m = generate(GenerateConfig(out=tmp_path, preset="smoke", envs=("world_garden",), trajectories=2, frames=24,
                                size=24, step_scale=1.5, turn_scale=0.5, texture_detail=2, progress=False))
    e = m["envs"]["world_garden"]
    assert e["trajectories"] == 2 and m["size"] == [24, 32]
    assert e["metric_waypoint_spacing"] == pytest.approx(0.42) and 0.7 * 0.42 < e["mean_step"] < 1.1 * 0.42
    w = World.from_root(tmp_path, "world_garden")
    assert w.spacing == pytest.approx(0.42) and w.env.motion.max_turn == pytest.approx(0.11)
    assert w.render([*w.planner.points[0], 0.0]).shape == (24, 32, 3)


def test_world_show_writes_a_png(smoke_root, tmp_path):
    from PIL import Image

    from arforcing.cli import main

    out = tmp_path / "sheet.png"
    assert main(["world", "show", str(smoke_root), "--dataset", "world_office", "--traj", "1", "--out", str(out)]) == 0
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 600 and im.size[1] > 300
    assert main(["world", "show", str(smoke_root), "--dataset", "world_office", "--traj", "99"]) == 2


# Every file of NWM's layout that NWM's scripts open (facebookresearch/nwm), relative to the
# working directory those scripts must run in (ROOT), and where NWM opens it:
NWM_FILES = (
    # datasets.py BaseDataset.__init__: open(os.path.join(data_split_folder, traj_names)).read().split("\n");
    # train.py passes data_config["train"] / ["test"] with the default traj_names="traj_names.txt",
    # isolated_nwm_infer.py get_dataset_eval passes eval_datasets[d]["test"] and traj_names='traj_names.txt'
    "data_splits/{env}/train/traj_names.txt",
    "data_splits/{env}/test/traj_names.txt",
    # planning_eval.py get_dataset_eval: TrajectoryEvalDataset(..., traj_names="rollout_traj_names.txt")
    "data_splits/{env}/test/rollout_traj_names.txt",
    # isolated_nwm_infer.py get_dataset_eval: predefined_index=f"data_splits/{dataset_name}/test/{eval_type}.pkl",
    # eval_type 'time' or 'rollout'; datasets.py BaseDataset._load_index: pickle.load(f) -> index_to_data
    "data_splits/{env}/test/time.pkl",
    "data_splits/{env}/test/rollout.pkl",
    # planning_eval.py get_dataset_eval: predefined_index=f"data_splits/{dataset_name}/test/navigation_eval.pkl"
    "data_splits/{env}/test/navigation_eval.pkl",
    # misc.py (at import) and datasets.py BaseDataset.__init__: open("config/data_config.yaml")
    "config/data_config.yaml",
    # train.py, isolated_nwm_infer.py main, planning_eval.py WM_Planning_Evaluator: open("config/eval_config.yaml")
    # as the defaults the --config/--exp file updates
    "config/eval_config.yaml",
    # planning_eval.py (at import): open("config/data_hyperparams_plan.yaml"); data_hyperparams[dataset]["mu"]
    "config/data_hyperparams_plan.yaml",
)
# Not opened, only written: datasets.py _load_index without a predefined index writes
# <data_split_folder>/dataset_dist_<min>_to_<max>_n<context>_len_traj_pred_<len>.pkl.


def _nwm_lines(path):
    """traj_names as NWM reads them: split on newlines, one empty string removed."""
    with open(path) as f:
        names = f.read().split("\n")
    if "" in names:
        names.remove("")
    return names


def _plain_pickle(path):
    """pickle.load as NWM does, refusing any class: only built-in containers and scalars load."""
    import pickle

    class Plain(pickle.Unpickler):
        def find_class(self, module, name):
            raise AssertionError(f"{path}: pickles {module}.{name}; NWM needs a plain list")

    with open(path, "rb") as f:
        return Plain(f).load()


def test_smoke_writes_every_file_nwm_opens_in_its_format(smoke_root):
    import yaml

    from arforcing.data.format import read_split
    from arforcing.world.presets import PRESETS

    p = PRESETS["smoke"]
    for env in p.envs:
        for rel in NWM_FILES:
            assert (smoke_root / rel.format(env=env)).is_file(), rel.format(env=env)
    data_config = yaml.safe_load((smoke_root / "config/data_config.yaml").read_text())
    eval_config = yaml.safe_load((smoke_root / "config/eval_config.yaml").read_text())
    plan = yaml.safe_load((smoke_root / "config/data_hyperparams_plan.yaml").read_text())
    assert data_config["action_stats"] == {"min": [-2.5, -4], "max": [5, 4]}
    for env in p.envs:
        assert data_config[env]["metric_waypoint_spacing"] == get_env(env).spacing
        assert len(plan[env]["mu"]) == len(plan[env]["var_scale"]) == 3
        ev = eval_config["eval_datasets"][env]
        assert ev["test"] == f"data_splits/{env}/test/" and (smoke_root / ev["data_folder"]).is_dir()
        assert (env in eval_config["datasets"]) == (not get_env(env).heldout)  # never trained on
        split = smoke_root / "data_splits" / env
        train, test = _nwm_lines(split / "train/traj_names.txt"), _nwm_lines(split / "test/traj_names.txt")
        assert train == read_split(split / "train/traj_names.txt") and test == read_split(split / "test/traj_names.txt")
        rollout_names = _nwm_lines(split / "test/rollout_traj_names.txt")
        assert rollout_names and set(rollout_names) <= set(test)
        for kind, horizon_key in (("time", "eval_len_traj_pred"), ("rollout", "eval_len_traj_pred"),
                                  ("navigation_eval", "trajectory_eval_len_traj_pred")):
            index = _plain_pickle(split / f"test/{kind}.pkl")
            assert type(index) is list and index
            horizon = eval_config[horizon_key]
            for entry in index:
                assert type(entry) is tuple and [type(v) for v in entry] == [str, int, int, int]
                name, curr, lo, hi = entry
                assert name in set(test)
                # NWM's datasets raise unless curr_time + len_traj_pred <= T - 1 (yaw of shape (len + 1,))
                assert curr >= eval_config["eval_context_size"] - 1 and curr + horizon <= p.frames - 1
                if kind == "navigation_eval":
                    d = eval_config["trajectory_eval_distance"]
                    assert d["min_dist_cat"] <= lo == hi <= d["max_dist_cat"] and name in set(rollout_names)
                elif kind == "rollout":
                    assert name in set(rollout_names)


def test_data_split_writes_nwm_rollout_names(tmp_path):
    from arforcing.data.format import write_trajectory
    from arforcing.data.split import split_dataset

    for i in range(4):
        pos = np.stack([np.arange(6) * 0.25, np.zeros(6)], -1)
        write_trajectory(tmp_path / "recon" / f"t{i}", [np.zeros((6, 8, 3), np.uint8)] * 6, pos, np.zeros(6))
    train, test, files = split_dataset(tmp_path, "recon", 0.5, seed=0)
    split = tmp_path / "data_splits/recon"
    assert [f.relative_to(split).as_posix() for f in files] == \
        ["train/traj_names.txt", "test/traj_names.txt", "test/rollout_traj_names.txt"]
    assert _nwm_lines(split / "train/traj_names.txt") == train
    assert _nwm_lines(split / "test/rollout_traj_names.txt") == _nwm_lines(split / "test/traj_names.txt") == test


def test_generate_refuses_to_overwrite_a_foreign_nwm_config(tmp_path):
    from arforcing.world.generate import GenerateConfig, generate

    (tmp_path / "config").mkdir()
    (tmp_path / "config" / "eval_config.yaml").write_text("results_dir: logs\n")
    with pytest.raises(FileExistsError, match="eval_config.yaml"):
        generate(GenerateConfig(out=tmp_path, preset="smoke", progress=False))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config"]
