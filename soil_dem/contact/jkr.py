"""The JKR normal law on the host side (plain Python, no Taichi): estimates and checks.

EDEM's JKR cohesion (paper eq. 8 and 11) with contact radius a (m), overlap d (m, negative
in a neck), effective radius R* (m), effective Young's modulus E* (Pa) and surface energy
gamma (J/m^2); the force F (N) is positive when repulsive:

    F(a) = 4 E* a^3 / (3 R*) - 4 sqrt(pi gamma E*) a^1.5
    d(a) = a^2 / R* - sqrt(4 pi gamma a / E*)

With gamma = 0 this is Hertz (a = sqrt(R* d), F = 4/3 E* sqrt(R*) d^1.5).  A contact follows
the stable (large-a) branch and is released at EDEM's cut-off overlap d_c = d(a_c) < 0
(:func:`jkr_break_overlap`); the load-controlled pull-off, the force minimum, is
3 pi gamma R* (:func:`jkr_pull_off_force`).  The kernels evaluate the same law in closed form
(:mod:`soil_dem.contact.normal`); the engine packs d_c into the pair table
(:mod:`soil_dem.contact.pair_table`) from :func:`jkr_break_overlap`.
"""
from __future__ import annotations

import math

import numpy as np

PI = math.pi

__all__ = ["jkr_length_scale", "jkr_force_of_contact_radius", "jkr_overlap_of_contact_radius",
           "jkr_cutoff_radius", "jkr_break_overlap", "jkr_pull_off_force", "jkr_pull_off_overlap",
           "jkr_overlap_of_force",
           "jkr_force_of_overlap"]


def jkr_length_scale(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float) -> float:
    """(R* gamma^2 / E*^2)^(1/3) (m): the unit in which the JKR facts are quoted."""
    return (r_eff_m * gamma_j_m2**2 / e_eff_pa**2) ** (1.0 / 3.0)


def jkr_force_of_contact_radius(a_m: float, r_eff_m: float, e_eff_pa: float,
                                gamma_j_m2: float) -> float:
    """F(a) (N, positive = repulsive); ``a_m`` may be an array."""
    return (4.0 * e_eff_pa * a_m**3 / (3.0 * r_eff_m)
            - 4.0 * math.sqrt(PI * gamma_j_m2 * e_eff_pa) * a_m**1.5)


def jkr_overlap_of_contact_radius(a_m: float, r_eff_m: float, e_eff_pa: float,
                                  gamma_j_m2: float) -> float:
    """d(a) (m, negative in a neck); ``a_m`` may be an array."""
    return a_m**2 / r_eff_m - np.sqrt(4.0 * PI * gamma_j_m2 * a_m / e_eff_pa)


def jkr_cutoff_radius(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float) -> float:
    """EDEM's a_c = [9 pi gamma R*^2 / (2 E*) (3/4 - 1/sqrt 2)]^(1/3) (m)."""
    return (9.0 * PI * gamma_j_m2 * r_eff_m**2 / (2.0 * e_eff_pa)
            * (0.75 - 1.0 / math.sqrt(2.0))) ** (1.0 / 3.0)


def jkr_break_overlap(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float) -> float:
    """d_c = d(a_c) (m, <= 0): a JKR contact stays attached down to this overlap (0 for Hertz)."""
    if gamma_j_m2 <= 0.0:
        return 0.0
    a_c = jkr_cutoff_radius(r_eff_m, e_eff_pa, gamma_j_m2)
    return jkr_overlap_of_contact_radius(a_c, r_eff_m, e_eff_pa, gamma_j_m2)


def jkr_pull_off_force(r_eff_m: float, gamma_j_m2: float) -> float:
    """Load-controlled pull-off 3 pi gamma R* (N): minus the minimum of F."""
    return 3.0 * PI * gamma_j_m2 * r_eff_m


