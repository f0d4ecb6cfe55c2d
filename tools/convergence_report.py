"""One convergence table + plot from several ``soil-dem repose-study convergence`` folders.

    python tools/convergence_report.py studies/convergence-cylinder studies/convergence-cylinder-whole --out studies
"""
import argparse
import sys

from soil_dem.experiments.repose_study import convergence_report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="study folders (each with a runs.csv)")
    parser.add_argument("--out", required=True, help="writes convergence.md and convergence.png here")
    args = parser.parse_args(argv)
    convergence_report(args.folders, args.out)
    print(open(f"{args.out}/convergence.md").read())
    return 0


if __name__ == "__main__":
    sys.exit(main())
