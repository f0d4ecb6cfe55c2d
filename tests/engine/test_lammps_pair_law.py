"""``simulation.jkr_convention = "lammps"`` is LAMMPS 2025's whole pair law: each sub-model
against its analytic result (LAMMPS's ``granular_model.cpp`` / ``gran_sub_mod_*.cpp``), on both
drivers.  Every expected value below is written out from the formulas, not read back from the
engine, and each differs from what soil_dem's EDEM law gives by more than the tolerance:

* Mindlin in a JKR contact: F_t = -8 G* a xi - x_gamma eta_n0 m* a v_t with the JKR contact
  radius a (EDEM: sqrt(R* d), a factor sqrt(3) smaller at the zero-force overlap), the dashpot
  explicit (EDEM: implicit over the contact point's inertia, 2.8 % weaker here);
* the normal dashpot of a JKR pair is ``damping viscoelastic``: a head-on impact at
  ``simulation.viscoelastic_reference_speed_m_s`` rebounds with the pair's restitution, a
  faster one with less (EDEM's dashpot gives the restitution at every speed);
* lever arms: the contact-point velocity uses the full radii, the torque r - d/2 between
  grains and r against a wall;
* the deck's eta_n0 (``soil-dem export lammps``) is the engine's.
"""

import math

import numpy as np
import pytest
from physics_helpers import grain_on_plate, materials

import soil_dem as sd

ZERO_G = (0.0, 0.0, 0.0)
G_SOIL, NU, RHO = 5.74e6, 0.3, 1622.5
E_SOIL = 2 * G_SOIL * (1 + NU)
E_PAIR, G_PAIR = E_SOIL / (2 * (1 - NU**2)), G_SOIL / (2 * (2 - NU))  # two soil grains
E_WALL, G_WALL = E_SOIL / (1 - NU**2), G_SOIL / (2 - NU)  # a soil grain on a rigid wall
DRIVERS = ["serial", "parallel"]
SQRT_5_6 = math.sqrt(5 / 6)


def _mass(radius):
    return RHO * 4 / 3 * math.pi * radius**3


def _beta(e):
    return math.log(e) / math.sqrt(math.log(e) ** 2 + math.pi**2)


def _edem_normal_eta(e, e_eff, r_eff, overlap, m_eff):
    """coeff_restitution's (= EDEM's) normal dashpot of a Hertz contact."""
    return -2 * SQRT_5_6 * _beta(e) * math.sqrt(2 * e_eff * math.sqrt(r_eff * overlap) * m_eff)


def _settings(driver, **extra):
    return sd.SimulationSpec(time_step_s=1e-6, gravity_m_s2=ZERO_G, jkr_convention="lammps", parallel=driver,
                             **extra)


def test_the_reference_speed_is_a_checked_setting():
    assert sd.SimulationSpec().viscoelastic_reference_speed_m_s == 0.5
    with pytest.raises(ValueError, match=r"simulation\.viscoelastic_reference_speed_m_s = 0\.0 must be > 0"):
        sd.SimulationSpec(viscoelastic_reference_speed_m_s=0.0)
    with pytest.raises(ValueError, match=r"viscoelastic_reference_speed_m_s = 200\.0 must be > 0 and <= 100"):
        sd.SimulationSpec(viscoelastic_reference_speed_m_s=200.0)


