"""Designs and coding: the matrices have the structure and statistical properties they claim."""
from __future__ import annotations

import csv
import importlib.resources

import numpy as np
import pytest

from soil_dem.stats import (
    Factor,
    box_behnken,
    central_composite,
    code,
    decode,
    full_factorial,
    infer_ccd_coding,
    infer_ccd_factors,
    model_matrix,
    plackett_burman,
    quadratic_terms,
    rotatable_alpha,
    steepest_path,
    two_level_factorial,
)

TABLE4_FACTORS = ["restitution", "static_friction", "rolling_friction", "surface_energy"]
PAPER_CODING = {  # the coding stated in the task: A=(x-0.26)/0.07, B=(x-0.15)/0.05 ...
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


# ---- coding ---------------------------------------------------------------------------
def test_factor_maps_low_high_to_minus_plus_one_and_back():
    factor = Factor("restitution", 0.19, 0.33)
    assert factor.code([0.19, 0.26, 0.33]) == pytest.approx([-1.0, 0.0, 1.0])
    assert factor.decode([-2.0, 2.0]) == pytest.approx([0.12, 0.40])
    assert factor.centre == pytest.approx(0.26) and factor.step == pytest.approx(0.07)


def test_log_scaled_factor_codes_log10_linearly():
    factor = Factor.from_centre_step("surface_energy", 1e-2, 1.0, log_scale=True)
    assert (factor.low, factor.high) == pytest.approx((1e-3, 1e-1))
    assert factor.code([1e-3, 1e-2, 1e-1, 1.0]) == pytest.approx([-1.0, 0.0, 1.0, 2.0])
    values = np.array([2e-4, 7e-3, 0.3])
    assert factor.decode(factor.code(values)) == pytest.approx(values)
    with pytest.raises(ValueError):
        Factor("bad", -1.0, 1.0, log_scale=True)


def test_code_decode_matrices_round_trip():
    factors = [Factor("a", 1.0, 3.0), Factor("b", 10.0, 1000.0, log_scale=True)]
    coded = central_composite(2, n_centre=1)
    real = decode(coded, factors)
    assert code(real, factors) == pytest.approx(coded)
    assert real[-1] == pytest.approx([2.0, 100.0])  # centre: arithmetic / geometric mean


def test_coding_inferred_from_table4_levels_is_the_papers():
    design, _ = load_table4()
    factors = infer_ccd_factors(design, TABLE4_FACTORS)
    for factor in factors:
        centre, step = PAPER_CODING[factor.name]
        assert factor.centre == pytest.approx(centre, abs=1e-12)
        assert factor.step == pytest.approx(step, abs=1e-12)
        assert not factor.log_scale


def test_inferred_log_coding_and_rejections():
    energies = 10.0 ** np.array([-4, -3, -2, -1, 0, -2, -2])
    factor = infer_ccd_coding(energies, "E", log_scale=True)
    assert factor.centre == pytest.approx(1e-2) and factor.step == pytest.approx(1.0)
    with pytest.raises(ValueError, match="symmetric"):
        infer_ccd_coding([0.0, 1.0, 2.0, 3.0, 7.0], "skewed")
    with pytest.raises(ValueError, match="distinct levels"):
        infer_ccd_coding([0.0, 1.0, 2.0, 3.0], "four")


# ---- designs --------------------------------------------------------------------------
def test_full_factorial_levels_and_standard_order():
    design = full_factorial([2, 3])
    assert design.shape == (6, 2)
    assert design[:, 0].tolist() == [-1, 1, -1, 1, -1, 1]  # first factor fastest
    assert design[:, 1].tolist() == [-1, -1, 0, 0, 1, 1]
    assert len({tuple(r) for r in full_factorial([3, 3, 2])}) == 18


def test_paper_ccd_is_table4_in_coded_units():
    design = central_composite(4, "rotatable", n_centre=3)
    assert design.shape == (27, 4)
    assert rotatable_alpha(4) == pytest.approx(2.0)
    table, _ = load_table4()
    factors = [Factor.from_centre_step(n, *PAPER_CODING[n]) for n in TABLE4_FACTORS]
    assert decode(design, factors) == pytest.approx(table)


def test_rotatable_ccd_has_equal_prediction_variance_on_spheres():
    design = central_composite(3, "rotatable", n_centre=6)
    assert rotatable_alpha(3) == pytest.approx(8 ** 0.25)
    terms = quadratic_terms(3)
    information = np.linalg.inv(model_matrix(design, terms).T @ model_matrix(design, terms))
    radius = 1.3
    points = np.array([[radius, 0, 0], [0, 0, radius], np.full(3, radius / np.sqrt(3)), [radius / np.sqrt(2), -radius / np.sqrt(2), 0]])
    f = model_matrix(points, terms)
    variance = np.einsum("ij,jk,ik->i", f, information, f)
    assert variance == pytest.approx(np.full(4, variance[0]), rel=1e-9)


def test_face_centred_ccd_has_three_levels():
    design = central_composite(3, "face", n_centre=2)
    assert design.shape == (8 + 6 + 2, 3)
    assert set(np.unique(design)) == {-1.0, 0.0, 1.0}


def test_box_behnken_structure():
    design = box_behnken(3, n_centre=3)
    assert design.shape == (15, 3)
    edges = design[:12]
    assert np.all(np.count_nonzero(edges, axis=1) == 2)
    assert np.allclose(design[:, :].T @ design[:, :] - np.diag(np.diag(design.T @ design)), 0)
    assert np.linalg.matrix_rank(model_matrix(design, quadratic_terms(3))) == 10
    assert box_behnken(4, n_centre=0).shape == (24, 4)


@pytest.mark.parametrize("n_runs", [4, 8, 12, 16, 20, 24, 40, 48])
def test_plackett_burman_columns_are_balanced_and_orthogonal(n_runs):
    design = plackett_burman(n_runs)
    assert design.shape == (n_runs, n_runs - 1)
    assert set(np.unique(design)) == {-1.0, 1.0}
    assert design.T @ design == pytest.approx(n_runs * np.eye(n_runs - 1))
    assert np.allclose(design.sum(axis=0), 0)


def test_plackett_burman_12_uses_the_published_generator_and_validates_sizes():
    design = plackett_burman(12, n_factors=7)
    assert design.shape == (12, 7)
    generator = [1 if c == "+" else -1 for c in "++-+++---+-"]
    assert design[0].tolist() == generator[:7]
    assert np.all(design[-1] == -1)
    for bad in (10, 2):
        with pytest.raises(ValueError):
            plackett_burman(bad)
    with pytest.raises(ValueError):
        plackett_burman(8, n_factors=8)


def test_steepest_path_follows_the_first_order_gradient():
    design = np.vstack([two_level_factorial(2), np.zeros((2, 2))])
    response = 3.0 + 2.0 * design[:, 0] - 1.0 * design[:, 1]
    response_with_failure = np.append(response, np.nan)
    design_with_failure = np.vstack([design, [[0.5, 0.5]]])
    factors = [Factor("a", 10.0, 20.0), Factor("b", 0.1, 0.3)]
    path = steepest_path(design_with_failure, response_with_failure, step=0.5, n_steps=4, factors=factors)
    assert path.direction == pytest.approx(np.array([2.0, -1.0]) / np.sqrt(5.0))
    assert path.coded.shape == (5, 2) and path.coded[0] == pytest.approx([0.0, 0.0])
    assert np.linalg.norm(np.diff(path.coded, axis=0), axis=1) == pytest.approx(np.full(4, 0.5))
    assert path.real == pytest.approx(decode(path.coded, factors))
    assert path.real[1, 0] > 15.0 and path.real[1, 1] < 0.2  # a up, b down
    down = steepest_path(design, response, step=1.0, n_steps=2, descent=True)
    assert down.direction == pytest.approx(-path.direction)
    assert down.real is None
