"""Campaign infrastructure: the crash-safe run log, retries, campaign identity and lock,
interrupts, dead workers, dask."""
import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from campaign_helpers import dies_once, flaky, square, threads_seen
from locations import REPO_ROOT, TESTS_DIR

from soil_dem.experiments.campaign import (
    MAX_ATTEMPTS,
    ORCHESTRATION,
    CampaignFolder,
    Interrupted,
    PlannedRun,
    RunLog,
    check_output_folder,
    code_fingerprint,
    execute,
    worker_threads,
)


def _specs(n=5):
    return [PlannedRun(f"r{k}", "design", k, {"x": float(k - 1)}) for k in range(n)]


def _csv(folder):
    return list(csv.DictReader((Path(folder) / "runs.csv").open()))


def test_run_log_resumes_without_redoing_and_retries_failures(tmp_path):
    log = RunLog.open(tmp_path, ["x"], [])
    execute(_specs()[:3], square, (0.5,), log, workers=1, progress=False)
    rows = _csv(tmp_path)
    assert [r["status"] for r in rows] == ["failed", "ok", "ok"]
    assert "negative x" in rows[0]["error"] and rows[2]["response"] == "1.5"
    assert rows[0]["attempt"] == str(MAX_ATTEMPTS)  # tried again at once, then kept as failed
    # "killed" after three runs: a new campaign on the same folder runs only the other two
    log = RunLog.open(tmp_path, ["x"], [])
    calls = []
    execute(_specs(), lambda spec, off: calls.append(spec.run_id) or square(spec, off), (0.5,), log,
            workers=1, progress=False)
    assert calls == ["r3", "r4"]
    assert len(_csv(tmp_path)) == 5


def test_a_run_that_failed_once_is_retried_and_kept(tmp_path):
    log = RunLog.open(tmp_path, ["x"], [])
    execute(_specs(3), flaky, (str(tmp_path),), log, workers=1, progress=False)
    rows = {r["run_id"]: r for r in _csv(tmp_path)}
    assert all(r["status"] == "ok" and r["attempt"] == "2" for r in rows.values())
    assert len(log.records) == 6  # both attempts of every run are in runs.jsonl


