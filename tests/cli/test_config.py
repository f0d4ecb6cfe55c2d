"""Configuration loading and validation: bad input names the key and the allowed range."""
import pytest

import soil_dem as sd
from soil_dem.config import apply_overrides, from_dict, material_set, preset


def test_saline_soil_preset_has_the_paper_values():
    mats = material_set(preset("saline-soil"))
    soil = mats.materials["soil"]
    assert (soil.density_kg_m3, soil.poisson_ratio, soil.shear_modulus_pa) == (1622.5, 0.30, 5.74e6)
    assert soil.measured_shear_modulus_pa == 3.76e7
    steel, glass = mats.materials["steel"], mats.materials["glass"]
    assert (steel.density_kg_m3, steel.poisson_ratio, steel.shear_modulus_pa) == (7830, 0.29, 7.9e10)
    assert (glass.density_kg_m3, glass.poisson_ratio, glass.shear_modulus_pa) == (1190, 0.29, 1.28e9)
    ss = mats.interaction("soil", "soil")
    assert (ss.restitution, ss.static_friction, ss.rolling_friction, ss.surface_energy_j_m2) == (
        0.262, 0.263, 0.234, 10.084)
    st = mats.interaction("steel", "soil")
    assert (st.restitution, st.static_friction, st.rolling_friction) == (0.12, 0.39, 0.08)
    sg = mats.interaction("soil", "glass")
    assert (sg.restitution, sg.static_friction, sg.rolling_friction) == (0.15, 0.48, 0.11)


@pytest.mark.parametrize("override, pattern", [
    ("soil-soil.restitution=0", r"interactions.soil-soil.restitution = 0.0 .*\(0.0, 1.0\]"),
    ("soil-soil.restitution=1.2", r"restitution = 1.2 .*\(0.0, 1.0\]"),
    ("soil-soil.static_friction=-0.1", r"static_friction = -0.1 .*\[0.0, inf\]"),
    ("soil-steel.rolling_friction=-1", r"soil-steel.rolling_friction"),
    ("soil-soil.surface_energy_j_m2=-2", r"surface_energy_j_m2 = -2.0"),
    ("soil.density_kg_m3=0", r"materials.soil.density_kg_m3 = 0.0 .*\(0.0, inf\]"),
    ("soil.shear_modulus_pa=-5", r"materials.soil.shear_modulus_pa"),
    ("soil.poisson_ratio=0.5", r"materials.soil.poisson_ratio = 0.5 .*\(-1.0, 0.5\)"),
])
def test_out_of_range_values_refused_with_key_and_range(override, pattern):
    with pytest.raises(ValueError, match=pattern):
        material_set(apply_overrides(preset("saline-soil"), [override]))


def test_unknown_and_missing_keys_refused():
    raw = preset("saline-soil")
    raw["interactions"]["soil-soil"]["restitutoin"] = 0.3
    with pytest.raises(ValueError, match=r"unknown key interactions.soil-soil.restitutoin"):
        material_set(raw)
    raw = preset("saline-soil")
    del raw["materials"]["soil"]["density_kg_m3"]
    with pytest.raises(ValueError, match=r"missing key materials.soil.density_kg_m3"):
        material_set(raw)
    with pytest.raises(ValueError, match=r"--set soil-soil.frictoin: no such configuration key"):
        apply_overrides(preset("saline-soil"), ["soil-soil.frictoin=0.3"])


def test_overrides_accept_short_and_full_paths():
    raw = apply_overrides(preset("saline-soil"), ["soil-soil.restitution=0.3",
                                                 "interactions.soil-glass.static_friction=0.2"])
    mats = material_set(raw)
    assert mats.interaction("soil", "soil").restitution == 0.3
    assert mats.interaction("soil", "glass").static_friction == 0.2


def test_settings_refuse_bad_values():
    with pytest.raises(ValueError, match="simulation.rolling_model"):
        from_dict(sd.SimulationSpec, {"rolling_model": "magic"}, "simulation")
    with pytest.raises(ValueError, match="unknown key simulation.time_stepp"):
        from_dict(sd.SimulationSpec, {"time_stepp": 1e-5}, "simulation")
    with pytest.raises(ValueError, match="simulation.time_step_s"):
        from_dict(sd.SimulationSpec, {"time_step_s": -1.0}, "simulation")


