"""No traceback for user error: a table of bad values across every command's options, config
keys and input files.  Each must end in a clean exit 2 naming the key, option or file (before
any simulation runs), or in a correct run."""
import re

import pytest

from soil_dem.experiments.cli import main

CHEAP = ["--quiet"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    (d / "a_file").write_text("not a folder")
    (d / "binary.toml").write_bytes(b"\x00\xff\xfe\x89PNG\r\n")
    (d / "broken.toml").write_text("[funnel\noutlet = ")
    (d / "unknown.toml").write_text("[funnel]\noutlet_diametre_m = 0.02\n")
    (d / "folder.toml").mkdir()
    (d / "table.csv").write_text("a,b,y\n0,0,1\n1,0,2\n0,1,inf\n1,1,3\n0.5,0.5,2\n0,0.5,1\n")
    (d / "huge.csv").write_text("a,b,y\n0,0,1\n1,0,1e300\n0,1,2\n1,1,3\n0.5,0.5,2\n0,0.5,1\n")
    (d / "good.csv").write_text("a,b,y\n" + "".join(f"{i % 3},{i // 3},{(i % 3) + (i // 3) + 0.1 * (i % 2)}\n"
                                                     for i in range(9)))
    (d / "density.bin").write_bytes(b"\x00\x01\x02\xff")
    return d


def _bad(files, *argv):
    return [a.replace("@", str(files) + "/") for a in argv]


CASES = [
    # ---- a virtual test's configuration (repose / funnel / density / shear / block) ----
    (("repose", "--set", "soil-soil=5"), r"soil-soil"),
    (("repose", "--set", "soil-soil.restitution=0"), r"restitution = 0.0 is outside the allowed range \(0.0, 1.0\]"),
    (("repose", "--set", "soil-soil.restitution=1.5"), r"restitution = 1.5"),
    (("repose", "--set", "soil-soil.static_friction=-0.1"), r"static_friction = -0.1"),
    (("repose", "--set", "soil-soil.rolling_friction=-1"), r"rolling_friction = -1"),
    (("repose", "--set", "soil-soil.surface_energy_j_m2=-1"), r"surface_energy_j_m2 = -1"),
    (("repose", "--set", "soil-soil.surface_energy_j_m2=1e30"), r"surface_energy_j_m2 = 1e\+30"),
    (("repose", "--set", "soil-soil.restitution=abc"), r"restitution must be a number"),
    (("repose", "--set", "soil.density_kg_m3=0"), r"materials.soil.density_kg_m3 = 0"),
    (("repose", "--set", "soil.poisson_ratio=0.7"), r"poisson_ratio = 0.7"),
    (("repose", "--set", "soil.shear_modulus_pa=-5"), r"shear_modulus_pa = -5"),
    (("repose", "--set", "simulation.time_step_s=1"), r"simulation.time_step_s = 1 s is .* the Rayleigh time step"),
    (("repose", "--set", "simulation.time_step_s=nan"), r"simulation.time_step_s = nan must be > 0"),
    (("repose", "--set", "simulation.time_step_s=-1e-5"), r"simulation.time_step_s = -1e-05 must be > 0"),
    (("repose", "--set", "simulation.gravity_m_s2=[0,0,nan]"), r"simulation.gravity_m_s2"),
    (("repose", "--set", "simulation.gravity_m_s2=[0,0]"), r"simulation.gravity_m_s2 must have 3 components"),
    (("repose", "--set", "simulation.arch=tpu"), r"simulation.arch = .tpu.: allowed cpu, gpu, cuda"),
    (("repose", "--set", "simulation.precision=f16"), r"simulation.precision = .f16.: allowed f64, f32"),
    (("repose", "--set", "simulation.rolling_model=magic"), r"simulation.rolling_model = 'magic'"),
    (("repose", "--set", "simulation.max_speed_m_s=0"), r"simulation.max_speed_m_s = 0 must be > 0"),
    (("repose", "--set", "particles.count=-1"), r"particles.count = -1 must be an integer"),
    (("repose", "--set", "particles.count=1e10"), r"particles.count = 1(e\+?10|0000000000)"),
    (("repose", "--set", "particles.count=100000000"), r"particles.count = 100000000 .* at most"),
    (("repose", "--set", "particles.radii_m=[-0.001]", "--set", "particles.mass_fractions=[1.0]"),
     r"particles.radii_m must all be > 0"),
    (("repose", "--set", "particles.radii_m=[0.001,0.002]"), r"particles.radii_m and particles.mass_fractions"),
    (("repose", "--set", "particles.mass_fractions=[0.5,0.6,0.1]"), r"particles.mass_fractions must be >= 0 and sum to 1"),
    (("repose", "--set", "particles.material=wood"), r"particles.material = 'wood': material not defined"),
    (("repose", "--set", "repose.apparatus=chute"), r"repose.apparatus = 'chute'"),
    (("funnel", "--set", "funnel.outlet_diameter_m=-1"), r"funnel.outlet_diameter_m = -1"),
    (("funnel", "--set", "funnel.material=wood"), r"funnel.material = 'wood'"),
    (("funnel", "--set", "funnel.outlet_grain_diameters=0.5"), r"funnel.outlet_grain_diameters = 0.5"),
    (("repose", "--apparatus", "cylinder", "--set", "cylinder.lift_speed_m_s=0"), r"cylinder.lift_speed_m_s = 0"),
    (("repose", "--apparatus", "cylinder", "--set", "cylinder.sector_deg=45"), r"cylinder.sector_deg = 45"),
    (("repose", "--apparatus", "cylinder", "--set", "cylinder.diameter_m=0.005"), r"cylinder.diameter_m = 0.005 m is narrower"),
    (("repose", "--set", "measurement.n_sectors=0"), r"measurement.n_sectors = 0"),
    (("repose", "--set", "measurement.n_sectors=6"), r"measurement.n_sectors = 6"),
    (("repose", "--set", "measurement.lower_fraction=0.9"), r"measurement: need 0 <= lower_fraction < upper_fraction"),
    (("repose", "--set", "run.max_time_s=-1"), r"run.max_time_s = -1"),
    (("repose", "--set", "run.settle_speed_m_s=0"), r"run.settle_speed_m_s = 0"),
    (("repose", "--set", "nosuchsection.x=1"), r"--set nosuchsection.x: no such configuration key"),
    (("repose", "--set", "funnel.nokey=1"), r"--set funnel.nokey: no such configuration key"),
    (("repose", "--set", "=5"), r"--set =5|no such configuration key"),
    (("repose", "--set", "novalue"), r"--set 'novalue': expected KEY=VALUE"),
    (("repose", "--seed", "-1"), r"--seed: -1 must be an integer in \[0, 2\^32\)"),
    (("repose", "--preset", "nosuch"), r"unknown preset 'nosuch'"),
    (("repose", "--config", "@missing.toml"), r"missing.toml"),
    (("repose", "--config", "@folder.toml"), r"folder.toml"),
    (("repose", "--config", "@binary.toml"), r"binary.toml"),
    (("repose", "--config", "@broken.toml"), r"broken.toml: invalid TOML"),
    (("repose", "--config", "@unknown.toml"), r"funnel.outlet_diametre_m: no such configuration key"),
    (("repose", "--out", "@a_file"), r"a_file is a file"),
    (("repose", "--out", "@a_file/sub"), r"lies under the file"),
    (("density", "--target-bulk-density-kg-m3", "-5"), r"inverse.target_bulk_density_kg_m3 = -5"),
    (("density", "--set", "ring.diameter_m=0"), r"ring.diameter_m = 0"),
    (("shear", "--stresses", "abc"), r"--stresses 'abc'"),
    (("shear", "--workers", "0"), r"--workers 0"),
    (("shear", "--set", "box.height_m=-1"), r"box.height_m"),
    (("block", "--set", "bonds.bond_radius_m=0"), r"bonds.bond_radius_m = 0"),
    (("block", "--set", "loading.max_strain=2"), r"loading.max_strain"),
    # ---- calibration campaigns ----
    (("calibrate", "--target", "nan"), r"--target nan"),
    (("calibrate", "--tolerance", "-1"), r"--tolerance -1"),
    (("calibrate", "--workers", "0"), r"--workers 0"),
    (("calibrate", "--workers", "-3"), r"--workers -3"),
    (("calibrate", "--factors", "soil-soil.restitution=0.4:0.1,soil-soil.static_friction=0.1:0.3"), r"--factors soil-soil.restitution: need LOW < HIGH"),
    (("calibrate", "--factors", "soil-soil.restitution=0.1:1.5,soil-soil.static_friction=0.1:0.3"), r"restitution = 1.5"),
    (("calibrate", "--factors", "soil-soil.nokey=0:1,soil-soil.static_friction=0.1:0.3"), r"soil-soil.nokey: no such configuration key"),
    (("calibrate", "--factors", "soil-soil.surface_energy_j_m2=0:1:log,soil-soil.static_friction=0.1:0.3"), r"needs LOW > 0"),
    (("calibrate", "--response", "angle_of_repos_deg"), r"response 'angle_of_repos_deg' is not known; known responses: .*angle_of_repose_deg"),
    (("calibrate", "--responses", "angle_of_repose_deg=36.6"), r"--responses: expected NAME=TARGET:TOLERANCE"),
    (("calibrate", "--responses", "angle_of_repose_deg=nan:1"), r"--responses angle_of_repose_deg target nan"),
    (("calibrate", "--strategy", "ccd", "--budget", "10"), r"--budget is an option of --strategy pipeline or bayes"),
    (("calibrate", "--reference-seeds", "1"), r"--reference-seeds 1"),
    (("calibrate", "--reference-rounds", "0"), r"--reference-rounds 0: must be an integer >= 1"),
    (("calibrate", "--confirm-seeds", "-1"), r"--confirm-seeds -1: must be an integer >= 0"),
    (("calibrate", "--strategy", "bayes", "--confirm-seeds", "5"), r"--confirm-seeds is an option of --strategy pipeline"),
    (("calibrate", "--reference-fidelity", "quick"), r"--reference-fidelity quick is the search fidelity"),
    (("calibrate", "--screen-margin", "-1"), r"--screen-margin -1"),
    (("calibrate", "--out", "@a_file"), r"a_file is a file"),
    (("calibrate", "--seed", "-2"), r"--seed: -2 must be an integer"),
    (("repose-study", "clog-map", "--seed", "x", "--out", "@s5"), r"--seed: 'x' is not an integer"),
    (("calibrate", "--set", "soil-soil.restitution=7"), r"restitution = 7"),
    (("calibrate", "--set", "nokey=1"), r"--set nokey: no such configuration key"),
    # ---- rsm ----
    (("rsm", "--table", "@missing.csv", "--factors", "a,b", "--response", "y", "--out", "@o1"), r"missing.csv"),
    (("rsm", "--table", "@table.csv", "--factors", "a,b", "--response", "y", "--out", "@o2"), r"table.csv.*(inf|finite)"),
    (("rsm", "--table", "@huge.csv", "--factors", "a,b", "--response", "y", "--out", "@o3"), r"huge.csv.*(1e\+300|large|finite)"),
    (("rsm", "--table", "@good.csv", "--factors", "a,c", "--response", "y", "--out", "@o4"), r"column.*c"),
    (("rsm", "--table", "@good.csv", "--factors", "a,b", "--response", "y", "--out", "@o5", "--bounds", "a=1:0"), r"--bounds"),
    (("rsm", "--table", "@good.csv", "--factors", "a,b", "--response", "y", "--out", "@a_file"), r"a_file is a file"),
    # ---- lab ----
    (("lab", "--density", "@missing.csv", "--out", "@o6"), r"missing.csv"),
    (("lab", "--density", "@density.bin", "--out", "@o7"), r"density.bin"),
    (("lab", "--k0", "-1", "--out", "@o8"), r"k0|K0"),
    # ---- repose-study ----
    (("repose-study", "clog-map", "--variants", "chute", "--out", "@s1"), r"apparatus variant 'chute'"),
    (("repose-study", "clog-map", "--energies", "abc", "--out", "@s2"), r"--energies 'abc'"),
    (("repose-study", "convergence", "--workers", "0", "--out", "@s3"), r"--workers 0"),
    (("repose-study", "convergence", "--seeds", "0", "--out", "@s4"), r"--seeds 0"),
]


@pytest.mark.parametrize("argv, pattern", CASES, ids=[" ".join(c[0])[:60] for c in CASES])
def test_bad_input_is_a_clean_error_naming_it(argv, pattern, files, tmp_path, capsys):
    args = _bad(files, *argv)
    if "--out" not in args:
        args += ["--out", str(tmp_path / "out")]
    code = main(args + (CHEAP if args[0] not in ("rsm", "lab", "calibrate", "repose-study") else []))
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    assert re.search(pattern, err), err


def test_there_are_enough_cases():
    assert len(CASES) >= 60


def test_print_config_needs_no_out(capsys):
    assert main(["repose", "--print-config"]) == 0
    assert '"repose"' in capsys.readouterr().out
