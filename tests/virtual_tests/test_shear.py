"""The virtual direct-shear test: servo, a cohesionless Mohr-Coulomb series, checks, bad input."""
import json
import math

import pytest

from soil_dem.experiments.cli import main as cli_main
from soil_dem.experiments.shear import (
    contact_estimate,
    default_config,
    jkr_overlap,
    mohr_coulomb,
    parse,
    preflight,
    run_shear,
)
from soil_dem.recording import read_recording

# monodisperse 1 mm, cohesionless spheres in a 20 mm x 10 mm box (~450 particles), stiff enough
# for overlaps of ~2 % at 20 / 40 kPa, a time step of 0.2 x Rayleigh (no step-to-step wall force
# alternation), 1.2 mm of shear at the quasi-static limit I = 1e-3; phi ~ 21 deg (mu = 0.1) and
# ~ 24-30 deg (mu = 0.5; seed to seed), |c| a few kPa (the intercept of two points)
SMALL = [
    "box.diameter_m=0.020", "box.height_m=0.010", "box.flange_width_m=0.004",
    "particles.radii_m=[0.001]", "particles.mass_fractions=[1.0]",
    "soil-soil.surface_energy_j_m2=0", "soil-soil.rolling_friction=0.0",
    "soil.shear_modulus_pa=2e7", "soil.density_kg_m3=2650", "simulation.time_step_s=8e-6",
    "consolidation.stresses_kpa=[20, 40]", "shear.max_displacement_m=0.0012",
    "shear.target_inertial_number=1e-3", "shear.frame_interval_s=0.01", "fill.frame_interval_s=0.02",
]


@pytest.fixture(scope="module")
def series(tmp_path_factory):
    """mu = 0.1 (stresses in two worker processes) and mu = 0.5 (in-process, recorded)."""
    out = tmp_path_factory.mktemp("shear")
    low = run_shear(default_config("quick", overrides=SMALL + ["soil-soil.static_friction=0.1"]),
                    progress=False, workers=2)
    high = run_shear(default_config("quick", overrides=SMALL + ["soil-soil.static_friction=0.5"]),
                     out_dir=out, record=out / "box.rrd", progress=False)
    return out, low, high


@pytest.fixture(scope="module")
def high_seed_2():
    """mu = 0.5 again with another packing: one ~450-grain box reads phi within several deg
    (Mohr-Coulomb fits 24.0, 29.3, 29.8 deg for seeds 1-3 on one machine, 19.1 and 31.2 for
    seeds 1-2 on another), so the rise with friction is judged on a mean."""
    return run_shear(default_config("quick", overrides=SMALL + ["soil-soil.static_friction=0.5"], seed=2),
                     progress=False, workers=2)


@pytest.mark.slow
def test_servo_holds_the_target_stress(series):
    _, low, high = series
    for result in (low, high):
        for run in result["stresses"]:
            target = run["target_normal_stress_kpa"]
            cons = run["consolidation"]
            assert cons["converged"]
            assert abs(cons["steady_normal_stress_kpa"] / target - 1) < 0.02
            # and while shearing (mean from the start to the peak)
            assert abs(run["normal_stress_kpa"] / target - 1) < 0.02


def _secant_angle_deg(result) -> float:
    """atan(peak shear / normal stress), averaged over the stresses: for a cohesionless soil the
    friction angle, without the noise of a two-point line's intercept (one ~450-grain box's
    Mohr-Coulomb fit reads mu = 0.5 as 19-31 deg with c 3.7-6.6 kPa, seeds 1-2, while its
    secant angles read 27-38 deg, against 20-24 deg at mu = 0.1)."""
    return sum(math.degrees(math.atan(r["peak_shear_kpa"] / r["normal_stress_kpa"]))
               for r in result["stresses"]) / len(result["stresses"])


@pytest.mark.slow
def test_friction_angle_rises_with_interparticle_friction_and_no_cohesion(series, high_seed_2):
    _, low, high = series
    high_mean = 0.5 * (_secant_angle_deg(high) + _secant_angle_deg(high_seed_2))
    assert high_mean > _secant_angle_deg(low) + 5  # about 11 deg apart, a few deg of seed scatter
    assert 5 < _secant_angle_deg(low) < high_mean < 50
    assert 5 < low["friction_angle_deg"] < 50 and 5 < high["friction_angle_deg"] < 50
    for result in (low, high, high_seed_2):
        assert abs(result["cohesion_kpa"]) < 0.2 * 40  # small next to the stresses
        for run in result["stresses"]:
            # a quasi-static measurement: the fixed and the moving half carry the same force
            assert run["peak_shear_lower_kpa"] == pytest.approx(run["peak_shear_kpa"], rel=0.1)
            assert run["inertial_number"] < 1.1e-3
            assert run["step_alternation"]["ratio"] < 0.01
            assert run["particles_lost"] == 0
        taus = [r["peak_shear_kpa"] for r in result["stresses"]]
        assert taus[1] > taus[0] > 0


