"""Sequential (Bayesian) calibration campaigns: runs-to-target on a synthetic funnel vs the CCD,
resume, parallel batches, missing responses, several responses, the registry and the CLI."""
import csv
import dataclasses
import json
import sys
import textwrap

import numpy as np
import pytest

from soil_dem.experiments import synthetic, virtual_test
from soil_dem.experiments.bayes import ResponseTarget, bayes_calibrate, parse_responses
from soil_dem.experiments.synthetic import (
    SYNTHETIC_FACTORS,
    synthetic_angle,
    synthetic_bayes_runs,
    synthetic_ccd_runs,
    synthetic_cohesion,
    synthetic_density,
)

ANGLE = [ResponseTarget("synthetic_angle_deg", 36.6, 0.5)]


def _rows(path):
    return list(csv.DictReader((path / "runs.csv").open()))


def test_response_parsing():
    r = parse_responses("angle_of_repose_deg=36.6:0.45, bulk_density_kg_m3=1622.5:20:2")
    assert [(x.name, x.target, x.tolerance, x.weight) for x in r] == [
        ("angle_of_repose_deg", 36.6, 0.45, 1.0), ("bulk_density_kg_m3", 1622.5, 20.0, 2.0)]
    for bad in ("a=1", "a=1:0", "a=x:1", "a=1:1,a=2:1", "a=1:1:-1", ""):
        with pytest.raises(ValueError, match="--responses"):
            parse_responses(bad)
    with pytest.raises(ValueError, match="not known"):
        bayes_calibrate(responses="no_such_thing=1:1", factors=SYNTHETIC_FACTORS, out="/tmp/never")


@pytest.mark.slow
def test_runs_to_target_on_the_synthetic_funnel_beats_the_ccd_at_the_same_budget(tmp_path):
    """Issue target: a verified 3-seed mean within 0.5 deg in <= 15 simulations (replicates and
    verification included), four factors, over several campaign seeds.  The CCD campaign code
    on the same function needs 27 design runs + 3 verification runs before it can claim anything."""
    results = [synthetic_bayes_runs(seed, tmp_path / f"b{seed}") for seed in (1, 2, 3)]
    reached = [r for r in results if r["calibrated"] and r["runs_to_target"] <= 15]
    assert len(reached) == 3, results
    for r in reached:  # the verified point really is close to the target (noise-free truth)
        assert abs(r["true_response_at_point"] - 36.6) < 0.8
        assert 0 < r["consistent_fraction"] < 0.5
    ccd = synthetic_ccd_runs(1, tmp_path / "ccd1")
    assert ccd["runs"] == 30  # 16 factorial + 8 axial + 3 centre + 3 verification
    assert ccd["runs"] > 15 >= max(r["runs_to_target"] for r in reached)


@pytest.mark.slow
def test_campaign_resumes_after_a_kill_without_redoing_runs(tmp_path, monkeypatch):
    out = tmp_path / "c"
    first = bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=out, seed=4,
                            budget=15, workers=1, progress=False)
    rows = _rows(out)
    proposals = (out / "proposals.json").read_text()
    assert len(rows) == first["runs"] <= 15
    assert {r["kind"] for r in rows} >= {"initial", "verification"}
    # "killed" in the middle of the last batch: its last two runs never made it to the run log
    lines = (out / "runs.jsonl").read_text().splitlines(keepends=True)
    (out / "runs.jsonl").write_text("".join(lines[:-2]))
    calls = []
    original = synthetic.synthetic_funnel
    monkeypatch.setattr(synthetic, "synthetic_funnel", lambda config: calls.append(1) or original(config))
    again = bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=out, seed=4,
                            budget=15, workers=1, progress=False)
    assert len(calls) == 2
    def same(table):
        return sorted(str({k: v for k, v in r.items() if k != "wall_s"}) for r in table)
    assert same(_rows(out)) == same(rows)
    assert (out / "proposals.json").read_text() == proposals
    assert again["calibrated"] == first["calibrated"] and again["runs"] == first["runs"]
    report = (out / "report.md").read_text()
    assert "consistent with the target" in report and "Verification" in report


