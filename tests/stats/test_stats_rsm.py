"""Response-surface fit and ANOVA: the paper's Table 5 and eq. 16, and a statsmodels cross-check."""
from __future__ import annotations

import csv
import importlib.resources

import numpy as np
import pytest

from soil_dem.stats import (
    Factor,
    backward_eliminate,
    central_composite,
    code,
    fit_real,
    fit_response_surface,
    infer_ccd_factors,
    parse_term,
    two_level_factorial,
)
from soil_dem.stats.terms import is_contained

LETTERS = "ABCD"
TABLE4_FACTORS = ["restitution", "static_friction", "rolling_friction", "surface_energy"]
PAPER_CODING = {  # the coding stated with the paper: A=(x-0.26)/0.07, B=(x-0.15)/0.05 ...
    "restitution": (0.26, 0.07),
    "static_friction": (0.15, 0.05),
    "rolling_friction": (0.20, 0.05),
    "surface_energy": (9.0, 3.0),
}


def load_table4() -> tuple[np.ndarray, np.ndarray]:
    path = importlib.resources.files("soil_dem") / "data" / "paper_table4_ccd_runs.csv"
    with path.open("r", encoding="utf-8") as stream:
        rows = list(csv.DictReader(stream))
    design = np.array([[float(r[c]) for c in TABLE4_FACTORS] for r in rows])
    return design, np.array([float(r["response"]) for r in rows])


def paper_surface():
    design, response = load_table4()
    factors = [
        Factor.from_centre_step(letter, *PAPER_CODING[name]) for letter, name in zip(LETTERS, TABLE4_FACTORS)
    ]
    return fit_real(design, response, factors)


def paper_name(source: str) -> str:
    """Table 5 spells A:B as AB and A^2 as A2."""
    return source.replace(":", "").replace("^2", "2")


def load_table5() -> list[dict]:
    path = importlib.resources.files("soil_dem") / "data" / "paper_table5_anova.csv"
    with path.open("r", encoding="utf-8") as stream:
        return list(csv.DictReader(stream))


def assert_printed(value: float, printed: str, what: str) -> None:
    """``value`` rounds to ``printed`` (at its printed number of decimals); '<0.0001' is a bound."""
    printed = printed.strip()
    if printed.startswith("<"):
        assert value < float(printed[1:]), f"{what}: {value} not {printed}"
        return
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    assert abs(value - float(printed)) <= 0.5 * 10.0 ** -decimals + 1e-12, f"{what}: {value} vs printed {printed}"


def test_anova_reproduces_every_row_of_table5():
    table = paper_surface().anova()
    mine = {paper_name(row.source): row for row in table.rows}
    rows = load_table5()
    assert [r["source"] for r in rows] == [paper_name(s) for s in table.sources]
    for printed in rows:
        row = mine[printed["source"]]
        assert row.df == int(printed["df"]), printed["source"]
        assert_printed(row.sum_of_squares, printed["sum_of_squares"], f"SS {printed['source']}")
        for column in ("F", "p"):
            if printed[column].strip():
                assert_printed(getattr(row, column), printed[column], f"{column} {printed['source']}")
            else:
                assert not np.isfinite(getattr(row, column)), f"{column} {printed['source']} should be blank"


def test_anova_headline_numbers_of_table5():
    table = paper_surface().anova()
    assert table["Model"].sum_of_squares == pytest.approx(1.2438, abs=5e-5)
    assert table["Model"].df == 14
    assert table["Residual"].sum_of_squares == pytest.approx(0.01603, abs=5e-6)
    assert table["Residual"].df == 12
    assert table["B"].F == pytest.approx(153.69, abs=5e-3)
    assert table["A:B"].p == pytest.approx(0.1266, abs=5e-5)
    assert table["Lack of fit"].F == pytest.approx(6.67, abs=5e-3)
    assert table["Lack of fit"].p == pytest.approx(0.1373, abs=5e-5)
    # internal consistency of the decomposition
    assert table["Model"].sum_of_squares + table["Residual"].sum_of_squares == pytest.approx(
        table["Cor total"].sum_of_squares
    )
    assert table["Lack of fit"].df + table["Pure error"].df == table["Residual"].df


