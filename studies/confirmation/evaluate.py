"""The confirmation of the main job's verdict, measured on the synthetic funnel.

Runs the pipeline (``calibrate_pipeline``) on the synthetic funnel, its quick fidelity low by
2.5 deg plus an offset that changes by 8 deg over the box, at a given noise, for every seed
and every ``--confirm`` value (0: no confirmation), and appends one JSON line per run to
``OUT/results.jsonl`` (the verdict, the noise-free reference response at the verdict's point,
its seeds, rounds and simulations); a finished (seed, confirm, plan) is not run again.
``--plan ucl80`` plans the seeds with the pooled sd's one-sided 80 % upper confidence bound
instead of the pooled sd itself.  Then prints the summary by confirm value.

    python studies/confirmation/evaluate.py --out OUT --seeds 1-20 --confirm 12,0 --noise 3
"""
import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import scipy.stats as st

import soil_dem.experiments.pipeline as pipeline
from soil_dem.experiments.synthetic import SYNTHETIC_BOX, synthetic_angle

FACTORS = ("synthetic.restitution=0.12:0.40,synthetic.static_friction=0.05:0.25,"
           "synthetic.rolling_friction=0.10:0.30,synthetic.surface_energy_j_m2=1e-3:0.3:log")
TOLERANCE = 0.5


def truth(point: dict) -> float:
    names = list(SYNTHETIC_BOX)
    x = np.array([point[f"synthetic.{n}"] for n in names])
    lo, hi = np.array([SYNTHETIC_BOX[n][0] for n in names]), np.array([SYNTHETIC_BOX[n][1] for n in names])
    return float(synthetic_angle((x - lo) / (hi - lo))[0])


def upper_bound_plan(plain):
    def plan(job, rounds, rnd, most):
        out = plain(job, rounds, rnd, most)
        have = len(rnd["reference"]["seeds"])
        name = job.targets[0].name
        dof = sum(max(0, sum(v is not None for v in r["reference"]["responses"][name]["values"]) - 1) for r in rounds)
        if out["pooled_sd"][name] is None or dof == 0:
            return out
        upper = out["pooled_sd"][name] * math.sqrt(dof / st.chi2.ppf(0.2, dof))
        need = -(-math.ceil((upper / TOLERANCE) ** 2 - 1e-9) // job.workers) * job.workers
        seeds = max(have, min(need, most))
        return dict(out, seeds=seeds, needed=need, added=seeds - have)
    return plan


def seeds_of(text: str) -> list:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", default="1-20")
    ap.add_argument("--confirm", default="12,0", help="--confirm-seeds values, comma-separated")
    ap.add_argument("--noise", type=float, default=3.0, help="synthetic.noise (3: seed sd 1.5 deg)")
    ap.add_argument("--rounds", type=int, default=4, help="most reference rounds (the rows of README: 4 but where said)")
    ap.add_argument("--plan", choices=("pooled", "ucl80"), default="pooled")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = {(r["seed"], r["confirm"], r["plan"]) for r in map(json.loads, results.read_text().splitlines())} \
        if results.exists() else set()
    if args.plan == "ucl80":
        pipeline.confirmation_seeds = upper_bound_plan(pipeline.confirmation_seeds)
    for seed in seeds_of(args.seeds):
        for confirm in map(int, args.confirm.split(",")):
            if (seed, confirm, args.plan) in done:
                continue
            start = time.perf_counter()
            r = pipeline.calibrate_pipeline(
                preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6, tolerance=TOLERANCE,
                out=out / f"{args.plan}-c{confirm}-s{seed}", seed=seed, workers=1, progress=False,
                confirm_seeds=confirm, reference_rounds=args.rounds,
                overrides=["synthetic.plug=true", "synthetic.quick_offset_deg=2.5",
                           "synthetic.quick_offset_spread_deg=8.0", f"synthetic.noise={args.noise}"])
            v = r["verification"]["reference"]["responses"]["synthetic_angle_deg"]
            row = {"seed": seed, "confirm": confirm, "plan": args.plan, "noise": args.noise,
                   "calibrated": r["calibrated"], "truth": truth(r["verification"]["point"]), "mean": v["mean"],
                   "n": v["valid"], "se": v["se"], "rounds": len(r["rounds"]), "ref_runs": r["simulations"]["reference"],
                   "quick": r["simulations"]["quick_total"], "wall_s": time.perf_counter() - start,
                   "lines_left": sum("line is left" in rnd.get("how", "") for rnd in r["rounds"])}
            with results.open("a") as f:
                f.write(json.dumps(row) + "\n")
    summary(results)


def summary(results: Path) -> None:
    rows = [json.loads(line) for line in results.read_text().splitlines()]
    for key in sorted({(r["plan"], r["noise"], r["confirm"]) for r in rows}):
        group = [r for r in rows if (r["plan"], r["noise"], r["confirm"]) == key]
        claims = [r for r in group if r["calibrated"]]
        true = sum(abs(r["truth"] - 36.6) <= TOLERANCE for r in claims)
        miss = np.mean([abs(r["truth"] - 36.6) for r in claims]) if claims else math.nan
        print(f"plan {key[0]}, noise {key[1]:g}, confirm {key[2]}: {len(claims)} of {len(group)} calibrated, {true} of "
              f"{len(claims)} truly within {TOLERANCE}, mean true miss of the claims {miss:.2f} deg, "
              f"{np.mean([r['ref_runs'] for r in group]):.1f} reference and {np.mean([r['quick'] for r in group]):.1f} "
              "quick runs on average")


if __name__ == "__main__":
    main()
