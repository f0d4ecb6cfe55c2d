"""``soil-dem rsm``: response-surface analysis of an existing design table.

Nothing is simulated: the command reads a CSV of runs (e.g. the paper's Table 4, or the
results of a calibration campaign), codes the factors (inferred from the five levels of
a central composite design unless ``--coding`` is given), fits the quadratic model,
prints and writes the Design-Expert style ANOVA, the coefficients in coded and real
units and, with ``--target``, the parameter set(s) that reach the target.  The analysis
itself is :mod:`soil_dem.experiments.rsm_analysis`.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from soil_dem.stats import Factor, infer_ccd_coding

from .common import help_formatter
from .rsm_analysis import analyse, read_table

__all__ = ["add_command", "run_rsm"]


def add_command(subparsers) -> argparse.ArgumentParser:
    """Register ``rsm`` on an ``argparse`` sub-parsers object."""
    parser = subparsers.add_parser(
        "rsm",
        help="response-surface fit, ANOVA and optimisation of an existing design table",
        description=__doc__,
        formatter_class=help_formatter(),
    )
    parser.add_argument("--table", required=True, type=Path, help="CSV file with one row per run")
    parser.add_argument("--factors", required=True, help="comma-separated factor columns, in order")
    parser.add_argument("--response", required=True, help="response column (empty/NaN = failed run)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument(
        "--coding",
        action="append",
        default=[],
        metavar="COL=CENTRE:STEP",
        help="explicit coding of a factor (step in decades for --log factors); repeatable",
    )
    parser.add_argument("--log", default="", metavar="COL,...", help="factors coded in log10")
    parser.add_argument("--eliminate", action="store_true", help="backward elimination of terms")
    parser.add_argument("--alpha", type=float, default=0.05, help="significance level (default 0.05)")
    parser.add_argument("--target", type=float, default=None, help="response value to reach")
    parser.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="|y - target| counted as reached (default: the fit's residual std. dev.)",
    )
    parser.add_argument(
        "--bounds",
        action="append",
        default=[],
        metavar="COL=LOW:HIGH",
        help="search bounds of a factor for --target (default: the span of the table)",
    )
    parser.set_defaults(func=run_rsm)
    return parser


def _split_names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def _parse_pairs(items: list[str], option: str) -> dict[str, tuple[float, float]]:
    """``COL=A:B`` strings -> {COL: (A, B)}."""
    parsed = {}
    for item in items:
        name, sep, values = item.partition("=")
        first, colon, second = values.partition(":")
        try:
            if not sep or not colon:
                raise ValueError
            parsed[name.strip()] = (float(first), float(second))
        except ValueError:
            raise ValueError(f"{option} expects COL=NUMBER:NUMBER, got {item!r}") from None
    return parsed

def run_rsm(args: argparse.Namespace) -> int:
    """Analyse the table described by ``args``; returns the exit code (0 on success)."""
    columns = _split_names(args.factors)
    if not columns:
        raise ValueError("--factors needs at least one column")
    logs = set(_split_names(args.log))
    unknown = logs.difference(columns)
    if unknown:
        raise ValueError(f"--log names {sorted(unknown)} that are not in --factors")
    given = _parse_pairs(args.coding, "--coding")
    bounds_given = _parse_pairs(args.bounds, "--bounds")
    for option, names in (("--coding", given), ("--bounds", bounds_given)):
        stray = set(names).difference(columns)
        if stray:
            raise ValueError(f"{option} names {sorted(stray)} that are not in --factors")

    from .campaign import check_output_folder
    check_output_folder(args.out)
    for name, (low, high) in bounds_given.items():
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"--bounds {name}={low:g}:{high:g}: need finite LOW < HIGH")
    design, response = read_table(args.table, columns, args.response)
    factors: list[Factor] = []
    coding_source = {}
    for i, name in enumerate(columns):
        if name in given:
            centre, step = given[name]
            factors.append(Factor.from_centre_step(name, centre, step, log_scale=name in logs))
            coding_source[name] = "given"
        else:
            factors.append(infer_ccd_coding(design[:, i], name, log_scale=name in logs))
            coding_source[name] = "inferred from the design levels"

    analyse(design, response, factors, args.out, response_name=args.response,
            eliminate=args.eliminate, alpha=args.alpha, target=args.target,
            tolerance=args.tolerance, bounds=bounds_given,
            summary_extra={"table": str(args.table)}, coding_source=coding_source)
    print(f"Wrote {args.out}")
    return 0

