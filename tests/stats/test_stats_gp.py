"""Gaussian-process surrogate helpers (soil_dem.stats.gp): noise from replicates, feasibility,
acquisitions, batch proposals, consistent sets, narrowing and Pareto fronts."""
import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

from soil_dem.stats import Box
from soil_dem.stats.gp import (
    Feasibility,
    Surrogate,
    consistent_set,
    maximin_points,
    narrowing,
    normalised_score,
    pareto_front,
    probability_within,
    propose_batch,
    replicate_variance,
    space_filling,
    target_improvement,
)


def test_replicate_variance_pools_repeated_points_only():
    x = np.array([[0.1, 0.2], [0.1, 0.2], [0.1, 0.2], [0.5, 0.5], [0.5, 0.5], [0.9, 0.1]])
    y = np.array([1.0, 2.0, 3.0, 10.0, 12.0, 100.0])
    var, df = replicate_variance(x, y)
    assert df == 3
    assert var == pytest.approx((2.0 + 2.0) / 3)
    var, df = replicate_variance(x[[0, 3, 5]], y[[0, 3, 5]])
    assert df == 0 and np.isnan(var)
    # a failed replicate (NaN) does not count
    assert replicate_variance(x[:2], np.array([1.0, np.nan]))[1] == 0


def _linear(u):
    return 30.0 + 10.0 * u[:, 0] + 4.0 * u[:, 1]


def test_surrogate_uses_replicate_noise_and_is_certain_near_data():
    rng = np.random.default_rng(0)
    u = space_filling(3, 10, 1)
    u = np.vstack([u, np.repeat(u[:2], 3, axis=0)])
    y = _linear(u) + rng.normal(0, 0.3, len(u))
    s = Surrogate.fit(u, y, seed=0)
    assert s.noise.source == "replicates" and s.noise.df == 6
    assert 0.1 < s.noise.sd < 0.6
    m, sd = s.predict(u[:4])
    assert np.all(np.abs(m - _linear(u[:4])) < 1.0)
    far = s.predict(np.array([[0.0, 0.0, 0.0]]))[1][0]
    assert sd[0] < far
    assert s.length_scales.shape == (3,)
    # the third factor does nothing: its length scale is the longest
    assert np.argmax(s.length_scales) == 2
    # conditioning on a fantasy shrinks the uncertainty there, hyperparameters unchanged
    new = np.array([[0.05, 0.05, 0.05]])
    s2 = s.condition(new, s.predict(new)[0])
    assert s2.predict(new)[1][0] < s.predict(new)[1][0]
    assert str(s2.gpr.kernel_) == str(s.gpr.kernel_)


def test_surrogate_without_replicates_fits_its_noise():
    u = space_filling(2, 8, 3)
    s = Surrogate.fit(u, _linear(u), seed=0)
    assert s.noise.source.startswith("fitted") and s.noise.df == 0
    with pytest.raises(ValueError, match="at least two"):
        Surrogate.fit(u[:1], _linear(u[:1]))


def test_probability_within_and_expected_improvement():
    mean = np.array([[36.6], [39.0]])
    sd = np.array([[0.5], [0.5]])
    p = probability_within(mean, sd, [36.6], [0.5])
    assert p[0] == pytest.approx(norm.cdf(1) - norm.cdf(-1))
    assert p[1] < 0.01
    # two responses: the product
    p2 = probability_within(np.array([[36.6, 1.0]]), np.array([[0.5, 0.1]]), [36.6, 1.0], [0.5, 0.1])
    assert p2[0] == pytest.approx((norm.cdf(1) - norm.cdf(-1)) ** 2)
    # Monte-Carlo EI of the normalised squared deviation against direct integration
    mu, s, t, tol, best = 37.0, 0.8, 36.6, 0.5, 1.5
    exact = integrate.quad(lambda f: max(best - ((f - t) / tol) ** 2, 0) * norm.pdf(f, mu, s), 30, 44, points=[t])[0]
    ei = target_improvement(np.array([[mu]]), np.array([[s]]), [t], [tol], [1.0], best)[0]
    assert ei == pytest.approx(exact, rel=0.05)
    assert normalised_score(np.array([36.6, 2.0]), [36.6, 1.0], [0.5, 0.5], [1.0, 3.0]) == pytest.approx(3.0)


