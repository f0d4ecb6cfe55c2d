"""soil_dem -> LAMMPS decks and back (soil_dem.lammps, soil_dem.experiments.lammps_decks).

The conversions, the dashpot matching, the files and the refusals are checked in Python; the
checks *through* an exported deck (a two-grain JKR pull-off, normal restitution impacts, the
virtual-test decks on 1 and 2 MPI ranks, the full-size model files) need LAMMPS
(``pip install lammps mpich``, not a CI dependency) and are skipped without it.
"""
from __future__ import annotations

import importlib
import json
import math
import re

import numpy as np
import pytest

import soil_dem as sd
from soil_dem.lammps import (
    ExportOptions,
    TypeTable,
    coefficients,
    deck,
    export_packing,
    packing_from_dump,
    read_dump,
    restitution,
    runner,
)

try:
    importlib.import_module("lammps")  # the package that brings lmp and mpirun
    _WHY = runner.available()
except ImportError:
    _WHY = "the lammps module is not importable"
needs_lammps = pytest.mark.skipif(_WHY is not None, reason=f"LAMMPS is not installed ({_WHY}; "
                                  "pip install lammps mpich): the checks through an exported deck are skipped")
NO_GRAVITY = sd.SimulationSpec(gravity_m_s2=(0.0, 0.0, 0.0))
R_GRAIN = 1.5e-3


def _mats(**soil_soil):
    data = sd.preset("saline-soil")
    data["interactions"]["soil-soil"].update(soil_soil)
    return sd.material_set(data)


# ------------------------------------------------------------------ conversions (no LAMMPS)


def test_one_material_pair_keeps_its_own_modulus_and_a_mixed_pair_its_effective_ones():
    mats = _mats(surface_energy_j_m2=0.0)
    soil, steel = mats.materials["soil"], mats.materials["steel"]
    options = ExportOptions()
    same = coefficients.contact_coefficients("s-s", soil, 1e-3, soil, 2e-3, mats.interaction("soil", "soil"), options)
    assert same.youngs_modulus_pa == pytest.approx(soil.youngs_modulus, rel=1e-12)  # E = 2 G (1 + nu)
    assert same.poisson_ratio == soil.poisson_ratio
    assert same.normal_model == "hertz/material" and same.damping_model == "coeff_restitution"
    assert same.damping_value == 0.262
    mixed = coefficients.contact_coefficients("s-w", soil, 1e-3, steel, None, mats.interaction("soil", "steel"),
                                              options)
    # LAMMPS's own mixing of the given E, nu on both sides must give soil_dem's E*
    e_lammps = mixed.youngs_modulus_pa / (2.0 * (1.0 - mixed.poisson_ratio**2))
    assert e_lammps == pytest.approx(sd.materials.effective_youngs_modulus(soil, steel), rel=1e-12)
    assert mixed.tangential_stiffness_pa == pytest.approx(8.0 * sd.materials.effective_shear_modulus(soil, steel))
    assert mixed.tangential_damping_ratio == pytest.approx(math.sqrt(4 * mixed.g_eff_pa / mixed.e_eff_pa))
    assert mixed.r_eff_m == 1e-3 and mixed.m_eff_kg == pytest.approx(soil.density_kg_m3 * 4 / 3 * math.pi * 1e-9)
    args = mixed.granular_args().split()
    assert args[:4] == ["hertz/material", repr(mixed.youngs_modulus_pa), "0.12", repr(mixed.poisson_ratio)]
    assert args[args.index("rolling"):][:2] == ["rolling", "sds"] and args[-1] == "0.08"


def test_a_cohesive_pair_is_jkr_with_a_viscoelastic_dashpot():
    mats = _mats(surface_energy_j_m2=0.1)
    soil = mats.materials["soil"]
    c = coefficients.contact_coefficients("s-s", soil, R_GRAIN, soil, R_GRAIN, mats.interaction("soil", "soil"),
                                          ExportOptions(reference_speed_m_s=0.4))
    args = c.granular_args().split()
    assert args[0] == "jkr" and args[4] == "0.1" and args[args.index("damping") + 1] == "viscoelastic"
    assert c.damping_value == pytest.approx(restitution.viscoelastic_damping_per_m_s(
        0.262, c.r_eff_m, c.m_eff_kg, c.e_eff_pa, 0.4))
    # rolling: soil_dem's EPSD spring 2.25 S_n mu_r^2 R*^2 (N m/rad) at the reference contact
    s_n = 2 * c.e_eff_pa * c.reference_contact_radius_m
    assert c.rolling_stiffness_n_m * c.r_eff_m**2 == pytest.approx(2.25 * s_n * 0.234**2 * c.r_eff_m**2)


