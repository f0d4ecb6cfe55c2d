"""The f32 check of issue 12: one table from the same ``soil-dem repose-study convergence`` run
in f64 and in f32 (``--set simulation.precision=f32``), group by group.

    python tools/precision_report.py --f64 studies/convergence-whole-cylinder studies/precision/f64-cylinder-seeds-4-6 \
        studies/precision/f64-funnel --f32 studies/precision/f32-cylinder studies/precision/f32-funnel --out studies/precision
"""
import argparse
import sys

from soil_dem.experiments.repose_study import precision_report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--f64", nargs="+", required=True, help="study folders run in f64")
    parser.add_argument("--f32", nargs="+", required=True, help="the same studies run in f32")
    parser.add_argument("--out", required=True, help="writes precision.md here")
    args = parser.parse_args(argv)
    precision_report(args.f64, args.f32, args.out)
    print(open(f"{args.out}/precision.md").read())
    return 0


if __name__ == "__main__":
    sys.exit(main())
