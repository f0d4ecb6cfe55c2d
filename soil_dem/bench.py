"""Engine throughput benchmark (``soil-dem bench``): states, measurement and the table.

States (``--states``):

* ``heap``: the formed JKR heap shipped as ``soil_dem/data/bench_heap_5000.csv`` (5,000 grains
  of the paper's radii 1 / 1.5 / 2 mm at rest, a free-standing cohesive plug 50 mm wide and
  30 mm high with ~3.1 stored contacts per grain, coordination ~6.3; made by
  ``tools/make_heap_state.py``).  Larger sizes tile copies of it on a square grid
  :data:`TILE_SPACING_M` apart (N = 5,000 x copies): the same contact structure at any size,
  which is what the cost per particle-step is compared on; below 5,000 its core (the grains
  nearest its axis).
* ``column``: ``N`` grains standing in a square column ``0.1 m x sqrt(N / 5,000)`` wide
  (:func:`column_packing`, seeded) that collapse under gravity: the state changes during the
  run (few contacts at first).
* ``--init FILE.csv``: columns ``x,y,z,radius_m`` (m); the grains start at rest.

Every case runs the ``saline-soil`` preset as published (JKR 10.084 J/m^2; ``--no-jkr`` sets
it to 0) on an infinite floor plane of soil at z = 0, time step 1.2e-5 s, f64 unless
``--precision f32``.  Each (state, size, thread count) runs in a fresh process, because
Taichi fixes its thread count when it starts.  Timed: ``steps`` steps after ``warmup``
steps, wall clock, construction and compilation excluded.

Reported per run: particle-steps per second; stored contacts per grain (a pair once, a
floor contact once) and the coordination number (contacts at both grains); ns per
contact-step = wall time per step / stored contacts (x threads: "thread-ns", the cost of
one contact on one core); bytes per grain of the engine arrays and the driver's own arrays,
and the growth of the peak resident memory of the process by the run; the CPU time of the
process (all threads), from which the table's "cpu-eff" compares thread counts independently
of what else runs on the machine.  A benchmark prints figures; it is not a test.
"""
from __future__ import annotations

import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BASE_PARTICLES = 5000
BASE_WIDTH_M = 0.1
DOMAIN_PAD_M = 0.05  # horizontal room around the grains: + DOMAIN_PAD_FRACTION x their extent
DOMAIN_PAD_FRACTION = 0.25
DOMAIN_HEADROOM_M = 0.05
TIME_STEP_S = 1.2e-5
TILE_SPACING_M = 0.1  # centre distance of the heap copies (the plug is 50 mm wide)
HEAP_FILE = Path(__file__).resolve().parent / "data" / "bench_heap_5000.csv"
STATES = ("heap", "column")
PARTICLE_STEPS = 1e8  # default timed work of one run: steps = this / N (at least MIN_STEPS)
MIN_STEPS = 100
REFERENCE = {"source": "LAMMPS 2025 (pair granular jkr), same 5,000-grain heap, on the 2-core machine of issue 12; "
                       "machines differ by 2x or more: tools/lammps_bench/compare.py runs both side by side",
             "particle_steps_per_s_1_core": 3.7e6, "particle_steps_per_s_2_cores": 7.0e6}


# ---------------------------------------------------------------------------- states


def default_column_width(n: int) -> float:
    return BASE_WIDTH_M * math.sqrt(n / BASE_PARTICLES)


def column_packing(n: int, width_m: float, seed: int):
    """Positions and radii of ``n`` particles standing in a square column on z = 0.

    A cubic lattice of spacing one largest diameter (``fill_region(..., spacing_factor=1.0)``),
    filled from the bottom, then every particle moved by a seeded random vector of length up
    to ``spacing / 2 - r``: this cannot create an overlap and breaks the vertical stacks a bare
    lattice would form."""
    import soil_dem as sd

    dist = sd.SizeDistribution()
    r_max = float(max(dist.radii_m))
    spacing = 2.0 * r_max
    half = 0.5 * width_m
    per_row = np.arange(-half + r_max, half - r_max + 1e-12, spacing).size
    if per_row < 1:
        raise ValueError(f"column width {width_m} m is narrower than one particle ({spacing} m)")
    layers = math.ceil(n / per_row**2) + 1
    for _ in range(4):  # rounding at the region's edge may drop a lattice row: add a layer
        region = sd.BoxRegion((-half, -half, 0.0), (half, half, layers * spacing))
        try:
            pk = sd.fill_region(region, dist, seed, count=n, spacing_factor=1.0)
            break
        except ValueError:
            layers += 1
    else:  # pragma: no cover - the loop always finds room
        raise ValueError(f"could not place {n} particles in a {width_m} m column")
    rng = np.random.default_rng(seed + 7919)
    room = np.maximum(0.5 * spacing - pk.radii_m, 0.0)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    length = room * rng.random(n) ** (1.0 / 3.0)  # uniform in the ball of radius ``room``
    return pk.positions_m + direction * length[:, None], pk.radii_m.copy()


