"""The main job's pipeline (screen, search, reference correction and verification) on the
synthetic funnel, whose quick fidelity reads low by a known offset and which stands as a plug
in a cohesive corner: it recovers the known answer, says when the target is out of reach, and
resumes after a kill without redoing or losing runs."""
import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from soil_dem.experiments.campaign import RunLog, worker_threads
from soil_dem.experiments.pipeline import CORRECTION_BUDGET, SEARCH_BUDGET, calibrate_pipeline, material_file
from soil_dem.experiments.synthetic import SYNTHETIC_BOX, synthetic_angle

FACTORS = ("synthetic.restitution=0.12:0.40,synthetic.static_friction=0.05:0.25,"
           "synthetic.rolling_friction=0.10:0.30,synthetic.surface_energy_j_m2=1e-3:0.3:log")
OFFSET = 2.5


def _run(out, seed, target=36.6, extra=(), workers=1, **kwargs):
    return calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=target,
                              tolerance=0.5, out=out, seed=seed, workers=workers, progress=False,
                              overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}", *extra],
                              **kwargs)


def _truth(point: dict) -> float:
    """The noise-free reference-fidelity response at a point."""
    names = list(SYNTHETIC_BOX)
    x = np.array([point[f"synthetic.{n}"] for n in names])
    lo, hi = np.array([SYNTHETIC_BOX[n][0] for n in names]), np.array([SYNTHETIC_BOX[n][1] for n in names])
    return float(synthetic_angle((x - lo) / (hi - lo))[0])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_pipeline_recovers_the_reference_answer_despite_the_quick_offset(tmp_path, seed):
    report = _run(tmp_path, seed)
    assert report["calibrated"], report["message"]
    final = report["verification"]
    assert abs(final["reference"]["responses"]["synthetic_angle_deg"]["mean"] - 36.6) <= 0.5
    assert abs(_truth(final["point"]) - 36.6) < 1.0  # the true reference response there
    # the verification's resolution: the mean's standard error, and a note when it exceeds the tolerance
    verified = final["reference"]["responses"]["synthetic_angle_deg"]
    assert verified["se"] == pytest.approx(verified["sd"] / np.sqrt(verified["valid"]))
    assert ("resolution_note" in report) == (verified["se"] > 0.5)
    if "resolution_note" in report:  # the sentence ends saying what would help
        assert report["resolution_note"].endswith("or a larger heap would narrow it")
    # the measured offset is the synthetic quick fidelity's (2.5 deg, +-10 % over the box)
    offset = report["rounds"][0]["offset"]["synthetic_angle_deg"]
    assert 1.0 < offset["mean"] < 4.0 and offset["se"] < 1.0
    sims = report["simulations"]
    assert sims["total"] <= 40 and sims["reference"] <= 6
    for name in ("report.md", "optimum.json", "screen.png", "consistent_set.png"):
        assert (tmp_path / name).exists()
    assert report["consistent_set"]["n_hits"] > 0
    assert set(report["factor_effects"]) == {"synthetic_restitution", "synthetic_static_friction",
                                             "synthetic_rolling_friction", "synthetic_surface_energy_j_m2"}


