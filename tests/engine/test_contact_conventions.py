"""The JKR conventions (simulation.jkr_convention) and LAMMPS's rolling sds against analytic results.

* pull-off and release point of a quasi-static JKR separation in both conventions (EDEM:
  released at d_c = -2.5449, LAMMPS: at the force minimum d = -1.2277, unit
  (R* gamma^2 / E*^2)^(1/3); the extremum -3 pi gamma R* in both);
* the sliding limit mu_s F_ncrit of a JKR contact at its zero-force overlap (EDEM: the
  repulsive part, 12 pi gamma R*; LAMMPS: |F_ne + 2 F_pulloff| = 6 pi gamma R*);
* rolling sds: a small rolling displacement xi gives a torque k_roll xi R* (+ the dashpot
  gamma_roll v_roll R*), a larger one saturates at mu_r F_ncrit R* (R* = r on a plane,
  r/2 between two equal grains);
* the kernels' law equals the reference law on the new paths, both drivers;
* the column collapse in both engines (slow, needs LAMMPS).
"""

import importlib
import math
import sys

import numpy as np
import pytest
from locations import REPO_ROOT
from physics_helpers import assert_laws_agree, compare_laws, grain_on_plate, materials, pull_apart, random_contacts

import soil_dem as sd

ZERO_G = (0.0, 0.0, 0.0)
G_SOIL, NU, RHO = 5.74e6, 0.3, 1622.5
E_PAIR = 2 * G_SOIL * (1 + NU) / (2 * (1 - NU**2))  # E* of two soil grains
E_WALL = 2 * G_SOIL * (1 + NU) / (1 - NU**2)  # against a rigid wall
DRIVERS = ["serial", "parallel"]


def _unit(r_eff, e_eff, gamma):
    return (r_eff * gamma**2 / e_eff**2) ** (1 / 3)


def test_settings_name_the_field_and_the_allowed_values():
    with pytest.raises(ValueError, match=r"simulation\.jkr_convention = 'ansys': allowed edem, lammps"):
        sd.SimulationSpec(jkr_convention="ansys")
    with pytest.raises(ValueError, match=r"simulation\.rolling_model = 'x': allowed constant_torque, epsd, sds"):
        sd.SimulationSpec(rolling_model="x")
    with pytest.raises(ValueError, match=r"simulation\.rolling_stiffness_n_m = 0\.0 must be > 0"):
        sd.SimulationSpec(rolling_stiffness_n_m=0.0)
    with pytest.raises(ValueError, match=r"simulation\.rolling_damping_n_s_m = -1\.0 must be >= 0"):
        sd.SimulationSpec(rolling_damping_n_s_m=-1.0)
    assert sd.SimulationSpec().jkr_convention == "edem"  # EDEM stays the default