@pytest.mark.parametrize("e", [0.9, 0.262, 0.12])
def test_the_viscoelastic_dashpot_rebounds_with_the_restitution_at_the_reference_speed(e):
    """Independent of the dimensionless solver: the dimensional head-on impact integrated
    with velocity Verlet, eta_n0 from the export."""
    r_eff, m_eff, e_eff, speed = 0.75e-3, 1.15e-5, 8.2e6, 0.5
    eta = restitution.viscoelastic_damping_per_m_s(e, r_eff, m_eff, e_eff, speed)
    k = 4.0 / 3.0 * e_eff * math.sqrt(r_eff)
    d_max = restitution.impact_overlap_m(r_eff, m_eff, e_eff, speed)
    dt = 3.2 * d_max / speed / 40000
    x, v = 0.0, speed

    def accel(x, v):
        return (-k * x**1.5 - eta * m_eff * math.sqrt(r_eff * x) * v) / m_eff if x > 0 else 0.0
    a = accel(x, v)
    while True:
        v_half = v + 0.5 * dt * a
        x += dt * v_half
        if x <= 0:
            break
        a = accel(x, v_half)
        v = v_half + 0.5 * dt * a
    assert -v_half / speed == pytest.approx(e, rel=2e-3)


def test_the_deck_model_names_every_conversion(tmp_path):
    mats = _mats(surface_energy_j_m2=0.05)
    x = np.array([[0.0, 0.0, 0.002], [0.004, 0.0, 0.002], [0.0, 0.005, 0.002]])
    folder = export_packing(tmp_path, mats, positions_m=x, radii_m=[1e-3, 1.5e-3, 1e-3], material="soil",
                            walls=[sd.Plane("steel", name="floor")], settings=NO_GRAVITY, steps=10)
    model = (tmp_path / deck.MODEL_FILE).read_text()
    comments = " ".join(line[2:] for line in model.splitlines() if line.startswith("# "))
    for phrase in ("E = 2 G (1 + nu)", "E = 2 (1 - nu^2) E*", "k_t = 8 G*", "x_gamma = sqrt(4 G*/E*)",
                   "coeff_restitution", "viscoelastic", "rolling", "torque limit mu_r F_ncrit R*",
                   "force minimum", "Thornton", "d_c = -2.5449"):
        assert phrase in comments, phrase
    assert model.count("pair_coeff      ") == 3  # types 1-1, 1-2, 2-2
    # rolling sds: the settings that keep LAMMPS 2025 from negating a contact's rolling history
    assert "newton          off" in model and "atom_modify     map array sort 0 0.0" in model
    assert "wrong for the rolling displacement" in comments
    data = sd.preset("saline-soil")
    for inter in data["interactions"].values():
        inter["rolling_friction"] = 0.0
    export_packing(tmp_path / "no-rolling", sd.material_set(data), positions_m=x, radii_m=[1e-3, 1.5e-3, 1e-3],
                   material="soil", walls=[sd.Plane("steel", name="floor")], settings=NO_GRAVITY, steps=10)
    plain = (tmp_path / "no-rolling" / deck.MODEL_FILE).read_text()
    assert not any("rolling" in line for line in plain.splitlines() if line.startswith("pair_coeff"))
    assert "newton" not in plain and "atom_modify     map array\n" in plain
    assert [t.label for t in folder.model.types.types] == ["soil_r1mm", "soil_r1.5mm"]
    script = (tmp_path / "in.packing").read_text()
    assert "include         model.lmp" in script and "zplane 0.0 NULL" in script
    assert script.count("wall/gran granular jkr") == 0 and script.count("wall/gran granular hertz/material") == 2
    described = json.loads((tmp_path / "export.json").read_text())
    assert [p["types"] for p in described["pair_coefficients"]] == [[1, 1], [1, 2], [2, 2]]
    assert sd.material_set(sd.load_toml(tmp_path / "materials.toml")).to_dict() == mats.to_dict()


