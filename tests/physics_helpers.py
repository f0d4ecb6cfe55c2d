"""Small builders shared by the physics tests."""
import numpy as np

import soil_dem as sd


def materials(*, shear_modulus_pa=2e7, poisson=0.3, density=2500.0, restitution=0.5,
              friction=0.0, rolling=0.0, surface_energy=0.0, wall_shear_modulus_pa=None):
    """A particle material 'p' and a wall material 'w' (rigid unless a modulus is given)."""
    mats = sd.MaterialSet()
    mats.add_material(sd.Material("p", density, poisson, shear_modulus_pa=shear_modulus_pa))
    mats.add_material(sd.Material("w", 7800.0, poisson,
                                  shear_modulus_pa=wall_shear_modulus_pa or 1e20))
    for pair in (("p", "p"), ("p", "w")):
        mats.add_interaction(sd.Interaction(pair, restitution, friction, rolling, surface_energy))
    return mats


def grain_on_plate(mats, radius, overlap, settings, spin=(0.0, 0.0, 0.0), slide=(0.0, 0.0, 0.0)):
    """A grain clamped at ``overlap`` on a plane, sliding at ``slide`` and spinning at ``spin``."""
    sim = sd.Simulation(mats, positions_m=[[0, 0, radius - overlap]], radii_m=[radius], material="p",
                        walls=[sd.Plane("w")], settings=settings,
                        domain_min_m=(-0.05, -0.05, -0.01), domain_max_m=(0.05, 0.05, 0.02))
    sim.set_fixed([0], velocity_m_s=slide)
    sim.set_state(angular_velocities_rad_s=[spin])
    return sim


def hertz_impact(m_eff, r_eff, e_eff, v_rel):
    """Hertz theory: peak overlap, peak force and duration of an elastic impact."""
    d_max = (15.0 * m_eff * v_rel**2 / (16.0 * e_eff * np.sqrt(r_eff))) ** 0.4
    f_max = 4.0 / 3.0 * e_eff * np.sqrt(r_eff) * d_max**1.5
    duration = 2.9432 * d_max / v_rel
    return d_max, f_max, duration


def crossing(t0, y0, t1, y1):
    """Linear interpolation of the time where y crosses zero between two samples."""
    return t0 + (t1 - t0) * y0 / (y0 - y1)


# ---- the kernels' law (contact_law_fast) against the reference law (contact_law)

LAW_SLICES = ((slice(0, 3), slice(3, 6)), (slice(6, 9), slice(9, 12)), (slice(12, 15), slice(15, 18)),
              (slice(18, 21), slice(21, 24)), (slice(24, 25), slice(25, 26)))  # force, springs, torque, rolling
_LAW_KERNEL = []


def random_contacts(count, seed, rolling_spring_scale=1e-8):
    """Random contacts, one per row: overlap (stretched JKR necks too), R*, m*, normal, relative
    velocity, tangential and rolling springs, both spins, inertia and tangential mass."""
    rng = np.random.default_rng(seed)
    inp = np.zeros((count, 23))
    inp[:, 0] = rng.uniform(-2e-6, 6e-5, count)
    inp[:, 1] = rng.uniform(0.5e-3, 1.0e-3, count)
    inp[:, 2] = rng.uniform(5e-6, 5e-5, count)
    inp[:, 3:6] = rng.normal(size=(count, 3))
    inp[:, 6:9] = rng.normal(size=(count, 3)) * rng.choice([1e-3, 0.05, 1.0], (count, 1))
    inp[:, 9:15] = rng.normal(size=(count, 6)) * np.array([1e-6] * 3 + [rolling_spring_scale] * 3)
    inp[:, 15:21] = rng.normal(size=(count, 6)) * 5
    inp[:, 21] = rng.uniform(1e-11, 1e-10, count)
    inp[:, 22] = rng.uniform(1e-6, 1e-5, count)
    return inp


