"""Parallel bonds against beam theory: stiffness, breakage, energy, a bonded cantilever."""
import math

import numpy as np
import pytest
from physics_helpers import materials

import soil_dem as sd

R = 1e-3  # particle radius
RB = 1e-3  # bond radius
KN, KT = 3.5e7, 2.4e7  # paper's stiffness per unit area (N/m^3)
# the paper's critical stresses (3.1e7 / 2.1e7 Pa) with its stiffnesses need 0.9 m of stretch to
# break a bond; these tests use stresses 10^4 x lower so that a bond breaks after ~0.09 mm,
# where the bond axis has turned by less than 3 deg (small-displacement theory holds)
SIGMA_C, TAU_C = 3.1e3, 2.1e3
AREA, POLAR = math.pi * RB**2, math.pi * RB**4 / 2
INERTIA = POLAR / 2
GAP = 2.04 * R  # centre distance: the particles do not touch, only the bond acts
BOND = dict(bond_radius_m=RB, normal_stiffness_n_m3=KN, shear_stiffness_n_m3=KT,
            critical_normal_stress_pa=SIGMA_C, critical_shear_stress_pa=TAU_C, contact_radius_m=1.05 * R)


def _pair(gravity=(0, 0, 0), dt=1e-6, **bond):
    mats = materials(shear_modulus_pa=5.74e6, density=1622.5)
    sim = sd.Simulation(mats, positions_m=[[0, 0, 0], [GAP, 0, 0]], radii_m=[R, R], material="p",
                        settings=sd.SimulationSpec(time_step_s=dt, gravity_m_s2=gravity),
                        domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    assert sim.form_bonds(**{**BOND, **bond}) == 1
    return sim


def _drive(sim, steps, velocity=(0, 0, 0), spin=(0, 0, 0)):
    """Hold particle 0, move particle 1 with a prescribed velocity / spin (both fixed, so the
    integrator does not alter the prescribed motion)."""
    sim.set_fixed([0, 1])
    x1 = np.array([GAP, 0, 0], float)
    dt = sim.settings.time_step_s
    for _ in range(steps):
        sim.set_state(positions_m=[[0, 0, 0], x1], velocities_m_s=[[0, 0, 0], velocity],
                      angular_velocities_rad_s=[[0, 0, 0], spin])
        sim.step(1)
        x1 = x1 + np.asarray(velocity) * dt
    return sim.bonds()


@pytest.mark.parametrize("direction", [1.0, -1.0], ids=["tension", "compression"])
def test_axial_force_is_kn_area_extension(direction):
    sim = _pair()
    u, steps = 1e-3 * direction, 200
    bonds = _drive(sim, steps, velocity=(u, 0, 0))
    extension = u * steps * 1e-6
    # force on particle 0 points towards particle 1 in tension (+x), away in compression
    assert bonds["normal_force_n"][0, 0] == pytest.approx(KN * AREA * extension, rel=1e-9)


def test_shear_torsion_and_bending_stiffness():
    u, steps, dt = 1e-3, 200, 1e-6
    shear = _drive(_pair(), steps, velocity=(0, u, 0))
    assert np.linalg.norm(shear["shear_force_n"][0]) == pytest.approx(KT * AREA * u * steps * dt, rel=1e-4)
    spin = 0.5  # rad/s
    twist = _drive(_pair(), steps, spin=(spin, 0, 0))
    assert np.linalg.norm(twist["twisting_moment_n_m"][0]) == pytest.approx(KT * POLAR * spin * steps * dt, rel=1e-9)
    bend = _drive(_pair(), steps, spin=(0, 0, spin))
    assert np.linalg.norm(bend["bending_moment_n_m"][0]) == pytest.approx(KN * INERTIA * spin * steps * dt, rel=1e-9)


def _steps_to_break(direction, u=1.0, dt=1e-6, limit=10_000):
    """Pull particle 1 at a prescribed speed along ``direction``; the step the bond breaks."""
    sim = _pair()
    sim.set_fixed([0, 1])
    velocity = u * np.asarray(direction, float)
    x1 = np.array([GAP, 0, 0])
    for step in range(1, limit):
        sim.set_state(positions_m=[[0, 0, 0], x1], velocities_m_s=[[0, 0, 0], velocity])
        sim.step(1)
        x1 = x1 + velocity * dt
        if sim.bond_counts()["intact"] == 0:
            return step, sim.bond_counts()
    raise AssertionError("the bond did not break")


def test_breaks_exactly_at_critical_normal_stress():
    step, counts = _steps_to_break((1, 0, 0))
    expected = SIGMA_C / KN / 1e-6  # steps until kn * extension = sigma_c
    assert step == math.floor(expected) + 1  # the first step past the critical stress
    assert counts == {"intact": 0, "broken_normal": 1, "broken_shear": 0}


def test_breaks_exactly_at_critical_shear_stress():
    step, counts = _steps_to_break((0, 1, 0))
    expected = TAU_C / KT / 1e-6  # steps until kt * displacement = tau_c
    # pure shear (no rotation): tau = |Ft| / A = kt * displacement, up to the turn of the
    # bond axis (< 3 deg here), which makes the shear increment u cos(angle)
    assert step in (math.floor(expected) + 1, math.floor(expected) + 2)
    assert counts == {"intact": 0, "broken_normal": 0, "broken_shear": 1}


def test_vibrating_bonded_pair_conserves_energy():
    sim = _pair(dt=2e-6)
    sim.set_state(velocities_m_s=[[-0.01, 0.004, 0], [0.01, -0.004, 0.002]],
                  angular_velocities_rad_s=[[0, 0, 3.0], [1.0, 0, -2.0]])

    def energy(s):
        b = s.bonds()
        elastic = (np.sum(b["normal_force_n"] ** 2) / (2 * KN * AREA)
                   + np.sum(b["shear_force_n"] ** 2) / (2 * KT * AREA)
                   + np.sum(b["twisting_moment_n_m"] ** 2) / (2 * KT * POLAR)
                   + np.sum(b["bending_moment_n_m"] ** 2) / (2 * KN * INERTIA))
        return s.kinetic_energy() + elastic

    e0 = energy(sim)
    samples = []
    sim.run(duration_s=0.01, callback=lambda s: samples.append(energy(s)), every=250)
    assert sim.bond_counts()["intact"] == 1
    assert np.max(np.abs(np.array(samples) - e0)) < 2e-3 * e0


def test_bonded_cantilever_deflects_like_euler_bernoulli():
    n = 21
    x = np.column_stack([np.arange(n) * GAP, np.zeros(n), np.zeros(n)])
    mats = materials(shear_modulus_pa=5.74e6, density=1622.5)
    # the paper's bond stiffness is so low that this beam would sag 0.2 m under its own weight;
    # 10x stiffer bonds and g = 0.2 m/s^2 keep the load small (tip deflection ~1 % of length)
    kn, kt, g = 10 * KN, 10 * KT, 0.2
    sim = sd.Simulation(mats, positions_m=x, radii_m=np.full(n, R), material="p",
                        settings=sd.SimulationSpec(time_step_s=1e-5, gravity_m_s2=(0, 0, -g)),
                        domain_min_m=(-0.01, -0.01, -0.02), domain_max_m=(0.06, 0.01, 0.01))
    assert sim.form_bonds(**{**BOND, "normal_stiffness_n_m3": kn, "shear_stiffness_n_m3": kt}) == n - 1
    sim.set_fixed([0])
    # point loads m g at x_k = k L_b on a clamped beam of EI = kn I L_b (bond = beam segment)
    ei = kn * INERTIA * GAP
    mass = sim.masses()[1]
    length = (n - 1) * GAP
    xk = np.arange(1, n) * GAP
    static_tip = np.sum(mass * g * xk**2 * (3 * length - xk) / (6 * ei))
    period = 2 * math.pi / (3.516 * math.sqrt(ei / (mass / GAP * length**4)))
    tips = []
    sim.run(duration_s=8 * period, callback=lambda s: tips.append(-s.positions()[-1, 2]), every=20)
    assert static_tip < 0.02 * length  # a small load
    assert np.mean(tips) == pytest.approx(static_tip, rel=0.05)  # undamped: oscillates about it


def test_bonds_survive_checkpoint_restart(tmp_path):
    sim = _pair(dt=2e-6)
    sim.set_state(velocities_m_s=[[-0.01, 0, 0], [0.01, 0.003, 0]])
    sim.run(steps=500)
    sim.checkpoint(tmp_path / "b.ckpt")
    sim.run(steps=500)
    again = sd.Simulation.restart(tmp_path / "b.ckpt")
    again.run(steps=500)
    np.testing.assert_array_equal(again.bonds()["normal_force_n"], sim.bonds()["normal_force_n"])
    np.testing.assert_array_equal(again.positions(), sim.positions())


def test_bond_parameters_validated():
    with pytest.raises(ValueError, match="bonds.critical_normal_stress_pa"):
        _pair(critical_normal_stress_pa=-1.0)
    # bonds 1000x stiffer than the paper's at dt = 1e-5 s would be unstable: refused
    with pytest.raises(ValueError, match="time_step_s .* too large for these bonds"):
        _pair(dt=1e-5, normal_stiffness_n_m3=1000 * KN, shear_stiffness_n_m3=1000 * KT)