# ------------------------------------------------------------------ files (no LAMMPS)


def _dump_text(ids, types, x, r, timestep=7):
    rows = [" ".join([str(int(i)), str(int(t)), *(repr(float(c)) for c in (*p, rk)), "0 0 0"])
            for i, t, p, rk in zip(ids, types, x, r)]
    return "\n".join(["ITEM: TIMESTEP", str(timestep), "ITEM: NUMBER OF ATOMS", str(len(ids)),
                      "ITEM: BOX BOUNDS ff ff ff", "-0.1 0.1", "-0.1 0.1", "-0.01 0.1",
                      "ITEM: ATOMS id type x y z radius vx vy vz", *rows]) + "\n"


def test_a_dump_comes_back_as_the_packing_in_id_order(tmp_path):
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.05, 0.05, (6, 3))
    r = np.array([1e-3, 2e-3, 1e-3, 1.5e-3, 2e-3, 1e-3])
    materials = ["soil", "soil", "glass", "soil", "glass", "soil"]
    types = TypeTable.from_particles(materials, r)
    ids = types.type_ids(materials, r)
    order = np.array([3, 0, 5, 1, 4, 2])  # LAMMPS writes ranks' atoms in any order
    dump = tmp_path / "final.dump"
    dump.write_text(_dump_text(order + 1, ids[order], x[order], r[order]))
    types.write(tmp_path / "types.json")
    back = packing_from_dump(dump, tmp_path / "types.json")
    assert back.materials == materials and back.timestep == 7
    np.testing.assert_array_equal(back.positions_m, x)
    np.testing.assert_array_equal(back.radii_m, r)
    assert TypeTable.read(tmp_path / "types.json") == types


@pytest.mark.parametrize("damage, message", [
    (lambda t: t.replace(" radius", " diameter"), "lacks the column(s) radius"),
    (lambda t: t.rsplit("\n", 2)[0] + "\n", "announces 3 atoms but holds 2"),
    (lambda t: "hello\n", "not a LAMMPS dump"),
    (lambda t: t.replace("\n3 1 ", "\n3 9 "), "atom type 9"),
])
def test_a_damaged_or_foreign_dump_is_refused(tmp_path, damage, message):
    types = TypeTable.from_particles("soil", [1e-3])
    dump = tmp_path / "d.dump"
    dump.write_text(damage(_dump_text([1, 2, 3], [1, 1, 1], np.zeros((3, 3)), [1e-3] * 3)))
    with pytest.raises(ValueError, match=re.escape(message)):
        packing_from_dump(dump, types)


def _two_grains(tmp_path, **kw):
    defaults = dict(positions_m=[[0, 0, 0.002], [0.004, 0, 0.002]], radii_m=[1e-3, 1e-3], material="soil",
                    settings=NO_GRAVITY, steps=1)
    return export_packing(tmp_path, kw.pop("mats", _mats()), **{**defaults, **kw})


@pytest.mark.parametrize("change, key", [
    (dict(radii_m=[1e-3, 0.0]), "radii_m[1]"),
    (dict(positions_m=[[0, 0, 0.002]]), "radii_m has 2 entries for 1 particles"),
    (dict(material=["soil", "clay"]), "material 'clay'"),
    (dict(walls=[sd.Plane("wood")]), "material 'wood'"),
    (dict(settings=sd.SimulationSpec(time_step_s=1e-4)), "simulation.time_step_s"),
    (dict(walls=[sd.ConeFrustum("glass")]), "walls[0] (ConeFrustum"),
    (dict(walls=[sd.Plane("steel", velocity_m_s=(0, 0, 0.1))]), "walls[0] (Plane"),
    (dict(walls=[sd.Disk("steel", axis=(1, 1, 0))]), "axis [1, 1, 0] is not along x, y or z"),
    (dict(walls=[sd.Disk("steel", inner_radius_m=0.01)]), "a ring (inner_radius_m > 0)"),
    (dict(steps=-1), "steps = -1"),
    (dict(radii_m=np.linspace(1e-3, 2e-3, 40), positions_m=np.c_[np.arange(40) * 5e-3, np.zeros((40, 2))]),
     "40 (material, radius) classes"),
])
def test_bad_input_to_the_export_is_refused_naming_the_key(tmp_path, change, key):
    with pytest.raises(ValueError, match=re.escape(key)):
        _two_grains(tmp_path, **change)
    assert not (tmp_path / deck.MODEL_FILE).exists()  # refused before anything is written


