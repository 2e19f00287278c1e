"""tools/filter_cells.py's parameter variants (the tools the filter's tuning evidence comes from)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from filter_cells import main, params_with  # noqa: E402

from seetree_appliance.localization.params import FilterParams  # noqa: E402


def test_base_is_the_odometry_defaults():
    assert params_with("gnss", "base") == FilterParams.for_odometry("gnss")


def test_a_variant_overrides_fields_of_several_groups_with_their_types():
    p = params_with("wheel_imu", "resampling.min_particles=5000,convergence.max_sd_m=0,trunk.negative_evidence=0")
    assert p.resampling.min_particles == 5000 and isinstance(p.resampling.min_particles, int)
    assert p.convergence.max_sd_m == 0.0
    assert p.trunk.negative_evidence is False
    # The rest stays the odometry source's own.
    assert p.motion == FilterParams.for_odometry("wheel_imu").motion
    assert p.convergence.max_bins == FilterParams().convergence.max_bins


def test_an_optional_field_takes_a_number_or_none():
    p = params_with("visual", "motion.tracking_heading_sd_rad_per_m=0.004")
    assert p.motion.tracking_heading_sd_rad_per_m == 0.004
    q = params_with("gnss", "motion.tracking_heading_sd_rad_per_m=none")
    assert q.motion.tracking_heading_sd_rad_per_m is None
    assert q.motion.heading_sd_rad_per_m == FilterParams.for_odometry("gnss").motion.heading_sd_rad_per_m
    with pytest.raises(SystemExit, match="motion.heading_sd_rad_per_m cannot be none"):
        params_with("gnss", "motion.heading_sd_rad_per_m=none")


def test_an_unknown_parameter_is_refused_by_name():
    with pytest.raises(SystemExit, match="resampling.min_particle"):
        params_with("wheel", "resampling.min_particle=5")


def test_a_bad_cell_is_refused_before_any_simulation():
    with pytest.raises(SystemExit, match="bad cell 'wheels:5'"):
        main(["--cells", "wheels:5"])
