"""The renderer's depth model, lighting and determinism."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from seetree_appliance.sim import SimConfig, World
from seetree_appliance.sim.render import CameraPose, RenderConfig, Renderer, Scene
from seetree_appliance.sim.render.config import LIGHTING_PRESETS
from tests.conftest import make_block_map

ORIGIN = CameraPose(0.0, 0.0, 0.0)
NO_HOLES = {"edge_hole_prob": 0.0, "dark_hole_prob": 0.0, "thin_hole_prob": 0.0, "leaf_hole_prob": 0.0, "dropout_prob": 0.0}


def small_world(**kw) -> World:
    """Three rows along +x at y = 0, 2.6, 5.2 m, trees 1 m apart from x = 0."""
    return World.from_map(make_block_map(rows=3, trees_per_row=12, heading_deg=0.0, **kw), SimConfig.default(),
                          np.random.default_rng(1))


def renderer_for(xy, width_m, config: RenderConfig, seed: int = 0) -> Renderer:
    return Renderer(Scene.from_objects(xy, width_m, False, np.random.default_rng(seed), lean=False), config)


def test_depth_noise_sd_grows_with_the_square_of_range():
    """Flat ground seen from 0.6 m: the error SD in each range band is k z^2 (k from the sim config)."""
    k = 0.008
    noisy = renderer_for(np.zeros((0, 2)), 0.1, RenderConfig(depth_noise_sd_m_per_m2=k, **NO_HOLES)).render(ORIGIN, 5)
    clean = renderer_for(np.zeros((0, 2)), 0.1, RenderConfig(depth_noise_sd_m_per_m2=0.0, **NO_HOLES)).render(ORIGIN, 5)
    z = clean.depth_mm.astype(float) / 1000
    err = (noisy.depth_mm.astype(float) - clean.depth_mm.astype(float)) / 1000
    sds = []
    for lo, hi in ((1.6, 2.0), (3.0, 3.5), (5.0, 6.0)):
        band = (z >= lo) & (z < hi)
        assert band.sum() > 5000
        zm = float(np.sqrt(np.mean(z[band] ** 4)))          # RMS of z^2 over the band
        sds.append(float(err[band].std()))
        assert sds[-1] == pytest.approx(k * zm, rel=0.15)
    assert sds[0] < sds[1] < sds[2] and sds[2] > 5 * sds[0]
    assert abs(float(err[(z >= 5.0) & (z < 6.0)].mean())) < 0.01      # unbiased


def test_no_depth_beyond_max_range_or_nearer_than_min_range():
    config = RenderConfig(max_range_m=4.0, depth_noise_sd_m_per_m2=0.0, **NO_HOLES)
    frame = renderer_for([[0.15, 0.0]], 0.05, config).render(ORIGIN)
    assert frame.depth_mm.max() <= 4000
    assert np.all(frame.depth_mm[frame.instance_id == 1] == 0)          # 0.125 m: inside the minimum range
    far_rows = frame.depth_mm[250:260]                                  # just below the horizon: z > 4 m
    assert np.all(far_rows == 0)


def test_holes_at_object_edges():
    config = RenderConfig(dark_hole_prob=0.0, thin_hole_prob=0.0, leaf_hole_prob=0.0, dropout_prob=0.0)
    frame = renderer_for([[2.0, 0.0]], 0.12, config).render(ORIGIN, 1)
    mask = frame.instance_id == 1
    rows = slice(280, 470)
    cols = np.flatnonzero(mask[300])
    left, right = cols.min(), cols.max()
    edge = np.concatenate([frame.depth_mm[rows, left:left + 1].ravel(), frame.depth_mm[rows, right:right + 1].ravel()])
    inside = frame.depth_mm[rows, left + 4:right - 3].ravel()
    assert np.mean(edge == 0) > 0.3
    assert np.mean(inside == 0) < 0.02


def test_thin_trunks_lose_more_depth_than_thick_ones():
    config = RenderConfig(edge_hole_prob=0.0, dark_hole_prob=0.0, leaf_hole_prob=0.0, dropout_prob=0.0)
    frame = renderer_for([[4.0, 0.6], [2.0, -0.3]], [0.02, 0.12], config).render(ORIGIN, 2)
    thin = frame.depth_mm[frame.instance_id == 1]
    thick = frame.depth_mm[frame.instance_id == 2]
    assert np.mean(thin == 0) > 0.3 and np.mean(thick == 0) < 0.02


def test_same_seeds_give_the_same_frame_and_frame_seed_changes_only_the_noise():
    world = small_world()
    pose = CameraPose(5.0, 1.3, -np.pi / 2)                  # in the alley between rows 0 and 1, facing row 0

    def render(scene_seed, frame_seed):
        scene = Scene.from_world(world, np.random.default_rng(scene_seed))
        return Renderer(scene, RenderConfig.from_presets("640x480")).render(pose, frame_seed)

    a, b, c, d = render(7, 0), render(7, 0), render(7, 1), render(8, 0)
    assert np.array_equal(a.bgr, b.bgr) and np.array_equal(a.depth_mm, b.depth_mm)
    assert np.array_equal(a.instance_id, b.instance_id) and a.instances == b.instances
    assert np.array_equal(a.bgr, c.bgr) and not np.array_equal(a.depth_mm, c.depth_mm)
    assert not np.array_equal(a.bgr, d.bgr)                   # another scene seed: other leans and bark
    assert [i.object_index for i in a.instances] == [5]       # the row-0 tree at x = 5 m, straight ahead


def test_lighting_presets_change_the_image():
    world = small_world()
    scene = Scene.from_world(world, np.random.default_rng(2))
    pose = CameraPose(5.0, 3.9, -np.pi / 2)                  # alley 1, facing row 1 with row 0 beyond
    frames = {name: Renderer(scene, RenderConfig(intrinsics=RenderConfig().intrinsics.scaled(0.5),
                                                 lighting=light)).render(pose)
              for name, light in LIGHTING_PRESETS.items()}
    grey = {n: f.bgr.astype(float).mean(axis=2) for n, f in frames.items()}
    for a, b in (("sun", "shade"), ("sun", "overcast"), ("shade", "overcast")):
        assert np.abs(grey[a] - grey[b]).mean() > 4.0
    assert grey["shade"].mean() < grey["sun"].mean()
    # Sun gives the hardest contrast (directional light and shadow bands): widest spread of the ground.
    ground = slice(frames["sun"].bgr.shape[0] - 40, None)
    assert grey["sun"][ground].std() > grey["overcast"][ground].std()


def test_far_row_is_hazier_than_the_near_row():
    world = small_world(post_every=0)
    scene = Scene.from_world(world, np.random.default_rng(2))
    frame = Renderer(scene, replace(RenderConfig(), **NO_HOLES)).render(CameraPose(5.0, 3.9, -np.pi / 2))
    near = [i for i in frame.instances if i.depth_m < 2.0]
    far = [i for i in frame.instances if 3.0 < i.depth_m < 5.0]
    assert near and far
    haze = np.array(LIGHTING_PRESETS["sun"].haze) * 255

    def distance_to_haze(instances):
        px = np.concatenate([frame.bgr[frame.instance_id == i.instance_id] for i in instances]).astype(float)
        return np.abs(px[:, ::-1].mean(axis=0) - np.sqrt(haze / 255) * 255).mean()

    assert distance_to_haze(far) < distance_to_haze(near)
