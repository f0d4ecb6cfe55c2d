"""The main job: calibrate contact parameters against measured responses in one command.

``soil-dem calibrate --out DIR`` (strategy ``pipeline``, the default) runs five stages, each a
resumable campaign in ``DIR``:

1. **Screen** (quick fidelity, ``DIR/runs.jsonl``, kind ``screen``): a Latin hypercube of the
   factor box (log10 axis for ``:log`` factors) plus the two corners expected to give the lowest
   and the highest angle.  It maps where the test gives a response (``heap``) and where it
   clogs, stands as a plug or runs flat, and the range of responses reachable.  If the target
   lies outside that range (widened by ``screen_margin`` for the quick fidelity's bias) the job
   stops and says so, with the range; otherwise the search box is the screened box with every
   log-scaled factor's upper bound cut to one half-decade beyond the highest value that still
   gave a response (where plugs take over), so the target stays bracketed.
2. **Search** (quick fidelity, ``DIR/search``): the sequential Bayesian calibration
   (:mod:`soil_dem.experiments.bayes`) inside the search box, learning from the screen runs as well,
   in batches that keep every worker busy, verified at the quick fidelity with fresh seeds.
3. **Correct and verify** (reference fidelity, kind ``reference`` / ``verification``): the
   reference fidelity at the quick optimum with ``reference_seeds`` seeds not used before
   (default :func:`default_reference_seeds`: 3, rounded up to fill every worker).  The
   quick-to-reference offset is estimated there as an additive correction,
   ``offset = mean(reference) - mean(quick)``, with its standard error from both sets of seeds.
   If the reference mean is within tolerance, that is the verification.  Otherwise the next
   rounds move one factor (:func:`line_step`): the offset changes over the box (measured on
   the saline soil: +4.8 deg at the quick optimum, -0.7 deg at a point far from it), so it is
   trusted only near where it was measured, on the one-factor lines through the first round's
   point.  The quick surrogate, shifted by the measured offset, predicts where each line meets
   the target, and the smallest such move is the second round (on the saline soil the surface
   energy or the restitution, by the run).  Later rounds (up to ``reference_rounds``,
   default :data:`REFERENCE_ROUNDS`) stay on that line, the surrogate shifted by an offset
   that is a straight line along it through every round so far, between the rounds that
   bracket the target once two do, at most one span of the rounds beyond them otherwise.  A line
   whose rounds' straight line (every seed, a slope resolved beyond 2 standard errors) meets the
   target outside the search box's range of its factor is left: the next step takes the best
   line through the round closest to the target, chosen like the second round's (the offset
   measured there), among the factors that have had no line.  Each round has
   fresh seeds.  A round within tolerance is confirmed before it counts: fresh seeds are added
   until its mean's standard error is at most the tolerance at the seeds' sd pooled over the
   rounds (:func:`confirmation_seeds`, at most ``confirm_seeds``); if the confirmed mean is still
   within tolerance that is the verification, else the rounds go on.  With no round within
   tolerance, the closest one is confirmed the same way if its mean lies within the tolerance
   plus 2 standard errors (at the pooled sd) of the target (a near miss may be noise; a clear
   one is a verdict).
4. **Converged check** (converged fidelity, kind ``converged``, :func:`_converged_check`): the
   reference fidelity (5,000 grains on the saline soil) reads below a converged heap (README:
   size convergence), so the point it verified is run on the converged heap with
   ``converged_seeds`` fresh seeds (default the workers, at least 2); if they miss, up to
   ``converged_rounds`` (default :data:`CONVERGED_ROUNDS`) rounds step along the reference
   verdict's line, at the slope the reference runs measured and the level the converged runs
   give (:func:`converged_step`), or, with no such line, as the reference rounds step
   (:func:`line_step`).  The job is calibrated only on a converged round within tolerance
   (``--converged-rounds 0``: on the reference verdict, as before).
5. **Report**: ``report.md``, ``optimum.json`` (the verified parameters, quick and reference
   means and sds, the offset, the consistent set as ranges and ``consistent_set.png``, factor
   effects, the screen map ``screen.png``, simulations and wall time) and ``calibrated.toml``
   (``best-unverified.toml`` when the reference fidelity did not verify the point),
   the preset with the calibrated values, which ``soil-dem repose --config`` and
   ``soil_dem.material_set(soil_dem.load_toml(...))`` load.

Time budget (``time_budget_min``, default :data:`TIME_BUDGET_MIN` min; 0: none): the screen
and the search have fixed sizes; before each later reference round, confirmation and converged
round the job predicts when it would end (:func:`_fits`: the time used so far, from the runs'
own wall times, plus its runs at the median wall time of the runs of that fidelity, in whole
rounds of the workers) and does not start one that would end beyond the budget; the first
reference round always runs (without it the job has no reading at the reference fidelity).  The
job then stops, NOT calibrated, and says what did not fit; only where the job stops depends on
timing, never which rounds it takes, so the same command with a larger budget goes on along the
same path without redoing a run.

Seeds: screen point i uses ``seed + i``; the search uses :mod:`soil_dem.experiments.bayes`'s seeds from
``seed + 100``; reference round r seed j uses ``seed + 2000 + 100 r + j``; converged round r seed j
``seed + 3000 + 100 r + j``.
"""
from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.io_utils import atomic_write_json, atomic_write_text

from .bayes import ResponseTarget, bayes_calibrate, parse_responses
from .calibrate import FactorRange, check_target, check_workers, parse_factors
from .campaign import (
    TEST_KEY,
    CampaignFolder,
    PlannedRun,
    check_output_folder,
    execute,
    number,
    plan_tests,
    test_worker,
)
from .plotting import figure, save_png

DEFAULT_FACTORS = ("soil-soil.restitution=0.12:0.40,soil-soil.static_friction=0.05:0.25,"
                   "soil-soil.rolling_friction=0.10:0.30,soil-soil.surface_energy_j_m2=1e-4:1:log")
SCREEN_MARGIN_DEG = 5.0  # how far below the reference the quick fidelity is taken to read (README: size convergence
# measured 1.6 and 3.9 deg without and near-target cohesion, but 12.1 deg at Bo 0.3)
SEARCH_BUDGET = 12  # quick simulations of the search per virtual test, its quick verification included
REFERENCE_ROUNDS = 6  # most reference rounds: the quick optimum, then steps along one-factor lines (6 against
# 4 on the synthetic funnel at the saline soil's scatter: 15 against 12 of 20 calibrated, 11 of 15 against 9 of 12
# truly within tolerance, 18.2 against 15.7 reference runs a job; studies/confirmation/)
REFERENCE_SEEDS = 3  # fewest seeds of a reference round
MOST_REFERENCE_SEEDS = 6  # a round's seeds are filled up to the workers, but not beyond this
MOST_CONFIRM_SEEDS = 12  # most seeds of the round that gives the verdict once it is confirmed
CONVERGED_ROUNDS = 2  # most rounds on the converged heap after a reference verdict: its check and one step
TIME_BUDGET_MIN = 30.0  # the default job's wall time (min): a round that would end beyond it is not started
UNSEEN_COST_FACTOR = 4.0  # a fidelity's first round: a run taken to cost this many runs of the fidelity before it
# (a whole run at twice the charge costs 2.6-3.9 times as much: studies/convergence.md, studies/parallel-lanes/)
LINE_POINTS = 401  # grid of a one-factor line of the line step (unit resolution 1 / 400)
LOG_MARGIN_DECADES = 0.5  # a log factor's search bound: this far beyond the last response seen
STAGES = ("screen", "search", "reference", "converged", "report")


@dataclass(frozen=True)
class _Rung:
    """A fidelity the verification rounds run at: which plan, run ids, seeds, kinds, progress label."""

    plan: str  # the _Job attribute holding the rung's test plan
    prefix: str  # run id prefix: {prefix}{round}s{seed index}
    seed_base: int  # round r seed j uses seed + seed_base + 100 r + j
    first_kind: str  # the first round's run kind
    kind: str  # later rounds' run kind
    stage: int  # the stage number in the progress lines


REFERENCE = _Rung("reference_plan", "ref", 2000, "reference", "verification", 3)
CONVERGED = _Rung("converged_plan", "conv", 3000, "converged", "converged", 4)


@dataclass
class _Job:
    specs: list
    targets: list
    plan: dict  # quick fidelity
    reference_plan: dict
    box: object
    seed: int
    workers: int
    scheduler: str | None
    progress: bool
    out: Path
    overrides: list
    converged_plan: dict = field(default_factory=dict)
    stages: int = 3  # stages with simulations (4 with the converged check)
    budget_s: float | None = None  # the time budget (None: none); :func:`time_used_s` counts against it
    started: float = field(default_factory=time.perf_counter)  # when this invocation started
    out_of_time: str | None = None  # why a round was not started (:func:`_fits`), once one was not

    def key_of(self, name: str) -> str:
        """The configuration key of the factor named ``name``."""
        return next(s.key for s in self.specs if s.name == name)

    def spec(self, key: str):
        """The factor range of the factor whose configuration key is ``key``."""
        return next(s for s in self.specs if s.key == key)


