"""Tests of ``soil-dem lab``: the paper's lab formulas, the CSV readers and the command."""
from __future__ import annotations

import argparse
import json
import math
import tomllib

import numpy as np
import pytest

from soil_dem.experiments import lab
from soil_dem.experiments.lab import (
    LabDataError,
    classify_texture_international,
    fit_mohr_coulomb,
    initial_shear_modulus_pa,
    k0_jaky,
    lump_sieve_classes,
    mass_percentages,
    poisson_from_k0,
    proving_ring_stress_kpa,
    reduce_lab,
    ring_cutter_density,
    shear_displacement_mm,
)

# Table 1 of the paper: vertical stress [kPa] and maximum proving-ring reading [0.01 mm]
SIGMA = [100.0, 200.0, 300.0, 400.0]
READING = [33.0, 48.5, 68.5, 91.5]
# Table 2: clay, silt, sand [%] for the sampling areas A-E
TABLE2 = {"A": (12.7, 30.6, 56.7), "B": (11.8, 32.1, 56.1), "C": (13.6, 29.5, 56.9),
          "D": (12.2, 31.9, 55.9), "E": (13.1, 29.8, 57.1)}


def _parser():
    ap = argparse.ArgumentParser(prog="soil-dem")
    sub = ap.add_subparsers(dest="command", required=True)
    lab.add_command(sub)
    return ap


def _run(argv):
    args = _parser().parse_args(["lab", *argv])
    return args.func(args)


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return str(path)


# ------------------------------------------------------------------------------ formulas

def test_ring_cutter_density_eq1_corrected():
    # first illustrative sample: m1 = 265.89 g, m2 = 102.76 g, V = 100 cm^3 -> 1.6313 g/cm^3
    assert ring_cutter_density(0.26589, 0.10276, 100e-6) == pytest.approx(1631.3)
    # the paper's final value corresponds to 162.25 g of soil in the 100 cm^3 ring
    assert ring_cutter_density(0.26225, 0.1, 1e-4) == pytest.approx(1622.5)
    with pytest.raises(ValueError):
        ring_cutter_density(0.1, 0.2, 1e-4)


def test_proving_ring_and_displacement_eq2():
    tau = proving_ring_stress_kpa(READING)
    # hand: 1.506 x 33 = 49.698, x 48.5 = 73.041, x 68.5 = 103.161, x 91.5 = 137.799
    assert tau == pytest.approx([49.698, 73.041, 103.161, 137.799])
    # Table 1's printed strengths, to their printed digits
    assert tau == pytest.approx([49.698, 73.04, 103.16, 137.80], abs=1.5e-3)
    # dL = t v: 300 s at 0.08 mm/min = 0.4 mm
    assert shear_displacement_mm(300.0, 0.08) == pytest.approx(0.4)


def test_mohr_coulomb_fit_of_table1():
    tau = proving_ring_stress_kpa(READING)
    fit = fit_mohr_coulomb(SIGMA, tau)
    # hand least squares: mean sigma 250, mean tau 363.699/4 = 90.92475,
    # Sxx = 50000, Sxy = 150 x 88.101 + 50 x 30.12 = 14721.15
    slope = 14721.15 / 50000.0
    assert fit.tan_phi == pytest.approx(slope)
    assert fit.cohesion_kpa == pytest.approx(90.92475 - 250.0 * slope)          # 17.319 kPa
    assert fit.friction_angle_deg == pytest.approx(math.degrees(math.atan(slope)))  # 16.41 deg
    assert fit.friction_angle_deg == pytest.approx(16.4, abs=0.05)
    assert fit.r2 == pytest.approx(0.99264, abs=1e-5)
    # tau = c + sigma tan(phi) passes within a few kPa of each of the four points
    for s, t in zip(SIGMA, tau):
        assert abs(fit.cohesion_kpa + s * fit.tan_phi - t) < 3.5
    assert fit.cohesion_stderr_kpa > 0 and fit.friction_angle_stderr_deg > 0


def test_mohr_coulomb_needs_two_stresses():
    with pytest.raises(ValueError, match="two distinct"):
        fit_mohr_coulomb([100.0, 100.0], [50.0, 52.0])
    two = fit_mohr_coulomb([100.0, 300.0], [50.0, 110.0])
    assert two.cohesion_kpa == pytest.approx(20.0) and two.r2 == 1.0
    assert two.cohesion_stderr_kpa is None


def test_shear_modulus_from_initial_slope_eq3():
    # tau = 500 kPa per mm up to 50 kPa, then flat: G = 500e3 Pa/mm x h(20 mm) = 1e7 Pa
    d = np.linspace(0.0, 0.3, 31)
    tau = np.minimum(500.0 * d, 50.0)
    res = initial_shear_modulus_pa(d, tau, specimen_height_m=0.02)
    assert res["shear_modulus_pa"] == pytest.approx(1.0e7)
    assert res["peak_shear_stress_kpa"] == pytest.approx(50.0)
    # a taller specimen gives proportionally larger strain-based modulus
    assert initial_shear_modulus_pa(d, tau, 0.04)["shear_modulus_pa"] == pytest.approx(2.0e7)


