"""The reference contact of an impact, and the viscoelastic dashpot that gives a restitution.

LAMMPS refuses ``damping coeff_restitution`` (and ``tsuji``) with a cohesive normal model, so
a JKR pair is written with ``damping viscoelastic``: F_d = -eta_n0 m* a v_n (a the contact
radius, eta_n0 in 1/(m s)).  On a Hertz contact that dashpot's restitution depends on the
impact speed (weakly, through v^(1/5)), unlike EDEM's 2 sqrt(5/6) beta sqrt(S_n m*), whose
restitution is the input at every speed.  So eta_n0 is chosen per type pair such that a Hertz
impact at a reference speed rebounds with the interaction's restitution.

Head-on Hertz impact with that dashpot, m* x'' = -(4/3) E* sqrt(R*) x^1.5 - eta_n0 m* sqrt(R* x) x',
in units of L = (v^2/k)^(2/5), tau = L / v with k = (4/3) E* sqrt(R*) / m*:

    X'' = -X^1.5 - C sqrt(X) X',   X(0) = 0, X'(0) = 1,   e = -X'(end of contact),
    C = eta_n0 sqrt(R*) v^(1/5) k^(-3/5)

so e depends on C alone: :func:`damping_number` solves e(C) = e once per restitution.  With
k = (4/3) E* sqrt(R*) / m*, eta_n0 = C k^(3/5) v^(-1/5) / sqrt(R*) = s m*^(-3/5) R*^(-1/5), where
s = C ((4/3) E*)^(3/5) v^(-1/5) (:func:`viscoelastic_damping_scale`) holds what the material
pair and the speed fix: soil_dem's ``jkr_convention = "lammps"`` keeps s per material pair
and evaluates F_d = -s (m*^2 / R*)^(1/5) a v_n per contact, the deck eta_n0 per type pair.
"""
from __future__ import annotations

import math
from functools import lru_cache

__all__ = ["impact_overlap_m", "reference_contact_radius_m", "viscoelastic_restitution",
           "damping_number", "viscoelastic_damping_scale", "viscoelastic_damping_per_m_s"]

MAX_DAMPING_NUMBER = 1e3


def impact_overlap_m(r_eff_m: float, m_eff_kg: float, e_eff_pa: float, speed_m_s: float) -> float:
    """Largest overlap of an undamped head-on Hertz impact at ``speed_m_s``:
    (15 m* v^2 / (16 E* sqrt(R*)))^(2/5)."""
    return (15.0 * m_eff_kg * speed_m_s**2 / (16.0 * e_eff_pa * math.sqrt(r_eff_m))) ** 0.4


def reference_contact_radius_m(r_eff_m: float, m_eff_kg: float, e_eff_pa: float,
                               speed_m_s: float) -> float:
    """Hertz contact radius sqrt(R* d) at that overlap: where the LAMMPS constants that stand
    for soil_dem's overlap-dependent stiffnesses are matched."""
    return math.sqrt(r_eff_m * impact_overlap_m(r_eff_m, m_eff_kg, e_eff_pa, speed_m_s))


def viscoelastic_restitution(damping_number_c: float) -> float:
    """e of the dimensionless impact above for the damping number C >= 0."""
    if damping_number_c <= 0.0:
        return 1.0
    from scipy.integrate import solve_ivp

    def rhs(_, y):
        x, u = y
        root = math.sqrt(x) if x > 0.0 else 0.0
        return (u, -root * (x if x > 0.0 else 0.0) - damping_number_c * root * u)

    def separated(_, y):
        return y[0]
    separated.terminal, separated.direction = True, -1
    # the contact of an undamped impact lasts 3.218 tau; a damped one a little longer
    out = solve_ivp(rhs, (0.0, 100.0), (0.0, 1.0), events=separated, rtol=1e-11, atol=1e-13,
                    first_step=1e-6, max_step=0.05)
    if not out.t_events[0].size:
        return 0.0  # never separated within the window: fully damped
    return float(-out.y_events[0][0][1])


@lru_cache(maxsize=256)
def damping_number(restitution: float) -> float:
    """C at which :func:`viscoelastic_restitution` is ``restitution`` (0 < e <= 1)."""
    if not 0.0 < restitution <= 1.0:
        raise ValueError(f"restitution = {restitution!r} must be in (0, 1]")
    if restitution == 1.0:
        return 0.0
    from scipy.optimize import brentq
    high = 0.1
    while viscoelastic_restitution(high) > restitution:
        high *= 2.0
        if high > MAX_DAMPING_NUMBER:
            raise ValueError(f"restitution = {restitution!r}: no viscoelastic dashpot gives so low a "
                             f"restitution (C > {MAX_DAMPING_NUMBER:g})")
    return float(brentq(lambda c: viscoelastic_restitution(c) - restitution, 0.0, high,
                        xtol=1e-12, rtol=1e-10))


def viscoelastic_damping_scale(restitution: float, e_eff_pa: float, speed_m_s: float) -> float:
    """s = C ((4/3) E*)^(3/5) v^(-1/5) (kg^(3/5) m^(-4/5) s^-1): eta_n0 = s m*^(-3/5) R*^(-1/5)."""
    return damping_number(float(restitution)) * (4.0 / 3.0 * e_eff_pa) ** 0.6 * speed_m_s**-0.2


def viscoelastic_damping_per_m_s(restitution: float, r_eff_m: float, m_eff_kg: float,
                                 e_eff_pa: float, speed_m_s: float) -> float:
    """eta_n0 (1/(m s)) of ``damping viscoelastic`` whose Hertz impact at ``speed_m_s``
    rebounds with ``restitution``: C k^(3/5) v^(-1/5) / sqrt(R*) = s m*^(-3/5) R*^(-1/5)."""
    return (viscoelastic_damping_scale(restitution, e_eff_pa, speed_m_s)
            * m_eff_kg**-0.6 * r_eff_m**-0.2)
