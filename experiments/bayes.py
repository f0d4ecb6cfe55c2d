"""Sequential (Bayesian) calibration: ``soil-dem calibrate --strategy bayes``.

The same factors, bounds, responses, targets, fidelity, workers, seeds and output folder as
the CCD campaign (:mod:`soil_dem.experiments.calibrate`), but the runs are chosen one batch at a time:

1. a space-filling start: a Latin hypercube (centred-discrepancy optimised) of ``initial``
   points in the box (log10 axis for ``:log`` factors), plus ``initial_replicates`` more
   seeds at the point nearest the box centre, so that the noise model has replicate scatter;
2. then, per batch, one Gaussian process per response (scikit-learn, constant x ARD Matern
   5/2, see :mod:`soil_dem.stats.gp`) whose noise is the pooled replicate variance (every
   repeated point counts, verification triples included), and a GP classifier of "the run
   gave a response" (a funnel run that clogs or forms a cohesive plug has no angle: these
   runs are a *constraint*, not a number; no penalty value is invented for them);
3. the next ``batch`` points (default: one per worker, so every worker is busy) maximise the
   expected improvement of the normalised deviation ``S = sum_j w_j ((f_j - t_j)/tol_j)^2 /
   sum_j w_j`` times P(feasible) (``acquisition="ei"``) or the probability that every response
   is within its tolerance (``"pwt"``), chosen one after the other with the kriging believer;
4. verification: ``verification_seeds`` new seeds at the point that maximises the probability
   that their *mean* lands within tolerance (surrogate sd and noise / n both counted); it is
   run when that probability reaches ``verify_probability`` or when the budget left is just
   enough for one verification (unless even that probability is below 1 %: then the last
   runs search instead of verifying a hopeless point).  The campaign stops when a verified mean is within
   tolerance of every target (calibrated) or when ``budget`` simulations (everything:
   start, replicates, searches, verifications, every test) have been run.

Resumable exactly like the CCD: every run is a row of ``DIR/runs.csv``; every batch is
written to ``DIR/proposals.json`` before it is run, so a campaign killed mid-batch finishes
that batch and goes on with the same decisions.  Seeds: the n-th search/start run (in
proposal order) uses ``seed + n``; verification round r, seed j uses
``seed + 1000 + r * verification_seeds + j`` (round 0 = the CCD's verification seeds).

Several responses: each response belongs to a virtual test (:mod:`soil_dem.experiments.virtual_test`), every point
runs each test involved once per seed, and all responses of one test come from the same run.
The consistent set (every surrogate mean within its tolerance, P(feasible) >= 0.5) is
reported with its size, per-factor ranges and the surrogate sd there; with several responses
also how much each added response narrows it and the Pareto front of the normalised
deviations |f_j - t_j| / tol_j.  The weights ``w_j`` (``NAME=TARGET:TOL:WEIGHT``, default 1)
enter only the search objective ``S``: they say which response to improve first while no
point meets every tolerance.  The verification point (P(all verified means within tolerance)),
the consistent set and the front do not depend on them.

Target out of reach: the report says so when the surrogate finds no consistent point in the
box, and adds :func:`soil_dem.stats.diagnose_target` advice (fitted on the observed runs) on
which bounds to move.  When no run at all gives a response (e.g. the paper's surface energy
3-15 J/m^2, where every quick funnel run plugs) the search just fills the box until the
budget and the report lists the statuses.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.io_utils import atomic_write_json, atomic_write_text

from .calibrate import check_target, check_workers
from .campaign import (
    TEST_KEY,
    CampaignFolder,
    PlannedRun,
    RunLog,
    check_output_folder,
    execute,
    number,
    plan_tests,
    test_worker,
)

DEFAULT_BUDGET_PER_TEST = 15
MIN_LAST_VERIFY = 0.01  # below this P(verified), the last runs search rather than verify


# ---- responses and targets ----------------------------------------------------------------------

@dataclass(frozen=True)
class ResponseTarget:
    name: str
    target: float
    tolerance: float
    weight: float = 1.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def parse_responses(text: str) -> list[ResponseTarget]:
    """``NAME=TARGET:TOLERANCE[:WEIGHT],...`` (weight default 1)."""
    out = []
    for item in [t.strip() for t in text.split(",") if t.strip()]:
        name, sep, rest = item.partition("=")
        parts = rest.split(":")
        if not sep or len(parts) not in (2, 3):
            raise ValueError(f"--responses: expected NAME=TARGET:TOLERANCE[:WEIGHT], got {item!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"--responses {item!r}: TARGET, TOLERANCE and WEIGHT must be numbers") from None
        weight = values[2] if len(values) == 3 else 1.0
        if not values[1] > 0 or not weight > 0:
            raise ValueError(f"--responses {name.strip()}: tolerance and weight must be > 0")
        out.append(ResponseTarget(name.strip(), values[0], values[1], weight))
    if not out:
        raise ValueError("--responses names no response")
    if len({r.name for r in out}) != len(out):
        raise ValueError("--responses names the same response twice")
    return out


# ---- the campaign ----------------------------------------------------------------------------

@dataclass
class _Plan:
    specs: list  # FactorRange
    box: object  # soil_dem.stats.Box
    targets: list  # ResponseTarget
    tests: list  # test names, in order
    plan: dict  # test -> (VirtualTest, base config, keys)
    budget: int
    initial: int
    initial_replicates: int
    verification_seeds: int
    batch: int
    acquisition: str
    verify_probability: float
    seed: int
    keys: list = field(default_factory=list)
    prior: list = field(default_factory=list)  # runs made elsewhere (a screen): data, not budget

    @property
    def n_tests(self) -> int:
        return len(self.tests)

    def test_of(self, response: str) -> str:
        return next(name for name, (_, _, keys) in self.plan.items() if response in keys)


def bayes_calibrate(*, preset: str = "saline-soil", factors: str | None = None,
                    response: str = "angle_of_repose_deg", target: float = 36.6, tolerance: float = 0.45,
                    responses=None, fidelity: str = "quick", workers: int | None = None,
                    out: str | Path = "calibration", seed: int = 1, scheduler: str | None = None,
                    overrides: list | None = None, verification_seeds: int = 3, budget: int | None = None,
                    initial: int | None = None, initial_replicates: int = 1, batch: int | None = None,
                    acquisition: str = "ei", verify_probability: float = 0.5, progress: bool = True,
                    prior_runs: list | None = None, report_files: bool = True) -> dict:
    """Run (or resume) a sequential calibration campaign; returns the report dict.

    ``prior_runs``: run-log records made elsewhere (e.g. a screen of the box; same factor keys,
    ``test``, ``status`` and response columns) that the surrogates and the classifier learn from;
    they are not part of this campaign's budget, and with them ``initial`` may be 0 (no start
    design).  ``report_files=False`` leaves report.md, optimum.json and verification.csv unwritten
    (a caller that reports the whole calibration)."""
    from soil_dem.stats import Box

    from .calibrate import PAPER_FACTORS, parse_factors
    start_wall = time.perf_counter()
    out = Path(out)
    factors = factors or PAPER_FACTORS
    if isinstance(responses, str):
        responses = parse_responses(responses)
    targets = list(responses) if responses else [ResponseTarget(response, float(target), float(tolerance))]
    for t in targets:
        check_target(t.target, t.tolerance, t.name if responses else "")
    if acquisition not in ("ei", "pwt"):
        raise ValueError(f"--acquisition {acquisition!r}: allowed ei, pwt")
    if verification_seeds < 1:
        raise ValueError("--verification-seeds must be >= 1 for the bayes strategy (it stops on a verified mean)")
    if initial_replicates < 0:
        raise ValueError("--initial-replicates must be >= 0")
    if not 0 < verify_probability <= 1:
        raise ValueError("--verify-probability must be in (0, 1]")
    specs = parse_factors(factors)
    k = len(specs)
    plan = plan_tests([t.name for t in targets], specs, fidelity=fidelity, preset=preset,
                      overrides=overrides, seed=seed)
    tests = list(plan)
    prior = [dict(r) for r in (prior_runs or [])]
    initial = int(initial) if initial is not None else (0 if prior else max(k + 2, 4))
    budget = int(budget) if budget is not None else DEFAULT_BUDGET_PER_TEST * len(tests)
    need = (initial + initial_replicates + verification_seeds) * len(tests)
    if (initial < 2 and not (prior and initial == 0)) or budget < need:
        raise ValueError(f"--budget {budget} is too small: the start ({initial} points + {initial_replicates} "
                         f"replicates) and one verification ({verification_seeds} seeds) need {need} runs "
                         f"with {len(tests)} test(s)")
    workers = check_workers(workers)
    out = check_output_folder(out)
    batch = int(batch) if batch else max(int(workers), 1)
    box = Box.from_bounds([(s.low, s.high) for s in specs], [s.name for s in specs], [s.log_scale for s in specs])
    p = _Plan(specs, box, targets, tests, plan, budget, initial, initial_replicates, verification_seeds,
              batch, acquisition, float(verify_probability), int(seed), [s.key for s in specs], prior)
    identity = {"strategy": "bayes", "factors": [s.__dict__ for s in specs],
                "responses": [t.as_dict() for t in targets], "seed": seed, "budget": budget, "initial": initial,
                "initial_replicates": initial_replicates, "verification_seeds": verification_seeds,
                "acquisition": acquisition, "verify_probability": verify_probability,
                "configs": {n: plan[n][1] for n in tests},
                "prior_runs": sorted(str(r.get("run_id")) + ":" + str(r.get("status")) for r in prior)}
    folder = CampaignFolder(out, identity, {"preset": preset, "fidelity": fidelity, "tests": tests,
                                            "batch": batch})
    with folder:
        extra = ["test"] + [t.name for t in targets]
        for name in tests:
            extra += [c for c in ("test_status",) + plan[name][0].extra_columns if c not in extra]
        log = folder.run_log(p.keys, extra)
        proposals_path = out / "proposals.json"
        proposals = json.loads(proposals_path.read_text())["batches"] if proposals_path.exists() else []

        def status() -> str:
            return f"{len(log.rows)}/{budget} simulations of the budget" + _best_text(p, log)

        success = None
        index = 0
        while True:
            if index < len(proposals):
                batch_record = proposals[index]
            else:
                if _runs_used(proposals) >= budget:
                    break
                batch_record = _decide(p, log, proposals, index)
                if batch_record is None:
                    break
                proposals.append(batch_record)
                atomic_write_json(proposals_path, {"batches": proposals})
            run_specs = [PlannedRun(s["run_id"], s["kind"], int(s["seed"]), dict(s["point"]))
                         for s in batch_record["runs"]]
            execute(run_specs, test_worker, (plan,), log, workers=workers, scheduler=scheduler,
                    progress=progress, label=f"runs of batch {index} ({batch_record['kind']})", status=status)
            index += 1
            if batch_record.get("verification_round") is not None:
                verdict = _verification(p, log, batch_record)
                if verdict["within_tolerance"]:
                    success = verdict
                    break
        report = _final_report(p, log, proposals, success, out, preset, fidelity, start_wall, report_files)
    return report


def _best_text(p: _Plan, log: RunLog) -> str:
    """', best <response> <value> (target ...)' over the runs so far (first target)."""
    t = p.targets[0]
    values = [number(r.get(t.name)) for r in log.rows if r["status"] == "ok"]
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return ""
    best = min(values, key=lambda v: abs(v - t.target))
    return f", closest {t.name} {best:.4g} (target {t.target:g})"


def _runs_used(proposals) -> int:
    return sum(len(b["runs"]) for b in proposals)


def _suffix(p: _Plan, test: str) -> str:
    return "" if p.n_tests == 1 else f"-{test}"


def _point_runs(p: _Plan, stem: str, kind: str, seed: int, unit: np.ndarray) -> list:
    real = p.box.from_unit(np.clip(np.asarray(unit, float), 0.0, 1.0).reshape(1, -1))[0]
    point = {key: float(v) for key, v in zip(p.keys, real)}
    return [{"run_id": stem + _suffix(p, t), "kind": kind, "seed": int(seed), "point": dict(point, **{TEST_KEY: t})}
            for t in p.tests]


def _exploration_count(proposals) -> int:
    return sum(1 for b in proposals for r in b["runs"] if r["kind"] != "verification")


# ---- data out of runs.csv ---------------------------------------------------------------------

def _data(p: _Plan, log: RunLog):
    """Per response (unit x, y), per test (unit x, ok), and the rows, from the run log."""
    # in run-id order, not the order the runs finished in: the fits, and so every later decision, do
    # not depend on which worker was faster
    rows = sorted((r for r in p.prior + log.rows if r.get("test") in p.tests), key=lambda r: str(r["run_id"]))
    unit_of = {}
    for r in rows:
        real = np.array([number(r[k]) for k in p.keys])
        unit_of[r["run_id"]] = p.box.to_unit(real.reshape(1, -1))[0]
    per_response = {}
    for t in p.targets:
        test = p.test_of(t.name)
        sel = [r for r in rows if r["test"] == test]
        x = np.array([unit_of[r["run_id"]] for r in sel]).reshape(-1, len(p.keys))
        y = np.array([number(r.get(t.name)) if r["status"] == "ok" else math.nan for r in sel])
        per_response[t.name] = (x, y)
    per_test = {}
    for test in p.tests:
        sel = [r for r in rows if r["test"] == test]
        x = np.array([unit_of[r["run_id"]] for r in sel]).reshape(-1, len(p.keys))
        ok = np.array([r["status"] == "ok" for r in sel], bool)
        per_test[test] = (x, ok)
    return per_response, per_test, rows


@dataclass
class _Models:
    surrogates: dict  # response -> Surrogate (only those with enough data)
    feasibility: list  # Feasibility per test
    complete: bool  # every response has a surrogate

    def predict(self, unit, names):
        ms = [self.surrogates[n].predict(unit) for n in names]
        return np.column_stack([m for m, _ in ms]), np.column_stack([s for _, s in ms])

    def feasible(self, unit):
        unit = np.atleast_2d(unit)
        prob = np.ones(unit.shape[0])
        for f in self.feasibility:
            prob = prob * f.probability(unit)
        return prob


def _fit(p: _Plan, log: RunLog) -> _Models:
    from soil_dem.stats.gp import Feasibility, Surrogate
    per_response, per_test, _ = _data(p, log)
    surrogates = {}
    for t in p.targets:
        x, y = per_response[t.name]
        valid = np.isfinite(y)
        if valid.sum() >= 3 and np.unique(x[valid], axis=0).shape[0] >= 2:
            surrogates[t.name] = Surrogate.fit(x[valid], y[valid], seed=p.seed)
    feasibility = [Feasibility(x, ok, seed=p.seed) for x, ok in per_test.values() if ok.size]
    return _Models(surrogates, feasibility, len(surrogates) == len(p.targets))


def _verify_probability(p: _Plan, models: _Models):
    from soil_dem.stats.gp import probability_within
    names = [t.name for t in p.targets]
    targets = [t.target for t in p.targets]
    tols = [t.tolerance for t in p.targets]
    noise = np.array([models.surrogates[n].noise.variance for n in names])

    def prob(unit):
        m, s = models.predict(unit, names)
        sd = np.sqrt(s**2 + noise[None, :] / p.verification_seeds)
        return probability_within(m, sd, targets, tols) * models.feasible(unit)
    return prob


def _verification_candidate(p: _Plan, models: _Models):
    from soil_dem.stats.gp import maximise
    prob = _verify_probability(p, models)
    observed = np.unique(np.vstack([s.unit for s in models.surrogates.values()]), axis=0)
    u, v = maximise(prob, len(p.keys), seed=p.seed + 17, extra=observed)
    return u, v


def _decide(p: _Plan, log: RunLog, proposals: list, index: int):
    """The next batch (a dict stored in proposals.json), or None to stop."""
    from soil_dem.stats.gp import maximin_points, space_filling
    used = _runs_used(proposals)
    remaining = p.budget - used
    if remaining < p.n_tests:
        return None
    k = len(p.keys)
    n_explore = _exploration_count(proposals) // p.n_tests  # points run so far (search + start)
    if index == 0 and p.initial > 0:
        unit = space_filling(k, p.initial, p.seed)
        centre = int(np.argmin(np.linalg.norm(unit - 0.5, axis=1)))
        runs, n = [], 0
        for i, u in enumerate(unit):
            runs += _point_runs(p, f"i{i:02d}r0", "initial", p.seed + n, u)
            n += 1
        for r in range(p.initial_replicates):
            runs += _point_runs(p, f"i{centre:02d}r{r + 1}", "initial", p.seed + n, unit[centre])
            n += 1
        return {"index": 0, "kind": "initial", "runs": runs, "note": "Latin hypercube + centre replicates"}
    models = _fit(p, log)
    reserve = p.verification_seeds * p.n_tests
    rounds = sum(1 for b in proposals if b.get("verification_round") is not None)
    record = {"index": index}
    if models.complete:
        u_star, p_star = _verification_candidate(p, models)
        record["verification_candidate"] = {"unit": u_star.tolist(), "probability": float(p_star)}
        explore_room = (remaining - reserve) // p.n_tests
        q = min(p.batch, explore_room)
        # the last verification the budget allows is spent even on a long shot, but not on a
        # hopeless one (P < MIN_LAST_VERIFY): then the remaining runs search instead.  It goes as
        # soon as the room left cannot fill a whole search batch; that room searches beside it
        last = q < p.batch
        if remaining >= reserve and (p_star >= p.verify_probability or (last and p_star >= MIN_LAST_VERIFY)):
            runs = []
            for j in range(p.verification_seeds):
                runs += _point_runs(p, f"v{rounds}s{j}", "verification",
                                    p.seed + 1000 + rounds * p.verification_seeds + j, u_star)
            # keep every worker busy: search points beside the verification, up to the batch and on to a
            # whole number of rounds of the workers (3 seeds on 2 workers: one search run beside them)
            fill = max(p.batch - p.verification_seeds, 0)
            while (p.verification_seeds + fill) * p.n_tests % p.batch:
                fill += 1
            fill = min(fill, explore_room)
            if fill > 0:
                pts, _ = _propose(p, models, fill, index)
                for j, u in enumerate(pts):
                    runs += _point_runs(p, f"s{index:02d}p{j}", "search", p.seed + n_explore + j, u)
            record.update(kind="verification", verification_round=rounds, runs=runs,
                          reason=("P(verified mean within tolerance) = %.2f" % p_star) +
                                 (" >= %.2f" % p.verify_probability if p_star >= p.verify_probability
                                  else "; the budget left allows one verification only"))
            return record
        if q <= 0:  # cannot (or need not) verify any more: use what is left to search
            q = min(p.batch, remaining // p.n_tests)
        pts, acq = _propose(p, models, q, index)
        record.update(kind="search", acquisition=acq)
    else:
        q = min(p.batch, remaining // p.n_tests)
        existing = np.vstack([x for x, _ in _data(p, log)[1].values()]) if log.rows else np.empty((0, k))
        # fill the box, towards where runs gave a response if some did (classifier)
        weight = models.feasible if any(f.model is not None for f in models.feasibility) else None
        pts = maximin_points(existing, q, k, p.seed + index, weight)
        record.update(kind="search", note="too few responses for a surrogate: filling the box" +
                      (" where runs are likely to give one" if weight else ""))
    runs = []
    for j, u in enumerate(pts):
        runs += _point_runs(p, f"s{index:02d}p{j}", "search", p.seed + n_explore + j, u)
    record["runs"] = runs
    return record


def _propose(p: _Plan, models: _Models, count: int, index: int):
    from soil_dem.stats.gp import propose_batch
    names = [t.name for t in p.targets]
    pts, values = propose_batch([models.surrogates[n] for n in names], models.feasibility, count,
                                [t.target for t in p.targets], [t.tolerance for t in p.targets],
                                [t.weight for t in p.targets], p.acquisition, seed=p.seed + 31 * index,
                                k=len(p.keys))
    return pts, [float(v) for v in values]


def _verification(p: _Plan, log: RunLog, batch_record: dict) -> dict:
    ids = {r["run_id"] for r in batch_record["runs"] if r["kind"] == "verification"}
    rows = [r for r in log.rows if r["run_id"] in ids]
    point = next(r["point"] for r in batch_record["runs"] if r["kind"] == "verification")
    result = {"round": batch_record["verification_round"], "point": {s.name: point[s.key] for s in p.specs},
              "runs": len(rows), "responses": {}, "within_tolerance": True,
              "statuses": {}}
    for r in rows:
        result["statuses"][r["status"]] = result["statuses"].get(r["status"], 0) + 1
    for t in p.targets:
        test = p.test_of(t.name)
        values = [number(r.get(t.name)) if r["status"] == "ok" else math.nan for r in rows if r["test"] == test]
        ok = [v for v in values if math.isfinite(v)]
        complete = len(ok) == len(values) == p.verification_seeds
        mean = float(np.mean(ok)) if ok else None
        sd = float(np.std(ok, ddof=1)) if len(ok) > 1 else None
        within = bool(complete and mean is not None and abs(mean - t.target) <= t.tolerance)
        result["responses"][t.name] = {"values": [None if not math.isfinite(v) else v for v in values],
                                       "mean": mean, "sd": sd, "target": t.target, "tolerance": t.tolerance,
                                       "valid": len(ok), "within_tolerance": within}
        result["within_tolerance"] = result["within_tolerance"] and within
    result["runs_used_at_end"] = None
    return result


# ---- the report ----------------------------------------------------------------------------------

def _final_report(p: _Plan, log: RunLog, proposals: list, success, out: Path, preset: str, fidelity: str,
                  start_wall: float, report_files: bool = True) -> dict:
    from soil_dem.stats import diagnose_target
    from soil_dem.stats.gp import consistent_set, narrowing, pareto_front

    from .calibrate import factor_objects
    per_response, per_test, rows = _data(p, log)
    statuses = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    names = [t.name for t in p.targets]
    rounds = [_verification(p, log, b) for b in proposals if b.get("verification_round") is not None]
    used_at = 0
    for b in proposals:
        used_at += len(b["runs"])
        if b.get("verification_round") is not None:
            for v in rounds:
                if v["round"] == b["verification_round"]:
                    v["runs_used_at_end"] = used_at
    report = {"strategy": "bayes", "responses": [t.as_dict() for t in p.targets], "tests": p.tests,
              "budget": p.budget, "runs": len(rows) - len(p.prior), "prior_runs": len(p.prior),
              "batches": len(proposals), "statuses": statuses,
              "wall_s_total": float(np.nansum([number(r["wall_s"]) for r in rows])),
              "campaign_wall_s": time.perf_counter() - start_wall,
              "verification_rounds": rounds, "calibrated": bool(success)}
    if success:
        success = next(v for v in rounds if v["round"] == success["round"])
        report["verification"] = success
        report["runs_to_target"] = success["runs_used_at_end"]
    for t in p.targets:
        x, y = per_response[t.name]
        report.setdefault("observed", {})[t.name] = (
            {"range": [float(np.nanmin(y)), float(np.nanmax(y))], "valid": int(np.isfinite(y).sum()), "runs": int(y.size)}
            if np.isfinite(y).any() else {"range": None, "valid": 0, "runs": int(y.size)})
    # "where to look next" per response, from the observed runs (as the CCD report does)
    fac = factor_objects(p.specs, 1.0)
    bounds = [(s.low, s.high) for s in p.specs]
    reach = {}
    for t in p.targets:
        x, y = per_response[t.name]
        if x.shape[0] == 0:
            continue
        real = p.box.from_unit(x)
        try:
            reach[t.name] = diagnose_target(real, y, t.target, t.tolerance, factors=fac, bounds=bounds).as_dict()
        except Exception as exc:  # a report must never fail on advice
            reach[t.name] = {"message": f"diagnosis failed: {exc}", "reachable": None}
    report["reach"] = reach
    models = _fit(p, log) if rows else None
    cset = None
    if models is not None and models.complete:
        report["surrogates"] = {n: models.surrogates[n].describe(p.box.names) for n in names}
        u_star, p_star = _verification_candidate(p, models)
        m, s = models.predict(u_star[None], names)
        report["best_point"] = {"x": dict(zip(p.box.names, map(float, p.box.from_unit(u_star[None])[0]))),
                                "predicted": {n: {"mean": float(m[0, i]), "sd": float(s[0, i])} for i, n in enumerate(names)},
                                "probability_verified": float(p_star),
                                "feasible_probability": float(models.feasible(u_star[None])[0])}
        sur = models.surrogates
        tg = {t.name: t.target for t in p.targets}
        tol = {t.name: t.tolerance for t in p.targets}
        report["surrogate_range"], report["feasible_fraction"] = _surrogate_range(p, models, names)
        cset = consistent_set(p.box, sur, tg, tol, models.feasibility, seed=p.seed)
        report["consistent_set"] = cset.as_dict()
        if len(names) > 1:
            report["narrowing"] = narrowing(p.box, sur, tg, tol, models.feasibility, seed=p.seed)
            from scipy.stats import qmc
            unit = qmc.Sobol(d=len(p.keys), scramble=True, seed=p.seed).random(2048)
            mm, ss = models.predict(unit, names)
            dev = np.abs(mm - np.array([tg[n] for n in names])) / np.array([tol[n] for n in names])
            feas = models.feasible(unit) >= 0.5
            unit, dev, mm, ss = unit[feas], dev[feas], mm[feas], ss[feas]
            front = pareto_front(dev) if dev.size else np.array([], int)
            order = front[np.argsort(np.max(dev[front], axis=1))][:15] if front.size else front
            report["pareto_front"] = [
                dict({f: float(v) for f, v in zip(p.box.names, p.box.from_unit(unit[i:i + 1])[0])},
                     **{n: {"mean": float(mm[i, j]), "sd": float(ss[i, j]), "deviation_over_tolerance": float(dev[i, j])}
                        for j, n in enumerate(names)}) for i in order]
            report["pareto_front_size"] = int(front.size)
    report["message"] = _message(p, report, cset, statuses, len(rows))
    if report_files:
        _write_verification_csv(p, log, out)
        atomic_write_json(out / "optimum.json", report)
        _write_report(out, report, p, preset, fidelity)
    return report


def _surrogate_range(p: _Plan, models: _Models, names: list):
    """Span of each surrogate mean over the part of the box likely to give a response."""
    from scipy.stats import qmc
    unit = qmc.Sobol(d=len(p.keys), scramble=True, seed=p.seed).random(4096)
    feasible = models.feasible(unit) >= 0.5
    out = {}
    if feasible.any():
        m, _ = models.predict(unit[feasible], names)
        real = p.box.from_unit(unit[feasible])
        for j, n in enumerate(names):
            lo, hi = int(np.argmin(m[:, j])), int(np.argmax(m[:, j]))
            out[n] = {"min": float(m[lo, j]), "max": float(m[hi, j]),
                      "at_min": dict(zip(p.box.names, map(float, real[lo]))),
                      "at_max": dict(zip(p.box.names, map(float, real[hi]))),
                      "bounds_at_max": p.box.bound_status(real[hi]),
                      "bounds_at_min": p.box.bound_status(real[lo])}
    return out, float(feasible.mean())


def _message(p: _Plan, report: dict, cset, statuses: dict, n_runs: int) -> str:
    status_text = ", ".join(f"{k}: {v}" for k, v in statuses.items())
    if report["calibrated"]:
        v = report["verification"]
        parts = [f"{n} {r['mean']:.4g} (target {r['target']:g} +- {r['tolerance']:g})" for n, r in v["responses"].items()]
        where = ", ".join(f"{n} = {x:.4g}" for n, x in v["point"].items())
        return (f"calibrated: the verified mean of {p.verification_seeds} seeds at ({where}) is within tolerance: "
                + "; ".join(parts) + f", after {v['runs_used_at_end']} of {p.budget} runs")
    valid_any = any(o["valid"] for o in report["observed"].values())
    if not valid_any:
        advice = " ".join(r.get("message", "") for r in report["reach"].values())
        return (f"NOT calibrated: target out of reach in this box: none of the {n_runs} runs gave a response "
                f"({status_text}). {advice}").strip()
    reasons = []
    if report["verification_rounds"]:
        last = report["verification_rounds"][-1]
        parts = [f"{n} mean {r['mean']:.4g}" if r["mean"] is not None else f"{n}: {r['valid']} valid"
                 for n, r in last["responses"].items()]
        reasons.append(f"{len(report['verification_rounds'])} verification round(s) missed (last: " + "; ".join(parts) + ")")
    else:
        reasons.append("no point was promising enough to verify")
    if cset is None:
        reasons.append("too few runs gave a response to fit a surrogate for every response")
    elif cset.n_hits == 0:
        spans = []
        for t in p.targets:
            r = report.get("surrogate_range", {}).get(t.name)
            if r:
                side = "max" if r["max"] < t.target else "min"
                edge = r[f"bounds_at_{side}"]
                spans.append(f"{t.name} {r['min']:.4g}..{r['max']:.4g} (target {t.target:g}; the {side} at " +
                             ", ".join(f"{n}={v:.4g}" for n, v in r[f"at_{side}"].items()) +
                             (", on the " + ", ".join(f"{n} {b}" for n, b in edge.items()) + " bound" if edge else "") + ")")
        reasons.append("the surrogate finds no parameter set in the box within tolerance: target out of reach" +
                       (f"; its means span {'; '.join(spans)} over the {100 * report['feasible_fraction']:.2g}% "
                        "of the box likely to give a response" if spans else ""))
    else:
        reasons.append(f"the surrogate puts {100 * cset.fraction:.2g}% of the box within tolerance, so more runs may "
                       "reach it")
    advice = " ".join(f"[{n}] {r.get('message', '')}" for n, r in report["reach"].items()
                      if r.get("reachable") is False)
    return (f"NOT calibrated within the budget of {p.budget} runs ({n_runs} run; {status_text}): "
            + "; ".join(reasons) + ". " + advice).strip()


def _write_verification_csv(p: _Plan, log: RunLog, out: Path) -> None:
    rows = log.of_kind("verification")
    names = [t.name for t in p.targets]
    lines = ["run_id,test,seed,status," + ",".join(names) + "," + ",".join(p.keys)]
    for r in rows:
        lines.append(",".join([r["run_id"], r.get("test", ""), str(r["seed"]), r["status"]] +
                              [str(r.get(n, "")) for n in names] + [str(r[k]) for k in p.keys]))
    atomic_write_text(out / "verification.csv", "\n".join(lines) + "\n")


def _fmt(v, digits=4):
    return "-" if v is None else f"{v:.{digits}g}"


def _write_report(out: Path, report: dict, p: _Plan, preset: str, fidelity: str) -> None:
    lines = [f"# Calibration report ({preset}, sequential / Bayesian, {fidelity} fidelity)", "",
             "Targets: " + "; ".join(f"{t.name} = {t.target:g} +- {t.tolerance:g} (weight {t.weight:g}, "
                                      f"{p.test_of(t.name)} test)" for t in p.targets), "",
             f"**{report['message']}**", "",
             "## Factors", "", "| factor | low | high | scale |", "|---|---|---|---|"]
    lines += [f"| {s.key} | {s.low:g} | {s.high:g} | {'log' if s.log_scale else 'linear'} |" for s in p.specs]
    lines += ["", "## Runs", "",
              f"{report['runs']} of a budget of {report['budget']} simulations in {report['batches']} batches "
              f"(start: {p.initial} Latin-hypercube points + {p.initial_replicates} centre replicates; batches of "
              f"{p.batch}; acquisition {p.acquisition}); statuses: " +
              ", ".join(f"{k}: {v}" for k, v in report["statuses"].items()) +
              f"; total simulation wall time {report['wall_s_total'] / 60:.1f} min.", ""]
    for n, o in report["observed"].items():
        if o["range"]:
            lines.append(f"- {n}: {o['valid']} of {o['runs']} runs gave a value, {o['range'][0]:.4g} .. {o['range'][1]:.4g}")
        else:
            lines.append(f"- {n}: none of {o['runs']} runs gave a value")
    if report["verification_rounds"]:
        lines += ["", "## Verification", "", "| round | point | response | values | mean | sd | within |", "|---|---|---|---|---|---|---|"]
        for v in report["verification_rounds"]:
            where = ", ".join(f"{n}={x:.4g}" for n, x in v["point"].items())
            for n, r in v["responses"].items():
                vals = ", ".join(_fmt(x) for x in r["values"])
                lines.append(f"| {v['round']} | {where} | {n} | {vals} | {_fmt(r['mean'])} | {_fmt(r['sd'])} | "
                             f"{'yes' if r['within_tolerance'] else 'no'} |")
    if report.get("surrogates"):
        lines += ["", "## Surrogate", ""]
        for n, d in report["surrogates"].items():
            ls = ", ".join(f"{f} {v:.3g}" for f, v in d["length_scales_unit"].items())
            lines.append(f"- {n}: noise sd {d['noise']['sd']:.3g} ({d['noise']['source']}, {d['noise']['df']} df); "
                         f"length scales (unit box, short = influential): {ls}")
        for n, r in report.get("surrogate_range", {}).items():
            lines.append(f"- {n}: surrogate mean {r['min']:.4g} .. {r['max']:.4g} over the "
                         f"{100 * report['feasible_fraction']:.3g}% of the box where P(response) >= 0.5")
        bp = report["best_point"]
        lines += ["", "Best point for a verification: " + ", ".join(f"{f} = {v:.4g}" for f, v in bp["x"].items()) +
                  " -> " + "; ".join(f"{n} {d['mean']:.4g} +- {d['sd']:.2g}" for n, d in bp["predicted"].items()) +
                  f" (P(verified mean within tolerance) = {bp['probability_verified']:.2f})."]
    cs = report.get("consistent_set")
    if cs:
        lines += ["", "## Parameter sets consistent with the target(s)", "",
                  f"Surrogate mean of every response within tolerance (and P(response) >= 0.5) on "
                  f"{100 * cs['fraction_of_box']:.3g}% of the box ({cs['n_hits']} of {cs['n_samples']} Sobol samples); "
                  f"P(within tolerance) >= 0.5 counting the surrogate's uncertainty on {100 * cs['probable_fraction_of_box']:.3g}%."]
        if cs["n_hits"]:
            lines += ["", "| factor | low | high |", "|---|---|---|"]
            lines += [f"| {f} | {r[0]:.4g} | {r[1]:.4g} |" for f, r in cs["ranges"].items()]
            lines += ["", "Surrogate sd on the set: " + "; ".join(
                f"{n} mean {cs['surrogate_sd_mean'][n]:.3g}, max {cs['surrogate_sd_max'][n]:.3g}" for n in cs["surrogate_sd_mean"]),
                "", f"{len(cs['clusters'])} connected part(s). Spread-out members:", ""]
            head = list(p.box.names) + [t.name for t in p.targets]
            lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            for pt in cs["points"]:
                lines.append("| " + " | ".join([f"{pt[f]:.4g}" for f in p.box.names] +
                                               [f"{pt[t.name]['mean']:.4g} +- {pt[t.name]['sd']:.2g}" for t in p.targets]) + " |")
    if report.get("narrowing"):
        lines += ["", "## How much each response narrows the set", "", "| responses | kind | fraction of box | shrink |", "|---|---|---|---|"]
        for r in report["narrowing"]:
            lines.append(f"| {' + '.join(r['responses'])} | {r['kind']} | {100 * r['fraction_of_box']:.3g}% | "
                         f"{_fmt(r.get('shrink_factor'), 3)} |")
    if report.get("pareto_front"):
        lines += ["", f"## Pareto front of |f - target| / tolerance ({report['pareto_front_size']} non-dominated "
                      "samples; the best 15 by their worst response)", ""]
        head = list(p.box.names) + [t.name for t in p.targets]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for pt in report["pareto_front"]:
            lines.append("| " + " | ".join([f"{pt[f]:.4g}" for f in p.box.names] +
                                           [f"{pt[t.name]['mean']:.4g} ({pt[t.name]['deviation_over_tolerance']:.2f} tol)"
                                            for t in p.targets]) + " |")
    lines += ["", "## Where to look next", ""]
    for n, r in report["reach"].items():
        lines.append(f"- {n}: {r.get('message', '')}")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