def test_sieve_mass_percentages_eq4_and_lumping():
    assert mass_percentages([100.0, 250.0, 150.0]) == pytest.approx([20.0, 50.0, 30.0])
    # fine -> coarse: pan, 0.5-1, 1-2, > 2 mm onto radii 1.0 / 1.5 / 2.0 mm
    out = lump_sieve_classes([10.0, 17.0, 48.0, 25.0], [1e-3, 1.5e-3, 2e-3])
    assert out["radii_m"] == [1e-3, 1.5e-3, 2e-3]
    assert out["mass_fractions"] == pytest.approx([0.27, 0.48, 0.25])
    with pytest.raises(ValueError):
        lump_sieve_classes([50.0, 50.0], [1e-3, 1.5e-3, 2e-3])


def test_poisson_from_k0_eq7_and_jaky():
    assert poisson_from_k0(0.43) == pytest.approx(0.43 / 1.43)
    assert round(poisson_from_k0(0.43), 2) == 0.30
    assert k0_jaky(30.0) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        poisson_from_k0(-0.1)


def test_texture_of_table2_is_sandy_loam():
    for area, (clay, silt, sand) in TABLE2.items():
        assert classify_texture_international(clay, silt, sand) == "sandy loam", area
    mean = np.mean(list(TABLE2.values()), axis=0)
    assert classify_texture_international(*mean) == "sandy loam"


@pytest.mark.parametrize("clay, silt, sand, expected", [
    (5, 5, 90, "sand and loamy sand"),
    (10, 25, 65, "sandy loam"),
    (10, 40, 50, "loam"),
    (10, 60, 30, "silt loam"),
    (20, 10, 70, "sandy clay loam"),
    (20, 35, 45, "clay loam"),
    (20, 60, 20, "silty clay loam"),
    (30, 10, 60, "sandy clay"),
    (35, 30, 35, "loamy clay"),
    (30, 55, 15, "silty clay"),
    (50, 25, 25, "clay"),
    (70, 15, 15, "heavy clay"),
    (15, 30, 55, "sandy clay loam"),    # on the lines: lower bounds inclusive
    (14.9, 40, 45.1, "loam"),
])
def test_international_texture_classes(clay, silt, sand, expected):
    assert classify_texture_international(clay, silt, sand) == expected


def test_texture_refuses_bad_sum():
    with pytest.raises(ValueError, match="not 100"):
        classify_texture_international(10, 10, 10)


# ------------------------------------------------------------------------ command / outputs

