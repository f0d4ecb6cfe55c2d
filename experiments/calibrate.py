"""Calibration campaigns: design -> virtual funnel tests -> response surface -> ANOVA ->
bounded optimisation -> verification, with an honest report when the target is out of reach.

Choices where the brief is silent:
- ``--factors key=lo:hi`` gives the *extreme* levels of the design: +-alpha for a rotatable
  CCD (as the paper's Table 4, where 0.12..0.40 are the axial levels of restitution), +-1
  for face-centred, Box-Behnken, factorial and Plackett-Burman designs.  ``key=lo:hi:log``
  codes log10 of the factor.
- Replicate r of every design point uses the seed ``seed + r`` (common random numbers: the
  replicates of one point differ in the particle placement, the design points of one
  replicate share it, which sharpens the factor effects).  Verification runs use seeds
  ``seed + 1000 + k``.
- The surface is fitted to every replicate (not to the means), so pure error comes from the
  replicates.  A run whose heap is a cohesive plug or that produced no heap has no angle; it
  is excluded from the fit and counted in the report.
- A calibration is claimed only when the fitted optimum reaches the target within the
  tolerance, lies inside the box (not on a bound), and the observed responses bracket the
  target; otherwise the report says why and where to look next.
- A funnel that clogs gives no angle (status ``clogged``), like a plug or no heap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soil_dem.config import get_value
from soil_dem.io_utils import atomic_write_json, atomic_write_text
from soil_dem.stats import (
    Factor,
    box_behnken,
    central_composite,
    evaluate_point,
    interaction_terms,
    linear_terms,
    plackett_burman,
    quadratic_terms,
    rotatable_alpha,
    two_level_factorial,
)

from .campaign import (
    TEST_KEY,
    CampaignFolder,
    PlannedRun,
    check_output_folder,
    default_workers,
    execute,
    number,
    plan_tests,
    test_worker,
)
from .plotting import figure, save_png

PAPER_FACTORS = ("soil-soil.restitution=0.12:0.40,soil-soil.static_friction=0.05:0.25,"
                 "soil-soil.rolling_friction=0.10:0.30,soil-soil.surface_energy_j_m2=3:15")
DESIGNS = ("ccd", "ccf", "bbd", "factorial", "pb")


@dataclass(frozen=True)
class FactorRange:
    key: str  # configuration key, e.g. soil-soil.restitution
    low: float
    high: float
    log_scale: bool = False

    @property
    def name(self) -> str:
        return self.key.replace("soil-soil.", "").replace(".", "_")


def parse_factors(text: str) -> list[FactorRange]:
    specs = []
    for item in [t for t in text.split(",") if t.strip()]:
        key, sep, rng = item.partition("=")
        parts = rng.split(":")
        if not sep or len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
            raise ValueError(f"--factors: expected KEY=LOW:HIGH[:log], got {item!r}")
        try:
            low, high = float(parts[0]), float(parts[1])
        except ValueError:
            raise ValueError(f"--factors {item!r}: LOW and HIGH must be numbers") from None
        if not low < high:
            raise ValueError(f"--factors {key.strip()}: need LOW < HIGH, got {low}:{high}")
        log = len(parts) == 3
        if log and low <= 0:
            raise ValueError(f"--factors {key.strip()}: a log-scaled factor needs LOW > 0")
        specs.append(FactorRange(key.strip(), low, high, log))
    if len(specs) < 2:
        raise ValueError("--factors needs at least two factors")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError("--factors names the same factor twice")
    return specs


def coded_design(design: str, k: int, n_centre: int) -> tuple[np.ndarray, float, list]:
    """(coded matrix, coded level of LOW/HIGH, model terms) of a design."""
    if design == "ccd":
        return central_composite(k, "rotatable", n_centre), rotatable_alpha(k), quadratic_terms(k)
    if design == "ccf":
        return central_composite(k, "face", n_centre), 1.0, quadratic_terms(k)
    if design == "bbd":
        return box_behnken(k, n_centre), 1.0, quadratic_terms(k)
    if design == "factorial":
        return two_level_factorial(k), 1.0, interaction_terms(k)
    if design == "pb":
        n = 4 * math.ceil((k + 1) / 4)
        return plackett_burman(n, k), 1.0, linear_terms(k)
    raise ValueError(f"--design {design!r}: allowed {', '.join(DESIGNS)}")


def factor_objects(specs: list[FactorRange], extreme: float) -> list[Factor]:
    out = []
    for s in specs:
        if s.log_scale:
            lo, hi = math.log10(s.low), math.log10(s.high)
            out.append(Factor.from_centre_step(s.name, 10 ** ((lo + hi) / 2), (hi - lo) / (2 * extreme), True))
        else:
            out.append(Factor.from_centre_step(s.name, (s.low + s.high) / 2, (s.high - s.low) / (2 * extreme)))
    return out


def calibrate(*, preset: str = "saline-soil", design: str = "ccd", factors: str = PAPER_FACTORS,
              response: str = "angle_of_repose_deg", target: float = 36.6, tolerance: float = 0.45,
              replicates: int = 3, fidelity: str = "quick", workers: int | None = None,
              out: str | Path = "calibration", seed: int = 1, scheduler: str | None = None,
              overrides: list | None = None, verification_seeds: int = 3, n_centre: int = 3,
              alpha: float = 0.05, progress: bool = True) -> dict:
    if replicates < 1 or verification_seeds < 0:
        raise ValueError("--replicates must be >= 1 and --verification-seeds >= 0")
    check_target(target, tolerance)
    workers = check_workers(workers)
    out = check_output_folder(out)
    specs = parse_factors(factors)
    plan = plan_tests([response], specs, fidelity=fidelity, preset=preset, overrides=overrides, seed=seed)
    (name, (test, base, _)), = plan.items()
    coded, extreme, terms = coded_design(design, len(specs), n_centre)
    fac = factor_objects(specs, extreme)
    real = np.column_stack([f.decode(coded[:, i]) for i, f in enumerate(fac)])
    keys = [s.key for s in specs]
    runs = [PlannedRun(f"d{p:03d}r{r}", "design", seed + r, dict(zip(keys, map(float, real[p])), **{TEST_KEY: name}))
            for r in range(replicates) for p in range(len(real))]
    identity = {"strategy": "ccd", "design": design, "factors": [s.__dict__ for s in specs],
                "response": response, "target": target, "tolerance": tolerance, "replicates": replicates,
                "n_centre": n_centre, "seed": seed, "verification_seeds": verification_seeds, "alpha": alpha,
                "configs": {name: base}}
    with CampaignFolder(out, identity, {"preset": preset, "fidelity": fidelity, "test": name}) as folder:
        log = folder.run_log(keys, ["test", "test_status", *test.extra_columns])
        execute(runs, test_worker, (plan,), log, workers=workers, scheduler=scheduler,
                progress=progress, label="design runs")
        report = analyse_campaign(log, specs, fac, terms, response, target, tolerance, alpha, out, base)
        optimum = report.get("optimum_x")
        if optimum is not None and verification_seeds:
            vruns = [PlannedRun(f"v{k:02d}", "verification", seed + 1000 + k,
                             {**{key: float(optimum[s.name]) for key, s in zip(keys, specs)}, TEST_KEY: name})
                     for k in range(verification_seeds)]
            execute(vruns, test_worker, (plan,), log, workers=workers, scheduler=scheduler,
                    progress=progress, label="verification runs")
            report["verification"] = summarise_verification(log, keys, target, tolerance, out)
        write_report(out, report, specs, design, replicates, fidelity, preset)
    return report


def check_target(target: float, tolerance: float, what: str = "") -> None:
    """A finite target and a finite tolerance > 0 (``what``: the response, for the message)."""
    names = (f"--responses {what} target", f"--responses {what} tolerance") if what else ("--target", "--tolerance")
    if not (isinstance(target, (int, float)) and math.isfinite(target)):
        raise ValueError(f"{names[0]} {target!r}: must be a finite number")
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"{names[1]} {tolerance!r}: must be a finite number > 0")


def check_workers(workers: int | None) -> int:
    """The worker count (default: all cores); refuses 0 and negative counts."""
    if workers is None:
        return default_workers()
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"--workers {workers!r}: must be an integer >= 1")
    return workers


def analyse_campaign(log, specs, fac, terms, response, target, tolerance, alpha, out, base) -> dict:
    from soil_dem.stats import diagnose_target

    from .rsm_analysis import analyse
    rows = log.of_kind("design")
    x = np.array([[number(r[s.key]) for s in specs] for r in rows])
    y = np.array([number(r["response"]) if r["status"] == "ok" else math.nan for r in rows])
    statuses = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    report = {"target": target, "tolerance": tolerance, "runs": len(rows), "statuses": statuses,
              "wall_s_total": float(np.nansum([number(r["wall_s"]) for r in rows])),
              "observed_range": [float(np.nanmin(y)), float(np.nanmax(y))] if np.isfinite(y).any() else None}
    bounds = {f.name: (s.low, s.high) for f, s in zip(fac, specs)}
    bounds_list = [bounds[f.name] for f in fac]
    n_valid = int(np.isfinite(y).sum())
    if n_valid < len(terms) + 2:
        reach = diagnose_target(x, y, target, tolerance, factors=fac, bounds=bounds_list)
        report.update(calibrated=False, fitted=False, reach=reach.as_dict(),
                      message=(f"NOT calibrated: only {n_valid} of {len(rows)} runs gave an angle "
                               f"({', '.join(f'{k}: {v}' for k, v in statuses.items())}); too few to fit "
                               f"the {len(terms)}-term model. {reach.message} "
                               f"{_no_heap_advice(specs, statuses)}"))
        atomic_write_json(out / "optimum.json", report)
        return report
    result = analyse(x, y, fac, out, response_name=response, alpha=alpha, target=target,
                     tolerance=tolerance, bounds=bounds, echo=False, terms=terms)
    surface, table, opt = result["surface"], result["table"], result["optimum"]
    best = opt["optimum"]
    reach = opt["reach"]
    at_bound = best["at_bound"]
    within = abs(best["response"] - target) <= tolerance
    calibrated = bool(within and not at_bound and reach["brackets_target"])
    reasons = []
    if not within:
        reasons.append(f"the fitted surface comes no closer than {best['response']:.2f} to {target}")
    if at_bound:
        reasons.append("the optimum lies on the edge of the box (" + ", ".join(
            f"{k} at its {v} bound" for k, v in at_bound.items()) + ")")
    if not reach["brackets_target"]:
        reasons.append("the observed responses do not bracket the target")
    stated = _stated_point(base, specs)
    if stated is not None:
        flags = [f.log_scale for f in fac]
        assessment = evaluate_point(surface.predict_real, stated, bounds_list, target,
                                    [f.name for f in fac], flags, tolerance=None)
        report["stated_point"] = {"x": dict(zip([f.name for f in fac], map(float, stated))),
                                  "predicted": float(surface.predict_real(np.asarray(stated)[None])[0]),
                                  "message": assessment.message}
    report.update(
        fitted=True, calibrated=calibrated, optimum_x=best["x"], optimum_predicted=best["response"],
        at_bound=at_bound, reach=reach, ridge=opt["ridge"], statistics=result["summary"]["statistics"],
        significant_terms=result["summary"]["significant_terms"],
        equation_real=result["summary"]["equation_real"],
        anova=[r for r in table.records()],
        message=("calibrated: the fitted optimum reaches the target inside the box" if calibrated else
                 "NOT calibrated: " + "; ".join(reasons) + ". " + reach["message"]))
    atomic_write_json(out / "optimum.json", {k: v for k, v in report.items() if k != "anova"})
    plot_interactions(surface, fac, bounds_list, best["x"], report["significant_terms"], out, response)
    return report


def _no_heap_advice(specs, statuses) -> str:
    """Where to look when the virtual test mostly produced no heap."""
    blocked = sum(v for k, v in statuses.items() if k in ("clogged", "plug", "no_heap"))
    if not blocked:
        return ""
    cohesive = [s for s in specs if "surface_energy" in s.key]
    text = (f"{blocked} runs ended without a heap (the funnel clogged or the soil stood as a "
            "cohesive plug): the soil is too cohesive for this test over the whole box.")
    if cohesive:
        s = cohesive[0]
        low = s.low / 300.0 if s.low > 0 else 0.01
        text += (f" Look at much lower surface energy on a log scale, e.g. "
                 f"--factors ...,{s.key}={low:.3g}:{max(s.low, 1.0):.3g}:log.")
    return text + " A wider funnel outlet (--set funnel.outlet_diameter_m=...) may also let it flow."


def _stated_point(base, specs):
    """The preset's own values of the factors (for saline-soil: the paper's stated optimum)."""
    point = [get_value(base, s.key) for s in specs]
    if all(isinstance(v, (int, float)) and s.low <= v <= s.high for v, s in zip(point, specs)):
        return [float(v) for v in point]
    return None


def summarise_verification(log, keys, target, tolerance, out) -> dict:
    rows = log.of_kind("verification")
    values = np.array([number(r["response"]) if r["status"] == "ok" else math.nan for r in rows])
    lines = ["run_id,seed,status,response," + ",".join(keys)]
    for r in rows:
        lines.append(",".join([r["run_id"], str(r["seed"]), r["status"], str(r["response"])] +
                              [str(r[k]) for k in keys]))
    atomic_write_text(out / "verification.csv", "\n".join(lines) + "\n")
    ok = values[np.isfinite(values)]
    mean = float(ok.mean()) if ok.size else None
    sd = float(ok.std(ddof=1)) if ok.size > 1 else None
    return {"runs": len(rows), "valid": int(ok.size), "mean": mean, "sd": sd,
            "within_tolerance": bool(mean is not None and abs(mean - target) <= tolerance),
            "values": [None if not math.isfinite(v) else float(v) for v in values]}


def plot_interactions(surface, fac, bounds, optimum_x, significant, out, response) -> list:
    """Response surface + contour of every significant two-factor interaction (paper Fig. 11),
    the other factors held at the optimum."""
    names = [f.name for f in fac]
    files = []
    for term in significant:
        if ":" not in term:
            continue
        a, b = term.split(":")
        ia, ib = names.index(a), names.index(b)
        ga = np.linspace(*bounds[ia], 40)
        gb = np.linspace(*bounds[ib], 40)
        A, B = np.meshgrid(ga, gb)
        pts = np.tile([optimum_x[n] for n in names], (A.size, 1))
        pts[:, ia], pts[:, ib] = A.ravel(), B.ravel()
        Z = surface.predict_real(pts).reshape(A.shape)
        fig = figure((10.0, 4.2))
        ax3 = fig.add_subplot(1, 2, 1, projection="3d")
        ax3.plot_surface(A, B, Z, cmap="viridis")
        ax3.set_xlabel(a), ax3.set_ylabel(b), ax3.set_zlabel(response)
        ax = fig.add_subplot(1, 2, 2)
        cs = ax.contourf(A, B, Z, 20, cmap="viridis")
        fig.colorbar(cs, ax=ax, label=response)
        ax.set_xlabel(a), ax.set_ylabel(b)
        fig.suptitle(f"effect of {a} x {b} (others at the optimum)")
        path = out / f"surface_{a}_{b}.png"
        save_png(fig, path, dpi=90, tight=False)
        files.append(path.name)
    return files


def write_report(out: Path, report: dict, specs, design, replicates, fidelity, preset) -> None:
    lines = [f"# Calibration report ({preset}, {design.upper()}, {fidelity} fidelity)", "",
             f"Target: {report['target']} +- {report['tolerance']}", "",
             f"**{report['message']}**", "",
             "## Factors", "", "| factor | low | high | scale |", "|---|---|---|---|"]
    lines += [f"| {s.key} | {s.low:g} | {s.high:g} | {'log' if s.log_scale else 'linear'} |" for s in specs]
    lines += ["", "## Runs", "",
              f"{report['runs']} design runs ({replicates} replicates); statuses: " +
              ", ".join(f"{k}: {v}" for k, v in report["statuses"].items()) +
              f"; total simulation wall time {report['wall_s_total'] / 60:.1f} min.", ""]
    if report.get("observed_range"):
        lo, hi = report["observed_range"]
        lines.append(f"Observed responses: {lo:.2f} .. {hi:.2f}.")
    if report.get("fitted"):
        st = report["statistics"]
        lines += ["", "## Response surface", "", f"R^2 = {st.get('r2')}, adjusted {st.get('adj_r2')}, "
                  f"predicted {st.get('pred_r2')}.", "", f"`{report['equation_real']}`", "",
                  "Significant terms: " + (", ".join(report["significant_terms"]) or "none"), "",
                  "| source | SS | df | MS | F | p |", "|---|---|---|---|---|---|"]
        for r in report["anova"]:
            lines.append("| " + " | ".join(str(r[k]) if not isinstance(r[k], float) else f"{r[k]:.4g}"
                                           for k in ("source", "sum_of_squares", "df", "mean_square", "F", "p")) + " |")
        lines += ["", "## Optimum", "", "Closest approach of the fitted surface: " +
                  ", ".join(f"{k} = {v:.4g}" for k, v in report["optimum_x"].items()) +
                  f" -> predicted {report['optimum_predicted']:.2f}."]
        if report.get("stated_point"):
            sp = report["stated_point"]
            lines += ["", f"Preset's stated point {sp['x']}: predicted {sp['predicted']:.2f}. {sp['message']}"]
        lines += ["", "Plots: " + ", ".join(sorted(p.name for p in out.glob("surface_*.png")))]
    if report.get("verification"):
        v = report["verification"]
        lines += ["", "## Verification", "",
                  f"{v['valid']} of {v['runs']} verification runs gave an angle: mean {v['mean']}, sd {v['sd']}; "
                  f"{'within' if v['within_tolerance'] else 'NOT within'} {report['target']} +- {report['tolerance']}."]
    lines += ["", "## Where to look next", "", str(report["reach"].get("message", ""))]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