def read_init_csv(path: str | os.PathLike):
    """Positions (n, 3) and radii (n,) from a CSV with columns x, y, z, radius_m (metres)."""
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--init {path}: no such file")
    table = pd.read_csv(path, skipinitialspace=True)
    table.columns = [str(c).strip() for c in table.columns]
    missing = [c for c in ("x", "y", "z", "radius_m") if c not in table.columns]
    if missing:
        raise ValueError(f"--init {path}: missing column(s) {', '.join(missing)} "
                         f"(has {', '.join(map(str, table.columns))})")
    try:
        data = table[["x", "y", "z", "radius_m"]].to_numpy(dtype=float)
    except ValueError as exc:
        raise ValueError(f"--init {path}: non-numeric values ({exc})") from None
    if len(data) == 0:
        raise ValueError(f"--init {path}: no particles")
    if not np.all(np.isfinite(data)):
        row = int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0])
        raise ValueError(f"--init {path}: non-finite value in data row {row + 1}")
    if np.any(data[:, 3] <= 0):
        row = int(np.flatnonzero(data[:, 3] <= 0)[0])
        raise ValueError(f"--init {path}: radius_m must be > 0 (data row {row + 1})")
    if np.any(data[:, 2] < 0):
        row = int(np.flatnonzero(data[:, 2] < 0)[0])
        raise ValueError(f"--init {path}: particle in data row {row + 1} has its centre below "
                         "the floor plane z = 0")
    return data[:, :3].copy(), data[:, 3].copy()