def test_real_unit_coefficients_match_eq16():
    polynomial = paper_surface().real_polynomial()
    # eq. 16 as printed; the paper truncates some coefficients (0.068 for 0.0689, 15.61 for
    # 15.6155), so each is checked to one unit of its last printed digit.
    eq16 = {
        "Intercept": "1.70", "A": "0.068", "B": "8.39", "C": "15.61", "D": "-0.25",
        "A:C": "-22.14", "A:D": "0.39", "B:C": "-28.5", "B:D": "0.55", "B^2": "-27.92", "D^2": "0.006",
    }
    for term, printed in eq16.items():
        decimals = len(printed.split(".")[1])
        assert polynomial.coefficient(term) == pytest.approx(float(printed), abs=10.0 ** -decimals), term
    # the full fit also carries the terms eq. 16 leaves out
    assert set(polynomial.term_names) - set(eq16) == {"A:B", "C:D", "A^2", "C^2"}
    assert "A" in polynomial.equation() and "log10" not in polynomial.equation()


def test_real_polynomial_predicts_like_the_coded_fit_also_with_log_factors():
    rng = np.random.default_rng(3)
    factors = [Factor("E", 1e6, 1e8, log_scale=True), Factor("mu", 0.2, 0.6)]
    design = central_composite(2, n_centre=3)
    real = np.array([[f.decode(z) for f, z in zip(factors, row)] for row in design])
    response = 1.0 + 0.3 * np.log10(real[:, 0]) * real[:, 1] + rng.normal(0, 0.01, len(real))
    surface = fit_real(real, response, factors)
    polynomial = surface.real_polynomial()
    probe = np.column_stack([10 ** rng.uniform(6, 8, 20), rng.uniform(0.2, 0.6, 20)])
    assert polynomial(probe) == pytest.approx(surface.predict_real(probe), rel=1e-9, abs=1e-9)
    assert "log10(E)" in polynomial.equation() and "in log10 of E" in polynomial.equation()


def test_predicted_r_squared_equals_leave_one_out_refits():
    surface = paper_surface()
    x, y = surface.coded_design, surface.response
    press = 0.0
    for i in range(len(y)):
        keep = np.arange(len(y)) != i
        refit = fit_response_surface(x[keep], y[keep], surface.names)
        press += (y[i] - refit.predict(x[i : i + 1])[0]) ** 2
    table = surface.anova()
    assert table.press == pytest.approx(press, rel=1e-9)
    sst = table["Cor total"].sum_of_squares
    assert table.predicted_r_squared == pytest.approx(1 - press / sst)
    assert table.r_squared == pytest.approx(table["Model"].sum_of_squares / sst)
    assert table.adjusted_r_squared < table.r_squared


def test_anova_matches_statsmodels_type3_on_a_replicated_ccd():
    sm_formula = pytest.importorskip("statsmodels.formula.api")
    sm_stats = pytest.importorskip("statsmodels.stats.anova")
    pd = pytest.importorskip("pandas")
    rng = np.random.default_rng(20240611)
    base = central_composite(3, n_centre=2)
    repeats = rng.integers(1, 3, size=len(base))  # random replicates at every design point
    design = np.repeat(base, repeats, axis=0)
    response = (
        5 + design @ rng.normal(0, 1, 3) + 0.7 * design[:, 0] * design[:, 2]
        - 0.5 * design[:, 1] ** 2 + rng.normal(0, 0.3, len(design))
    )
    surface = fit_response_surface(design, response, ["A", "B", "C"])
    table = surface.anova()

    frame = pd.DataFrame(design, columns=["A", "B", "C"]).assign(y=response)
    formula = "y ~ A + B + C + A:B + A:C + B:C + I(A**2) + I(B**2) + I(C**2)"
    ols = sm_formula.ols(formula, frame).fit()
    reference = sm_stats.anova_lm(ols, typ=3)
    assert table["Model"].sum_of_squares == pytest.approx(ols.ess, rel=1e-10)
    assert table["Residual"].sum_of_squares == pytest.approx(ols.ssr, rel=1e-10)
    assert table["Model"].F == pytest.approx(ols.fvalue, rel=1e-8)
    assert table["Model"].p == pytest.approx(ols.f_pvalue, rel=1e-6, abs=1e-14)
    for term in ["A", "B", "C", "A:B", "A:C", "B:C", "A^2", "B^2", "C^2"]:
        label = f"I({term[0]} ** 2)" if term.endswith("^2") else term
        assert table[term].sum_of_squares == pytest.approx(reference.loc[label, "sum_sq"], rel=1e-8), term
        assert table[term].F == pytest.approx(reference.loc[label, "F"], rel=1e-8), term
        assert table[term].p == pytest.approx(reference.loc[label, "PR(>F)"], rel=1e-6, abs=1e-14), term