def calibrate_pipeline(*, preset: str = "saline-soil", factors: str = DEFAULT_FACTORS, response: str = "angle_of_repose_deg",
                       target: float = 36.6, tolerance: float = 0.45, responses=None, fidelity: str = "quick",
                       reference: str = "paper", converged: str = "converged", workers: int | None = None, out: str | Path = "calibration",
                       seed: int = 1, scheduler: str | None = None, overrides: list | None = None,
                       screen_points: int | None = None, search_budget: int | None = None,
                       reference_seeds: int | None = None, confirm_seeds: int = MOST_CONFIRM_SEEDS,
                       reference_rounds: int = REFERENCE_ROUNDS, converged_rounds: int = CONVERGED_ROUNDS,
                       converged_seeds: int | None = None, screen_margin: float = SCREEN_MARGIN_DEG,
                       time_budget_min: float = TIME_BUDGET_MIN, progress: bool = True) -> dict:
    """Screen, search, correct and verify (module docstring); returns the report dict.  The
    search budget counts simulations; by default :data:`SEARCH_BUDGET` for each virtual test
    the responses need (every point runs each of them).  ``time_budget_min`` (0: none) bounds
    the verification rounds (:func:`_fits`)."""
    from soil_dem.stats import Box
    start = time.perf_counter()
    if isinstance(responses, str):
        responses = parse_responses(responses)
    targets = list(responses) if responses else [ResponseTarget(response, float(target), float(tolerance))]
    for t in targets:
        check_target(t.target, t.tolerance, t.name if responses else "")
    workers = check_workers(workers)
    out = check_output_folder(out)
    if not (isinstance(screen_margin, (int, float)) and math.isfinite(screen_margin) and screen_margin >= 0):
        raise ValueError(f"--screen-margin {screen_margin!r}: must be a number >= 0")
    if not (isinstance(time_budget_min, (int, float)) and math.isfinite(time_budget_min) and time_budget_min >= 0):
        raise ValueError(f"--time-budget-min {time_budget_min!r}: must be a number of minutes >= 0 (0: no budget)")
    if fidelity == reference:
        raise ValueError(f"--reference-fidelity {reference} is the search fidelity; give another (e.g. paper)")
    if converged_rounds and converged in (fidelity, reference):
        raise ValueError(f"--converged-fidelity {converged} is the search or the reference fidelity; give another "
                         "(e.g. converged), or --converged-rounds 0 for no converged check")
    specs = parse_factors(factors)
    names = [t.name for t in targets]
    plan = plan_tests(names, specs, fidelity=fidelity, preset=preset, overrides=overrides, seed=seed)
    reference_plan = plan_tests(names, specs, fidelity=reference, preset=preset, overrides=overrides, seed=seed)
    converged_plan = plan_tests(names, specs, fidelity=converged, preset=preset, overrides=overrides, seed=seed)
    search_budget = SEARCH_BUDGET * len(plan) if search_budget is None else search_budget
    reference_seeds = default_reference_seeds(workers) if reference_seeds is None else reference_seeds
    converged_seeds = max(2, workers) if converged_seeds is None else converged_seeds
    for name, value, low in (("--reference-seeds", reference_seeds, 2), ("--budget", search_budget, 4),
                             ("--reference-rounds", reference_rounds, 1), ("--confirm-seeds", confirm_seeds, 0),
                             ("--converged-rounds", converged_rounds, 0), ("--converged-seeds", converged_seeds, 2)):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{name} {value!r}: must be an integer >= {low}")
    n_screen = screen_points if screen_points is not None else 2 * len(specs) + 2
    if n_screen < len(specs) + 2:
        raise ValueError(f"--screen-points {n_screen}: need at least {len(specs) + 2} for {len(specs)} factors")
    box = Box.from_bounds([(s.low, s.high) for s in specs], [s.name for s in specs], [s.log_scale for s in specs])
    job = _Job(specs, targets, plan, reference_plan, box, int(seed), workers, scheduler, progress, out,
               list(overrides or []), converged_plan, 4 if converged_rounds else 3,
               60.0 * time_budget_min if time_budget_min else None, start)
    identity = {"strategy": "pipeline", "factors": [s.__dict__ for s in specs], "responses": [t.as_dict() for t in targets],
                "seed": seed, "screen_points": n_screen, "search_budget": search_budget,
                "reference_seeds": reference_seeds, "converged_seeds": converged_seeds,
                "screen_margin": screen_margin,
                "configs": {n: b for n, (_, b, _) in plan.items()},
                "reference_configs": {n: b for n, (_, b, _) in reference_plan.items()},
                "converged_configs": {n: b for n, (_, b, _) in converged_plan.items()}}
    # the most rounds (reference and converged), confirmation seeds and the time budget are not part of the identity: they
    # change no run, so a campaign resumed with more reuses its runs and adds the next (the reuse check refuses a changed plan)
    with CampaignFolder(out, identity, {"preset": preset, "fidelity": fidelity, "reference_fidelity": reference,
                                        "converged_fidelity": converged, "reference_rounds": reference_rounds,
                                        "converged_rounds": converged_rounds,
                                        "confirm_seeds": confirm_seeds, "time_budget_min": time_budget_min}) as folder:
        extra = ["test", "test_status", *names]
        for test, _, _ in list(plan.values()) + list(reference_plan.values()) + list(converged_plan.values()):
            extra += [c for c in test.extra_columns if c not in extra]
        log = folder.run_log([s.key for s in specs], extra)
        report = {"strategy": "pipeline", "preset": preset, "fidelity": fidelity, "reference_fidelity": reference,
                  "converged_fidelity": converged if converged_rounds else None, "responses": [t.as_dict() for t in targets], "factors": [s.__dict__ for s in specs]}
        screen = _screen(job, log, n_screen, screen_margin)
        report["screen"] = screen
        if screen["stop"]:
            report.update(calibrated=False, message=screen["message"])
        else:
            _search_and_verify(job, log, screen, report, preset, fidelity, search_budget, reference_seeds,
                               reference_rounds, confirm_seeds)
            if converged_rounds:
                _converged_check(job, log, report, screen["search_box"], converged_rounds, converged_seeds)
        report["simulations"] = _simulation_counts(log, report)
        report["wall_s"] = time.perf_counter() - start
        report["time_budget"] = {"budget_min": time_budget_min or None, "used_min": time_used_s(job, log) / 60,
                                 "ran_out": job.out_of_time}
        _write_outputs(job, log, report, preset)
    return report


# ---- stage 1: screen -------------------------------------------------------------------------------

def screen_units(k: int, n: int, seed: int) -> np.ndarray:
    """The screen design on the unit cube: a Latin hypercube of ``n - 2`` points and the two
    corners expected to give the lowest angle (restitution high, everything else low) and the
    highest one without cohesion (restitution low, frictions high, cohesion low)."""
    from soil_dem.stats.gp import space_filling
    lhs = space_filling(k, n - 2, seed)
    low, high = np.zeros(k), np.ones(k)
    low[0], high[0] = 1.0, 0.0  # the first factor is restitution in the default box
    high[-1] = 0.0  # the last is the surface energy
    return np.vstack([lhs, low, high])


def _point(job: _Job, unit) -> dict:
    real = job.box.from_unit(np.clip(np.asarray(unit, float), 0, 1).reshape(1, -1))[0]
    return {s.key: float(v) for s, v in zip(job.specs, real)}


def _screen(job: _Job, log, n: int, margin: float) -> dict:
    unit = screen_units(len(job.specs), n, job.seed)
    runs = [PlannedRun(f"screen{i:02d}" + ("" if len(job.plan) == 1 else f"-{name}"), "screen", job.seed + i,
                    {**_point(job, u), TEST_KEY: name})
            for i, u in enumerate(unit) for name in job.plan]
    execute(runs, test_worker, (job.plan,), log, workers=job.workers, scheduler=job.scheduler,
            progress=job.progress, label=f"screen runs (stage 1 of {job.stages})")
    first = job.targets[0]
    rows = _screen_rows(job, log, first.name)
    statuses: dict = {}
    for r in rows:
        key = r.get("test_status") or r["status"]
        statuses[key] = statuses.get(key, 0) + 1
    x = np.array([[number(r[s.key]) for s in job.specs] for r in rows])
    y = np.array([number(r.get(first.name)) if r["status"] == "ok" else math.nan for r in rows])
    ok = np.isfinite(y)
    out = {"runs": len(rows), "statuses": statuses, "response": first.name, "stop": False,
           "points": [{**{s.name: float(v) for s, v in zip(job.specs, xi)}, "status": r.get("test_status") or r["status"],
                       first.name: (float(yi) if np.isfinite(yi) else None)} for xi, yi, r in zip(x, y, rows)]}
    if not ok.any():
        out.update(stop=True, reachable=None, message=(
            f"NOT calibrated: target out of reach: none of the {len(rows)} screen runs gave {first.name} "
            f"({', '.join(f'{k}: {v}' for k, v in statuses.items())}); the soil does not form a heap anywhere "
            "in the factor box"))
        return out
    out["search_box"] = _search_box(job, x, ok)
    out["responses"] = {}
    problems = []
    for t in job.targets:  # the reachable range of every response, with the quick fidelity's margin
        reach = _reach(job, log, t, margin if t is first else 0.0)
        out["responses"][t.name] = reach
        if reach["problem"]:
            problems.append(reach["problem"])
    out["reachable"], out["observed"] = out["responses"][first.name]["reachable"], out["responses"][first.name]["observed"]
    if problems:
        out.update(stop=True, message="NOT calibrated: target out of reach: " + "; ".join(problems) + "; statuses: "
                   + ", ".join(f"{k}: {v}" for k, v in statuses.items()))
    else:
        lo, hi = out["reachable"]
        out["message"] = (f"the screen brackets the target: {first.name} {lo:.2f}..{hi:.2f} reachable; search box "
                          + ", ".join(f"{k} {a:.4g}..{b:.4g}" for k, (a, b) in out["search_box"].items()))
    return out


def _screen_rows(job: _Job, log, response: str) -> list:
    test_name = next(n for n, (_, _, keys) in job.plan.items() if response in keys)
    return [r for r in log.of_kind("screen") if r.get("test") == test_name]


def _reach(job: _Job, log, t, margin: float) -> dict:
    """Observed and surrogate range of response ``t`` over the screen, and why the target is
    out of reach if it is (None otherwise)."""
    rows = _screen_rows(job, log, t.name)
    x = np.array([[number(r[s.key]) for s in job.specs] for r in rows])
    y = np.array([number(r.get(t.name)) if r["status"] == "ok" else math.nan for r in rows])
    ok = np.isfinite(y)
    if not ok.any():
        return {"observed": None, "reachable": None,
                "problem": f"none of the {len(rows)} screen runs gave {t.name}"}
    observed = [float(y[ok].min()), float(y[ok].max())]
    lo, hi = observed
    model = _model_range(job, x, y)
    if model is not None:
        lo, hi = min(lo, model[0]), max(hi, model[1])
    out = {"observed": observed, "reachable": [lo, hi], "problem": None}
    if not lo - margin - t.tolerance <= t.target <= hi + margin + t.tolerance:
        side = "above" if t.target > hi else "below"
        out["problem"] = (f"the screen's {int(ok.sum())} runs span {t.name} {observed[0]:.4g}..{observed[1]:.4g} (the "
                          f"surrogate over the part of the box likely to give one {lo:.4g}..{hi:.4g}); the target "
                          f"{t.target:g} lies {side} that range even allowing " + (f"{margin:g} for the quick "
                          "fidelity and " if margin else "") + f"the tolerance {t.tolerance:g}"
                          + _extra_factor_hint(job, t, rows))
    return out


def _extra_factor_hint(job: _Job, t, rows: list) -> str:
    """Which further factor would make the target reachable, where the physics says so."""
    if t.name != "bulk_density_kg_m3" or any(s.key.endswith("density_kg_m3") for s in job.specs):
        return ""
    phi = np.array([number(r.get("packing_fraction")) for r in rows])
    phi = phi[np.isfinite(phi) & (phi > 0)]
    if not phi.size:
        return ""
    low, high = t.target / phi.max(), t.target / phi.min()
    return (f"; the bulk density is the packing fraction ({phi.min():.3f}..{phi.max():.3f} here) times the particle "
            f"density, so it needs a particle density of about {low:.0f}..{high:.0f} kg/m^3: add the factor "
            f"soil.density_kg_m3 (e.g. --factors ...,soil.density_kg_m3={0.8 * low:.0f}:{1.2 * high:.0f})")


def _model_range(job: _Job, x: np.ndarray, y: np.ndarray):
    """Range of a surrogate's mean over the part of the box likely to give a response."""
    from scipy.stats import qmc

    from soil_dem.stats.gp import Feasibility, Surrogate
    ok = np.isfinite(y)
    if ok.sum() < 4:
        return None
    unit = job.box.to_unit(x)
    surrogate = Surrogate.fit(unit[ok], y[ok], seed=job.seed)
    pool = qmc.Sobol(d=unit.shape[1], scramble=True, seed=job.seed).random(2048)
    if not ok.all():
        pool = pool[Feasibility(unit, ok, seed=job.seed).probability(pool) >= 0.5]
    if not len(pool):
        return None
    mean, _ = surrogate.predict(pool)
    return float(mean.min()), float(mean.max())


