"""One Taichi initialisation per process.

``ti.init`` resets every Taichi object, so it may run only once: the first caller picks the
arch and precision, later callers must ask for the same (or nothing).
"""
from __future__ import annotations

import os

import taichi as ti  # the Taichi environment (no banner, no version check) is set in soil_dem/__init__

_STATE: dict = {}

ARCHES = {"cpu": "cpu", "gpu": "gpu", "cuda": "cuda", "vulkan": "vulkan", "metal": "metal"}
PRECISIONS = ("f64", "f32")
CPU_BACKENDS = ("x64", "arm64")  # what Taichi calls its CPU backends


def init(arch: str | None = None, precision: str | None = None, threads: int = 0) -> tuple[str, str]:
    """Initialise Taichi once; return the (arch, precision) in force.

    ``threads`` > 0 caps the CPU threads (else ``SOIL_DEM_THREADS``, else Taichi's
    ``TI_CPU_MAX_NUM_THREADS``, else all cores); like the arch, the first caller decides."""
    arch = arch or _STATE.get("arch") or os.environ.get("SOIL_DEM_ARCH", "cpu")
    precision = precision or _STATE.get("precision") or "f64"
    if arch not in ARCHES:
        raise ValueError(f"arch = {arch!r}: allowed {', '.join(ARCHES)}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision = {precision!r}: allowed {', '.join(PRECISIONS)}")
    if _STATE:
        if (_STATE["arch"], _STATE["precision"]) != (arch, precision):
            raise RuntimeError(
                f"Taichi already runs with arch={_STATE['arch']} precision={_STATE['precision']} "
                f"in this process; run arch={arch} precision={precision} in another process")
        return arch, precision
    fp = ti.f64 if precision == "f64" else ti.f32
    threads = threads or int(os.environ.get("SOIL_DEM_THREADS", "0") or 0)
    extra = {"cpu_max_num_threads": threads} if threads > 0 else {}
    ti.init(arch=getattr(ti, ARCHES[arch]), default_fp=fp, default_ip=ti.i32,
            offline_cache=True, log_level=ti.WARN, **extra)
    _STATE.update(arch=arch, precision=precision, backend=_backend())
    return arch, precision


def _backend() -> str:
    """The backend Taichi actually runs on ("x64", "arm64", "cuda", ...): Taichi falls back to
    the CPU, with a warning only, when the GPU asked for is not there."""
    from taichi.lang import impl
    return str(impl.current_cfg().arch).split(".")[-1]


def on_cpu() -> bool:
    """Whether the running Taichi computes on the CPU (the engine's arrays in this process's memory)."""
    return _STATE.get("backend") in CPU_BACKENDS


def describe() -> dict:
    """What the engine of this process runs on, for a result file: the arch asked for, the
    backend in use (``cpu`` when Taichi fell back to it), precision and CPU threads."""
    if not _STATE:
        return {"arch_requested": None, "arch": None, "backend": None, "precision": None, "threads": None}
    backend = _STATE["backend"]
    actual = "cpu" if on_cpu() else backend
    info = {"arch_requested": _STATE["arch"], "arch": actual, "backend": backend,
            "precision": _STATE["precision"], "threads": threads()}
    if _STATE["arch"] != actual and not (_STATE["arch"] == "gpu" and actual != "cpu"):
        info["note"] = f"simulation.arch = {_STATE['arch']} is not available here; ran on {actual}"
    return info


def numpy_float():
    import numpy as np
    return np.float64 if _STATE.get("precision", "f64") == "f64" else np.float32


def threads() -> int:
    """CPU threads of the running Taichi (1 before it starts)."""
    if not _STATE:
        return 1
    from taichi.lang import impl
    return int(impl.current_cfg().cpu_max_num_threads)
