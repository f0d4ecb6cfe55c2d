"""``soil-dem``: a thin command line over the experiments.

Every registered virtual test (:mod:`soil_dem.experiments.virtual_test`) gets a command of its own
name (and of each of its aliases) with the shared options (:func:`add_test_arguments`) and
its own; the other commands live in their own modules, which expose
``add_command(subparsers)``.  The function a command registers with ``set_defaults(func=...)``
receives the parsed arguments and returns the process exit code.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from . import virtual_test
from .common import add_test_arguments, command_config, help_formatter

# module (inside ``experiments``) -> the command(s) it provides besides the virtual tests
COMMAND_MODULES = (
    "soil_dem.experiments.calibrate_command",
    "soil_dem.experiments.repose_study",
    "soil_dem.experiments.rsm_command",
    "soil_dem.experiments.lab",
    "soil_dem.experiments.bench_command",
    "soil_dem.experiments.export_command",
)


def add_test_command(subparsers, test: virtual_test.VirtualTest, name: str, fixed: tuple = ()) -> None:
    """``soil-dem NAME``: run ``test`` once (``fixed``: --set items of an alias)."""
    p = subparsers.add_parser(name, help=test.help if not fixed else f"soil-dem {test.name} with {', '.join(fixed)}",
                              description=test.description or test.help,
                              formatter_class=help_formatter())
    add_test_arguments(p, fidelity_help=test.fidelity_help or "quick or paper fidelity",
                       set_example=test.set_example, record_help=test.record_help)
    if test.add_arguments is not None and not fixed:
        test.add_arguments(p)
    p.set_defaults(func=run_test, test=test, fixed=tuple(fixed))


def run_test(args) -> int:
    from .campaign import check_output_folder
    if args.out is not None:
        check_output_folder(args.out)
    test = args.test
    extra = list(args.fixed) + (test.overrides_from(args) if test.overrides_from and not args.fixed else [])
    config = command_config(args, test, extra)
    if config is None:
        return 0
    options = test.run_options(args) if test.run_options and not args.fixed else {}
    result = test.run(config, out_dir=args.out, record=args.record, progress=not args.quiet, **options)
    for warning in result.get("warnings", []):
        print(f"warning: {warning}", file=sys.stderr)
    line = test.report(result) if test.report else f"status: {result.get('status')}"
    print(f"{line}  -> {args.out}/result.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="soil-dem",
        description="DEM simulation and calibration of agricultural soils.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for test in virtual_test.tests().values():
        if test.command:
            add_test_command(subparsers, test, test.name)
            for alias, fixed in test.aliases.items():
                add_test_command(subparsers, test, alias, fixed)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_command(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed the usage and the error (or the help)
        return int(exc.code or 0)
    from .campaign import Interrupted
    previous = signal.signal(signal.SIGTERM, _stop) if threading.current_thread() is threading.main_thread() else None
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:  # configuration and input errors
        print(f"soil-dem {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Interrupted as exc:  # a campaign: its finished runs are kept
        print(f"soil-dem {args.command}: {exc}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"soil-dem {args.command}: interrupted; this run's results were not written", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _stop(signum, frame):
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
