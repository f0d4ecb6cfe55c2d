"""The main job's pipeline (screen, search, reference correction and verification) on the
synthetic funnel, whose quick fidelity reads low by a known offset (constant, or changing over
the box as the real soil's does) and which stands as a plug in a cohesive corner: it recovers
the known answer, says when the target is out of reach, and resumes after a kill without
redoing or losing runs."""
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
from soil_dem.experiments.pipeline import (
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
    assert offset["se"] < 1.0 and abs(offset["mean"] - quick_offset(unit, OFFSET, SPREAD)[0]) < 3 * offset["se"]
    sims = report["simulations"]
    assert sims["total"] <= 40 and sims["reference"] <= 9  # at most the 3 rounds of 3 seeds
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
    point, how, factor = line_step(job, [_round(0, centre, 41.0)], box_spec)
    g_lo, g_hi = box_spec["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.surface_energy_j_m2"] == pytest.approx(g_lo * (g_hi / g_lo) ** 0.28, rel=1e-9)
    assert {k: v for k, v in point.items() if not k.endswith("j_m2")} == \
        {k: v for k, v in centre.items() if not k.endswith("j_m2")}  # the other factors stay where they were
    assert factor == "soil-soil.surface_energy_j_m2" and how.startswith("surface_energy_j_m2 0.01 -> ")
    assert how.endswith("shifted by round 1's offset predicts the target")
    # a small miss: of the lines within tolerance, the one nearest the point (restitution here: 0.6 deg
    # needs a restitution move of 0.3 but a surface-energy move of only 0.03, so the surface energy wins)
    point, _, _ = line_step(job, [_round(0, centre, 37.2)], box_spec)
    assert point["soil-soil.surface_energy_j_m2"] < centre["soil-soil.surface_energy_j_m2"]
    assert point["soil-soil.restitution"] == centre["soil-soil.restitution"]
    # out of reach on every line (the shifted surrogate reads 50 deg at the lowest surface energy): the least miss
    point, how, _ = line_step(job, [_round(0, centre, 60.0)], box_spec)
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
    point, how, _ = pipeline.line_step(job, [_round(0, centre, 30.6)], box_spec)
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
                                tolerance=0.2, out=tmp_path, seed=1, workers=1, progress=False,
                                overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}"])
    rounds = report["rounds"]
    assert [r["reference"]["within_tolerance"] for r in rounds[:2]] == [False, False]
    moved = [k for k in rounds[0]["point"] if rounds[1]["point"][k] != rounds[0]["point"][k]]
    assert len(moved) == 1 and rounds[1]["factor"] == moved[0]
    assert rounds[1]["how"].startswith(moved[0].replace(".", "_") + " ") and "round 1's offset" in rounds[1]["how"]
    assert len(rounds) == 3 and "offsets of rounds 1, 2 (a straight line along it)" in rounds[2]["how"]
    # the third step stays on the line of the first two rounds
    assert all(rounds[2]["point"][k] == pytest.approx(rounds[0]["point"][k]) for k in rounds[0]["point"] if k != moved[0])
    assert rounds[2]["reference"]["seeds"] == [2201, 2202, 2203]  # fresh seeds
    # the second round's true response lies nearer the target than the first round's (the third need not:
    # here the quick surrogate is flat beyond its runs and the third step overshoots to 33 deg)
    assert abs(_truth(rounds[1]["point"]) - 36.6) < abs(_truth(rounds[0]["point"]) - 36.6)
    # not calibrated: the report names the round closest to the target as the best point
    closest = min(rounds, key=lambda r: abs(r["reference"]["responses"]["synthetic_angle_deg"]["mean"] - 36.6))
    assert report["calibrated"] is any(r["reference"]["within_tolerance"] for r in rounds)
    if not report["calibrated"]:
        assert report["verification"]["point"] == closest["point"]
    assert "Reference round 3 (" in (tmp_path / "report.md").read_text()
    assert report["simulations"]["reference"] == 9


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
    point, how, factor = line_step(job, [r0, r1], box_spec)
    assert point == pytest.approx(_on_line(centre, box_spec, 0.39), rel=1e-9)
    assert factor == "soil-soil.surface_energy_j_m2"
    assert how.endswith("offsets of rounds 1, 2 (a straight line along it) predicts the target between the "
                        "rounds that bracket it")
    # with three rounds the offset's line is a least-squares fit; with a linear surrogate the prediction is
    # the least-squares line through the means (33, 38, 41 deg at u = 0.3, 0.39, 0.5 meet 36.6 at
    # u = 0.362), and the step stays between the closest bracketing rounds (0.3 and 0.39)
    r2 = dict(_round(2, _on_line(centre, box_spec, 0.39), 38.0), factor="soil-soil.surface_energy_j_m2")
    point, how, _ = line_step(job, [r0, r1, r2], box_spec)
    u = np.log(point["soil-soil.surface_energy_j_m2"] / box_spec["soil-soil.surface_energy_j_m2"][0]) / \
        np.log(box_spec["soil-soil.surface_energy_j_m2"][1] / box_spec["soil-soil.surface_energy_j_m2"][0])
    fit = np.polyfit([0.5, 0.3, 0.39], [41.0, 33.0, 38.0], 1)
    assert u == pytest.approx(round((36.6 - fit[1]) / fit[0] * 400) / 400, abs=1e-9) and "rounds 1, 2, 3" in how
    # both rounds below the target, the second (u = 0.3) closer: the line through them meets 36.6 at
    # u = -0.02, but the step goes at most one span (0.2) beyond the rounds, to u = 0.1
    r1_low = dict(r1, reference={"responses": {"angle_of_repose_deg": {"mean": 35.0}}})
    r0_low = dict(r0, reference={"responses": {"angle_of_repose_deg": {"mean": 34.0}}})
    point, how, _ = line_step(job, [r0_low, r1_low], box_spec)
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
    point, how, _ = pipeline.line_step(job, rounds, box_spec)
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
    point, how, _ = pipeline.line_step(job, rounds, box_spec)
    u = np.log(point[line] / box_spec[line][0]) / np.log(box_spec[line][1] / box_spec[line][0])
    fit = np.polyfit([0.5, 0.48, 0.46], [42.0, 40.4, 38.1], 1)
    assert u == pytest.approx(round((36.6 - fit[1]) / fit[0] * 400) / 400, abs=1e-9) and u < 0.46
    assert "a straight line through the reference means of rounds 1, 2, 3 predicts the target" in how
    # the same rounds reading below the target (34.0, 35.0, 36.0: rising towards it) go on past the third
    low = [dict(r, reference={"responses": {"angle_of_repose_deg": {"mean": m}}})
           for r, m in zip(rounds, (34.0, 35.0, 36.0))]
    point, _, _ = pipeline.line_step(job, low, box_spec)
    assert point[line] < _on_line(centre, box_spec, 0.46)[line]


@pytest.mark.slow
def test_a_campaign_resumed_with_more_reference_rounds_adds_rounds_and_redoes_nothing(tmp_path):
    def run(rounds):
        return calibrate_pipeline(preset="synthetic", factors=FACTORS, response="synthetic_angle_deg", target=36.6,
                                  tolerance=0.2, out=tmp_path, seed=1, workers=1, progress=False, reference_rounds=rounds,
                                  overrides=["synthetic.plug=true", f"synthetic.quick_offset_deg={OFFSET}"])
    first = run(1)
    assert len(first["rounds"]) == 1 and not first["calibrated"]  # 0.2 deg is finer than round 1 reads
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    second = run(2)
    assert len(second["rounds"]) == 2 and second["rounds"][0] == first["rounds"][0]
    added = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert added[:len(lines)] == lines  # every run of the first invocation reused, none redone
    assert sorted(json.loads(line)["record"]["run_id"] for line in added[len(lines):]) == ["ref1s0", "ref1s1", "ref1s2"]
    assert json.loads((tmp_path / "campaign.json").read_text())["reference_rounds"] == 2