@pytest.mark.parametrize("driver", DRIVERS)
def test_mindlin_in_a_jkr_contact_uses_the_jkr_radius_and_an_explicit_dashpot(driver):
    """A JKR grain held at its zero-force overlap (a0 = (9 pi gamma R^2 / E*)^(1/3)) slides
    slowly on a plate, sticking: after n steps F_t = -(8 G* a0 v n dt + x_gamma eta_n0 m a0 v),
    eta_n0 the viscoelastic constant matched to e at the reference speed."""
    from soil_dem.lammps.restitution import viscoelastic_damping_per_m_s
    gamma, radius, e, speed, dt = 0.5, 1.5e-3, 0.3, 1e-3, 1e-6
    mats = materials(shear_modulus_pa=G_SOIL, poisson=NU, density=RHO, restitution=e, friction=0.5,
                     surface_energy=gamma)
    a0 = (9 * math.pi * gamma * radius**2 / E_WALL) ** (1 / 3)
    d0 = a0**2 / (3 * radius)
    sim = grain_on_plate(mats, radius, d0, _settings(driver), slide=(speed, 0.0, 0.0))
    m = _mass(radius)
    eta_n = viscoelastic_damping_per_m_s(e, radius, m, E_WALL, 0.5) * m * a0
    k_t, eta_t = 8 * G_WALL * a0, math.sqrt(4 * G_WALL / E_WALL) * eta_n
    done, forces = 0, {}
    for steps in (40, 80):
        sim.step(steps - done)
        done = steps
        forces[steps] = sim.forces()[0]
    spring = (forces[40][0] - forces[80][0]) / (40 * speed * dt)
    dashpot = -(2 * forces[40][0] - forces[80][0]) / speed
    assert spring == pytest.approx(k_t, rel=1e-6)  # EDEM: 8 G* sqrt(R* d0) = k_t / sqrt(3)
    assert dashpot == pytest.approx(eta_t, rel=1e-6)  # EDEM: eta_t / (1 + eta_t dt / m_t)
    assert forces[80][0] == pytest.approx(-(k_t * 80 * speed * dt + eta_t * speed), rel=1e-9)
    assert abs(forces[80][2]) < 1e-6 * math.pi * gamma * radius  # at the zero-force overlap
    assert eta_t * dt / (m / 3.5) > 0.02  # the implicit form would be this much (2.8 %) weaker