@pytest.mark.slow
def test_screen_stops_when_the_target_is_out_of_reach(tmp_path):
    report = _run(tmp_path, 1, target=60.0)
    assert not report["calibrated"]
    assert "target out of reach" in report["message"]
    lo, hi = report["screen"]["reachable"]
    assert 15 < lo < hi < 50 and f"{report['screen']['observed'][1]:.2f}" in report["message"]
    assert report["simulations"]["total"] == report["screen"]["runs"] == 10  # nothing beyond the screen
    assert not (tmp_path / "search").exists()
    assert "target out of reach" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_pipeline_resumes_after_a_kill_without_redoing_or_losing_runs(tmp_path):
    out = tmp_path / "c"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parents[2])!r})
        from soil_dem.experiments.pipeline import calibrate_pipeline
        calibrate_pipeline(preset="synthetic", factors={FACTORS!r}, response="synthetic_angle_deg", target=36.6,
                           tolerance=0.5, out={str(out)!r}, seed=4, workers=2, progress=False,
                           overrides=["synthetic.plug=true", "synthetic.quick_offset_deg={OFFSET}",
                                      "synthetic.run_time_s=0.4"])
    """)
    first = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:  # kill it in the middle of the search
        search = out / "search" / "runs.jsonl"
        if search.exists() and len(search.read_text().splitlines()) >= 3:
            break
        time.sleep(0.1)
    first.send_signal(signal.SIGKILL)
    first.wait()
    before = {p: RunLog.open(p.parent, [], []).records for p in out.rglob("runs.jsonl")}
    assert sum(len(r) for r in before.values()) >= 13
    report = _run(out, 4, extra=("synthetic.run_time_s=0.4",), workers=2)  # the same command again
    for path, records in before.items():  # nothing finished was redone or lost
        after = RunLog.open(path.parent, [], []).records
        assert after[:len(records)] == records
        ids = [r["run_id"] for r in after]
        assert len(ids) == len(set(ids))
    assert report["rounds"] and report["simulations"]["reference"] >= 3  # it went on to the end
    # 3 reference seeds on 2 workers: two side by side, then the third alone on all the cores
    reference = {r["run_id"]: r for r in RunLog.open(out, [], []).rows if r["kind"] == "reference"}
    assert [int(reference[f"ref0s{j}"]["threads"]) for j in range(3)] == [worker_threads(2)] * 2 + [worker_threads(1)]
    assert "none (synthetic) driver, " in (out / "report.md").read_text()
    # the round's values are listed in seed order, whichever run finished first
    values = report["rounds"][0]["reference"]["responses"]["synthetic_angle_deg"]["values"]
    assert values == [float(reference[f"ref0s{j}"]["synthetic_angle_deg"]) for j in range(3)]
    assert (out / "report.md").exists()


def test_default_budgets_count_simulations_of_every_test_a_point_runs(tmp_path):
    # two responses from two virtual tests: each search point costs two simulations, so the default
    # budgets double (a verification round alone is 3 seeds x 2 tests = 6 simulations)
    report = calibrate_pipeline(preset="synthetic", factors=FACTORS, responses="synthetic_angle_deg=80:0.5,"
                                "synthetic_density_kg_m3=1600:20", out=tmp_path, seed=1, workers=1, progress=False,
                                overrides=["synthetic.plug=true"])
    assert "target out of reach" in report["message"]  # 80 deg: the screen stops, nothing more is run
    identity = json.loads((tmp_path / "campaign.json").read_text())["identity"]
    assert (identity["search_budget"], identity["correction_budget"]) == (2 * SEARCH_BUDGET, 2 * CORRECTION_BUDGET)
    assert report["simulations"]["total"] == 2 * report["screen"]["runs"]


def test_an_unverified_best_point_is_not_written_as_the_calibrated_soil():
    assert material_file({"calibrated": True}) == "calibrated.toml"
    assert material_file({"calibrated": False}) == "best-unverified.toml"


def _secant_job():
    from soil_dem.experiments.bayes import ResponseTarget
    from soil_dem.experiments.calibrate import parse_factors
    from soil_dem.experiments.pipeline import DEFAULT_FACTORS, _Job
    from soil_dem.stats import Box
    specs = parse_factors(DEFAULT_FACTORS)
    box = Box.from_bounds([(s.low, s.high) for s in specs], [s.name for s in specs], [s.log_scale for s in specs])
    return _Job(specs, [ResponseTarget("angle_of_repose_deg", 36.6, 0.45)], {}, {}, box, 1, 1, None, False,
                Path("."), []), {s.key: (s.low, s.high) for s in specs}


def _round(index, point, mean):
    return {"round": index, "point": point, "reference": {"responses": {"angle_of_repose_deg": {"mean": mean}}}}


# the main job's two reference rounds at 2c53435 (studies/main-job): 32.09 and 38.47 deg
P1 = {"soil-soil.restitution": 0.3415, "soil-soil.static_friction": 0.07241, "soil-soil.rolling_friction": 0.2483,
      "soil-soil.surface_energy_j_m2": 0.06701}
P2 = {"soil-soil.restitution": 0.3224, "soil-soil.static_friction": 0.07659, "soil-soil.rolling_friction": 0.2480,
      "soil-soil.surface_energy_j_m2": 0.08875}


def test_secant_step_interpolates_between_rounds_that_bracket_the_target():
    from soil_dem.experiments.pipeline import secant_step
    job, box = _secant_job()
    point, how = secant_step(job, [_round(0, P1, 32.09), _round(1, P2, 38.47)], box)
    w = (36.6 - 32.09) / (38.47 - 32.09)
    assert how == f"interpolated between rounds 1 and 2 (w = {w:.3f})"
    for key in ("soil-soil.restitution", "soil-soil.static_friction", "soil-soil.rolling_friction"):
        assert point[key] == pytest.approx(P1[key] + w * (P2[key] - P1[key]), rel=1e-9)
    # the surface energy is a log factor: the step is taken on its log axis
    g1, g2 = P1["soil-soil.surface_energy_j_m2"], P2["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(g1 * (g2 / g1) ** w, rel=1e-9)
    # regula falsi: of three rounds, the closest on each side of the target
    far = dict(P1, **{"soil-soil.surface_energy_j_m2": 0.01})
    _, how3 = secant_step(job, [_round(0, far, 20.0), _round(1, P2, 38.47), _round(2, P1, 32.09)], box)
    assert how3.startswith("interpolated between rounds 3 and 2")


def test_secant_step_extrapolates_a_bounded_step_inside_the_search_box_and_needs_a_slope():
    from soil_dem.experiments.pipeline import SECANT_EXTRAPOLATION, secant_step
    job, box = _secant_job()
    # both below the target: the secant step goes beyond the closer round, at most SECANT_EXTRAPOLATION further
    point, how = secant_step(job, [_round(0, P1, 30.0), _round(1, P2, 30.5)], box)
    assert how == f"extrapolated between rounds 2 and 1 (w = {-SECANT_EXTRAPOLATION:.3f})"
    assert point["soil-soil.restitution"] == pytest.approx(P2["soil-soil.restitution"] + SECANT_EXTRAPOLATION
                                                           * (P2["soil-soil.restitution"] - P1["soil-soil.restitution"]))
    # kept inside the search box: here the surface energy is capped at 0.1 J/m^2
    capped = dict(box, **{"soil-soil.surface_energy_j_m2": (1e-4, 0.1)})
    point, _ = secant_step(job, [_round(0, P1, 30.0), _round(1, P2, 30.5)], capped)
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(0.1)
    # equal means (no slope) or a round without a mean: no step
    assert secant_step(job, [_round(0, P1, 33.0), _round(1, P2, 33.0)], box) is None
    assert secant_step(job, [_round(0, P1, 33.0), _round(1, P2, None)], box) is None


@pytest.mark.slow
def test_rounds_after_the_corrected_search_are_steered_by_the_reference_means(tmp_path):
    # a tolerance finer than the synthetic reference's 3-seed resolution: the first two rounds miss
    report = calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                tolerance=0.2, out=tmp_path, seed=1, workers=1, progress=False,
                                overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}"])
    rounds = report["rounds"]
    assert [r["reference"]["within_tolerance"] for r in rounds[:2]] == [False, False]
    assert len(rounds) == 3 and rounds[2]["how"].startswith(("interpolated", "extrapolated"))
    assert rounds[2]["reference"]["seeds"] == [2201, 2202, 2203]  # fresh seeds
    means = [r["reference"]["responses"]["synthetic_angle_deg"]["mean"] for r in rounds]
    # the secant point's true response lies nearer the target than the worse of the two rounds it came from
    assert abs(_truth(rounds[2]["point"]) - 36.6) < max(abs(m - 36.6) for m in means[:2])
    # not calibrated: the report names the round closest to the target as the best point
    closest = min(rounds, key=lambda r: abs(r["reference"]["responses"]["synthetic_angle_deg"]["mean"] - 36.6))
    assert report["calibrated"] is any(r["reference"]["within_tolerance"] for r in rounds)
    if not report["calibrated"]:
        assert report["verification"]["point"] == closest["point"]
    assert "Reference round 3 (" in (tmp_path / "report.md").read_text()
    assert report["simulations"]["reference"] == 9
