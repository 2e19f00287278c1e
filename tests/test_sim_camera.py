"""Trunk observations: geometry gates, occlusion, false positives, width error vs the real data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from seetree_appliance.orchard.model import KIND_TREE, MapObject, OrchardMap
from seetree_appliance.sim.blocks import block_map
from seetree_appliance.sim.camera import Intrinsics
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import row_traversal, standard_traversals
from seetree_appliance.sim.width_fit import IMAGE_WIDTH_PX, real_error_samples
from seetree_appliance.sim.world import World


def with_camera(cfg: SimConfig, **changes) -> SimConfig:
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, **changes))


@pytest.fixture(scope="module")
def world():
    m = block_map(n_rows=8, trees_per_row=95, ground_truth_every_n=1, seed=3)
    return World.from_map(m, SimConfig.default(), np.random.default_rng(1))


@pytest.fixture(scope="module")
def runs(world):
    trajs = standard_traversals(world, 6, np.random.default_rng(2))
    return [simulate_run(world, t, world.config, r) for t, r in zip(trajs, np.random.default_rng(3).spawn(6))]


def camera_frame_points(run, cam):
    """Observations back in the camera optical frame: (Z depth, X right)."""
    o = run.frames.obs
    m = np.radians(cam.mount_yaw_deg)
    rel = o.xy_m - np.array([cam.mount_x_m, cam.mount_y_m])
    z = rel[:, 0] * np.cos(m) + rel[:, 1] * np.sin(m)
    x = rel[:, 0] * np.sin(m) - rel[:, 1] * np.cos(m)
    return z, x


def true_camera_points(run, world, cam):
    """True (Z, X) of each observed map object at its frame (false positives dropped)."""
    f, o = run.frames, run.frames.obs
    tp = o.object_index >= 0
    fr = o.frame[tp]
    th = f.true_heading_rad[fr]
    cx = f.true_x_m[fr] + np.cos(th) * cam.mount_x_m - np.sin(th) * cam.mount_y_m
    cy = f.true_y_m[fr] + np.sin(th) * cam.mount_x_m + np.cos(th) * cam.mount_y_m
    rel = world.xy_m[o.object_index[tp]] - np.column_stack([cx, cy])
    psi = th + np.radians(cam.mount_yaw_deg)
    return rel[:, 0] * np.cos(psi) + rel[:, 1] * np.sin(psi), rel[:, 0] * np.sin(psi) - rel[:, 1] * np.cos(psi), tp


def test_observations_respect_the_depth_cut_off_and_field_of_view(world, runs):
    cam = world.config.camera
    intr = Intrinsics.from_config(cam)
    for run in runs:
        o = run.frames.obs
        z, x = camera_frame_points(run, cam)
        assert np.allclose(z, o.depth_m)
        assert np.all(o.depth_m < cam.max_depth_m) and np.all(o.depth_m >= cam.min_depth_m)
        assert np.all(np.abs(np.arctan2(x, z)) <= np.radians(cam.hfov_deg) / 2)
        edge = cam.edge_zone_frac * cam.image_width_px
        assert np.all(o.image_x_px >= edge - 5) and np.all(o.image_x_px < cam.image_width_px - edge + 5)
        assert np.allclose(intr.cx_px + intr.fx_px * x / z, o.image_x_px, atol=1.0)
        assert np.all(o.xy_m[:, 1] < 0)                              # the camera looks right
        tz, tx, tp = true_camera_points(run, world, cam)
        assert np.all(tz < cam.max_depth_m + 0.15) and np.all(np.abs(np.arctan2(tx, tz)) < np.radians(cam.hfov_deg) / 2 + 0.02)
        assert np.abs(z[tp] - tz).mean() < 0.04 and np.abs(x[tp] - tx).mean() < 0.02


def test_a_shorter_depth_cut_off_keeps_only_nearer_trunks(world, runs):
    cfg = with_camera(world.config, max_depth_m=1.1)
    run = simulate_run(world, runs[0].truth, cfg, np.random.default_rng(4))
    assert run.frames.n_observations > 100 and run.frames.obs.depth_m.max() < 1.1
    wide = with_camera(world.config, max_depth_m=4.5, detection_prob=1.0)
    far = simulate_run(world, runs[0].truth, wide, np.random.default_rng(4))
    assert far.frames.obs.depth_m.max() > 3.5                         # the next row appears


def test_each_tree_is_seen_in_several_frames_as_it_passes(world, runs):
    o = runs[0].frames.obs
    idx = o.object_index[o.object_index >= 0]
    per_tree = np.bincount(idx)[np.unique(idx)]
    assert 10 < np.median(per_tree) < 40                               # 0.4 m/s, 10 fps, ~1.2 m view
    assert 0.6 < runs[0].frames.counts.mean() < 1.5


def test_false_positive_rate_and_classes(world, runs):
    frames = sum(len(r.frames) for r in runs)
    fp = sum(int(np.sum(r.frames.obs.object_index < 0)) for r in runs)
    assert fp / frames == pytest.approx(world.config.camera.false_positive_rate_per_frame, abs=0.012)
    cfg = with_camera(world.config, false_positive_rate_per_frame=0.5)
    run = simulate_run(world, runs[0].truth, cfg, np.random.default_rng(5))
    assert np.mean(run.frames.obs.object_index < 0) > 0.2
    assert np.sum(run.frames.obs.object_index < 0) / len(run.frames) == pytest.approx(0.5, abs=0.05)
    o = np.concatenate([r.frames.obs.cls for r in runs])
    obj = np.concatenate([r.frames.obs.object_index for r in runs])
    post = (obj >= 0) & world.is_post[np.maximum(obj, 0)]
    tree = (obj >= 0) & ~post
    assert post.sum() > 50 and np.mean(o[post] == 1) > 0.9 and np.mean(o[tree] == 0) > 0.98


def test_a_trunk_behind_another_is_hidden_while_they_line_up():
    base = block_map(n_rows=2, trees_per_row=30, post_every_n_trees=0, seed=1)
    frame = base.frame
    w0 = World.from_map(base, dataclasses.replace(SimConfig.default(), world=dataclasses.replace(
        SimConfig.default().world, mapping_error_sd_m=0.0)), np.random.default_rng(0))
    # Behind tree 10 of row 96 (seen from alley 1, the camera to the right of +u), 0.5 m further out.
    row96 = np.flatnonzero((base.rows == 96) & ~base.is_post)
    u, v = w0.to_block(base.xy_m[row96])
    behind = w0.from_block(np.array([u[10], u[20]]), np.array([v[10] - 0.5, v[20] - 0.5]))
    lon, lat = frame.to_lonlat(behind[:, 0], behind[:, 1])
    extra = [MapObject(9001, KIND_TREE, 96, float(lon[0]), float(lat[0]), 0.07),
             MapObject(9002, KIND_TREE, 96, float(lon[1]), float(lat[1]), 0.07)]
    objs = [o for o in base.objects if not (o.row == 96 and base.index_of_id[o.id] == row96[20])]
    m = OrchardMap.from_objects(objs + extra, frame=frame)
    cfg = with_camera(w0.config, detection_prob=1.0, random_occlusion_prob=0.0, false_positive_rate_per_frame=0.0)
    w = World.from_map(m, cfg, np.random.default_rng(0))
    run = simulate_run(w, row_traversal(w, 1, 1, np.random.default_rng(1)), cfg, np.random.default_rng(2))
    seen = np.bincount(run.frames.obs.object_index, minlength=len(m))
    hidden, control = m.index_of_id[9001], m.index_of_id[9002]         # 9002 has nothing in front
    assert seen[control] > 10 and seen[hidden] < seen[control] - 4


def test_simulated_width_error_matches_the_real_statistics(world, runs):
    real, real_x, real_file = real_error_samples()
    err, x, tree = [], [], []
    for run in runs:
        o = run.frames.obs
        keep = (o.object_index >= 0) & ~world.is_post[np.maximum(o.object_index, 0)]
        err.append(o.width_m[keep] - world.width_m[o.object_index[keep]])
        x.append(o.image_x_px[keep])
        tree.append(o.object_index[keep])
    err, x, tree = np.concatenate(err), np.concatenate(x), np.concatenate(tree)
    assert len(np.unique(tree)) > 300
    assert err.mean() == pytest.approx(real.mean(), abs=0.001)          # +4.2 mm
    assert err.std() == pytest.approx(real.std(), abs=0.001)            # 6.5 mm
    assert np.abs(err).mean() == pytest.approx(np.abs(real).mean(), abs=0.001)   # 5.5 mm

    def pooled_within_sd(e, group):
        means = np.bincount(group, weights=e) / np.maximum(np.bincount(group), 1)
        dev = e - means[group]
        return np.sqrt(dev @ dev / (e.size - np.unique(group).size))
    assert pooled_within_sd(err, tree) == pytest.approx(pooled_within_sd(real, real_file), abs=0.001)

    def edge_minus_centre(e, xpx):
        a = np.abs(xpx - IMAGE_WIDTH_PX / 2) / (IMAGE_WIDTH_PX / 2)
        return e[a > 0.6].mean() - e[a < 0.2].mean()
    assert edge_minus_centre(err, x) == pytest.approx(edge_minus_centre(real, real_x), abs=0.002)


def test_per_tree_bias_persists_between_runs_of_one_world(world, runs):
    def tree_means(run):
        o = run.frames.obs
        k = o.object_index >= 0
        idx = o.object_index[k]
        return np.bincount(idx, o.width_m[k] - world.width_m[idx], minlength=world.width_m.size), \
            np.bincount(idx, minlength=world.width_m.size)
    trajs = [runs[0].truth] * 2
    a, b = (tree_means(simulate_run(world, t, world.config, np.random.default_rng(40 + i))) for i, t in enumerate(trajs))
    both = (a[1] > 5) & (b[1] > 5)
    r = np.corrcoef(a[0][both] / a[1][both], b[0][both] / b[1][both])[0, 1]
    assert 0.45 < r < 0.85                                            # fitted fraction 0.64


def test_runs_are_deterministic_per_seed_and_streams_independent(world, runs):
    traj = runs[0].truth
    a = simulate_run(world, traj, world.config, np.random.default_rng(11))
    b = simulate_run(world, traj, world.config, np.random.default_rng(11))
    c = simulate_run(world, traj, world.config, np.random.default_rng(12))
    for name in ("xy_m", "width_m", "image_x_px", "cls", "object_index", "offsets"):
        assert np.array_equal(getattr(a.frames.obs, name), getattr(b.frames.obs, name))
    for x, y in ((a.wheel.v_mps, b.wheel.v_mps), (a.imu.yaw_rad, b.imu.yaw_rad), (a.gnss.x_m, b.gnss.x_m),
                 (a.frames.vo_forward_m, b.frames.vo_forward_m)):
        assert np.array_equal(x, y, equal_nan=True)
    assert not np.array_equal(a.gnss.x_m, c.gnss.x_m) and not np.array_equal(a.frames.obs.width_m, c.frames.obs.width_m)
    other_camera = simulate_run(world, traj, with_camera(world.config, detection_prob=0.5), np.random.default_rng(11))
    assert np.array_equal(other_camera.gnss.x_m, a.gnss.x_m) and np.array_equal(other_camera.wheel.v_mps, a.wheel.v_mps)


def test_observations_of_a_frame_are_slices_of_the_flat_arrays(runs):
    f = runs[0].frames
    assert f.obs.offsets[0] == 0 and f.obs.offsets[-1] == f.n_observations and len(f.obs.offsets) == len(f) + 1
    i = int(np.argmax(f.counts))
    view = f.observations(i)
    assert view["xy_m"].shape == (f.counts[i], 2) and np.all(f.obs.frame[f.obs.offsets[i]:f.obs.offsets[i + 1]] == i)
    assert np.all(np.diff(view["image_x_px"]) >= 0)
    with pytest.raises(ValueError):
        f.obs.width_m[0] = 1.0                                        # read-only


def test_a_full_row_simulation_builds_its_frames_and_observations(world):
    traj = row_traversal(world, 3, -1, np.random.default_rng(7))
    run = simulate_run(world, traj, world.config, np.random.default_rng(8))
    # Its build time is a figure for benchmarks, not a test assertion.
    assert traj.duration_s > 240 and run.frames.n_observations > 1000
