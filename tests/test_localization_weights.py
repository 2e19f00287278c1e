"""Likelihoods, resampling and convergence of the particle filter."""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from seetree_appliance.localization import kernels, resampling
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import Convergence, FilterParams, StartArea, TrunkLikelihood


def _filter_with_particles(block_map, poses, params=None):
    pf = ParticleFilter(block_map, params or FilterParams(min_clearance_m=0.0), np.random.default_rng(0))
    poses = np.asarray(poses, float)
    th = poses[:, 2]
    pf._set_state(np.stack([poses[:, 0].copy(), poses[:, 1].copy(), th.copy(), np.cos(th), np.sin(th)]))
    pf.logw = np.zeros(len(poses))
    return pf


def _pose_beside(block_map, object_index, ahead_m=0.0, right_m=1.3):
    """A pose in the alley whose camera side (right) faces the object, `ahead_m` past it."""
    row = block_map.objects[object_index].row
    d = np.array(block_map.row_axes[row].direction)
    n = np.array([-d[1], d[0]])
    p = block_map.xy_m[object_index] - d * ahead_m + n * right_m
    return p, math.atan2(d[1], d[0])


def test_trunk_likelihood_terms_are_exact_gaussians(block_map):
    k = block_map.index_of_id[2005]
    p, h = _pose_beside(block_map, k)
    tp = TrunkLikelihood(range_sd_m=0.1, bearing_sd_rad=0.05, width_sd_m=0.01, floor_log=-50.0,
                         frame_tempering=1.0, negative_evidence=False)
    pf = _filter_with_particles(block_map, [(p[0], p[1], h)] * 3, FilterParams(min_clearance_m=0.0, trunk=tp))
    w_map = block_map.width_m[k]
    # Exactly at the object: zero error in every term.
    pf.weight_trunks([[0.0, -1.3]], [w_map], [False])
    assert pf.logw[0] == pytest.approx(0.0, abs=1e-9)
    # Range 0.05 m long along the ray: -0.5*(0.05/0.1)^2.
    pf.logw[:] = 0
    pf.weight_trunks([[0.0, -1.35]], [w_map], [False])
    assert pf.logw[0] == pytest.approx(-0.5 * 0.25, rel=1e-6)
    # Bearing off by 0.02 rad at the same range: -0.5*(0.02/0.05)^2.
    pf.logw[:] = 0
    b = -math.pi / 2 + 0.02
    pf.weight_trunks([[1.3 * math.cos(b), 1.3 * math.sin(b)]], [w_map], [False])
    assert pf.logw[0] == pytest.approx(-0.5 * 0.16, rel=1e-3)
    # Width 5 mm off: -0.5*(0.005/0.01)^2.
    pf.logw[:] = 0
    pf.weight_trunks([[0.0, -1.3]], [w_map + 0.005], [False])
    assert pf.logw[0] == pytest.approx(-0.125, rel=1e-6)


def test_trunk_likelihood_floor_and_class_mismatch(block_map):
    k = block_map.index_of_id[2005]
    p, h = _pose_beside(block_map, k)
    tp = TrunkLikelihood(floor_log=-6.0, class_mismatch_log=-2.0, frame_tempering=0.5,
                         negative_evidence=False)
    pf = _filter_with_particles(block_map, [(p[0], p[1], h)], FilterParams(min_clearance_m=0.0, trunk=tp))
    # A false detection half-way between two trees: every term is clipped at the floor.
    pf.weight_trunks([[0.5, -1.3]], [0.3], [False])
    assert pf.logw[0] == pytest.approx(0.5 * -6.0)
    pf.logw[:] = 0
    pf.weight_trunks([[0.0, -1.3]], [block_map.width_m[k]], [True])  # a tree seen as a post
    assert pf.logw[0] == pytest.approx(0.5 * -2.0)


def test_negative_evidence_penalizes_an_unseen_trunk_in_view(block_map):
    k = block_map.index_of_id[2005]
    p, h = _pose_beside(block_map, k)
    tp = TrunkLikelihood(frame_tempering=0.5, detection_prob=0.8)
    far = p + np.array([200.0, 200.0])  # nothing mapped anywhere near
    pf = _filter_with_particles(block_map, [(p[0], p[1], h), (far[0], far[1], h)],
                                FilterParams(min_clearance_m=0.0, trunk=tp))
    pf.weight_trunks(np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool))
    # Beside tree 2005 (1.3 m away, straight out of the camera): one trunk expected, none seen.
    assert pf.logw[0] == pytest.approx(0.5 * math.log(0.2))
    assert pf.logw[1] == 0.0
    # Seeing it removes the penalty (and adds a perfect positive match).
    pf.logw[:] = 0
    pf.weight_trunks([[0.0, -1.3]], [block_map.width_m[k]], [False])
    assert pf.logw[0] == pytest.approx(0.0, abs=1e-9)


