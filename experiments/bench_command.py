"""``soil-dem bench`` (also ``python tools/bench.py``): engine throughput, a thin command over
:mod:`soil_dem.bench` (which describes the states and the figures)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from soil_dem import bench

from .common import help_formatter

__all__ = ["add_command", "add_arguments", "run_bench", "main"]


def _ints(text: str) -> list[int]:
    try:
        return [int(item.replace("_", "")) for item in text.split(",") if item]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--states", default="heap,column",
                        help="comma-separated: heap (the formed JKR heap, tiled above 5,000 grains), "
                             "column (a collapsing column); default heap,column")
    parser.add_argument("--particles", type=_ints, default=[bench.BASE_PARTICLES],
                        help="comma-separated sizes, e.g. 5000,50000,1000000 (default 5000)")
    parser.add_argument("--threads", type=_ints, default=[1, 2],
                        help="comma-separated thread counts, each run in its own process (default 1,2)")
    parser.add_argument("--steps", type=int, default=None,
                        help="timed steps (default 1e8 / particles, at least 100: 20,000 for 5,000)")
    parser.add_argument("--warmup-steps", type=int, default=None,
                        help="untimed steps first (default 0 up to 20,000 particles, else a tenth)")
    parser.add_argument("--init", type=Path, default=None, metavar="FILE.csv",
                        help="start from this state instead: columns x,y,z,radius_m (m), at rest")
    parser.add_argument("--driver", choices=("auto", "serial", "parallel"), default="auto",
                        help="engine driver (default auto)")
    parser.add_argument("--precision", choices=("f64", "f32"), default="f64", help="floating-point precision of the engine arrays (default f64)")
    parser.add_argument("--no-jkr", action="store_true", help="surface energy 0 (Hertz-Mindlin)")
    parser.add_argument("--seed", type=int, default=1, help="column placement seed (default 1)")
    parser.add_argument("--json", dest="json_path", type=Path, default=None, metavar="FILE",
                        help="also write the results as JSON to FILE ('-': stdout, the table "
                             "then goes to stderr)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return parser


def add_command(subparsers) -> argparse.ArgumentParser:
    """Register ``bench`` on an ``argparse`` sub-parsers object."""
    parser = subparsers.add_parser(
        "bench", help="engine throughput on the formed heap and a collapsing column, 1 and 2 threads",
        description=bench.__doc__, formatter_class=help_formatter())
    add_arguments(parser)
    parser.set_defaults(func=run_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python tools/bench.py``)."""
    parser = argparse.ArgumentParser(prog="bench", description=bench.__doc__,
                                     formatter_class=help_formatter())
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_bench(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return 2


def run_bench(args: argparse.Namespace) -> int:
    """Run the benchmark described by ``args``; print the table, write the JSON; return 0."""
    to_stdout = args.json_path is not None and str(args.json_path) == "-"
    table_stream = sys.stderr if to_stdout else sys.stdout
    log = None if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    if args.init is not None and not args.init.exists():
        raise FileNotFoundError(f"--init {args.init}: no such file")
    result = bench.benchmark(
        states=tuple(s for s in args.states.split(",") if s), particles=tuple(args.particles),
        threads=tuple(args.threads), steps=args.steps, warmup=args.warmup_steps, init=args.init,
        seed=args.seed, jkr=not args.no_jkr, driver=args.driver, precision=args.precision, log=log)
    print(bench.format_table(result), file=table_stream, flush=True)
    if args.json_path is not None:
        import json

        from soil_dem.io_utils import atomic_write_json, json_default
        if to_stdout:
            sys.stdout.write(json.dumps(result, indent=2, default=json_default) + "\n")
            sys.stdout.flush()
        else:
            atomic_write_json(args.json_path, result)
            print(f"JSON written to {args.json_path}", file=table_stream)
    return 0
