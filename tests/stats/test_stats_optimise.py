"""Optimisation in a box, the target ridge, checking a stated optimum, reach diagnostics."""
from __future__ import annotations

import csv
import importlib.resources

import numpy as np
import pytest

from soil_dem.stats import (
    Factor,
    RealPolynomial,
    central_composite,
    decode,
    diagnose_target,
    evaluate_point,
    fit_real,
    minimise_response,
    parse_term,
    target_ridge,
)

TABLE4_FACTORS = ["restitution", "static_friction", "rolling_friction", "surface_energy"]
PAPER_CODING = {"A": (0.26, 0.07), "B": (0.15, 0.05), "C": (0.20, 0.05), "D": (9.0, 3.0)}
PAPER_BOUNDS = [(0.12, 0.40), (0.05, 0.30), (0.10, 0.45), (3.5, 14.5)]
PAPER_OPTIMUM = [0.262, 0.263, 0.234, 10.084]
EQ16_TERMS = ["A", "B", "C", "D", "A:C", "A:D", "B:C", "B:D", "B^2", "D^2"]


def paper_polynomial() -> RealPolynomial:
    path = importlib.resources.files("soil_dem") / "data" / "paper_table4_ccd_runs.csv"
    with path.open("r", encoding="utf-8") as stream:
        rows = list(csv.DictReader(stream))
    design = np.array([[float(r[c]) for c in TABLE4_FACTORS] for r in rows])
    response = np.array([float(r["response"]) for r in rows])
    factors = [Factor.from_centre_step(n, *PAPER_CODING[n]) for n in "ABCD"]
    return fit_real(design, response, factors).real_polynomial()


# ---- the paper's optimum ---------------------------------------------------------------
def test_eq16_minimum_is_at_a_corner_far_below_the_papers_optimum():
    """eq. 16 = the fit's real-unit equation without AB, CD, A^2, C^2 (as printed)."""
    eq16 = paper_polynomial().subset(EQ16_TERMS)
    optimum = minimise_response(eq16, PAPER_BOUNDS, names="ABCD")
    assert optimum.x == pytest.approx([0.40, 0.30, 0.45, 3.5])
    assert optimum.at_bound == {"A": "upper", "B": "upper", "C": "upper", "D": "lower"}
    # the fit's unrounded coefficients give 1.257 / 3.136; the printed, rounded ones 1.245 / 3.11
    assert optimum.response == pytest.approx(1.245, abs=0.03)
    stated = evaluate_point(eq16, PAPER_OPTIMUM, PAPER_BOUNDS, names="ABCD", optimum=optimum)
    assert stated.response == pytest.approx(3.11, abs=0.03)
    assert stated.inside_bounds
    assert not stated.is_local_minimum and not stated.is_global_minimum
    assert stated.gap_to_optimum > 1.5
    assert stated.projected_gradient_norm > 0.1
    assert "not a minimum" in stated.message


def test_printed_eq16_coefficients_give_the_quoted_values():
    printed = {"": 1.70, "A": 0.068, "B": 8.39, "C": 15.61, "D": -0.25, "A:C": -22.14, "A:D": 0.39,
               "B:C": -28.5, "B:D": 0.55, "B^2": -27.92, "D^2": 0.006}
    names = tuple("ABCD")
    eq16 = RealPolynomial(names, (False,) * 4, tuple(parse_term(t, names) for t in printed),
                          np.array(list(printed.values())))
    optimum = minimise_response(eq16, PAPER_BOUNDS, names=names)
    assert optimum.response == pytest.approx(1.245, abs=1e-3)
    assert optimum.x == pytest.approx([0.40, 0.30, 0.45, 3.5])
    assert eq16(np.array([PAPER_OPTIMUM]))[0] == pytest.approx(3.11, abs=5e-3)


@pytest.mark.slow
def test_papers_optimum_is_not_a_minimum_of_the_full_fit_either():
    full = paper_polynomial()
    stated = evaluate_point(full, PAPER_OPTIMUM, PAPER_BOUNDS, names="ABCD")
    assert not stated.is_local_minimum
    assert stated.optimum.response < stated.response - 1.0
    assert np.all(np.isfinite(stated.gradient))


# ---- the optimiser on functions with known answers -------------------------------------
def test_interior_minimum_of_a_bowl():
    bowl = lambda x: (x[:, 0] - 0.3) ** 2 + 4 * (x[:, 1] + 0.2) ** 2 + 1.0
    optimum = minimise_response(bowl, [(-1, 1), (-1, 1)])
    assert optimum.x == pytest.approx([0.3, -0.2], abs=1e-5)
    assert optimum.response == pytest.approx(1.0, abs=1e-9)
    assert optimum.at_bound == {}
    check = evaluate_point(bowl, [0.3, -0.2], [(-1, 1), (-1, 1)], optimum=optimum)
    assert check.is_local_minimum and check.is_global_minimum


@pytest.mark.slow
def test_multistart_finds_the_global_of_two_minima_and_flags_the_local_one():
    # minima near x = -0.8 (shallow) and x = +0.8 (deep); a search from 0 could go either way
    wells = lambda x: (x[:, 0] ** 2 - 0.64) ** 2 - 0.1 * x[:, 0] + 0.01 * x[:, 1] ** 2
    bounds = [(-1.5, 1.5), (-1, 1)]
    optimum = minimise_response(wells, bounds)
    assert optimum.x[0] > 0.7 and abs(optimum.x[1]) < 1e-4
    assert any(alt[0][0] < -0.7 for alt in optimum.alternatives)
    local = next(alt for alt in optimum.alternatives if alt[0][0] < -0.7)
    check = evaluate_point(wells, local[0], bounds, optimum=optimum)
    assert check.is_local_minimum and not check.is_global_minimum


