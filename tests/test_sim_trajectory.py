"""World geometry and ground-truth trajectories: traversals stay in their alley, turns land in theirs."""

from __future__ import annotations

import numpy as np
import pytest

from seetree_appliance.orchard.frames import MapFrame
from seetree_appliance.sim.blocks import block_map
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.trajectory import (HEADLAND, TURN, headland_turn, row_traversal, serpentine_drive,
                                              standard_traversals, standard_turns)
from seetree_appliance.sim.world import World


@pytest.fixture(scope="module")
def world():
    return World.from_map(block_map(n_rows=8, trees_per_row=60), SimConfig.default(), np.random.default_rng(1))


def lateral_offset(world, traj, alley):
    u, v = world.to_block(traj.xy_m)
    return v - world.alleys[alley].centre_v_m(u), u


def test_world_numbers_alleys_between_rows_in_row_order(world):
    assert world.n_alleys == 9 and world.row_numbers == tuple(range(96, 104))
    assert world.alleys[3].row_minus == 98 and world.alleys[3].row_plus == 99
    assert world.alleys[0].row_minus is None and world.alleys[8].row_plus is None
    assert world.row_spacing_m == pytest.approx(2.6, abs=0.02)
    assert np.degrees(world.block_heading_rad) == pytest.approx(58.0, abs=0.2)
    for al in world.alleys[1:-1]:
        centre = world.from_block(np.array([0.0]), np.array([al.centre_v_m(0.0)]))
        assert world.alley_at(centre)[0] == al.index
    far = world.from_block(np.array([world.alleys[3].end_u_m + 3.0]), np.array([world.alleys[3].centre_v_m(0.0)]))
    assert world.alley_at(far)[0] == HEADLAND


def test_world_truth_is_the_map_plus_small_mapping_error():
    m = block_map(n_rows=3, trees_per_row=40, ground_truth_every_n=3)
    w = World.from_map(m, SimConfig.default(), np.random.default_rng(2))
    err = w.xy_m - m.xy_m
    assert 0.02 < err.std() < 0.04 and np.abs(err).max() < 0.2
    gt = np.array([o.ground_truth_width_m if o.ground_truth_width_m is not None else o.width_m for o in m.objects])
    assert np.array_equal(w.width_m, gt) and w.is_post.sum() == m.is_post.sum() > 0


def test_world_works_in_a_utm_frame():
    utm = MapFrame.utm(-119.68, 46.28)
    w = World.from_map(block_map(n_rows=3, trees_per_row=20, frame=utm), None, np.random.default_rng(0))
    tr = row_traversal(w, 1, 1, np.random.default_rng(1))
    assert set(np.unique(tr.alley)) <= {1, HEADLAND}


@pytest.mark.parametrize("direction", [1, -1])
def test_row_traversal_drives_the_whole_alley_at_about_0_4_mps(world, direction):
    tr = row_traversal(world, 3, direction, np.random.default_rng(3))
    assert np.all(np.diff(tr.t_s) == pytest.approx(1 / 50))
    assert set(np.unique(tr.alley)) == {3, HEADLAND}
    inside = np.flatnonzero(tr.alley == 3)
    assert np.all(tr.alley[inside[0]:inside[-1] + 1] == 3)          # headland only at the two ends
    off, u = lateral_offset(world, tr, 3)
    assert np.abs(off).max() <= 0.2 and 0.02 < off.std() < 0.15
    al = world.alleys[3]
    assert (u[0] < al.start_u_m and u[-1] > al.end_u_m) if direction > 0 else (u[0] > al.end_u_m and u[-1] < al.start_u_m)
    assert tr.v_mps.mean() == pytest.approx(0.4, abs=0.02) and 0.005 < tr.v_mps.std() < 0.05
    th = tr.heading_unwrapped_rad()
    expected = world.block_heading_rad + (0.0 if direction > 0 else np.pi)
    wobble = np.degrees(th - expected - 2 * np.pi * np.round((th - expected) / (2 * np.pi)))
    assert 0.5 < wobble.std() < 5.0 and np.abs(wobble).max() < 15.0
    assert np.degrees(np.abs(np.diff(th))).max() < 0.3                 # continuous heading at 50 Hz
    steps = np.hypot(np.diff(tr.x_m), np.diff(tr.y_m))
    assert np.allclose(np.diff(tr.cumulative_distance_m), steps, atol=2e-4)
    assert tr.length_m == pytest.approx(al.end_u_m - al.start_u_m + 4.0, abs=0.2)


