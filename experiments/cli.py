"""``soil-dem``: a thin command line over the experiments.

Each command lives in its own module, which exposes ``add_command(subparsers)``; the
function it registers with ``set_defaults(func=...)`` receives the parsed arguments and
returns the process exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# module (inside ``experiments``) -> the command(s) it provides; imported lazily so that
# ``soil-dem lab`` does not pay for Taichi start-up.
COMMAND_MODULES = (
    "experiments.funnel_command",
    "experiments.calibrate_command",
    "experiments.density_command",
    "experiments.shear_command",
    "experiments.block_command",
    "experiments.rsm_command",
    "experiments.lab",
    "experiments.bench_command",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="soil-dem",
        description="DEM simulation and calibration of agricultural soils.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_command(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:  # configuration and input errors
        print(f"soil-dem {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
