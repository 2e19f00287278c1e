"""The paper's evaluation protocol on simulated runs or the original's data."""

# The odometry sources in the paper's table order: `seetree eval`'s default --odometry, and the
# order whose index each trial's seed holds (evaluation/protocol.py), so that a subset of the
# sources reruns exactly the full protocol's trials. Kept here, light, so that the CLI starts
# without importing the filter.
ODOMETRY_ORDER = ("wheel", "wheel_imu", "visual", "gnss")
