"""The main job's pipeline (screen, search, reference correction and verification) on the
synthetic funnel, whose quick fidelity reads low by a known offset (constant, or changing over
the box as the real soil's does) and which stands as a plug in a cohesive corner: it recovers
the known answer, says when the target is out of reach, and resumes after a kill without
redoing or losing runs."""
import json
import math
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from soil_dem.experiments.campaign import RunLog, worker_threads
from soil_dem.experiments.pipeline import (
    REFERENCE_ROUNDS,
    SEARCH_BUDGET,
    calibrate_pipeline,
    default_reference_seeds,
    material_file,
)
from soil_dem.experiments.synthetic import SYNTHETIC_BOX, quick_offset, synthetic_angle

FACTORS = ("synthetic.restitution=0.12:0.40,synthetic.static_friction=0.05:0.25,"
           "synthetic.rolling_friction=0.10:0.30,synthetic.surface_energy_j_m2=1e-3:0.3:log")
OFFSET = 2.5
SPREAD = 8.0  # the real soil's offset changed by up to 9 deg over the box (+4.8 to -4.4 deg)


def _run(out, seed, target=36.6, extra=(), workers=1, converged_rounds=0, **kwargs):
    """The pipeline on the synthetic funnel; without the converged check unless asked (the
    synthetic reference reads like the converged fidelity unless synthetic.paper_offset_deg
    says otherwise)."""
    return calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=target,
                              tolerance=0.5, out=out, seed=seed, workers=workers, progress=False,
                              converged_rounds=converged_rounds,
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
def test_pipeline_recovers_the_reference_answer_despite_an_offset_that_changes_over_the_box(tmp_path, seed):
    # measured over seeds 1-10 (not a test): 10 of 10 calibrated in at most 4 rounds (9 of 10 in 3), 16.3
    # quick and 8.1 reference runs on average, here; 10 of 10 with a constant offset (spread 0)
    report = _run(tmp_path, seed, extra=(f"synthetic.quick_offset_spread_deg={SPREAD}",))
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
    # the offset measured at the first round is the synthetic quick fidelity's there
    offset = report["rounds"][0]["offset"]["synthetic_angle_deg"]
    names = list(SYNTHETIC_BOX)
    unit = [(report["rounds"][0]["point"][f"synthetic.{n}"] - SYNTHETIC_BOX[n][0]) / np.ptp(SYNTHETIC_BOX[n])
            for n in names]
    # within 3 standard errors of the difference of two 3-run means of the synthetic noise (sd 0.5): the
    # estimated se, from 3 seeds each, is itself too rough to bound it (0.24 against 0.41 for seed 3)
    assert offset["se"] < 1.0 and abs(offset["mean"] - quick_offset(unit, OFFSET, SPREAD)[0]) < 3 * 0.5 * np.sqrt(2 / 3)
    sims = report["simulations"]
    assert sims["reference"] <= 12  # at most 4 rounds of 3 seeds (measured: 9 of 10 seeds within 3)
    assert sims["search"] <= SEARCH_BUDGET and sims["total"] == sims["screen"] + sims["search"] + sims["reference"]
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
                           reference_seeds=3, overrides=["synthetic.plug=true", "synthetic.quick_offset_deg={OFFSET}",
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
    report = _run(out, 4, extra=("synthetic.run_time_s=0.4",), workers=2, reference_seeds=3)  # the same command again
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
    assert identity["search_budget"] == 2 * SEARCH_BUDGET
    assert identity["reference_seeds"] == 3  # one worker: 3 seeds a round
    assert report["simulations"]["total"] == 2 * report["screen"]["runs"]


def test_reference_rounds_fill_the_workers():
    # 3 seeds at least; as many as fill whole rounds of the workers (the wall time of 3), at most 6
    assert [default_reference_seeds(w) for w in (1, 2, 3, 4, 5, 6, 8, 64)] == [3, 4, 3, 4, 5, 6, 6, 6]


def test_an_unverified_best_point_is_not_written_as_the_calibrated_soil():
    assert material_file({"calibrated": True}) == "calibrated.toml"
    assert material_file({"calibrated": False}) == "best-unverified.toml"


def _line_job_and_box():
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


class _Linear:
    """A stand-in quick surrogate: the angle linear in the unit coordinates, no uncertainty."""

    def __init__(self, base, slopes):
        self.base, self.slopes = base, np.asarray(slopes, float)

    def predict(self, unit):
        unit = np.atleast_2d(unit)
        return self.base + unit @ self.slopes, np.zeros(len(unit))


def _line_job(monkeypatch, slopes, statuses=("ok",) * 6):
    from soil_dem.experiments import pipeline
    job, box_spec = _line_job_and_box()
    box = job.box
    rows = [{"status": st} for st in statuses]
    unit = np.random.default_rng(0).random((len(rows), 4))
    monkeypatch.setattr(pipeline, "_quick_fit", lambda job, spec: (box, unit, rows,
                                                                 {"angle_of_repose_deg": _Linear(20.0, slopes)}))
    return job, box_spec


def test_line_step_moves_the_factor_that_reaches_the_target_nearest(monkeypatch):
    from soil_dem.experiments.pipeline import line_step
    # the angle steep in the surface energy (20 deg over the unit axis), shallow in restitution (2 deg)
    job, box_spec = _line_job(monkeypatch, [2.0, 0.5, 0.5, 20.0])
    centre = {k: (lo * hi) ** 0.5 if k.endswith("j_m2") else (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}
    # the quick surrogate reads 31.5 there, the reference 41.0: shifted by +9.5, the surface-energy line
    # meets 36.6 at u = 0.5 - 4.4 / 20 = 0.28; restitution (2 deg over the whole axis) cannot reach it
    point, how, factor, through, left = line_step(job, [_round(0, centre, 41.0)], box_spec)
    g_lo, g_hi = box_spec["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(g_lo * (g_hi / g_lo) ** 0.28, rel=1e-9)
    assert {k: v for k, v in point.items() if not k.endswith("j_m2")} == \
        {k: v for k, v in centre.items() if not k.endswith("j_m2")}  # the other factors stay where they were
    assert factor == "soil-soil.surface_energy_j_m2" and through == 0 and left is None
    assert how.startswith("surface_energy_j_m2 0.01 -> ")
    assert how.endswith("shifted by round 1's offset predicts the target")
    # a small miss: of the lines within tolerance, the one nearest the point (restitution here: 0.6 deg
    # needs a restitution move of 0.3 but a surface-energy move of only 0.03, so the surface energy wins)
    point, _, _, _, _ = line_step(job, [_round(0, centre, 37.2)], box_spec)
    assert point["soil-soil.surface_energy_j_m2"] < centre["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.restitution"] == centre["soil-soil.restitution"]
    # out of reach on every line (the shifted surrogate reads 50 deg at the lowest surface energy): the least miss
    point, how, _, _, _ = line_step(job, [_round(0, centre, 60.0)], box_spec)
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(g_lo) and how.endswith("the least miss")
    # no reference mean (every seed clogged): no step
    assert line_step(job, [_round(0, centre, None)], box_spec) is None


def test_line_step_stays_where_the_quick_runs_gave_a_response(monkeypatch):
    from soil_dem.experiments import pipeline
    job, box_spec = _line_job(monkeypatch, [0.0, 0.0, 0.0, 20.0], statuses=("ok", "plug") * 3)

    class _Feasible:  # a response only below 0.65 of the surface-energy axis
        def __init__(self, *args, **kwargs):
            pass

        def probability(self, unit):
            return (np.atleast_2d(unit)[:, 3] <= 0.65).astype(float)
    monkeypatch.setattr("soil_dem.stats.gp.Feasibility", _Feasible)
    centre = {k: (lo * hi) ** 0.5 if k.endswith("j_m2") else (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}
    # the quick surrogate reads 30 deg at the point, the reference 30.6: the target needs u = 0.8 on the
    # surface-energy line, where the runs plugged; the step stops at 0.65
    point, how, _, _, _ = pipeline.line_step(job, [_round(0, centre, 30.6)], box_spec)
    g_lo, g_hi = box_spec["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(g_lo * (g_hi / g_lo) ** 0.65, rel=1e-9)
    assert how.endswith("the least miss")
    # where nothing but the point itself is allowed, there is no step (a second round there is no move)
    monkeypatch.setattr(_Feasible, "probability", lambda self, unit: (np.atleast_2d(unit)[:, 3] == 0.5).astype(float))
    assert pipeline.line_step(job, [_round(0, centre, 30.6)], box_spec) is None


@pytest.mark.slow
def test_the_second_round_moves_one_factor_and_later_rounds_follow_the_reference_means(tmp_path):
    # a tolerance finer than the synthetic reference's 3-seed resolution: the first two rounds miss
    report = calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                tolerance=0.2, out=tmp_path, seed=1, workers=1, progress=False, converged_rounds=0,
                                overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}"])
    rounds = report["rounds"]
    assert [r["reference"]["within_tolerance"] for r in rounds[:2]] == [False, False]
    moved = [k for k in rounds[0]["point"] if rounds[1]["point"][k] != rounds[0]["point"][k]]
    assert len(moved) == 1 and rounds[1]["factor"] == moved[0]
    assert rounds[1]["how"].startswith(moved[0].replace(".", "_") + " ") and "round 1's offset" in rounds[1]["how"]
    assert 3 <= len(rounds) <= REFERENCE_ROUNDS and "offsets of rounds 1, 2 (a straight line along it)" in rounds[2]["how"]
    # later steps stay on the line of the first two rounds, with fresh seeds
    for rnd in rounds[2:]:
        assert all(rnd["point"][k] == pytest.approx(rounds[0]["point"][k]) for k in rounds[0]["point"] if k != moved[0])
    assert rounds[2]["reference"]["seeds"] == [2201, 2202, 2203]
    # the second round's true response lies nearer the target than the first round's (the third need not:
    # the quick surrogate may be flat beyond its runs, and the third step overshoot)
    assert abs(_truth(rounds[1]["point"]) - 36.6) < abs(_truth(rounds[0]["point"]) - 36.6)
    # the straight line through every reference run of the rounds, reported (information, not the verdict)
    # (with the seeds that the verdict's round got in its confirmation)
    added = sum(r["confirmation"]["added"] for r in rounds if "confirmation" in r)
    line = report["line"]["synthetic_angle_deg"]
    assert line["runs"] == 3 * len(rounds) + added and line["factor"] == moved[0]
    assert "The line: the straight line through the" in (tmp_path / "report.md").read_text()
    # the verdict: a confirmed round within tolerance, or else the closest to the target, confirmed if
    # its miss may be noise (within the tolerance plus 2 standard errors at the rounds' pooled sd)
    final = report["verification"]
    assert any(final is r for r in rounds)
    assert report["calibrated"] is final["reference"]["within_tolerance"]
    if report["calibrated"]:
        assert "confirmation" in final
    elif "confirmation" not in final:
        closest = min(rounds, key=lambda r: abs(r["reference"]["responses"]["synthetic_angle_deg"]["mean"] - 36.6))
        values = [np.array(r["reference"]["responses"]["synthetic_angle_deg"]["values"]) for r in rounds]
        pooled = np.sqrt(sum(np.sum((v - v.mean()) ** 2) for v in values) / sum(len(v) - 1 for v in values))
        miss = abs(final["reference"]["responses"]["synthetic_angle_deg"]["mean"] - 36.6)
        assert final is closest and miss > 0.2 + 2 * pooled / np.sqrt(3)
    assert "Reference round 3 (" in (tmp_path / "report.md").read_text()
    assert report["simulations"]["reference"] == 3 * len(rounds) + added


@pytest.mark.slow
def test_the_pipeline_leaves_a_line_that_cannot_reach_the_target_for_a_line_through_the_closest_round(tmp_path):
    # at the saline soil's seed scatter (noise sd 1.5) seed 11's static-friction line through rounds 1 and 2
    # meets the target beyond the box (one of 20 seeds in studies/confirmation/ did this)
    report = _run(tmp_path, 11, extra=(f"synthetic.quick_offset_spread_deg={SPREAD}", "synthetic.noise=3"))
    rounds = report["rounds"]
    left = next(r for r in rounds if r.get("left"))
    old, new = rounds[left["round"] - 1], left
    closest = min(rounds[:left["round"]], key=lambda r: abs(r["reference"]["responses"]["synthetic_angle_deg"]["mean"] - 36.6))
    assert new["through"] == closest["round"] and new["factor"] != old["factor"]
    assert new["left"]["factor"] == old["factor"] and new["left"]["crossing_in_range"] is False
    lo, hi = new["left"]["factor_range"]
    assert not lo <= new["left"]["crossing"] <= hi
    # the new line moves its own factor from the closest round's point, and later rounds stay on it
    assert [k for k in new["point"] if new["point"][k] != closest["point"][k]] == [new["factor"]]
    for rnd in rounds[left["round"] + 1:]:
        assert (rnd["factor"], rnd["through"]) == (new["factor"], new["through"])
    assert "line is left" in (tmp_path / "report.md").read_text()
    if not report["calibrated"]:
        assert f"; round {left['round'] + 1} left the {old['factor'].replace('.', '_')} line: " in report["message"]


def _on_line(centre, box_spec, u):
    g_lo, g_hi = box_spec["soil-soil.surface_energy_j_m2"]
    return dict(centre, **{"soil-soil.surface_energy_j_m2": g_lo * (g_hi / g_lo) ** u})


def test_later_line_steps_fit_the_offset_along_the_line_and_stay_inside_a_bracket(monkeypatch):
    from soil_dem.experiments.pipeline import line_step
    job, box_spec = _line_job(monkeypatch, [2.0, 0.5, 0.5, 20.0])
    centre = _on_line({k: (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}, box_spec, 0.5)
    r0, r1 = _round(0, centre, 41.0), dict(_round(1, _on_line(centre, box_spec, 0.3), 33.0),
                                          factor="soil-soil.surface_energy_j_m2")
    # the surrogate is linear here, so the step is the regula falsi of the two rounds: the reference
    # means 33.0 and 41.0 at u = 0.3 and 0.5 meet 36.6 at u = 0.3 + 0.2 * 3.6 / 8 = 0.39
    point, how, factor, through, left = line_step(job, [r0, r1], box_spec)
    assert point == pytest.approx(_on_line(centre, box_spec, 0.39), rel=1e-9)
    assert factor == "soil-soil.surface_energy_j_m2" and through == 0
    assert how.endswith("offsets of rounds 1, 2 (a straight line along it) predicts the target between the "
                        "rounds that bracket it")
    # with three rounds the offset's line is a least-squares fit; with a linear surrogate the prediction is
    # the least-squares line through the means (33, 38, 41 deg at u = 0.3, 0.39, 0.5 meet 36.6 at
    # u = 0.362), and the step stays between the closest bracketing rounds (0.3 and 0.39)
    r2 = dict(_round(2, _on_line(centre, box_spec, 0.39), 38.0), factor="soil-soil.surface_energy_j_m2")
    point, how, _, _, _ = line_step(job, [r0, r1, r2], box_spec)
    u = np.log(point["soil-soil.surface_energy_j_m2"] / box_spec["soil-soil.surface_energy_j_m2"][0]) / \
        np.log(box_spec["soil-soil.surface_energy_j_m2"][1] / box_spec["soil-soil.surface_energy_j_m2"][0])
    fit = np.polyfit([0.5, 0.3, 0.39], [41.0, 33.0, 38.0], 1)
    assert u == pytest.approx(round((36.6 - fit[1]) / fit[0] * 400) / 400, abs=1e-9) and "rounds 1, 2, 3" in how
    # both rounds below the target, the second (u = 0.3) closer: the line through them meets 36.6 at
    # u = -0.02, but the step goes at most one span (0.2) beyond the rounds, to u = 0.1
    r1_low = dict(r1, reference={"responses": {"angle_of_repose_deg": {"mean": 35.0}}})
    r0_low = dict(r0, reference={"responses": {"angle_of_repose_deg": {"mean": 34.0}}})
    point, how, _, _, _ = line_step(job, [r0_low, r1_low], box_spec)
    assert point == pytest.approx(_on_line(centre, box_spec, 0.1), rel=1e-9)
    assert how.endswith("predicts the least miss")


def _surrogate_line_job(monkeypatch, surrogate):
    """A line-step job whose quick surrogate is ``surrogate``, and the box centre with the surface
    energy at u = 0.5."""
    from soil_dem.experiments import pipeline
    job, box_spec = _line_job(monkeypatch, [0.0, 0.0, 0.0, 0.0])
    box, unit, rows, _ = pipeline._quick_fit(job, box_spec)
    monkeypatch.setattr(pipeline, "_quick_fit", lambda job, spec: (box, unit, rows, {"angle_of_repose_deg": surrogate}))
    return job, box_spec, _on_line({k: (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}, box_spec, 0.5)


class _Spike(_Linear):
    """A quick surrogate steep near the middle of the surface-energy axis only (300 deg per unit
    within 0.02 of it, flat beyond), as the saline soil's was where its seeds crowded."""

    def predict(self, unit):
        unit = np.atleast_2d(unit)
        return 20.0 + 300.0 * np.clip(unit[:, 3] - 0.5, -0.02, 0.02), np.zeros(len(unit))


def test_later_line_steps_fall_back_on_the_reference_means_where_the_surrogate_stays_put(monkeypatch):
    from soil_dem.experiments import pipeline
    job, box_spec, centre = _surrogate_line_job(monkeypatch, _Spike(0.0, [0] * 4))
    # rounds of 42.0 and 40.4 deg at u = 0.5 and 0.48: the spike shifted through both predicts its least
    # miss at the second round's own point; the means' straight line (80 deg per unit) meets 36.6 at
    # u = 0.4325, beyond one span (0.02) of the rounds, so the step goes to u = 0.46
    rounds = [_round(0, centre, 42.0), dict(_round(1, _on_line(centre, box_spec, 0.48), 40.4),
                                            factor="soil-soil.surface_energy_j_m2")]
    point, how, _, _, _ = pipeline.line_step(job, rounds, box_spec)
    assert point == pytest.approx(_on_line(centre, box_spec, 0.46), rel=1e-9)
    assert "a straight line through the reference means of rounds 1, 2 predicts the least miss" in how


class _Dip(_Linear):
    """A quick surrogate flat at 20 deg but for a narrow dip to 10 deg at u = 0.475 of the
    surface-energy axis, between two rounds' points."""

    def predict(self, unit):
        unit = np.atleast_2d(unit)
        return 20.0 - 10.0 * np.exp(-((unit[:, 3] - 0.475) / 0.01) ** 2), np.zeros(len(unit))


def test_an_unbracketed_line_step_goes_on_past_the_closest_round_not_back(monkeypatch):
    from soil_dem.experiments import pipeline
    job, box_spec, centre = _surrogate_line_job(monkeypatch, _Dip(0.0, [0] * 4))
    line = "soil-soil.surface_energy_j_m2"
    # three rounds walking down the line, all above the target (42.0, 40.4, 38.1 deg at u = 0.5, 0.48,
    # 0.46, as the saline soil's did): the dip shifted by the offsets' line predicts 36.6 at u = 0.4675,
    # between the second and third rounds, a step back; the means' straight line (97.5 deg per unit)
    # meets it at u = 0.4434, onwards
    rounds = [_round(0, centre, 42.0), dict(_round(1, _on_line(centre, box_spec, 0.48), 40.4), factor=line),
              dict(_round(2, _on_line(centre, box_spec, 0.46), 38.1), factor=line)]
    point, how, _, _, _ = pipeline.line_step(job, rounds, box_spec)
    u = np.log(point[line] / box_spec[line][0]) / np.log(box_spec[line][1] / box_spec[line][0])
    fit = np.polyfit([0.5, 0.48, 0.46], [42.0, 40.4, 38.1], 1)
    assert u == pytest.approx(round((36.6 - fit[1]) / fit[0] * 400) / 400, abs=1e-9) and u < 0.46
    assert "a straight line through the reference means of rounds 1, 2, 3 predicts the target" in how
    # the same rounds reading below the target (34.0, 35.0, 36.0: rising towards it) go on past the third
    low = [dict(r, reference={"responses": {"angle_of_repose_deg": {"mean": m}}})
           for r, m in zip(rounds, (34.0, 35.0, 36.0))]
    point, _, _, _, _ = pipeline.line_step(job, low, box_spec)
    assert point[line] < _on_line(centre, box_spec, 0.46)[line]


@pytest.mark.slow
def test_a_campaign_resumed_with_more_reference_rounds_adds_rounds_and_redoes_nothing(tmp_path):
    def run(rounds):
        return calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                  tolerance=0.2, out=tmp_path, seed=1, workers=1, progress=False, reference_rounds=rounds,
                                  overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}"])
    first = run(1)
    assert len(first["rounds"]) == 1 and not first["calibrated"]  # 0.2 deg is finer than round 1 reads
    # the message says how to go on
    assert first["message"].endswith("; the rounds ran out (--reference-rounds 1): the same command with "
                                     "--reference-rounds 2 or more goes on from here without redoing a run")
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    second = run(2)
    assert len(second["rounds"]) == 2 and second["rounds"][0] == first["rounds"][0]
    added = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert added[:len(lines)] == lines  # every run of the first invocation reused, none redone
    assert sorted(json.loads(line)["record"]["run_id"] for line in added[len(lines):]) == ["ref1s0", "ref1s1", "ref1s2"]
    assert json.loads((tmp_path / "campaign.json").read_text())["reference_rounds"] == 2


def test_a_time_budget_ends_the_job_on_the_path_of_an_unlimited_one_which_a_larger_budget_resumes(tmp_path):
    # the runs report booked wall times (none is taken): quick runs 50 s, reference runs 120 s, one worker
    booked = {"quick": 50.0, "paper": 120.0}

    def run(out, budget_min):
        return calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                  tolerance=0.5, out=out, seed=1, workers=1, progress=False, converged_rounds=0,
                                  time_budget_min=budget_min,
                                  overrides=["synthetic.plug=true", "synthetic.noise=3", f"synthetic.quick_offset_deg={OFFSET}",
                                             *(f"synthetic.booked_wall_s.{f}={w}" for f, w in booked.items())])

    def ids(out):
        return [r["run_id"] for r in RunLog.open(out, [], []).records]
    unlimited = run(tmp_path / "a", 0)
    quick_s = 50.0 * (len(RunLog.open(tmp_path / "a", [], []).of_kind("screen")) + unlimited["search"]["runs"])
    reference_runs = len([i for i in ids(tmp_path / "a") if i.startswith("ref")])
    assert unlimited["time_budget"] == {"budget_min": None, "used_min": pytest.approx(
        (quick_s + 120.0 * reference_runs) / 60.0), "ran_out": None}  # the booked times (the job took seconds)
    first_round = [i for i in ids(tmp_path / "a") if i.startswith("ref0s")][:3]  # round 1's own 3 seeds
    assert len(ids(tmp_path / "a")) > 10 + len(first_round)  # the unlimited job did more after round 1
    # a budget that round 1 (3 runs of 120 s) fits in, and no further round or confirmation (at least 1 run) does
    budget_min = (quick_s + 3 * 120.0 + 60.0) / 60.0
    short = run(tmp_path / "b", budget_min)
    assert not short["calibrated"]
    assert ids(tmp_path / "b") == [i for i in ids(tmp_path / "a") if not i.startswith("ref")] + first_round
    assert short["time_budget"]["used_min"] == pytest.approx((quick_s + 360.0) / 60.0)
    # the unlimited job's next step: round 1's confirmation (more seeds of ref0) or round 2 (ref1), on one worker
    later = [i for i in ids(tmp_path / "a") if i.startswith("ref")][3:]
    step = [i for i in later if i.split("s")[0] == later[0].split("s")[0]]
    what = "round 1's confirmation" if later[0].startswith("ref0") else "round 2"
    text = short["time_budget"]["ran_out"]
    assert text == (f"the time budget ran out before {what} (--time-budget-min {budget_min:g}: "
                    f"{(quick_s + 360.0) / 60:.1f} min used, and its {len(step)} run(s) need about "
                    f"{len(step) * 2.0:.1f} more): the same command with --time-budget-min "
                    f"{math.ceil((quick_s + 360.0) / 60 + len(step) * 2.0)} or more goes on from here without "
                    "redoing a run")
    assert "; " + text in short["message"]
    assert f"Time budget {budget_min:g} min (--time-budget-min)" in (tmp_path / "b" / "report.md").read_text()
    # resumed without a budget, it takes the unlimited job's path to its end, redoing nothing
    before = (tmp_path / "b" / "runs.jsonl").read_text().splitlines()
    resumed = run(tmp_path / "b", 0)
    after = (tmp_path / "b" / "runs.jsonl").read_text().splitlines()
    assert after[:len(before)] == before
    assert sorted(ids(tmp_path / "b")) == sorted(ids(tmp_path / "a"))
    assert resumed["message"] == unlimited["message"] and resumed["calibrated"] == unlimited["calibrated"]


def test_rounds_that_end_with_no_step_left_say_so(tmp_path, monkeypatch):
    from soil_dem.experiments import pipeline
    monkeypatch.setattr(pipeline, "line_step", lambda job, rounds, box: None)  # no line offers a new point
    report = calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                tolerance=0.2, out=tmp_path, seed=1, workers=1, progress=False, converged_rounds=0,
                                overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}"])
    assert len(report["rounds"]) == 1 and not report["calibrated"]  # 0.2 deg is finer than round 1 reads
    assert "; no step left: no one-factor line offers a point the rounds have not run" in report["message"]
    assert "rounds ran out" not in report["message"] and "time budget" not in report["message"]


def test_straight_line_estimate_agrees_with_statsmodels_and_tests_the_lack_of_fit():
    import statsmodels.api as sm
    from statsmodels.stats.anova import anova_lm

    from soil_dem.experiments.pipeline import straight_line_estimate
    rng = np.random.default_rng(3)
    x = np.repeat([-2.25, -2.32, -2.38, -2.44], 4)  # four rounds of four seeds along log10(gamma)
    y = 42.0 + 22.0 * (x + 2.25) + rng.normal(0.0, 1.3, len(x))
    at = -2.49  # a little beyond the rounds
    e = straight_line_estimate(x, y, at)
    fit = sm.OLS(y, sm.add_constant(x)).fit()
    prediction = fit.get_prediction(np.array([[1.0, at]]))
    assert e["mean"] == pytest.approx(prediction.predicted_mean[0], rel=1e-12)
    assert e["se"] == pytest.approx(prediction.se_mean[0], rel=1e-9)
    assert e["slope"] == pytest.approx(fit.params[1], rel=1e-12)
    assert e["slope_se"] == pytest.approx(fit.bse[1], rel=1e-9)
    assert e["residual_sd"] == pytest.approx(np.sqrt(fit.scale), rel=1e-12)
    # lack of fit: the line against a free mean at every x, the nested models' F test
    groups = (x[:, None] == np.unique(x)[None, :]).astype(float)
    assert e["lack_of_fit_p"] == pytest.approx(anova_lm(fit, sm.OLS(y, groups).fit())["Pr(>F)"].iloc[1], rel=1e-9)
    assert e["lack_of_fit_p"] > 0.05  # a straight line, noise only
    curved = 42.0 + 4000.0 * (x + 2.345) ** 2 + rng.normal(0.0, 1.3, len(x))  # 0 to 36 deg and back
    assert straight_line_estimate(x, curved, at)["lack_of_fit_p"] < 1e-3
    # two points: a line, no lack-of-fit test; one point: no line
    two = straight_line_estimate(x[:8], y[:8], at)
    assert math.isnan(two["lack_of_fit_p"]) and np.isfinite(two["mean"])
    assert straight_line_estimate(x[:4], y[:4], at) is None


# the main job's four reference rounds on the saline soil's surface-energy line (studies/main-job)
MAIN_JOB_ROUNDS = ((0.005682, (44.39, 40.48, 41.90, 41.29)), (0.004835, (40.65, 40.87, 40.13, 39.92)),
                   (0.00414, (38.57, 39.44, 36.03, 38.37)), (0.003615, (37.39, 37.57, 35.80, 39.57)))


def _seeded_round(index, centre, gamma, values):
    responses = {"angle_of_repose_deg": {"values": list(values), "mean": float(np.mean(values))}}
    rnd = {"round": index, "point": dict(centre, **{"soil-soil.surface_energy_j_m2": gamma}),
           "reference": {"responses": responses}}
    return rnd if index == 0 else dict(rnd, factor="soil-soil.surface_energy_j_m2")


def test_the_line_through_the_rounds_says_where_it_meets_the_target():
    from soil_dem.experiments.pipeline import line_summary
    job, box_spec = _line_job_and_box()
    centre = {k: (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}
    rounds = [_seeded_round(i, centre, g, v) for i, (g, v) in enumerate(MAIN_JOB_ROUNDS)]
    assert line_summary(job, rounds[:2]) == {}  # two points: no line to test
    line = line_summary(job, rounds)["angle_of_repose_deg"]
    x = np.repeat(np.log10([g for g, _ in MAIN_JOB_ROUNDS]), 4)
    y = np.concatenate([v for _, v in MAIN_JOB_ROUNDS])
    slope, intercept = np.polyfit(x, y, 1)
    assert line["runs"] == 16 and line["rounds"] == 4 and line["log10"]
    assert line["slope"] == pytest.approx(slope) and line["slope"] == pytest.approx(23.9, abs=0.05)  # deg per decade
    assert line["crossing"] == pytest.approx(10 ** ((36.6 - intercept) / slope), rel=1e-9)
    assert line["crossing"] == pytest.approx(0.00340, abs=5e-6) and line["lack_of_fit_p"] > 0.5
    # 2 standard errors of the line's mean there over the slope: 0.0030 to 0.0038 J/m^2, which takes in
    # the fourth round's point (its mean, 37.58, within 2 standard errors of the target too)
    assert line["crossing_low"] == pytest.approx(0.00301, abs=1e-5) and line["crossing_high"] == pytest.approx(0.00384, abs=1e-5)
    # the best round is the closest to the target (the fourth, 37.58 on its own): the line reads 37.25 there
    assert line["at_best_round"]["mean"] == pytest.approx(intercept + slope * np.log10(0.003615))
    # or at the verdict's round where the pipeline names another (a confirmation may move a round's mean)
    third = line_summary(job, rounds, rounds[2])["angle_of_repose_deg"]["at_best_round"]["mean"]
    assert third == pytest.approx(intercept + slope * np.log10(0.00414))
    # a flat line (the rounds' means within noise of each other) meets the target nowhere it can say
    flat = [_seeded_round(i, centre, g, np.array(v) - np.mean(v) + 40.0) for i, (g, v) in enumerate(MAIN_JOB_ROUNDS)]
    assert line_summary(job, flat)["angle_of_repose_deg"]["crossing"] is None


# the main job's rounds on the restitution line, rerun on 2026-12-22's libraries (README: the main job)
RESTITUTION_ROUNDS = ((0.16825, (42.97, 41.98, 40.91, 40.53)), (0.2341, (40.31, 39.46, 41.02, 40.33)),
                      (0.2999, (38.65, 38.51, 41.73, 40.85)), (0.40, (38.49, 37.99, 38.40, 37.93)))


def test_the_line_says_when_it_meets_the_target_outside_the_factors_range():
    from soil_dem.experiments.pipeline import _beyond_text, line_summary
    job, box_spec = _line_job_and_box()
    centre = {k: (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}
    rounds = []
    for i, (e, values) in enumerate(RESTITUTION_ROUNDS):
        rnd = _seeded_round(i, centre, 0.004457, values)
        rnd["point"]["soil-soil.restitution"] = e
        rounds.append(rnd if i == 0 else dict(rnd, factor="soil-soil.restitution"))
    line = line_summary(job, rounds)["angle_of_repose_deg"]
    x = np.repeat([e for e, _ in RESTITUTION_ROUNDS], 4)
    slope, intercept = np.polyfit(x, np.concatenate([v for _, v in RESTITUTION_ROUNDS]), 1)
    assert not line["log10"] and line["slope"] == pytest.approx(slope) == pytest.approx(-13.9, abs=0.05)
    # 36.6 deg at a restitution of 0.52, beyond the box's 0.40: the message says this line cannot reach it
    assert line["crossing"] == pytest.approx((36.6 - intercept) / slope) == pytest.approx(0.520, abs=5e-4)
    assert line["factor_range"] == [0.12, 0.40] and line["crossing_in_range"] is False
    assert _beyond_text(line) == ", outside the factor's range 0.12-0.4: this line does not reach the target"
    # the surface-energy rounds of the earlier run meet it inside the range: nothing to add
    gamma = line_summary(job, [_seeded_round(i, centre, g, v) for i, (g, v) in enumerate(MAIN_JOB_ROUNDS)])
    assert gamma["angle_of_repose_deg"]["crossing_in_range"] is True and _beyond_text(gamma["angle_of_repose_deg"]) == ""


def _restitution_rounds(centre, n):
    rounds = []
    for i, (e, values) in enumerate(RESTITUTION_ROUNDS[:n]):
        rnd = _seeded_round(i, centre, centre["soil-soil.surface_energy_j_m2"], values)
        rnd["point"]["soil-soil.restitution"] = e
        rounds.append(rnd if i == 0 else dict(rnd, factor="soil-soil.restitution"))
    return rounds


def test_a_line_whose_rounds_meet_the_target_outside_the_box_is_left_for_another_factor(monkeypatch):
    from soil_dem.experiments import pipeline
    from soil_dem.experiments.pipeline import _leaving, line_step, line_summary
    # the quick surrogate steep in the surface energy (20 deg over the unit axis), shallow in restitution
    job, box_spec = _line_job(monkeypatch, [-2.0, 0.5, 0.5, 20.0])
    centre = {k: (lo * hi) ** 0.5 if k.endswith("j_m2") else (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}
    rounds = _restitution_rounds(centre, 2)
    # the main job's first two restitution rounds (41.60 and 40.28 deg at 0.168 and 0.234): the line through
    # their 8 runs falls 20.0 +- 9.6 deg per unit (resolved) and meets 36.6 deg at 0.418, beyond the box's 0.40
    x = np.repeat([e for e, _ in RESTITUTION_ROUNDS[:2]], 4)
    y = np.concatenate([v for _, v in RESTITUTION_ROUNDS[:2]])
    slope, intercept = np.polyfit(x, y, 1)
    left = _leaving(job, rounds, "soil-soil.restitution", box_spec)
    assert left["slope"] == pytest.approx(slope) and abs(slope) > 2 * left["slope_se"]
    assert left["crossing"] == pytest.approx((36.6 - intercept) / slope) == pytest.approx(0.418, abs=1e-3)
    assert left["crossing_in_range"] is False and left["rounds_on_line"] == [1, 2]
    point, how, factor, through, step_left = line_step(job, rounds, box_spec)
    assert step_left == left  # the step says why it left the line
    # the next line goes through round 2 (the closer, 40.28 deg), where the quick surrogate (31.48) shifted by
    # round 2's offset alone (+8.80) meets 36.6 deg on the surface-energy line at u = 0.5 - 3.68 / 20 = 0.316
    assert factor == "soil-soil.surface_energy_j_m2" and through == 1
    assert point["soil-soil.restitution"] == RESTITUTION_ROUNDS[1][0]
    u2 = (RESTITUTION_ROUNDS[1][0] - 0.12) / 0.28
    offset = np.mean(RESTITUTION_ROUNDS[1][1]) - (20.0 - 2.0 * u2 + 0.5 + 0.5 + 10.0)
    u = 0.5 - (20.0 - 2.0 * u2 + 1.0 + 10.0 + offset - 36.6) / 20.0
    g_lo, g_hi = box_spec["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(g_lo * (g_hi / g_lo) ** (round(u * 400) / 400), rel=1e-9)
    assert "(one-factor line through round 2, the closest to the target)" in how and "round 2's offset" in how
    assert how.endswith("the restitution line is left: the straight line through the reference runs of its rounds 1, 2 "
                        f"(angle_of_repose_deg {slope:+.3g} +- {left['slope_se']:.2g} per unit) meets the target at "
                        "restitution 0.418, outside the search box's 0.12-0.4")
    # the next step stays on the new line, its fits through its own rounds (2 and 3) only
    third = dict(_seeded_round(2, dict(rounds[1]["point"], **{factor: point[factor]}), point[factor],
                               (38.0, 37.5, 38.5, 38.0)), factor=factor, through=1)
    point, how, factor, through, left = line_step(job, rounds + [third], box_spec)
    assert factor == "soil-soil.surface_energy_j_m2" and through == 1 and "offsets of rounds 2, 3" in how
    assert left is None
    assert point["soil-soil.restitution"] == RESTITUTION_ROUNDS[1][0]
    # the report's line is the verdict's: the new one through rounds 2 and 3 has too few points for a line
    # (the old one's two rounds neither); a third round on it makes one, without round 1's runs
    assert line_summary(job, rounds + [third], third) == {}
    fourth = dict(_seeded_round(3, dict(third["point"], **{factor: point[factor]}), point[factor],
                                (36.9, 36.4, 37.1, 36.6)), factor=factor, through=1)
    line = line_summary(job, rounds + [third, fourth], fourth)["angle_of_repose_deg"]
    assert line["factor"] == factor and line["runs"] == 12 and line["rounds"] == 3
    # a line left when every factor has had one: nowhere to go
    others = [dict(_seeded_round(i, centre, centre[k], (40.0,) * 4), factor=k, through=1) for i, k in
              enumerate(("soil-soil.static_friction", "soil-soil.rolling_friction", factor), start=2)]
    monkeypatch.setattr(pipeline, "_leaving", lambda *args: {"why": "a stand-in"})
    assert line_step(job, rounds + others, box_spec) is None


def test_the_verdicts_round_gets_the_seeds_that_resolve_the_tolerance():
    import dataclasses

    from soil_dem.experiments.pipeline import MOST_CONFIRM_SEEDS, confirmation_seeds
    job, box_spec = _line_job_and_box()  # tolerance 0.45 deg, one worker
    centre = {k: (lo + hi) / 2 for k, (lo, hi) in box_spec.items()}
    rounds = [_seeded_round(i, centre, g, v) for i, (g, v) in enumerate(MAIN_JOB_ROUNDS)]
    for i, r in enumerate(rounds):
        r["reference"]["seeds"] = [3001 + 100 * i + j for j in range(4)]
    values = np.array([v for _, v in MAIN_JOB_ROUNDS])
    pooled = math.sqrt(np.mean(values.var(axis=1, ddof=1)))  # four rounds of four: equal weights
    assert pooled == pytest.approx(1.374, abs=5e-4)
    # (1.374 / 0.45)^2 = 9.33: 10 seeds for a standard error of at most the tolerance, on 1 or 2 workers
    plan = confirmation_seeds(job, rounds, rounds[3], MOST_CONFIRM_SEEDS)
    assert plan == {"seeds": 10, "needed": 10, "added": 6, "pooled_sd": {"angle_of_repose_deg": pytest.approx(pooled, rel=1e-12)}}
    assert confirmation_seeds(dataclasses.replace(job, workers=2), rounds, rounds[3], MOST_CONFIRM_SEEDS)["seeds"] == 10
    # three rounds pool to 1.312 deg: 8.5 -> 9 seeds on one worker, 10 on two (whole rounds of the workers)
    assert confirmation_seeds(job, rounds[:3], rounds[2], MOST_CONFIRM_SEEDS)["seeds"] == 9
    assert confirmation_seeds(dataclasses.replace(job, workers=2), rounds[:3], rounds[2], MOST_CONFIRM_SEEDS)["seeds"] == 10
    capped = confirmation_seeds(dataclasses.replace(job, workers=3), rounds[:3], rounds[2], 8)
    assert (capped["seeds"], capped["needed"], capped["added"]) == (8, 9, 4)  # at most 8
    # the second round alone scatters 0.44 deg: its own 4 seeds already resolve 0.45; 0 turns it off
    assert confirmation_seeds(job, rounds[1:2], rounds[1], MOST_CONFIRM_SEEDS)["seeds"] == 4
    off = confirmation_seeds(job, rounds, rounds[3], 0)
    assert (off["seeds"], off["needed"], off["added"]) == (4, 10, 0)
    # a two-response job's round lists each seed once per virtual test: still 4 seeds, 6 added
    paired = [dict(r, reference=dict(r["reference"], seeds=[s for s in r["reference"]["seeds"] for _ in "ab"]))
              for r in rounds]
    assert confirmation_seeds(job, paired, paired[3], MOST_CONFIRM_SEEDS) == plan
    # a response no round has two seeds of gives no estimate: the round stays as it is
    lone = [_seeded_round(0, centre, 0.004, [37.0])]
    lone[0]["reference"]["seeds"] = [2001]
    assert confirmation_seeds(job, lone, lone[0], MOST_CONFIRM_SEEDS) == {
        "seeds": 1, "needed": 1, "added": 0, "pooled_sd": {"angle_of_repose_deg": None}}


def test_the_closest_round_is_confirmed_with_fresh_seeds_and_a_resumed_campaign_adds_only_those(tmp_path):
    def run(confirm, rounds):
        return calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                  tolerance=0.5, out=tmp_path, seed=1, workers=1, progress=False,
                                  reference_rounds=rounds, converged_rounds=0, confirm_seeds=confirm,
                                  overrides=["synthetic.plug=true", "synthetic.noise=3",
                                             f"synthetic.quick_offset_deg={OFFSET}"])
    # no confirmation: the verdict's round (the first within tolerance, or the closest) keeps its own 3 seeds;
    # which round that is depends on the search's path, which floating-point details of the machine can change
    first = run(0, 4)
    verdict = first["verification"]
    r = verdict["round"]
    assert verdict["confirmation"]["added"] == 0
    assert verdict is first["rounds"][-1] or not verdict["reference"]["within_tolerance"]  # a verdict ends the rounds
    values = verdict["reference"]["responses"]["synthetic_angle_deg"]["values"]
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    second = run(12, len(first["rounds"]))  # the same rounds, and the verdict's round confirmed
    # the synthetic noise at the saline soil's seed scatter (sd 1.5) against a tolerance of 0.5: (the seeds' sd
    # pooled over the rounds / 0.5)^2 seeds, fresh ones
    pooled = verdict["confirmation"]["pooled_sd"]["synthetic_angle_deg"]
    need = min(12, math.ceil((pooled / 0.5) ** 2))
    assert need > 3
    final = second["verification"]
    assert final["round"] == r
    assert final["confirmation"] == {"seeds": need, "needed": need, "added": need - 3,
                                     "pooled_sd": {"synthetic_angle_deg": pytest.approx(pooled)}}
    if r == 0:  # one round: the pooled sd is that round's own
        assert pooled == pytest.approx(np.std(values, ddof=1))
    confirmed = final["reference"]["responses"]["synthetic_angle_deg"]
    assert confirmed["values"][:3] == values and confirmed["valid"] == need
    assert final["reference"]["seeds"] == [1 + 2000 + 100 * r + j for j in range(need)]
    assert confirmed["mean"] == pytest.approx(np.mean(confirmed["values"]))
    assert confirmed["within_tolerance"] == (abs(confirmed["mean"] - 36.6) <= 0.5) == second["calibrated"]
    added = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert added[:len(lines)] == lines  # nothing redone
    assert sorted(json.loads(line)["record"]["run_id"] for line in added[len(lines):]) == sorted(
        f"ref{r}s{j}" for j in range(3, need))
    assert "Confirmed before its verdict: " in (tmp_path / "report.md").read_text()
    assert json.loads((tmp_path / "campaign.json").read_text())["confirm_seeds"] == 12


@pytest.mark.slow
@pytest.mark.parametrize("seed, path", [(2, "on the reference line"), (3, "(one-factor line)")])
def test_the_converged_check_finds_the_reference_fidelitys_offset_and_steps_to_the_target(tmp_path, seed, path):
    # the synthetic reference reads 2 deg below the converged fidelity: a point the reference verifies
    # reads about 38.6 deg on the converged heap, and the check steps from there (seed 2 along the reference
    # verdict's line, seed 3 from the quick optimum the reference verified, by the quick surrogate)
    report = _run(tmp_path, seed, extra=("synthetic.paper_offset_deg=2.0",), converged_rounds=2)
    conv = report["converged"]
    assert report["reference_calibrated"] and len(conv["rounds"]) == 2
    first, second = conv["rounds"]
    assert first["point"] == report["verification"]["point"] and first["reference"]["seeds"] == [seed + 3000, seed + 3001]
    offset = (first["reference"]["responses"]["synthetic_angle_deg"]["mean"]
              - report["verification"]["reference"]["responses"]["synthetic_angle_deg"]["mean"])
    assert 2.0 - 3 * 0.5 < offset < 2.0 + 3 * 0.5 and not first["reference"]["within_tolerance"]
    moved = [k for k in first["point"] if second["point"][k] != first["point"][k]]
    assert len(moved) == 1 and path in second["how"] and second["reference"]["seeds"] == [seed + 3100, seed + 3101]
    assert abs(_truth(second["point"]) - 36.6) < 0.5 < abs(_truth(first["point"]) - 36.6)
    # the verdict is the converged round's, the reference's stays beside it
    assert report["calibrated"] is second["reference"]["within_tolerance"] is True
    assert report["optimum"] == second["point"] and report["message"].startswith("calibrated on the converged heap")
    assert "At the reference fidelity: calibrated" in report["message"]
    sims = report["simulations"]
    assert sims["converged"] == 4 and sims["total"] == sims["quick_total"] + sims["reference"] + 4
    text = (tmp_path / "report.md").read_text()
    assert "## Converged check" in text and "Converged round 2 (" in text
    assert f"synthetic.static_friction = {second['point']['synthetic.static_friction']:.4g}" in text
    assert material_file(report) == "calibrated.toml"  # (the synthetic test has no materials to write)


@pytest.mark.slow
def test_a_converged_check_that_does_not_fit_the_time_budget_leaves_the_job_uncalibrated(tmp_path):
    # seed 2's path as above: the reference verifies a point, and the converged check takes two rounds
    def run(out, budget_min):
        return _run(out, 2, extra=("synthetic.paper_offset_deg=2.0", "synthetic.booked_wall_s.quick=50",
                                   "synthetic.booked_wall_s.paper=120", "synthetic.booked_wall_s.converged=300"),
                    converged_rounds=2, time_budget_min=budget_min)
    unlimited = run(tmp_path / "a", 0)
    assert unlimited["reference_calibrated"] and len(unlimited["converged"]["rounds"]) == 2
    records = RunLog.open(tmp_path / "a", [], []).records + RunLog.open(tmp_path / "a" / "search", [], []).records
    before_s = sum(r["wall_s"] for r in records if not r["run_id"].startswith("conv"))
    # no converged run yet: one is taken to cost 4 reference runs (480 s), its 2 seeds on one worker 16 min
    budget_min = before_s / 60 + 15.0
    short = run(tmp_path / "b", budget_min)
    assert short["reference_calibrated"] and not short["calibrated"]
    assert short["converged"]["skipped"].startswith(
        f"the time budget ran out before converged round 1 (--time-budget-min {budget_min:g}: "
        f"{before_s / 60:.1f} min used, and its 2 run(s) need about 16.0 more)")
    assert short["message"].startswith("NOT calibrated on the converged heap: its check did not start: the time budget")
    assert "At the reference fidelity: calibrated" in short["message"]
    assert not [r for r in RunLog.open(tmp_path / "b", [], []).records if r["run_id"].startswith("conv")]
    resumed = run(tmp_path / "b", 0)  # a larger budget (none) goes on to the unlimited job's verdict
    assert resumed["calibrated"] and resumed["optimum"] == unlimited["optimum"]


@pytest.mark.slow
def test_a_campaign_resumed_with_more_converged_rounds_adds_only_those(tmp_path):
    def run(rounds):
        return _run(tmp_path, 4, extra=("synthetic.paper_offset_deg=2.0",), converged_rounds=rounds)
    first = run(2)
    assert not first["calibrated"] and first["reference_calibrated"]
    assert "the same command with --converged-rounds 3 or more goes on" in first["message"]
    # the verdict's resolution: the seeds' sd pooled within the converged rounds, over the seeds of the verdict's
    values = [np.array(r["reference"]["responses"]["synthetic_angle_deg"]["values"]) for r in first["converged"]["rounds"]]
    pooled = math.sqrt(sum(float(np.sum((v - v.mean()) ** 2)) for v in values) / sum(len(v) - 1 for v in values))
    assert first["converged"]["pooled_se"]["synthetic_angle_deg"] == pytest.approx(pooled / math.sqrt(2), rel=1e-12)
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    second = run(3)
    assert second["converged"]["rounds"][:2] == first["converged"]["rounds"]
    added = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert added[:len(lines)] == lines
    assert sorted(json.loads(line)["record"]["run_id"] for line in added[len(lines):]) == ["conv2s0", "conv2s1"]


def test_a_converged_step_takes_the_reference_lines_slope_at_the_converged_runs_level():
    from soil_dem.experiments import pipeline
    job, box = _line_job_and_box()
    key = "soil-soil.surface_energy_j_m2"
    point = {"soil-soil.restitution": 0.234, "soil-soil.static_friction": 0.232, "soil-soil.rolling_friction": 0.265,
             key: 0.00236}
    line = {"factor": key, "slope": 11.4, "slope_se": 0.9, "round_numbers": [2, 3, 4, 5, 6]}
    rounds = [{"round": 0, "point": point,
               "reference": {"responses": {"angle_of_repose_deg": {"values": [40.73, 38.06]}}}}]
    step = pipeline.converged_step(job, rounds, line, box)
    # the level through the two converged runs at the reference line's slope: 39.395 deg at 0.00236
    expected = 0.00236 * 10 ** ((36.6 - 39.395) / 11.4)
    assert step["point"][key] == pytest.approx(expected, rel=1e-9) and step["in_range"]
    assert all(step["point"][k] == point[k] for k in point if k != key)
    assert step["how"].startswith(f"surface_energy_j_m2 0.00236 -> {expected:.4g} on the reference line (rounds 2, 3, 4, 5, 6: "
                                "+11.4 per decade), at the level of the 2 converged runs so far")
    # its standard error: the runs' sd about the line over sqrt(2), in decades, over the slope
    sd = float(np.std([40.73, 38.06], ddof=1))
    assert step["crossing_se"] == pytest.approx(math.hypot(sd / math.sqrt(2), (math.log10(expected)
                                                - math.log10(0.00236)) * 0.9) / 11.4, rel=1e-9)
    # a line too flat to reach the target inside the box stops at the box's edge, and says so
    flat = dict(line, slope=0.5)
    edge = pipeline.converged_step(job, rounds, flat, box)
    assert edge["point"][key] == pytest.approx(box[key][0]) and not edge["in_range"] and "box's edge" in edge["how"]
    # from there no further step (the point is a round's), and without a line none at all
    rounds.append({"round": 1, "point": edge["point"], "reference": rounds[0]["reference"]})
    assert pipeline.converged_step(job, rounds, flat, box) is None
    assert pipeline.converged_step(job, rounds, None, box) is None
