"""The composed contact law: normal (Hertz / JKR) + damping + Mindlin tangential + rolling.

One function serves particle-particle and particle-wall contacts (a wall has infinite mass,
so m* = m and R* = r there).  Choices where EDEM is silent:
- Coulomb limit and rolling-friction normal force: EDEM's JKR friction "depends on the
  positive repulsive part of the JKR normal force", 4 E* a^3 / (3 R*); with gamma = 0 this
  is the Hertz force.  Cohesion therefore strengthens friction (at the JKR zero-force overlap
  the repulsive part is 12 pi gamma R*, four times the pull-off force).  LAMMPS uses
  |F_el + 2 F_po| (Thornton) instead, 6 pi gamma R* there; ``simulation.jkr_convention =
  "lammps"`` picks LAMMPS's force and release point for every pair (:mod:`.convention`).
- The tangential dashpot is integrated implicitly over the contact point's own inertia
  (1/m_t = 1/m_i + 1/m_j + r_i^2/I_i + r_j^2/I_j): eta_eff = eta / (1 + eta dt / m_t).  At the
  paper's 1.2e-5 s a 1 mm grain with several cohesive contacts (overlaps ~30 um) is otherwise
  outside the explicit scheme's stability region and spins back and forth for ever (a
  period-2 chatter of ~1 m/s surface speed); for eta dt << m_t it is EDEM's dashpot.
- The total normal force (elastic + damping) may be tensile at the end of a Hertz contact:
  EDEM's restitution formula is exact only then.
``jkr_convention = "lammps"`` is LAMMPS's whole law instead (its normal dashpot, explicit
tangential dashpot and Mindlin stiffness here, :func:`lammps_dashpots`; its lever arms in the
kernels; :mod:`.convention`).  Both laws take ``lammps_law``, a compile-time switch (True where
some pair has the LAMMPS convention): False compiles the EDEM law alone, exactly as it was
(a runtime branch beside it changes how the compiler rounds the EDEM expressions); True adds
the overwrite by LAMMPS's values for the pairs whose convention column says LAMMPS.
"""

import taichi as ti

from .convention import LAMMPS, lammps_critical_normal_force, lammps_normal_damping
from .damping import damping_coefficient
from .normal import elastic_normal, jkr_root
from .pair_table import column_index
from .rolling import CONSTANT_TORQUE, SDS, epsd, sds
from .tangential import lammps_slider, mindlin_tangential, mindlin_tangential_fast

# the columns of pair_params[mat_a, mat_b, :] this law reads (see pair_table.COLUMNS)
P_E = column_index("youngs_modulus_pa")
P_G = column_index("shear_modulus_pa")
P_BETA = column_index("damping_beta")
P_MU_S = column_index("static_friction")
P_MU_R = column_index("rolling_friction")
P_GAMMA = column_index("surface_energy_j_m2")
P_DC3 = column_index("jkr_break_overlap_cubed_m2_per_m")
P_JKR_C = column_index("jkr_overlap_coefficient_sqrt_m")
P_JKR_A = column_index("jkr_attraction_n_per_m1_5")
P_T_DAMP = column_index("tangential_damping_ratio")
P_CONVENTION = column_index("jkr_convention")
P_K_ROLL = column_index("rolling_stiffness_n_m")
P_GAMMA_ROLL = column_index("rolling_damping_n_s_m")
P_VISCO = column_index("viscoelastic_damping_scale")


@ti.func
def lammps_dashpots(pair_params: ti.template(), ma, mb, f_elastic, eta_restitution, v_n, r_eff, m_eff, a):
    """(total normal force, F_ncrit, k_t, explicit eta_t) of LAMMPS's law (:mod:`.convention`):
    its normal dashpot, Thornton's F_ncrit, k_t = 8 G* a with the normal model's contact radius
    a (the JKR a for a JKR pair, also in a neck), the tangential dashpot x_gamma eta_n (no
    implicit correction); ``eta_restitution`` is EDEM's dashpot, LAMMPS's coeff_restitution
    for a Hertz pair.  One function for both laws, which overwrite their EDEM values with these."""
    eta_n = lammps_normal_damping(pair_params[ma, mb, P_VISCO], eta_restitution, m_eff, r_eff, a)
    f_n = f_elastic - eta_n * v_n
    f_ncrit = lammps_critical_normal_force(f_elastic, f_n, pair_params[ma, mb, P_GAMMA], r_eff)
    return f_n, f_ncrit, 8.0 * pair_params[ma, mb, P_G] * a, eta_n * pair_params[ma, mb, P_T_DAMP]


