"""Running many virtual tests: a campaign folder, a crash-safe run log, local / dask executors.

* **Folder** (:class:`CampaignFolder`): ``campaign.json`` holds the campaign's *identity*, a
  fingerprint of everything that changes a run (strategy, factors and ranges, responses and
  targets, the resolved configuration of every test -- preset materials, fidelity and ``--set``
  values included --, replicates, design, the package version, and the fingerprint of the code a
  run's result depends on: :func:`code_fingerprint`).  Opening a folder with the same identity
  resumes it; any other identity is refused, naming what differs.  A resumed campaign reuses a
  finished run only where the log holds it at the point, seed and kind the campaign plans for
  its id (else it is refused: the code that plans the runs changed).  ``campaign.json`` also
  records the versions of the numerical libraries (:data:`NUMERICAL_LIBRARIES`) the runs were
  made with; a campaign resumed under other versions goes on, with a
  :class:`LibraryChangeWarning` and the new versions added to the record, since the same seed
  then gives another realisation of a chaotic heap (measured: the main job's screen runs read
  37.47 against 33.85 deg at the same point and seed after a numpy update).  A lock
  (``.lock``, released when the process ends, however it ends) keeps a second process out.
* **Run log** (:class:`RunLog`): ``runs.jsonl`` gets one line per finished attempt, written and
  fsynced at once, each with a CRC32 of its record; a line cut by a crash (or damaged) fails
  its check and is ignored, so that run is redone.  ``runs.csv`` is the same table for people
  (the latest attempt of every run), rewritten atomically.  Failed runs are retried on resume
  and within a campaign up to ``MAX_ATTEMPTS`` attempts, then kept as failed with their error.
* **Execution** (:func:`execute`): in this process, in a pool of worker processes, or on a
  dask.distributed cluster.  Workers report their progress (phase and simulated time), shown
  with the runs done, the caller's status (e.g. the best point so far) and an ETA.  Ctrl-C,
  SIGINT or SIGTERM stop the campaign within seconds: finished runs are kept, the workers are
  ended and :class:`Interrupted` says how to resume.  A worker that dies (killed, out of memory)
  costs only its own run, which is recorded as failed and retried; workers end when the main
  process dies.  (A pool whose worker dies ends its other workers too: their runs in flight are
  recorded as failed attempts as well and retried.)
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

from soil_dem.config import apply_overrides
from soil_dem.io_utils import atomic_write_json, atomic_write_text, json_default

BASE_COLUMNS = ["run_id", "kind", "seed", "status", "response", "wall_s", "error"]
ENGINE_COLUMNS = ["threads", "driver", "precision"]  # what a run's simulations ran on (a seed's result depends on them)
TEST_KEY = "_test"  # key of PlannedRun.point naming the virtual test (not a configuration key)
MAX_ATTEMPTS = 3  # a failed run is tried this often in all (resumes included)
POLL_S = 1.0  # how often the main process looks at its workers


class Interrupted(KeyboardInterrupt):
    """The campaign was stopped (Ctrl-C, SIGINT, SIGTERM); the message says how to resume."""


@dataclass(frozen=True)
class PlannedRun:
    run_id: str
    kind: str  # "design", "verification", ...
    seed: int
    point: dict  # configuration key -> value


# ---- the folder ----------------------------------------------------------------------------------

def check_output_folder(path: str | Path, option: str = "--out") -> Path:
    """Refuse an output folder that is a file or lies under one (before any work is done)."""
    path = Path(path)
    for part in (path, *path.parents):
        if part.exists() and not part.is_dir():
            where = "is a file" if part == path else f"lies under the file {part}"
            raise ValueError(f"{option} {path} {where}; give a folder")
    return path


NUMERICAL_LIBRARIES = ("numpy", "scipy", "scikit-learn", "statsmodels", "pandas", "taichi")


class LibraryChangeWarning(UserWarning):
    """A campaign resumed under other versions of the numerical libraries than its runs had."""


def library_versions() -> dict:
    """{distribution: version} of :data:`NUMERICAL_LIBRARIES` in this process (None if absent)."""
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for name in NUMERICAL_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("soil-dem")
    except Exception:  # not installed (a checkout on sys.path)
        return "unknown"


# Modules of soil_dem.experiments that plan campaigns, reduce lab data and write reports but do not
# change a virtual test's result.  Everything else in the package (the engine, the virtual tests and
# their helpers, a new test module too) is the code a run's result depends on.
ORCHESTRATION = frozenset({"__init__.py", "bayes.py", "bench_command.py", "calibrate.py", "calibrate_command.py",
                           "campaign.py", "cli.py", "export_command.py", "lammps_decks.py", "pipeline.py",
                           "plotting.py", "repose_study.py", "rsm_analysis.py", "rsm_command.py"})


def code_fingerprint(engine_dir: str | Path | None = None, experiments_dir: str | Path | None = None) -> str:
    """A hash of the source of the code a run's result depends on: every module of the engine
    (``soil_dem``) and of ``soil_dem.experiments`` except :data:`ORCHESTRATION` and the lab
    reduction (``lab/``), by path relative to its package (the same in a checkout and a wheel)."""
    import hashlib
    if engine_dir is None or experiments_dir is None:
        import soil_dem
        import soil_dem.experiments as experiments
        engine_dir, experiments_dir = Path(soil_dem.__file__).parent, Path(experiments.__file__).parent
    engine_dir, experiments_dir = Path(engine_dir).resolve(), Path(experiments_dir).resolve()
    files = [("soil_dem/" + p.relative_to(engine_dir).as_posix(), p) for p in engine_dir.rglob("*.py")
             if experiments_dir not in p.resolve().parents]
    files += [("experiments/" + rel, p) for p in experiments_dir.rglob("*.py")
              if (rel := p.relative_to(experiments_dir).as_posix()) not in ORCHESTRATION and not rel.startswith("lab/")]
    digest = hashlib.sha256()
    for name, path in sorted(files):
        digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def _canonical(value):
    return json.loads(json.dumps(value, sort_keys=True, default=json_default))


def _differences(old, new, path: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            where = f"{path}.{key}" if path else str(key)
            if key not in old:
                out.append(f"{where} (new)")
            elif key not in new:
                out.append(f"{where} (no longer given)")
            else:
                out += _differences(old[key], new[key], where)
        return out
    if old != new:
        return [f"{path}: {json.dumps(old, default=json_default)[:60]} -> "
                f"{json.dumps(new, default=json_default)[:60]}"]
    return []


class CampaignFolder:
    """The output folder of one campaign: identity check, lock, run log."""

    def __init__(self, path: str | Path, identity: dict, description: dict | None = None):
        self.path = check_output_folder(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = self._take_lock()
        try:
            self.identity = _canonical(dict(identity, soil_dem_version=_version(), code=code_fingerprint()))
            self.fingerprint = f"{zlib.crc32(json.dumps(self.identity, sort_keys=True).encode()):08x}"
            self._check_identity()
            atomic_write_json(self.path / "campaign.json", {
                "identity": self.identity, "fingerprint": self.fingerprint, **self._libraries(),
                **(description or {})})
        except BaseException:
            self.close()
            raise

    def _libraries(self) -> dict:
        """The record's library versions: those the campaign started with, and every other set
        it was resumed with (warning once per new set)."""
        now = library_versions()
        try:
            old = json.loads((self.path / "campaign.json").read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            old = {}
        first = old.get("libraries") or now
        later = list(old.get("resumed_with_libraries", []))
        if now != first and now not in later:
            changed = ", ".join(f"{k} {first.get(k)} -> {now.get(k)}" for k in now if first.get(k) != now.get(k))
            import warnings
            warnings.warn(f"{self.path}: its runs were made with other library versions ({changed}); finished runs "
                          "are kept, new ones are made with these, and the same seed may give another "
                          "realisation of a chaotic heap than it did then", LibraryChangeWarning, stacklevel=3)
            later.append(now)
        return {"libraries": first, **({"resumed_with_libraries": later} if later else {})}

    def _take_lock(self):
        import fcntl
        handle = open(self.path / ".lock", "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise ValueError(f"{self.path} is in use by another campaign ({holder}); wait for it to "
                             "finish or give another --out") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}\n")
        handle.flush()
        return handle

    def _check_identity(self) -> None:
        previous = self.path / "campaign.json"
        has_runs = (self.path / "runs.jsonl").exists() or (self.path / "runs.csv").exists()
        if not previous.exists():
            if has_runs:
                raise ValueError(f"{self.path} holds runs without a campaign identity (made by another "
                                 "version of soil_dem or by hand); give another --out")
            return
        try:
            old = json.loads(previous.read_text()).get("identity")
        except (json.JSONDecodeError, UnicodeDecodeError):
            old = None
        if old is None:
            if has_runs:
                raise ValueError(f"{previous} has no readable campaign identity; give another --out")
            return
        if old != self.identity:
            diff = _differences(old, self.identity)
            shown = "; ".join(diff[:6]) + (f"; and {len(diff) - 6} more" if len(diff) > 6 else "")
            raise ValueError(f"{self.path} holds another campaign (it differs in: {shown}); rerun with the "
                             f"same settings to resume it, or give another --out to start afresh")

    def run_log(self, factor_keys: list, extra_keys: list) -> "RunLog":
        log = RunLog.open(self.path, factor_keys, extra_keys)
        if log.records:
            log.write_table()  # runs.csv in this campaign's columns, also when nothing is left to run
        return log

    def close(self) -> None:
        if self._lock is not None:
            self._lock.close()  # closing the file releases the lock
            self._lock = None

    def __enter__(self) -> "CampaignFolder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- the run log ---------------------------------------------------------------------------------

def _record_line(record: dict) -> str:
    body = json.dumps(record, sort_keys=True, default=json_default, allow_nan=False)
    return json.dumps({"crc32": zlib.crc32(body.encode()), "record": json.loads(body)}, sort_keys=True) + "\n"


def _read_line(line: str) -> dict | None:
    """The record of one run-log line, or None when the line is cut or damaged."""
    if not line.endswith("\n"):
        return None
    try:
        item = json.loads(line)
        record = item["record"]
        body = json.dumps(record, sort_keys=True, allow_nan=False)
        return record if zlib.crc32(body.encode()) == item["crc32"] else None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        return None


@dataclass
class RunLog:
    """Every finished attempt of every run (``runs.jsonl``) and the latest one per run as
    :attr:`rows` (also ``runs.csv``).  A record holds the run's id, kind, seed, status, factor
    values, response, wall time, error, the extra columns and its attempt number."""

    folder: Path
    factor_keys: list
    extra_keys: list = field(default_factory=list)
    records: list = field(default_factory=list)
    damaged_lines: int = 0

    @classmethod
    def open(cls, folder: str | Path, factor_keys: list, extra_keys: list) -> "RunLog":
        log = cls(Path(folder), list(factor_keys), list(dict.fromkeys(extra_keys)))
        if log.path.exists():
            with log.path.open(encoding="utf-8", errors="replace", newline="") as handle:
                for line in handle:
                    record = _read_line(line)
                    if record is None:
                        log.damaged_lines += 1
                    else:
                        log.records.append(record)
            if log.damaged_lines and log.path.read_bytes()[-1:] not in (b"\n", b""):
                with log.path.open("a") as handle:  # end the cut line: the next one starts clean
                    handle.write("\n")
        return log

    @property
    def path(self) -> Path:
        return self.folder / "runs.jsonl"

    @property
    def columns(self) -> list:
        return BASE_COLUMNS[:4] + self.factor_keys + BASE_COLUMNS[4:] + ["attempt"] + [
            k for k in self.extra_keys if k not in BASE_COLUMNS and k not in self.factor_keys] + [
            k for k in ENGINE_COLUMNS if k not in self.extra_keys]

    @property
    def rows(self) -> list:
        latest: dict = {}
        for record in self.records:
            latest[record["run_id"]] = record
        return list(latest.values())

    def attempts(self, run_id: str) -> int:
        return sum(1 for r in self.records if r["run_id"] == run_id)

    def done(self, max_attempts: int = MAX_ATTEMPTS) -> set:
        """Runs that need no more attempts: finished, or failed ``max_attempts`` times."""
        out = set()
        for row in self.rows:
            if row["status"] != "failed" or self.attempts(row["run_id"]) >= max_attempts:
                out.add(row["run_id"])
        return out

    def append(self, spec: PlannedRun, outcome: dict) -> dict:
        record = {"run_id": spec.run_id, "kind": spec.kind, "seed": spec.seed,
                  "status": outcome.get("status", "failed"), "response": _cell(outcome.get("response")),
                  "wall_s": _cell(outcome.get("wall_s")), "error": str(outcome.get("error") or ""),
                  "attempt": self.attempts(spec.run_id) + 1}
        record.update({k: _cell(spec.point.get(k)) for k in self.factor_keys})
        record.update({k: _cell(outcome.get(k)) for k in self.extra_keys if k not in record})
        record.update({k: _cell(outcome[k]) for k in ENGINE_COLUMNS if k in outcome and k not in record})
        line = _record_line(record)
        with self.path.open("a", encoding="utf-8") as handle:
            handle.write(line)
            handle.flush()
            os.fsync(handle.fileno())
        self.records.append(_read_line(line))
        self.write_table()
        return record

    def write_table(self) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns, lineterminator="\n", extrasaction="ignore")
        writer.writeheader()
        writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in self.rows)
        atomic_write_text(self.folder / "runs.csv", buffer.getvalue())

    def of_kind(self, kind: str) -> list:
        return [row for row in self.rows if row["kind"] == kind]


def _cell(value):
    """A value as the run log keeps it: numbers, strings, booleans; None for missing/non-finite."""
    if value is None:
        return None
    if isinstance(value, bool) or isinstance(value, (int, str)):
        return value
    try:
        number_ = float(value)
    except (TypeError, ValueError):
        return str(value)
    return number_ if math.isfinite(number_) else None


def number(text) -> float:
    """A run-log cell as a float (NaN when empty or not a number)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        return math.nan
    return value