def test_lab_command_reduces_shipped_data(tmp_path, capsys):
    out = tmp_path / "out"
    assert _run(["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "friction angle" in printed and "sandy loam" in printed

    s = json.loads((out / "summary.json").read_text())
    for key in ("density_kg_m3", "cohesion_kpa", "friction_angle_deg", "shear_modulus_pa",
                "poisson_ratio", "texture_class", "particle_distribution", "sources"):
        assert key in s
    assert s["density_kg_m3"] == pytest.approx(1622.5, abs=0.05)   # illustrative, built to match
    assert s["cohesion_kpa"] == pytest.approx(17.319, abs=1e-3)
    assert s["friction_angle_deg"] == pytest.approx(16.406, abs=1e-3)
    assert s["poisson_ratio"] == pytest.approx(0.3007, abs=1e-4)
    assert s["k0_jaky"] == pytest.approx(1 - math.sin(math.radians(s["friction_angle_deg"])))
    assert s["texture_class"] == "sandy loam"
    assert set(s["texture_classes_by_area"].values()) == {"sandy loam"}
    assert 1e6 < s["shear_modulus_pa"] < 1e8
    assert s["particle_distribution"]["radii_m"] == pytest.approx([1e-3, 1.5e-3, 2e-3])
    assert s["particle_distribution"]["mass_fractions"] == pytest.approx([0.27, 0.484, 0.246])
    src = s["sources"]
    assert src["direct_shear"]["kind"] == "paper" and src["texture"]["kind"] == "paper"
    for k in ("density", "shear_curves", "sieve"):
        assert src[k]["kind"] == "illustrative"
    # the illustrative curves peak at Table 1's strengths
    for row in s["shear_curves"]["peak_vs_strength_table"]:
        assert row["difference_kpa"] == pytest.approx(0.0, abs=1e-9)

    text = (out / "material.toml").read_text()
    mat = tomllib.loads(text)["materials"]["soil"]
    allowed = {"density_kg_m3", "poisson_ratio", "shear_modulus_pa", "youngs_modulus_pa",
               "measured_shear_modulus_pa", "description"}
    assert set(mat) <= allowed
    assert ("shear_modulus_pa" in mat) != ("youngs_modulus_pa" in mat)
    assert mat["density_kg_m3"] == pytest.approx(1622.5)
    assert mat["poisson_ratio"] == pytest.approx(0.3007, abs=1e-4)
    assert mat["shear_modulus_pa"] == pytest.approx(s["shear_modulus_pa"], rel=1e-5)
    assert (out / "shear_curves_reduced.csv").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]   # no temp files left
    try:
        from soil_dem.materials import Material
    except Exception:  # pragma: no cover - the simulator package may be mid-edit
        return
    Material(name="soil", **mat)


def test_lab_command_user_files_only(tmp_path):
    shear = _write(tmp_path / "shear.csv",
                   "vertical_stress_kpa,shear_strength_kpa\n50,40\n150,70\n250,100\n")
    tex = _write(tmp_path / "tex.csv", "area,clay_pct,silt_pct,sand_pct\nX,30,55,15\n")
    sieve = _write(tmp_path / "sieve.csv",
                   "aperture_mm,retained_mass_g\n2,20\n1,50\n0.5,20\n0,10\n")
    out = tmp_path / "o"
    assert _run(["--shear", shear, "--texture", tex, "--sieve", sieve, "--no-examples",
                 "--k0", "0.5", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["cohesion_kpa"] == pytest.approx(25.0)
    assert s["friction_angle_deg"] == pytest.approx(math.degrees(math.atan(0.3)))
    assert s["texture_class"] == "silty clay"
    assert s["poisson_ratio"] == pytest.approx(1 / 3)
    assert s["density_kg_m3"] is None and s["shear_modulus_pa"] is None
    assert s["sources"]["direct_shear"]["kind"] == "user"
    # sieve given -> distribution lumped from it: pan + 0.5-1 -> 1 mm, 1-2 -> 1.5, > 2 -> 2 mm
    assert s["particle_distribution"]["mass_fractions"] == pytest.approx([0.3, 0.5, 0.2])
    assert not (out / "material.toml").exists()


def test_sim_shear_modulus_keeps_measured(tmp_path):
    out = tmp_path / "o"
    assert _run(["--sim-shear-modulus-pa", "3.76e7", "--material-name", "saline",
                 "--out", str(out)]) == 0
    mat = tomllib.loads((out / "material.toml").read_text())["materials"]["saline"]
    assert mat["shear_modulus_pa"] == pytest.approx(3.76e7)
    assert 1e6 < mat["measured_shear_modulus_pa"] < 1e8


def test_help_epilog_documents_units(capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["lab", "--help"])
    text = capsys.readouterr().out
    for word in ("m1_g", "volume_cm3", "ring_reading_0p01mm", "aperture_mm", "clay_pct"):
        assert word in text


# ------------------------------------------------------------------------ bad input refused

DENSITY_HEADER = "area,layer_cm,m1_g,m2_g\n"


@pytest.mark.parametrize("kind, text, pattern", [
    ("density", DENSITY_HEADER + "A,0-5,262.2,100\nA,0-5,-262.2,100\n",
     r"row 2 \(line 3\): negative mass m1"),
    ("density", "# comment\n" + DENSITY_HEADER + "A,0-5,262.2,100\nB,0-5,90.0,100\n",
     r"row 2 \(line 4\): m1 \(ring \+ soil\) = 90 must exceed m2"),
    ("density", DENSITY_HEADER + "A,0-5,abc,100\n", r"row 1 \(line 2\).*'abc' is not a number"),
    ("density", "area,layer_cm,m1_g\nA,0-5,262\n", r"missing column for m2"),
    ("density", DENSITY_HEADER + "A,0-5,262\n", r"row 1 \(line 2\): mass m2 \(m2_g\) is empty"),
    ("shear", "vertical_stress_kpa,ring_reading_0p01mm\n100,33\n100,34\n", r"two distinct"),
    ("shear", "vertical_stress_kpa,ring_reading_0p01mm,shear_strength_kpa\n100,33,49.7\n"
              "200,48.5,80\n", r"row 2 \(line 3\): shear_strength_kpa = 80 kPa disagrees"),
    ("shear", "stress,ring_reading_0p01mm\n100,33\n", r"missing column 'vertical_stress_kpa'"),
    ("sieve", "sample,aperture_mm,retained_mass_g\nA,2,10\nA,0.5,20\nA,1,30\nA,0,5\n",
     r"row 3 \(line 4\): sieve data not monotone"),
    ("sieve", "aperture_mm,retained_mass_g\n2,10\n1,-3\n", r"row 2 \(line 3\): negative"),
    ("texture", "area,clay_pct,silt_pct,sand_pct\nA,12,30,50\n", r"row 1 \(line 2\).*not 100"),
    ("shear_curves", "vertical_stress_kpa,time_s,ring_reading_0p01mm\n100,0,0\n100,10,5\n"
                     "100,5,8\n", r"row 3 \(line 4\): time_s = 5 does not increase"),
])
def test_bad_rows_are_refused(tmp_path, kind, text, pattern):
    path = _write(tmp_path / f"{kind}.csv", text)
    with pytest.raises(LabDataError, match=pattern) as info:
        reduce_lab(**{kind: path}, use_examples=False)
    assert str(path) in str(info.value)


def test_bad_file_via_command_raises_value_error(tmp_path):
    path = _write(tmp_path / "d.csv", DENSITY_HEADER + "A,0-5,50,100\n")
    with pytest.raises(ValueError, match="row 1"):
        _run(["--density", path, "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()        # nothing written on refusal


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        reduce_lab(density=str(tmp_path / "nope.csv"))