@pytest.mark.slow
def test_parallel_batches_keep_all_workers_busy(tmp_path):
    out = tmp_path / "p"
    # a demanding verification threshold, so that there are search batches before the verification
    report = bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=out, seed=2,
                             budget=15, workers=2, verify_probability=0.999, progress=False)
    batches = json.loads((out / "proposals.json").read_text())["batches"]
    searches = [b for b in batches if b["kind"] == "search"]
    assert searches and all(len(b["runs"]) == 2 for b in searches)  # no batch leaves a worker idle
    assert batches[-1]["kind"] == "verification"  # the budget left is kept for one verification
    assert report["runs"] == len(_rows(out)) == 15
    assert len({r["run_id"] for r in _rows(out)}) == report["runs"]
    # a batch wider than the verification: the spare workers search meanwhile
    out = tmp_path / "wide"
    bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=out, seed=2,
                    budget=15, workers=1, batch=4, progress=False)
    batches = json.loads((out / "proposals.json").read_text())["batches"]
    first_verification = next(b for b in batches if b["kind"] == "verification")
    kinds = [r["kind"] for r in first_verification["runs"]]
    assert kinds == ["verification"] * 3 + ["search"]
    # 3 verification seeds on 2 workers, with budget to spare: one search run beside them, so no worker idles
    out = tmp_path / "two"
    bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=out, seed=2,
                    budget=30, workers=2, progress=False)
    batches = json.loads((out / "proposals.json").read_text())["batches"]
    first_verification = next(b for b in batches if b["kind"] == "verification")
    assert [r["kind"] for r in first_verification["runs"]] == ["verification"] * 3 + ["search"]


def test_the_fits_do_not_depend_on_the_order_runs_finished_in():
    from types import SimpleNamespace

    from soil_dem.experiments import bayes
    from soil_dem.stats import Box
    rng = np.random.default_rng(0)
    rows = [{"run_id": f"s{i:02d}", "test": "t", "status": "ok", "a": float(a), "b": float(b), "y": float(a + b)}
            for i, (a, b) in enumerate(rng.random((8, 2)))]
    plan = SimpleNamespace(prior=[], tests={"t": None}, keys=["a", "b"], targets=[ResponseTarget("y", 1.0, 0.1)],
                           box=Box.from_bounds([(0, 1), (0, 1)], ["a", "b"], [False, False]), test_of=lambda name: "t")
    # workers finish in any order: the run log's order must not reach the fits
    fits = [bayes._data(plan, SimpleNamespace(rows=order))[0]["y"] for order in (rows, rows[::-1], rows[3:] + rows[:3])]
    for x, y in fits[1:]:
        assert np.array_equal(x, fits[0][0]) and np.array_equal(y, fits[0][1])


@pytest.mark.slow
def test_missing_responses_are_a_constraint_and_an_all_plug_box_is_out_of_reach(tmp_path):
    # a plug region in a corner of the box: the campaign still calibrates (measured over seeds 1-10 with
    # scikit-learn 1.9.1: 9 of 10 within 15 runs, 8 of them with a plug run or two; which seed misses
    # changes with the libraries' versions, so three seeds, and two of them must calibrate)
    reports = [bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=tmp_path / f"some{seed}",
                               seed=seed, budget=15, workers=1, progress=False, overrides=["synthetic.plug=true"])
               for seed in (1, 2, 3)]
    assert sum(r["statuses"].get("plug", 0) for r in reports) >= 1
    assert sum(r["calibrated"] for r in reports) >= 2, [r["message"] for r in reports]
    # every run plugs (cohesive corner only): target out of reach, honestly
    plug_box = ("synthetic.restitution=0.12:0.40,synthetic.static_friction=0.21:0.25,"
                "synthetic.rolling_friction=0.22:0.30,synthetic.surface_energy_j_m2=0.25:0.3")
    out = tmp_path / "all"
    report = bayes_calibrate(factors=plug_box, responses=ANGLE, preset="synthetic", out=out, seed=1,
                             budget=12, workers=1, progress=False, overrides=["synthetic.plug=true"])
    assert not report["calibrated"] and report["runs"] == 12
    assert report["statuses"] == {"plug": 12}
    assert "target out of reach" in report["message"] and "none of the 12 runs" in report["message"]
    assert "NOT calibrated" in (out / "report.md").read_text()
    pts = np.array([[float(r[k]) for k in r if k.startswith("synthetic.")] for r in _rows(out)])
    assert len(np.unique(pts.round(9), axis=0)) >= 10  # it kept exploring the box