def heap_state(n: int):
    """The shipped heap, tiled: ceil(n / 5,000) copies on a square grid (n is rounded up to a
    whole number of copies); below 5,000 its core: the n grains nearest its axis."""
    x, r = read_init_csv(HEAP_FILE)
    if n < len(x):
        centre = 0.5 * (x[:, :2].min(axis=0) + x[:, :2].max(axis=0))
        keep = np.sort(np.argsort(np.sum((x[:, :2] - centre) ** 2, axis=1), kind="stable")[:n])
        return x[keep], r[keep]
    copies = max(1, math.ceil(n / len(x)))
    side = math.ceil(math.sqrt(copies))
    centre = 0.5 * (x[:, :2].min(axis=0) + x[:, :2].max(axis=0))
    xs, rs = [], []
    for k in range(copies):
        shift = np.array([(k % side - 0.5 * (side - 1)) * TILE_SPACING_M,
                          (k // side - 0.5 * (side - 1)) * TILE_SPACING_M, 0.0])
        xs.append(x - np.array([*centre, 0.0]) + shift)
        rs.append(r)
    return np.vstack(xs), np.concatenate(rs)


def domain_around(x: np.ndarray, r: np.ndarray):
    """The bench's domain: the grains' footprint with room to spread, from just below the
    floor to a headroom above the top."""
    lo_xy, hi_xy = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    pad = DOMAIN_PAD_M + DOMAIN_PAD_FRACTION * float((hi_xy - lo_xy).max()) + float(r.max())
    lo = np.array([lo_xy[0] - pad, lo_xy[1] - pad, -0.01])
    hi = np.array([hi_xy[0] + pad, hi_xy[1] + pad, float((x[:, 2] + r).max()) + DOMAIN_HEADROOM_M])
    return lo, hi


def state_of(name: str, n: int, seed: int = 1, init=None):
    """(positions, radii) of a bench state."""
    if init is not None:
        return read_init_csv(init)
    if name == "heap":
        return heap_state(n)
    if name == "column":
        return column_packing(n, default_column_width(n), seed)
    raise ValueError(f"bench state {name!r}: allowed {', '.join(STATES)}")


def default_steps(n: int) -> tuple[int, int]:
    """(timed steps, warm-up steps) for ``n`` particles: about :data:`PARTICLE_STEPS` of
    timed work (20,000 steps for 5,000 grains), a tenth of it as warm-up above 20,000."""
    steps = max(MIN_STEPS, int(round(PARTICLE_STEPS / n)))
    return steps, (0 if n <= 20_000 else max(MIN_STEPS // 2, steps // 10))


# ---------------------------------------------------------------------------- one run


def _peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _contacts(sim) -> dict:
    c = sim.contacts()
    walls = int(np.count_nonzero(c["is_wall"]))
    pairs = len(c["i"]) - walls
    n = sim.n
    return {"contacts": pairs + walls, "pairs": pairs, "floor": walls,
            "contacts_per_grain": (pairs + walls) / n, "coordination": (2 * pairs + walls) / n}


def measure(*, state: str, particles: int, threads: int, steps: int | None = None,
            warmup: int | None = None, init=None, seed: int = 1, jkr: bool = True,
            driver: str = "auto", precision: str = "f64", arch: str = "cpu") -> dict:
    """One run in this process (Taichi must not have started yet when ``threads`` is to
    apply): the figures described in the module docstring."""
    import soil_dem as sd

    from . import runtime
    x, r = state_of(state, particles, seed, init)
    n = len(x)
    d_steps, d_warm = default_steps(n)
    steps = d_steps if steps is None else steps
    warmup = d_warm if warmup is None else warmup
    raw = sd.preset("saline-soil")
    if not jkr:
        raw = sd.apply_overrides(raw, ["soil-soil.surface_energy_j_m2=0"])
    settings = sd.SimulationSpec(time_step_s=TIME_STEP_S, parallel=driver, precision=precision,
                                 arch=arch, threads=threads)
    lo, hi = domain_around(x, r)
    peak0 = _peak_rss_bytes()
    start = time.perf_counter()
    sim = sd.Simulation(sd.material_set(raw), positions_m=x, radii_m=r, material="soil",
                        walls=[sd.Plane("soil")], settings=settings, domain_min_m=lo, domain_max_m=hi)
    sim.step(1)  # the first neighbour build, forces and step (compiles, or loads the cache)
    build_s = time.perf_counter() - start
    if warmup:
        sim.run(steps=warmup)
    before = _contacts(sim)
    rebuilds0 = sim.stats()["rebuilds"]
    start = time.perf_counter()
    cpu0 = time.process_time()
    sim.run(steps=steps)
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu0
    after = _contacts(sim)
    memory = sim.memory_bytes()
    contacts = 0.5 * (before["contacts"] + after["contacts"])
    pss = n * steps / wall
    return {
        "state": state if init is None else str(init), "particles": n, "jkr": jkr,
        "threads": runtime.threads(), "driver": sim.driver,
        "precision": precision, "steps": steps, "warmup_steps": warmup, "wall_s": wall,
        "cpu_s": cpu, "build_s": build_s, "particle_steps_per_s": pss,
        "ns_per_contact_step": 1e9 * wall / steps / contacts if contacts else None,
        "contacts_before": before, "contacts_after": after,
        "rebuilds": sim.stats()["rebuilds"] - rebuilds0, "lost": sim.lost_count,
        "bytes_per_grain": {"engine_arrays": memory["state"] / n, "driver_arrays": memory["driver"] / n,
                            "peak_rss_growth": (_peak_rss_bytes() - peak0) / n},
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


# ---------------------------------------------------------------------------- the table


def run_isolated(spec: dict, timeout_s: float | None = None) -> dict:
    """:func:`measure` in a fresh Python process (its own Taichi, its own thread count)."""
    done = subprocess.run([sys.executable, "-m", "soil_dem.bench", json.dumps(spec)],
                          capture_output=True, text=True, timeout=timeout_s)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"bench run {spec} failed (exit {done.returncode}): "
                           f"{(done.stderr or done.stdout).strip()[-2000:]}")
    return json.loads(lines[-1])


def benchmark(*, states=("heap", "column"), particles=(BASE_PARTICLES,), threads=(1, 2),
              steps: int | None = None, warmup: int | None = None, init=None, seed: int = 1,
              jkr: bool = True, driver: str = "auto", precision: str = "f64", log=None) -> dict:
    """Every (state, size, thread count) in its own process; the JSON-able result."""
    if driver not in ("auto", "serial", "parallel"):
        raise ValueError(f"--driver {driver!r}: allowed auto, serial, parallel")
    if init is not None:
        states = (str(init),)
    for name in states:
        if init is None and name not in STATES:
            raise ValueError(f"--states: {name!r} is not one of {', '.join(STATES)}")
    if any(t < 1 for t in threads) or any(n < 1 for n in particles):
        raise ValueError("--threads and --particles must be >= 1")
    runs = []
    for name in states:
        for n in particles:
            for t in threads:
                spec = {"state": name if init is None else "heap", "particles": n, "threads": t,
                        "steps": steps, "warmup": warmup, "init": None if init is None else str(init),
                        "seed": seed, "jkr": jkr, "driver": driver, "precision": precision}
                if log:
                    log(f"bench: {name}, {n} grains, {t} thread(s) ...")
                result = run_isolated(spec)
                if log:
                    log(f"  {result['particle_steps_per_s']:.3g} particle-steps/s ({result['driver']} "
                        f"driver, {result['wall_s']:.1f} s)")
                runs.append(result)
    import taichi as ti
    return {"benchmark": "soil-dem bench", "version": 2, "runs": runs, "reference": REFERENCE,
            "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                        "processor": platform.processor() or platform.machine(),
                        "python": platform.python_version(),
                        "taichi": ".".join(map(str, ti.__version__))}}


def _row_key(run: dict):
    return run["state"], run["particles"]


def format_table(result: dict) -> str:
    """Side by side for each case: the figures on each thread count."""
    runs = result["runs"]
    threads = sorted({run["threads"] for run in runs})
    head = f"{'state':<8} {'grains':>9} {'contacts/grain':>14} {'bytes/grain':>11}"
    for t in threads:
        head += f" | {t} thread{'s' if t > 1 else ' '} {'p-steps/s':>10} {'ns/contact':>10}"
    if len(threads) > 1:
        head += f" | {'speed-up':>8} {'cpu-eff':>7}"
    lines = [head, "-" * len(head)]
    cases: dict = {}
    for run in runs:
        cases.setdefault(_row_key(run), {})[run["threads"]] = run
    for (state, n), by_threads in cases.items():
        first = next(iter(by_threads.values()))
        memory = first["bytes_per_grain"]
        line = (f"{Path(state).name[:8]:<8} {n:>9,d} "
                f"{first['contacts_after']['contacts_per_grain']:>14.2f} "
                f"{memory['engine_arrays'] + memory['driver_arrays']:>11.0f}")
        for t in threads:
            run = by_threads.get(t)
            if run is None:
                line += f" | {'':>9} {'-':>10} {'-':>10}"
                continue
            ns = run["ns_per_contact_step"]
            line += (f" | {run['driver'][:8]:>9} {run['particle_steps_per_s']:>10.3g} "
                     f"{'-' if ns is None else format(ns, '.0f'):>10}")
        if len(threads) > 1 and all(t in by_threads for t in threads[:1] + threads[-1:]):
            lo, hi = by_threads[threads[0]], by_threads[threads[-1]]
            line += (f" | {hi['particle_steps_per_s'] / lo['particle_steps_per_s']:>7.2f}x "
                     f"{(lo['cpu_s'] / lo['steps']) / (hi['cpu_s'] / hi['steps']):>7.2f}")
        lines.append(line)
    ref = result["reference"]
    some = runs[0]
    lines += [
        "",
        f"{some['precision']}, dt {TIME_STEP_S:g} s, saline-soil (JKR {'on' if some['jkr'] else 'off'}) on a "
        f"floor plane; timed steps per run: "
        + ", ".join(sorted({f"{run['particles']:,d}: {run['steps']}" for run in runs})),
        "contacts/grain: stored contacts (a pair once, a floor contact once) at the end; "
        "ns/contact: wall time per step / contacts; bytes/grain: engine + driver arrays",
        "speed-up: wall-clock ratio of the last and first thread counts; cpu-eff: CPU seconds per "
        "step (all threads) of the first over the last: 1.0 means the extra threads cost no "
        "extra work, so the speed-up is what the free cores allow",
        "load average during the runs: "
        + ", ".join(sorted({f"{run['load_average'][0]:.1f}" for run in runs if run.get('load_average')})),
        f"reference ({ref['source']}): {ref['particle_steps_per_s_1_core']:.3g} particle-steps/s on "
        f"1 core, {ref['particle_steps_per_s_2_cores']:.3g} on 2 cores",
    ]
    return "\n".join(lines)


def _worker(argv: list[str]) -> int:
    spec = json.loads(argv[0])
    import contextlib
    with contextlib.redirect_stdout(sys.stderr):  # Taichi's start-up line
        result = measure(**spec)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))