def compare_laws(table, inp, model, mat):
    """Both laws on every row of ``inp`` for the pair (mat, mat) of ``table``: columns 0-2 / 3-5
    force, 6-8 / 9-11 tangential spring, 12-14 / 15-17 rolling torque, 18-20 / 21-23 rolling
    spring, 24 / 25 rolling-resistance force (reference / parallel)."""
    from soil_dem import runtime
    runtime.init()
    if not _LAW_KERNEL:
        import taichi as ti

        from soil_dem.contact.law import contact_law, contact_law_fast
        nd = ti.types.ndarray

        @ti.kernel
        def compare(pair_params: nd(ndim=3), inp: nd(ndim=2), out: nd(ndim=2), model: ti.i32, mat: ti.i32):
            for k in range(inp.shape[0]):
                d, r, m = inp[k, 0], inp[k, 1], inp[k, 2]
                n = ti.Vector([inp[k, 3], inp[k, 4], inp[k, 5]]).normalized()
                v = ti.Vector([inp[k, 6], inp[k, 7], inp[k, 8]])
                st = ti.Vector([inp[k, 9], inp[k, 10], inp[k, 11]])
                sr = ti.Vector([inp[k, 12], inp[k, 13], inp[k, 14]])
                wi = ti.Vector([inp[k, 15], inp[k, 16], inp[k, 17]])
                wj = ti.Vector([inp[k, 18], inp[k, 19], inp[k, 20]])
                f1, t1, rf1, s1, q1 = contact_law(pair_params, mat, mat, d, n, v, r, m, st, sr, wi, wj,
                                                  inp[k, 21], inp[k, 22], model, 0.3, 1.2e-5, True)
                f2, t2, rf2, s2, q2 = contact_law_fast(pair_params, mat, mat, d, n, v, r, 1.0 / r, m, st, sr,
                                                       wi, wj, 1.0 / inp[k, 21], 1.0 / inp[k, 22],
                                                       model, 0.3, 1.2e-5, True)
                for c in ti.static(range(3)):
                    out[k, c], out[k, 3 + c] = f1[c], f2[c]
                    out[k, 6 + c], out[k, 9 + c] = s1[c], s2[c]
                    out[k, 12 + c], out[k, 15 + c] = t1[c], t2[c]
                    out[k, 18 + c], out[k, 21 + c] = q1[c], q2[c]
                out[k, 24], out[k, 25] = rf1, rf2

        _LAW_KERNEL.append(compare)
    out = np.zeros((len(inp), 26))
    _LAW_KERNEL[0](np.ascontiguousarray(table), inp, out, model, mat)
    return out


def assert_laws_agree(out, rtol=1e-11):
    for a, b in LAW_SLICES:
        scale = np.abs(out[:, a]).max(axis=1, keepdims=True) + 1e-300
        assert np.all(np.abs(out[:, a] - out[:, b]) <= rtol * scale)


def pull_apart(sim, radius_m, unit_m, steps_per_unit, approach_points):
    """Displacement-controlled test of two equal grains on the x axis: ``approach_points``
    overlaps from -0.5 to +1 ``unit_m``, then a separation at constant speed, ``steps_per_unit``
    steps per unit, down to -3 units.  Returns the (overlaps, forces on grain 1 along +x) of the
    separation, one per step."""
    speed = unit_m / steps_per_unit / sim.settings.time_step_s
    d_values = np.concatenate([np.linspace(-0.5, 1.0, approach_points),
                               np.arange(1.0, -3.0, -1 / steps_per_unit)]) * unit_m
    overlaps, forces = [], []
    for d in d_values:
        gap = 2 * radius_m - d
        sim.set_state(positions_m=[[-gap / 2, 0, 0], [gap / 2, 0, 0]],
                      velocities_m_s=[[-speed / 2, 0, 0], [speed / 2, 0, 0]])
        sim.step(1)
        x = sim.positions()
        overlaps.append(2 * radius_m - (x[1, 0] - x[0, 0]))
        forces.append(sim.forces()[1, 0])  # +x on particle 1 = repulsion
    return np.array(overlaps[approach_points:]), np.array(forces[approach_points:])


def assert_conserves_momentum(sim, duration_s):
    """Run ``sim`` (no gravity, no walls) for ``duration_s``: contacts form and the total
    momentum stays put to 1e-12 of the sum of |m v|."""
    m = sim.masses()[:, None]
    scale = np.sum(m * np.abs(sim.velocities()))
    p0 = np.sum(m * sim.velocities(), axis=0)
    sim.run(duration_s=duration_s)
    assert sim.contact_count() > 0
    assert np.all(np.abs(np.sum(m * sim.velocities(), axis=0) - p0) < 1e-12 * scale)
