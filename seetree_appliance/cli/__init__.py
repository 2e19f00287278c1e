"""`seetree` command line: argument parsing only; each subcommand lives in its own module.

Every module in COMMAND_MODULES has `register(subparsers)`, which adds its parsers and sets
`func` to a handler taking the parsed namespace and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from seetree_appliance import __version__
from seetree_appliance.errors import SeeTreeError

COMMAND_MODULES = (
    "seetree_appliance.cli.map_cmd",
    "seetree_appliance.cli.sim_cmd",
    "seetree_appliance.cli.eval_cmd",
    "seetree_appliance.cli.gnss_drift_cmd",
    "seetree_appliance.cli.bench_cmd",
    "seetree_appliance.cli.demo_cmd",
    "seetree_appliance.cli.calibrate_cmd",
    "seetree_appliance.cli.perceive_cmd",
    "seetree_appliance.cli.width_cmd",
    "seetree_appliance.cli.flash_cmd",
    "seetree_appliance.cli.bag_cmd",
    "seetree_appliance.cli.doctor_cmd",
    "seetree_appliance.cli.run_cmd",
    "seetree_appliance.cli.replay_cmd",
    "seetree_appliance.cli.selftest_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seetree", description="SeeTree appliance: which tree of which row the vehicle is beside.")
    parser.add_argument("--version", action="version", version=f"seetree {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except SeeTreeError as exc:
        print(f"seetree: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("seetree: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