def _search_box(job: _Job, x: np.ndarray, ok: np.ndarray) -> dict:
    """The screened box: a log factor's upper bound cut to LOG_MARGIN_DECADES beyond the
    largest value that gave a response, where larger values gave none."""
    box = {}
    for i, s in enumerate(job.specs):
        low, high = s.low, s.high
        if s.log_scale and (~ok).any():
            seen = float(x[ok, i].max())
            above = x[~ok, i][x[~ok, i] > seen]
            if above.size:
                high = min(high, max(seen * 10 ** LOG_MARGIN_DECADES, low * 10 ** 0.25))
        box[s.key] = (float(low), float(high))
    return box


# ---- stages 2 and 3: search, correct, verify ---------------------------------------------------------

def _factor_text(specs, box: dict) -> str:
    return ",".join(f"{s.key}={box[s.key][0]!r}:{box[s.key][1]!r}" + (":log" if s.log_scale else "") for s in specs)


def _inside(row: dict, specs, box: dict) -> bool:
    return all(box[s.key][0] * (1 - 1e-9) <= number(row[s.key]) <= box[s.key][1] * (1 + 1e-9) for s in specs)


def _search(job: _Job, log, box: dict, targets, folder: str, budget: int, preset: str, fidelity: str,
            prior: list, label_seed: int) -> dict:
    specs = job.specs
    return bayes_calibrate(
        preset=preset, factors=_factor_text(specs, box), responses=targets, fidelity=fidelity,
        workers=job.workers, out=job.out / folder, seed=label_seed, scheduler=job.scheduler,
        overrides=job.overrides, verification_seeds=3, budget=budget, initial=0 if prior else None,
        initial_replicates=0 if prior else 1, progress=job.progress,
        prior_runs=[r for r in prior if _inside(r, specs, box)])


def _search_and_verify(job: _Job, log, screen: dict, report: dict, preset: str, fidelity: str,
                       search_budget: int, reference_seeds: int, max_rounds: int, confirm_seeds: int) -> None:
    box = screen["search_box"]
    prior = [r for r in log.of_kind("screen")]
    search = _search(job, log, box, job.targets, "search", search_budget, preset, fidelity, prior, job.seed + 100)
    report["search"] = _search_summary(search)
    point = _chosen_point(job, search)
    if point is None:
        report.update(calibrated=False, message=f"NOT calibrated: the quick search found no point to verify: {search['message']}")
        return
    rounds = []
    quick = _quick_at(search)
    ref = _reference_round(job, log, point, 0, reference_seeds)
    offset = _offsets(job.targets, quick, ref)
    rounds.append({"round": 0, "point": point, "quick": quick, "reference": ref, "offset": offset,
                   "how": "the quick search's optimum"})
    report["rounds"] = rounds

    def confirm(rnd: dict) -> bool:  # the verdict's round gets the seeds that resolve the tolerance, if they fit
        plan = confirmation_seeds(job, rounds, rnd, confirm_seeds)
        if plan["added"] > 0 and not _fits(job, log, rnd["point"], rnd["round"], plan["seeds"], REFERENCE,
                                           f"round {rnd['round'] + 1}'s confirmation"):
            return False
        rnd["confirmation"] = plan
        if plan["added"] > 0:
            rnd["reference"] = _reference_round(job, log, rnd["point"], rnd["round"], plan["seeds"], " confirmation")
            rnd["offset"] = _offsets(job.targets, rnd["quick"], rnd["reference"])
        return True
    step = None
    while True:
        if rounds[-1]["reference"]["within_tolerance"] and "confirmation" not in rounds[-1]:
            if not confirm(rounds[-1]):
                break
        if rounds[-1]["reference"]["within_tolerance"]:
            break
        step = line_step(job, rounds, box)
        if step is None or len(rounds) >= max_rounds:
            break
        point, how, factor, through, left = step
        index = len(rounds)
        if not _fits(job, log, point, index, reference_seeds, REFERENCE, f"round {index + 1}"):
            break
        ref = _reference_round(job, log, point, index, reference_seeds)
        quick = _quick_predicted(job, point, box)
        rounds.append({"round": index, "point": point, "quick": quick, "reference": ref, "factor": factor,
                       "through": through, "offset": _offsets(job.targets, quick, ref), "how": how}
                      | ({"left": left} if left else {}))
    step_after = not rounds[-1]["reference"]["within_tolerance"] and step is not None  # a next step exists
    final = next((r for r in rounds if r["reference"]["within_tolerance"] and "confirmation" in r), None)
    if final is None:  # no round verified: the closest is confirmed too if its miss may be noise
        final = min(rounds, key=lambda r: _miss(job, r))
        if "confirmation" not in final and _may_be_noise(job, rounds, final):
            confirm(final)
    report["verification"] = final
    report["line"] = line_summary(job, rounds, final)
    # a round within tolerance is the verdict once confirmed (the time budget may end the job before)
    report["calibrated"] = bool(final["reference"]["within_tolerance"] and "confirmation" in final)
    report["optimum"] = final["point"]
    parts = "; ".join(f"{n} {v['mean']:.3f} (sd {_f(v['sd'], '.2f')}, {v['valid']} seeds; target {v['target']:g} +- "
                      f"{v['tolerance']:g})" for n, v in final["reference"]["responses"].items() if v["mean"] is not None)
    where = _where(final["point"])
    if report["calibrated"]:
        report["message"] = (f"calibrated: at ({where}) the reference-fidelity mean of {len(_seeds(final))} "
                             f"fresh seeds is within tolerance: {parts}")
    elif final["reference"]["within_tolerance"]:
        report["message"] = (f"NOT calibrated: the best point ({where}) reads {parts} at the reference fidelity, within "
                             f"the tolerance on its {len(_seeds(final))} seeds but not confirmed")
    else:
        report["message"] = (f"NOT calibrated: the best point ({where}) reads {parts or 'no response'} at the reference "
                             f"fidelity, outside the tolerance after {len(rounds)} verification round(s)"
                             + ("" if len(rounds) < 2 else " (the best point is the round closest to the target)"))
        meets = [f"{n} at {ln['factor'].replace('soil-soil.', '')} {ln['crossing']:.3g} ({ln['crossing_low']:.3g}-"
                 f"{ln['crossing_high']:.3g} within 2 standard errors)" + _beyond_text(ln)
                 for n, ln in report["line"].items() if ln.get("crossing") is not None]
        if meets:
            report["message"] += ("; the straight line through the reference runs on the line meets the target of "
                                  + "; ".join(meets) + " (report.md: the line)")
        report["message"] += "".join(f"; round {r['round'] + 1} left the {job.spec(r['left']['factor']).name} line: "
                                     f"{_left_text(job, r['left'])}" for r in rounds if r.get("left"))
        if len(rounds) >= max_rounds and step_after:  # the rounds ran out, not the steps
            report["message"] += _rounds_ran_out("--reference-rounds", max_rounds)
        elif step is None and len(rounds) < max_rounds and not job.out_of_time:  # the steps ran out
            report["message"] += ("; no step left: no one-factor line offers a point the rounds have not run "
                                  "(the predictions pick a round's own point, or every factor has had a line)")
    if job.out_of_time and not report["calibrated"]:
        report["message"] += "; " + job.out_of_time
    coarse = [f"{n}: the {v['valid']}-seed mean's standard error {v['se']:.2g} is larger than the tolerance "
              f"{v['tolerance']:g}" + ("; the mean is consistent with the target within 2 standard errors"
                                       if v["consistent_within_2se"] else "")
              for n, v in final["reference"]["responses"].items() if v.get("se") is not None and v["se"] > v["tolerance"]]
    if coarse:
        report["resolution_note"] = ("the verification cannot resolve the tolerance (" + "; ".join(coarse)
                                     + "): more confirmation seeds (--confirm-seeds) or a larger heap would narrow it")
        report["message"] += ". Note: " + report["resolution_note"]


def _converged_check(job: _Job, log, report: dict, box_spec: dict, max_rounds: int, seeds: int) -> None:
    """Stage 4: the reference fidelity's verdict checked on the converged heap
    (``converged_fidelity``), and corrected along the verdict's line (:func:`converged_step`).

    Only a point the reference verified is checked (else the job has no verdict to check).
    Round 1 runs ``seeds`` fresh seeds at the verified point; if their mean is within
    tolerance of every target, that is the verdict.  Otherwise each further round (up to
    ``max_rounds``) moves the line's factor to where the reference runs' straight line along it,
    at the level of the converged runs, meets the first target (:func:`converged_step`); where
    the reference has no such line (it verified the quick optimum, or the line's slope is not
    resolved), the converged rounds take the reference rounds' steps (:func:`line_step`: the
    quick surrogate shifted by the offset measured on the converged heap).  The job is
    calibrated only if a converged round is within tolerance; the reference verdict stays in
    the report."""
    report["reference_calibrated"] = report["calibrated"]
    if not report["calibrated"]:
        report["converged"] = {"skipped": "the reference fidelity verified no point"}
        return
    line = reference_line(job, report["rounds"], report["verification"])
    rounds, step = [], {"point": report["verification"]["point"], "how": "the reference verdict's point", "on": {}}
    while True:
        index = len(rounds)
        if not _fits(job, log, step["point"], index, seeds, CONVERGED, f"converged round {index + 1}"):
            break
        ref = _reference_round(job, log, step["point"], index, seeds, rung=CONVERGED)
        rounds.append({"round": index, "point": step["point"], "reference": ref, "how": step["how"], **step["on"]})
        if ref["within_tolerance"]:
            break
        step = converged_step(job, rounds, line, box_spec) if line else _as_step(line_step(job, rounds, box_spec))
        if step is None or len(rounds) >= max_rounds:
            break
    if not rounds:  # the check did not fit in the time budget: the reference verdict is not the job's
        report["converged"] = {"skipped": job.out_of_time}
        report["calibrated"] = False
        report["message"] = (f"NOT calibrated on the converged heap{_charge_text(job)}: its check did not start: "
                             f"{job.out_of_time}. At the reference fidelity: {report['message']}")
        return
    final = next((r for r in rounds if r["reference"]["within_tolerance"]), None) or min(
        rounds, key=lambda r: _miss(job, r))
    calibrated = bool(final["reference"]["within_tolerance"])
    report["converged"] = {"rounds": rounds, "line": line, "verification": final, "calibrated": calibrated,
                           "estimate": converged_step(job, rounds, line, box_spec, clip=False)}
    report["calibrated"], report["optimum"] = calibrated, final["point"]
    n = len(_seeds(final))
    parts = "; ".join(f"{name} {v['mean']:.3f} (sd {_f(v['sd'], '.2f')}, {v['valid']} seeds; se {_f(v['se'], '.2f')})"
                      for name, v in final["reference"]["responses"].items() if v["mean"] is not None)
    where = _where(final["point"])
    size = _charge_text(job)
    if calibrated:
        head = (f"calibrated on the converged heap{size}: at ({where}) the mean of {n} fresh seeds is within "
                f"tolerance: {parts}")
    else:
        head = (f"NOT calibrated on the converged heap{size}: the best point ({where}) reads {parts or 'no response'} "
                f"after {len(rounds)} converged round(s)")
        estimate = report["converged"]["estimate"]
        if estimate is not None:
            head += (f"; the reference runs' line at the converged runs' level meets the target at "
                     f"{job.spec(estimate['factor']).name} {estimate['crossing']:.4g}"
                     + ("" if estimate["in_range"] else ", outside the search box"))
        if job.out_of_time:
            head += "; " + job.out_of_time
        elif step is not None and len(rounds) >= max_rounds:
            head += _rounds_ran_out("--converged-rounds", max_rounds)
        elif step is None:
            head += "; " + ("no step left on the reference line" if line else
                            "no one-factor step left for the quick surrogate shifted by the converged offset")
    # the resolution at the seeds' sd pooled over the converged rounds (one round's 2 seeds say little of it)
    pooled = pooled_sd(job, rounds)
    resolution = {name: pooled[name] / math.sqrt(v["valid"]) for name, v in final["reference"]["responses"].items()
                  if pooled.get(name) is not None and v["valid"]}
    report["converged"]["pooled_sd"], report["converged"]["pooled_se"] = pooled, resolution
    coarse = [f"{name}: at the converged seeds' pooled sd {pooled[name]:.2f} its standard error is {se:.2f}, larger "
              f"than the tolerance {v['tolerance']:g}" for name, v in final["reference"]["responses"].items()
              if (se := resolution.get(name)) is not None and se > v["tolerance"]]
    if coarse:
        head += (f" (a {n}-seed mean does not resolve the tolerance: " + "; ".join(coarse)
                 + "; more --converged-seeds would narrow it)")
    report["message"] = head + ". At the reference fidelity: " + report["message"]