# ---- which tests a campaign runs ---------------------------------------------------------------------

def _split_overrides(overrides, tests) -> dict:
    """``--set KEY=VALUE`` for every test, ``--set TEST:KEY=VALUE`` for one."""
    scoped = {t: [] for t in tests}
    for item in overrides or []:
        key, sep, value = item.partition("=")
        test, colon, rest = key.partition(":")
        if colon and sep:
            if test.strip() not in scoped:
                raise ValueError(f"--set {item!r}: {test.strip()!r} is not a test of this campaign "
                                 f"({', '.join(scoped)})")
            scoped[test.strip()].append(f"{rest.strip()}={value}")
        else:
            for t in scoped:
                scoped[t].append(item)
    return scoped


def plan_tests(responses: list, factors: list, *, fidelity: str, preset: str, overrides=None,
               seed: int = 1) -> dict:
    """The virtual tests a campaign needs for ``responses``, in order: test name ->
    (``VirtualTest``, base configuration, the responses it gives).  Every factor must be a
    configuration key of every test and both its ends valid (checked here, before any run)."""
    from . import virtual_test
    tests = {}
    for response in responses:
        test = virtual_test.for_response(response)
        tests.setdefault(test.name, (test, []))[1].append(response)
    scoped = _split_overrides(overrides, list(tests))
    plan = {}
    for name, (test, keys) in tests.items():
        base = test.default_config(fidelity, preset, scoped[name], seed)
        test.parse(base)
        for factor in factors:
            for value in (factor.low, factor.high):
                test.parse(apply_overrides(base, {factor.key: value}))
        plan[name] = (test, base, tuple(keys))
    return plan


