"""Workers for the campaign tests: importable by spawned worker processes."""
import os
import signal
import time
from pathlib import Path


def square(spec, offset):
    if spec.point["x"] < 0:
        raise RuntimeError("negative x is not allowed")
    return {"status": "ok", "response": spec.point["x"] ** 2 + offset}


def slow_square(spec, seconds):
    time.sleep(seconds)
    return {"status": "ok", "response": spec.point["x"] ** 2}


def flaky(spec, folder):
    """Fails on the first attempt of every run (a marker file remembers), then succeeds."""
    marker = Path(folder) / f"tried-{spec.run_id}"
    if not marker.exists():
        marker.write_text("1")
        raise RuntimeError("first attempt fails")
    return {"status": "ok", "response": spec.point["x"]}


def dies_once(spec, folder):
    """The worker process running r1 dies (SIGKILL) the first time; every other run is fine."""
    marker = Path(folder) / "killed"
    if spec.run_id == "r1" and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.2)
    return {"status": "ok", "response": spec.point["x"]}


def pid_then_sleep(spec, folder):
    """Records its pid, then runs for a long time (to be interrupted)."""
    # written whole, then renamed: a test that polls for the file never reads it half-written
    part = Path(folder) / f".pid-{spec.run_id}.part"
    part.write_text(str(os.getpid()))
    part.rename(Path(folder) / f"pid-{spec.run_id}")
    time.sleep(60)
    return {"status": "ok", "response": 0.0}


def threads_seen(spec):
    """The CPU threads a worker's simulations would use (SOIL_DEM_THREADS as the worker sees it)."""
    return {"status": "ok", "response": float(os.environ.get("SOIL_DEM_THREADS", "0"))}