@pytest.mark.slow
def test_several_responses_narrow_the_consistent_set(tmp_path):
    u0 = np.array([[0.5, 0.4, 0.6, 0.3]])
    targets = [ResponseTarget("synthetic_angle_deg", round(float(synthetic_angle(u0)[0]), 2), 0.5),
               ResponseTarget("synthetic_density_kg_m3", round(float(synthetic_density(u0)[0]), 1), 8.0, 0.5),
               ResponseTarget("synthetic_cohesion_kpa", round(float(synthetic_cohesion(u0)[0]), 2), 0.3, 2.0)]
    out = tmp_path / "m"
    report = bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=targets, preset="synthetic", out=out, seed=1,
                             budget=30, workers=1, progress=False)
    rows = _rows(out)
    assert report["tests"] == ["synthetic-funnel", "synthetic-density", "synthetic-shear"]
    assert len(rows) == report["runs"] and len(rows) % 3 == 0
    assert {r["test"] for r in rows} == set(report["tests"])
    density_rows = [r for r in rows if r["test"] == "synthetic-density"]
    assert all(r["synthetic_density_kg_m3"] and not r["synthetic_angle_deg"] for r in density_rows)
    narrowing = report["narrowing"]
    alone = [r["fraction_of_box"] for r in narrowing if r["kind"] == "alone"]
    cumulative = [r["fraction_of_box"] for r in narrowing if r["kind"] == "cumulative"]
    assert len(alone) == 3 and len(cumulative) == 2
    assert cumulative[0] <= alone[0] and cumulative[1] <= cumulative[0] < max(alone)
    assert all(r["shrink_factor"] >= 1 for r in narrowing if r["kind"] == "cumulative")
    assert report["consistent_set"]["fraction_of_box"] == pytest.approx(cumulative[-1], abs=0.01)
    assert report["pareto_front_size"] >= 1
    text = (out / "report.md").read_text()
    assert "narrows the set" in text and "Pareto front" in text