def test_a_missing_interaction_and_bad_options_are_named(tmp_path):
    data = sd.preset("saline-soil")
    del data["interactions"]["soil-glass"]
    with pytest.raises(ValueError, match="interactions.soil-glass: not defined"):
        _two_grains(tmp_path, mats=sd.material_set(data), walls=[sd.Plane("glass")])
    with pytest.raises(ValueError, match=r"reference_speed_m_s = 0 must be > 0"):
        ExportOptions(reference_speed_m_s=0)
    with pytest.raises(ValueError, match="damping = 'tsuji': allowed auto, viscoelastic"):
        ExportOptions(damping="tsuji")


def test_the_export_commands_refuse_bad_input_naming_it(tmp_path, capsys):
    from soil_dem.experiments.cli import main
    cases = [(["--test", "collapse", "--set", "collapse.steps=0"], "collapse.steps = 0"),
             (["--test", "collapse", "--set", "collapse.floor_material=wood"], "collapse.floor_material = 'wood'"),
             (["--test", "cylinder", "--set", "repose.apparatus=funnel"], "repose.apparatus = 'funnel'"),
             (["--test", "cylinder", "--reference-speed-m-s", "-1"], "reference_speed_m_s = -1.0"),
             (["--test", "cylinder", "--ranks", "0", "--run"], "--ranks = 0")]
    for argv, message in cases:
        assert main(["export", "lammps", *argv, "--out", str(tmp_path / "deck")]) == 2
        assert message in capsys.readouterr().err, message
    assert main(["import", "lammps", "--dump", str(tmp_path / "none.dump"), "--deck", str(tmp_path)]) == 2
    assert "export.json: not an exported deck" in capsys.readouterr().err


# ------------------------------------------------------------------ through LAMMPS


def _run(folder, script, ranks=1):
    return runner.run_script(folder, script, ranks=ranks, timeout_s=600, nice=10)


@needs_lammps
def test_jkr_pull_off_through_the_exported_deck_is_3_pi_gamma_r(tmp_path):
    gamma = 10.084
    mats = _mats(surface_energy_j_m2=gamma)
    e_eff = sd.materials.effective_youngs_modulus(mats.materials["soil"], mats.materials["soil"])
    r_eff = R_GRAIN / 2
    length = (r_eff * gamma**2 / e_eff**2) ** (1 / 3)  # the JKR unit of overlap
    start = 2.0 * length  # compressed a little: the contact forms
    export_packing(tmp_path, mats, positions_m=[[0, 0, 0], [2 * R_GRAIN - start, 0, 0]], radii_m=[R_GRAIN] * 2,
                   settings=NO_GRAVITY, steps=0)
    speed, dt = 2e-4, NO_GRAVITY.time_step_s
    steps = int(1.5 * (start + 1.2277 * length) / (speed * dt))
    (tmp_path / "in.pulloff").write_text("\n".join([
        "include model.lmp", "group one id 1", "group two id 2",
        "fix hold one move linear 0.0 0.0 0.0", f"fix pull two move linear {speed} 0.0 0.0",
        "variable fx equal fx[2]", 'fix out all print 1 "${fx}" file force.txt screen no',
        "thermo 1000", f"run {steps}"]) + "\n")
    _run(tmp_path, "in.pulloff")
    force = np.loadtxt(tmp_path / "force.txt", comments="#")
    pull_off = 3 * math.pi * gamma * r_eff
    assert -force.min() == pytest.approx(pull_off, rel=0.01)
    assert force[-1] == 0.0  # released


