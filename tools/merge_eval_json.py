"""Merge `seetree eval --json` results into one set of the paper's tables.

    python tools/merge_eval_json.py out/eval_demo_v5.json out/eval_hd_demo.json [--json out/merged.json]

Later files win for the (odometry, scenario) cells they hold. Use it when a change touched some
odometry modes only and those modes were rerun: with the full protocol's seeds (docs/evaluation.md)
a cell rerun alone is the cell a full run would give. Prints the Markdown tables, and where each
cell came from.
"""

from __future__ import annotations

import argparse
import json
import sys

from seetree_appliance.cli.eval_cmd import DEFAULT_ODOMETRY
from seetree_appliance.evaluation import report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", help="eval JSON files, later ones override earlier cells")
    ap.add_argument("--json", help="write the merged results here")
    args = ap.parse_args(argv)
    cells: dict[tuple[str, str], dict] = {}
    source: dict[tuple[str, str], str] = {}
    for path in args.files:
        try:
            with open(path, encoding="utf-8") as f:
                results = json.load(f)["results"]
        except (OSError, ValueError, KeyError) as e:
            print(f"merge_eval_json: {path}: not a `seetree eval --json` file ({e})", file=sys.stderr)
            return 2
        for r in results:
            cells[(r["odometry"], r["scenario"])] = r
            source[(r["odometry"], r["scenario"])] = path
    order = {m: i for i, m in enumerate(DEFAULT_ODOMETRY)}
    rows = sorted(cells.values(), key=lambda r: order.get(r["odometry"], len(order)))
    print(report.markdown_tables(rows))
    for (odometry, scenario), path in sorted(source.items(), key=lambda kv: (kv[0][1], order.get(kv[0][0], len(order)))):
        print(f"<!-- {scenario} {odometry}: {path} -->")
    if args.json:
        report.write_json(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