def test_worker(spec: PlannedRun, plan: dict) -> dict:
    """One run of a virtual test at a point (runs in a worker process).  ``spec.point`` names
    the test (:data:`TEST_KEY`) and holds configuration overrides; ``plan`` maps each test name
    to (``VirtualTest``, base configuration, the response keys the campaign needs)."""
    name = spec.point[TEST_KEY]
    test, base, keys = plan[name]
    config = apply_overrides(base, {k: v for k, v in spec.point.items() if k != TEST_KEY})
    config["seed"] = spec.seed
    outcome = test.outcome(test.run(config, progress=False), keys)
    outcome["test"] = name
    return outcome


def guarded(worker: Callable, spec: PlannedRun, *args) -> dict:
    """Run ``worker(spec, *args)``; an exception becomes a 'failed' outcome with its error."""
    start = time.perf_counter()
    try:
        outcome = worker(spec, *args)
    except Exception as exc:  # recorded, never fatal for the campaign
        outcome = {"status": "failed", "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500],
                   "traceback": traceback.format_exc()}
    outcome.setdefault("wall_s", time.perf_counter() - start)
    return outcome


# ---- execution -------------------------------------------------------------------------------------

def worker_threads(workers: int) -> int:
    """CPU threads for each of ``workers`` local worker processes: the cores shared out, at least one."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _worker_start(parent_pid: int, threads: int) -> None:
    """In each worker process: Ctrl-C belongs to the main process, the worker ends when the
    main process is gone (killed with SIGKILL, say), and its simulations use ``threads`` CPU
    threads (the cores shared among the workers; ``SOIL_DEM_THREADS`` set by the user wins)."""
    os.environ.setdefault("SOIL_DEM_THREADS", str(threads))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def tracked(status_dir: str, worker: Callable, spec: PlannedRun, *args) -> dict:
    """:func:`guarded` that leaves ``status_dir/<run_id>.json`` while it runs: the worker's pid
    and its progress (see :func:`soil_dem.experiments.common.report_progress_to`)."""
    from .common import report_progress_to
    marker = Path(status_dir) / f"{spec.run_id}.json"
    atomic_write_json(marker, {"pid": os.getpid(), "started": time.time()})
    try:
        with report_progress_to(marker):
            return guarded(worker, spec, *args)
    finally:
        marker.unlink(missing_ok=True)


class _Bar:
    """``[#####-----] 12/84 runs, 2 running (fill 40 %, heap 12 %), <status>, ETA 31 min``."""

    def __init__(self, total: int, done: int, label: str, enabled: bool, status: Callable | None,
                 stream=None):
        self.total, self.done, self.label, self.enabled, self.status = total, done, label, enabled, status
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = 1.0 if self.tty else 30.0
        self.start_done, self.start = done, time.perf_counter()
        self.last = -math.inf
        self.running: list = []
        self.show(force=True)

    def show(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (now - self.last < self.every and not force):
            return
        self.last = now
        width = 30
        fractions = [f for f, _ in self.running if f is not None]
        progress = self.done + sum(fractions)
        filled = int(width * progress / max(self.total, 1))
        new = progress - self.start_done
        elapsed = now - self.start
        finished = self.done - self.start_done
        if finished >= 1:  # from the pace of finished runs: a run's phases report their own percent
            eta = elapsed / finished * (self.total - self.done)
        else:  # before the first run ends, from the runs in flight
            eta = elapsed / new * (self.total - progress) if new > 0.05 else math.nan
        text = f"[{'#' * filled}{'-' * (width - filled)}] {self.done}/{self.total} {self.label}"
        if self.running:
            text += f", {len(self.running)} running (" + ", ".join(
                phase if f is None else f"{phase} {100 * f:.0f} %" for f, phase in self.running) + ")"
        if self.status is not None:
            extra = self.status()
            text += f", {extra}" if extra else ""
        text += f", ETA {eta / 60:5.1f} min" if math.isfinite(eta) else ", ETA ?"
        if self.tty:
            print(f"\r{text} ", end="", file=self.stream, flush=True)
        else:
            print(text, file=self.stream, flush=True)

    def tick(self) -> None:
        self.done += 1
        self.show(force=True)

    def finish(self) -> None:
        if self.enabled and self.tty:
            print(file=self.stream)


def _poll(status_dir: Path, run_ids) -> list:
    """(fraction, phase) of every run in flight, from its status file."""
    out = []
    for run_id in run_ids:
        try:
            info = json.loads((status_dir / f"{run_id}.json").read_text())
        except (OSError, json.JSONDecodeError):
            continue
        out.append((info.get("fraction"), str(info.get("phase", "starting"))[:24]))
    return out


class _Signals:
    """SIGTERM (and SIGINT sent to the main process alone) stop the campaign like Ctrl-C."""

    def __enter__(self):
        self.saved = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.saved[sig] = signal.signal(sig, self._raise)
        return self

    @staticmethod
    def _raise(signum, frame):
        raise KeyboardInterrupt

    def __exit__(self, *exc):
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)


def execute(specs: list, worker: Callable, args: tuple, log: RunLog, *, workers: int = 1,
            scheduler: str | None = None, progress: bool = True, label: str = "runs",
            status: Callable | None = None, max_attempts: int = MAX_ATTEMPTS) -> None:
    """Run every spec that ``log`` does not hold as done, record each as it finishes, retry
    failures up to ``max_attempts`` attempts in all.  ``status()`` adds the caller's text to the
    progress line.  Raises :class:`Interrupted` when stopped by a signal."""
    if workers < 1:
        raise ValueError(f"--workers {workers}: must be >= 1")
    done = log.done(max_attempts)
    _check_reused(specs, log, done)
    pending = [s for s in specs if s.run_id not in done]
    bar = _Bar(len(specs), len(specs) - len(pending), label, progress, status)
    try:
        with _Signals():
            if scheduler:
                _run_dask(pending, worker, args, log, scheduler, bar, max_attempts)
            elif workers <= 1:
                _run_here(pending, worker, args, log, bar, max_attempts)
            else:
                _run_pool(pending, worker, args, log, workers, bar, max_attempts)
    except KeyboardInterrupt:
        bar.finish()
        kept = len(log.done(max_attempts))
        raise Interrupted(f"interrupted: the {kept} finished runs are kept in {log.folder}; run the same "
                          "command again to resume") from None
    bar.finish()


def _check_reused(specs: list, log: RunLog, done: set) -> None:
    """Refuse to reuse a finished run that the log holds at another point, seed or kind than
    the campaign now plans for its id."""
    rows = {row["run_id"]: row for row in log.rows}
    for spec in specs:
        row = rows.get(spec.run_id)
        if spec.run_id not in done or row is None:
            continue
        keys = [k for k in log.factor_keys if k in spec.point]
        held = {k: row.get(k) for k in keys}
        planned = {k: _cell(spec.point[k]) for k in keys}
        if held != planned or row.get("seed") != spec.seed or row.get("kind") != spec.kind:
            raise ValueError(f"{log.folder}: run {spec.run_id} is held at ({_where(held, row.get('seed'), row.get('kind'))}) "
                             f"but this campaign plans it at ({_where(planned, spec.seed, spec.kind)}): the code "
                             "that plans the runs has changed since; give another --out to start afresh")


def _where(point: dict, seed, kind) -> str:
    return ", ".join(f"{k} = {v}" for k, v in point.items()) + f", seed {seed}, kind {kind}"


def _retry(spec: PlannedRun, outcome: dict, log: RunLog, max_attempts: int) -> bool:
    return outcome.get("status") == "failed" and log.attempts(spec.run_id) < max_attempts


def _run_here(pending, worker, args, log, bar, max_attempts) -> None:
    for spec in pending:
        while True:
            outcome = guarded(worker, spec, *args)
            log.append(spec, outcome)
            if not _retry(spec, outcome, log, max_attempts):
                break
        bar.tick()


def _run_pool(pending, worker, args, log, workers, bar, max_attempts) -> None:
    status_dir = log.folder / ".running"
    status_dir.mkdir(exist_ok=True)
    for stale in status_dir.glob("*.json"):
        stale.unlink(missing_ok=True)
    queue = list(pending)
    while queue:
        processes = min(workers, len(queue))  # fewer runs than workers: the cores shared among those
        pool = ProcessPoolExecutor(max_workers=processes, mp_context=get_context("spawn"),
                                   initializer=_worker_start,
                                   initargs=(os.getpid(), worker_threads(processes)))
        futures = {pool.submit(tracked, str(status_dir), worker, s, *args): s for s in queue}
        queue = []
        broken = False
        try:
            waiting = set(futures)
            while waiting:
                finished, waiting = wait(waiting, timeout=POLL_S, return_when=FIRST_COMPLETED)
                for future in finished:
                    spec = futures[future]
                    try:
                        outcome = future.result()
                    except BrokenProcessPool:
                        broken = True
                        if not (status_dir / f"{spec.run_id}.json").exists():
                            queue.append(spec)  # never started: not its fault
                            continue
                        (status_dir / f"{spec.run_id}.json").unlink(missing_ok=True)
                        outcome = {"status": "failed", "error": "the worker process running it died "
                                   "(killed, or out of memory), or was ended because another one died"}
                    log.append(spec, outcome)
                    if _retry(spec, outcome, log, max_attempts):
                        queue.append(spec)
                    else:
                        bar.tick()
                running = [futures[f].run_id for f in waiting if f.running()]
                bar.running = _poll(status_dir, running)
                bar.show()
        except BaseException:
            _stop_pool(pool)
            raise
        if broken:
            _stop_pool(pool)
        else:
            pool.shutdown(wait=True)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """End the workers now (their runs in flight are lost; they were not recorded)."""
    processes = list(getattr(pool, "_processes", {}).values())
    for process in processes:
        if process.is_alive():
            process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.join(timeout=5)
        if process.is_alive():
            process.kill()


def _run_dask(pending, worker, args, log, scheduler, bar, max_attempts) -> None:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f"--scheduler {scheduler}: cannot reach a dask scheduler there ({exc})") from None
    with client:
        queue = list(pending)
        while queue:
            futures = {client.submit(guarded, worker, s, *args, pure=False): s for s in queue}
            queue = []
            for future in dask_completed(futures):
                spec = futures[future]
                outcome = future.result()
                log.append(spec, outcome)
                if _retry(spec, outcome, log, max_attempts):
                    queue.append(spec)
                else:
                    bar.tick()


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