@needs_lammps
@pytest.mark.parametrize("partner, damping", [("grain", "auto"), ("grain", "viscoelastic"), ("wall", "auto")])
def test_normal_restitution_through_the_exported_deck(tmp_path, partner, damping):
    mats = _mats(surface_energy_j_m2=0.0)
    speed = 0.5
    options = ExportOptions(reference_speed_m_s=speed, damping=damping)
    if partner == "grain":  # head on, each at half the speed
        kw = dict(positions_m=[[0, 0, 0], [2 * R_GRAIN + 1e-4, 0, 0]], radii_m=[R_GRAIN] * 2,
                  velocities_m_s=[[speed / 2, 0, 0], [-speed / 2, 0, 0]], box_min_m=[-0.02] * 3, box_max_m=[0.02] * 3)
        expected = 0.262
    else:  # onto a steel floor
        kw = dict(positions_m=[[0, 0, R_GRAIN + 1e-4]], radii_m=[R_GRAIN], velocities_m_s=[[0, 0, -speed]],
                  walls=[sd.Plane("steel", name="floor")], box_min_m=[-0.02, -0.02, -0.002], box_max_m=[0.02] * 3)
        expected = 0.12
    # resolved in time (the paper's 1.2e-5 s gives the contact ~23 steps, and both engines' own
    # integration error, first order in dt in LAMMPS): 1,000 steps per contact
    m_eff = mats.materials["soil"].density_kg_m3 * 4 / 3 * math.pi * R_GRAIN**3 / (2 if partner == "grain" else 1)
    r_eff = R_GRAIN / (2 if partner == "grain" else 1)
    e_eff = sd.materials.effective_youngs_modulus(mats.materials["soil"], mats.materials[
        "soil" if partner == "grain" else "steel"])
    duration = 2.9432 * restitution.impact_overlap_m(r_eff, m_eff, e_eff, speed) / speed
    settings = sd.SimulationSpec(gravity_m_s2=(0.0, 0.0, 0.0), time_step_s=duration / 1000)
    steps = int((1e-4 / speed + 3 * duration) / settings.time_step_s)
    export_packing(tmp_path, mats, material="soil", settings=settings, steps=steps, options=options, **kw)
    _run(tmp_path, "in.packing")
    v = read_dump(tmp_path / deck.FINAL_DUMP).vectors("vx", "vy", "vz")
    rebound = (v[1, 0] - v[0, 0]) / speed if partner == "grain" else v[0, 2] / speed
    assert rebound == pytest.approx(expected, rel=0.01)


@needs_lammps
def test_a_hertz_impact_is_the_same_in_both_engines_at_the_papers_time_step(tmp_path):
    """At 1.2e-5 s the contact lasts ~23 steps and both integrators miss the input restitution
    by ~4 %, by the same amount: soil_dem's law and the exported one are the same law."""
    mats = _mats(surface_energy_j_m2=0.0)
    kw = dict(positions_m=[[0, 0, 0], [2 * R_GRAIN + 1e-4, 0, 0]], radii_m=[R_GRAIN] * 2, material="soil",
              velocities_m_s=[[0.25, 0, 0], [-0.25, 0, 0]], settings=NO_GRAVITY)
    steps = int(2e-3 / NO_GRAVITY.time_step_s)
    export_packing(tmp_path, mats, steps=steps, box_min_m=[-0.02] * 3, box_max_m=[0.02] * 3, **kw)
    _run(tmp_path, "in.packing")
    v_lammps = read_dump(tmp_path / deck.FINAL_DUMP).vectors("vx", "vy", "vz")
    sim = sd.Simulation(mats, domain_min_m=(-0.02,) * 3, domain_max_m=(0.02,) * 3, **kw)
    sim.step(steps)
    v_ours = sim.velocities()
    assert (v_lammps[1, 0] - v_lammps[0, 0]) / 0.5 == pytest.approx(0.2514, abs=1e-4)
    np.testing.assert_allclose(v_lammps[:, 0], v_ours[:, 0], rtol=1e-9)