def test_host_side_release_points_are_the_analytic_ones():
    from soil_dem.contact.convention import release_overlap_m
    from soil_dem.contact.jkr import jkr_cutoff_radius, jkr_force_of_contact_radius
    r_eff, gamma = 0.75e-3, 10.0
    unit = _unit(r_eff, E_PAIR, gamma)
    assert release_overlap_m(r_eff, E_PAIR, gamma, "edem") / unit == pytest.approx(-2.5449, abs=1e-4)
    # LAMMPS: -cbrt(3 pi^2 / 16) (gran_normal_jkr_pulloff_distance)
    assert release_overlap_m(r_eff, E_PAIR, gamma, "lammps") / unit == pytest.approx(
        -(3 * math.pi**2 / 16) ** (1 / 3), rel=1e-12)
    assert release_overlap_m(r_eff, E_PAIR, 0.0, "lammps") == 0.0
    # EDEM's documented "pull-out force" 1.5 pi gamma R* is F(a_c) on the small-a branch
    a_c = jkr_cutoff_radius(r_eff, E_PAIR, gamma)
    assert jkr_force_of_contact_radius(a_c, r_eff, E_PAIR, gamma) == pytest.approx(
        -1.5 * math.pi * gamma * r_eff, rel=1e-9)


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("convention", ["edem", "lammps"])
def test_quasi_static_pull_off_and_release_point(convention, driver):
    """Displacement-controlled separation of two 1.5 mm grains: the force minimum is the
    pull-off -3 pi gamma R* at d = -1.2277 units in both conventions; the contact lets go at
    the convention's release point (EDEM d_c, LAMMPS the force minimum)."""
    gamma, radius = 10.0, 1.5e-3
    r_eff = radius / 2
    # LAMMPS's viscoelastic dashpot acts in the neck too (eta_n0 m* a, a > 0 there): e = 1 turns it
    # off, so the separation reads the elastic law (the dashpot: tests/engine/test_lammps_pair_law.py)
    restitution = 1.0 if convention == "lammps" else 0.5
    mats = materials(shear_modulus_pa=G_SOIL, density=RHO, restitution=restitution, surface_energy=gamma)
    sim = sd.Simulation(mats, positions_m=[[-radius, 0, 0], [radius, 0, 0]], radii_m=[radius, radius],
                        material="p", settings=sd.SimulationSpec(
                            time_step_s=1e-6, gravity_m_s2=ZERO_G, jkr_convention=convention, parallel=driver),
                        domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    assert sim.driver == driver
    unit = _unit(r_eff, E_PAIR, gamma)
    step = 1 / 1000  # of the length unit per step
    d_pull, f_pull = pull_apart(sim, radius, unit, steps_per_unit=round(1 / step), approach_points=30)
    attached = f_pull != 0.0
    pull_off = 3 * math.pi * gamma * r_eff
    assert -f_pull.min() == pytest.approx(pull_off, rel=0.005)
    assert d_pull[np.argmin(f_pull)] / unit == pytest.approx(-1.2277, abs=0.01)
    from soil_dem.contact.convention import release_overlap_m
    release = release_overlap_m(r_eff, E_PAIR, gamma, convention)
    assert release / unit == pytest.approx({"edem": -2.5449, "lammps": -1.2277}[convention], abs=1e-4)
    last = np.flatnonzero(attached)[-1]
    assert not attached[last + 1:].any()
    assert release < d_pull[last] < release + 1.5 * step * unit
    assert d_pull[last + 1] <= release + 1e-3 * step * unit
    at_release = -f_pull[last] / (math.pi * gamma * r_eff)
    assert at_release == pytest.approx({"edem": 1.832, "lammps": 3.0}[convention], rel=0.01)


def _jkr_zero_force(r_eff, e_eff, gamma):
    """(contact radius, overlap) where the JKR force is zero (stable branch)."""
    a0 = (9 * math.pi * gamma * r_eff**2 / e_eff) ** (1 / 3)
    return a0, a0**2 / (3 * r_eff)


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("convention", ["edem", "lammps"])
def test_sliding_limit_uses_the_conventions_normal_force(convention, driver):
    """A JKR grain held at its zero-force overlap slides on a plate: the friction force is
    mu_s x (EDEM: 4 E* a0^3 / (3 R*) = 12 pi gamma R*; LAMMPS: |0 + 2 F_po| = 6 pi gamma R*)."""
    gamma, radius, mu_s = 0.5, 1.5e-3, 0.3
    mats = materials(shear_modulus_pa=G_SOIL, density=RHO, restitution=0.3, friction=mu_s,
                     surface_energy=gamma)
    a0, d0 = _jkr_zero_force(radius, E_WALL, gamma)
    settings = sd.SimulationSpec(time_step_s=1e-6, gravity_m_s2=ZERO_G, jkr_convention=convention,
                                 parallel=driver)
    sim = grain_on_plate(mats, radius, d0, settings, slide=(0.01, 0.0, 0.0))
    sim.step(2000)  # 20 um of sliding, ~5 x the tangential spring's reach
    f = sim.forces()[0]
    assert abs(f[2]) < 1e-3 * math.pi * gamma * radius  # held at the zero-force overlap
    normal = {"edem": 4 * E_WALL * a0**3 / (3 * radius), "lammps": 6 * math.pi * gamma * radius}[convention]
    assert -f[0] == pytest.approx(mu_s * normal, rel=1e-3)
    expected = {"edem": 12.0, "lammps": 6.0}[convention]
    assert normal / (math.pi * gamma * radius) == pytest.approx(expected, rel=1e-9)


def _sds_settings(convention, driver, k_roll, gamma_roll):
    return sd.SimulationSpec(time_step_s=1e-6, gravity_m_s2=ZERO_G, rolling_model="sds",
                             jkr_convention=convention, rolling_stiffness_n_m=k_roll,
                             rolling_damping_n_s_m=gamma_roll, parallel=driver)


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("gamma_roll", [0.0, 0.05])
def test_sds_spring_regime_torque_is_k_roll_xi_r_star(gamma_roll, driver):
    """A Hertz grain pressed on a plate spins slowly about y: after n steps the rolling
    displacement is xi = r w n dt and the torque -(k_roll xi + gamma_roll r w) r (no sliding
    friction, so no other torque), below the cap mu_r F_n r."""
    radius, overlap, omega, k_roll, mu_r = 1.5e-3, 2e-6, 0.2, 360.0, 0.3
    mats = materials(shear_modulus_pa=G_SOIL, density=RHO, restitution=0.3, friction=0.0, rolling=mu_r)
    sim = grain_on_plate(mats, radius, overlap, _sds_settings("lammps", driver, k_roll, gamma_roll),
                    spin=(0.0, omega, 0.0))
    f_n = 4 / 3 * E_WALL * math.sqrt(radius) * overlap**1.5
    done = 0
    for steps in (10, 60):
        sim.step(steps - done)
        done = steps
        xi = radius * omega * steps * 1e-6
        expected = (k_roll * xi + gamma_roll * radius * omega) * radius
        assert expected < 0.5 * mu_r * f_n * radius  # the spring regime
        torque = sim.torques()[0]
        assert torque[1] == pytest.approx(-expected, rel=1e-6)
        assert abs(torque[0]) + abs(torque[2]) < 1e-9 * expected


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("convention", ["edem", "lammps"])
@pytest.mark.parametrize("pair", [False, True], ids=["grain-plane", "grain-grain"])
def test_sds_torque_saturates_at_mu_r_f_ncrit_r_star(pair, convention, driver):
    """A JKR contact at its zero-force overlap keeps spinning: the rolling torque saturates at
    mu_r F_ncrit R* with the convention's F_ncrit (R* = r on a plane, r/2 between equal grains)."""
    gamma, radius, omega, mu_r = 0.5, 1.5e-3, 20.0, 0.2
    mats = materials(shear_modulus_pa=G_SOIL, density=RHO, restitution=0.3, friction=0.0, rolling=mu_r,
                     surface_energy=gamma)
    settings = _sds_settings(convention, driver, 360.0, 0.02)
    if pair:
        r_eff, e_eff = radius / 2, E_PAIR
        a0, d0 = _jkr_zero_force(r_eff, e_eff, gamma)
        gap = 2 * radius - d0
        sim = sd.Simulation(mats, positions_m=[[0, 0, 0], [0, 0, gap]], radii_m=[radius, radius], material="p",
                            settings=settings, domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
        sim.set_fixed([0, 1])
        sim.set_state(angular_velocities_rad_s=[[0, 0, 0], [0, omega, 0]])  # the upper grain spins
    else:
        r_eff, e_eff = radius, E_WALL
        a0, d0 = _jkr_zero_force(r_eff, e_eff, gamma)
        sim = grain_on_plate(mats, radius, d0, settings, spin=(0.0, omega, 0.0))
    f_ncrit = {"edem": 4 * e_eff * a0**3 / (3 * r_eff), "lammps": 6 * math.pi * gamma * r_eff}[convention]
    cap = mu_r * f_ncrit * r_eff
    xi_cap = mu_r * f_ncrit / 360.0
    steps = int(3 * xi_cap / (r_eff * omega * 1e-6)) + 10
    sim.step(steps)
    spinning = 1 if pair else 0
    torque = sim.torques()[spinning]
    assert torque[1] == pytest.approx(-cap, rel=1e-6)
    if pair:  # the partner feels the opposite torque
        assert sim.torques()[0][1] == pytest.approx(cap, rel=1e-6)


def test_the_parallel_law_equals_the_reference_law_with_the_lammps_convention_and_sds():
    """contact_law_fast against contact_law on random contacts (Hertz and JKR, sticking and
    sliding) with the LAMMPS convention and rolling sds (model 2)."""
    from soil_dem.contact.pair_table import PairTable
    from soil_dem.contact.rolling import MODELS

    mats = materials(restitution=0.26, friction=0.3, rolling=0.2, surface_energy=10.0)
    mats.add_interaction(sd.Interaction(("w", "w"), 0.5, 0.4, 0.1, 0.0))  # a Hertz pair
    inp = random_contacts(2000, seed=2, rolling_spring_scale=1e-7)
    sliding = 0
    for convention in ("lammps", "edem"):
        table = PairTable.from_materials(mats, sd.SimulationSpec(jkr_convention=convention)).values
        for model in (MODELS["sds"], MODELS["constant_torque"]):
            for mat in (0, 1):
                out = compare_laws(table, inp, model, mat)
                assert_laws_agree(out)
                if model == MODELS["sds"]:  # some rolling springs on the cap, some below
                    capped = np.abs(np.linalg.norm(out[:, 18:21], axis=1)
                                    - np.linalg.norm(inp[:, 12:15], axis=1)) > 1e-3 * np.linalg.norm(
                                        inp[:, 12:15], axis=1)
                    sliding += int(capped.sum())
    assert sliding > 100


def _frame_kernel():
    from soil_dem import runtime
    runtime.init()
    import taichi as ti

    from soil_dem.contact.rolling import sds
    from soil_dem.contact.tangential import lammps_slider
    nd = ti.types.ndarray

    @ti.kernel
    def run(inp: nd(ndim=2), out: nd(ndim=2)):
        for k in range(inp.shape[0]):
            spring = ti.Vector([inp[k, 0], inp[k, 1], inp[k, 2]])
            n = ti.Vector([0.0, 0.0, 1.0])
            v = ti.Vector([inp[k, 3], inp[k, 4], 0.0])  # tangential velocity / relative spin
            f, s = lammps_slider(spring, n, v, inp[k, 5], 0.0, inp[k, 6], 1e-5)
            t, q = sds(spring, n, v, 1e-3, inp[k, 5], 0.0, 1.0, inp[k, 6], 1e-5)
            for c in ti.static(range(3)):
                out[k, c], out[k, 3 + c] = s[c], q[c]
    return run


def test_lammps_rotates_a_history_into_the_tangent_plane_only_when_its_normal_part_counts():
    """LAMMPS 2025 (gran_sub_mod_tangential.cpp, gran_sub_mod_rolling.cpp) rotates the Mindlin
    and rolling sds histories into the tangent plane, keeping their length, only when k |xi . n|
    > 1e-10 x the limit: below that the normal part stays in the history (the ``lammps`` law and
    rolling sds do the same; soil_dem's EDEM law always rotates)."""
    k, limit, xi = 1e4, 1.0, 1e-6  # N/m, N, m: the limit is far away (k xi = 0.01 N)
    rows = []
    for normal in (0.5e-14, 2e-14):  # k |xi . n| = 0.5e-10 and 2e-10 N against 1e-10 N
        rows.append([xi, 0.0, normal, 0.0, 0.0, k, limit])
    inp = np.array(rows)
    out = np.zeros((len(inp), 6))
    _frame_kernel()(inp, out)
    for s in (out[:, :3], out[:, 3:]):  # tangential, rolling: no velocity, so only the frame acts
        np.testing.assert_array_equal(s[0], inp[0, :3])  # below: untouched, normal part kept
        assert s[1][2] == 0.0  # above: rotated into the plane
        assert np.linalg.norm(s[1]) == pytest.approx(np.linalg.norm(inp[1, :3]), rel=1e-15)  # length kept


# ------------------------------------------------------------------ the collapse in both engines

try:
    importlib.import_module("lammps")
    from soil_dem.lammps import runner as _runner
    _WHY = _runner.available()
except ImportError:
    _WHY = "the lammps module is not importable"
needs_lammps = pytest.mark.skipif(_WHY is not None, reason=f"LAMMPS is not installed ({_WHY}; pip install lammps "
                                  "mpich): the column collapse cross-check needs both engines")

# The cohesive columns at 1,500 grains (tools/lammps_crosscheck.py runs 5,000 x 60,000 steps), so those
# tests take a minute: they agree to rounding (measured on 2026-12-22, seed 1: 0.01 J/m^2 flat mounds 7.52 mm
# high in both engines, R95 41.10 and 41.06 mm; 0.1 J/m^2 the same 23.81-deg cone, 14.79 mm high, R95 38.68 mm,
# in both).  Before the deck's rolling-history lines (soil_dem.lammps.deck.ROLLING_HISTORY) LAMMPS flipped
# rolling torques at rebuilds and the 0.1 J/m^2 column gave a flat mound in one engine and a cone in the other
# (studies/lammps-crosscheck/column-1500).
CROSSCHECK_PARTICLES, CROSSCHECK_STEPS = 1500, 40_000
# Without cohesion the flow is chaotic: the engines run the same law to rounding (tests/lammps/test_lammps.py::
# test_the_collapse_is_the_same_in_both_engines_to_rounding_under_the_lammps_convention), but the difference
# grows smoothly from the last bits, as between any two orders of summation, and at 1,500 grains the column
# spreads into a flat mound two grain layers high whose height a few grains set (seed 1: 7.65 mm in LAMMPS,
# 7.00 in soil_dem; means of seeds 1-3 7.02 and 6.64, one seed's scatter ~0.5 mm).  So that case runs the full
# size, as the closing note's table, and compares the means of three seeds (studies/lammps-crosscheck/
# rolling-history: +0.05 deg, -0.4 % in height, -0.6 % in R95); about 10 minutes.
FULL_PARTICLES, FULL_STEPS, FULL_SEEDS = 5000, 60_000, (1, 2, 3)


def _crosscheck():
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import lammps_crosscheck
    return lammps_crosscheck


@pytest.mark.slow
@needs_lammps
@pytest.mark.parametrize("gamma", [0.01, 0.1])
def test_column_collapse_agrees_with_lammps_under_the_lammps_conventions(gamma, tmp_path):
    """Same column, same measurement: heap angle within 2 deg, height and R95 within 5 %."""
    xc = _crosscheck()
    lammps_row, soil_dem_row = xc.crosscheck(gamma, tmp_path, particles=CROSSCHECK_PARTICLES, steps=CROSSCHECK_STEPS,
                                             seed=1, ranks=[1], models=[("lammps", "sds")])
    diff = xc.compare(lammps_row, soil_dem_row)
    print(f"gamma {gamma}: LAMMPS {lammps_row}\nsoil_dem {soil_dem_row}\n{diff}")  # shown with -rA
    assert abs(diff["angle_diff_deg"]) <= 2.0, (lammps_row, soil_dem_row)
    assert abs(diff["height_rel"]) <= 0.05, (lammps_row, soil_dem_row)
    assert abs(diff["r95_rel"]) <= 0.05, (lammps_row, soil_dem_row)


@pytest.mark.slow
@needs_lammps
def test_the_chaotic_cohesionless_collapse_agrees_with_lammps_in_the_means_of_three_seeds(tmp_path):
    """The full-size column without cohesion, seeds 1-3 in both engines: the means' angles within
    2 deg, heights and R95 within 5 %."""
    xc = _crosscheck()
    rows = [{**row, "seed": seed} for seed in FULL_SEEDS
            for row in xc.crosscheck(0.0, tmp_path / f"seed{seed}", particles=FULL_PARTICLES, steps=FULL_STEPS,
                                     seed=seed, ranks=[1], models=[("lammps", "sds")])]
    (comparison,) = xc.summarize(rows)["comparisons"]
    print(comparison)  # shown with -rA
    for _, key in xc.MEASURES:
        assert comparison[key]["within"], (key, comparison, rows)
    assert len({row["heap_height_mm"] for row in rows}) == len(rows)  # six realisations, not one repeated


def test_the_seed_summary_of_the_crosscheck_compares_means_with_their_standard_error(tmp_path):
    """tools/lammps_crosscheck.py --merge: mean and sd per engine over the seeds (flank angle
    where a heap is flat), soil_dem - LAMMPS (1 rank) in the means, standard error from both
    sds, the tolerance verdict; tables without a seed need one named."""
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import json

    import lammps_crosscheck as xc

    def row(engine, cores, seed, angle, height, r95, flank=None):
        return {"engine": engine, "cores": cores, "surface_energy_j_m2": 0.1, "seed": seed,
                "angle_of_repose_deg": angle, "flank_angle_deg": flank, "heap_height_mm": height, "r95_mm": r95}

    rows = [row("LAMMPS 2025", "1 rank(s)", 1, 28.0, 20.0, 50.0), row("LAMMPS 2025", "1 rank(s)", 2, 30.0, 22.0, 50.0),
            row("soil_dem", "1 thread(s), serial", 1, 26.0, 20.0, 48.0),
            row("soil_dem", "1 thread(s), serial", 2, None, 21.0, 49.0, flank=27.0)]
    summary = xc.summarize(rows)
    lammps, soil = summary["groups"]
    assert lammps["engine"] == "LAMMPS 2025 / 1 rank(s)" and lammps["seeds"] == [1, 2]
    assert lammps["angle"]["mean"] == pytest.approx(29.0) and lammps["angle"]["sd"] == pytest.approx(math.sqrt(2))
    assert soil["angle"]["values"] == [26.0, 27.0]  # the flank angle of the flat heap
    (diff,) = summary["comparisons"]
    assert diff["angle_diff_deg"]["diff"] == pytest.approx(-2.5)
    assert diff["angle_diff_deg"]["se"] == pytest.approx(math.hypot(math.sqrt(2) / math.sqrt(2), math.sqrt(0.5) / math.sqrt(2)))
    assert not diff["angle_diff_deg"]["within"]  # 2.5 deg > 2
    assert diff["height_rel"]["diff"] == pytest.approx(20.5 / 21.0 - 1.0) and diff["height_rel"]["within"]
    assert diff["r95_rel"]["diff"] == pytest.approx(-0.03) and diff["r95_rel"]["within"]
    old = tmp_path / "old.json"  # a table written before rows carried their seed
    old.write_text(json.dumps([{k: v for k, v in r.items() if k != "seed"} for r in rows[:1]]))
    with pytest.raises(SystemExit):
        xc.main(["--merge", str(old)])
    assert xc.main(["--merge", f"{old}:7", "--out", str(tmp_path / "out")]) == 0
    assert json.loads((tmp_path / "out" / "seeds.json").read_text())["groups"][0]["seeds"] == [7]
    assert "(outside)" not in (tmp_path / "out" / "seeds.md").read_text()
