"""The virtual angle-of-repose test end to end on small heaps, both apparatus: outputs,
recording, clogging, the lifting cylinder, dimensionless numbers, bad input."""
import json
import math
import re

import numpy as np
import pytest

from soil_dem.experiments import repose, virtual_test
from soil_dem.experiments.cli import main
from soil_dem.experiments.repose import default_config, parse, run_repose
from soil_dem.recording import read_recording, recording_times

GRAINS = ["particles.radii_m=[0.001]", "particles.mass_fractions=[1.0]",
          "soil-soil.surface_energy_j_m2=0", "soil-soil.static_friction=0.6",
          "soil-soil.rolling_friction=0.3", "soil-steel.static_friction=0.8", "simulation.time_step_s=2e-5"]
SMALL = GRAINS + [
    "repose.apparatus=funnel", "particles.count=500", "funnel.top_diameter_m=0.04",
    "funnel.outlet_diameter_m=0.016", "funnel.height_m=0.02", "funnel.outlet_height_m=0.02",
    "plate.diameter_m=0.09", "run.max_time_s=1.5", "run.settle_hold_s=0.1", "run.frame_interval_s=0.1"]
CYLINDER = GRAINS + ["repose.apparatus=cylinder", "particles.count=500", "fill.settle_hold_s=0.05",
                     "run.max_time_s=1.5", "run.settle_hold_s=0.1", "run.frame_interval_s=0.1"]


@pytest.fixture(scope="module")
def small_heap(tmp_path_factory):
    out = tmp_path_factory.mktemp("funnel")
    config = default_config("quick", overrides=SMALL, seed=3)
    result = run_repose(config, out_dir=out, record=out / "heap.rrd", progress=False)
    return out, result


@pytest.mark.slow
def test_small_heap_forms_and_is_measured(small_heap):
    out, result = small_heap
    assert result["ended_by"] == "settled"
    assert result["status"] == "heap"
    assert 10 < result["angle_of_repose_deg"] < 50
    assert len(result["angles_deg"]) == 8
    assert {"+X", "-X", "+Y", "-Y"} <= set(result["reading_labels"])
    assert result["particles"] == 500 and result["particles_in_apparatus"] == 0
    on_disk = json.loads((out / "result.json").read_text())
    for key in ("angle_of_repose_deg", "angles_deg", "angle_sd_deg", "particles", "particles_lost",
                "simulated_s", "wall_s", "ended_by", "seed", "config", "apparatus", "geometry",
                "dimensionless"):
        assert key in on_disk
    assert on_disk["config"]["interactions"]["soil-soil"]["surface_energy_j_m2"] == 0
    assert on_disk["engine"]["arch"] == "cpu" and on_disk["engine"]["precision"] == "f64"
    record = virtual_test.get("repose").outcome(on_disk)  # a campaign's row says what the run ran on
    assert record["status"] == "ok" and record["response"] == result["angle_of_repose_deg"]
    assert (record["driver"], record["precision"]) == (result["engine"]["driver"], "f64")
    assert on_disk["geometry"]["outlet_diameter_m"] == 0.016  # given, not derived
    assert (out / "profile.csv").read_text().startswith("sector,")
    assert (out / "heap.png").stat().st_size > 1000


@pytest.mark.slow
def test_recording_holds_frames_walls_lines_and_series(small_heap):
    out, result = small_heap
    summary = read_recording(out / "heap.rrd")
    for entity in ("world/particles", "world/walls/funnel", "world/walls/plate", "world/flank_lines",
                   "series/kinetic_energy_j", "series/particles_moving"):
        assert entity in summary, entity
    times = recording_times(out / "heap.rrd", "world/particles")
    assert len(times) >= 3 and times[-1] == pytest.approx(result["simulated_s"])


@pytest.mark.slow
def test_clogged_funnel_is_reported_as_no_heap():
    config = default_config("quick", seed=1, overrides=[
        "repose.apparatus=funnel", "particles.count=120", "funnel.top_diameter_m=0.03", "funnel.outlet_diameter_m=0.0035",
        "funnel.height_m=0.015", "funnel.outlet_height_m=0.02", "plate.diameter_m=0.06",
        "run.max_time_s=0.8", "run.settle_hold_s=0.1"])
    result = run_repose(config, progress=False)
    assert result["ended_by"] == "clogged"
    assert result["status"] == "clogged" and result["angle_of_repose_deg"] is None
    assert "funnel clogged" in result["message"]
    assert result["particles_in_apparatus"] > 100


@pytest.fixture(scope="module")
def cylinder_heap(tmp_path_factory):
    out = tmp_path_factory.mktemp("cylinder")
    config = default_config("quick", overrides=CYLINDER, seed=2)
    result = run_repose(config, out_dir=out, record=out / "heap.rrd", progress=False)
    return out, result