@pytest.mark.slow
def test_outputs_checks_and_recording(series):
    out, _, high = series
    on_disk = json.loads((out / "result.json").read_text())
    assert on_disk["cohesion_kpa"] == pytest.approx(high["cohesion_kpa"])
    for key in ("cohesion_kpa", "friction_angle_deg", "stresses", "checks", "warnings", "lab"):
        assert key in on_disk
    for run in on_disk["stresses"]:
        for key in ("peak_shear_kpa", "normal_stress_kpa", "inertial_number", "overlap_ratio"):
            assert key in run
        csv = (out / f"curve_{run['target_normal_stress_kpa']:g}kpa.csv").read_text().splitlines()
        assert csv[0].startswith("displacement_mm,shear_stress_kpa")
        assert len(csv) > 10
        assert (out / f"curve_{run['target_normal_stress_kpa']:g}kpa.png").stat().st_size > 1000
    assert (out / "mohr_coulomb.png").stat().st_size > 1000
    lab = on_disk["lab"]["mohr_coulomb"]
    assert lab["cohesion_kpa"] == pytest.approx(17.32, abs=0.01)
    assert lab["friction_angle_deg"] == pytest.approx(16.41, abs=0.01)
    ratios = on_disk["checks"]["ratios"]
    assert ratios["diameter_to_largest_particle"] == pytest.approx(10)
    assert ratios["height_to_largest_particle"] == pytest.approx(5)
    assert any("box height / largest particle diameter = 5.0 < 6" in w for w in on_disk["warnings"])
    assert set(on_disk["checks"]["overlap_measured"]) == {"20", "40"}
    summary = read_recording(out / "box_40kpa.rrd")
    for entity in ("world/particles", "world/walls/upper_ring", "world/walls/platen"):
        assert entity in summary, entity
    assert "world/particles" in read_recording(out / "box_fill.rrd")


def test_overlap_estimate_flags_the_soft_saline_soil():
    """G = 5.74e6 Pa: 1.5 mm grains at 400 kPa overlap by ~30 % of a radius (warned); the
    measured G = 3.76e7 Pa still leaves ~9 %."""
    test, mats = parse(default_config("paper"))
    est = contact_estimate(test, mats, 400e3)
    assert 0.25 < est["overlap_ratio"] < 0.40
    pre = preflight(test, mats)
    assert any("at 400 kPa the estimated contact overlap" in w for w in pre["warnings"])
    assert any("box height / largest particle diameter" in w for w in pre["warnings"])
    stiff = parse(default_config("paper", overrides=["soil.shear_modulus_pa=3.76e7"]))
    assert 0.05 < contact_estimate(*stiff, 400e3)["overlap_ratio"] < 0.15


def test_contact_overlap_formulas():
    # Hertz: F = 4/3 E* sqrt(R) d^1.5
    d = jkr_overlap(2.0, 1e-3, 1e7, 0.0)
    assert 4 / 3 * 1e7 * math.sqrt(1e-3) * d**1.5 == pytest.approx(2.0)
    # JKR at zero load: a^1.5 = 3 R sqrt(pi gamma / E*)
    r, e, g = 1e-3, 1e7, 10.0
    a = (3 * r * math.sqrt(math.pi * g / e)) ** (2 / 3)
    assert jkr_overlap(0.0, r, e, g) == pytest.approx(a * a / r - math.sqrt(4 * math.pi * g * a / e),
                                                      rel=1e-6)
    assert jkr_overlap(1.0, r, e, g) > jkr_overlap(1.0, r, e, 0.0)  # adhesion pulls in further
    assert mohr_coulomb([100.0], [50.0]) is None


def _command(argv):
    from soil_dem.experiments.cli import build_parser
    args = build_parser().parse_args(argv)
    return args.func(args)