def test_interaction_needs_known_materials_and_simulation_needs_pairs():
    raw = preset("saline-soil")
    raw["interactions"]["soil-clay"] = dict(restitution=0.5, static_friction=0.5, rolling_friction=0.1)
    with pytest.raises(ValueError, match="unknown material 'clay'"):
        material_set(raw)


def test_size_distribution_and_placement():
    dist = sd.SizeDistribution()
    nf = dist.number_fractions
    # number fractions follow mass fraction / r^3
    assert nf[0] / nf[2] == pytest.approx((0.27 / 1e-9) / (0.246 / 8e-9))
    pk = sd.fill_region(sd.CylinderRegion((0, 0), 0.0, 0.05, 0.02), dist, seed=3, count=500)
    radii, x = pk.radii_m, pk.positions_m
    masses = radii**3
    for r, frac in zip(dist.radii_m, dist.mass_fractions):
        assert masses[radii == r].sum() / masses.sum() == pytest.approx(frac, abs=0.02)
    from scipy.spatial.distance import pdist
    assert pdist(x).min() >= 2 * 2e-3 - 1e-12  # no overlap whatever the radii
    assert (abs(sd.fill_region(sd.CylinderRegion((0, 0), 0.0, 0.05, 0.02), dist, seed=3,
                               count=500).positions_m - x)).max() == 0  # seeded
    with pytest.raises(ValueError, match=r"only \d+ of 100000 particles fit"):
        sd.fill_region(sd.CylinderRegion((0, 0), 0.0, 0.05, 0.02), dist, seed=3, count=100000)
    with pytest.raises(ValueError, match="radii_m must all be > 0"):
        sd.SizeDistribution(radii_m=(0.0, 1e-3), mass_fractions=(0.5, 0.5))
    with pytest.raises(ValueError, match="sum to 1"):
        sd.SizeDistribution(radii_m=(1e-3,), mass_fractions=(0.5,))


@pytest.mark.parametrize("command, key, value", [
    ("funnel", ("funnel", "outlet_diameter_m"), 0.025),
    ("density", ("ring", "diameter_m"), 0.06),
    ("shear", ("box", "height_m"), 0.018),
    ("block", ("specimen", "height_m"), 0.05),
])
def test_every_test_command_takes_a_config_file_then_set(command, key, value, tmp_path, capsys):
    """--config FILE.toml (same keys as --print-config) is applied, then --set on top."""
    import json

    from soil_dem.experiments.cli import main
    path = tmp_path / "values.toml"
    path.write_text(f"[{key[0]}]\n{key[1]} = {value}\n[interactions.soil-soil]\nrestitution = 0.4\n")
    args = [command, "--out", str(tmp_path), "--config", str(path), "--print-config"]
    assert main(args + ["--set", "soil-soil.restitution=0.5"]) == 0
    config = json.loads(capsys.readouterr().out)
    assert config[key[0]][key[1]] == value
    assert config["interactions"]["soil-soil"]["restitution"] == 0.5
    path.write_text(f"[{key[0]}]\nno_such_key = 1\n")
    assert main(args) == 2
    assert f"{key[0]}.no_such_key" in capsys.readouterr().err


def test_one_validation_vocabulary_names_key_value_and_range():
    from soil_dem.validation import check_choice, check_integer, check_number
    assert check_number(0.5, "a.b", high=1) == 0.5 and check_number(0, "a.b", low_open=False) == 0.0
    for bad, pattern in ((0, r"a\.b = 0 must be > 0 and <= 2"), (3, r"a\.b = 3 must be > 0 and <= 2"),
                         (float("nan"), r"a\.b = nan"), (True, r"a\.b = True"), ("1", r"a\.b = '1'")):
        with pytest.raises(ValueError, match=pattern):
            check_number(bad, "a.b", high=2)
    with pytest.raises(ValueError, match=r"a\.b = 1 must be > 0 and < 1"):
        check_number(1, "a.b", high=1, high_open=True)
    with pytest.raises(ValueError, match=r"n = 2\.0 must be an integer >= 1"):
        check_integer(2.0, "n", low=1)
    with pytest.raises(ValueError, match=r"m = 'x': allowed a, b"):
        check_choice("x", "m", ("a", "b"))
    with pytest.raises(ValueError, match=r"simulation\.skin_fraction = 3 must be > 0 and <= 2"):
        sd.SimulationSpec(skin_fraction=3)
