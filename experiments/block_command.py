"""``soil-dem block``: unconfined compression or direct tension of a bonded soil block."""
from __future__ import annotations

import json
import sys


def add_command(subparsers) -> None:
    p = subparsers.add_parser(
        "block", help="bonded compacted-layer block: unconfined compression or tension strength",
        description="Pack a cylinder of grains, bond them with parallel bonds ([bonds]: the "
                    "paper's compacted-layer parameters by default) and load it in unconfined "
                    "compression between platens or in direct tension between glued grips; "
                    "reports the strength, modulus and the crack pattern (broken bonds).")
    p.add_argument("--preset", default="saline-soil", help="material preset (default saline-soil)")
    p.add_argument("--fidelity", choices=("quick", "paper"), default="quick",
                   help="quick: a 20 mm x 40 mm cylinder; paper: the standard 39.1 mm x 80 mm one")
    p.add_argument("--mode", choices=("compression", "tension"),
                   help="loading mode (default: loading.mode, compression)")
    p.add_argument("--config", dest="config_file", metavar="FILE.toml",
                   help="a TOML file of configuration values (same keys as --print-config)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any configuration value, e.g. bonds.critical_normal_stress_pa=3.1e4 "
                        "or loading.max_strain=0.05 (repeatable)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--record", help="rerun recording of the loading (.rrd)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    from .block import default_config, parse, run_block
    extra = list(args.overrides) + ([f"loading.mode={args.mode}"] if args.mode else [])
    config = default_config(args.fidelity, args.preset, extra, args.seed, args.config_file)
    parse(config)  # refuse bad input before anything runs
    if args.print_config:
        print(json.dumps(config, indent=2))
        return 0
    result = run_block(config, out_dir=args.out, record=args.record, progress=not args.quiet)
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