def test_likelihood_prefers_true_pose_over_offsets(block_map):
    k = block_map.index_of_id[2010]
    p, h = _pose_beside(block_map, k)
    d = np.array([math.cos(h), math.sin(h)])
    poses = [(p[0], p[1], h), (*(p + 0.3 * d), h), (*(p + 0.5 * d), h), (p[0], p[1], h + 0.3)]
    pf = _filter_with_particles(block_map, poses)
    obs = []
    for dk in (-1, 0, 1):
        q = block_map.xy_m[block_map.index_of_id[2010 + dk]] - p
        obs.append([q @ d, q @ np.array([-d[1], d[0]])])
    widths = [block_map.width_m[block_map.index_of_id[2010 + dk]] for dk in (-1, 0, 1)]
    pf.weight_trunks(obs, widths, [False, True, False])
    assert np.argmax(pf.logw) == 0
    assert pf.logw[0] > pf.logw[1] > pf.logw[2]
    assert pf.logw[0] > pf.logw[3]


def test_orientation_likelihood_wraps_the_angle(block_map):
    allowance = FilterParams().orientation.bias_allowance_rad
    pf = _filter_with_particles(block_map, [(0, 0, math.pi - 0.1), (0, 0, 0.0)])
    pf.weight_orientation(-math.pi + 0.1)
    assert pf.logw[0] == pytest.approx(-0.5 * ((0.2 - allowance) / 0.4) ** 2, rel=1e-9)
    assert pf.logw[1] == pytest.approx(-0.5 * ((math.pi - 0.1 - allowance) / 0.4) ** 2, rel=1e-9)


def test_orientation_likelihood_ignores_differences_within_the_bias_allowance(block_map):
    """A constant IMU offset of a few degrees must not pull the cloud on every frame."""
    allowance = FilterParams().orientation.bias_allowance_rad
    pf = _filter_with_particles(block_map, [(0, 0, 0.0), (0, 0, 0.9 * allowance),
                                            (0, 0, -0.9 * allowance), (0, 0, 1.5 * allowance)])
    pf.weight_orientation(0.0)
    assert list(pf.logw[:3]) == [0.0, 0.0, 0.0]
    assert pf.logw[3] == pytest.approx(-0.5 * (0.5 * allowance / 0.4) ** 2, rel=1e-9)


def test_log_domain_weights_do_not_underflow():
    logw = np.array([-5000.0, -5001.0, -7000.0])
    w = kernels.normalized_weights(logw)
    assert w.sum() == pytest.approx(1.0)
    assert w[0] / w[1] == pytest.approx(math.e, rel=1e-9)


def _resampled_indices(w, n, u0):
    """Resample a state whose only row is each particle's index."""
    state = np.arange(len(w), dtype=np.float64)[None, :]
    return kernels.systematic_resample_state(state, w, n, u0)[0].astype(int)


def test_systematic_resampling_is_unbiased():
    rng = np.random.default_rng(5)
    w = rng.random(50)
    w /= w.sum()
    n = 1000
    counts = np.zeros(50)
    trials = 400
    for _ in range(trials):
        idx = _resampled_indices(w, n, rng.random())
        assert len(idx) == n and np.all(np.diff(idx) >= 0)  # order kept
        c = np.bincount(idx, minlength=50)
        # Low variance: each particle is copied floor(n*w) or ceil(n*w) times.
        assert np.all(c >= np.floor(n * w) - 1e-9) and np.all(c <= np.ceil(n * w) + 1e-9)
        counts += c
    assert np.allclose(counts / (trials * n), w, atol=2e-4)


def test_systematic_resampling_never_runs_off_the_end():
    w = np.full(7, 1.0 / 7.0) * (1 - 1e-12)  # cumulative sum ends a hair below 1
    idx = _resampled_indices(w, 1000, 0.999999999)
    assert len(idx) == 1000 and idx.max() == 6