@needs_lammps
@pytest.mark.parametrize("partner", ["grain", "wall"])
def test_an_oblique_spinning_jkr_contact_is_the_same_in_both_engines_under_the_lammps_convention(tmp_path, partner):
    """A JKR grain (0.1 J/m^2) hits a grain at rest or a floor obliquely while spinning: the
    normal viscoelastic dashpot, Mindlin with the JKR contact radius and an explicit dashpot,
    sliding, rolling sds and the lever arms all act (the grain pair separates again, the
    grain on the floor stays stuck), and after 3 ms the positions, velocities and spins of
    soil_dem's ``jkr_convention = "lammps"`` are LAMMPS's to 1e-6 (EDEM's law misses by more
    than 1e-3 m/s)."""
    data = sd.preset("saline-soil")
    for pair in ("soil-soil", "soil-steel"):
        data["interactions"][pair]["surface_energy_j_m2"] = 0.1
    mats = sd.material_set(data)
    settings = sd.SimulationSpec(gravity_m_s2=(0.0, 0.0, 0.0), time_step_s=1e-6, jkr_convention="lammps",
                                 rolling_model="sds")
    if partner == "grain":
        kw = dict(positions_m=[[0, 0, 0], [2 * R_GRAIN + 5e-6, 0, 0]], radii_m=[R_GRAIN] * 2,
                  velocities_m_s=[[0, 0, 0], [-0.1, 0.05, 0]], angular_velocities_rad_s=[[0, 0, 0], [0, 0, 40.0]],
                  box_min_m=[-0.02] * 3, box_max_m=[0.02] * 3)
    else:
        kw = dict(positions_m=[[0, 0, R_GRAIN + 5e-6]], radii_m=[R_GRAIN], velocities_m_s=[[0.05, 0, -0.1]],
                  angular_velocities_rad_s=[[0, 30.0, 10.0]], walls=[sd.Plane("steel", name="floor")],
                  box_min_m=[-0.02, -0.02, -0.002], box_max_m=[0.02] * 3)
    steps = 3000
    export_packing(tmp_path, mats, material="soil", settings=settings, steps=steps, **kw)
    _run(tmp_path, "in.packing")
    frame = read_dump(tmp_path / deck.FINAL_DUMP)
    box = {k: kw.pop(k) for k in ("box_min_m", "box_max_m")}
    v0, w0 = kw.pop("velocities_m_s"), kw.pop("angular_velocities_rad_s")
    sim = sd.Simulation(mats, material="soil", settings=settings, domain_min_m=box["box_min_m"],
                        domain_max_m=box["box_max_m"], **kw)
    sim.set_state(velocities_m_s=v0, angular_velocities_rad_s=w0)
    sim.step(steps)
    assert np.abs(sim.angular_velocities() - np.asarray(w0)).max() > 5.0  # friction and rolling acted
    speed = 0.1
    np.testing.assert_allclose(sim.velocities(), frame.vectors("vx", "vy", "vz"), rtol=0, atol=1e-6 * speed)
    np.testing.assert_allclose(sim.angular_velocities(), frame.vectors("omegax", "omegay", "omegaz"), rtol=0,
                               atol=1e-6 * speed / R_GRAIN)
    np.testing.assert_allclose(sim.positions(), frame.vectors("x", "y", "z"), rtol=0, atol=1e-9 * R_GRAIN)


