"""Render benchmark: `python tools/bench_render.py [--preset 848x480] [--frames 100] ...`.

The same as `seetree sim render-bench`; prints the median ms per 848x480 RGB-D frame.
"""

from __future__ import annotations

import sys

from seetree_appliance.cli import main

if __name__ == "__main__":
    sys.exit(main(["sim", "render-bench", *sys.argv[1:]]))
