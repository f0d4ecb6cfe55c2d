"""``soil-dem rsm`` on the shipped Table 4, and the atomic writers it uses."""
from __future__ import annotations

import argparse
import csv
import importlib.resources
import json

import numpy as np
import pytest

from soil_dem.experiments import rsm_command
from soil_dem.io_utils import atomic_write_json, atomic_write_text

FACTORS = "restitution,static_friction,rolling_friction,surface_energy"


@pytest.fixture()
def table4(tmp_path):
    source = importlib.resources.files("soil_dem") / "data" / "paper_table4_ccd_runs.csv"
    path = tmp_path / "table4.csv"
    path.write_text(source.read_text(encoding="utf-8"), encoding="utf-8")
    return path


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="soil-dem")
    subparsers = parser.add_subparsers(dest="command", required=True)
    rsm_command.add_command(subparsers)
    args = parser.parse_args(argv)
    return args.func(args)


def read_csv(path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as stream:
        return list(csv.DictReader(stream))


def base_args(table, out) -> list[str]:
    return ["rsm", "--table", str(table), "--factors", FACTORS, "--response", "response", "--out", str(out)]


def test_rsm_reproduces_table5_and_writes_all_outputs(table4, tmp_path, capsys):
    out = tmp_path / "out"
    assert run(base_args(table4, out)) == 0
    printed = capsys.readouterr().out
    assert "Lack of fit" in printed and "static_friction^2" in printed

    anova = read_csv(out / "anova.csv")
    assert list(anova[0]) == ["source", "sum_of_squares", "df", "mean_square", "F", "p"]
    rows = {r["source"]: r for r in anova}
    assert float(rows["Model"]["sum_of_squares"]) == pytest.approx(1.2438, abs=5e-5)
    assert float(rows["static_friction"]["F"]) == pytest.approx(153.69, abs=5e-3)
    assert float(rows["Lack of fit"]["p"]) == pytest.approx(0.1373, abs=5e-5)
    assert rows["Residual"]["F"] == "" and rows["Cor total"]["df"] == "26"

    coefficients = {r["term"]: r for r in read_csv(out / "coefficients.csv")}
    assert float(coefficients["Intercept"]["real"]) == pytest.approx(1.70, abs=0.01)
    assert float(coefficients["static_friction:rolling_friction"]["real"]) == pytest.approx(-28.5, abs=0.01)
    assert float(coefficients["Intercept"]["coded"]) == pytest.approx(2.6367, abs=1e-4)

    summary = json.loads((out / "summary.json").read_text())
    coding = {c["name"]: (c["centre"], c["step"]) for c in summary["coding"]}
    expected = {"restitution": (0.26, 0.07), "static_friction": (0.15, 0.05),
                "rolling_friction": (0.20, 0.05), "surface_energy": (9.0, 3.0)}
    for name, (centre, step) in expected.items():
        assert coding[name] == pytest.approx((centre, step))
    assert summary["statistics"]["r_squared"] == pytest.approx(1.24380 / 1.25983, abs=1e-3)
    assert summary["equation_real"].startswith("response = +1.70")
    assert not (out / "optimum.json").exists()
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporary files
    assert all(p.stat().st_mode & 0o044 == 0o044 for p in out.iterdir())  # readable by others


def test_explicit_coding_gives_the_same_fit(table4, tmp_path):
    inferred, given = tmp_path / "inferred", tmp_path / "given"
    assert run(base_args(table4, inferred)) == 0
    coding = ["--coding", "restitution=0.26:0.07", "--coding", "static_friction=0.15:0.05",
              "--coding", "rolling_friction=0.2:0.05", "--coding", "surface_energy=9:3"]
    assert run(base_args(table4, given) + coding) == 0
    a = read_csv(inferred / "coefficients.csv")
    b = read_csv(given / "coefficients.csv")
    assert [r["term"] for r in a] == [r["term"] for r in b]
    assert np.allclose([float(r["coded"]) for r in a], [float(r["coded"]) for r in b])
    sources = {c["name"]: c["source"] for c in json.loads((given / "summary.json").read_text())["coding"]}
    assert set(sources.values()) == {"given"}


def test_elimination_and_target(table4, tmp_path):
    out = tmp_path / "reduced"
    assert run(base_args(table4, out) + ["--eliminate", "--alpha", "0.05", "--target", "2.3"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    sources = {r["source"] for r in read_csv(out / "anova.csv")}
    assert summary["eliminated"] and not sources & set(summary["eliminated"])
    optimum = json.loads((out / "optimum.json").read_text())
    assert optimum["optimum"]["response"] == pytest.approx(2.3, abs=1e-6)
    assert optimum["ridge"]["n_hits"] > 0
    assert optimum["reach"]["reachable"] is True
    for name, (low, high) in optimum["bounds"].items():
        assert low <= optimum["optimum"]["x"][name] <= high


def test_bad_inputs_raise_value_errors(table4, tmp_path):
    with pytest.raises(ValueError, match="missing columns"):
        run(["rsm", "--table", str(table4), "--factors", "restitution,nope", "--response", "response",
             "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="COL=NUMBER:NUMBER"):
        run(base_args(table4, tmp_path / "y") + ["--coding", "restitution=0.26"])
    with pytest.raises(FileNotFoundError):
        run(base_args(tmp_path / "absent.csv", tmp_path / "z"))


def test_atomic_writers_replace_whole_files_and_accept_numpy(tmp_path):
    path = tmp_path / "deep" / "result.json"
    atomic_write_json(path, {"value": np.float64(1.5), "n": np.int64(3), "flag": np.bool_(True),
                             "array": np.arange(3)})
    assert json.loads(path.read_text()) == {"value": 1.5, "n": 3, "flag": True, "array": [0, 1, 2]}
    assert path.read_text().startswith("{\n  ")  # indent=2
    atomic_write_text(path, "replaced\n")
    assert path.read_text() == "replaced\n"
    with pytest.raises(TypeError):
        atomic_write_json(path, {"bad": object()})
    assert path.read_text() == "replaced\n"  # a failed write leaves the old file intact
    assert sorted(p.name for p in path.parent.iterdir()) == ["result.json"]
