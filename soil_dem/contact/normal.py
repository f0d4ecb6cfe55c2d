"""Normal elastic force: Hertz, and JKR cohesion in EDEM's form (paper eq. 8 and 11).

JKR: F = 4 E* a^3 / (3 R*) - 4 sqrt(pi gamma E*) a^1.5 (positive = repulsive) with
d = a^2 / R* - sqrt(4 pi gamma a / E*).  We follow the *stable* (large-a) branch, the one a
quasi-static separation follows, and break the contact at EDEM's cut-off overlap
d_c = d(a_c) < 0 (:func:`soil_dem.contact.jkr.jkr_break_overlap`: the same law on the host,
in plain Python).  On that branch the force at d_c is -1.832 pi gamma R*; the load-controlled
pull-off (the force minimum) is -3 pi gamma R*.  The inversion a(d) is closed-form (Ferrari's
quartic solution), no iteration.
"""

import math

import taichi as ti
from taichi.lang import impl

PI = math.pi


CBRT_GUESS = 0x2A9F7893782DA1CE  # bits(x) / 3 + this: x^(1/3) within 3.2 % for every f64 x > 0


@ti.func
def cbrt(x):
    """x^(1/3) for x > 0 (0 for x <= 0), within 3 ulp in f64 (60 % correctly rounded, 38 %
    1 ulp off: tests/engine/test_drivers.py): the exponent divided by 3 in the bit pattern,
    then three Halley steps y <- y (y^3 + 2x) / (2y^3 + x) (the error goes 3e-2 -> 2e-5 ->
    6e-15 -> rounding).  Computed in f64 at either precision.  It replaces
    ``pow(x, 1/3)``: pow was a quarter of the serial driver's time on a JKR heap (perf)."""
    xd = ti.cast(x, ti.f64)
    y = ti.cast(0.0, ti.f64)
    if xd > 0.0:
        y = ti.bit_cast(ti.bit_cast(xd, ti.u64) // ti.u64(3) + ti.u64(CBRT_GUESS), ti.f64)
        for _ in ti.static(range(3)):
            y3 = y * y * y
            y = y * (y3 + 2.0 * xd) / (2.0 * y3 + xd)
    return ti.cast(y, impl.get_runtime().default_fp)


@ti.func
def jkr_contact_radius(d, r_eff, e_eff, gamma):
    """Contact radius a on the stable branch of d = a^2/R - sqrt(4 pi gamma a / E)."""
    return jkr_contact_radius_c(d, r_eff, ti.sqrt(4.0 * PI * gamma / e_eff))


@ti.func
def jkr_contact_radius_c(d, r_eff, c):
    """The same with c = sqrt(4 pi gamma / E*) given: d = a^2/R - c sqrt(a)."""
    # u = sqrt(a) solves u^4 + p u + q = 0, p = -c R, q = -d R; y is the resolvent root.
    p = -c * r_eff
    big_p = d * r_eff
    big_q = -p * p / 8.0
    disc = big_q * big_q / 4.0 + big_p * big_p * big_p / 27.0
    y = 0.0
    if disc >= 0.0:
        u = cbrt(-big_q / 2.0 + ti.sqrt(disc))  # > 0: -Q/2 = p^2/16
        v = big_p / (3.0 * u)
        if big_p >= 0.0:
            y = -big_q / (u * u + u * v + v * v)  # u - v without cancellation
        else:
            y = u - v
    else:
        m = 2.0 * ti.sqrt(-big_p / 3.0)
        y = m * ti.cos(ti.acos(ti.math.clamp(3.0 * big_q / (big_p * m), -1.0, 1.0)) / 3.0)
    s2y = ti.sqrt(2.0 * y)
    root = 0.5 * (s2y + ti.sqrt(ti.max(-2.0 * y - 2.0 * p / s2y, 0.0)))
    return root * root


@ti.func
def elastic_normal(d, r_eff, e_eff, gamma):
    """(elastic normal force, contact radius a) for overlap d (negative: JKR neck)."""
    a = 0.0
    force = 0.0
    if gamma > 0.0:
        a = jkr_contact_radius(d, r_eff, e_eff, gamma)
        force = 4.0 * e_eff * a * a * a / (3.0 * r_eff) - 4.0 * ti.sqrt(PI * gamma * e_eff) * a * ti.sqrt(a)
    else:
        a = ti.sqrt(r_eff * ti.max(d, 0.0))
        force = 4.0 * e_eff * a * a * a / (3.0 * r_eff)
    return force, a


@ti.func
def jkr_root(d, r_eff, c):
    """sqrt(a) on the stable branch, c = sqrt(4 pi gamma / E*): :func:`jkr_contact_radius_c`
    with two divisions fewer (the kernels' form; equal to rounding)."""
    p = -c * r_eff
    big_p = d * r_eff
    big_q = -0.125 * p * p
    disc = 0.25 * big_q * big_q + big_p * big_p * big_p / 27.0
    y = 0.0
    if disc >= 0.0:
        u = cbrt(-0.5 * big_q + ti.sqrt(disc))
        if big_p >= 0.0:
            # u - v with v = P / (3u), written without cancellation: -Q u^2 / (u^4 + P/3 u^2 + (P/3)^2)
            u2 = u * u
            third = big_p / 3.0
            y = -big_q * u2 / (u2 * u2 + third * u2 + third * third)
        else:
            y = u - big_p / (3.0 * u)
    else:
        m = 2.0 * ti.sqrt(-big_p / 3.0)
        y = m * ti.cos(ti.acos(ti.math.clamp(3.0 * big_q / (big_p * m), -1.0, 1.0)) / 3.0)
    s2y = ti.sqrt(2.0 * y)
    return 0.5 * (s2y + ti.sqrt(ti.max(-2.0 * y - 2.0 * p / s2y, 0.0)))