@ti.func
def _tangential(pair_params: ti.template(), ma, mb, mindlin: ti.template(), spring, n, v_t, stiffness, eta, limit,
                dt, lammps_law: ti.template()):
    """(tangential force, updated spring): soil_dem's ``mindlin`` (:func:`mindlin_tangential`
    or its fast form), or LAMMPS's (:func:`lammps_slider`) for a pair with the LAMMPS
    convention where ``lammps_law`` compiles it in."""
    f_t = ti.Vector([0.0, 0.0, 0.0])
    out = ti.Vector([0.0, 0.0, 0.0])
    if ti.static(lammps_law):
        if pair_params[ma, mb, P_CONVENTION] == LAMMPS:
            f_t, out = lammps_slider(spring, n, v_t, stiffness, eta, limit, dt)
        else:
            f_t, out = mindlin(spring, n, v_t, stiffness, eta, limit, dt)
    else:
        f_t, out = mindlin(spring, n, v_t, stiffness, eta, limit, dt)
    return f_t, out


@ti.func
def rolling_resistance(pair_params: ti.template(), ma, mb, rolling_model, mu_r, normal_force, spring_r, n, omega_rel,
                       r_eff, k_n, inertia_roll, rolling_damping, dt):
    """(EPSD or SDS torque on i, type A rolling-resistance force mu_r F, updated rolling spring) of
    the pair's rolling model, F the convention's normal force; nothing when mu_r = 0."""
    torque_i = ti.Vector([0.0, 0.0, 0.0])
    rolling_force = 0.0
    if mu_r > 0.0:
        if rolling_model == CONSTANT_TORQUE:
            rolling_force = mu_r * normal_force
        elif rolling_model == SDS:
            torque_i, spring_r = sds(spring_r, n, omega_rel, r_eff, pair_params[ma, mb, P_K_ROLL],
                                     pair_params[ma, mb, P_GAMMA_ROLL], mu_r, normal_force, dt)
        else:
            torque_i, spring_r = epsd(spring_r, n, omega_rel, mu_r, normal_force, r_eff, k_n, inertia_roll,
                                      rolling_damping, dt)
    return torque_i, rolling_force, spring_r


@ti.func
def contact_law(pair_params: ti.template(), ma, mb, d, n, v_rel, r_eff, m_eff,
                spring_t, spring_r, omega_i, omega_j, inertia_roll, m_tangential, rolling_model,
                rolling_damping, dt, lammps_law: ti.template()):
    """Force on i, EPSD or SDS rolling torque on i (-it on j), the type A rolling-resistance
    force mu_r F (times each particle's radius = its torque magnitude), updated springs.
    F is the convention's normal force (the pair's ``jkr_convention`` column).

    ``n`` points from the partner to particle i; ``v_rel`` is the velocity of i's contact
    point relative to the partner's.  For a wall pass omega_j = wall spin.
    """
    e_eff, g_eff, beta = pair_params[ma, mb, P_E], pair_params[ma, mb, P_G], pair_params[ma, mb, P_BETA]
    mu_s, mu_r, gamma = pair_params[ma, mb, P_MU_S], pair_params[ma, mb, P_MU_R], pair_params[ma, mb, P_GAMMA]
    f_el, a = elastic_normal(d, r_eff, e_eff, gamma)
    # EDEM's stiffnesses use the overlap, not the JKR contact radius: sqrt(R* d) (0 in a neck)
    a_hertz = ti.sqrt(r_eff * ti.max(d, 0.0))
    k_n = 2.0 * e_eff * a_hertz
    k_t = 8.0 * g_eff * a_hertz
    v_n = v_rel.dot(n)
    f_n = f_el - damping_coefficient(beta, k_n, m_eff) * v_n
    coulomb_normal = 4.0 * e_eff * a * a * a / (3.0 * r_eff)  # repulsive part of F_JKR
    if pair_params[ma, mb, P_CONVENTION] == LAMMPS:
        coulomb_normal = lammps_critical_normal_force(f_el, f_n, gamma, r_eff)
    v_t = v_rel - v_n * n
    eta_t = damping_coefficient(beta, k_t, m_eff)
    eta_t = eta_t / (1.0 + eta_t * dt / m_tangential)
    if ti.static(lammps_law):
        if pair_params[ma, mb, P_CONVENTION] == LAMMPS:
            f_n, coulomb_normal, k_t, eta_t = lammps_dashpots(pair_params, ma, mb, f_el, damping_coefficient(
                beta, k_n, m_eff), v_n, r_eff, m_eff, a)
    f_t, spring_t = _tangential(pair_params, ma, mb, mindlin_tangential, spring_t, n, v_t, k_t, eta_t,
                                mu_s * coulomb_normal, dt, lammps_law)
    torque_i, rolling_force, spring_r = rolling_resistance(pair_params, ma, mb, rolling_model, mu_r, coulomb_normal,
                                                           spring_r, n, omega_i - omega_j, r_eff, k_n,
                                                           inertia_roll, rolling_damping, dt)
    return f_n * n + f_t, torque_i, rolling_force, spring_t, spring_r


