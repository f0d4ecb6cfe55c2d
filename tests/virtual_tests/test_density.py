"""The virtual ring-cutter density test: a small cohesionless pour, the inverse, bad input."""
import json
import math

import numpy as np
import pytest

from soil_dem.experiments.cli import main as cli_main
from soil_dem.experiments.density import (
    RingSpec,
    default_config,
    measure,
    next_particle_density,
    parse,
    run_density,
    slab_volumes,
)

# monodisperse 1 mm, cohesionless frictional spheres in a 16 mm x 12 mm ring: ~400 particles
SMALL = [
    "ring.diameter_m=0.016", "ring.height_m=0.012", "particles.radii_m=[0.001]",
    "particles.mass_fractions=[1.0]", "soil-soil.surface_energy_j_m2=0",
    "soil-soil.static_friction=0.3", "soil-soil.rolling_friction=0.02",
]
TARGET = 1622.5


@pytest.fixture(scope="module")
def inverse_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("density")
    config = default_config("quick", overrides=SMALL + [
        f"inverse.target_bulk_density_kg_m3={TARGET}"], seed=2)
    return out, run_density(config, out_dir=out, progress=False)


@pytest.mark.slow
def test_poured_packing_fraction_is_physical(inverse_run):
    out, result = inverse_run
    first = result["inverse"]["iterations"][0]  # the forward run at the material's density
    assert first["particle_density_kg_m3"] == 1622.5
    for run in result["inverse"]["iterations"]:
        assert 0.5 < run["packing_fraction"] < 0.65
        assert run["fill_status"] == "filled" and run["ended_by"] == "settled"
    # bulk density = packing fraction x particle density, by definition of the strike-off
    assert result["bulk_density_kg_m3"] == pytest.approx(
        result["packing_fraction"] * result["particle_density_kg_m3"], rel=1e-9)
    # the exact solid fraction inside the ring agrees with the strike-off rule
    assert result["packing_fraction_clipped"] == pytest.approx(result["packing_fraction"], abs=0.03)
    assert result["particles"] + result["particles_struck_off"] + result["particles_lost"] == \
        result["particles_poured"]


@pytest.mark.slow
def test_inverse_reproduces_target_bulk_density(inverse_run):
    out, result = inverse_run
    assert result["mode"] == "inverse"
    assert result["particle_density_source"].startswith("inverse")
    inv = result["inverse"]
    assert inv["converged"] and len(inv["iterations"]) >= 2
    assert abs(result["bulk_density_kg_m3"] / TARGET - 1) < 0.02
    # the particle density found is about target / packing fraction
    assert result["particle_density_kg_m3"] == pytest.approx(
        TARGET / inv["iterations"][0]["packing_fraction"], rel=0.05)


@pytest.mark.slow
def test_outputs_on_disk(inverse_run):
    out, result = inverse_run
    on_disk = json.loads((out / "result.json").read_text())
    for key in ("bulk_density_kg_m3", "packing_fraction", "particles", "particle_density_kg_m3",
                "particle_density_source", "mode", "inverse", "ring", "warnings", "config"):
        assert key in on_disk, key
    assert on_disk["ring"]["volume_cm3"] == pytest.approx(math.pi * 0.8**2 * 1.2)
    assert (out / "profile.csv").read_text().startswith("z_bottom_m,z_top_m,packing_fraction")


@pytest.mark.slow
def test_forward_mode_says_which_density(tmp_path):
    """No target: the material density is used and the output says so (settle cut short)."""
    config = default_config("quick", overrides=SMALL + ["run.max_time_s=0.05"])
    result = run_density(config, progress=False)
    assert result["mode"] == "forward" and result["inverse"] is None
    assert result["particle_density_kg_m3"] == 1622.5
    assert result["particle_density_source"] == "material: materials.soil.density_kg_m3"
    assert result["ended_by"] == "max_time"
    assert any("not settled" in w for w in result["warnings"])


