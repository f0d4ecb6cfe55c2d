"""``soil-dem export lammps`` and ``soil-dem import lammps``: a virtual test as a LAMMPS deck,
and a LAMMPS dump of it measured as soil_dem measures its own heaps.

    soil-dem export lammps --test cylinder --config runs/calibration/calibrated.toml --out deck
    cd deck && mpirun -np 2 lmp -in in.cylinder          # writes final.dump
    soil-dem import lammps --dump deck/final.dump        # angle of repose, heap height

``--test collapse`` is the column collapse of the LAMMPS cross-check, ``--test cylinder`` the
lifting-cylinder angle-of-repose test (``soil-dem repose``'s configuration: same --preset,
--fidelity, --config and --set keys).  ``--run`` runs the deck right away (``--ranks``) and
measures it.  The deck's conversions are comments in ``model.lmp``; ``export.json`` lists
the coefficients of every type pair.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from soil_dem.io_utils import atomic_write_json

from .common import help_formatter, seed_number

__all__ = ["add_command", "run_export", "run_import"]


def add_command(subparsers) -> None:
    from soil_dem.lammps.coefficients import DAMPING_CHOICES, ExportOptions

    from .lammps_decks import TESTS
    defaults = ExportOptions()
    export = subparsers.add_parser("export", help="write a virtual test as a deck of another engine (LAMMPS)",
                                   description=__doc__, formatter_class=help_formatter())
    engines = export.add_subparsers(dest="engine", required=True, metavar="ENGINE")
    p = engines.add_parser("lammps", help="LAMMPS 2025 deck (pair_style granular): data file, model, test script",
                           description=__doc__, formatter_class=help_formatter())
    p.add_argument("--test", choices=TESTS, required=True, help="which virtual test")
    p.add_argument("--preset", default="saline-soil", help="material preset (default saline-soil)")
    p.add_argument("--fidelity", choices=("quick", "paper", "converged"), default="quick",
                   help="cylinder: quick, paper or converged charge (collapse: quick only)")
    p.add_argument("--config", dest="config_file", metavar="FILE.toml",
                   help="TOML of configuration values, e.g. calibrated.toml (applied before --set)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a configuration value, e.g. soil-soil.surface_energy_j_m2=0.1 (repeatable)")
    p.add_argument("--seed", type=seed_number, default=1, help="seed of the packing (>= 0)")
    p.add_argument("--out", default=None, help="deck folder (required unless --print-config)")
    p.add_argument("--reference-speed-m-s", type=float, default=defaults.reference_speed_m_s,
                   help="impact speed at which the viscoelastic dashpot of JKR pairs gives the restitution, "
                        "and the rolling stiffness is matched (default: simulation.viscoelastic_reference_speed_m_s, "
                        f"{defaults.viscoelastic_reference_speed_m_s:g}, the speed soil_dem's 'lammps' law uses)")
    p.add_argument("--damping", choices=DAMPING_CHOICES, default=defaults.damping,
                   help="auto: coeff_restitution wherever LAMMPS allows it (not with JKR); viscoelastic: "
                        "one dashpot model for every pair")
    p.add_argument("--run", action="store_true", help="run the deck with LAMMPS and measure its dump")
    p.add_argument("--ranks", type=int, default=1, help="MPI ranks of --run (default 1)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=run_export)

    back = subparsers.add_parser("import", help="read another engine's result back (a LAMMPS dump) and measure it",
                                 description=__doc__, formatter_class=help_formatter())
    engines = back.add_subparsers(dest="engine", required=True, metavar="ENGINE")
    q = engines.add_parser("lammps", help="measure the heap of a LAMMPS dump of an exported test")
    q.add_argument("--dump", required=True, help="the dump (final.dump of an exported deck)")
    q.add_argument("--deck", default=None, help="the deck folder (default: the dump's folder)")
    q.add_argument("--out", default=None, help="write result.json here")
    q.set_defaults(func=run_import)


def run_export(args) -> int:
    from soil_dem.lammps.coefficients import ExportOptions

    from . import lammps_decks, repose
    from .campaign import check_output_folder
    if args.test == "collapse":
        config = lammps_decks.collapse_config(args.preset, args.overrides, args.seed, args.config_file, args.fidelity)
        setup, _ = lammps_decks.parse_collapse(config)
    else:
        config = repose.default_config(args.fidelity, args.preset, args.overrides, args.seed, args.config_file)
        setup, _ = repose.parse(config)
    if args.print_config:
        print(json.dumps(config, indent=2))
        return 0
    if args.out is None:
        raise ValueError("--out is required (the deck folder)")
    if args.ranks < 1:
        raise ValueError(f"--ranks = {args.ranks} must be >= 1")
    check_output_folder(args.out)
    options = ExportOptions(reference_speed_m_s=args.reference_speed_m_s, damping=args.damping,
                            rolling_damping_ratio=setup.simulation.rolling_damping_ratio)
    exported = lammps_decks.export_test(args.test, config, args.out, options)
    for warning in exported.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    script = f"in.{args.test}"
    types = exported.model.types.types
    print(f"wrote {args.out}: {script}, model.lmp, packing.data ({len(types)} atom types); run it with: "
          f"cd {args.out} && mpirun -np 2 lmp -in {script}; then: soil-dem import lammps --dump "
          f"{Path(args.out) / 'final.dump'}")
    if not args.run:
        return 0
    from soil_dem.lammps.runner import run_script
    done = run_script(args.out, script, ranks=args.ranks)
    print(f"LAMMPS: {done.steps} steps on {done.ranks} rank(s) in {done.wall_s:.1f} s (log {done.log})")
    return _report(lammps_decks.measure_dump(Path(args.out) / "final.dump", args.out), Path(args.out))


def run_import(args) -> int:
    from .lammps_decks import measure_dump
    out = Path(args.out) if args.out is not None else None
    if out is not None:
        from .campaign import check_output_folder
        check_output_folder(out)
    return _report(measure_dump(args.dump, args.deck), out)


def _report(result: dict, out: Path | None) -> int:
    if out is not None:
        atomic_write_json(out / "result.json", result)
    angle = result.get("angle_of_repose_deg")
    height = result.get("heap_height_m")
    line = (f"{result['test']}: status {result['status']}, angle of repose "
            f"{'none' if angle is None else f'{angle:.2f} deg'}, heap height "
            f"{'-' if height is None else f'{height * 1e3:.1f} mm'}")
    if result.get("r95_m") is not None:
        line += f", R95 {result['r95_m'] * 1e3:.1f} mm"
    print(line + (f"  -> {out / 'result.json'}" if out is not None else ""))
    return 0