@pytest.mark.parametrize("k", [2, 10, 100, 1000])
def test_kld_sample_size_matches_the_chi_square_bound(k):
    eps, delta = 0.05, 0.01
    n = resampling.kld_sample_size(k, eps, delta)
    exact = chi2.ppf(1 - delta, k - 1) / (2 * eps)
    assert n == pytest.approx(exact, rel=0.03 if k > 2 else 0.25)


def test_kld_sample_size_of_one_bin_is_one():
    assert resampling.kld_sample_size(1, 0.01, 0.05) == 1


def test_resampling_shrinks_a_concentrated_cloud(block_map):
    pf = ParticleFilter(block_map, FilterParams(), np.random.default_rng(2))
    cx, cy = block_map.xy_m.mean(axis=0) + np.array([0.0, 5.0])
    pf.initialize(StartArea(cx, cy, 0.2, 0.2, 0.0, 1.0, 0.05, False), n_particles=50000)
    pf.resample()
    assert pf.n_particles == FilterParams().resampling.min_particles
    pf.initialize(StartArea(cx, cy, 30.0, 30.0, 0.0, 1.0, 0.1, True), n_particles=50000)
    pf.resample()
    assert pf.n_particles > 20000


def _cloud(rng, centres, n=3000, sd_xy=0.05, sd_th=0.02):
    parts = []
    for cx, cy, ch in centres:
        parts.append(np.column_stack([rng.normal(cx, sd_xy, n), rng.normal(cy, sd_xy, n),
                                      (rng.normal(ch, sd_th, n) + math.pi) % (2 * math.pi) - math.pi]))
    return np.vstack(parts).T


def test_convergence_detects_one_tight_cluster_and_rejects_two():
    rng = np.random.default_rng(0)
    cfg = Convergence()
    x, y, th = _cloud(rng, [(10.3, 20.3, 0.5)])
    assert resampling.is_converged(x, y, th, np.empty(0), cfg)
    x, y, th = _cloud(rng, [(10.3, 20.3, 0.5), (14.3, 20.3, 0.5)])
    assert not resampling.is_converged(x, y, th, np.empty(0), cfg)
    x, y, th = _cloud(rng, [(10.3, 20.3, 0.5)], sd_xy=3.0)
    assert not resampling.is_converged(x, y, th, np.empty(0), cfg)


def test_convergence_handles_a_cluster_straddling_plus_minus_pi():
    rng = np.random.default_rng(1)
    x, y, th = _cloud(rng, [(10.3, 20.3, math.pi)], sd_th=0.05)
    assert (th > 3.0).any() and (th < -3.0).any()
    assert resampling.is_converged(x, y, th, np.empty(0), Convergence())


def test_a_few_stragglers_do_not_veto_convergence():
    rng = np.random.default_rng(2)
    x, y, th = _cloud(rng, [(10.3, 20.3, 0.5)], n=5000)
    x = np.concatenate([x, [30.0, 31.0]])
    y = np.concatenate([y, [40.0, 41.0]])
    th = np.concatenate([th, [0.0, 1.0]])
    assert resampling.is_converged(x, y, th, np.empty(0), Convergence(tail_mass=0.005))
    assert not resampling.is_converged(x, y, th, np.empty(0), Convergence(tail_mass=0.0))


def test_a_competing_hypothesis_with_real_weight_vetoes_convergence():
    rng = np.random.default_rng(3)
    x, y, th = _cloud(rng, [(10.3, 20.3, 0.5), (20.3, 20.3, 0.5)], n=5000)
    w = np.where(np.arange(len(x)) < 5000, 0.98, 0.02)
    w = w / w.sum()
    assert not resampling.is_converged(x, y, th, w, Convergence(tail_mass=0.005))
    w2 = np.where(np.arange(len(x)) < 5000, 0.999, 0.001)
    assert resampling.is_converged(x, y, th, w2 / w2.sum(), Convergence(tail_mass=0.005))