@needs_lammps
@pytest.mark.parametrize("driver", ["serial", "parallel"])
@pytest.mark.parametrize("gamma, steps", [(0.0, 4500), (0.1, 12_000)])
def test_the_collapse_is_the_same_in_both_engines_to_rounding_under_the_lammps_convention(tmp_path, gamma, steps,
                                                                                        driver):
    """300 grains of the column collapse, 4,500 steps of 1.2e-5 s without cohesion (the column
    has slumped onto the floor: over 200 contacts, grain-grain and grain-floor, sliding and
    rolling), 12,000 at 0.1 J/m^2 (over 300): every velocity and spin of soil_dem's
    ``jkr_convention = "lammps"`` is LAMMPS's through the exported deck to ~1e-12 (measured;
    asked: 1e-9 m/s, 1e-6 rad/s; EDEM's law misses by far more).  The cohesive column agrees
    so through all 60,000 steps (1e-12 m/s, measured); without the deck's rolling-history lines
    (newton off, no atom sorting; deck.ROLLING_HISTORY) LAMMPS flips a contact's rolling torque
    at the rebuild of step 5,088 and the runs part by 3e-3 rad/s there.  Without cohesion the
    flow is chaotic: the difference grows smoothly from 3e-13 m/s at 6,000 steps to 6e-4 at
    12,000, as between any two orders of summation."""
    from soil_dem.experiments import lammps_decks
    config = lammps_decks.collapse_config(overrides=[
        f"soil-soil.surface_energy_j_m2={gamma}", "particles.count=300", f"collapse.steps={steps}",
        "simulation.jkr_convention=lammps", "simulation.rolling_model=sds", f"simulation.parallel={driver}"])
    lammps_decks.export_collapse(config, tmp_path)
    _run(tmp_path, "in.collapse")
    frame = read_dump(tmp_path / deck.FINAL_DUMP)
    setup, mats = lammps_decks.parse_collapse(config)
    sim = lammps_decks.build_collapse(setup, mats, 1)
    assert sim.driver == driver
    sim.step(steps)
    assert sim.contact_count() > (300 if gamma else 200)
    v_lammps, w_lammps = frame.vectors("vx", "vy", "vz"), frame.vectors("omegax", "omegay", "omegaz")
    assert np.abs(w_lammps).max() > 1.0  # grains roll
    np.testing.assert_allclose(sim.velocities(), v_lammps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sim.angular_velocities(), w_lammps, rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def small_decks(tmp_path_factory):
    """The two virtual tests, small and short, exported once."""
    from soil_dem.experiments import lammps_decks, repose
    root = tmp_path_factory.mktemp("decks")
    collapse = lammps_decks.collapse_config(overrides=["particles.count=300", "collapse.steps=400",
                                                        "soil-soil.surface_energy_j_m2=0.05"])
    cylinder = repose.default_config("quick", overrides=[
        "particles.count=200", "fill.max_time_s=0.02", "fill.check_interval_s=0.01", "run.max_time_s=0.02",
        "run.check_interval_s=0.01", "cylinder.lift_speed_m_s=2.0", "cylinder.sector_deg=90"])
    return {"collapse": (lammps_decks.export_collapse(collapse, root / "collapse"), "in.collapse"),
            "cylinder": (lammps_decks.export_cylinder(cylinder, root / "cylinder"), "in.cylinder")}


@needs_lammps
@pytest.mark.slow
@pytest.mark.parametrize("name", ["collapse", "cylinder"])
def test_the_virtual_test_decks_run_unchanged_on_one_and_two_ranks(small_decks, name):
    from soil_dem.experiments.lammps_decks import measure_dump
    exported, script = small_decks[name]
    for ranks in (1, 2):
        done = _run(exported.folder, script, ranks)
        assert done.ranks == ranks and done.steps > 0
        log = done.log.read_text()
        assert f"soil_dem: wrote {deck.FINAL_DUMP}" in log
        if name == "cylinder":
            assert "soil_dem: lift ended" in log and "soil_dem: heap ended" in log
        result = measure_dump(exported.folder / deck.FINAL_DUMP)
        assert result["test"] == name and result["status"] in ("heap", "flat", "plug", "no_heap")
        assert result["particles"] > 0


@needs_lammps
@pytest.mark.slow
def test_the_full_size_decks_parse_in_lammps(tmp_path):
    """The default 5,000-grain collapse and the reference-fidelity cylinder (5,000 grains): LAMMPS
    reads the data file and every pair coefficient (``include model.lmp`` + ``run 0``)."""
    from soil_dem.experiments import lammps_decks, repose
    assert repose.PAPER_COUNT == 5000
    decks = {"collapse": lammps_decks.export_collapse(lammps_decks.collapse_config(), tmp_path / "collapse"),
             "cylinder": lammps_decks.export_cylinder(repose.default_config("paper"), tmp_path / "cylinder")}
    for name, exported in decks.items():
        (exported.folder / "in.parse").write_text(
            f"include {deck.MODEL_FILE}\nrun 0\nprint \"soil_dem: $(count(all)) atoms\"\n")
        log = _run(exported.folder, "in.parse").log.read_text()
        assert "soil_dem: 5000 atoms" in log, name
        assert log.count("pair_coeff      ") == 6 == len(deck.pair_coefficients(exported.model)), name
