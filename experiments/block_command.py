"""``soil-dem block``: unconfined compression or direct tension of a bonded soil block."""
from __future__ import annotations

import sys

from .common import add_test_arguments, command_config


def add_command(subparsers) -> None:
    p = subparsers.add_parser(
        "block", help="bonded compacted-layer block: unconfined compression or tension strength",
        description="Pack a cylinder of grains, bond them with parallel bonds ([bonds]: the "
                    "paper's compacted-layer parameters by default) and load it in unconfined "
                    "compression between platens or in direct tension between glued grips; "
                    "reports the strength, modulus and the crack pattern (broken bonds).")
    add_test_arguments(p, fidelity_help="quick: a 20 mm x 40 mm cylinder; paper: the standard "
                                        "39.1 mm x 80 mm one",
                       set_example="bonds.critical_normal_stress_pa=3.1e4 or loading.max_strain=0.05",
                       record_help="rerun recording of the loading (.rrd)")
    p.add_argument("--mode", choices=("compression", "tension"),
                   help="loading mode (default: loading.mode, compression)")
    p.set_defaults(func=run)


def run(args) -> int:
    from . import block
    config = command_config(args, block, [f"loading.mode={args.mode}"] if args.mode else [])
    if config is None:
        return 0
    result = block.run_block(config, out_dir=args.out, record=args.record, progress=not args.quiet)
    for warning in result["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    b = result["bonds"]
    modulus = result["modulus_pa"]
    print(f"{result['mode']} ({result['ends']}): strength {result['strength_kpa']:.3g} kPa "
          f"({result['status']}, peak at strain {result['strain_at_peak']:.4f} of "
          f"{result['max_strain']:.3g}), modulus "
          f"{modulus / 1e6 if modulus else float('nan'):.3g} MPa; bonds {b['formed']} formed, "
          f"{b['broken_tension']} broken in tension, {b['broken_shear']} in shear; "
          f"{result['wall_s']:.0f} s  -> {args.out}/result.json")
    return 0
