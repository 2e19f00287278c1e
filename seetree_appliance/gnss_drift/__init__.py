"""The paper's GNSS drift study (`seetree gnss-drift`, docs/gnss-drift.md): how fast an uncorrected
receiver's error changes, measured against an RTK receiver recorded beside it.

analysis.py: the steps (map frame, spline smoothing, lever-arm prediction, offsets) and reading a
recording; study.py: runs, per-run statistics, the comparison with a simulated drive's truth;
plots.py: the figures; simulated.py: a simulated two-receiver drive recorded with the Recorder.
"""