def test_target_mode_and_log_scaled_search():
    # y depends on log10(E): target reached at E = 1e-3 inside [1e-5, 1e-1]
    response = lambda x: np.log10(x[:, 0]) + 0.0 * x[:, 1]
    optimum = minimise_response(response, [(1e-5, 1e-1), (0, 1)], target=-3.0, log_scale=[True, False])
    assert optimum.response == pytest.approx(-3.0, abs=1e-6)
    assert optimum.objective == pytest.approx(0.0, abs=1e-6)
    assert optimum.x[0] == pytest.approx(1e-3, rel=1e-5)


def test_ridge_lists_alternatives_within_tolerance():
    plane = lambda x: x[:, 0] + x[:, 1]
    ridge = target_ridge(plane, [(0, 1), (0, 1)], target=1.0, tolerance=0.02, names=["a", "b"])
    assert ridge.n_hits > 0 and 0 < ridge.fraction < 0.1
    assert np.all(np.abs(ridge.responses - 1.0) <= 0.02)
    assert np.all(np.abs(plane(ridge.points) - 1.0) <= 0.02)
    assert ridge.ranges["a"][0] < 0.1 and ridge.ranges["a"][1] > 0.9  # the whole diagonal
    assert len(ridge.clusters) == 1
    assert 2 <= len(ridge.points) <= 20


def test_ridge_separates_disjoint_branches_and_reports_misses():
    parabola = lambda x: (x[:, 0] - 0.5) ** 2 + 0 * x[:, 1]
    ridge = target_ridge(parabola, [(0, 1), (0, 1)], target=0.16, tolerance=0.01)
    assert len(ridge.clusters) == 2
    centres = sorted(c.representative["x1"] for c in ridge.clusters)
    assert centres[0] == pytest.approx(0.1, abs=0.03) and centres[1] == pytest.approx(0.9, abs=0.03)
    none = target_ridge(parabola, [(0, 1), (0, 1)], target=5.0, tolerance=0.01)
    assert none.n_hits == 0 and none.ranges == {}


# ---- target-out-of-reach diagnostics ---------------------------------------------------
FACTORS = [Factor("friction", 0.2, 0.4), Factor("energy", 2.0, 6.0)]


def linear_campaign(noise: float = 0.0, seed: int = 1):
    rng = np.random.default_rng(seed)
    design = decode(central_composite(2, "face", n_centre=3), FACTORS)
    coded = central_composite(2, "face", n_centre=3)
    response = 30.0 + 4.0 * coded[:, 0] + 1.0 * coded[:, 1] + rng.normal(0, noise, len(coded))
    return design, response


def test_target_above_the_box_points_up_and_widens_the_ranges():
    design, response = linear_campaign(0.05)
    result = diagnose_target(design, response, target=45.0, tolerance=0.5, factors=FACTORS)
    assert not result.brackets_target and not result.reachable
    assert result.at_bound == {"friction": "upper", "energy": "upper"}
    assert result.direction_coded[0] > 0.9 and result.direction_coded[1] > 0.1
    assert result.direction_real[0] > 0 and result.direction_real[1] > 0
    ranges = {s.name: s for s in result.suggested_ranges}
    assert ranges["friction"].high > 0.4 and ranges["friction"].low == pytest.approx(0.2)
    assert ranges["energy"].high > 6.0 and ranges["energy"].changed
    assert "do not bracket" in result.message and "friction up" in result.message
    assert result.as_dict()["suggested_ranges"][0]["name"] == "friction"


def test_reachable_target_keeps_the_ranges_and_failed_runs_are_counted():
    design, response = linear_campaign(0.05)
    response[[1, 4]] = np.nan  # two runs formed no heap
    result = diagnose_target(design, response, target=31.0, tolerance=0.2, factors=FACTORS)
    assert result.n_runs == 11 and result.n_valid == 9
    assert result.brackets_target and result.reachable
    assert not any(s.changed for s in result.suggested_ranges)
    assert abs(result.best_predicted - 31.0) <= 0.2
    assert "2 failed" in result.message and "within reach" in result.message


def test_lower_bound_extension_stays_positive_and_proposes_log_scale():
    factors = [Factor("stiffness", 1.0, 5.0), Factor("damping", 0.1, 0.3)]
    coded = central_composite(2, "face", n_centre=2)
    design = decode(coded, factors)
    response = 10.0 + 3.0 * coded[:, 0] + 0.0 * coded[:, 1]  # decreasing stiffness lowers y
    result = diagnose_target(design, response, target=-20.0, tolerance=0.1, factors=factors,
                             limits={"damping": (0.0, 1.0)})
    stiffness = next(s for s in result.suggested_ranges if s.name == "stiffness")
    assert result.at_bound["stiffness"] == "lower"
    assert 0.0 < stiffness.low < 1.0 and stiffness.high == 5.0
    assert stiffness.propose_log_scale
    assert "log scale" in result.message


def test_interior_turning_point_and_too_few_runs():
    coded = central_composite(2, "rotatable", n_centre=3)
    design = decode(coded, FACTORS)
    response = 5.0 - coded[:, 0] ** 2 - coded[:, 1] ** 2  # a cap: never above 5
    result = diagnose_target(design, response, target=8.0, tolerance=0.1, factors=FACTORS)
    assert not result.reachable and result.at_bound == {}
    assert not any(s.changed for s in result.suggested_ranges)
    assert "inside the box" in result.message

    sparse = np.full_like(response, np.nan)
    sparse[:2] = response[:2]  # only two runs succeeded: no surface can be fitted
    few = diagnose_target(design, sparse, target=8.0, tolerance=0.1, factors=FACTORS)
    assert few.model is None and few.best_x is None
    assert "Too few successful runs" in few.message