@pytest.mark.slow
def test_lifted_cylinder_forms_a_measured_heap(cylinder_heap):
    out, result = cylinder_heap
    assert result["apparatus"] == "cylinder"
    assert result["fill_settled"] and result["ended_by"] == "settled"
    assert result["status"] == "heap" and 10 < result["angle_of_repose_deg"] < 50
    g = result["geometry"]
    # the inserted lattice settled into a denser packing inside the cylinder
    assert 0.3 < result["fill_packing_fraction"] < 0.65
    assert result["fill_height_m"] < 0.8 * g["height_m"]
    assert result["stood_at_rim_height_m"] is None and result["carried_at_rim_height_m"] is None
    # lifted at the set speed until the rim cleared the highest grain by one grain diameter
    curve = result["lift_curve"]
    t, rim = np.array(curve["time_s"]), np.array(curve["rim_height_m"])
    assert np.allclose(np.diff(rim) / np.diff(t), g["lift_speed_m_s"], rtol=1e-6)
    assert rim[-1] > result["fill_height_m"] * 0.5
    assert result["lift_s"] == pytest.approx(rim[-1] / g["lift_speed_m_s"], rel=0.05)
    assert (out / "heap.png").exists() and json.loads((out / "result.json").read_text())["status"] == "heap"
    summary = read_recording(out / "heap.rrd")
    assert "world/walls/cylinder" in summary and "world/flank_lines" in summary