def _where(point: dict) -> str:
    """A point in the message: each factor's name (without ``soil-soil.``) and value."""
    return ", ".join(f"{k.replace('soil-soil.', '')} = {v:.4g}" for k, v in point.items())


def _rounds_ran_out(option: str, most: int) -> str:
    """The message's hint when the rounds ran out while a next step exists."""
    return (f"; the rounds ran out ({option} {most}): the same command with {option} {most + 1} or more goes on "
            "from here without redoing a run")


def _seeds(rnd: dict) -> list:
    """A round's seeds, once each (its runs list every seed once per virtual test)."""
    return list(dict.fromkeys(rnd["reference"]["seeds"]))


def _as_step(step) -> dict | None:
    """:func:`line_step`'s answer as a converged step: the point, how, and the line's keys."""
    if step is None:
        return None
    point, how, factor, through, left = step
    return {"point": point, "how": how, "on": {"factor": factor, "through": through} | ({"left": left} if left else {})}


def _charge_text(job: _Job) -> str:
    """' (N grains)' of the converged plan's angle test, where its configuration has a charge."""
    counts = [b.get("particles", {}).get("count") for _, b, _ in job.converged_plan.values()]
    counts = [c for c in counts if isinstance(c, int)]
    return f" ({counts[0]:,} grains)" if counts else ""


def reference_line(job: _Job, rounds: list, final: dict) -> dict | None:
    """The line the converged check steps along: the straight line through the reference runs
    of the verdict's line (:func:`_line_of`, from two rounds), for the first target, if its
    slope is resolved beyond 2 standard errors (:func:`_line_fit`); None otherwise (no line, as
    when the reference verified the quick optimum, or an unresolved slope)."""
    key = _line_of(rounds, final)
    if key is None:
        return None
    spec, t = job.spec(key[0]), job.targets[0]
    fit = _line_fit(job, _line_rounds(rounds, key), key[0], t, final["point"][key[0]], (spec.low, spec.high))
    if fit is None or not abs(fit["slope"]) > 2.0 * fit["slope_se"]:
        return None
    return dict(fit, response=t.name, round_numbers=[r["round"] + 1 for r in _line_rounds(rounds, key)])


def converged_step(job: _Job, rounds: list, line: dict | None, box_spec: dict, clip: bool = True) -> dict | None:
    """The next point of the converged check, on the reference verdict's line.

    The reference runs' straight line along the line's factor (``line``: slope per unit, or per
    decade of a log factor) gives the slope, resolved by many runs; the converged runs so far give
    its level (the mean of value - slope x over every converged seed: the offset between the
    fidelities taken constant along the short stretch the check moves).  The step goes to where
    that line meets the first target, inside the search box's range of the factor (``clip``);
    ``crossing_se`` combines the level's standard error (the converged runs' sd about the line)
    with the slope's.  None without a line, without converged values, or where the point is
    already a round's (within 1e-6 of the factor's range)."""
    if line is None:
        return None
    factor, slope, t = line["factor"], line["slope"], job.targets[0]
    spec = job.spec(factor)

    def coordinate(value):
        return math.log10(value) if spec.log_scale else value
    x = np.array([coordinate(r["point"][factor]) for r in rounds for v in r["reference"]["responses"][t.name]["values"]
                  if v is not None])
    y = np.array([v for r in rounds for v in r["reference"]["responses"][t.name]["values"] if v is not None])
    if not len(y):
        return None
    level = float(np.mean(y - slope * x))
    crossing = (t.target - level) / slope
    residual_sd = float(np.std(y - slope * x - level, ddof=1)) if len(y) > 1 else math.nan
    se = math.hypot(residual_sd / math.sqrt(len(y)), (crossing - float(np.mean(x))) * line["slope_se"]) / abs(slope)
    low, high = (coordinate(v) for v in box_spec[factor])
    to = float(np.clip(crossing, low, high)) if clip else crossing
    value = 10.0 ** to if spec.log_scale else to
    out = {"factor": factor, "crossing": 10.0 ** crossing if spec.log_scale else crossing, "crossing_se": se,
           "log10": spec.log_scale, "level": level, "slope": slope, "runs": len(y),
           "in_range": bool(low <= crossing <= high)}
    if not clip:
        return out
    if any(abs(to - coordinate(r["point"][factor])) <= 1e-6 * (high - low) for r in rounds):
        return None
    how = (f"{spec.name} {rounds[-1]['point'][factor]:.4g} -> {value:.4g} on the reference line (rounds "
           f"{', '.join(map(str, line['round_numbers']))}: {line['slope']:+.3g} per {'decade' if spec.log_scale else 'unit'}), "
           f"at the level of the {len(y)} converged runs so far"
           + ("" if out["in_range"] else f", the search box's edge (the line meets the target at {out['crossing']:.4g})"))
    return dict(out, point=dict(rounds[0]["point"], **{factor: value}), how=how, on={})


def line_summary(job: _Job, rounds: list, best: dict | None = None) -> dict:
    """{response: the straight line through every reference run of the rounds on the line}:
    the line of ``best`` (the verdict's round; by default the round closest to the targets;
    :func:`_line_of`), along its factor (log10 of it for a log factor), from its third round on
    (3 points, so the lack of fit can be tested against the seeds' pure error).  Information,
    not the verdict: where it meets the target, with a range of 2 standard errors (delta
    method: the standard error of the line's mean there over the slope; None unless the slope
    differs from 0 by 2 standard errors), whether that lies inside the factor's range, the
    slope, residual sd, lack-of-fit p and the line's value at the best round's point.

    Measured, not used as the verdict: a round judged by the line's value at its point (pooled
    over the rounds, a smaller standard error than its own seeds') verified 9 of 17 claims
    truly within tolerance on the synthetic funnel at the saline soil's seed scatter (noise
    sd 1.5, tolerance 0.5, 20 seeds), against 11 of 17 for the round's own mean (likely: a
    straight line over rounds where the response bends, and a stop at the first round that
    lands inside by chance, cost more than the pooling gains; README: the main job).
    """
    best = best or min(rounds, key=lambda r: _miss(job, r))
    key = _line_of(rounds, best)
    if key is None:
        return {}
    on_line, spec = _line_rounds(rounds, key), job.spec(key[0])
    out = {}
    for t in job.targets:
        fit = _line_fit(job, on_line, key[0], t, best["point"][key[0]], (spec.low, spec.high))
        if fit is not None and fit["rounds"] >= 3:
            out[t.name] = dict(fit, round_numbers=[r["round"] + 1 for r in on_line])
    return out


def _line_fit(job: _Job, on_line: list, factor: str, t, at: float, factor_range) -> dict | None:
    """The straight line through the reference runs (every seed) of response ``t`` over the rounds
    ``on_line`` along ``factor`` (log10 for a log factor): its slope, residual sd, lack-of-fit p,
    value at ``at``, and where it meets the target (with 2 standard errors; None unless the slope
    is resolved, beyond 2 standard errors of 0), inside ``factor_range`` or not.  None with fewer
    than 2 distinct points or 3 runs."""
    spec = job.spec(factor)

    def coordinate(value):
        return math.log10(value) if spec.log_scale else value

    def real(x):
        return 10.0 ** x if spec.log_scale else x
    held = [(coordinate(r["point"][factor]), [v for v in r["reference"]["responses"][t.name].get("values") or []
                                               if v is not None]) for r in on_line]
    held = [(x, ys) for x, ys in held if ys]
    if len({x for x, _ in held}) < 2:
        return None
    x = np.concatenate([[x] * len(ys) for x, ys in held])
    y = np.concatenate([ys for _, ys in held])
    fit = straight_line_estimate(x, y, coordinate(at))
    if fit is None:
        return None
    low, high = (float(v) for v in factor_range)
    summary = {"factor": factor, "log10": spec.log_scale, "runs": len(y), "rounds": len(held),
               "slope": fit["slope"], "slope_se": fit["slope_se"], "residual_sd": fit["residual_sd"],
               "lack_of_fit_p": fit["lack_of_fit_p"], "at_best_round": {"mean": fit["mean"], "se": fit["se"]},
               "crossing": None, "crossing_low": None, "crossing_high": None,
               "factor_range": [low, high], "crossing_in_range": None}
    if abs(fit["slope"]) > 2.0 * fit["slope_se"]:
        crossing = float(np.mean(x)) + (t.target - float(np.mean(y))) / fit["slope"]
        spread = 2.0 * straight_line_estimate(x, y, crossing)["se"] / abs(fit["slope"])
        summary.update(crossing=real(crossing), crossing_low=real(crossing - spread),
                       crossing_high=real(crossing + spread), crossing_in_range=bool(low <= real(crossing) <= high))
    return summary


def _line_key(rnd: dict) -> tuple[str, int] | None:
    """The line a round's step went along: (factor key, the round number of the round it goes
    through); None for the first round."""
    return (rnd["factor"], int(rnd.get("through", 0))) if rnd.get("factor") else None


def _line_rounds(rounds: list, key: tuple[str, int]) -> list:
    """The rounds on the line ``key``: the round it goes through and the steps along it."""
    return [r for r in rounds if r["round"] == key[1] or _line_key(r) == key]


def _line_of(rounds: list, rnd: dict) -> tuple[str, int] | None:
    """The line of round ``rnd``: of the lines it lies on (its own step's, or those through it),
    the one with the most rounds (the later one of equals); None when there are no lines."""
    keys = list(dict.fromkeys(k for k in map(_line_key, rounds) if k))
    mine = [k for k in keys if k == _line_key(rnd) or k[1] == rnd["round"]]
    return max(reversed(mine), key=lambda k: len(_line_rounds(rounds, k)), default=None)