def test_feasibility_classifier_separates_ok_from_plugs():
    u = space_filling(2, 16, 4)
    ok = u[:, 0] < 0.5
    f = Feasibility(u, ok, seed=0)
    p = f.probability(np.array([[0.1, 0.5], [0.9, 0.5]]))
    assert p[0] > 0.6 > 0.4 > p[1]
    assert Feasibility(u, np.ones(16, bool)).probability(u[:3]).tolist() == [1.0] * 3
    assert Feasibility(u, np.zeros(16, bool)).all_failed


@pytest.mark.slow
def test_batch_proposals_are_distinct_and_near_the_target_level_set():
    rng = np.random.default_rng(1)
    u = space_filling(2, 8, 5)
    y = _linear(u) + rng.normal(0, 0.1, len(u))
    s = Surrogate.fit(u, y, seed=0)
    pts, values = propose_batch([s], [], 3, [37.0], [0.3], [1.0], "ei", seed=0, k=2)
    assert pts.shape == (3, 2) and len(values) == 3
    assert np.all((pts >= 0) & (pts <= 1))
    assert min(np.max(np.abs(pts[i] - pts[j])) for i in range(3) for j in range(i)) > 1e-3
    assert abs(_linear(pts[:1])[0] - 37.0) < 1.5
    pts2, _ = propose_batch([s], [], 2, [37.0], [0.3], [1.0], "pwt", seed=0, k=2)
    assert np.all(np.abs(_linear(pts2) - 37.0) < 2.0)
    with pytest.raises(ValueError, match="acquisition"):
        propose_batch([s], [], 1, [37.0], [0.3], [1.0], "ucb")
    mm = maximin_points(u, 2, 2, 0)
    assert np.min(np.linalg.norm(mm[:, None] - u[None], axis=2)) > 0.1


class _Exact:
    """A stand-in surrogate: exact function, constant sd."""

    def __init__(self, fn, sd=0.01):
        self.fn, self.sd = fn, sd

    def predict(self, unit):
        unit = np.atleast_2d(unit)
        return self.fn(unit), np.full(unit.shape[0], self.sd)


def test_consistent_set_measures_the_band_and_narrowing_shrinks_it():
    box = Box.from_bounds([(0, 1), (0, 1), (10, 20)], ["a", "b", "c"])
    sur = {"y": _Exact(lambda u: u[:, 0] + u[:, 1]), "z": _Exact(lambda u: u[:, 0] - u[:, 1])}
    cs = consistent_set(box, {"y": sur["y"]}, {"y": 1.0}, {"y": 0.1}, n_samples=4096)
    assert cs.fraction == pytest.approx(0.19, abs=0.02)  # |a + b - 1| <= 0.1 in the unit square
    assert cs.ranges["c"][0] < 10.5 and cs.ranges["c"][1] > 19.5  # c does not matter
    assert cs.points and all(abs(p["a"] + p["b"] - 1) <= 0.1 + 1e-9 for p in cs.points)
    assert cs.sd_max["y"] == pytest.approx(0.01)
    rows = narrowing(box, sur, {"y": 1.0, "z": 0.0}, {"y": 0.1, "z": 0.1}, n_samples=4096)
    alone = {r["responses"][0]: r["fraction_of_box"] for r in rows if r["kind"] == "alone"}
    both = [r for r in rows if r["kind"] == "cumulative"][0]
    assert both["fraction_of_box"] == pytest.approx(0.02, abs=0.006)  # a 0.1 x 0.1 rotated square
    assert both["fraction_of_box"] < min(alone.values())
    assert both["shrink_factor"] == pytest.approx(alone["y"] / both["fraction_of_box"])
    assert both["range_widths_unit"]["a"] < 0.2


def test_pareto_front():
    d = np.array([[1.0, 1.0], [0.5, 2.0], [2.0, 0.5], [1.5, 1.5], [1.0, 1.0]])
    assert set(pareto_front(d).tolist()) == {0, 1, 2, 4}
