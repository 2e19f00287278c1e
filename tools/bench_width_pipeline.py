"""Time the trunk-width pipeline (and its visualisations) on the synthetic 848x480 test scene.

    .venv/bin/python tools/bench_width_pipeline.py [--frames 200]

The scene is the end-to-end test's (tests/test_perception_width_pipeline.py): one good trunk
and one detection for each operation to remove. No model runs here; this times the operations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_perception_width_pipeline import scene  # noqa: E402

from seetree_appliance.perception.width import WidthPipelineParams, run_frame  # noqa: E402
from seetree_appliance.perception.width.visualize import visualize_all  # noqa: E402


def timed_ms(fn, frames: int) -> np.ndarray:
    for _ in range(5):  # warm-up: first calls pay for imports and allocations
        fn()
    out = np.empty(frames)
    for i in range(frames):
        t0 = time.perf_counter()
        fn()
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    rgb, depth, detections = scene()
    params = WidthPipelineParams()
    result = run_frame(rgb, depth, detections, params)
    pipe = timed_ms(lambda: run_frame(rgb, depth, detections, params), args.frames)
    vis = timed_ms(lambda: visualize_all(result, rgb, depth), max(1, args.frames // 4))
    print(f"{rgb.shape[1]}x{rgb.shape[0]} synthetic scene, {len(detections)} detections, {args.frames} frames")
    print(f"pipeline: median {np.median(pipe):.2f} ms, p90 {np.percentile(pipe, 90):.2f} ms")
    print(f"all visualisations: median {np.median(vis):.1f} ms")


if __name__ == "__main__":
    main()
