"""Mindlin no-slip tangential spring with history, capped by Coulomb static friction."""

import taichi as ti

# LAMMPS rotates a history into the tangent plane only when its normal part, as a force, is above
# this fraction of the limit (EPSILON of LAMMPS's gran_sub_mod_tangential.cpp and _rolling.cpp)
FRAME_EPSILON = 1e-10


@ti.func
def rotate_into_plane(vec, n):
    """Project a history vector onto the current tangent plane, keeping its length."""
    length = vec.norm()
    projected = vec - n * n.dot(vec)
    p_len = projected.norm()
    out = ti.Vector([0.0, 0.0, 0.0])
    if p_len > 0.0:
        out = projected * (length / p_len)
    return out


@ti.func
def mindlin_tangential(spring, n, v_t, stiffness, eta, limit, dt):
    """(tangential force on particle i, updated spring displacement).

    The spring displacement accumulates the relative tangential velocity; when the trial
    force exceeds ``limit`` (mu_s times the Coulomb normal force) the contact slides and the
    spring is reset to the length that reproduces the limiting force.
    """
    spring = rotate_into_plane(spring, n) + v_t * dt
    force = -stiffness * spring - eta * v_t
    magnitude = force.norm()
    if magnitude > limit:
        if magnitude > 0.0:
            force = force * (limit / magnitude)
        if stiffness > 0.0:
            spring = -(force + eta * v_t) / stiffness
    return force, spring


@ti.func
def mindlin_tangential_fast(spring, n, v_t, stiffness, eta, limit, dt):
    """:func:`mindlin_tangential` with one square root and one division fewer while sticking
    (the parallel driver's form; equal to rounding)."""
    projected = spring - n * n.dot(spring)
    p2 = projected.norm_sqr()
    rotated = ti.Vector([0.0, 0.0, 0.0])
    if p2 > 0.0:
        rotated = projected * ti.sqrt(spring.norm_sqr() / p2)
    spring = rotated + v_t * dt
    force = -stiffness * spring - eta * v_t
    m2 = force.norm_sqr()
    if m2 > limit * limit:
        force = force * (limit / ti.sqrt(m2))
        if stiffness > 0.0:
            spring = -(force + eta * v_t) / stiffness
    return force, spring


@ti.func
def lammps_slider(spring, n, v_t, stiffness, eta, limit, dt):
    """(force, updated spring) of LAMMPS 2025's spring-dashpot-slider on a history ``spring``
    driven by the velocity ``v_t`` in the tangent plane of ``n``: its ``tangential mindlin``
    (the ``jkr_convention = "lammps"`` law) and its ``rolling sds`` (:func:`.rolling.sds`).  As
    :func:`mindlin_tangential`, except that the history is rotated into the tangent plane only
    when its normal part is worth more than FRAME_EPSILON of the limit as a force (k |xi . n| >
    1e-10 x the limit), and a contact whose updated history is zero has no force above the
    limit (LAMMPS zeroes it)."""
    if ti.abs(spring.dot(n)) * stiffness > FRAME_EPSILON * limit:
        spring = rotate_into_plane(spring, n)
    spring = spring + v_t * dt
    force = -stiffness * spring - eta * v_t
    magnitude = force.norm()
    if magnitude > limit:
        if spring.norm() > 0.0 and stiffness > 0.0:
            force = force * (limit / magnitude)
            spring = -(force + eta * v_t) / stiffness
        else:
            force = ti.Vector([0.0, 0.0, 0.0])
    return force, spring