def _head_on(mats, radius, speed, settings):
    """(relative rebound speed) / (impact speed) of two equal grains meeting head-on."""
    gap = 2 * radius + 2e-6
    sim = sd.Simulation(mats, positions_m=[[-gap / 2, 0, 0], [gap / 2, 0, 0]], radii_m=[radius, radius],
                        material="p", settings=settings, domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    sim.set_state(velocities_m_s=[[speed / 2, 0, 0], [-speed / 2, 0, 0]])
    touched = False
    for _ in range(400):
        sim.step(20)
        if sim.contact_count():
            touched = True
        elif touched:
            break
    assert touched and not sim.contact_count()
    v = sim.velocities()
    return (v[1, 0] - v[0, 0]) / speed


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("reference_speed", [0.5, 2.0])
def test_the_viscoelastic_dashpot_gives_the_restitution_at_the_reference_speed(reference_speed, driver):
    """LAMMPS's damping viscoelastic (F_d = -eta_n0 m* a v_n) on a JKR pair of negligible
    surface energy: e at the reference impact speed, less at four times it (EDEM's dashpot
    would give e at both)."""
    radius, e = 1.5e-3, 0.5
    mats = materials(shear_modulus_pa=G_SOIL, poisson=NU, density=RHO, restitution=e, surface_energy=1e-7)
    settings = sd.SimulationSpec(time_step_s=2e-7, gravity_m_s2=ZERO_G, jkr_convention="lammps", parallel=driver,
                                 viscoelastic_reference_speed_m_s=reference_speed)
    assert _head_on(mats, radius, reference_speed, settings) == pytest.approx(e, rel=0.005)
    assert _head_on(mats, radius, 4 * reference_speed, settings) < e - 0.03


@pytest.mark.parametrize("driver", DRIVERS)
def test_lever_arms_against_a_wall_are_the_full_radius(driver):
    """A Hertz grain clamped on a plate spins about y: its contact point moves at r w (not
    (r - d/2) w), so the sticking friction after n steps is (k_t r w n dt + eta_t r w), the
    dashpot explicit, and its torque is -r F_x (the wall's lever arm is r)."""
    radius, overlap, omega, e, dt, n = 1.5e-3, 2e-5, 0.5, 0.4, 1e-6, 50
    mats = materials(shear_modulus_pa=G_SOIL, poisson=NU, density=RHO, restitution=e, friction=0.8)
    sim = grain_on_plate(mats, radius, overlap, _settings(driver), spin=(0.0, omega, 0.0))
    sim.step(n)
    a = math.sqrt(radius * overlap)
    eta_t = math.sqrt(4 * G_WALL / E_WALL) * _edem_normal_eta(e, E_WALL, radius, overlap, _mass(radius))
    f_x = 8 * G_WALL * a * radius * omega * n * dt + eta_t * radius * omega
    f_n = 4 / 3 * E_WALL * math.sqrt(radius) * overlap**1.5
    assert f_x < 0.5 * 0.8 * f_n  # sticking
    force, torque = sim.forces()[0], sim.torques()[0]
    assert force[0] == pytest.approx(f_x, rel=1e-9)  # r - d/2 would be 0.7 % less
    assert torque[1] == pytest.approx(-radius * force[0], rel=1e-9)
    assert abs(torque[0]) + abs(torque[2]) < 1e-9 * abs(torque[1])


@pytest.mark.parametrize("driver", DRIVERS)
def test_lever_arms_between_grains(driver):
    """Two clamped Hertz grains, the upper one spinning about y: the contact-point velocity is
    r w (full radius), the friction (k_t r w n dt + eta_t r w) on the upper grain, and both
    grains feel the torque -(r - d/2) F_x (LAMMPS's pair lever arm)."""
    radius, overlap, omega, e, dt, n = 1.5e-3, 2e-5, 0.5, 0.4, 1e-6, 50
    mats = materials(shear_modulus_pa=G_SOIL, poisson=NU, density=RHO, restitution=e, friction=0.8)
    sim = sd.Simulation(mats, positions_m=[[0, 0, 0], [0, 0, 2 * radius - overlap]], radii_m=[radius, radius],
                        material="p", settings=_settings(driver), domain_min_m=(-0.01,) * 3,
                        domain_max_m=(0.01,) * 3)
    sim.set_fixed([0, 1])
    sim.set_state(angular_velocities_rad_s=[[0, 0, 0], [0, omega, 0]])
    sim.step(n)
    r_eff, m_eff = radius / 2, _mass(radius) / 2
    a = math.sqrt(r_eff * overlap)
    eta_t = math.sqrt(4 * G_PAIR / E_PAIR) * _edem_normal_eta(e, E_PAIR, r_eff, overlap, m_eff)
    f_x = 8 * G_PAIR * a * radius * omega * n * dt + eta_t * radius * omega
    force, torque = sim.forces(), sim.torques()
    assert force[1, 0] == pytest.approx(f_x, rel=1e-9)
    assert force[0, 0] == pytest.approx(-f_x, rel=1e-9)
    arm = radius - overlap / 2
    for k in (0, 1):
        assert torque[k, 1] == pytest.approx(-arm * f_x, rel=1e-9)


def test_the_deck_writes_the_engines_viscoelastic_dashpot():
    """eta_n0 of a JKR type pair in the exported deck is the engine's s m*^-0.6 R*^-0.2 (the
    pair table's viscoelastic_damping_scale), at simulation.viscoelastic_reference_speed_m_s;
    EDEM's convention and Hertz pairs keep the restitution dashpot (scale 0)."""
    from soil_dem.contact.pair_table import PairTable, column_index
    from soil_dem.lammps.coefficients import ExportOptions, contact_coefficients
    from soil_dem.lammps.restitution import viscoelastic_damping_per_m_s
    mats = materials(shear_modulus_pa=G_SOIL, poisson=NU, density=RHO, restitution=0.3, surface_energy=0.1)
    mats.add_interaction(sd.Interaction(("w", "w"), 0.5, 0.4, 0.1, 0.0))
    r_i, r_j = 1.0e-3, 1.5e-3
    r_eff, m_eff = r_i * r_j / (r_i + r_j), _mass(r_i) * _mass(r_j) / (_mass(r_i) + _mass(r_j))
    for speed in (0.5, 2.0):
        settings = sd.SimulationSpec(jkr_convention="lammps", viscoelastic_reference_speed_m_s=speed)
        table = PairTable.from_materials(mats, settings)
        scale = table.row("p", "p")["viscoelastic_damping_scale"]
        options = ExportOptions.of_settings(settings)
        assert options.speed_m_s == speed
        deck = contact_coefficients("p-p", mats.materials["p"], r_i, mats.materials["p"], r_j,
                                    mats.interaction("p", "p"), options)
        assert deck.damping_model == "viscoelastic"
        assert deck.damping_value == pytest.approx(scale * m_eff**-0.6 * r_eff**-0.2, rel=1e-12)
        assert deck.damping_value == pytest.approx(
            viscoelastic_damping_per_m_s(0.3, r_eff, m_eff, E_PAIR, speed), rel=1e-9)
        assert table.row("w", "w")["viscoelastic_damping_scale"] == 0.0
    edem = PairTable.from_materials(mats, sd.SimulationSpec())
    assert np.all(edem.values[..., column_index("viscoelastic_damping_scale")] == 0.0)
    lammps_row = PairTable.from_materials(mats, sd.SimulationSpec(jkr_convention="lammps")).row("p", "p")
    assert lammps_row["viscoelastic_damping_scale"] > 0.0