@pytest.mark.slow
def test_cylinder_wall_force_falls_to_zero_once_clear(cylinder_heap):
    _, result = cylinder_heap
    curve = result["lift_curve"]
    force = np.abs(np.array(curve["wall_force_z_n"]))
    rim, top = np.array(curve["rim_height_m"]), np.array(curve["soil_top_m"])
    # while the rim is low, the soil drags on the wall (friction on the lifted glass) ...
    assert force[: max(3, len(force) // 4)].max() > 1e-3
    # ... once the rim is above the soil, nothing touches it
    clear = rim > top
    assert clear[-1] and np.all(force[clear] == 0.0)
    assert np.all(force[:np.argmax(clear)][-3:] >= 0.0)


@pytest.mark.slow
def test_quarter_cylinder_between_symmetry_walls_is_measured_as_the_whole_heap():
    config = default_config("quick", overrides=CYLINDER + ["particles.count=1600", "cylinder.sector_deg=90"], seed=2)
    test, mats = parse(config)
    assert "symmetry" in mats.materials and mats.interaction("soil", "symmetry").static_friction == 0.0
    geometry, plate = repose.resolve(test)
    whole, _ = repose.resolve(parse(default_config("quick", overrides=CYLINDER + ["particles.count=1600"]))[0])
    assert geometry.diameter_m == pytest.approx(whole.diameter_m)  # sized as the whole test
    from soil_dem.experiments import cylinder
    sim, built, _ = repose.build(test, mats, seed=2)
    x, r = sim.positions(), sim.radii()
    assert np.all(x[:, 0] > r) and np.all(x[:, 1] > r)  # the charge lies in the quarter
    assert [w.name for w in sim.walls] == ["cylinder", "symmetry_x", "symmetry_y", "plate"]
    mirrored, radii, axis = cylinder.heap(sim, built)
    assert sim.n == 400 and len(mirrored) == 4 * sim.n and axis == (0.0, 0.0)
    result = run_repose(config, progress=False)
    assert result["status"] == "heap" and 10 < result["angle_of_repose_deg"] < 70
    assert result["whole_test_particles"] == 1600
    assert np.isfinite(result["angles_deg"]).all()  # every sector of the mirrored heap is read


@pytest.mark.slow
def test_cohesive_column_that_stands_is_a_plug_not_an_angle():
    """1 mm grains at 1 J/m^2 (Bond number ~70): the soil stands when the cylinder is lifted."""
    config = default_config("quick", overrides=CYLINDER + ["soil-soil.surface_energy_j_m2=1.0"], seed=2)
    result = run_repose(config, progress=False)
    assert result["dimensionless"]["bond_number"] > 50
    assert result["status"] == "plug" and result["angle_of_repose_deg"] is None
    assert "plug" in result["message"]
    assert result["measurement"]["base_radius_m"] < result["geometry"]["diameter_m"] / 2 + 0.004


@pytest.mark.slow
def test_soil_the_cylinder_carries_up_is_a_plug_found_at_once():
    """Soil that sticks to the glass (1 J/m^2 soil-glass and soil-soil): the wall lifts the
    whole column, so its top rises with the rim; the lift ends once it has risen two largest
    grains, not after the wall's whole height (a saline-soil screen run carried its column
    300 mm, 7 s simulated, before it fell out)."""
    config = default_config("quick", overrides=CYLINDER + ["soil-soil.surface_energy_j_m2=1.0",
                                                           "soil-glass.surface_energy_j_m2=1.0"], seed=2)
    result = run_repose(config, progress=False)
    assert result["status"] == "plug" and result["angle_of_repose_deg"] is None
    assert "rose with the cylinder" in result["message"] and result["stood_at_rim_height_m"] is None
    d_max = 2e-3
    rise = result["carried_top_m"] - result["fill_height_m"]
    assert 2 * d_max < rise < 3 * d_max
    curve = result["lift_curve"]
    rim, top = np.array(curve["rim_height_m"]), np.array(curve["soil_top_m"])
    assert top[-1] - top[0] == pytest.approx(rim[-1] - rim[0], abs=0.25 * d_max)  # carried: it rose as the rim did
    assert result["carried_at_rim_height_m"] == pytest.approx(rim[-1]) and rim[-1] < 3 * d_max


def test_dimensionless_numbers_against_hand_computation():
    config = default_config("quick", overrides=["repose.apparatus=cylinder", "cylinder.diameter_m=0.05",
                                                "soil-soil.surface_energy_j_m2=0.01"])
    test, mats = parse(config)
    numbers = repose.dimensionless(test, mats, test.cylinder, 0.06)
    r = 0.27 * 1e-3 + 0.484 * 1.5e-3 + 0.246 * 2e-3  # mass-weighted mean radius: 1.488 mm
    pull_off = 3 * math.pi * 0.01 * r / 2
    weight = 1622.5 * 4 / 3 * math.pi * r**3 * 9.8
    assert numbers["mean_radius_m"] == pytest.approx(1.488e-3)
    assert numbers["bond_number"] == pytest.approx(pull_off / weight, rel=1e-12)
    assert numbers["bond_number"] == pytest.approx(9 * 0.01 / (8 * 1622.5 * 9.8 * 1.488e-3**2))
    assert numbers["bond_number"] == pytest.approx(0.3195, abs=1e-4)  # 31.95 gamma [J/m^2]
    assert numbers["opening_over_largest_diameter"] == pytest.approx(0.05 / 0.004)
    assert numbers["heap_radius_over_mean_diameter"] == pytest.approx(0.06 / (2 * r))


def test_apparatus_dimensions_follow_the_grains():
    config = default_config("quick", overrides=["repose.apparatus=funnel"])
    test, _ = parse(config)
    geometry, plate = repose.resolve(test)
    assert geometry.outlet_diameter_m == pytest.approx(10 * 0.004)  # 10 x the largest diameter
    assert geometry.top_diameter_m == pytest.approx(2 * geometry.outlet_diameter_m)
    volume = test.bulk_volume_m3()
    _, height_55 = repose.cone_radius_height(volume, 55.0)
    assert geometry.outlet_height_m == pytest.approx(height_55 + 0.004)
    assert plate == pytest.approx(2 * repose.cone_radius_height(volume, 15.0)[0])
    test, _ = parse(default_config("quick", overrides=["repose.apparatus=cylinder"]))
    geometry, _ = repose.resolve(test)
    assert math.pi * geometry.diameter_m**2 / 4 * 1.5 * geometry.diameter_m == pytest.approx(volume)


def _cone_of_spheres(angle_deg, base_radius_m, radius_m, seed):
    """Spheres of one radius whose tops lie on a cone (a surface layer at random positions)
    over a lattice interior at least a diameter below it, as in test_heap_angle."""
    rng = np.random.default_rng(seed)
    tan, d = math.tan(math.radians(angle_deg)), 2 * radius_m
    apex = base_radius_m * tan
    n = int(1.2 * math.pi * base_radius_m**2 / d**2)
    rho, phi = base_radius_m * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * math.pi, n)
    top = apex - rho * tan
    surface = np.c_[rho * np.cos(phi), rho * np.sin(phi), np.maximum(top - radius_m, radius_m)][top > 0]
    g = np.arange(-base_radius_m, base_radius_m + d, d)
    lattice = np.stack(np.meshgrid(g, g, np.arange(radius_m, apex, d), indexing="ij"), -1).reshape(-1, 3)
    inner = lattice[lattice[:, 2] + radius_m <= apex - np.hypot(lattice[:, 0], lattice[:, 1]) * tan - d]
    return np.r_[surface, inner]


@pytest.mark.slow
@pytest.mark.parametrize("apparatus, angle", [("funnel", 30.0), ("cylinder", 38.0)])
def test_each_apparatus_hands_its_heap_to_the_measurement(apparatus, angle, monkeypatch):
    """A synthetic cone put in place of the poured heap is read back at its angle, through the
    apparatus's heap selection and plate."""
    module = repose.APPARATUS[apparatus]

    def place_cone(sim, test, geometry, **kwargs):
        x = _cone_of_spheres(angle, 0.03, 1e-3, seed=4)
        assert len(x) < sim.n
        pos = np.zeros((sim.n, 3))
        pos[:, 2] = -1.0  # the rest below the plate: not part of the heap
        pos[:len(x)] = x
        sim.set_state(positions_m=pos)
        return {"ended_by": "settled", "particles_in_apparatus": 0, "clog_message": "",
                "monitor": type("M", (), {"kinetic_energy_j": 0.0})()}

    monkeypatch.setattr(module, "form_heap", place_cone)
    config = default_config("quick", overrides=GRAINS + [f"repose.apparatus={apparatus}", "particles.count=4000",
                                                          "plate.diameter_m=0.1", "cylinder.sector_deg=360"])
    result = run_repose(config, progress=False)
    assert result["status"] == "heap"
    assert result["angle_of_repose_deg"] == pytest.approx(angle, abs=1.0)


@pytest.mark.parametrize("command, override, pattern", [
    ("funnel", "funnel.outlet_diameter_m=-0.01", "funnel.outlet_diameter_m"),
    ("funnel", "soil-soil.restitution=1.5", r"interactions.soil-soil.restitution = 1.5"),
    ("funnel", "funnel.shape=round", "--set funnel.shape: no such configuration key"),
    ("funnel", "particles.count=0", "particles.count = 0 must be an integer >= 1"),
    ("funnel", "measurement.n_sectors=0", "measurement.n_sectors = 0 must be a positive multiple of 4"),
    ("cylinder", "cylinder.lift_speed_m_s=0", r"cylinder.lift_speed_m_s = 0 must be > 0"),
    ("cylinder", "cylinder.lift_speed_m_s=-0.01", r"cylinder.lift_speed_m_s = -0.01 must be > 0"),
    ("cylinder", "cylinder.diameter_m=0.01", r"cylinder.diameter_m = 0.01 m is narrower than 3 largest grains"),
    ("cylinder", "repose.domain_height_m=0.1", r"cylinder.height_m = .* is taller than the domain "
                                               r"\(repose.domain_height_m = 0.1 m\)"),
    ("cylinder", "cylinder.height_m=0.02", r"cylinder.height_m = 0.02 m is lower than the inserted charge"),
    ("repose", "repose.apparatus=chute", r"repose.apparatus = 'chute': allowed funnel, cylinder"),
])
def test_bad_repose_input_refused_before_running(command, override, pattern, tmp_path, capsys):
    argv = {"funnel": ["funnel"], "cylinder": ["repose", "--apparatus", "cylinder"], "repose": ["repose"]}[command]
    code = main(argv + ["--out", str(tmp_path), "--set", override, "--quiet"])
    assert code == 2
    assert re.search(pattern, capsys.readouterr().err)
    assert not (tmp_path / "result.json").exists()


def test_repose_config_refuses_unknown_sections():
    config = default_config("quick")
    config["funnell"] = {}
    with pytest.raises(ValueError, match="unknown key funnell"):
        parse(config)


def test_repose_config_file_is_validated(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[funnel]\noutlet_diameter_m = 0.025\n[interactions.soil-soil]\nrestitution = 0.3\n")
    config = default_config("quick", config_file=good)
    assert config["funnel"]["outlet_diameter_m"] == 0.025
    assert config["interactions"]["soil-soil"]["restitution"] == 0.3
    bad = tmp_path / "bad.toml"
    bad.write_text("[funnel]\noutlet_diametre_m = 0.025\n")
    with pytest.raises(ValueError, match="funnel.outlet_diametre_m: no such configuration key"):
        default_config("quick", config_file=bad)


def test_funnel_command_is_the_funnel_apparatus(tmp_path, capsys):
    assert main(["funnel", "--out", str(tmp_path), "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["repose"]["apparatus"] == "funnel"
    assert main(["repose", "--apparatus", "cylinder", "--out", str(tmp_path), "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["repose"]["apparatus"] == "cylinder"


def test_the_fidelities_differ_only_in_the_charge():
    # quick, paper (the reference) and converged: the same physics, time step and apparatus rules; the
    # apparatus is sized from the charge, so only particles.count may differ in the resolved configuration
    configs = {f: default_config(f) for f in ("quick", "paper", "converged")}
    assert [c["particles"]["count"] for c in configs.values()] == [2500, 5000, 10000]
    for c in configs.values():
        parse(c)
    strip = [{k: v for k, v in c.items() if k != "fidelity"} | {"particles": {**c["particles"], "count": 0}}
             for c in configs.values()]
    assert strip[0] == strip[1] == strip[2]
    with pytest.raises(ValueError, match="fidelity = 'huge': allowed quick, paper, converged"):
        default_config("huge")
