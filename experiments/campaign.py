"""Running many virtual tests: a resumable run log and local / dask executors.

Every finished run is recorded in ``runs.csv`` at once (the file is rewritten atomically,
so a kill never leaves half a row); a campaign started again with the same folder skips the
runs already recorded, finished or failed.  A failing simulation is recorded with its error
and does not stop the others.
"""
from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

from soil_dem.config import apply_overrides
from soil_dem.io_utils import atomic_write_text

BASE_COLUMNS = ["run_id", "kind", "seed", "status", "response", "wall_s", "error"]
TEST_KEY = "_test"  # key of RunSpec.point naming the virtual test (not a configuration key)


@dataclass(frozen=True)
class RunSpec:
    run_id: str
    kind: str  # "design", "verification", ...
    seed: int
    point: dict  # configuration key -> value


@dataclass
class RunLog:
    """``runs.csv``: one row per finished run (parameters, seed, response, wall time, status)."""

    path: Path
    factor_keys: list
    extra_keys: list = field(default_factory=list)
    rows: list = field(default_factory=list)

    @classmethod
    def open(cls, path: Path, factor_keys: list, extra_keys: list) -> "RunLog":
        log = cls(Path(path), list(factor_keys), list(extra_keys))
        if log.path.exists():
            with log.path.open(newline="") as handle:
                reader = csv.DictReader(handle)
                missing = [k for k in BASE_COLUMNS + log.factor_keys if k not in (reader.fieldnames or [])]
                if missing:
                    raise ValueError(f"{path}: existing run log lacks columns {missing}; it belongs "
                                     "to another campaign (use another --out)")
                log.rows = list(reader)
        return log

    @property
    def columns(self) -> list:
        return BASE_COLUMNS[:4] + self.factor_keys + BASE_COLUMNS[4:] + self.extra_keys

    def done(self) -> set:
        return {row["run_id"] for row in self.rows}

    def append(self, spec: RunSpec, outcome: dict) -> None:
        row = {"run_id": spec.run_id, "kind": spec.kind, "seed": spec.seed,
               "status": outcome.get("status", "failed"), "response": _cell(outcome.get("response")),
               "wall_s": _cell(outcome.get("wall_s")), "error": outcome.get("error", "")}
        row.update({k: _cell(spec.point[k]) for k in self.factor_keys})
        row.update({k: _cell(outcome.get(k)) for k in self.extra_keys})
        self.rows.append(row)
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns, lineterminator="\n", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(self.path, buffer.getvalue())

    def of_kind(self, kind: str) -> list:
        return [row for row in self.rows if row["kind"] == kind]


def _cell(value):
    if value is None:
        return ""
    if isinstance(value, float) and not math.isfinite(value):
        return ""
    return value


def number(text) -> float:
    """A runs.csv cell as a float (NaN when empty)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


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


def test_worker(spec: RunSpec, plan: dict) -> dict:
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


def guarded(worker: Callable, spec: RunSpec, *args) -> dict:
    """Run ``worker(spec, *args)``; an exception becomes a 'failed' outcome with its error."""
    start = time.perf_counter()
    try:
        outcome = worker(spec, *args)
    except Exception as exc:  # recorded, never fatal for the campaign
        outcome = {"status": "failed", "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500],
                   "traceback": traceback.format_exc()}
    outcome.setdefault("wall_s", time.perf_counter() - start)
    return outcome


def execute(specs: list, worker: Callable, args: tuple, log: RunLog, *, workers: int = 1,
            scheduler: str | None = None, progress: bool = True, label: str = "runs") -> None:
    """Run every spec not yet in ``log`` and record each as it finishes."""
    pending = [s for s in specs if s.run_id not in log.done()]
    total = len(specs)
    done0 = total - len(pending)
    bar = _Bar(total, done0, label, progress)
    if not pending:
        bar.finish()
        return
    if scheduler:
        from distributed import Client, as_completed as dask_completed
        with Client(scheduler) as client:
            futures = {client.submit(guarded, worker, s, *args, pure=False): s for s in pending}
            for future in dask_completed(futures):
                log.append(futures[future], future.result())
                bar.tick()
    elif workers <= 1:
        for spec in pending:
            log.append(spec, guarded(worker, spec, *args))
            bar.tick()
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(guarded, worker, s, *args): s for s in pending}
            for future in as_completed(futures):
                log.append(futures[future], future.result())
                bar.tick()
    bar.finish()


class _Bar:
    """``[#####-----] 12/84 runs, ETA 31 min`` on stderr."""

    def __init__(self, total: int, done: int, label: str, enabled: bool):
        self.total, self.done, self.label, self.enabled = total, done, label, enabled
        self.start_done, self.start = done, time.perf_counter()
        self.show()

    def show(self):
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        new = self.done - self.start_done
        elapsed = time.perf_counter() - self.start
        eta = elapsed / new * (self.total - self.done) if new else math.nan
        eta_text = f"ETA {eta / 60:5.1f} min" if math.isfinite(eta) else "ETA   ?"
        print(f"\r[{'#' * filled}{'-' * (width - filled)}] {self.done}/{self.total} {self.label}, "
              f"{eta_text} ", end="", file=sys.stderr, flush=True)

    def tick(self):
        self.done += 1
        self.show()

    def finish(self):
        if self.enabled:
            print(file=sys.stderr)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
