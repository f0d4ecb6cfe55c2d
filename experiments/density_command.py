"""``soil-dem density``: run the virtual ring-cutter density test (and its inverse)."""
from __future__ import annotations

import sys

from .common import add_test_arguments, command_config


def add_command(subparsers) -> None:
    p = subparsers.add_parser(
        "density", help="virtual ring-cutter density test",
        description="Pour particles into a ring cutter, let them settle, strike off at the rim "
                    "and report bulk density, packing fraction and particle count.  With "
                    "--target-bulk-density-kg-m3, find the particle density that gives that bulk "
                    "density (EDEM users often enter the measured bulk density, e.g. 1622.5 kg/m3 "
                    "for the saline soil, as the particle density).")
    add_test_arguments(p, fidelity_help="quick: a 50 cm^3 ring; paper: the standard 100 cm^3 ring cutter",
                       set_example="ring.diameter_m=0.0618 or soil-soil.surface_energy_j_m2=0",
                       record_help="write a rerun .rrd recording (of the last pour) to this file")
    p.add_argument("--target-bulk-density-kg-m3", type=float, default=None, metavar="RHO",
                   help="find the particle density giving this bulk density "
                        "(= --set inverse.target_bulk_density_kg_m3=RHO)")
    p.set_defaults(func=run)


def extra_overrides(args) -> list[str]:
    extra = []
    if args.target_bulk_density_kg_m3 is not None:
        extra.append(f"inverse.target_bulk_density_kg_m3={args.target_bulk_density_kg_m3!r}")
    return extra


def run(args) -> int:
    from . import density
    config = command_config(args, density, extra_overrides(args))
    if config is None:
        return 0
    result = density.run_density(config, out_dir=args.out, record=args.record, progress=not args.quiet)
    for warning in result["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    line = (f"bulk density {result['bulk_density_kg_m3']:.1f} kg/m3  packing fraction "
            f"{result['packing_fraction']:.4f}  particles {result['particles']} (of "
            f"{result['particles_poured']} poured)  particle density "
            f"{result['particle_density_kg_m3']:.1f} kg/m3 ({result['mode']})")
    if result["inverse"]:
        inv = result["inverse"]
        line += (f"  target {inv['target_bulk_density_kg_m3']:.1f} kg/m3: "
                 f"{'converged' if inv['converged'] else 'NOT converged'} "
                 f"({100 * inv['relative_error']:+.2f} %, {len(inv['iterations'])} runs)")
    print(f"{line}  {result['fill_status']}, {result['total_wall_s']:.0f} s  -> {args.out}/result.json")
    return 0
