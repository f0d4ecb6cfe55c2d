"""Smoke test of ``soil-dem bench`` (soil_dem.bench, soil_dem.experiments.bench_command): tiny runs
through the command, checking the JSON it writes.  Not a timing test: only the sanity of
the figures (positive throughput, contacts, memory per grain)."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from soil_dem.bench import column_packing, default_column_width, default_steps, heap_state, read_init_csv
from soil_dem.experiments.bench_command import add_command

pytest.importorskip("taichi")


def _parse(argv):
    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["bench", *argv])


def _check_run(run, n, steps):
    assert run["particles"] == n and run["steps"] == steps
    assert run["particle_steps_per_s"] > 0 and run["wall_s"] > 0
    assert run["contacts_after"]["contacts"] == run["contacts_after"]["pairs"] + run["contacts_after"]["floor"]
    assert run["rebuilds"] >= 0 and run["lost"] == 0
    assert run["bytes_per_grain"]["engine_arrays"] > 100
    assert run["driver"] in ("serial", "parallel")


def test_bench_side_by_side_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = _parse(["--states", "heap,column", "--particles", "300", "--threads", "1,2",
                   "--steps", "30", "--json", str(out), "--quiet"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "1 thread" in printed and "2 threads" in printed and "speed-up" in printed
    assert not printed.lstrip().startswith("{")  # the JSON goes to the file only
    result = json.loads(out.read_text())
    runs = result["runs"]
    assert [(r["state"], r["threads"]) for r in runs] == [("heap", 1), ("heap", 2), ("column", 1),
                                                          ("column", 2)]
    for run in runs:
        _check_run(run, 300, 30)
    heap = runs[0]
    assert heap["contacts_after"]["contacts_per_grain"] > 2  # the formed heap is in contact
    assert result["reference"]["particle_steps_per_s_1_core"] == 3.7e6


def test_bench_init_csv(tmp_path, capsys):
    rng = np.random.default_rng(0)
    g = np.arange(5) * 0.005
    x, y, z = (a.ravel() for a in np.meshgrid(g, g, [0.0021, 0.0062], indexing="ij"))
    radius = rng.choice([1e-3, 1.5e-3, 2e-3], x.size)
    csv = tmp_path / "state.csv"
    lines = ["id,x,y,z,radius_m,extra"] + [
        f"{k},{a},{b},{c},{r},foo" for k, (a, b, c, r) in enumerate(zip(x, y, z, radius))]
    csv.write_text("\n".join(lines) + "\n")
    pos, rad = read_init_csv(csv)
    assert pos.shape == (50, 3) and np.allclose(rad, radius)
    out = tmp_path / "b.json"
    args = _parse(["--init", str(csv), "--threads", "1", "--steps", "20", "--no-jkr",
                   "--driver", "parallel", "--json", str(out), "--quiet"])
    assert args.func(args) == 0
    run, = json.loads(out.read_text())["runs"]
    assert run["state"] == str(csv) and run["driver"] == "parallel" and not run["jkr"]
    _check_run(run, 50, 20)


def test_init_csv_errors(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,radius_m\n0,0,0.001\n")
    with pytest.raises(ValueError, match="missing column"):
        read_init_csv(bad)
    below = tmp_path / "below.csv"
    below.write_text("x,y,z,radius_m\n0,0,-0.001,0.001\n")
    with pytest.raises(ValueError, match="below the floor"):
        read_init_csv(below)
    with pytest.raises(FileNotFoundError):
        read_init_csv(tmp_path / "missing.csv")
    args = _parse(["--init", str(tmp_path / "missing.csv"), "--quiet"])
    with pytest.raises(FileNotFoundError, match="missing.csv"):
        args.func(args)
    with pytest.raises(ValueError, match="'pile' is not one of heap, column"):
        args = _parse(["--states", "pile", "--quiet"])
        args.func(args)


def test_column_packing_has_no_overlap():
    from scipy.spatial import cKDTree
    x, r = column_packing(2000, default_column_width(2000), seed=3)
    assert x.shape == (2000, 3) and np.all(x[:, 2] - r >= -1e-12)  # none below the floor
    pairs = cKDTree(x).query_pairs(2 * r.max(), output_type="ndarray")
    gap = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1) - r[pairs[:, 0]] - r[pairs[:, 1]]
    assert gap.min() >= -1e-12
    assert np.abs(x[:, :2]).max() <= 0.5 * default_column_width(2000) + 1e-3


def test_heap_state_tiles_and_cores():
    x, r = heap_state(5000)
    assert len(x) == 5000 and np.all(x[:, 2] > 0)
    big, big_r = heap_state(12_000)  # three copies, side by side, never touching
    assert len(big) == 15_000 and np.array_equal(big_r[:5000], r)
    copies = big.reshape(3, 5000, 3)
    assert np.allclose(copies[1] - copies[0], copies[1][0] - copies[0][0])
    assert np.linalg.norm(copies[1][0] - copies[0][0]) > 0.09
    core, core_r = heap_state(300)
    assert len(core) == 300 and np.isin(core_r, r).all()


def test_defaults():
    assert default_steps(5000) == (20000, 0)
    assert default_steps(50_000) == (2000, 200)
    assert default_steps(1_000_000)[0] == 100
    assert default_column_width(5000) == pytest.approx(0.1)
    assert default_column_width(500_000) == pytest.approx(1.0)
