"""The ``soil-dem lab`` command: reduce the sheets (:mod:`.reduction`), print a table, write
summary + material."""
from __future__ import annotations

import argparse
import textwrap

from ..common import help_formatter
from . import formulas as F
from .reduction import format_table, reduce_lab, write_outputs


def _radii(text: str) -> list[float]:
    try:
        vals = [float(x) * 1e-3 for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated radii in mm, got {text!r}")
    if not vals or any(not v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"radii must be positive numbers in mm, got {text!r}")
    return vals


def add_command(subparsers) -> argparse.ArgumentParser:
    """Register ``lab`` on an argparse sub-parser collection."""
    import soil_dem.experiments.lab as pkg

    doc = pkg.__doc__ or ""
    epilog = doc[doc.find("Input files are CSV"):] if "Input files are CSV" in doc else doc
    parser = subparsers.add_parser(
        "lab",
        help="reduce soil lab sheets (density, direct shear, sieve, texture) to a material",
        description=textwrap.fill(
            "Reduce ring-cutter, direct-shear, sieve and texture sheets to a summary (printed "
            "table + summary.json) and a simulator material (material.toml). With no input "
            "files the data shipped with the package are reduced.", 78),
        epilog=epilog,
        formatter_class=help_formatter(),
    )
    g = parser.add_argument_group("input files (CSV)")
    g.add_argument("--density", metavar="FILE", help="ring-cutter masses (eq. 1)")
    g.add_argument("--shear", metavar="FILE", help="direct-shear strengths per vertical stress")
    g.add_argument("--shear-curves", metavar="FILE", help="shear stress-displacement curves")
    g.add_argument("--sieve", metavar="FILE", help="sieve retained masses (eq. 4)")
    g.add_argument("--texture", metavar="FILE", help="clay / silt / sand percentages per area")
    g.add_argument("--no-examples", action="store_true",
                   help="do not fall back to the shipped example data for inputs not given")
    p = parser.add_argument_group("test constants")
    p.add_argument("--k0", type=float, default=F.PAPER_K0,
                   help="at-rest earth pressure coefficient for eq. 7 (default %(default)s)")
    p.add_argument("--specimen-height-m", type=float, default=F.SPECIMEN_HEIGHT_M,
                   help="direct-shear specimen height h for gamma = dL/h (default %(default)s)")
    p.add_argument("--ring-volume-cm3", type=float, default=F.RING_VOLUME_CM3,
                   help="ring-cutter volume when the sheet has no volume column "
                        "(default %(default)s)")
    p.add_argument("--ring-coefficient", type=float, default=F.RING_COEFFICIENT_KPA_PER_0P01MM,
                   help="proving-ring coefficient C in kPa per 0.01 mm (default %(default)s)")
    p.add_argument("--shear-rate-mm-min", type=float, default=F.SHEAR_RATE_MM_PER_MIN,
                   help="shear rate v for dL = t v (default %(default)s, the paper's value)")
    p.add_argument("--initial-fraction", type=float, default=0.5,
                   help="initial part of a curve for G: points up to this fraction of the peak "
                        "(default %(default)s)")
    o = parser.add_argument_group("outputs")
    o.add_argument("--particle-distribution", choices=("auto", "paper", "sieve"), default="auto",
                   help="particle distribution for the simulator: the paper's simplified one, "
                        "or lumped from the sieve classes (auto: sieve if --sieve is given)")
    o.add_argument("--particle-radii-mm", type=_radii, default=list(F.PAPER_PARTICLE_RADII_M),
                   metavar="R1,R2,...", help="radii to lump the sieve classes onto "
                                             "(default 1.0,1.5,2.0)")
    o.add_argument("--sim-shear-modulus-pa", type=float, default=None,
                   help="shear modulus to give the simulator instead of the measured one "
                        "(the measured one is then kept as measured_shear_modulus_pa)")
    o.add_argument("--material-name", default="soil", help="material table name (default soil)")
    o.add_argument("--out", metavar="DIR", help="write summary.json, material.toml and "
                                                "shear_curves_reduced.csv here")
    o.add_argument("--plot", action="store_true", help="also write DIR/lab_plots.png")
    parser.set_defaults(func=run_lab)
    return parser


def run_lab(args: argparse.Namespace) -> int:
    """Entry point of ``soil-dem lab``; input errors raise :class:`LabDataError` (a ValueError)."""
    result = reduce_lab(
        args.density, args.shear, args.shear_curves, args.sieve, args.texture,
        use_examples=not args.no_examples, k0=args.k0,
        specimen_height_m=args.specimen_height_m, ring_volume_cm3=args.ring_volume_cm3,
        ring_coefficient=args.ring_coefficient, shear_rate_mm_per_min=args.shear_rate_mm_min,
        initial_fraction=args.initial_fraction,
        particle_distribution=args.particle_distribution,
        particle_radii_m=args.particle_radii_mm, sim_shear_modulus_pa=args.sim_shear_modulus_pa,
        material_name=args.material_name)
    print(format_table(result.table_rows))
    for w in result.summary["warnings"]:
        print(f"warning: {w}")
    if args.out:
        for p in write_outputs(result, args.out, args.material_name, plot=args.plot):
            print(f"wrote {p}")
    return 0
