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

``"lammps"`` is LAMMPS's whole pair law (``granular_model.cpp`` and the ``gran_sub_mod_*``
sub-models of 22 Jul 2025), not only its limits, where it differs from soil_dem's EDEM law:

* lever arms (:func:`lammps_contact_kinematics`): the relative velocity at the contact uses the full radii,
  v_i - v_j - (r_i w_i + r_j w_j) x n; the torque of the contact force about a grain's centre
  uses r - d/2 between grains (as EDEM's) and the full radius r against a wall;
* normal dashpot (:func:`lammps_normal_damping`): a JKR pair has ``damping viscoelastic``,
  F_d = -eta_n0 m* a v_n with the JKR contact radius a (nonzero in a neck, d < 0), eta_n0
  matched to the pair's restitution at ``simulation.viscoelastic_reference_speed_m_s``
  (:mod:`soil_dem.lammps.restitution`, the value the exported deck writes); a Hertz pair
  ``coeff_restitution``, which is EDEM's dashpot;
* Mindlin: k_t = 8 G* a with the normal model's contact radius a (JKR: the JKR a, also in a
  neck; EDEM: sqrt(R* d)), and the tangential dashpot x_gamma eta_n explicit, F_t = -k_t xi -
  x_gamma eta_n v_t (soil_dem's EDEM law integrates it implicitly over the contact point's
  inertia);
* history frames (:func:`soil_dem.contact.tangential.lammps_slider`): the Mindlin history is
  rotated into the tangent plane only when its normal part is worth more than 1e-10 of the
  Coulomb limit as a force (rolling sds does the same under either convention), and a history
  of zero length slides with no tangential force.
The exported deck keeps LAMMPS 2025 from negating the rolling history of a contact that changes
owner in the neighbour list (``soil_dem.lammps.deck.ROLLING_HISTORY``).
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


@ti.func
def lammps_normal_damping(scale, eta_restitution, m_eff, r_eff, a):
    """LAMMPS's normal dashpot eta_n (N s/m, the damping force is -eta_n v_n): ``damping
    viscoelastic`` eta_n0 m* a = scale (m*^2 / R*)^(1/5) a for a JKR pair (``scale`` > 0, the
    pair's ``viscoelastic_damping_scale``), else ``coeff_restitution``'s, which is EDEM's
    ``eta_restitution``."""
    out = eta_restitution
    if scale > 0.0:
        out = scale * ti.pow(m_eff * m_eff / r_eff, 0.2) * a
    return out


@ti.func
def lammps_contact_kinematics(v_i, w_i, v_partner, omega_j, r_i, r_j, d, n, wall):
    """(arm of i's torque about its centre, velocity of i's contact point relative to the
    partner's) in LAMMPS's granular_model: v_i - v_j - (r_i w_i + r_j w_j) x n with the full
    radii (``n`` from the partner to i; a wall: r_j = 0, ``v_partner`` its velocity at the
    contact), the torque arm r - d/2 between grains (EDEM's too) and r against a wall."""
    v_rel = v_i - v_partner - (r_i * w_i + r_j * omega_j).cross(n)
    arm = -(r_i - 0.5 * d) * n
    if wall:
        arm = -r_i * n
    return arm, v_rel