def test_a_cut_or_damaged_line_is_ignored_and_its_run_redone(tmp_path):
    specs = [PlannedRun(f"r{k}", "design", k, {"x": float(k)}) for k in range(4)]
    log = RunLog.open(tmp_path, ["x"], [])
    execute(specs, square, (0.0,), log, workers=1, progress=False)
    lines = (tmp_path / "runs.jsonl").read_text().splitlines(keepends=True)
    # r2's line has a number changed (a damaged disk block), r3's is cut (a crash mid-write)
    damaged = lines[2].replace('"x": 2.0', '"x": 7.0')
    assert damaged != lines[2]
    cut = lines[3][: len(lines[3]) // 2]
    (tmp_path / "runs.jsonl").write_text("".join(lines[:2]) + damaged + cut)
    log = RunLog.open(tmp_path, ["x"], [])
    assert log.damaged_lines == 2 and log.done() == {"r0", "r1"}
    calls = []
    execute(specs, lambda spec, off: calls.append(spec.run_id) or square(spec, off), (0.0,), log,
            workers=1, progress=False)
    assert calls == ["r2", "r3"]
    assert {r["run_id"]: float(r["x"]) for r in RunLog.open(tmp_path, ["x"], []).rows} == {
        "r0": 0.0, "r1": 1.0, "r2": 2.0, "r3": 3.0}


def test_campaign_identity_resumes_the_same_and_refuses_another(tmp_path):
    identity = {"strategy": "ccd", "factors": [{"key": "a", "low": 0, "high": 1}], "configs": {"t": {"x": 1}}}
    with CampaignFolder(tmp_path, identity):
        pass
    (tmp_path / "runs.jsonl").write_text("")
    with CampaignFolder(tmp_path, json.loads(json.dumps(identity))):  # the same settings: resumes
        pass
    other = {**identity, "factors": [{"key": "a", "low": 0, "high": 2}], "configs": {"t": {"x": 3}}}
    with pytest.raises(ValueError, match=r"holds another campaign \(it differs in: configs.t.x: 1 -> 3; "
                                         r"factors: .*give another --out"):
        CampaignFolder(tmp_path, other)
    record = json.loads((tmp_path / "campaign.json").read_text())
    assert record["identity"]["configs"] == {"t": {"x": 1}}  # the record of what ran is kept
    foreign = tmp_path / "old"
    foreign.mkdir()
    (foreign / "runs.csv").write_text("run_id,kind\n")
    with pytest.raises(ValueError, match="without a campaign identity"):
        CampaignFolder(foreign, identity)


def test_a_campaign_resumes_only_under_the_code_that_made_its_runs(tmp_path, monkeypatch):
    from soil_dem.experiments import campaign
    identity = {"strategy": "ccd", "configs": {"t": {"x": 1}}}
    with CampaignFolder(tmp_path, identity):
        pass
    assert json.loads((tmp_path / "campaign.json").read_text())["identity"]["code"] == code_fingerprint()
    (tmp_path / "runs.jsonl").write_text("")
    monkeypatch.setattr(campaign, "code_fingerprint", lambda: "0123456789abcdef")  # the engine was edited
    with pytest.raises(ValueError, match=r'holds another campaign \(it differs in: code: .* -> "0123456789abcdef"'):
        CampaignFolder(tmp_path, identity)


def test_a_campaign_records_its_library_versions_and_warns_when_resumed_under_others(tmp_path, monkeypatch):
    import re
    import warnings

    import numpy as np

    from soil_dem.experiments import campaign
    identity = {"strategy": "ccd", "configs": {"t": {"x": 1}}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a new campaign, and one resumed under the same versions: no warning
        with CampaignFolder(tmp_path, identity):
            pass
        with CampaignFolder(tmp_path, identity):
            pass
    record = json.loads((tmp_path / "campaign.json").read_text())
    assert record["libraries"] == campaign.library_versions() and "resumed_with_libraries" not in record
    assert record["libraries"]["numpy"] == np.__version__ and set(record["libraries"]) == set(campaign.NUMERICAL_LIBRARIES)
    updated = dict(record["libraries"], numpy="9.9.9")
    monkeypatch.setattr(campaign, "library_versions", lambda: updated)
    with pytest.warns(campaign.LibraryChangeWarning, match=re.escape(f"numpy {np.__version__} -> 9.9.9") + ".*finished runs are kept"):
        with CampaignFolder(tmp_path, identity):  # resumed, not refused
            pass
    record = json.loads((tmp_path / "campaign.json").read_text())
    assert record["libraries"]["numpy"] == np.__version__ and record["resumed_with_libraries"] == [updated]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # that set is on record now: warned once
        with CampaignFolder(tmp_path, identity):
            pass
    assert json.loads((tmp_path / "campaign.json").read_text())["resumed_with_libraries"] == [updated]


def test_the_code_fingerprint_follows_the_engine_and_the_virtual_tests_not_the_orchestration(tmp_path):
    import shutil

    import soil_dem
    import soil_dem.experiments as experiments
    engine, tests = tmp_path / "soil_dem", tmp_path / "experiments"
    shutil.copytree(Path(soil_dem.__file__).parent, engine, ignore=shutil.ignore_patterns("__pycache__", "experiments"))
    shutil.copytree(Path(experiments.__file__).parent, tests, ignore=shutil.ignore_patterns("__pycache__"))
    base = code_fingerprint(engine, tests)
    assert base == code_fingerprint()  # by relative path: the copy is the same code
    assert "pipeline.py" in ORCHESTRATION and "cylinder.py" not in ORCHESTRATION
    for edited in (tests / "pipeline.py", tests / "lab" / "__init__.py"):  # plans and reduces, runs nothing
        edited.write_text(edited.read_text() + "\n# edited\n")
        assert code_fingerprint(engine, tests) == base
    for edited in (tests / "cylinder.py", engine / "contact" / "jkr.py"):
        before = edited.read_text()
        edited.write_text(before + "\n# edited\n")
        assert code_fingerprint(engine, tests) != base, edited
        edited.write_text(before)
    (tests / "new_test.py").write_text("# a new virtual test module\n")
    assert code_fingerprint(engine, tests) != base


def test_a_finished_run_is_reused_only_at_the_point_it_was_made(tmp_path):
    log = RunLog.open(tmp_path, ["x"], [])
    execute(_specs(3)[1:], square, (0.0,), log, workers=1, progress=False)
    moved = [PlannedRun("r1", "design", 1, {"x": 0.5}), PlannedRun("r2", "design", 2, {"x": 1.0})]
    with pytest.raises(ValueError, match=r"run r1 is held at \(x = 0.0, seed 1, kind design\) but this campaign "
                                         r"plans it at \(x = 0.5, seed 1, kind design\).*another --out"):
        execute(moved, square, (0.0,), RunLog.open(tmp_path, ["x"], []), workers=1, progress=False)
    reseeded = [PlannedRun("r1", "design", 7, {"x": 0.0})]
    with pytest.raises(ValueError, match="seed 7"):
        execute(reseeded, square, (0.0,), RunLog.open(tmp_path, ["x"], []), workers=1, progress=False)
    calls = []
    execute(_specs(4)[1:], lambda spec, off: calls.append(spec.run_id) or square(spec, off), (0.0,),
            RunLog.open(tmp_path, ["x"], []), workers=1, progress=False)
    assert calls == ["r3"]  # the same plan: r1 and r2 reused


@pytest.mark.slow
def test_a_folder_in_use_is_refused(tmp_path):
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO_ROOT)!r})
        from soil_dem.experiments.campaign import CampaignFolder
        with CampaignFolder({str(tmp_path)!r}, {{"a": 1}}):
            print("locked", flush=True)
            time.sleep(30)
    """)
    holder = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(ValueError, match=r"is in use by another campaign \(pid \d+\)"):
            CampaignFolder(tmp_path, {"a": 1})
    finally:
        holder.kill()
        holder.wait()
    with CampaignFolder(tmp_path, {"a": 1}):  # the lock went with the process
        pass


def test_output_folder_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        check_output_folder(tmp_path / "f")
    with pytest.raises(ValueError, match="lies under the file"):
        check_output_folder(tmp_path / "f" / "sub")


def test_workers_share_the_cores_out(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert [worker_threads(w) for w in (1, 2, 3, 8, 16)] == [8, 4, 2, 1, 1]
    monkeypatch.undo()
    monkeypatch.delenv("SOIL_DEM_THREADS", raising=False)
    log = RunLog.open(tmp_path, ["x"], [])
    execute(_specs(2), threads_seen, (), log, workers=2, progress=False)
    assert [float(r["response"]) for r in _csv(tmp_path)] == [float(worker_threads(2))] * 2


def test_fewer_runs_than_workers_share_all_the_cores(tmp_path, monkeypatch):
    # the lone last run of a round (3 reference seeds on 2 workers, say) is not left on one core
    monkeypatch.delenv("SOIL_DEM_THREADS", raising=False)
    log = RunLog.open(tmp_path, ["x"], [])
    execute(_specs(1), threads_seen, (), log, workers=2, progress=False)
    assert [float(r["response"]) for r in _csv(tmp_path)] == [float(worker_threads(1))]
    assert worker_threads(1) == max(1, os.cpu_count() or 1)


@pytest.mark.slow
def test_a_dead_worker_costs_only_its_run_which_is_retried(tmp_path):
    log = RunLog.open(tmp_path, ["x"], [])
    execute(_specs(4), dies_once, (str(tmp_path),), log, workers=2, progress=False)
    rows = {r["run_id"]: r for r in _csv(tmp_path)}
    assert set(rows) == {"r0", "r1", "r2", "r3"} and all(r["status"] == "ok" for r in rows.values())
    first = [r for r in log.records if r["run_id"] == "r1"][0]
    assert first["status"] == "failed" and "worker process running it died" in first["error"]
    assert rows["r1"]["attempt"] == "2"
    # a run in flight beside it when the pool broke may need a second attempt; none needs more
    assert all(int(r["attempt"]) <= 2 for r in rows.values())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead too
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return True


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_main_process_stops_the_campaign_and_its_workers(tmp_path, sig):
    script = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(TESTS_DIR)!r}, {str(REPO_ROOT)!r}]
        from campaign_helpers import pid_then_sleep
        from soil_dem.experiments.campaign import Interrupted, RunLog, PlannedRun, execute
        log = RunLog.open({str(tmp_path)!r}, ["x"], [])
        specs = [PlannedRun(f"r{{k}}", "design", k, {{"x": float(k)}}) for k in range(4)]
        try:
            execute(specs, pid_then_sleep, ({str(tmp_path)!r},), log, workers=2, progress=False)
        except Interrupted as exc:
            print(exc, flush=True)
            sys.exit(130)
    """)
    main = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 60
    while len(list(tmp_path.glob("pid-*"))) < 2 and time.time() < deadline:
        time.sleep(0.2)
    pids = [int(p.read_text()) for p in tmp_path.glob("pid-*")]
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    start = time.time()
    main.send_signal(sig)  # to the main process alone, as `timeout` or a batch scheduler does
    out, err = main.communicate(timeout=30)
    assert time.time() - start < 15
    assert main.returncode == 130, err
    assert "interrupted" in out and "run the same command again to resume" in out
    assert "Traceback" not in err
    time.sleep(1.0)
    assert not any(_alive(p) for p in pids)


