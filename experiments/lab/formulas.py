"""The paper's laboratory formulas, as plain functions (SI units unless the name says otherwise).

Equation numbers are those of "Calibration and testing of saline soil parameters based on EDEM".
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

#: Proving-ring correction coefficient of the paper's ring No. 07439 [kPa per 0.01 mm of reading].
RING_COEFFICIENT_KPA_PER_0P01MM = 1.506
#: Shear rate stated in the paper for its fast direct-shear test [mm/min].
SHEAR_RATE_MM_PER_MIN = 0.08
#: Specimen height of the ZJ direct-shear ring (61.8 mm diameter, 20 mm high) [m].
SPECIMEN_HEIGHT_M = 0.020
#: Volume of the ring cutter used for density [cm^3].
RING_VOLUME_CM3 = 100.0
#: Coefficient of earth pressure at rest the paper takes from handbooks.
PAPER_K0 = 0.43
#: The paper's simplified EDEM particle distribution ("Generate EDEM particles"): radius [m] -> mass %.
PAPER_PARTICLE_RADII_M = (1.0e-3, 1.5e-3, 2.0e-3)
PAPER_PARTICLE_MASS_PCT = (27.0, 48.4, 24.6)


def ring_cutter_density(m1_kg, m2_kg, volume_m3):
    """Eq. (1), with the paper's "x 100 %" and unit typos corrected: rho = (m1 - m2) / V [kg/m^3].

    ``m1`` is ring + soil, ``m2`` the clean ring. Works element-wise on arrays.
    """
    m1 = np.asarray(m1_kg, dtype=float)
    m2 = np.asarray(m2_kg, dtype=float)
    v = np.asarray(volume_m3, dtype=float)
    if np.any(v <= 0):
        raise ValueError("ring volume must be positive")
    if np.any(m1 < m2):
        raise ValueError("m1 (ring + soil) must not be smaller than m2 (clean ring)")
    out = (m1 - m2) / v
    return float(out) if out.ndim == 0 else out


def proving_ring_stress_kpa(reading_0p01mm, coefficient_kpa=RING_COEFFICIENT_KPA_PER_0P01MM):
    """Eq. (2), tau = C R: proving-ring reading (units of 0.01 mm) -> shear stress [kPa]."""
    out = np.asarray(reading_0p01mm, dtype=float) * float(coefficient_kpa)
    return float(out) if out.ndim == 0 else out


def shear_displacement_mm(time_s, rate_mm_per_min=SHEAR_RATE_MM_PER_MIN):
    """Eq. (2), dL = t v: elapsed time [s] at shear rate v [mm/min] -> displacement [mm]."""
    out = np.asarray(time_s, dtype=float) * float(rate_mm_per_min) / 60.0
    return float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class MohrCoulombFit:
    """Least-squares line tau = c + sigma tan(phi) through (sigma, tau_peak) points."""

    cohesion_kpa: float
    friction_angle_deg: float
    tan_phi: float
    r2: float
    n_points: int
    cohesion_stderr_kpa: float | None
    friction_angle_stderr_deg: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def fit_mohr_coulomb(sigma_kpa: Sequence[float], tau_kpa: Sequence[float]) -> MohrCoulombFit:
    """Mohr-Coulomb envelope by ordinary least squares; needs at least two distinct stresses.

    The standard errors are those of the OLS intercept and slope (``None`` with two points); the
    angle's error is propagated through d(phi) = d(tan phi) / (1 + tan^2 phi).
    """
    s = np.asarray(sigma_kpa, dtype=float)
    t = np.asarray(tau_kpa, dtype=float)
    if s.shape != t.shape or s.ndim != 1:
        raise ValueError("sigma and tau must be 1-D sequences of the same length")
    distinct = np.unique(s)
    if distinct.size < 2:
        raise ValueError(
            f"a Mohr-Coulomb fit needs at least two distinct vertical stresses, got "
            f"{[float(x) for x in distinct]}")
    n = s.size
    sm, tm = s.mean(), t.mean()
    sxx = float(np.sum((s - sm) ** 2))
    slope = float(np.sum((s - sm) * (t - tm)) / sxx)
    intercept = float(tm - slope * sm)
    resid = t - (intercept + slope * s)
    ss_res = float(np.sum(resid ** 2))
    ss_tot = float(np.sum((t - tm) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    se_c = se_phi = None
    if n > 2:
        s2 = ss_res / (n - 2)
        se_slope = math.sqrt(s2 / sxx)
        se_c = math.sqrt(s2 * (1.0 / n + sm ** 2 / sxx))
        se_phi = math.degrees(se_slope / (1.0 + slope ** 2))
    return MohrCoulombFit(
        cohesion_kpa=intercept,
        friction_angle_deg=math.degrees(math.atan(slope)),
        tan_phi=slope,
        r2=r2,
        n_points=int(n),
        cohesion_stderr_kpa=se_c,
        friction_angle_stderr_deg=se_phi,
    )


def initial_shear_modulus_pa(displacement_mm, tau_kpa, specimen_height_m=SPECIMEN_HEIGHT_M,
                             initial_fraction: float = 0.5) -> dict:
    """Shear modulus from the initial slope of one shear stress-displacement curve.

    Eq. (3), G = tau / (dL / h), read as a tangent: the displacement is turned into a nominal
    shear strain gamma = dL / h with the specimen height h, and G is the least-squares slope
    (with intercept) of tau [Pa] against gamma over the *initial* part of the curve, i.e. the
    leading points (from the first one) whose stress does not exceed ``initial_fraction`` of the
    curve's peak (at least the first two points). Also returns the peak values and the peak
    secant modulus tau_peak / (dL_peak / h) for comparison.
    """
    d = np.asarray(displacement_mm, dtype=float)
    t = np.asarray(tau_kpa, dtype=float)
    if d.size < 2 or d.shape != t.shape:
        raise ValueError("a shear curve needs at least two points of displacement and stress")
    if not 0.0 < initial_fraction <= 1.0:
        raise ValueError(f"initial_fraction must lie in (0, 1], got {initial_fraction}")
    if specimen_height_m <= 0:
        raise ValueError(f"specimen height must be positive, got {specimen_height_m} m")
    i_peak = int(np.argmax(t))
    tau_peak = float(t[i_peak])
    limit = initial_fraction * tau_peak
    above = np.nonzero(t > limit)[0]
    n_init = int(above[0]) if above.size else t.size
    n_init = max(n_init, 2)
    gamma = d * 1e-3 / specimen_height_m
    g, tg = gamma[:n_init], t[:n_init] * 1e3
    if np.ptp(g) <= 0:
        raise ValueError("the initial part of the shear curve has no displacement increment")
    slope = float(np.polyfit(g, tg, 1)[0])
    if not slope > 0:
        raise ValueError(f"the initial slope of the shear curve is not positive ({slope:.4g} Pa)")
    gamma_peak = float(gamma[i_peak])
    secant = tau_peak * 1e3 / gamma_peak if gamma_peak > 0 else None
    return {
        "shear_modulus_pa": slope,
        "n_initial_points": n_init,
        "initial_strain_max": float(g[-1]),
        "peak_shear_stress_kpa": tau_peak,
        "peak_displacement_mm": float(d[i_peak]),
        "peak_strain": gamma_peak,
        "peak_secant_modulus_pa": secant,
    }


def mass_percentages(masses) -> np.ndarray:
    """Eq. (4), x_i = m_i / m_A x 100 % with m_A the sum of the fractions [%]."""
    m = np.asarray(masses, dtype=float)
    total = float(m.sum())
    if np.any(m < 0) or not total > 0:
        raise ValueError("masses must be non-negative with a positive total")
    return m / total * 100.0


def poisson_from_k0(k0: float) -> float:
    """Eq. (7), mu = K0 / (1 + K0) (laterally confined elastic soil)."""
    k0 = float(k0)
    if not (math.isfinite(k0) and k0 > 0):
        raise ValueError(f"K0 must be a positive number, got {k0}")
    return k0 / (1.0 + k0)


def k0_jaky(friction_angle_deg: float) -> float:
    """Jaky's at-rest earth pressure coefficient K0 = 1 - sin(phi) (normally consolidated soil)."""
    return 1.0 - math.sin(math.radians(float(friction_angle_deg)))


