"""``soil-dem calibrate``: calibrate contact parameters against measured responses."""
from __future__ import annotations

from .common import help_formatter, seed_number
from .pipeline import (
    CONVERGED_ROUNDS,
    MOST_CONFIRM_SEEDS,
    MOST_REFERENCE_SEEDS,
    REFERENCE_ROUNDS,
    REFERENCE_SEEDS,
    TIME_BUDGET_MIN,
)


def add_command(subparsers) -> None:
    from .calibrate import DESIGNS, PAPER_FACTORS
    from .pipeline import DEFAULT_FACTORS, SCREEN_MARGIN_DEG, SEARCH_BUDGET
    from .virtual_test import responses
    known = ", ".join(f"{n} ({t} test)" for n, t in responses().items() if not t.startswith("synthetic"))
    p = subparsers.add_parser(
        "calibrate", help="calibrate contact parameters against a measured response",
        formatter_class=help_formatter(),
        description="Calibrate the soil-soil contact parameters so that a virtual test reproduces the "
                    "measured response.  --strategy pipeline (the default, the main job): screen the "
                    "factor box at the quick fidelity, search it with a Gaussian-process surrogate, "
                    "then correct for and verify at the reference fidelity with fresh seeds; writes "
                    "report.md, optimum.json, calibrated.toml and plots.  --strategy ccd: the paper's "
                    "central composite design, response surface, ANOVA and optimisation.  --strategy "
                    "bayes: the sequential Gaussian-process search alone, at one fidelity.  Every "
                    "campaign resumes when run again with the same settings.")
    p.add_argument("--out", required=True, help="campaign folder (resumed if it holds the same campaign)")
    p.add_argument("--strategy", choices=("pipeline", "ccd", "bayes"), default="pipeline",
                   help="pipeline: screen, search, reference verification; ccd: designed experiment + "
                        "response surface; bayes: sequential search at one fidelity")
    p.add_argument("--preset", default="saline-soil", help="material preset")
    p.add_argument("--factors", default=None, metavar="KEY=LOW:HIGH[:log],...",
                   help=f"factors and their ranges (default: pipeline {DEFAULT_FACTORS}; ccd and bayes the "
                        f"paper's Table 4 box {PAPER_FACTORS}); for the ccd LOW/HIGH are the design's extreme "
                        "levels")
    p.add_argument("--response", default="angle_of_repose_deg", help=f"the measured response; known: {known}")
    p.add_argument("--target", type=float, default=36.6, help="measured value of --response")
    p.add_argument("--tolerance", type=float, default=0.45, help="accepted deviation from --target")
    p.add_argument("--responses", default=None, metavar="NAME=TARGET:TOL[:WEIGHT],...",
                   help="several responses at once (pipeline, bayes), e.g. angle_of_repose_deg=36.6:0.45,"
                        "bulk_density_kg_m3=1622.5:20; replaces --response/--target/--tolerance")
    p.add_argument("--fidelity", choices=("quick", "paper"), default="quick",
                   help="fidelity of the search (and of every ccd/bayes run)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="configuration override for every run, or TEST:KEY=VALUE for one test (repeatable)")
    p.add_argument("--seed", type=seed_number, default=1, help="first seed (see the strategy's documentation)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="dask.distributed scheduler address (runs on a cluster)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    g = p.add_argument_group("pipeline strategy")
    g.add_argument("--reference-fidelity", choices=("quick", "paper"), default="paper",
                   help="fidelity of the correction and the final verification")
    g.add_argument("--screen-points", type=int, default=None, help="screen runs (default 2 x factors + 2)")
    g.add_argument("--screen-margin", type=float, default=SCREEN_MARGIN_DEG,
                   help="how far beyond the screened range a target may lie (the quick fidelity's bias)")
    g.add_argument("--reference-seeds", type=int, default=None,
                   help=f"seeds of each reference round (default {REFERENCE_SEEDS}, rounded up to a whole number "
                        f"of rounds of the workers, at most {MOST_REFERENCE_SEEDS}: 4 on 2 workers)")
    g.add_argument("--reference-rounds", type=int, default=REFERENCE_ROUNDS,
                   help=f"most reference rounds (default {REFERENCE_ROUNDS}: the quick optimum, a one-factor step "
                        "from it, then steps along that line steered by the reference means; a line that cannot "
                        "reach the target is left for another)")
    g.add_argument("--confirm-seeds", type=int, default=MOST_CONFIRM_SEEDS,
                   help=f"most seeds of the round that gives the verdict (default {MOST_CONFIRM_SEEDS}): a round "
                        "within tolerance, or the closest when none is, first gets enough fresh seeds for a "
                        "standard error of the mean at most the tolerance (0: no confirmation)")
    g.add_argument("--converged-fidelity", choices=("converged",), default="converged",
                   help="fidelity of the check after the reference verdict (converged: the charge the size "
                        "study found converged)")
    g.add_argument("--converged-rounds", type=int, default=CONVERGED_ROUNDS,
                   help=f"most rounds on the converged heap after a reference verdict (default {CONVERGED_ROUNDS}: "
                        "the verified point, then a step along the verdict's line; 0: no converged check)")
    g.add_argument("--converged-seeds", type=int, default=None,
                   help="seeds of each converged round (default: the workers, at least 2)")
    g.add_argument("--time-budget-min", type=float, default=TIME_BUDGET_MIN,
                   help=f"wall time of the job in minutes (default {TIME_BUDGET_MIN:g}; 0: none): a reference or "
                        "converged round (the first reference round excepted) or a confirmation that would end "
                        "beyond it is not started, at the runs' median wall time so far; the job stops and says "
                        "so, and the same command with a larger budget goes on without redoing a run")
    g = p.add_argument_group("ccd strategy")
    g.add_argument("--design", choices=DESIGNS, default="ccd",
                   help="ccd (rotatable), ccf (face-centred), bbd, factorial, pb")
    g.add_argument("--replicates", type=int, default=3, help="replicates of every design point")
    g.add_argument("--centre-points", type=int, default=3, help="centre points of the design")
    g = p.add_argument_group("bayes strategy (and the pipeline's search)")
    g.add_argument("--budget", type=int, default=None,
                   help=f"most simulations of the search, its verification included (default: pipeline "
                        f"{SEARCH_BUDGET}, bayes 15, per virtual test)")
    g.add_argument("--verification-seeds", type=int, default=3,
                   help="seeds of a verification (ccd, bayes)")
    g.add_argument("--initial", type=int, default=None, help="bayes: Latin-hypercube start points "
                                                            "(default: number of factors + 2)")
    g.add_argument("--initial-replicates", type=int, default=1,
                   help="bayes: extra seeds at the start point nearest the centre (noise estimate)")
    g.add_argument("--batch", type=int, default=None, help="bayes: points per batch (default: --workers)")
    g.add_argument("--acquisition", choices=("ei", "pwt"), default="ei",
                   help="bayes: ei = expected improvement of |response - target|; pwt = P(within tolerance)")
    g.add_argument("--verify-probability", type=float, default=0.5,
                   help="bayes: verify once P(verified mean within tolerance) reaches this")
    p.set_defaults(func=run)


# options that only some strategies read: (default, strategies)
_ONLY = {"responses": (None, ("pipeline", "bayes")), "budget": (None, ("pipeline", "bayes")),
         "initial": (None, ("bayes",)), "initial_replicates": (1, ("bayes",)), "batch": (None, ("bayes",)),
         "acquisition": ("ei", ("bayes",)), "verify_probability": (0.5, ("bayes",)),
         "design": ("ccd", ("ccd",)), "replicates": (3, ("ccd",)), "centre_points": (3, ("ccd",)),
         "reference_fidelity": ("paper", ("pipeline",)), "screen_points": (None, ("pipeline",)),
         "reference_seeds": (None, ("pipeline",)),
         "reference_rounds": (REFERENCE_ROUNDS, ("pipeline",)), "confirm_seeds": (MOST_CONFIRM_SEEDS, ("pipeline",)),
         "converged_fidelity": ("converged", ("pipeline",)), "converged_rounds": (CONVERGED_ROUNDS, ("pipeline",)),
         "converged_seeds": (None, ("pipeline",)), "time_budget_min": (TIME_BUDGET_MIN, ("pipeline",))}


def run(args) -> int:
    for key, (default, strategies) in _ONLY.items():
        value = getattr(args, key, default)
        if args.strategy not in strategies and value != default:
            raise ValueError(f"--{key.replace('_', '-')} is an option of --strategy {' or '.join(strategies)}")
    if args.strategy == "pipeline":
        return _run_pipeline(args)
    if args.strategy == "bayes":
        return _run_bayes(args)
    from .calibrate import PAPER_FACTORS, calibrate
    report = calibrate(preset=args.preset, design=args.design, factors=args.factors or PAPER_FACTORS,
                       response=args.response, target=args.target, tolerance=args.tolerance,
                       replicates=args.replicates, fidelity=args.fidelity, workers=args.workers,
                       out=args.out, seed=args.seed, scheduler=args.scheduler,
                       overrides=args.overrides, verification_seeds=args.verification_seeds,
                       n_centre=args.centre_points, progress=not args.quiet)
    print(report["message"])
    if report.get("verification"):
        v = report["verification"]
        print(f"verification: mean {v['mean']} sd {v['sd']} over {v['valid']}/{v['runs']} runs")
    print(f"report: {args.out}/report.md")
    return 0


def _run_pipeline(args) -> int:
    from .pipeline import DEFAULT_FACTORS, calibrate_pipeline
    report = calibrate_pipeline(
        preset=args.preset, factors=args.factors or DEFAULT_FACTORS, response=args.response, target=args.target,
        tolerance=args.tolerance, responses=args.responses, fidelity=args.fidelity,
        reference=args.reference_fidelity, converged=args.converged_fidelity, workers=args.workers, out=args.out, seed=args.seed,
        scheduler=args.scheduler, overrides=args.overrides, screen_points=args.screen_points,
        search_budget=args.budget,
        reference_seeds=args.reference_seeds, reference_rounds=args.reference_rounds,
        confirm_seeds=args.confirm_seeds, converged_rounds=args.converged_rounds,
        converged_seeds=args.converged_seeds, screen_margin=args.screen_margin,
        time_budget_min=args.time_budget_min, progress=not args.quiet)
    print(report["message"])
    cs = report.get("consistent_set")
    if cs and cs.get("n_hits"):
        print("consistent set: " + ", ".join(f"{n} {lo:.4g}..{hi:.4g}" for n, (lo, hi) in cs["ranges"].items()))
    sims = report["simulations"]
    print(f"simulations: {sims['total']} ({sims['quick_total']} quick, {sims['reference']} reference, "
          f"{sims['converged']} converged); "
          f"{report['wall_s'] / 60:.1f} min; report: {args.out}/report.md")
    return 0


def _run_bayes(args) -> int:
    from .bayes import bayes_calibrate
    from .calibrate import PAPER_FACTORS
    report = bayes_calibrate(preset=args.preset, factors=args.factors or PAPER_FACTORS, response=args.response,
                             target=args.target, tolerance=args.tolerance, responses=args.responses,
                             fidelity=args.fidelity, workers=args.workers, out=args.out, seed=args.seed,
                             scheduler=args.scheduler, overrides=args.overrides,
                             verification_seeds=args.verification_seeds, budget=args.budget,
                             initial=args.initial, initial_replicates=args.initial_replicates,
                             batch=args.batch, acquisition=args.acquisition,
                             verify_probability=args.verify_probability, progress=not args.quiet)
    print(report["message"])
    cs = report.get("consistent_set")
    if cs:
        print(f"consistent set: {100 * cs['fraction_of_box']:.3g}% of the box; " + ", ".join(
            f"{n} {lo:.4g}..{hi:.4g}" for n, (lo, hi) in cs["ranges"].items()))
    print(f"runs: {report['runs']} of {report['budget']}; report: {args.out}/report.md")
    return 0