def test_subset_of_terms_and_no_pure_error_without_replicates():
    design = central_composite(2, n_centre=1)
    rng = np.random.default_rng(0)
    response = 1 + design[:, 0] - 2 * design[:, 0] * design[:, 1] + rng.normal(0, 0.1, len(design))
    surface = fit_response_surface(design, response, ["x", "y"], terms=["x", "y", "x:y"])
    table = surface.anova()
    assert table.sources == ["Model", "x", "y", "x:y", "Residual", "Cor total"]
    assert table["Model"].df == 3
    assert parse_term("x:y", ["x", "y"]) in surface.terms


def test_backward_elimination_drops_noise_terms_and_keeps_hierarchy():
    rng = np.random.default_rng(7)
    design = central_composite(3, n_centre=4)
    # A has no main effect but interacts with B: hierarchy must keep A
    response = 2 + 1.5 * design[:, 1] + 1.2 * design[:, 0] * design[:, 1] + rng.normal(0, 0.05, len(design))
    full = fit_response_surface(design, response, ["A", "B", "C"])
    reduced = backward_eliminate(full, alpha=0.05)
    assert "A:B" in reduced.term_names and "A" in reduced.term_names and "B" in reduced.term_names
    assert reduced.eliminated and not set(reduced.eliminated) & set(reduced.term_names)
    table = reduced.anova()
    for term, name in zip(reduced.terms, reduced.term_names):
        if term and not any(is_contained(term, other) for other in reduced.terms):
            assert table[name].p <= 0.05, name  # what survives at the top of the hierarchy is significant
        for i in set(term):  # parents present
            assert (i,) in reduced.terms


def test_table4_elimination_removes_only_terms_insignificant_in_table5():
    reduced = backward_eliminate(paper_surface(), alpha=0.05)
    full_table = paper_surface().anova()
    assert reduced.eliminated
    assert all(full_table[name].p > 0.05 for name in reduced.eliminated)


def test_gradient_is_the_derivative_of_the_prediction():
    surface = paper_surface()
    point = np.array([[0.3, -0.7, 1.1, 0.4]])
    h = 1e-6
    numeric = [(surface.predict(point + h * e) - surface.predict(point - h * e))[0] / (2 * h) for e in np.eye(4)]
    assert surface.gradient(point)[0] == pytest.approx(numeric, rel=1e-6, abs=1e-8)


def test_rank_deficient_model_and_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="estimable"):
        # a two-level factorial plus centre cannot separate the squares from each other
        design = np.vstack([two_level_factorial(4), np.zeros((1, 4))])
        fit_response_surface(design, np.arange(17.0))
    with pytest.raises(ValueError):
        fit_response_surface(central_composite(2), np.ones(3))


def test_failed_runs_are_dropped_before_fitting():
    design, response = load_table4()
    factors = infer_ccd_factors(design, TABLE4_FACTORS)
    response = response.copy()
    response[[0, 5]] = np.nan
    surface = fit_real(design, response, factors)
    assert surface.anova()["Cor total"].df == 24
    assert np.all(np.isfinite(surface.coefficients))
    assert code(design, factors)[:, 0].max() == pytest.approx(2.0)
