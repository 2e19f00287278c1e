"""Rendered observations for the evaluation: renderer -> segmenter/masks -> width pipeline -> filter."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import DataError
from seetree_appliance.evaluation import rendered
from seetree_appliance.evaluation.rendered import PerceptionSettings, camera_to_vehicle, render_observations
from seetree_appliance.evaluation.simulated import rundata_from_sim
from seetree_appliance.orchard.geojson_io import save_map
from seetree_appliance.sim import camera as sim_camera
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World

from conftest import make_block_map


def _slow_camera_config() -> SimConfig:
    """2 frames/s keeps a short drive to a few dozen rendered frames."""
    cfg = SimConfig.default()
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, fps=2.0))


@pytest.fixture(scope="module")
def short_drive():
    orchard_map = make_block_map(rows=3, trees_per_row=10, tree_spacing_m=1.2, post_every=5)
    cfg = _slow_camera_config()
    world = World.from_map(orchard_map, cfg, np.random.default_rng(1))
    sim = simulate_run(world, row_traversal(world, 1, 1, np.random.default_rng(2)), cfg, np.random.default_rng(3))
    run = rundata_from_sim(sim, "short traversal")
    return orchard_map, world, sim, run, cfg


def test_camera_to_vehicle_is_the_simulators_transform():
    cam = SimConfig.default().camera
    intr = sim_camera.Intrinsics.from_config(cam)
    rng = np.random.default_rng(0)
    z = rng.uniform(0.4, 2.0, 50)
    u = rng.uniform(0, intr.width_px, 50)
    expected = sim_camera._to_vehicle(z, u, intr, cam)
    got = camera_to_vehicle((u - intr.cx_px) * z / intr.fx_px, z, cam)
    assert np.allclose(got, expected, atol=1e-12)
    # Facing right (mount yaw -90 deg): a trunk straight ahead of the lens is to the vehicle's right.
    ahead = camera_to_vehicle([0.0], [1.0], cam)[0]
    assert ahead == pytest.approx([cam.mount_x_m, cam.mount_y_m - 1.0])


def test_rendered_mask_observations_land_on_the_mapped_trunks(short_drive, tmp_path):
    orchard_map, world, sim, run, cfg = short_drive
    settings = PerceptionSettings(mode="rendered-masks")
    path = tmp_path / "m.geojson"
    save_map(orchard_map, path)
    frames_done = []
    (out,), stats = render_observations(world, [sim], [run], cfg, 0, settings, str(path), workers=1,
                                        progress=frames_done.append)
    assert sum(frames_done) == len(run) == stats.frames
    assert len(out.obs_start) == len(run) + 1 and out.obs_start[-1] == stats.detections
    errors = []
    for k in range(len(out)):
        xy, width, _ = out.observations(k)
        h = out.truth_heading_rad[k]
        c, s = math.cos(h), math.sin(h)
        world_xy = out.truth_xy_m[k] + np.column_stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]])
        for p, w in zip(world_xy, width):
            d = np.hypot(*(world.xy_m - p).T)
            i = int(np.argmin(d))
            errors.append((d[i], abs(w - world.width_m[i])))
    errors = np.array(errors)
    assert len(errors) >= 0.5 * len(run), "too few trunks measured on the rendered frames"
    # Positions within the range noise the filter assumes; widths within a centimetre.
    assert np.median(errors[:, 0]) < 0.05 and np.percentile(errors[:, 0], 95) < 0.15
    assert np.median(errors[:, 1]) < 0.005
    # The odometry and the truth are the simulator's, untouched.
    assert out.increments is run.increments and out.truth_xy_m is run.truth_xy_m


def test_cache_is_reused_and_a_truncated_entry_is_rendered_again(short_drive, tmp_path):
    orchard_map, world, sim, run, cfg = short_drive
    settings = PerceptionSettings(mode="rendered-masks")
    path = tmp_path / "m.geojson"
    save_map(orchard_map, path)
    cache = tmp_path / "cache"
    (first,), _ = render_observations(world, [sim], [run], cfg, 0, settings, str(path), workers=1,
                                      cache_dir=str(cache))
    entries = list(cache.glob("*.npz"))
    assert len(entries) == 1

    calls = []
    original = rendered._block
    rendered._block = lambda job: calls.append(job) or original(job)
    try:
        (again,), _ = render_observations(world, [sim], [run], cfg, 0, settings, str(path), workers=1,
                                          cache_dir=str(cache))
        assert calls == [], "a cached drive was rendered again"
        assert np.array_equal(again.obs_xy_m, first.obs_xy_m) and np.array_equal(again.obs_start, first.obs_start)

        entries[0].write_bytes(entries[0].read_bytes()[:100])     # a killed write or a bad disk
        (third,), _ = render_observations(world, [sim], [run], cfg, 0, settings, str(path), workers=1,
                                          cache_dir=str(cache))
        assert calls, "a truncated cache entry was trusted"
        assert np.array_equal(third.obs_xy_m, first.obs_xy_m)
    finally:
        rendered._block = original
    # Another seed is another key: nothing is mixed up.
    (_other,), _ = render_observations(world, [sim], [run], cfg, 1, settings, str(path), workers=1,
                                       cache_dir=str(cache))
    assert len(list(cache.glob("*.npz"))) == 2


def test_a_missing_model_is_a_clear_error(short_drive, tmp_path):
    orchard_map, world, sim, run, cfg = short_drive
    settings = PerceptionSettings(mode="rendered", model_path=str(tmp_path / "none.onnx"))
    with pytest.raises(DataError, match="make model"):
        render_observations(world, [sim], [run], cfg, 0, settings, str(tmp_path / "m.geojson"))


def test_unknown_mode_is_refused():
    with pytest.raises(DataError, match="unknown mode"):
        PerceptionSettings(mode="imagined")


def test_eval_cli_converges_on_rendered_frames_with_the_renderers_masks(tmp_path, capsys):
    orchard_map = make_block_map(rows=4, trees_per_row=24, tree_spacing_m=1.0, post_every=8)
    path = tmp_path / "m.geojson"
    save_map(orchard_map, path)
    sim_toml = tmp_path / "sim.toml"
    sim_toml.write_text("[camera]\nfps = 5.0\n")
    out_json = tmp_path / "r.json"
    rc = main(["eval", "--map", str(path), "--traversals", "1", "--turns", "0", "--starts", "2", "--trials", "2",
               "--odometry", "wheel_imu", "--scenarios", "in_row_100", "--workers", "1",
               "--sim-config", str(sim_toml), "--observations", "rendered-masks", "--json", str(out_json)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "observations rendered-masks" in text
    import json

    row = json.loads(out_json.read_text())["results"][0]
    assert row["trials"] == 4 and row["converged_fraction"] == 1.0 and row["accuracy"] >= 0.75


def test_eval_cli_refuses_rendered_observations_on_cached_data(capsys):
    rc = main(["eval", "--cached", "x", "--regimen", "y.csv", "--observations", "rendered"])
    assert rc != 0
    assert "--observations applies to simulated drives" in capsys.readouterr().err


def test_real_visual_odometry_on_the_rendered_frames_replaces_the_visual_source(tmp_path):
    # VO at the camera's real rate (10 fps, ~4 cm a frame): a short row keeps it to ~200 frames.
    orchard_map = make_block_map(rows=3, trees_per_row=6, tree_spacing_m=1.2, post_every=5)
    cfg = SimConfig.default()
    world = World.from_map(orchard_map, cfg, np.random.default_rng(1))
    sim = simulate_run(world, row_traversal(world, 1, 1, np.random.default_rng(2)), cfg, np.random.default_rng(3))
    run = rundata_from_sim(sim, "short traversal at 10 fps")
    path = tmp_path / "m.geojson"
    save_map(orchard_map, path)
    settings = PerceptionSettings(mode="rendered-masks", visual_odometry="orb")
    rendered.BLOCK_FRAMES, saved = 50, rendered.BLOCK_FRAMES  # several blocks: each must pick up VO from the last
    try:
        (out,), stats = render_observations(world, [sim], [run], cfg, 0, settings, str(path), workers=1)
    finally:
        rendered.BLOCK_FRAMES = saved
    vo = out.increments["visual"].distance_m[1:]
    truth = np.diff(out.truth_distance_m)
    assert out.increments["wheel"] is run.increments["wheel"]
    # Failures are at the headlands of this short row, where little with depth is in view.
    assert stats.vo_failed_frac is not None and stats.vo_failed_frac < 0.15
    # The real VO's total is within 2 % of the distance driven (the drift target).
    assert abs(vo.sum() - truth.sum()) < 0.02 * truth.sum(), (vo.sum(), truth.sum())
    assert not np.allclose(vo, run.increments["visual"].distance_m[1:])  # not the simulator's VO model


def test_visual_odometry_option_needs_rendered_frames(capsys):
    rc = main(["eval", "--visual-odometry", "orb", "--starts", "1", "--trials", "1"])
    assert rc != 0 and "--observations rendered" in capsys.readouterr().err