@pytest.mark.slow
def test_workers_end_when_the_main_process_is_killed(tmp_path):
    script = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(TESTS_DIR)!r}, {str(REPO_ROOT)!r}]
        from campaign_helpers import pid_then_sleep
        from soil_dem.experiments.campaign import RunLog, PlannedRun, execute
        log = RunLog.open({str(tmp_path)!r}, ["x"], [])
        execute([PlannedRun("r0", "design", 0, {{"x": 0.0}}), PlannedRun("r1", "design", 1, {{"x": 1.0}})],
                pid_then_sleep, ({str(tmp_path)!r},), log, workers=2, progress=False)
    """)
    main = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while len(list(tmp_path.glob("pid-*"))) < 2 and time.time() < deadline:
        time.sleep(0.2)
    pids = [int(p.read_text()) for p in tmp_path.glob("pid-*")]
    assert len(pids) == 2
    main.kill()
    main.wait()
    deadline = time.time() + 10
    while any(_alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(_alive(p) for p in pids)


def test_progress_reports_runs_in_flight(tmp_path):
    import io

    from soil_dem.experiments.campaign import _Bar
    stream = io.StringIO()
    bar = _Bar(10, 3, "runs", True, lambda: "best 35.1", stream=stream)
    bar.running = [(0.4, "fill"), (None, "starting")]
    bar.show(force=True)
    text = stream.getvalue().splitlines()[-1]
    assert "3/10 runs" in text and "2 running (fill 40 %, starting)" in text and "best 35.1" in text
    assert "\r" not in stream.getvalue()  # plain lines when not on a terminal


def test_campaign_runs_on_a_local_dask_cluster(tmp_path):
    from distributed import LocalCluster
    log = RunLog.open(tmp_path, ["x"], [])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        execute(_specs(), square, (0.0,), log, scheduler=cluster.scheduler_address, progress=False)
    got = {r["run_id"]: r["response"] for r in _csv(tmp_path)}
    assert got == {"r0": "", "r1": "0.0", "r2": "1.0", "r3": "4.0", "r4": "9.0"}


@pytest.mark.slow
def test_a_bogus_scheduler_is_a_clear_error(tmp_path):
    log = RunLog.open(tmp_path, ["x"], [])
    start = time.time()
    with pytest.raises(ValueError, match="--scheduler tcp://127.0.0.1:1: cannot reach a dask scheduler"):
        execute(_specs(), square, (0.0,), log, scheduler="tcp://127.0.0.1:1", progress=False)
    assert time.time() - start < 25


def test_interrupted_is_a_keyboard_interrupt():
    assert issubclass(Interrupted, KeyboardInterrupt)