def test_slab_volumes_and_strike_off():
    z = np.array([0.0, 0.5, 2.0])
    r = np.array([1.0, 1.0, 0.5])
    whole = 4 / 3 * np.pi * r**3
    lower, upper = slab_volumes(z, r, -10, 0.7), slab_volumes(z, r, 0.7, 10)
    np.testing.assert_allclose(lower + upper, whole)
    assert slab_volumes(z, r, -1, 0)[0] == pytest.approx(whole[0] / 2)
    ring = RingSpec(diameter_m=0.02, height_m=0.01)
    x = np.array([[0, 0, 0.002], [0.001, 0, 0.0099], [0, 0.001, 0.0101]])
    radii = np.full(3, 0.001)
    m = measure(x, radii, np.full(3, 2e-6), ring, 1000.0)
    assert m["particles"] == 2 and m["particles_struck_off"] == 1
    assert m["bulk_density_kg_m3"] == pytest.approx(4e-6 / ring.volume_m3)


def test_next_particle_density_fixed_point_then_secant():
    # one run: target / packing fraction
    assert next_particle_density([(1000.0, 600.0)], 1200.0) == pytest.approx(2000.0)
    # two runs of a power law bulk = 0.5 rho^1.1: the secant step lands on the target
    law = [(rho, 0.5 * rho**1.1) for rho in (1000.0, 1500.0)]
    rho = next_particle_density(law, 2000.0)
    assert 0.5 * rho**1.1 == pytest.approx(2000.0, rel=1e-9)
    # noisy (non-increasing) history: falls back to the fixed point
    assert next_particle_density([(1000.0, 600.0), (1100.0, 590.0)], 1180.0) == pytest.approx(2200.0)


def _command(argv):
    from soil_dem.experiments.cli import build_parser
    args = build_parser().parse_args(argv)
    return args.func(args)


@pytest.mark.parametrize("extra, pattern", [
    (["--set", "ring.diameter_m=-0.01"], r"ring\.diameter_m = -0\.01 must be > 0"),
    (["--set", "ring.shape=round"], r"--set ring\.shape: no such configuration key"),
    (["--set", "particles.count=-3"], r"particles\.count = -3 must be an integer >= 0"),
    (["--set", "pour.surplus_fraction=-1"], r"pour\.surplus_fraction = -1"),
    (["--set", "ring.material=wood"], r"ring\.material = 'wood': material not defined"),
    (["--target-bulk-density-kg-m3", "-5"], r"inverse\.target_bulk_density_kg_m3 = -5\.0 must be >= 0"),
    (["--set", "inverse.max_iterations=0"], r"inverse\.max_iterations = 0"),
])
def test_bad_density_input_refused_before_running(extra, pattern, tmp_path):
    with pytest.raises(ValueError, match=pattern):
        _command(["density", "--out", str(tmp_path), "--quiet", *extra])
    assert not (tmp_path / "result.json").exists()


def test_print_config_carries_the_target(tmp_path, capsys):
    assert _command(["density", "--out", str(tmp_path), "--print-config",
                     "--target-bulk-density-kg-m3", "1622.5"]) == 0
    config = json.loads(capsys.readouterr().out)
    assert config["inverse"]["target_bulk_density_kg_m3"] == 1622.5
    assert config["ring"]["diameter_m"] == 0.04  # quick: the smaller ring
    paper = default_config("paper")
    assert paper["ring"]["diameter_m"] == pytest.approx(0.05046)
    assert RingSpec().volume_m3 * 1e6 == pytest.approx(100.0, rel=1e-3)


def test_unknown_section_refused():
    config = default_config("quick")
    config["rings"] = {}
    with pytest.raises(ValueError, match="unknown key rings"):
        parse(config)


def test_registered_in_cli_returns_error_code(tmp_path, capsys):
    assert cli_main(["density", "--out", str(tmp_path), "--set", "ring.height_m=0"]) == 2
    assert "ring.height_m" in capsys.readouterr().err