def _leaving(job: _Job, on_line: list, factor: str, box_spec: dict) -> dict | None:
    """Why the line along ``factor`` is left: the first response whose straight line through the
    line's reference runs (:func:`_line_fit`, from two rounds) has a resolved slope and meets its
    target outside the search box's range of the factor, where no step on this line can go;
    None when no response says so."""
    for t in job.targets:
        fit = _line_fit(job, on_line, factor, t, on_line[-1]["point"][factor], box_spec[factor])
        if fit is not None and fit["crossing_in_range"] is False:
            return dict(fit, response=t.name, rounds_on_line=[r["round"] + 1 for r in on_line])
    return None


def straight_line_estimate(x, y, at: float) -> dict | None:
    """Least-squares line y = a + b x through runs (x repeated for replicates): its value at
    ``at`` with the standard error of that mean, s sqrt(1/n + (at - mean x)^2 / Sxx), the slope
    b and its standard error s / sqrt(Sxx), the residual sd s and the p of the lack-of-fit F
    test against the replicates' pure error (:func:`soil_dem.stats.rsm.anova_table`; nan where
    there are fewer than 3 distinct x or no replicates).  None with fewer than 2 distinct x or
    3 runs."""
    from soil_dem.stats.rsm import anova_table
    from soil_dem.stats.terms import linear_terms
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(y) < 3 or len(np.unique(x)) < 2:
        return None
    centre, half = float(np.mean(x)), float(np.ptp(x)) / 2.0
    table = anova_table(((x - centre) / half)[:, None], y, linear_terms(1), ["x"])
    slope, intercept = np.polyfit(x, y, 1)
    s2 = table["Residual"].mean_square
    sxx = float(np.sum((x - centre) ** 2))
    p = table["Lack of fit"].p if "Lack of fit" in table else math.nan
    return {"mean": float(intercept + slope * at), "se": math.sqrt(s2 * (1.0 / len(y) + (at - centre) ** 2 / sxx)),
            "slope": float(slope), "slope_se": math.sqrt(s2 / sxx), "residual_sd": math.sqrt(s2),
            "lack_of_fit_p": float(p)}


def _search_log(job: _Job, folder: str = "search"):
    """The search's run log (its own campaign folder), or None before the search has run."""
    from .campaign import RunLog
    path = job.out / folder
    return RunLog.open(path, [s.key for s in job.specs], []) if (path / "runs.jsonl").exists() else None


def _search_rows(job: _Job, folder: str = "search") -> list:
    log = _search_log(job, folder)
    return log.rows if log else []


def _signed_miss(rnd: dict, t) -> float:
    """A reference round's mean of response ``t`` minus its target, in tolerances (nan if missing)."""
    mean = rnd["reference"]["responses"][t.name]["mean"]
    return math.nan if mean is None else (mean - t.target) / t.tolerance


def _miss(job: _Job, rnd: dict) -> float:
    """How far a reference round's means lie from the targets: sum of squared misses in tolerances
    (infinite where a response is missing)."""
    total = sum(_signed_miss(rnd, t) ** 2 for t in job.targets)
    return math.inf if math.isnan(total) else total