def test_a_core_holding_two_trees_modes_is_not_converged(block_map):
    """Two modes one tree (1 m) apart, smeared into one connected run of bins, pass the cluster
    test; their mean lies between the trees. The spread test (max_sd_m) holds convergence back
    until one mode is left. (The restart from a checkpoint converged 0.55 m off this way.)"""
    rng = np.random.default_rng(4)
    cx, cy = block_map.xy_m.mean(axis=0) + np.array([0.3, 5.2])
    poses = np.column_stack([rng.uniform(cx - 0.6, cx + 0.6, 4000), rng.normal(cy, 0.03, 4000),
                             rng.normal(0.0, 0.01, 4000)])
    loose = FilterParams(min_clearance_m=0.0, convergence=Convergence(max_sd_m=0.0))
    strict = FilterParams(min_clearance_m=0.0, convergence=Convergence(max_sd_m=0.25))
    assert _filter_with_particles(block_map, poses, loose).check_convergence()
    pf = _filter_with_particles(block_map, poses, strict)
    assert pf.core_spread_m() == pytest.approx(1.2 / math.sqrt(12), rel=0.05)
    assert not pf.check_convergence()
    tight = poses.copy()
    tight[:, 0] = rng.normal(cx, 0.05, 4000)
    assert _filter_with_particles(block_map, tight, strict).check_convergence()
    assert FilterParams().convergence.max_sd_m == 0.25  # the default holds it back too


def test_converged_cloud_resamples_to_the_lower_floor(block_map):
    """The 15,000-particle floor protects competing hypotheses; a converged cloud drops to 1000."""
    params = FilterParams()
    pf = ParticleFilter(block_map, params, np.random.default_rng(3))
    cx, cy = block_map.xy_m.mean(axis=0) + np.array([0.0, 5.0])
    pf.initialize(StartArea(cx, cy, 0.2, 0.2, 0.0, 1.0, 0.05, False), n_particles=50000)
    assert pf.check_convergence()
    pf.resample()
    assert pf.n_particles == params.resampling.min_particles_converged
    assert params.resampling.min_particles_converged < params.resampling.min_particles


def test_converged_estimate_ignores_the_far_tail(block_map):
    """The convergence test tolerates tail_mass of the weight elsewhere; the estimate must not
    average those stragglers in (they pulled it up to half a metre off the right trunks)."""
    rng = np.random.default_rng(5)
    cx, cy = block_map.xy_m.mean(axis=0) + np.array([0.3, 1.3])
    core = [(cx + dx, cy + dy, 0.02) for dx, dy in rng.normal(0.0, 0.05, (990, 2))]
    tail = [(cx + 40.0, cy + 25.0, 0.0)] * 8  # 0.8 % of the particles (tail_mass is 1 %), 47 m away
    pf = _filter_with_particles(block_map, core + tail)
    assert pf.check_convergence()
    est = pf.estimate()
    assert est.converged
    assert math.hypot(est.x_m - cx, est.y_m - cy) < 0.02
    # All particles' mean is 0.38 m off: what the estimate used to report.
    assert math.hypot(np.mean(pf.x) - cx, np.mean(pf.y) - cy) > 0.3


def test_the_first_verdict_waits_for_the_hold_and_later_ones_do_not(block_map):
    """With `hold_m`, a cloud that passes the tests converges only once they have held over
    that much travel without a break; after the first verdict (until the next initialisation)
    a cloud that passes again converges at once."""
    params = FilterParams(min_clearance_m=0.0, convergence=Convergence(hold_m=1.0))
    pf = ParticleFilter(block_map, params, np.random.default_rng(5))
    cx, cy = block_map.xy_m.mean(axis=0) + np.array([0.0, 5.0])
    pf.initialize(StartArea(cx, cy, 0.2, 0.2, 0.0, 1.0, 0.02, False), n_particles=20000)
    assert not pf.check_convergence()  # passes the tests, held 0 m
    pf.predict(0.6, 0.0, 1.0, noise_scale=0.0)
    assert not pf.check_convergence()  # held 0.6 m
    pf.predict(0.6, 0.0, 1.0, noise_scale=0.0)
    assert pf.check_convergence()  # held 1.2 m
    pf.x[: len(pf.x) // 2] += 30.0  # a second hypothesis with half the weight: the tests fail
    assert not pf.check_convergence()
    pf.x[: len(pf.x) // 2] -= 30.0
    assert pf.check_convergence()  # passing again: no second hold
    pf.initialize(StartArea(cx, cy, 0.2, 0.2, 0.0, 1.0, 0.02, False), n_particles=20000)
    assert not pf.check_convergence()  # a new start holds again
    assert FilterParams().convergence.hold_m == 0.0  # off by default