@ti.func
def released(pair_params: ti.template(), ma, mb, d, inv_r_eff):
    """An existing contact at overlap d is released: below 0 for Hertz, below JKR's d_c(R*) =
    (d_c / R*^(1/3)) R*^(1/3) < 0, tested without a cube root as d^3 / R* <= (d_c / R*^(1/3))^3
    (both sides <= 0 where it matters)."""
    return d < 0.0 and d * d * d * inv_r_eff <= pair_params[ma, mb, P_DC3]


@ti.func
def contact_law_fast(pair_params: ti.template(), ma, mb, d, n, v_rel, r_eff, inv_r_eff, m_eff, spring_t,
                     spring_r, omega_i, omega_j, inv_inertia_roll, inv_m_tangential, rolling_model,
                     rolling_damping, dt, lammps_law: ti.template()):
    """:func:`contact_law` as both drivers evaluate it: the pair's constants precomputed,
    reciprocals of the effective radius, rolling inertia and tangential mass passed in, no
    pow, a third of the square roots and divisions.  The same law, equal to rounding (tests
    compare the two); :func:`contact_law` is the law as written, the reference."""
    e_eff, beta = pair_params[ma, mb, P_E], pair_params[ma, mb, P_BETA]
    mu_s, mu_r = pair_params[ma, mb, P_MU_S], pair_params[ma, mb, P_MU_R]
    jkr_c = pair_params[ma, mb, P_JKR_C]
    a_hertz = ti.sqrt(r_eff * ti.max(d, 0.0))
    a = a_hertz
    attraction = 0.0
    if jkr_c > 0.0:
        root = jkr_root(d, r_eff, jkr_c)
        a = root * root
        attraction = pair_params[ma, mb, P_JKR_A] * a * root
    coulomb_normal = (4.0 / 3.0) * e_eff * a * a * a * inv_r_eff  # repulsive part of F_JKR
    k_n = 2.0 * e_eff * a_hertz
    v_n = v_rel.dot(n)
    eta_n = damping_coefficient(beta, k_n, m_eff)
    f_n = coulomb_normal - attraction - eta_n * v_n
    if pair_params[ma, mb, P_CONVENTION] == LAMMPS:
        coulomb_normal = lammps_critical_normal_force(coulomb_normal - attraction, f_n,
                                                      pair_params[ma, mb, P_GAMMA], r_eff)
    v_t = v_rel - v_n * n
    eta_t = eta_n * pair_params[ma, mb, P_T_DAMP]  # sqrt(St m*) = sqrt(4 G* / E*) sqrt(Sn m*)
    eta_t = eta_t / (1.0 + eta_t * dt * inv_m_tangential)
    k_t = 8.0 * pair_params[ma, mb, P_G] * a_hertz
    if ti.static(lammps_law):
        if pair_params[ma, mb, P_CONVENTION] == LAMMPS:
            f_n, coulomb_normal, k_t, eta_t = lammps_dashpots(
                pair_params, ma, mb, (4.0 / 3.0) * e_eff * a * a * a * inv_r_eff - attraction, eta_n, v_n, r_eff,
                m_eff, a)
    f_t, spring_t = _tangential(pair_params, ma, mb, mindlin_tangential_fast, spring_t, n, v_t, k_t, eta_t,
                                mu_s * coulomb_normal, dt, lammps_law)
    torque_i, rolling_force, spring_r = rolling_resistance(pair_params, ma, mb, rolling_model, mu_r, coulomb_normal,
                                                           spring_r, n, omega_i - omega_j, r_eff, k_n,
                                                           1.0 / inv_inertia_roll, rolling_damping, dt)
    return f_n * n + f_t, torque_i, rolling_force, spring_t, spring_r