def default_reference_seeds(workers: int) -> int:
    """Seeds of a reference round: :data:`REFERENCE_SEEDS`, rounded up to a whole number of
    rounds of the workers (4 on 2 workers: the same wall time as 3, with a smaller standard
    error), at most :data:`MOST_REFERENCE_SEEDS`."""
    return max(REFERENCE_SEEDS, min(-(-REFERENCE_SEEDS // workers) * workers, MOST_REFERENCE_SEEDS))


def line_step(job: _Job, rounds: list, box_spec: dict) -> tuple[dict, str, str, int, dict | None] | None:
    """The next reference point, on a one-factor line through a round's point.

    The quick-to-reference offset is trusted near where it was measured only, so every step
    after the first round moves one factor (the search box's unit cube, log axes for log
    factors, a grid of :data:`LINE_POINTS` along the line):

    * after one round, the quick surrogates shifted by the offsets measured there (reference
      mean minus surrogate mean) predict the reference response along every factor's line
      through the round's point; of the lines that meet every target within tolerance, the
      one that does so nearest the point wins;
    * later steps stay on that line, the surrogates shifted by an offset that is a straight
      line along it, fitted to the line's rounds so far (exact through two rounds, least squares
      beyond): a regula falsi whose curve is the quick surrogate's (on the synthetic funnel
      it calibrated 9 of 10 seeds where a straight line through the reference means alone
      calibrated 6 to 8: the response curves).  Once two rounds bracket the first target the
      step stays between the closest ones on either side; otherwise it goes at most one span
      of the rounds beyond them.  Where that prediction picks a round's own point (on the
      saline soil the quick surrogate near the optimum is a spike, 44 to 29 deg within 0.1 of
      the surface-energy axis where its seeds crowd, and the offset's line through two rounds
      then cancels it), or steps back from the round closest to the target towards the others
      while they all read on the same side of the target (on a monotone response the target
      lies beyond the closest round; on the saline soil a fourth step went back between the
      second and third rounds), a straight line through the rounds' reference means along the
      line takes over (a plain regula falsi or secant), stepping onwards past the closest
      round (at least one grid step);
    * a line is left once the straight line through its rounds' reference runs (every seed,
      :func:`_leaving`) has a slope resolved beyond 2 standard errors and meets a target outside
      the search box's range of its factor: no step on it reaches the target (on the saline
      soil the restitution line's rounds read 41.6 and 40.3 deg at 0.168 and 0.234, a line
      meeting 36.6 deg at 0.42, beyond the box's 0.40; two more rounds went to 0.30 and 0.40
      and read 39.9 and 38.2).  The next line goes through the round closest to the targets,
      chosen as after the first round (the offset measured at that round alone), among the
      factors that have had no line yet.

    On a line the step goes to the best-predicted point of the stretch within tolerance nearest
    the round closest to the targets (where the prediction crosses the target, for one
    response); where no point is predicted within tolerance, to the point of least squared miss
    in tolerances (of equal misses, the smaller move).  Points where the feasibility classifier
    of the quick runs gives a response a probability below 0.5 are left out.  None when a
    surrogate or a reference mean is missing, when both predictions pick a round's own point,
    or when a line is left and every factor has had one.
    Returns the point, how it was chosen, the key of the line's factor, the number of the round
    the line goes through (0 for the first round) and, where this step left a line, why
    (:func:`_leaving`; else None)."""
    from soil_dem.stats.gp import Feasibility
    box, unit, rows, surrogates = _quick_fit(job, box_spec)
    done = [r for r in rounds if math.isfinite(_miss(job, r))]
    if not done or not math.isfinite(_miss(job, rounds[0])) or None in surrogates.values():
        return None
    keys = [s.key for s in job.specs]
    key = next((_line_key(r) for r in reversed(rounds) if _line_key(r)), None)  # the line the rounds are on
    left = None
    if key is None:
        through, factor, lines = rounds[0], None, range(len(keys))
    else:
        on_line = [r for r in _line_rounds(rounds, key) if math.isfinite(_miss(job, r))]
        left = _leaving(job, on_line, key[0], box_spec)
        if left is None:
            through, factor, lines = rounds[key[1]], key[0], [keys.index(key[0])]
        else:  # a new line through the closest round, on a factor that has had none
            had = {k[0] for k in map(_line_key, rounds) if k}
            through, factor = min(done, key=lambda r: _miss(job, r)), None
            lines = [i for i, k in enumerate(keys) if k not in had]
            if not lines:
                return None
    done = [through] if factor is None else on_line  # the rounds the fits along the line use
    at = {r["round"]: np.clip(box.to_unit(np.array([[r["point"][k] for k in keys]]))[0], 0.0, 1.0) for r in done}
    u0 = at[through["round"]]
    ok = np.array([r["status"] == "ok" for r in rows], bool)
    feasibility = Feasibility(unit, ok, seed=job.seed) if len(ok) and not ok.all() else None
    grid = np.linspace(0.0, 1.0, LINE_POINTS)
    half_step = 0.5 / (LINE_POINTS - 1)
    closest = min(done, key=lambda r: _miss(job, r))
    first = job.targets[0]
    below = [r for r in done if _signed_miss(r, first) < 0]
    above = [r for r in done if _signed_miss(r, first) > 0]
    bracket = ((max(below, key=lambda r: _signed_miss(r, first)), min(above, key=lambda r: _signed_miss(r, first)))
               if factor is not None and below and above else None)  # the closest rounds on either side
    at_rounds = np.array([at[r["round"]] for r in done])
    means = {t.name: np.array([r["reference"]["responses"][t.name]["mean"] for r in done]) for t in job.targets}
    offsets = {t.name: means[t.name] - surrogates[t.name].predict(at_rounds)[0] for t in job.targets}

    def choose(plain: bool):
        """(0 if within tolerance else 1, move or miss, move, factor index, grid index) of the
        best point over the lines; None where no point is allowed."""
        best = None
        for i in lines:
            line = np.tile(u0, (LINE_POINTS, 1))
            line[:, i] = grid
            x = at_rounds[:, i]
            misses = []
            for t in job.targets:
                if plain:  # the reference means' straight line along the factor
                    slope, intercept = np.polyfit(x, means[t.name], 1)
                    predicted = intercept + slope * grid
                else:  # the quick surrogate, shifted by an offset that is a straight line along the factor
                    o = offsets[t.name]
                    slope, intercept = np.polyfit(x, o, 1) if np.ptp(x) > 0 else (0.0, float(np.mean(o)))
                    predicted = surrogates[t.name].predict(line)[0] + intercept + slope * grid
                misses.append((predicted - t.target) / t.tolerance)
            misses = np.array(misses)
            score = np.sum(misses ** 2, axis=0)
            allowed = np.ones(LINE_POINTS, bool) if feasibility is None else feasibility.probability(line) >= 0.5
            if bracket:  # bracketed: stay between the closest rounds on either side
                a, b = (at[r["round"]][i] for r in bracket)
                allowed &= (grid >= min(a, b) - 1e-9) & (grid <= max(a, b) + 1e-9)
            elif factor is not None:  # extrapolated: at most one span of the rounds beyond them
                allowed &= (grid >= x.min() - np.ptp(x) - 1e-9) & (grid <= x.max() + np.ptp(x) + 1e-9)
                if plain:  # and onwards (see stalls)
                    allowed &= onwards(i)
            anchor = at[closest["round"]][i] if factor is not None else u0[i]
            move = np.abs(grid - anchor)
            within = np.flatnonzero(allowed & np.all(np.abs(misses) <= 1.0, axis=0))
            if within.size:
                stretches = np.split(within, np.flatnonzero(np.diff(within) > 1) + 1)
                stretch = min(stretches, key=lambda st: float(np.min(move[st])))
                j = int(stretch[np.argmin(score[stretch])])
                candidate = (0, float(move[j]), 0.0, i, j)
            elif allowed.any():
                indices = np.flatnonzero(allowed)
                j = int(indices[np.lexsort((move[indices], np.round(score[indices], 9)))[0]])  # ties: the smaller move
                candidate = (1, float(score[j]), float(move[j]), i, j)
            else:
                continue
            if best is None or candidate[:3] < best[:3]:
                best = candidate
        return best

    def onwards(i):
        """Grid points past the round closest to the target, away from the other rounds, where
        they all lie on one side of it (unbracketed, every round reads on the same side of the
        target: on a monotone response it lies beyond the closest one); else every point."""
        x, c = at_rounds[:, i], at[closest["round"]][i]
        if len(done) > 1 and not bracket:
            if np.all(x <= c + 1e-9):
                return grid > c + half_step
            if np.all(x >= c - 1e-9):
                return grid < c - half_step
        return np.ones(LINE_POINTS, bool)

    def stays(best):  # no best point, or a round's own (within half a grid step: the rounds' points went
        # through real units and back)
        return best is None or any(abs(grid[best[4]] - at[r["round"]][best[3]]) < half_step for r in done)

    def stalls(best):  # stays, or steps back towards rounds that all read on the same side of the target
        return stays(best) or (factor is not None and not onwards(best[3])[best[4]])
    plain = False
    best = choose(plain)
    if factor is not None and len(done) > 1 and stalls(best):  # the shifted surrogate stalls: the means' own line
        plain = True
        best = choose(plain)
    if stays(best):
        return None  # no line allows a move to a new point
    meets, _, _, i, j = best
    spec, unit_point = job.specs[i], u0.copy()
    unit_point[i] = grid[j]
    point = dict(through["point"], **{spec.key: float(box.from_unit(unit_point[None])[0][i])})
    used = ", ".join(str(r["round"] + 1) for r in done)
    verdict = "the target" if meets == 0 else "the least miss"
    n = through["round"] + 1
    if factor is None:
        how = (f"{spec.name} {through['point'][spec.key]:.4g} -> {point[spec.key]:.4g} (one-factor line"
               + (f" through round {n}, the closest to the target" if left else "")
               + f"), where the quick surrogate shifted by round {n}'s offset predicts {verdict}")
        if left:
            how += f"; the {job.spec(left['factor']).name} line is left: {_left_text(job, left)}"
    else:
        curve = (f"a straight line through the reference means of rounds {used}" if plain else
                 f"the quick surrogate shifted by the offsets of rounds {used} (a straight line along it)")
        how = (f"{spec.name} {point[spec.key]:.4g} on the line, where {curve} predicts {verdict}"
               + (" between the rounds that bracket it" if below and above else ""))
    return point, how, spec.key, through["round"], left


def _left_text(job: _Job, left: dict) -> str:
    """Why a line was left (:func:`_leaving`), in words (after "the X line is left: ")."""
    name = job.spec(left["factor"]).name
    rounds = ", ".join(map(str, left["rounds_on_line"]))
    low, high = left["factor_range"]
    return (f"the straight line through the reference runs of its rounds {rounds} "
            f"({left['response']} {left['slope']:+.3g} +- {left['slope_se']:.2g} per {'decade' if left['log10'] else 'unit'}) "
            f"meets the target at {name} {left['crossing']:.3g}, outside the search box's {low:.3g}-{high:.3g}")


def _quick_fit(job: _Job, box_spec: dict) -> tuple[object, np.ndarray, list, dict]:
    """The quick runs inside the search box (screen and search) and a surrogate
    of each response fitted to them: the box, the runs' unit coordinates in it, the runs and
    {response: surrogate, None where fewer than 4 runs gave it}."""
    from soil_dem.stats import Box
    from soil_dem.stats.gp import Surrogate
    rows = _search_rows(job) + job_rows_screen(job)
    box = Box.from_bounds([box_spec[s.key] for s in job.specs], [s.name for s in job.specs],
                          [s.log_scale for s in job.specs])
    unit, surrogates = np.zeros((0, len(job.specs))), {t.name: None for t in job.targets}
    if rows:
        x = np.array([[number(r[s.key]) for s in job.specs] for r in rows])
        inside = np.all((x >= box.low * (1 - 1e-9)) & (x <= box.high * (1 + 1e-9)), axis=1)
        unit, rows = box.to_unit(x[inside]), [r for r, keep in zip(rows, inside) if keep]
    for t in job.targets:
        y = np.array([number(r.get(t.name)) if r["status"] == "ok" else math.nan for r in rows])
        good = np.isfinite(y)
        if good.sum() >= 4:
            surrogates[t.name] = Surrogate.fit(unit[good], y[good], seed=job.seed)
    return box, unit, rows, surrogates


def _quick_predicted(job: _Job, point: dict, box_spec: dict) -> dict:
    """The quick surrogate's mean and sd at ``point`` (no quick runs there)."""
    box, _, _, surrogates = _quick_fit(job, box_spec)
    at = box.to_unit(np.array([[point[s.key] for s in job.specs]]))
    out = {}
    for name, surrogate in surrogates.items():
        mean = sd = None
        if surrogate is not None:
            m, s = surrogate.predict(at)
            mean, sd = float(m[0]), float(s[0])
        out[name] = {"mean": mean, "sd": sd, "n": None, "source": "surrogate"}
    return out


def _search_summary(search: dict) -> dict:
    keep = ("calibrated", "message", "runs", "prior_runs", "budget", "statuses", "verification", "best_point",
            "consistent_set", "surrogates", "surrogate_range", "feasible_fraction", "verification_rounds")
    return {k: search.get(k) for k in keep if k in search}


def _chosen_point(job: _Job, search: dict) -> dict | None:
    """The quick-verified point, else the surrogate's best point (configuration key -> value)."""
    if search.get("verification"):
        named = search["verification"]["point"]
    elif search.get("best_point"):
        named = search["best_point"]["x"]
    else:
        return None
    return {job.key_of(n): float(v) for n, v in named.items()}


def _quick_at(search: dict) -> dict:
    """The quick fidelity at the chosen point: the verification's values, else the surrogate's."""
    if search.get("verification"):
        return {n: {"mean": v["mean"], "sd": v["sd"], "n": v["valid"], "source": "runs"}
                for n, v in search["verification"]["responses"].items()}
    predicted = (search.get("best_point") or {}).get("predicted", {})
    return {n: {"mean": v["mean"], "sd": v["sd"], "n": None, "source": "surrogate"} for n, v in predicted.items()}


def pooled_sd(job: _Job, rounds: list) -> dict:
    """{response: the reference seeds' sd pooled within every round} (None with no round of 2)."""
    out = {}
    for t in job.targets:
        squares, dof = 0.0, 0
        for r in rounds:
            values = [v for v in r["reference"]["responses"][t.name]["values"] if v is not None]
            if len(values) > 1:
                squares += float(np.sum((np.asarray(values) - np.mean(values)) ** 2))
                dof += len(values) - 1
        out[t.name] = math.sqrt(squares / dof) if dof else None
    return out


def confirmation_seeds(job: _Job, rounds: list, rnd: dict, most: int) -> dict:
    """The seeds round ``rnd`` gets before its mean gives the verdict: ``needed`` for a standard
    error of the mean at most the tolerance, ``(s / tolerance)^2`` with ``s`` the seeds' sd
    pooled within every reference round so far (:func:`pooled_sd`, steadier than one round's 3-4
    seeds), for the response that needs most, rounded up to a whole number of rounds of the
    workers; ``seeds`` that, at least the round's own and at most ``most`` (0 turns the
    confirmation off); ``added`` the difference to the round's own; ``pooled_sd``.

    Why: at the saline soil's seed sd of 1.4 deg (the reference heap's) a 4-seed mean has a
    standard error of 0.7 deg against a tolerance of 0.45, so a round passes or fails largely by
    chance (README: the main job)."""
    have = len(_seeds(rnd))
    pooled = pooled_sd(job, rounds)
    need = max([have] + [math.ceil((pooled[t.name] / t.tolerance) ** 2 - 1e-9) for t in job.targets
                         if pooled[t.name] is not None])
    need = -(-need // job.workers) * job.workers
    seeds = max(have, min(need, most))
    return {"seeds": seeds, "needed": need, "added": seeds - have, "pooled_sd": pooled}


def _may_be_noise(job: _Job, rounds: list, rnd: dict) -> bool:
    """Whether every response's mean of round ``rnd`` lies within the tolerance plus 2 standard
    errors of its target, the standard error from the seeds' sd pooled over the rounds (a
    3-4-seed round's own sd is too rough to call a miss clear)."""
    pooled = pooled_sd(job, rounds)
    for t in job.targets:
        v = rnd["reference"]["responses"][t.name]
        sd = pooled[t.name] if pooled[t.name] is not None else v["sd"]
        if v["mean"] is None or sd is None or abs(v["mean"] - t.target) > t.tolerance + 2.0 * sd / math.sqrt(v["valid"]):
            return False
    return True


def _round_runs(job: _Job, point: dict, index: int, seeds: int, rung: _Rung = REFERENCE) -> list:
    """The runs of round ``index`` of the rung's fidelity at ``point`` with ``seeds`` seeds."""
    plan = getattr(job, rung.plan)
    return [PlannedRun(f"{rung.prefix}{index}s{j}" + ("" if len(plan) == 1 else f"-{name}"),
                       rung.first_kind if index == 0 else rung.kind, job.seed + rung.seed_base + 100 * index + j,
                       {**point, TEST_KEY: name})
            for j in range(seeds) for name in plan]


def _wall_times_s(records) -> list:
    return [w for r in records if math.isfinite(w := number(r.get("wall_s"))) and w > 0]


def time_used_s(job: _Job, log) -> float:
    """The job's time so far: the wall time of every attempt its campaign folders hold (the
    search's too) shared over the workers, which a resumed job counts the same; or the wall
    time of this invocation where that is longer (start-up, fits, idle workers)."""
    search = _search_log(job)
    records = list(log.records) + (search.records if search else [])
    return max(sum(_wall_times_s(records)) / job.workers, time.perf_counter() - job.started)


def run_cost_s(job: _Job, log, rung: _Rung) -> float | None:
    """The wall time one run of the rung's fidelity is expected to take: the median of its runs
    so far; before its first, :data:`UNSEEN_COST_FACTOR` times the median run of the fidelity
    before it (the quick runs before the reference, the reference before the converged);
    None when there is nothing to go by."""
    own = _wall_times_s(r for r in log.records if r["run_id"].startswith(rung.prefix))
    if own:
        return float(np.median(own))
    before = REFERENCE.prefix if rung is CONVERGED else None
    earlier = _wall_times_s(r for r in log.records if (r["run_id"].startswith(before) if before else r["kind"] == "screen"))
    return UNSEEN_COST_FACTOR * float(np.median(earlier)) if earlier else None


def _fits(job: _Job, log, point: dict, index: int, seeds: int, rung: _Rung, what: str) -> bool:
    """Whether round ``index`` (``seeds`` seeds at ``point``) ends within the time budget: the
    time used (:func:`time_used_s`) plus its runs not yet done, in whole rounds of the workers
    at :func:`run_cost_s` each.  A round that does not fit is not started, and
    ``job.out_of_time`` says why; only a budget's end, never a verdict, depends on timing,
    so a job resumed with a larger budget takes the same rounds and goes on."""
    if job.out_of_time:  # an earlier round did not fit: nothing later starts
        return False
    if job.budget_s is None:
        return True
    done = log.done()
    pending = [r for r in _round_runs(job, point, index, seeds, rung) if r.run_id not in done]
    cost = run_cost_s(job, log, rung)
    if not pending or cost is None:
        return True
    used, need = time_used_s(job, log), math.ceil(len(pending) / job.workers) * cost
    if used + need <= job.budget_s:
        return True
    job.out_of_time = (f"the time budget ran out before {what} (--time-budget-min {job.budget_s / 60:g}: "
                       f"{used / 60:.1f} min used, and its {len(pending)} run(s) need about {need / 60:.1f} more): "
                       f"the same command with --time-budget-min {math.ceil((used + need) / 60)} or more goes on "
                       "from here without redoing a run")
    return False


def _reference_round(job: _Job, log, point: dict, index: int, seeds: int, note: str = "",
                     rung: _Rung = REFERENCE) -> dict:
    """Round ``index`` of the rung's fidelity (reference by default) at ``point``: its ``seeds``
    fresh seeds, run; the responses' values, means, sds, standard errors and verdicts."""
    plan = getattr(job, rung.plan)
    runs = _round_runs(job, point, index, seeds, rung)
    # runs left over once every worker has one (3 seeds on 2 workers) go last, sharing all the cores, so
    # a parallel driver can use them instead of one core idling (with "auto" from PARALLEL_THRESHOLD grains:
    # not the 5,000-grain reference, whose leftover run takes the serial driver on one of them)
    whole = len(runs) - len(runs) % job.workers if len(runs) > job.workers else len(runs)
    for part, tail in ((runs[:whole], ""), (runs[whole:], ", the last on all cores")):
        if part:
            used = (f", {time_used_s(job, log) / 60:.0f} of {job.budget_s / 60:g} min used" if job.budget_s and job.progress
                    else "")
            execute(part, test_worker, (plan,), log, workers=job.workers, scheduler=job.scheduler,
                    progress=job.progress, label=f"{rung.first_kind} runs (stage {rung.stage} of {job.stages}, "
                                                 f"round {index + 1}{note}{tail}{used})")
    by_id = {r["run_id"]: r for r in log.rows}
    rows = [by_id[r.run_id] for r in runs if r.run_id in by_id]  # in seed order, as "seeds" lists them
    out = {"runs": len(rows), "seeds": [r.seed for r in runs], "responses": {}, "within_tolerance": True,
           "engines": [f"{r.get('driver') or '?'} driver, {r.get('threads') or '?'} thread(s)" for r in rows]}
    for t in job.targets:
        values = [number(r.get(t.name)) if r["status"] == "ok" else math.nan for r in rows
                  if t.name in plan[r["test"]][2]]
        ok = [v for v in values if math.isfinite(v)]
        mean = float(np.mean(ok)) if ok else None
        sd = float(np.std(ok, ddof=1)) if len(ok) > 1 else None
        within = bool(len(ok) == seeds and mean is not None and abs(mean - t.target) <= t.tolerance)
        se = sd / math.sqrt(len(ok)) if sd is not None else None
        # the resolution of the verification: a mean this uncertain may miss or hit the tolerance by chance
        consistent = bool(mean is not None and se is not None and abs(mean - t.target) <= t.tolerance + 2.0 * se)
        out["responses"][t.name] = {"values": [v if math.isfinite(v) else None for v in values], "mean": mean,
                                    "sd": sd, "se": se, "valid": len(ok), "target": t.target, "tolerance": t.tolerance,
                                    "within_tolerance": within, "consistent_within_2se": consistent}
        out["within_tolerance"] = out["within_tolerance"] and within
    return out


def _offsets(targets, quick: dict, ref: dict) -> dict:
    """Reference minus quick at one point, with the standard error of the difference."""
    out = {}
    for t in targets:
        q, r = quick.get(t.name, {}), ref["responses"][t.name]
        if q.get("mean") is None or r["mean"] is None:
            out[t.name] = {"mean": None, "se": None}
            continue
        se2 = 0.0
        for part, n in ((q, q.get("n")), (r, r["valid"])):
            if part.get("sd") is not None:
                se2 += part["sd"] ** 2 / (n or 1)
        out[t.name] = {"mean": float(r["mean"] - q["mean"]), "se": math.sqrt(se2)}
    return out


# ---- stage 4: report ------------------------------------------------------------------------------

def _f(value, spec=".3g"):
    return "-" if value is None else format(value, spec)


def _simulation_counts(log, report: dict) -> dict:
    kinds: dict = {}
    for r in log.rows:
        kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
    search = (report.get("search") or {}).get("runs") or 0
    quick = kinds.get("screen", 0) + search
    reference = kinds.get("reference", 0) + kinds.get("verification", 0)
    converged = kinds.get("converged", 0)
    wall = float(np.nansum([number(r.get("wall_s")) for r in log.rows]))
    return {"screen": kinds.get("screen", 0), "search": search, "reference": reference, "converged": converged,
            "quick_total": quick, "total": quick + reference + converged, "run_wall_s_this_folder": wall}


def factor_effects(job: _Job, point: dict | None) -> dict:
    """How much each factor moves the quick surrogate's mean: the range over the factor's
    search interval with the others at the optimum, and the share of the variance over the box
    each factor explains alone (first-order Sobol index, by binning 8,192 Sobol samples)."""
    from scipy.stats import qmc

    from soil_dem.stats.gp import Surrogate
    rows = _search_rows(job) + job_rows_screen(job)
    first = job.targets[0]
    x = np.array([[number(r[s.key]) for s in job.specs] for r in rows if r["status"] == "ok"])
    y = np.array([number(r.get(first.name)) for r in rows if r["status"] == "ok"])
    good = np.isfinite(y) & np.all(np.isfinite(x), axis=1) if len(y) else np.zeros(0, bool)
    if good.sum() < 5:
        return {}
    unit = job.box.to_unit(x[good])
    surrogate = Surrogate.fit(unit, y[good], seed=job.seed)
    k = len(job.specs)
    centre = job.box.to_unit(np.array([[point[s.key] for s in job.specs]]))[0] if point else np.full(k, 0.5)
    sample = qmc.Sobol(d=k, scramble=True, seed=job.seed).random(8192)
    mean, _ = surrogate.predict(sample)
    variance = float(np.var(mean))
    out = {}
    for i, s in enumerate(job.specs):
        line = np.tile(centre, (41, 1))
        line[:, i] = np.linspace(0, 1, 41)
        m, _ = surrogate.predict(line)
        bins = np.minimum((sample[:, i] * 16).astype(int), 15)
        cond = np.array([mean[bins == b].mean() for b in range(16)])
        out[s.name] = {"range_at_optimum": float(m.max() - m.min()),
                       "first_order_index": float(np.var(cond) / variance) if variance > 0 else 0.0,
                       "length_scale_unit": float(surrogate.length_scales[i])}
    return out


def job_rows_screen(job: _Job) -> list:
    from .campaign import RunLog
    return RunLog.open(job.out, [s.key for s in job.specs], []).of_kind("screen")


def _write_outputs(job: _Job, log, report: dict, preset: str) -> None:
    out = job.out
    point = report.get("optimum")
    report["factor_effects"] = factor_effects(job, point)
    cset = _consistent_set(job, report)
    if cset is not None:
        report["consistent_set"] = cset
    plot_screen(job, report["screen"], out / "screen.png")
    if point is not None and "materials" in next(iter(job.reference_plan.values()))[1]:
        write_material_toml(job, point, out / material_file(report), preset, report)
    atomic_write_json(out / "optimum.json", report)
    write_report(job, report, out / "report.md")


def _consistent_set(job: _Job, report: dict) -> dict | None:
    """Parameter sets whose *reference* response is within tolerance of the target: the quick
    surrogate's consistent set for the target minus the measured offset."""
    from soil_dem.stats.gp import Feasibility, consistent_set
    offset = {}
    if report.get("verification"):
        offset = {n: (v["mean"] or 0.0) for n, v in report["verification"]["offset"].items()}
    box_spec = report["screen"].get("search_box") or {s.key: (s.low, s.high) for s in job.specs}
    box, unit, rows, surrogates = _quick_fit(job, box_spec)
    if not rows or any(s is None for s in surrogates.values()):
        return None
    ok = np.array([r["status"] == "ok" for r in rows], bool)
    targets = {t.name: t.target - offset.get(t.name, 0.0) for t in job.targets}
    tolerances = {t.name: t.tolerance for t in job.targets}
    feasibility = [Feasibility(unit, ok, seed=job.seed)] if not ok.all() else []
    cs = consistent_set(box, surrogates, targets, tolerances, feasibility, seed=job.seed)
    result = cs.as_dict()
    result["quick_targets"] = targets
    samples = _consistent_samples(box, surrogates, targets, tolerances, feasibility, job.seed)
    result["n_plotted"] = int(len(samples))
    plot_corner(job, box, samples, report.get("optimum"), job.out / "consistent_set.png")
    return result


def _consistent_samples(box, surrogates, targets, tolerances, feasibility, seed: int) -> np.ndarray:
    from scipy.stats import qmc
    unit = qmc.Sobol(d=box.n_factors, scramble=True, seed=seed).random(8192)
    keep = np.ones(len(unit), bool)
    for n, s in surrogates.items():
        m, _ = s.predict(unit)
        keep &= np.abs(m - targets[n]) <= tolerances[n]
    for f in feasibility:
        keep &= f.probability(unit) >= 0.5
    return box.from_unit(unit[keep])


def plot_corner(job: _Job, box, samples: np.ndarray, point: dict | None, path: Path) -> None:
    """Pairwise scatter of the consistent parameter sets (real units, log axes for log factors)."""
    k = box.n_factors
    fig = figure((2.2 * k, 2.2 * k))
    for i in range(k):
        for j in range(k):
            ax = fig.add_subplot(k, k, i * k + j + 1)
            if i == j:
                if len(samples):
                    values = np.log10(samples[:, i]) if box.log_scale[i] else samples[:, i]
                    ax.hist(values, bins=20, color="tab:blue")
                ax.set_yticks([])
            elif len(samples):
                ax.scatter(samples[:, j], samples[:, i], s=2, alpha=0.4, color="tab:blue")
                if point is not None:
                    ax.plot(point[job.specs[j].key], point[job.specs[i].key], "r*", ms=9)
                if box.log_scale[j]:
                    ax.set_xscale("log")
                if box.log_scale[i]:
                    ax.set_yscale("log")
            if i == k - 1:
                ax.set_xlabel(box.names[j] + (" (log10)" if i == j and box.log_scale[j] else ""), fontsize=7)
            if j == 0 and i != j:
                ax.set_ylabel(box.names[i], fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"parameter sets consistent with the target ({len(samples)} of 8192 samples; red: verified)",
                 fontsize=9)
    save_png(fig, path, dpi=90)


def plot_screen(job: _Job, screen: dict, path: Path) -> None:
    """The screen map: the response against each factor, markers by status."""
    points = screen.get("points") or []
    if not points:
        return
    k = len(job.specs)
    response = screen["response"]
    fig = figure((3.2 * k, 3.2))
    markers = {"heap": ("o", "tab:blue"), "plug": ("s", "tab:red"), "clogged": ("x", "tab:purple"),
               "flat": ("v", "tab:orange"), "not_cleared": ("D", "tab:brown")}
    for i, s in enumerate(job.specs):
        ax = fig.add_subplot(1, k, i + 1)
        for status in sorted({p["status"] for p in points}):
            sel = [p for p in points if p["status"] == status]
            marker, colour = markers.get(status, ("+", "0.4"))
            ax.scatter([p[s.name] for p in sel], [p[response] if p[response] is not None else 0.0 for p in sel],
                       marker=marker, color=colour, label=status)
        ax.axhline(job.targets[0].target, color="0.5", ls="--", lw=0.8)
        if s.log_scale:
            ax.set_xscale("log")
        ax.set_xlabel(s.name, fontsize=8)
        if i == 0:
            ax.set_ylabel(f"{response} (0: no response)", fontsize=8)
            ax.legend(fontsize=7)
    fig.suptitle("screen: the quick test across the factor box", fontsize=9)
    save_png(fig, path, dpi=90)


def material_file(report: dict) -> str:
    """``calibrated.toml`` for a verified point; an unverified best point is ``best-unverified.toml``."""
    return "calibrated.toml" if report.get("calibrated") else "best-unverified.toml"


def write_material_toml(job: _Job, point: dict, path: Path, preset: str, report: dict) -> None:
    """The preset's materials and interactions with the calibrated values, as a TOML file."""
    base = copy.deepcopy(next(iter(job.reference_plan.values()))[1])
    from soil_dem.config import apply_overrides
    config = apply_overrides(base, point)
    lines = [f"# Calibrated by soil-dem calibrate ({preset}); verified: {report.get('calibrated')}",
             f"# {report.get('message', '')}", ""]
    for section in ("materials", "interactions"):
        for name, table in config[section].items():
            lines.append(f"[{section}.{name}]")
            for key, value in table.items():
                if value is None:
                    continue
                lines.append(f"{key} = {json.dumps(value)}")
            lines.append("")
    atomic_write_text(path, "\n".join(lines))


def write_report(job: _Job, report: dict, path: Path) -> None:
    conv = report.get("converged") or {}
    lines = [f"# Calibration report ({report['preset']}, pipeline: screen, search, reference verification"
             + (", converged check)" if report.get("converged_fidelity") else ")"), "",
             "Targets: " + "; ".join(f"{t['name']} = {t['target']:g} +- {t['tolerance']:g}" for t in report["responses"])
             + f"; quick fidelity `{report['fidelity']}`, reference fidelity `{report['reference_fidelity']}`"
             + (f", converged fidelity `{report['converged_fidelity']}`." if report.get("converged_fidelity") else "."),
             "", f"**{report['message']}**", ""]
    if conv.get("rounds"):
        lines += ["## Converged check" + ("" if conv["calibrated"] else " (NOT verified)"), "",
                  "| factor | value |", "|---|---|"]
        lines += [f"| {k} | {val:.5g} |" for k, val in conv["verification"]["point"].items()]
        for rnd in conv["rounds"]:
            vals = "; ".join(f"{n}: " + ", ".join(_f(x, '.2f') for x in r["values"]) + f" (mean {_f(r['mean'], '.3f')}, "
                             f"sd {_f(r['sd'], '.2f')}, se {_f(r['se'], '.2f')}; within: {'yes' if r['within_tolerance'] else 'no'})"
                             for n, r in rnd["reference"]["responses"].items())
            lines.append(f"\nConverged round {rnd['round'] + 1} ({rnd['how']}) at "
                         + ", ".join(f"{k} = {x:.4g}" for k, x in rnd["point"].items())
                         + f": {vals} (seeds {', '.join(map(str, _seeds(rnd)))}; "
                         + _engines_text(rnd) + ").")
        est = conv.get("estimate")
        if est is not None:
            lines.append(f"\nThe reference runs' straight line ({est['slope']:+.3g} per {'decade of ' if est['log10'] else ''}"
                         f"{est['factor']}) at the level of the {est['runs']} converged runs meets the target at "
                         f"{est['crossing']:.4g} (standard error {est['crossing_se']:.2g}"
                         f"{' decades' if est['log10'] else ''}).")
        lines.append("")
    elif conv.get("skipped"):
        lines += [f"Converged check: not run ({conv['skipped']}).", ""]
    if report.get("verification"):
        v = report["verification"]
        verified = report.get("reference_calibrated", report.get("calibrated"))
        lines += ["## Verified parameters (reference fidelity)" if verified else
                  "## Best parameters (NOT verified: outside the tolerance at the reference fidelity)", "",
                  "| factor | value |", "|---|---|"]
        lines += [f"| {k} | {val:.5g} |" for k, val in v["point"].items()]
        lines += ["", "| response | quick mean (sd, n) | reference mean (sd, seeds; se of the mean) | offset reference - quick (se) | within |",
                  "|---|---|---|---|---|"]
        for n, r in v["reference"]["responses"].items():
            q = v["quick"].get(n, {})
            o = v["offset"].get(n, {})
            lines.append(f"| {n} | {_f(q.get('mean'), '.3f')} ({_f(q.get('sd'), '.2f')}, {q.get('n') or q.get('source')}) | "
                         f"{_f(r['mean'], '.3f')} ({_f(r['sd'], '.2f')}, {r['valid']}; {_f(r.get('se'), '.2f')}) | {_f(o.get('mean'), '+.2f')} "
                         f"({_f(o.get('se'), '.2f')}) | {'yes' if r['within_tolerance'] else 'no'} |")
        for rnd in report.get("rounds", []):
            vals = "; ".join(f"{n}: " + ", ".join(_f(x, '.2f') for x in r["values"])
                             for n, r in rnd["reference"]["responses"].items())
            how = f" ({rnd['how']})" if rnd.get("how") else ""
            lines.append(f"\nReference round {rnd['round'] + 1}{how} at "
                         + ", ".join(f"{k} = {x:.4g}" for k, x in rnd["point"].items())
                         + f": {vals} (seeds {', '.join(map(str, _seeds(rnd)))}; "
                         + _engines_text(rnd) + ")." + _confirmation_text(rnd))
        for n, line in (report.get("line") or {}).items():
            per = "decade of " if line["log10"] else "unit of "
            on = ", ".join(map(str, line.get("round_numbers", [])))
            lines.append(f"\nThe line: the straight line through the {line['runs']} reference runs of the {line['rounds']} "
                         f"rounds on it ({on}), {n} against {'log10 ' if line['log10'] else ''}{line['factor']}: slope "
                         f"{line['slope']:.3g} +- {line['slope_se']:.2g} per {per}{line['factor']}, residual sd "
                         f"{line['residual_sd']:.2f}, lack of fit p = {line['lack_of_fit_p']:.2f}; at the best round's "
                         f"point {line['at_best_round']['mean']:.2f} +- {line['at_best_round']['se']:.2f}"
                         + (f"; it meets the target at {line['crossing']:.4g} ({line['crossing_low']:.4g}-"
                            f"{line['crossing_high']:.4g} within 2 standard errors){_beyond_text(line)}"
                            if line["crossing"] is not None else
                            "; its slope is not resolved (within 2 standard errors of 0)")
                         + ".  Information, not the verdict (`soil_dem.experiments.pipeline.line_summary`).")
        name = material_file(report)
        if (job.out / name).exists():
            what = "the calibrated soil" if report.get("calibrated") else "the best point, NOT verified"
            lines += ["", f"Material file of {what}: `{name}` (`soil-dem repose --config {name}`; in Python "
                      f"`soil_dem.material_set(soil_dem.load_toml('{name}'))`).", ""]
    s = report["screen"]
    lines += ["## Screen", "", f"{s['runs']} quick runs: " + ", ".join(f"{k}: {v}" for k, v in s["statuses"].items()) + ".",
              f" {s.get('message', '')}", "", "![screen](screen.png)", "",
              "| " + " | ".join([_spec_name(sp) for sp in report["factors"]] + ["status", s["response"]]) + " |",
              "|" + "---|" * (len(report["factors"]) + 2)]
    for p in s["points"]:
        lines.append("| " + " | ".join([f"{p[_spec_name(sp)]:.4g}" for sp in report["factors"]]
                                        + [p["status"], _f(p[s["response"]], ".2f")]) + " |")
    if report.get("search"):
        se = report["search"]
        lines += ["", "## Search (quick fidelity)", "", f"{se.get('runs')} runs of a budget of {se.get('budget')} "
                  f"(plus {se.get('prior_runs')} screen runs as prior data): {se.get('message')}"]
    cs = report.get("consistent_set")
    if cs:
        lines += ["", "## Parameter sets consistent with the target", "",
                  f"The quick surrogate's mean within tolerance of the target minus the measured offset on "
                  f"{100 * cs['fraction_of_box']:.3g}% of the search box ({cs['n_hits']} of {cs['n_samples']} samples).", ""]
        if cs["n_hits"]:
            lines += ["| factor | low | high |", "|---|---|---|"]
            lines += [f"| {n} | {r[0]:.4g} | {r[1]:.4g} |" for n, r in cs["ranges"].items()]
        lines += ["", "![consistent set](consistent_set.png)"]
    fe = report.get("factor_effects")
    if fe:
        lines += ["", "## Which factors matter (quick surrogate)", "",
                  "| factor | range of the angle over its interval, others at the optimum (deg) | share of the variance over the box (first-order index) |",
                  "|---|---|---|"]
        lines += [f"| {n} | {e['range_at_optimum']:.2f} | {e['first_order_index']:.2f} |" for n, e in fe.items()]
        top = max(fe, key=lambda n: fe[n]["first_order_index"])
        lines += ["", f"Here {top} matters most."]
        if report["responses"][0]["name"] == "angle_of_repose_deg":
            lines[-1] += (" In the paper's ANOVA (Table 5) static friction dominated (F = 153.7), then rolling "
                          "friction; its surface energies (3-15 J/m^2) lie where this engine's soil stands as a plug.")
    sims = report["simulations"]
    lines += ["", "## Cost", "", f"{sims['total']} simulations: {sims['screen']} screen, {sims['search']} search (quick), "
              f"{sims['reference']} reference, {sims.get('converged', 0)} converged; "
              f"wall time of this command {report['wall_s'] / 60:.1f} min."]
    budget = report.get("time_budget") or {}
    if budget.get("budget_min"):
        lines[-1] += (f" Time budget {budget['budget_min']:g} min (--time-budget-min), {budget['used_min']:.1f} used: "
                      + (budget["ran_out"] + "." if budget.get("ran_out") else "every round the job chose fitted."))
    atomic_write_text(path, "\n".join(lines) + "\n")


def _beyond_text(line: dict) -> str:
    if line.get("crossing_in_range") is not False:
        return ""
    low, high = line["factor_range"]
    return f", outside the factor's range {low:g}-{high:g}: this line does not reach the target"


def _engines_text(rnd: dict) -> str:
    """The engines a round's runs used, each once, with its count where the runs used several."""
    engines = rnd["reference"].get("engines", [])
    counts = {e: engines.count(e) for e in dict.fromkeys(engines)}
    if not counts:
        return "no runs"
    return next(iter(counts)) if len(counts) == 1 else "; ".join(f"{e} ({n} runs)" for e, n in counts.items())


def _confirmation_text(rnd: dict) -> str:
    c = rnd.get("confirmation")
    if not c:
        return ""
    sds = ", ".join(f"{n} {_f(v, '.2f')}" for n, v in c["pooled_sd"].items())
    return (f"  Confirmed before its verdict: {c['seeds']} seeds ({c['added']} added); a standard error of the mean "
            f"at most the tolerance needs {c['needed']} at the seeds' sd pooled over the rounds ({sds})"
            + (" (capped by --confirm-seeds)." if c["seeds"] < c["needed"] else "."))


def _spec_name(spec: dict) -> str:
    return FactorRange(spec["key"], spec["low"], spec["high"], spec["log_scale"]).name
