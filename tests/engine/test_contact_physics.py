"""Contact laws against analytic results (Hertz, restitution, JKR, friction, rolling)."""
import math

import numpy as np
import pytest
from physics_helpers import crossing, hertz_impact, materials, pull_apart

import soil_dem as sd

ZERO_G = (0.0, 0.0, 0.0)


def _impact(mats, radius, v, wall, dt):
    if wall:
        x = np.array([[0, 0, radius * 1.0001]])
        vel = np.array([[0, 0, -v]])
        walls = [sd.Plane("w")]
    else:
        x = np.array([[-radius * 1.0001, 0, 0], [radius * 1.0001, 0, 0]])
        vel = np.array([[v, 0, 0], [-v, 0, 0]])
        walls = []
    settings = sd.SimulationSpec(time_step_s=dt, gravity_m_s2=ZERO_G)
    sim = sd.Simulation(mats, positions_m=x, radii_m=np.full(len(x), radius), material="p",
                        velocities_m_s=vel, walls=walls, settings=settings,
                        domain_min_m=(-0.1, -0.1, -0.1), domain_max_m=(0.1, 0.1, 0.1))
    return sim


def _overlap(sim, radius, wall):
    x = sim.positions()
    if wall:
        return radius - x[0, 2]
    return 2 * radius - np.linalg.norm(x[1] - x[0])


def _track_impact(sim, radius, wall, max_steps):
    """Step one at a time through the contact: start/end times, peak overlap and force."""
    times, overlaps, forces = [], [], []
    for _ in range(max_steps):
        sim.step(1)
        d = _overlap(sim, radius, wall)
        times.append(sim.time_s)
        overlaps.append(d)
        forces.append(np.linalg.norm(sim.forces()[0]))
        if len(overlaps) > 2 and overlaps[-1] < 0 < max(overlaps):
            break
    times, overlaps, forces = map(np.asarray, (times, overlaps, forces))
    inside = np.flatnonzero(overlaps > 0)
    a, b = inside[0], inside[-1]
    t_start = crossing(times[a - 1], overlaps[a - 1], times[a], overlaps[a])
    t_end = crossing(times[b], overlaps[b], times[b + 1], overlaps[b + 1])
    return t_end - t_start, overlaps.max(), forces.max()


@pytest.mark.parametrize("wall", [False, True], ids=["sphere-sphere", "sphere-plane"])
def test_hertz_normal_impact_matches_theory(wall):
    radius, young, nu, rho, v = 0.01, 48e9, 0.2, 2800.0, 10.0
    mats = materials(shear_modulus_pa=young / (2 * (1 + nu)), poisson=nu, density=rho, restitution=1.0)
    mass = rho * 4 / 3 * math.pi * radius**3
    e_eff = young / (2 * (1 - nu**2)) if not wall else young / (1 - nu**2)
    m_eff, r_eff, v_rel = (mass / 2, radius / 2, 2 * v) if not wall else (mass, radius, v)
    d_max, f_max, duration = hertz_impact(m_eff, r_eff, e_eff, v_rel)
    sim = _impact(mats, radius, v, wall, dt=duration / 400)
    got_duration, got_d, got_f = _track_impact(sim, radius, wall, 2000)
    assert got_duration == pytest.approx(duration, rel=0.01)
    assert got_d == pytest.approx(d_max, rel=0.01)
    assert got_f == pytest.approx(f_max, rel=0.01)


@pytest.mark.parametrize("restitution", [0.1, 0.262, 0.5, 0.9])
@pytest.mark.parametrize("radius", [1e-3, 2e-3])
@pytest.mark.parametrize("wall", [False, True], ids=["sphere-sphere", "sphere-plane"])
def test_restitution_coefficient_is_the_input(restitution, radius, wall):
    mats = materials(restitution=restitution)
    v = 0.5
    mass = 2500 * 4 / 3 * math.pi * radius**3
    e_eff = 2 * 2e7 * 1.3 / (2 * (1 - 0.09)) if not wall else 2 * 2e7 * 1.3 / (1 - 0.09)
    m_eff, r_eff, v_rel = (mass / 2, radius / 2, 2 * v) if not wall else (mass, radius, v)
    duration = hertz_impact(m_eff, r_eff, e_eff, v_rel)[2]
    sim = _impact(mats, radius, v, wall, dt=duration / 300)
    sim.run(duration_s=3 * duration)
    vel = sim.velocities()
    v_after = vel[0, 2] if wall else vel[1, 0] - vel[0, 0]
    v_before = v if wall else 2 * v
    assert v_after / v_before == pytest.approx(restitution, rel=0.01)