@pytest.mark.slow
def test_bonded_specimen_is_stronger_and_breaks_at_the_shear_plane(series, tmp_path):
    """The same box and grains as the mu = 0.5 series, bonded once seated (bonds 5e-4 x the
    paper's critical stresses, so that they break within 1.2 mm of shear): the peak at 20 kPa
    rises well above the unbonded one, and the bonds broken in shearing gather at the plane."""
    _, _, high = series
    config = default_config("quick", overrides=SMALL + [
        "soil-soil.static_friction=0.5", "consolidation.stresses_kpa=[20]", "bonds.enabled=true",
        "bonds.critical_normal_stress_pa=6e3", "bonds.critical_shear_stress_pa=4e3"])
    bonded = run_shear(config, out_dir=tmp_path, record=tmp_path / "bonded.rrd", progress=False)
    run = bonded["stresses"][0]
    unbonded = high["stresses"][0]["peak_shear_kpa"]
    assert bonded["bonded"] and bonded["bonds_formed_seated"] > 2 * bonded["particles"]
    assert run["peak_shear_kpa"] > 1.5 * unbonded
    b = run["bonds"]
    assert b["formed"] == bonded["bonds_formed_seated"]
    assert b["broken_in_shearing"] > 0.1 * b["formed"]
    assert b["broken_before_shearing"] < 0.05 * b["formed"]
    assert b["broken_tension"] > 0 and b["broken_shear"] > 0
    assert b["localisation"] > 1.4
    assert b["median_distance_to_plane_broken_mm"] < 0.75 * b["median_distance_to_plane_all_mm"]
    assert "world/bonds/broken_shear" in read_recording(tmp_path / "bonded_20kpa.rrd")
    # bonds broken over the shear displacement: cumulative, ending at the total
    lines = (tmp_path / "curve_20kpa.csv").read_text().splitlines()
    assert lines[0].endswith(",bonds_broken")
    counts = [int(line.rsplit(",", 1)[1]) for line in lines[1:]]
    assert counts[-1] == b["broken_in_shearing"] and counts[0] < counts[-1]


@pytest.mark.parametrize("extra, pattern", [
    (["--set", "box.diameter_m=0"], r"box\.diameter_m = 0 must be > 0"),
    (["--set", "box.lid=yes"], r"--set box\.lid: no such configuration key"),
    (["--set", "box.ring_gap_m=0.002"], r"box\.ring_gap_m = 0\.002 must be smaller than the smallest"),
    (["--stresses", "100,-5"], r"consolidation\.stresses_kpa\[1\] = -5\.0 must be > 0"),
    (["--stresses", "100,abc"], r"--stresses '100,abc': expected comma-separated numbers"),
    (["--set", "shear.velocity_m_s=0.5"], r"shear\.velocity_m_s = 0\.5 m/s gives the inertial number"),
    (["--set", "shear.target_inertial_number=0.01"], r"shear\.target_inertial_number = 0\.01 is above"),
    (["--set", "shear.sample_interval_steps=10"], r"shear\.sample_interval_steps = 10 must be an odd"),
    (["--set", "box.material=wood"], r"box\.material = 'wood': material not defined"),
    (["--set", "bonds.form_at=sheared"], r"bonds\.form_at = 'sheared': allowed seated, consolidated"),
    (["--workers", "0"], r"--workers 0"),
    (["--set", "lab.table_csv=/nonexistent/table1.csv"], r"lab\.table_csv = '/nonexistent/table1\.csv'"),
])
def test_bad_shear_input_refused_before_running(extra, pattern, tmp_path):
    with pytest.raises(ValueError, match=pattern):
        _command(["shear", "--out", str(tmp_path), "--quiet", *extra])
    assert not (tmp_path / "result.json").exists()


def test_fast_shear_allowed_only_when_asked():
    config = default_config("quick", overrides=["shear.velocity_m_s=0.5", "shear.allow_dynamic=true"])
    test, mats = parse(config)  # accepted (warned after the run)
    assert test.shear.allow_dynamic


def test_print_config_and_stresses(tmp_path, capsys):
    assert _command(["shear", "--out", str(tmp_path), "--print-config", "--stresses", "50,150"]) == 0
    config = json.loads(capsys.readouterr().out)
    assert config["consolidation"]["stresses_kpa"] == [50.0, 150.0]
    assert config["box"]["diameter_m"] == 0.04  # quick: the smaller box
    assert default_config("paper")["box"]["diameter_m"] == pytest.approx(0.0618)


def test_registered_in_cli_returns_error_code(tmp_path, capsys):
    assert cli_main(["shear", "--out", str(tmp_path), "--set", "box.height_m=-1"]) == 2
    assert "box.height_m" in capsys.readouterr().err