def lump_sieve_classes(class_pct_fine_to_coarse: Sequence[float], radii_m: Sequence[float],
                       labels: Sequence[str] | None = None) -> dict:
    """Simplified particle distribution for the simulator from sieve size classes.

    DEM particles are coarse-grained: the simulated radii are far larger than most real grains,
    so the fractions are assigned by *rank*: sorted fine -> coarse, the coarsest size class goes to
    the largest radius, the next to the next radius, ..., and every class finer than those is
    lumped into the smallest radius. With the paper's sieves (2.0 / 1.0 / 0.5 mm + pan) and radii
    1.0 / 1.5 / 2.0 mm: > 2 mm -> 2.0 mm, 1-2 mm -> 1.5 mm, 0.5-1 mm and the pan -> 1.0 mm.
    """
    pct = [float(x) for x in class_pct_fine_to_coarse]
    radii = sorted(float(r) for r in radii_m)
    if not radii or any(r <= 0 for r in radii):
        raise ValueError("particle radii must be positive")
    if len(set(radii)) != len(radii):
        raise ValueError(f"particle radii must be distinct, got {radii}")
    if len(pct) < len(radii):
        raise ValueError(f"{len(pct)} sieve size classes cannot fill {len(radii)} particle radii")
    labels = list(labels) if labels is not None else [f"class {i}" for i in range(len(pct))]
    n_lump = len(pct) - len(radii) + 1
    groups = [list(range(n_lump))] + [[n_lump + k] for k in range(len(radii) - 1)]
    total = sum(pct)
    fractions = [sum(pct[i] for i in grp) / total for grp in groups]
    return {
        "radii_m": radii,
        "mass_fractions": fractions,
        "classes": [[labels[i] for i in grp] for grp in groups],
    }