def jkr_pull_off_overlap(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float) -> float:
    """Overlap (m, <= 0) of the force minimum, d_po = d(a_po) with a_po = (9 pi gamma R*^2 /
    (4 E*))^(1/3), = -cbrt(3 pi^2 / 16) (R* gamma^2 / E*^2)^(1/3) = -1.2277 in that unit:
    where LAMMPS's pair granular jkr releases a contact (0 for Hertz)."""
    if gamma_j_m2 <= 0.0:
        return 0.0
    a_po = _radius_at_force_minimum(r_eff_m, e_eff_pa, gamma_j_m2)
    return jkr_overlap_of_contact_radius(a_po, r_eff_m, e_eff_pa, gamma_j_m2)


def _radius_at_force_minimum(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float) -> float:
    """a where dF/da = 0: the start of the branch that is stable under a given load."""
    return (1.5 * r_eff_m * math.sqrt(PI * gamma_j_m2 * e_eff_pa) / e_eff_pa) ** (2.0 / 3.0)


def _radius_at_overlap_minimum(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float) -> float:
    """a where dd/da = 0: the start of the branch that is stable under a given overlap."""
    return (math.sqrt(PI * gamma_j_m2 / e_eff_pa) * r_eff_m / 2.0) ** (2.0 / 3.0)


def _bracketed_root(fn, low: float, high: float) -> float:
    """Root of ``fn``, increasing from fn(low) <= 0, in [low, high x 2^k]."""
    from scipy.optimize import brentq
    while fn(high) < 0:
        high *= 2.0
    return brentq(fn, low, high, xtol=1e-15, rtol=1e-12)


def jkr_overlap_of_force(force_n: float, r_eff_m: float, e_eff_pa: float,
                         gamma_j_m2: float) -> float:
    """Overlap (m) at which a Hertz (gamma = 0) or JKR contact carries ``force_n`` under load
    control (the branch above the force minimum; ``force_n`` >= -pull-off)."""
    if gamma_j_m2 <= 0:
        return (3.0 * force_n / (4.0 * e_eff_pa * math.sqrt(r_eff_m))) ** (2.0 / 3.0)
    if force_n < -jkr_pull_off_force(r_eff_m, gamma_j_m2):
        raise ValueError(f"force_n = {force_n!r} N is below the JKR pull-off "
                         f"-{jkr_pull_off_force(r_eff_m, gamma_j_m2):.6g} N: no contact carries it")
    a_min = _radius_at_force_minimum(r_eff_m, e_eff_pa, gamma_j_m2)
    a_hertz = (3.0 * force_n * r_eff_m / (4.0 * e_eff_pa)) ** (1.0 / 3.0) if force_n > 0 else 0.0
    a = _bracketed_root(
        lambda a: jkr_force_of_contact_radius(a, r_eff_m, e_eff_pa, gamma_j_m2) - force_n,
        a_min, max(2 * a_min, a_hertz * 2 + a_min))
    return jkr_overlap_of_contact_radius(a, r_eff_m, e_eff_pa, gamma_j_m2)


def jkr_force_of_overlap(overlap_m: float, r_eff_m: float, e_eff_pa: float,
                         gamma_j_m2: float) -> float:
    """Force (N) of an existing contact at ``overlap_m`` on the stable branch (the one a
    slow separation follows).  The engine releases a JKR contact below
    :func:`jkr_break_overlap`; a Hertz contact (gamma = 0) carries nothing below 0."""
    if gamma_j_m2 <= 0:
        d = max(overlap_m, 0.0)
        return 4.0 / 3.0 * e_eff_pa * math.sqrt(r_eff_m) * d**1.5
    a_min = _radius_at_overlap_minimum(r_eff_m, e_eff_pa, gamma_j_m2)
    d_min = jkr_overlap_of_contact_radius(a_min, r_eff_m, e_eff_pa, gamma_j_m2)
    if overlap_m < d_min:
        raise ValueError(f"overlap_m = {overlap_m!r} m is below the end of the JKR branch "
                         f"({d_min:.6g} m): no contact there")
    a = _bracketed_root(
        lambda a: jkr_overlap_of_contact_radius(a, r_eff_m, e_eff_pa, gamma_j_m2) - overlap_m,
        a_min, 2.0 * a_min)
    return jkr_force_of_contact_radius(a, r_eff_m, e_eff_pa, gamma_j_m2)