def _jkr_pair(gamma, radius=1.5e-3):
    mats = materials(shear_modulus_pa=5.74e6, density=1622.5, restitution=0.5, surface_energy=gamma)
    x = np.array([[-radius, 0, 0], [radius, 0, 0]])
    settings = sd.SimulationSpec(time_step_s=1e-6, gravity_m_s2=ZERO_G)
    sim = sd.Simulation(mats, positions_m=x, radii_m=[radius, radius], material="p",
                        settings=settings, domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    e_eff = 2 * 5.74e6 * 1.3 / (2 * (1 - 0.09))
    return sim, radius / 2, e_eff


def _jkr_force_of_overlap(d, r_eff, e_eff, gamma):
    """Analytic stable branch: F(d) by solving d(a) on the large-a branch numerically."""
    from scipy.optimize import brentq
    a_min = (math.sqrt(math.pi * gamma / e_eff) * r_eff / 2) ** (2 / 3)  # where d(a) is minimal
    d_of_a = lambda a: a * a / r_eff - math.sqrt(4 * math.pi * gamma * a / e_eff) - d  # noqa: E731
    a = brentq(d_of_a, a_min, 10 * a_min + math.sqrt(r_eff * max(d, 0) * 4 + 1e-30))
    return 4 * e_eff * a**3 / (3 * r_eff) - 4 * math.sqrt(math.pi * gamma * e_eff) * a**1.5


def test_jkr_quasi_static_separation():
    """Displacement-controlled separation: F(d) follows the stable branch, its extremum is
    the pull-off 3 pi gamma R*, and the contact releases at EDEM's cut-off d_c."""
    from soil_dem.contact.jkr import jkr_break_overlap
    gamma = 10.0
    sim, r_eff, e_eff = _jkr_pair(gamma)
    radius = 2 * r_eff
    unit = (r_eff * gamma**2 / e_eff**2) ** (1 / 3)
    d_c = jkr_break_overlap(r_eff, e_eff, gamma)
    assert d_c / unit == pytest.approx(-2.5449, abs=2e-4)
    # bring the pair into contact at d = +1 unit, then pull apart at constant speed
    # (4000 steps per length unit: quasi-static)
    d_pull, f_pull = pull_apart(sim, radius, unit, steps_per_unit=4000, approach_points=60)
    attached = f_pull != 0.0
    # the extremum is the pull-off force
    assert -f_pull.min() == pytest.approx(3 * math.pi * gamma * r_eff, rel=0.01)
    assert d_pull[np.argmin(f_pull)] / unit == pytest.approx(-1.2277, abs=0.01)
    # released at d_c: last attached overlap just above it, first released just below
    last = np.flatnonzero(attached)[-1]
    assert d_pull[last] > d_c and d_pull[last + 1] <= d_c + 1e-3 * unit
    assert -f_pull[last] / (math.pi * gamma * r_eff) == pytest.approx(1.832, rel=0.01)
    # and the whole curve is the analytic stable branch (damping is negligible here)
    sample = np.flatnonzero(attached)[::400]
    for k in sample:
        expected = _jkr_force_of_overlap(d_pull[k], r_eff, e_eff, gamma)
        assert f_pull[k] == pytest.approx(expected, rel=0.01, abs=1e-3 * gamma * r_eff)


def test_jkr_sphere_on_plate_settles_at_zero_force_overlap():
    gamma, radius = 2.0, 1.5e-3
    mats = materials(shear_modulus_pa=5.74e6, density=1622.5, restitution=0.3, surface_energy=gamma)
    settings = sd.SimulationSpec(time_step_s=2e-6, gravity_m_s2=ZERO_G)
    sim = sd.Simulation(mats, positions_m=[[0, 0, radius]], radii_m=[radius], material="p",
                        walls=[sd.Plane("w")], settings=settings,
                        domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    sim.run(duration_s=0.05)
    e_eff = 2 * 5.74e6 * 1.3 / (1 - 0.09)
    a0 = (9 * math.pi * gamma * radius**2 / e_eff) ** (1 / 3)  # F = 0 on the stable branch
    d0 = a0**2 / radius - math.sqrt(4 * math.pi * gamma * a0 / e_eff)
    assert radius - sim.positions()[0, 2] == pytest.approx(d0, rel=0.01)
    assert np.linalg.norm(sim.velocities()) < 1e-5


def _single_sphere_on_plate(mats, radius, v0=(0, 0, 0), w0=(0, 0, 0), gravity=(0, 0, -9.81), dt=2e-6):
    settings = sd.SimulationSpec(time_step_s=dt, gravity_m_s2=gravity, rolling_model="constant_torque")
    return settings, dict(positions_m=[[0, 0, radius * 0.99995]], radii_m=[radius], material="p",
                          velocities_m_s=[v0], angular_velocities_rad_s=[w0], walls=[sd.Plane("w")],
                          domain_min_m=(-1, -1, -0.01), domain_max_m=(1, 1, 0.05))


def test_sliding_sphere_starts_rolling_at_five_sevenths():
    mu, g, v0, radius = 0.3, 9.81, 0.5, 2e-3
    mats = materials(friction=mu, restitution=0.3)
    settings, kw = _single_sphere_on_plate(mats, radius, v0=(v0, 0, 0))
    sim = sd.Simulation(mats, settings=settings, **kw)
    t_roll = 2 * v0 / (7 * mu * g)  # sliding from t = 0
    samples = []
    sim.run(duration_s=1.5 * t_roll, callback=lambda s: samples.append(
        (s.time_s, s.velocities()[0, 0], s.angular_velocities()[0, 1])), every=50)
    t, v, w = map(np.array, zip(*samples))
    slip = v - w * radius  # contact-point velocity (w_y > 0 rolls towards +x)
    rolling_from = t[np.flatnonzero(np.abs(slip) < 1e-3 * v0)[0]]
    assert rolling_from == pytest.approx(t_roll, rel=0.02)
    assert v[-1] == pytest.approx(5 / 7 * v0, rel=0.01)


def test_rolling_friction_type_a_decelerates_at_analytic_rate_and_stops():
    mu_r, g, v0, radius = 0.1, 9.81, 0.2, 2e-3
    mats = materials(friction=0.5, rolling=mu_r, restitution=0.3)
    settings, kw = _single_sphere_on_plate(mats, radius, v0=(v0, 0, 0), w0=(0, v0 / radius, 0))
    sim = sd.Simulation(mats, settings=settings, **kw)
    sim.run(duration_s=0.005)
    v_a = sim.velocities()[0, 0]
    t_a = sim.time_s
    sim.run(duration_s=0.05)
    decel = (v_a - sim.velocities()[0, 0]) / (sim.time_s - t_a)
    assert decel == pytest.approx(5 / 7 * mu_r * g, rel=0.02)
    t_stop = v_a / (5 / 7 * mu_r * g)
    sim.run(duration_s=t_stop + 0.05 - (sim.time_s - t_a))
    assert abs(sim.velocities()[0, 0]) < 0.01 * v0  # stopped (type A chatters about rest)


@pytest.mark.parametrize("tan_ratio, holds", [(0.5, True), (2.0, False)])
def test_rolling_friction_type_c_holds_sphere_on_slope_below_threshold(tan_ratio, holds):
    """EPSD: a sphere on a slope with tan(theta) < mu_r stays put; above it, it rolls."""
    mu_r, g, radius = 0.1, 9.81, 2e-3
    theta = math.atan(tan_ratio * mu_r)
    gravity = (g * math.sin(theta), 0.0, -g * math.cos(theta))  # slope = tilted gravity
    mats = materials(friction=0.8, rolling=mu_r, restitution=0.3)
    settings = sd.SimulationSpec(time_step_s=2e-6, gravity_m_s2=gravity, rolling_model="epsd")
    _, kw = _single_sphere_on_plate(mats, radius)
    sim = sd.Simulation(mats, settings=settings, **kw)
    sim.run(duration_s=0.2)
    travelled = abs(sim.positions()[0, 0])
    if holds:
        assert travelled < 0.01 * radius
        assert abs(sim.velocities()[0, 0]) < 1e-4
    else:
        assert travelled > radius
