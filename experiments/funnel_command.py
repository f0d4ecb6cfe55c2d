"""``soil-dem funnel``: run the virtual funnel angle-of-repose test."""
from __future__ import annotations

from .common import add_test_arguments, command_config


def add_command(subparsers) -> None:
    p = subparsers.add_parser("funnel", help="virtual funnel angle-of-repose test",
                              description="Pour soil from a funnel onto a plate and measure "
                                          "the angle of repose of the heap.")
    add_test_arguments(p, fidelity_help="quick: 2,500 particles, a 60/20 mm funnel; paper: 20,000, "
                                        "120/30 mm",
                       set_example="soil-soil.restitution=0.3 or funnel.outlet_diameter_m=0.025",
                       record_help="write a rerun .rrd recording to this file")
    p.set_defaults(func=run)


def run(args) -> int:
    from . import funnel
    config = command_config(args, funnel)
    if config is None:
        return 0
    result = funnel.run_funnel(config, out_dir=args.out, record=args.record, progress=not args.quiet)
    angle = result["angle_of_repose_deg"]
    shown = f"{angle:.2f} deg (sd {result['angle_sd_deg']:.2f})" if angle is not None else "none"
    print(f"angle of repose: {shown}  status: {result['status']}  ended by: {result['ended_by']}  "
          f"particles: {result['particles']} (lost {result['particles_lost']}, in funnel "
          f"{result['particles_in_funnel']})  simulated {result['simulated_s']:.2f} s in "
          f"{result['wall_s']:.0f} s  -> {args.out}/result.json")
    return 0
