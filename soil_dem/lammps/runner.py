"""Run a deck folder's script with LAMMPS: ``lmp -in SCRIPT`` or ``mpirun -np N lmp -in SCRIPT``.

The executables come from the environment that runs Python (``pip install lammps mpich``
puts ``lmp`` and ``mpirun`` in its ``bin`` folder) or else from the PATH.  The run happens in
the deck's folder (its scripts name their files relative to it), with one OpenMP thread per
rank, writing ``log.<script>.<ranks>``; a failed run raises with the end of the log, and an
interrupted or timed-out one ends every process it started.
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["LammpsRun", "available", "executable", "run_script"]


@dataclass(frozen=True)
class LammpsRun:
    script: str
    ranks: int
    wall_s: float  # the whole process, start-up included
    loop_s: float  # the sum of LAMMPS's "Loop time" over the script's runs
    steps: int
    log: Path


def executable(name: str) -> str | None:
    """``name`` (lmp, mpirun) beside this Python, else on the PATH; None when neither has it."""
    local = Path(sys.executable).parent / name
    return str(local) if local.exists() else shutil.which(name)


def available() -> str | None:
    """None when LAMMPS can run here, else why not."""
    missing = [name for name in ("lmp", "mpirun") if executable(name) is None]
    return f"{' and '.join(missing)} not found (pip install lammps mpich)" if missing else None


def run_script(folder: str | Path, script: str, *, ranks: int = 1, timeout_s: float | None = None,
               nice: int = 0, variables: dict | None = None) -> LammpsRun:
    folder = Path(folder)
    if not (isinstance(ranks, int) and ranks >= 1):
        raise ValueError(f"ranks = {ranks!r} must be an integer >= 1")
    if not (folder / script).exists():
        raise FileNotFoundError(f"{folder / script}: no such LAMMPS script")
    why = available()
    if why:
        raise FileNotFoundError(f"LAMMPS: {why}")
    log = folder / f"log.{script.removeprefix('in.')}.{ranks}"
    command = [executable("lmp"), "-in", script, "-log", log.name, "-screen", "none", "-nocite"]
    for key, value in (variables or {}).items():
        command += ["-var", str(key), str(value)]
    if ranks > 1:
        command = [executable("mpirun"), "-np", str(ranks)] + command
    start = time.perf_counter()
    # a session of its own, so that an interrupted or timed-out run ends mpirun and every rank
    process = subprocess.Popen(command, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=dict(os.environ, OMP_NUM_THREADS="1"), start_new_session=True,
                               preexec_fn=(lambda: os.nice(nice)) if nice else None)
    try:
        stdout, stderr = process.communicate(timeout=timeout_s)
    except BaseException:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        raise
    wall = time.perf_counter() - start
    text = log.read_text() if log.exists() else ""
    if process.returncode != 0 or re.search(r"^ERROR", text, re.MULTILINE):
        tail = "\n".join((stdout + stderr + text).splitlines()[-30:])
        raise RuntimeError(f"LAMMPS failed on {folder / script} ({ranks} rank(s), exit {process.returncode}):\n{tail}")
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on \d+ procs for (\d+) steps", text)
    return LammpsRun(script, ranks, wall, sum(float(t) for t, _ in loops), sum(int(s) for _, s in loops), log)
