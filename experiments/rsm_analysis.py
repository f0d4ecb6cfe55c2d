"""Response-surface analysis of a design table (the library behind ``soil-dem rsm`` and the
CCD calibration): read the table, fit the quadratic model, the Design-Expert style ANOVA, the
coefficients in coded and real units and, with a target, the parameter sets that reach it;
write them as CSV / JSON."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from soil_dem.io_utils import atomic_write_json, atomic_write_text
from soil_dem.stats import (
    Factor,
    backward_eliminate,
    diagnose_target,
    fit_real,
    minimise_response,
    target_ridge,
)

__all__ = ["analyse", "read_table", "MAX_VALUE"]


MAX_VALUE = 1e12  # larger table values overflow the sums of squares


def read_table(path: Path, columns: list[str], response: str) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"no table {path}")
    with path.open(newline="", encoding="utf-8") as stream:
        reader = csv.DictReader(stream)
        header = reader.fieldnames or []
        missing = [c for c in columns + [response] if c not in header]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}; the table has {header}")
        rows = list(reader)
    if not rows:
        raise ValueError(f"{path}: no rows")

    def number(text: str | None, column: str, line: int, allow_missing: bool) -> float:
        text = (text or "").strip()
        if text == "" or text.lower() in ("nan", "na"):
            if allow_missing:
                return math.nan
            raise ValueError(f"{path}: row {line} has no value for factor {column!r}")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{path}: row {line}, column {column!r}: {text!r} is not a number") from None
        if not math.isfinite(value) or abs(value) > MAX_VALUE:
            raise ValueError(f"{path}: row {line}, column {column!r}: {text!r} is not a finite number of "
                             f"magnitude <= {MAX_VALUE:g} (leave the cell empty for a failed run)")
        return value

    design = np.array(
        [[number(r[c], c, i + 2, False) for c in columns] for i, r in enumerate(rows)], dtype=float
    )
    values = np.array([number(r[response], response, i + 2, True) for i, r in enumerate(rows)])
    return design, values


def _csv(header: list[str], rows: list[list]) -> str:
    def cell(value) -> str:
        if isinstance(value, (float, np.floating)):
            return "" if not math.isfinite(value) else repr(float(value))
        return str(value)

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([cell(v) for v in row])
    return buffer.getvalue()


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None



def analyse(design: np.ndarray, response: np.ndarray, factors: list[Factor], out: Path, *,
            response_name: str, eliminate: bool = False, alpha: float = 0.05,
            target: float | None = None, tolerance: float | None = None,
            bounds: dict | None = None, summary_extra: dict | None = None,
            coding_source: dict | None = None, echo: bool = True, terms=None) -> dict:
    """Fit, analyse and (with a target) optimise; write anova.csv, coefficients.csv,
    summary.json (and optimum.json).  Shared by ``soil-dem rsm`` and the calibration
    campaigns.  Returns the surface, the ANOVA table, the summary and the optimum result."""
    columns = [f.name for f in factors]
    coding_source = coding_source or {f.name: "given" for f in factors}
    bounds = bounds or {}
    surface = fit_real(design, response, factors, terms=terms)
    full_terms = surface.term_names
    if eliminate:
        surface = backward_eliminate(surface, alpha=alpha)
    table = surface.anova()
    polynomial = surface.real_polynomial()

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        out / "anova.csv",
        _csv(
            ["source", "sum_of_squares", "df", "mean_square", "F", "p"],
            [[r.source, r.sum_of_squares, r.df, r.mean_square, r.F, r.p] for r in table.rows],
        ),
    )
    coded = dict(zip(surface.term_names, surface.coefficients))
    real = polynomial.as_dict()
    names_in_order = surface.term_names + [n for n in real if n not in coded]
    atomic_write_text(
        out / "coefficients.csv",
        _csv(
            ["term", "coded", "real"],
            [[n, coded.get(n, math.nan), real.get(n, math.nan)] for n in names_in_order],
        ),
    )
    significant = [
        r.source for r in table.rows
        if r.source in coded and math.isfinite(r.p) and r.p <= alpha
    ]
    summary = {
        "response": response_name,
        "n_runs": int(response.size),
        "n_used": int(np.isfinite(response).sum()),
        "coding": [dict(f.describe(), source=coding_source[f.name]) for f in factors],
        "terms": surface.term_names,
        "full_model_terms": full_terms,
        "eliminated": list(surface.eliminated),
        "significant_terms": significant,
        "alpha": alpha,
        "statistics": {k: _finite_or_none(v) for k, v in table.statistics().items()},
        "equation_coded": surface.coded_equation(response_name),
        "equation_real": polynomial.equation(response_name),
    }
    summary.update(summary_extra or {})
    atomic_write_json(out / "summary.json", summary)

    result = None
    if echo:
        print(f"ANOVA for the {'reduced' if surface.eliminated else 'full'} quadratic model of {response_name}")
        print(table.format())
        if surface.eliminated:
            print("Eliminated (p > %g): %s" % (alpha, ", ".join(surface.eliminated)))
        print(summary["equation_coded"])
        print(summary["equation_real"])

    if target is not None:
        bounds = [
            bounds.get(name, (float(np.min(design[:, i])), float(np.max(design[:, i]))))
            for i, name in enumerate(columns)
        ]
        if tolerance is None:
            tolerance = table.std_dev if math.isfinite(table.std_dev) else 0.01 * abs(target)
        flags = [f.log_scale for f in factors]
        optimum = minimise_response(surface.predict_real, bounds, target, columns, flags)
        ridge = target_ridge(surface.predict_real, bounds, target, tolerance, columns, flags)
        reach = diagnose_target(
            design, response, target, tolerance, factors=factors, bounds=bounds, surface=surface
        )
        result = {
            "target": target,
            "tolerance": tolerance,
            "bounds": {n: list(b) for n, b in zip(columns, bounds)},
            "optimum": optimum.as_dict(),
            "ridge": ridge.as_dict(),
            "reach": reach.as_dict(),
        }
        atomic_write_json(out / "optimum.json", result)
        point = ", ".join(f"{n}={v:.6g}" for n, v in optimum.point().items())
        if echo:
            print(f"Closest to {target:g}: {response_name} = {optimum.response:.6g} at ({point})")
        if ridge.n_hits and echo:
            spans = "; ".join(f"{n} {lo:.4g}-{hi:.4g}" for n, (lo, hi) in ridge.ranges.items())
            print(f"Within +-{tolerance:.3g} of the target ({ridge.fraction:.1%} of the box): {spans}")
        if echo:
            print(reach.message)
    return {"surface": surface, "table": table, "summary": summary, "optimum": result}
