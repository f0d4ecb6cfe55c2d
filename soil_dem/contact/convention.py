"""JKR conventions: which normal force caps friction and rolling, and where a contact lets go.

``simulation.jkr_convention`` picks one for every pair:

* ``"edem"`` (default, EDEM's JKR cohesion): the Coulomb limit mu_s F and the rolling limit
  mu_r F use the repulsive part of the JKR force, F = 4 E* a^3 / (3 R*) (the Hertz force for
  gamma = 0); an existing contact is released below EDEM's cut-off overlap
  d_c = -2.5449 (R* gamma^2 / E*^2)^(1/3) (:func:`soil_dem.contact.jkr.jkr_break_overlap`).
* ``"lammps"`` (LAMMPS 2025 ``pair_style granular``, ``jkr`` / ``hertz/material``): a JKR
  pair uses Thornton's F_ncrit = |F_ne + 2 F_pulloff|, F_ne the elastic JKR force and
  F_pulloff = 3 pi gamma R*; a Hertz pair (gamma = 0) uses |F_n,total|, elastic plus normal
  damping (LAMMPS's default ``set_fncrit``).  A JKR contact stays attached while the centre
  distance is below r_i + r_j + 1.2277 (R* gamma^2 / E*^2)^(1/3), i.e. it is released at
  the overlap of the force minimum, d_po = a_po^2 / R* - sqrt(4 pi gamma a_po / E*) with
  a_po = (9 pi gamma R*^2 / (4 E*))^(1/3) (:func:`soil_dem.contact.jkr.jkr_pull_off_overlap`;
  LAMMPS ``gran_normal_jkr_touch``, 1.2277 = cbrt(3 pi^2 / 16)).

Both conventions form a contact at d >= 0 and evaluate the same JKR force on the stable
branch; the pull-off (the force minimum) is 3 pi gamma R* in both.  At the JKR equilibrium
(F = 0) EDEM's limit is 4 x 3 pi gamma R*, LAMMPS's 2 x.
"""

import taichi as ti

from .jkr import jkr_break_overlap, jkr_pull_off_overlap

EDEM = 0
LAMMPS = 1
CONVENTIONS = {"edem": EDEM, "lammps": LAMMPS}

PI = 3.141592653589793


def release_overlap_m(r_eff_m: float, e_eff_pa: float, gamma_j_m2: float, convention: str) -> float:
    """Overlap (m, <= 0) at and below which an existing contact is released (0 for Hertz)."""
    if convention not in CONVENTIONS:
        raise ValueError(f"jkr_convention = {convention!r}: allowed {', '.join(CONVENTIONS)}")
    if convention == "lammps":
        return jkr_pull_off_overlap(r_eff_m, e_eff_pa, gamma_j_m2)
    return jkr_break_overlap(r_eff_m, e_eff_pa, gamma_j_m2)


@ti.func
def lammps_critical_normal_force(f_elastic, f_total, gamma, r_eff):
    """LAMMPS's F_ncrit (N, >= 0): |F_ne + 2 x 3 pi gamma R*| for JKR, |F_n,total| for Hertz."""
    out = ti.abs(f_total)
    if gamma > 0.0:
        out = ti.abs(f_elastic + 6.0 * PI * gamma * r_eff)
    return out