def test_traversal_sees_the_row_on_its_right_at_about_1_3_m(world):
    for direction in (1, -1):
        tr = row_traversal(world, 3, direction, np.random.default_rng(4))
        _, v = world.to_block(tr.xy_m)
        right_row = world.alleys[3].row_minus if direction > 0 else world.alleys[3].row_plus
        k = world.row_numbers.index(right_row)
        dist = np.abs(v - world.row_a_m[k])
        assert np.median(dist) == pytest.approx(1.3, abs=0.1)


@pytest.mark.parametrize("from_alley, to_alley, end", [(3, 3, 1), (3, 4, 1), (3, 2, -1), (0, 1, -1), (8, 8, 1)])
def test_headland_turn_leaves_one_alley_and_ends_in_the_target(world, from_alley, to_alley, end):
    tr = headland_turn(world, from_alley, to_alley, np.random.default_rng(5), end=end)
    assert tr.kind == TURN and tr.alley[0] == from_alley and tr.alley[-1] == to_alley
    assert HEADLAND in tr.alley
    th = tr.heading_unwrapped_rad()
    assert abs(np.degrees(th[-1] - th[0])) == pytest.approx(180.0, abs=12.0)
    assert np.degrees(np.abs(np.diff(th))).max() < 0.5                 # heading-continuous
    assert np.abs(np.diff(tr.yaw_rate_rps)).max() < 0.02               # curvature ramps, no yaw-rate steps
    off, u = lateral_offset(world, tr, to_alley)
    assert abs(off[-1]) < 0.2
    turning = np.abs(tr.yaw_rate_rps) > 0.1
    assert tr.v_mps[turning].mean() == pytest.approx(0.3, abs=0.03)
    assert tr.v_mps[:50].mean() == pytest.approx(0.4, abs=0.04)
    lead_in = tr.cumulative_distance_m[np.argmax(tr.alley != from_alley)]
    assert lead_in == pytest.approx(10.0, abs=0.5)


def test_adjacent_turn_is_a_u_turn_of_half_the_spacing_and_tight_alleys_get_a_loop():
    wide = World.from_map(block_map(n_rows=4, trees_per_row=30), None, np.random.default_rng(0))
    tr = headland_turn(wide, 1, 2, np.random.default_rng(1), end=1)
    assert "U, r 1.30" in tr.label
    kappa = tr.yaw_rate_rps / tr.v_mps
    assert 1 / np.percentile(np.abs(kappa), 99) == pytest.approx(1.3, abs=0.15)
    assert np.ptp(np.sign(tr.yaw_rate_rps[np.abs(tr.yaw_rate_rps) > 0.05])) == 0   # one way round
    tight = World.from_map(block_map(n_rows=4, trees_per_row=30, row_spacing_m=2.0), None, np.random.default_rng(0))
    loop = headland_turn(tight, 1, 2, np.random.default_rng(1), end=1)
    assert "loop" in loop.label and loop.alley[-1] == 2
    assert loop.yaw_rate_rps.min() < -0.1 and loop.yaw_rate_rps.max() > 0.1           # away, round, away
    same = headland_turn(wide, 2, 2, np.random.default_rng(1), end=-1)
    assert "loop" in same.label and same.alley[-1] == 2