@pytest.mark.slow
def test_responses_come_from_the_registry_and_a_new_test_plugs_in(tmp_path, monkeypatch):
    known = virtual_test.responses()
    assert known["bulk_density_kg_m3"] == "density"
    assert known["cohesion_kpa"] == known["friction_angle_deg"] == "shear"
    assert known["angle_of_repose_deg"] == "repose"
    # the real tests: every paper factor is a key of all three tests (checked before running)
    with pytest.raises(ValueError, match="need 30 runs with 3 test"):
        bayes_calibrate(responses="angle_of_repose_deg=36.6:0.5,bulk_density_kg_m3=1622.5:20,"
                                  "cohesion_kpa=5:1,friction_angle_deg=30:1", budget=1, out=tmp_path / "z")
    # a module that registers a VirtualTest is reached through the generic worker
    (tmp_path / "fake_density_test.py").write_text(textwrap.dedent("""
        from soil_dem.experiments.synthetic import synthetic_config, synthetic_density_test
        from soil_dem.experiments.virtual_test import VirtualTest, register

        def run(config, out_dir=None, record=None, progress=False):
            out = synthetic_density_test(config)
            return {"fake_density_kg_m3": out["synthetic_density_kg_m3"], "status": "ok", "wall_s": 0.0}

        TEST = register(VirtualTest(name="fake-density", help="a plug-in", responses=("fake_density_kg_m3",),
                                    default_config=synthetic_config, parse=lambda config: None, run=run,
                                    command=False))
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    import fake_density_test  # noqa: F401  (registers the test)
    try:
        report = bayes_calibrate(responses="fake_density_kg_m3=1560:6", factors=SYNTHETIC_FACTORS,
                                 out=tmp_path / "d", budget=15, workers=1, progress=False)
        assert report["runs"] <= 15 and report["observed"]["fake_density_kg_m3"]["valid"] == report["runs"]
        assert "consistent_set" in report
        assert {r["test"] for r in _rows(tmp_path / "d")} == {"fake-density"}
    finally:
        virtual_test.unregister("fake-density")
        sys.modules.pop("fake_density_test", None)
    with pytest.raises(ValueError, match="already belongs to the repose test"):
        virtual_test.register(dataclasses.replace(virtual_test.get("synthetic-funnel"), name="x",
                                                  responses=("angle_of_repose_deg",)))


@pytest.mark.slow
def test_cli_strategy_bayes_and_ccd_defaults_untouched(tmp_path, capsys):
    from soil_dem.experiments.cli import main
    out = tmp_path / "cli"
    code = main(["calibrate", "--strategy", "bayes", "--factors", SYNTHETIC_FACTORS, "--preset", "synthetic",
                 "--responses", "synthetic_angle_deg=36.6:0.5", "--workers", "1", "--budget", "15", "--seed", "3",
                 "--out", str(out), "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "calibrated" in printed and "consistent set" in printed
    assert json.loads((out / "campaign.json").read_text())["identity"]["strategy"] == "bayes"
    # the CCD refuses bayes-only options, and a bayes campaign refuses a CCD folder
    assert main(["calibrate", "--strategy", "ccd", "--budget", "10", "--out", str(tmp_path / "ccd")]) == 2
    ccd_dir = tmp_path / "ccd_folder"
    ccd_dir.mkdir()
    (ccd_dir / "runs.csv").write_text("run_id,kind,seed,status\n")
    (ccd_dir / "campaign.json").write_text(json.dumps({"design": "ccd"}))
    with pytest.raises(ValueError, match="another --out"):
        bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=ccd_dir, progress=False)
    with pytest.raises(ValueError, match="budget"):
        bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=tmp_path / "b",
                        budget=5, progress=False)


TINY = ["repose.apparatus=funnel", "particles.count=300", "particles.radii_m=[0.001]", "particles.mass_fractions=[1.0]",
        "funnel.top_diameter_m=0.04", "funnel.outlet_diameter_m=0.016", "funnel.height_m=0.02",
        "funnel.outlet_height_m=0.03", "plate.diameter_m=0.1", "run.max_time_s=0.6",
        "run.settle_hold_s=0.1", "soil-soil.surface_energy_j_m2=0", "soil-steel.static_friction=0.8",
        "simulation.time_step_s=2e-5"]


@pytest.mark.slow
def test_real_funnel_response_is_wired(tmp_path):
    out = tmp_path / "funnel"
    report = bayes_calibrate(factors="soil-soil.static_friction=0.3:0.9,soil-soil.rolling_friction=0.1:0.5",
                             target=25.0, tolerance=2.0, workers=1, out=out, overrides=TINY, budget=3, initial=2,
                             initial_replicates=0, verification_seeds=1, progress=False)
    rows = _rows(out)
    assert len(rows) == 3 and {r["test"] for r in rows} == {"repose"}
    assert {"test_status", "ended_by", "angle_of_repose_deg", "bond_number", "soil-soil.static_friction"} <= set(rows[0])
    assert all(r["test_status"] for r in rows)
    assert "message" in report and report["runs"] == 3
    assert (out / "report.md").exists() and (out / "verification.csv").exists()


def test_campaign_runs_on_a_local_dask_cluster(tmp_path):
    from distributed import LocalCluster
    out = tmp_path / "dask"
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        report = bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=ANGLE, preset="synthetic", out=out, seed=5,
                                 budget=10, workers=2, scheduler=cluster.scheduler_address, progress=False)
    assert report["runs"] == len(_rows(out)) <= 10
    assert all(r["status"] == "ok" for r in _rows(out))
