"""Rolling friction: EDEM's type A (constant directional torque) and type C (EPSD).

Type A: tau_i = -mu_r F R_i w_i / |w_i| with the particle's own angular velocity; it
reverses sign as w_i changes sign, so it chatters about rest.  The contact law therefore
returns only its magnitude mu_r F (times R_i by the caller); the kernels sum the magnitudes
per particle and apply them in the velocity update as a deceleration of the spin that may
stop it but never reverse it.  Applied as a torque, the sum over several cohesive contacts
(whose normal force is hundreds of times the grain weight) reverses w in every step and a
resting grain spins back and forth at metres per second of surface speed; while a grain
rolls the two forms are identical.
Type C (elastic-plastic spring-dashpot, Ai et al. 2011): a rotational spring
k_r = 2.25 k_n mu_r^2 R_r^2 on the relative rolling rotation, capped at mu_r R_r F, with a
dashpot C_r = 2 eta_r sqrt(I_r k_r) while the spring is below its cap; it holds a particle
at rest on a slope below tan(theta) = mu_r.
SDS (LAMMPS ``rolling sds k_roll gamma_roll mu_roll``, Luding 2008 / Wang et al. 2015): a
spring-dashpot-slider on the relative rolling displacement xi (m), accumulated from the
rolling velocity v_roll = R* (w_i - w_j) x n; F_r = -k_roll xi - gamma_roll v_roll, capped
at mu_roll F_ncrit (the convention's normal force, :mod:`.convention`; on the cap xi is set
back to the length that gives the capped force, as the tangential spring); torque on i
R* n x F_r (minus that on j).  As in LAMMPS, xi is rotated into the tangent plane (keeping its
length) only when its normal part is worth more than 1e-10 of the limit (k_roll |xi . n| >
1e-10 mu_roll F_ncrit).  So a small rolling displacement gives |torque| =
k_roll xi R*, and a sliding (rolling) contact mu_roll F_ncrit R*.
"""

import taichi as ti

from .tangential import lammps_slider, rotate_into_plane

CONSTANT_TORQUE = 0  # EDEM type A
EPSD = 1  # EDEM type C
SDS = 2  # LAMMPS rolling sds
MODELS = {"constant_torque": CONSTANT_TORQUE, "epsd": EPSD, "sds": SDS}

_OMEGA_TINY = 1e-12  # rad/s: below this the direction of w is undefined


@ti.func
def spin_after_rolling_resistance(omega, torque_magnitude, inertia, dt):
    """Type A: decelerate the spin by torque_magnitude dt / I, stopping at zero."""
    return spin_after_drop(omega, torque_magnitude * dt / inertia)


@ti.func
def spin_after_drop(omega, drop):
    """The spin ``omega`` slowed by ``drop`` (rad/s) in magnitude, stopping at zero."""
    w = omega.norm()
    out = ti.Vector([0.0, 0.0, 0.0])
    if w > drop and w > _OMEGA_TINY:
        out = omega * (1.0 - drop / w)
    return out


@ti.func
def epsd(spring, n, omega_rel, mu_r, normal_force, r_roll, k_n, inertia_roll, damping_ratio, dt):
    """(torque on particle i, updated spring moment) of the EPSD model."""
    omega_roll = omega_rel - n * n.dot(omega_rel)  # twisting is not rolling
    k_r = 2.25 * k_n * mu_r * mu_r * r_roll * r_roll
    spring = rotate_into_plane(spring, n) - k_r * omega_roll * dt
    limit = mu_r * r_roll * ti.abs(normal_force)
    torque = ti.Vector([0.0, 0.0, 0.0])
    magnitude = spring.norm()
    if magnitude > limit:
        if magnitude > 0.0:
            spring = spring * (limit / magnitude)
        torque = spring  # fully mobilised: no dashpot
    else:
        torque = spring - 2.0 * damping_ratio * ti.sqrt(inertia_roll * k_r) * omega_roll
    return torque, spring


@ti.func
def sds(spring, n, omega_rel, r_eff, k_roll, gamma_roll, mu_r, normal_force, dt):
    """(torque on particle i, updated rolling displacement xi) of LAMMPS's rolling sds.

    ``spring`` is xi (m), ``omega_rel`` = w_i - w_j, ``n`` points from the partner to i,
    ``normal_force`` the convention's F_ncrit (>= 0); k_roll > 0 (N/m), gamma_roll (N s/m).
    """
    v_roll = r_eff * omega_rel.cross(n)
    force, spring = lammps_slider(spring, n, v_roll, k_roll, gamma_roll, mu_r * normal_force, dt)
    return r_eff * n.cross(force), spring