def test_standard_traversals_are_twelve_distinct_rows_both_ways_and_deterministic(world):
    a = standard_traversals(world, 12, np.random.default_rng(7))
    b = standard_traversals(world, 12, np.random.default_rng(7))
    keys = [(t.from_alley, t.direction) for t in a]
    assert len(a) == 12 and len(set(keys)) == 12 and {d for _, d in keys} == {1, -1}
    assert len({k for k, _ in keys}) >= 8                                # spread over the block
    assert all(np.array_equal(x.x_m, y.x_m) and np.array_equal(x.v_mps, y.v_mps) for x, y in zip(a, b))
    c = standard_traversals(world, 12, np.random.default_rng(8))
    assert not np.array_equal(a[0].x_m, c[0].x_m)


def test_standard_turns_are_43_distinct_same_and_adjacent_at_both_ends(world):
    turns = standard_turns(world, 43, np.random.default_rng(9))
    keys = [(t.from_alley, t.to_alley, t.direction) for t in turns]
    assert len(turns) == 43 and len(set(keys)) == 43
    same = sum(f == t for f, t, _ in keys)
    assert 10 <= same <= 20 and all(abs(f - t) <= 1 for f, t, _ in keys)
    assert {e for _, _, e in keys} == {1, -1}
    assert all(t.alley[0] == t.from_alley and t.alley[-1] == t.to_alley for t in turns)
    again = standard_turns(world, 43, np.random.default_rng(9))
    assert [(t.from_alley, t.to_alley, t.direction) for t in again] == keys
    assert all(np.array_equal(x.y_m, y.y_m) for x, y in zip(turns, again))


def test_too_many_traversals_or_bad_arguments_are_refused():
    small = World.from_map(block_map(n_rows=2, trees_per_row=10), None, np.random.default_rng(0))
    with pytest.raises(ValueError, match="distinct traversals"):
        standard_traversals(small, 12, np.random.default_rng(0))
    with pytest.raises(ValueError, match="does not exist"):
        row_traversal(small, 7, 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="direction"):
        row_traversal(small, 1, 0, np.random.default_rng(0))


def test_randomness_must_be_injected(world):
    with pytest.raises(TypeError, match="Generator"):
        World.from_map(block_map(n_rows=2, trees_per_row=10), None, None)
    with pytest.raises(TypeError, match="Generator"):
        standard_turns(world, 3)


def test_serpentine_drives_whole_rows_in_turn_continuously(world):
    tr = serpentine_drive(world, np.random.default_rng(5), n_rows=4, first_alley=2)
    assert np.all(np.diff(tr.t_s) == pytest.approx(1 / 50))
    steps = np.hypot(np.diff(tr.x_m), np.diff(tr.y_m))
    assert steps.max() < 0.02  # no jump where the pieces join (0.4 m/s at 50 Hz: 8 mm a step)
    assert np.allclose(np.diff(tr.cumulative_distance_m), steps, atol=2e-3)
    th = tr.heading_unwrapped_rad()
    assert np.degrees(np.abs(np.diff(th))).max() < 1.0
    # the alleys in order, each driven end to end, with the headland between
    visits = [int(a) for k, a in enumerate(tr.alley) if a != HEADLAND and (k == 0 or tr.alley[k - 1] != a)]
    assert visits == [2, 3, 4, 5]
    for alley in (2, 3, 4, 5):
        inside = np.flatnonzero(tr.alley == alley)
        al = world.alleys[alley]
        u, _ = world.to_block(np.column_stack([tr.x_m[inside], tr.y_m[inside]]))
        assert u.max() - u.min() > 0.95 * (al.end_u_m - al.start_u_m)
    with pytest.raises(ValueError, match="at least 2 rows"):
        serpentine_drive(world, np.random.default_rng(5), n_rows=1)
    with pytest.raises(ValueError, match="do not fit"):
        serpentine_drive(world, np.random.default_rng(5), n_rows=40, first_alley=2)
