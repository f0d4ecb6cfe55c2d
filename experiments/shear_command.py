"""``soil-dem shear``: run the virtual direct-shear test and fit Mohr-Coulomb."""
from __future__ import annotations

import sys

from .common import add_test_arguments, command_config


def add_command(subparsers) -> None:
    p = subparsers.add_parser(
        "shear", help="virtual direct-shear test (Mohr-Coulomb c and phi)",
        description="Fill a split cylindrical shear box, consolidate it under a servo-controlled "
                    "platen to each vertical stress, shear it quasi-statically and fit "
                    "Mohr-Coulomb c and phi to the peak strengths; compared with the lab points "
                    "(the paper's Table 1).")
    add_test_arguments(p, fidelity_help="quick: a 40 mm x 16 mm box, 4 mm of shear; paper: the ZJ "
                                        "61.8 mm x 20 mm box, 6 mm",
                       set_example="soil.shear_modulus_pa=3.76e7, shear.max_displacement_m=0.004 "
                                   "or bonds.enabled=true (a bonded specimen)",
                       record_help="rerun recordings, one per stress: FILE_<stress>kpa.rrd")
    p.add_argument("--stresses", metavar="KPA,KPA,...",
                   help="vertical stresses in kPa (default 100,200,300,400)")
    p.add_argument("--workers", type=int, default=1,
                   help="run the stresses in this many parallel processes (default 1)")
    p.set_defaults(func=run)


def parse_stresses(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"--stresses {text!r}: expected comma-separated numbers in kPa") from None
    if not values:
        raise ValueError("--stresses: give at least one stress")
    return values


def extra_overrides(args) -> list[str]:
    extra = []
    if args.stresses:
        extra.append(f"consolidation.stresses_kpa={parse_stresses(args.stresses)!r}")
    return extra


def run(args) -> int:
    from . import shear
    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: must be >= 1")
    config = command_config(args, shear, extra_overrides(args))
    if config is None:
        return 0
    result = shear.run_shear(config, out_dir=args.out, record=args.record, progress=not args.quiet,
                       workers=args.workers)
    for warning in result["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    for s in result["stresses"]:
        print(f"{s['target_normal_stress_kpa']:7.1f} kPa: measured normal {s['normal_stress_kpa']:7.1f} "
              f"kPa  peak shear {s['peak_shear_kpa']:7.2f} kPa at {s['peak_displacement_mm']:.2f} mm"
              f"  I = {s['inertial_number']:.1e}  overlap mean {100 * s['overlap_ratio']['mean']:.1f} %")
    if result["cohesion_kpa"] is not None:
        text = (f"Mohr-Coulomb: c = {result['cohesion_kpa']:.2f} kPa, phi = "
                f"{result['friction_angle_deg']:.2f} deg")
        if result["lab"]:
            lab = result["lab"]["mohr_coulomb"]
            text += f"  (lab: c = {lab['cohesion_kpa']:.2f} kPa, phi = {lab['friction_angle_deg']:.2f} deg)"
    else:
        text = "Mohr-Coulomb: needs at least two distinct stresses"
    print(f"{text}  {result['wall_s']:.0f} s  -> {args.out}/result.json")
    return 0
