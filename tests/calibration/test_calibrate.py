"""CCD calibration campaigns: factor parsing, a tiny end-to-end campaign, an unreachable target."""
import csv
import json

import pytest

from soil_dem.experiments.calibrate import calibrate, parse_factors

TINY = ["repose.apparatus=cylinder", "cylinder.sector_deg=360", "particles.count=500", "particles.radii_m=[0.001]",
        "particles.mass_fractions=[1.0]", "fill.settle_hold_s=0.05", "run.max_time_s=1.0",
        "run.settle_hold_s=0.1", "soil-soil.surface_energy_j_m2=0", "soil-steel.static_friction=0.8",
        "simulation.time_step_s=2e-5"]
FACTORS = "soil-soil.static_friction=0.3:0.9,soil-soil.rolling_friction=0.2:0.6"


def test_factor_parsing_refuses_bad_input():
    assert [f.key for f in parse_factors(FACTORS)] == ["soil-soil.static_friction", "soil-soil.rolling_friction"]
    assert parse_factors("a.b=1:10:log,c.d=0:1")[0].log_scale
    for bad in ("soil-soil.restitution=0.4:0.1,x.y=0:1", "soil-soil.restitution", "a.b=0:1:sqrt,c.d=0:1",
                "a.b=0:1"):
        with pytest.raises(ValueError, match="--factors"):
            parse_factors(bad)
    with pytest.raises(ValueError, match="no such configuration key"):
        calibrate(factors="soil-soil.frictoin=0.1:0.5,soil-soil.restitution=0.1:0.5", out="/tmp/never",
                  progress=False)


@pytest.fixture(scope="module")
def tiny_campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    report = calibrate(factors=FACTORS, design="ccd", target=25.0, tolerance=2.0, replicates=1,
                       workers=2, out=out, overrides=TINY, verification_seeds=2, progress=False)
    return out, report


@pytest.mark.slow
def test_tiny_ccd_campaign_end_to_end(tiny_campaign):
    out, report = tiny_campaign
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert len([r for r in rows if r["kind"] == "design"]) == 11  # 4 factorial + 4 axial + 3 centre
    assert {"static_friction", "rolling_friction"} <= set(rows[0]) or "soil-soil.static_friction" in rows[0]
    assert report["fitted"], report["message"]
    assert report["statuses"].get("ok", 0) >= 9
    low, high = report["observed_range"]
    assert high - low > 2.0 and high > 15.0  # real heaps whose angle depends on the factors
    anova = list(csv.DictReader((out / "anova.csv").open()))
    assert [r["source"] for r in anova][:3] == ["Model", "static_friction", "rolling_friction"]
    assert (out / "coefficients.csv").exists() and (out / "report.md").exists()
    optimum = json.loads((out / "optimum.json").read_text())
    assert "message" in optimum and "reach" in optimum
    verification = list(csv.DictReader((out / "verification.csv").open()))
    assert len(verification) == 2
    assert "Calibration report" in (out / "report.md").read_text()


@pytest.mark.slow
def test_unreachable_target_is_reported_not_calibrated(tiny_campaign, tmp_path):
    out, _ = tiny_campaign
    # the same folder with another target is another campaign: refused, nothing rerun
    with pytest.raises(ValueError, match=r"holds another campaign \(it differs in: target: 25.0 -> 80.0"):
        calibrate(factors=FACTORS, design="ccd", target=80.0, tolerance=0.5, replicates=1,
                  workers=1, out=out, overrides=TINY, verification_seeds=0, progress=False)
    # the analysis of its runs against that target
    from soil_dem.experiments.calibrate import analyse_campaign, coded_design, factor_objects
    from soil_dem.experiments.campaign import RunLog
    specs = parse_factors(FACTORS)
    _, extreme, terms = coded_design("ccd", 2, 3)
    log = RunLog.open(out, [s.key for s in specs], [])
    base = json.loads((out / "campaign.json").read_text())["identity"]["configs"]["repose"]
    report = analyse_campaign(log, specs, factor_objects(specs, extreme), terms, "angle_of_repose_deg", 80.0,
                              0.5, 0.05, tmp_path, base)
    assert report["calibrated"] is False
    assert "NOT calibrated" in report["message"]
    assert "bracket" in report["message"] or "edge" in report["message"]
