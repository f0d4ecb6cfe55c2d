"""The apparatus studies' plan and tables (soil-dem repose-study), without simulating."""
import csv
import math

import pytest

from soil_dem.experiments.repose_study import (
    convergence_report,
    convergence_specs,
    precision_report,
    summarise,
    variant_overrides,
)


def test_variants_name_the_apparatus_and_refuse_others():
    assert variant_overrides("cylinder:90") == {"repose.apparatus": "cylinder", "cylinder.sector_deg": 90.0}
    assert variant_overrides("cylinder")["cylinder.sector_deg"] == 360.0  # whole, whatever the fidelity
    assert variant_overrides("funnel:5")["funnel.outlet_grain_diameters"] == 5.0
    with pytest.raises(ValueError, match="cylinder:90"):
        variant_overrides("hopper")


def test_convergence_plan_uses_fewer_seeds_at_the_large_sizes():
    specs = convergence_specs(["cylinder"], [2500, 20000], {"a": 0.0, "b": 0.01}, seed=1, seeds=3,
                              large_seeds=2, large_from=20000)
    assert len(specs) == 2 * (3 + 2) and len({s.run_id for s in specs}) == len(specs)
    assert sorted(s.seed for s in specs if s.point["particles.count"] == 2500) == [1, 1, 2, 2, 3, 3]


def _row(variant, point, count, angle, status="heap"):
    return {"_variant": variant, "_point": point, "particles.count": str(count), "status": "ok",
            "test_status": status, "angle_of_repose_deg": "" if angle is None else str(angle),
            "bond_number": "0", "heap_radius_over_mean_diameter": "10", "opening_over_largest_diameter": "5",
            "wall_s": "2", "cpu_s": "1"}


def _study(folder, rows):
    folder.mkdir()
    with (folder / "runs.csv").open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return folder


def test_the_convergence_report_compares_every_size_with_the_largest(tmp_path):
    rows = ([_row("cylinder", "p", 1000, a) for a in (20.0, 22.0, 24.0)]
            + [_row("cylinder", "p", 8000, a) for a in (26.0, 28.0)] + [_row("cylinder", "p", 8000, None, "plug")])
    folder = _study(tmp_path / "study", rows)
    summary = convergence_report([folder], tmp_path / "out")
    small, large = sorted(summary, key=lambda r: r["count"])
    assert small["angle_mean_deg"] == pytest.approx(22.0) and small["angle_sd_deg"] == pytest.approx(2.0)
    assert large["n_angles"] == 2 and large["statuses"] == {"heap": 2, "plug": 1}
    assert small["vs_largest_deg"] == pytest.approx(-5.0)
    assert small["vs_largest_se_deg"] == pytest.approx(math.sqrt(4.0 / 3 + 2.0 / 2))
    text = (tmp_path / "out" / "convergence.md").read_text()
    assert "-5.00 +- 1.53" in text and (tmp_path / "out" / "convergence.png").stat().st_size > 1000
    assert summarise("convergence", rows)[0]["count"] == 1000


def test_the_precision_report_compares_f32_with_f64_against_the_seed_spread(tmp_path):
    f64 = _study(tmp_path / "f64", [_row("cylinder", "p", 2500, a) for a in (20.0, 22.0, 24.0)]
                 + [_row("cylinder", "q", 2500, a) for a in (30.0, 31.0)] + [_row("funnel:10", "p", 2500, 10.0)])
    f32 = _study(tmp_path / "f32", [_row("cylinder", "p", 2500, a) for a in (23.0, 25.0, 27.0)]
                 + [_row("cylinder", "q", 2500, a) for a in (30.0, 31.0, 32.0)])
    rows = {r["point"]: r for r in precision_report([f64], [f32], tmp_path / "out")}
    assert set(rows) == {"p", "q"}  # only the groups run in both
    p, q = rows["p"], rows["q"]
    assert p["diff_deg"] == pytest.approx(3.0) and p["spread_deg"] == pytest.approx(2.0) and not p["within_spread"]
    assert p["diff_se_deg"] == pytest.approx(math.sqrt(4.0 / 3 + 4.0 / 3))
    # sds 0.71 (n 2) and 1.0 (n 3) pooled with 1 and 2 degrees of freedom
    assert q["spread_deg"] == pytest.approx(math.sqrt((0.5 + 2 * 1.0) / 3)) and q["within_spread"]
    text = (tmp_path / "out" / "precision.md").read_text()
    assert "| cylinder | p | 2,500 | 22.00 +- 2.00 (3) | 25.00 +- 2.00 (3) | +3.00 +- 1.63 | 2.00 | no |" in text
