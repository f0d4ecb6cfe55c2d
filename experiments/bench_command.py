"""``soil-dem bench`` (also ``python tools/bench.py``): throughput of the DEM engine.

The heap: ``--particles`` (default 5,000) spheres of the paper's size distribution (radii
1 / 1.5 / 2 mm, mass fractions 0.27 / 0.484 / 0.246) stand at rest in a square column
``--column-width-m`` wide (default 0.1 m for 5,000 particles, widened as sqrt(N / 5,000)
so that the column keeps its height for larger N) on an infinite floor plane at z = 0 and
collapse under gravity (-z) into a heap.  Placement: a cubic lattice of spacing one largest
diameter (``fill_region(..., spacing_factor=1.0)``), filled from the bottom, then every
particle moved by a seeded random vector of length up to ``spacing / 2 - r`` -- this cannot
create an overlap (two neighbours move together by at most ``spacing - r_i - r_j``) and
breaks the perfectly vertical stacks a bare lattice would form (those stand still on one
contact each and measure nothing).  Materials: the ``saline-soil`` preset, soil-soil for
particle pairs *and* for the floor (its material is "soil"); case ``jkr`` keeps the JKR
surface energy (10.084 J/m^2), case ``no-jkr`` sets it to 0.  ``--init FILE.csv`` starts
from a given state instead (columns ``x,y,z,radius_m`` in metres, other columns ignored;
particles at rest, same floor).  Time step 1.2e-5 s; 20,000 steps for up to 20,000
particles, otherwise 1,000 warm-up steps (timed separately) and then 2,000 steps (up to
200,000 particles) or 500 steps.

Reported per case: particle-steps per second of the timed run (wall clock, excluding the
construction, kernel compilation and warm-up), contacts per particle (every stored contact
once: a particle pair once, a particle-floor contact once), the rebuild count, the peak
memory per particle, and the time shares of neighbour search, forces and integration.

How the shares are measured: the serial driver fuses all phases into one kernel launch, so
after the run the phases are timed separately on the final state, two ways:

* engine kernels (both drivers): the parallel driver's kernels timed one by one (best of 3
  batches of K calls) -- ``rebuild`` (grid + neighbour lists), ``step_b`` with advance=0
  (forces only) and ``step_a`` (walls, half kick, drift) -- minus each kernel's launch
  overhead, timed the same way on a 1-particle simulation.  Integration = 2 x step_a (the
  second half kick inside ``step_b`` with advance=1 is counted as one more step_a, an upper
  bound: the difference of two forces calls cannot resolve it).  These kernels run on
  ``--threads`` threads; their parallel loops use atomic updates the serial driver does not.
* one thread (serial driver, the figures reported for it): the same phase functions that
  ``run_serial`` fuses (``soil_dem.kernels._rebuild``, ``forces``, ``move_walls`` +
  ``kick_drift`` + ``kick``), each repeated K times inside one single-thread launch, so
  there is no launch overhead to subtract and the code is compiled as in ``run_serial``.

Per step: neighbour search = rebuild time x rebuilds / steps of the timed run, forces = one
force evaluation, integration as above.  ns per contact = forces time per step / contacts
of the final state (x threads: "per thread").  The sum of the phases is compared with the
measured time per step of the last tenth of the timed run ("coverage", ~1 when the
decomposition accounts for the step).  The state is not physical after these calls;
nothing is read from it afterwards.  The parallel driver also pays, every step, two kernel
launches and two host reads of the ``gi`` array (reported as driver overhead).

Memory: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (peak resident set) before building
the simulation (after Taichi has started) and after the run, per particle; the increase of
the current resident set by the construction; and the exact size of the engine's arrays.
The peak increase is only meaningful for the first case run in a process and for systems
large enough to outweigh the memory Taichi's compiler used earlier (the peak of an earlier
case or compilation hides a smaller one); the other two figures are not affected.

Reference (the issue): LAMMPS runs this heap at 3.7e6 particle-steps/s on one core and
7.0e6 on two cores (~190 ns per JKR contact per core).  A benchmark prints figures; it is
not a timed test.
"""
import argparse
import contextlib
import gc
import math
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["add_command", "add_arguments", "run_bench", "benchmark", "main",
           "default_steps", "default_column_width", "column_packing", "read_init_csv"]

PRESET = "saline-soil"
TIME_STEP_S = 1.2e-5
BASE_PARTICLES = 5000
BASE_WIDTH_M = 0.1
FULL_STEPS = 20_000  # up to FULL_STEPS_MAX_N particles
FULL_STEPS_MAX_N = 20_000
MEDIUM_STEPS, MEDIUM_MAX_N = 2000, 200_000
LARGE_STEPS = 500
WARMUP_STEPS = 1000  # before the timed steps, when the run is shortened
DOMAIN_PAD_M = 0.05  # horizontal room around the column: + DOMAIN_PAD_FRACTION x width
DOMAIN_PAD_FRACTION = 0.25
DOMAIN_HEADROOM_M = 0.05
PHASE_SECONDS = 0.3  # time budget of one batch of phase-kernel calls
PHASE_REPEATS = 3
REFERENCE = {
    "source": "LAMMPS, quoted in the issue",
    "particle_steps_per_s_1_core": 3.7e6,
    "particle_steps_per_s_2_cores": 7.0e6,
    "ns_per_jkr_contact_per_core": 190.0,
}
CASES = {"jkr": None, "no-jkr": "soil-soil.surface_energy_j_m2=0"}


# ---------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--particles", type=int, default=BASE_PARTICLES,
                        help=f"number of particles (default {BASE_PARTICLES}; ignored with --init)")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"timed steps (default {FULL_STEPS} up to {FULL_STEPS_MAX_N} particles, "
                             f"{MEDIUM_STEPS} up to {MEDIUM_MAX_N}, else {LARGE_STEPS})")
    parser.add_argument("--warmup-steps", type=int, default=None,
                        help=f"steps run before the timed ones and left out of the throughput "
                             f"(default 0 up to {FULL_STEPS_MAX_N} particles, else {WARMUP_STEPS})")
    parser.add_argument("--column-width-m", type=float, default=None,
                        help=f"width of the square column (default {BASE_WIDTH_M} m x "
                             f"sqrt(particles / {BASE_PARTICLES}))")
    parser.add_argument("--init", type=Path, default=None, metavar="FILE.csv",
                        help="start from this state: columns x,y,z,radius_m (m), particles at rest")
    parser.add_argument("--parallel", choices=("serial", "parallel", "auto"), default="auto",
                        help="engine driver (default auto: serial below 20,000 particles)")
    parser.add_argument("--threads", type=int, default=None,
                        help="Taichi CPU threads (default 1 for the serial driver, all cores for "
                             "the parallel one); fixed at the first Taichi start of a process")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--both", dest="cases", action="store_const", const=["jkr", "no-jkr"],
                       help="run with and without JKR cohesion (default)")
    group.add_argument("--jkr", dest="cases", action="store_const", const=["jkr"],
                       help="only with JKR cohesion (soil-soil surface energy 10.084 J/m^2)")
    group.add_argument("--no-jkr", dest="cases", action="store_const", const=["no-jkr"],
                       help="only without JKR cohesion (surface energy 0)")
    parser.set_defaults(cases=["jkr", "no-jkr"])
    parser.add_argument("--time-step-s", type=float, default=TIME_STEP_S,
                        help=f"time step (default {TIME_STEP_S} s)")
    parser.add_argument("--seed", type=int, default=1, help="placement seed (default 1)")
    parser.add_argument("--phase-seconds", type=float, default=PHASE_SECONDS,
                        help=f"time budget of one batch of phase-kernel calls (default {PHASE_SECONDS} s)")
    parser.add_argument("--json", dest="json_path", type=Path, default=None, metavar="FILE",
                        help="also write the results as JSON to FILE ('-': stdout, the table "
                             "then goes to stderr)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return parser


def add_command(subparsers) -> argparse.ArgumentParser:
    """Register ``bench`` on an ``argparse`` sub-parsers object."""
    parser = subparsers.add_parser(
        "bench", help="engine throughput on a collapsing heap (particle-steps/s, phase shares)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=run_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python tools/bench.py``)."""
    parser = argparse.ArgumentParser(prog="bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_bench(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return 2


def run_bench(args: argparse.Namespace) -> int:
    """Run the benchmark described by ``args``; print the table, write the JSON; return 0."""
    to_stdout = args.json_path is not None and str(args.json_path) == "-"
    table_stream = sys.stderr if to_stdout else sys.stdout
    log = None if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    result = benchmark(
        particles=args.particles, steps=args.steps, warmup_steps=args.warmup_steps,
        column_width_m=args.column_width_m, init_csv=args.init, parallel=args.parallel,
        threads=args.threads, cases=args.cases, time_step_s=args.time_step_s, seed=args.seed,
        phase_seconds=args.phase_seconds, log=log)
    print(format_report(result), file=table_stream, flush=True)
    if args.json_path is not None:
        import json

        from soil_dem.io_utils import atomic_write_json, json_default
        if to_stdout:
            sys.stdout.write(json.dumps(result, indent=2, default=json_default) + "\n")
            sys.stdout.flush()
        else:
            atomic_write_json(args.json_path, result)
            print(f"JSON written to {args.json_path}", file=table_stream)
    return 0


# ---------------------------------------------------------------------------- set-up


def default_steps(n: int) -> tuple[int, int]:
    """(timed steps, warm-up steps) for ``n`` particles."""
    if n <= FULL_STEPS_MAX_N:
        return FULL_STEPS, 0
    return (MEDIUM_STEPS if n <= MEDIUM_MAX_N else LARGE_STEPS), WARMUP_STEPS


def default_column_width(n: int) -> float:
    return BASE_WIDTH_M * math.sqrt(n / BASE_PARTICLES)


def column_packing(n: int, width_m: float, seed: int):
    """Positions and radii of ``n`` particles standing in a square column on z = 0."""
    import soil_dem as sd

    dist = sd.SizeDistribution()
    r_max = float(max(dist.radii_m))
    spacing = 2.0 * r_max
    half = 0.5 * width_m
    per_row = np.arange(-half + r_max, half - r_max + 1e-12, spacing).size
    if per_row < 1:
        raise ValueError(f"--column-width-m {width_m} is narrower than one particle ({spacing} m)")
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


def _domain(x: np.ndarray, r: np.ndarray):
    lo_xy, hi_xy = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    pad = DOMAIN_PAD_M + DOMAIN_PAD_FRACTION * float((hi_xy - lo_xy).max()) + float(r.max())
    lo = np.array([lo_xy[0] - pad, lo_xy[1] - pad, -0.01])
    hi = np.array([hi_xy[0] + pad, hi_xy[1] + pad, float((x[:, 2] + r).max()) + DOMAIN_HEADROOM_M])
    return lo, hi


# ---------------------------------------------------------------------------- measurement


def _peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # not Linux
        return None


def _array_bytes(sim) -> int:
    return sim.state.nbytes()


def _start_taichi(threads: int):
    """Start Taichi (once per process) with ``threads`` CPU threads; return those in force."""
    from soil_dem import runtime
    if not runtime._STATE:
        os.environ["TI_CPU_MAX_NUM_THREADS"] = str(threads)
    with contextlib.redirect_stdout(sys.stderr):  # "[Taichi] Starting on arch=x64"
        runtime.init("cpu", "f64")
    from taichi.lang import impl
    return int(impl.current_cfg().cpu_max_num_threads)


def _best_per_call(fn, calls: int, repeats: int = PHASE_REPEATS) -> float:
    import taichi as ti
    best = math.inf
    for _ in range(repeats):
        ti.sync()
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        ti.sync()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def _calls_for(fn, budget_s: float, max_calls: int = 1000) -> int:
    start = time.perf_counter()
    fn()  # also a warm-up call
    once = time.perf_counter() - start
    return int(max(2, min(max_calls, budget_s / max(once, 1e-7))))


def _kernel_calls(sim):
    k = sim._kernels
    a_args = sim.state.args(k.step_a)
    r_args = sim.state.args(k.rebuild)
    b_args = sim.state.args(k.step_b)
    return {
        "rebuild": lambda: k.rebuild(*r_args),
        "forces": lambda: k.step_b(*b_args, 0, 0),
        "step_a": lambda: k.step_a(*a_args),
        "step_b_advance": lambda: k.step_b(*b_args, 1, 0),
    }


def _tiny_simulation(mats, settings):
    """A 1-particle simulation on which the kernels' launch overhead is timed (building and
    stepping it also compiles the kernels, or loads them from Taichi's cache)."""
    import soil_dem as sd
    tiny = sd.Simulation(mats, positions_m=[[0.0, 0.0, 0.01]], radii_m=[1e-3], material="soil",
                         walls=[sd.Plane("soil")], settings=settings,
                         domain_min_m=(-0.02, -0.02, -0.01), domain_max_m=(0.02, 0.02, 0.03))
    tiny.step(1)
    for fn in _kernel_calls(tiny).values():
        fn()
    return tiny


def _launch_overhead(tiny, budget_s: float) -> dict:
    """Per-call time of each phase kernel on the 1-particle simulation (best of 5 batches)."""
    out = {}
    for name, fn in _kernel_calls(tiny).items():
        out[name] = _best_per_call(fn, _calls_for(fn, 0.5 * budget_s, 500), 5)
    from soil_dem.state import I_STEP
    gi = tiny.state["gi"]
    out["host_read_gi"] = _best_per_call(lambda: gi[I_STEP], 200, 5)
    return out


def _contact_split(sim) -> dict:
    hid = sim.state.read("hid")
    counts = hid[:, 0]
    mask = np.arange(hid.shape[1] - 1)[None, :] < counts[:, None]
    partners = hid[:, 1:][mask]
    walls = int(np.count_nonzero(partners < 0))
    total = int(counts.sum())
    n = sim.n
    return {"contacts": total, "particle_pairs": total - walls, "wall": walls,
            "contacts_per_particle": total / n, "pair_contacts_per_particle": (total - walls) / n,
            "coordination_number": (2.0 * (total - walls) + walls) / n,
            "max_contacts_of_a_particle": int(counts.max()), "contact_capacity": hid.shape[1] - 1}


_ONE_THREAD: dict = {}
# the serial driver's phases, as run_serial calls them: code -> phase functions
ONE_THREAD_PHASES = {0: ("_rebuild",), 1: ("forces",), 2: ("move_walls", "kick_drift", "kick")}


def _parameters(fn) -> list[str]:
    import inspect
    python = getattr(fn, "__wrapped__", None) or fn.func.func
    return list(inspect.signature(python).parameters)


def _one_thread_kernel(sim):
    """A kernel running one phase of the serial driver ``reps`` times in one launch, on one
    thread, from the very phase functions ``run_serial`` fuses (``soil_dem.kernels``).

    Its source is generated from the engine's current signatures (every phase-function
    parameter is the state array of the same name) and written to a small module in the
    temporary folder, because Taichi compiles kernels from their source file.  Raises when
    the engine's phase functions no longer fit that pattern."""
    import hashlib
    import importlib.util
    import tempfile

    from soil_dem.state import SPECS, kernel_arrays
    k = sim._kernels
    arrays = list(kernel_arrays(k.run_serial))
    calls = {}
    for code, names in ONE_THREAD_PHASES.items():
        calls[code] = []
        for name in names:
            params = _parameters(getattr(k, name))
            unknown = [p for p in params if p not in SPECS]
            if unknown:
                raise ValueError(f"kernels.{name} takes {unknown}, not state arrays")
            arrays += [p for p in params if p not in arrays]
            calls[code].append(f"K.{name}({', '.join(params)})")
    header = ", ".join(f"{a}: nd(ndim={len(sim.state[a].shape)})" for a in arrays)
    body = []
    for code, lines in calls.items():
        body.append(f"        {'if' if code == 0 else 'elif'} phase == {code}:")
        body += [f"            {line}" for line in lines]
    source = "\n".join([
        '"""Generated by experiments.bench_command: one-thread phase kernel."""',
        "import taichi as ti",
        "from soil_dem import kernels as K",
        "nd = ti.types.ndarray",
        "",
        "",
        "@ti.kernel",
        f"def one_thread_phase({header}, phase: ti.i32, reps: ti.i32):",
        "    ti.loop_config(serialize=True)",
        "    for _ in range(reps):",
        *body,
        "",
    ])
    key = hashlib.sha1(source.encode()).hexdigest()[:16]
    if key not in _ONE_THREAD:
        path = Path(tempfile.gettempdir()) / f"soil_dem_bench_phase_{key}.py"
        if not path.exists() or path.read_text() != source:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(source)
            os.replace(tmp, path)
        spec = importlib.util.spec_from_file_location(f"soil_dem_bench_phase_{key}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _ONE_THREAD[key] = (module.one_thread_phase, arrays)
    return _ONE_THREAD[key]


PHASE_CODES = {"rebuild": 0, "forces": 1, "integration": 2}


def _one_thread_time(sim, phase: str, budget_s: float) -> tuple[float, int]:
    """(seconds per repetition, repetitions) of one phase run inside a single launch."""
    import taichi as ti
    kernel, names = _one_thread_kernel(sim)
    args = [sim.state[name] for name in names]
    code = PHASE_CODES[phase]
    kernel(*args, code, 1)  # compiles (or loads from Taichi's cache)
    start = time.perf_counter()
    kernel(*args, code, 1)
    ti.sync()
    once = time.perf_counter() - start
    reps = int(max(2, min(2000, budget_s / max(once, 1e-7))))
    best = _best_per_call(lambda: kernel(*args, code, reps), 1)
    return best / reps, reps


def _summarise(per_step: dict, contacts: int, threads: int, final_step_s: float) -> dict:
    total = sum(per_step.values())
    ns = 1e9 * per_step["forces"] / contacts if contacts else None
    return {
        "per_step_s": per_step,
        "shares": {k: (v / total if total > 0 else 0.0) for k, v in per_step.items()},
        "modelled_step_s": total,
        "coverage": total / final_step_s if final_step_s > 0 else None,
        "ns_per_contact_forces": ns,
        "ns_per_contact_forces_per_thread": None if ns is None else ns * threads,
    }


METHOD_ENGINE = (
    "the engine's phase kernels timed one by one on the final state (best of "
    f"{PHASE_REPEATS} batches of K calls), minus each kernel's launch overhead timed the same "
    "way on a 1-particle simulation: neighbour search = rebuild x rebuilds/steps of the timed "
    "run, forces = step_b(advance=0), integration = 2 x step_a (walls + half kick + drift; "
    "the second half kick inside step_b(advance=1) is counted as one more step_a, an upper "
    "bound)")
METHOD_ONE_THREAD = (
    "the serial driver's own phase functions (soil_dem.kernels _rebuild, forces, "
    "move_walls + kick_drift + kick) each repeated K times inside one single-thread launch "
    "on the final state (no launch overhead; serial loops compiled as in "
    "run_serial): neighbour search = rebuild x rebuilds/steps of the timed run, forces, "
    "integration = both half kicks + drift + walls")


def _phase_times(sim, overhead: dict, rebuilds: int, steps: int, contacts: int,
                 final_step_s: float, threads: int, budget_s: float) -> dict:
    """Time shares of neighbour search, forces and integration (see the module docstring).

    Order matters: forces, rebuild and step_b(advance=1) leave the positions alone (the
    contact set stays that of the final state); the integration drifts them, so it comes
    last.  Nothing is read from the state afterwards."""
    calls = _kernel_calls(sim)
    serial = not sim.parallel
    raw, counts = {}, {}
    one, reps, failure = {}, {}, None

    def engine(name):
        counts[name] = _calls_for(calls[name], budget_s)
        raw[name] = _best_per_call(calls[name], counts[name])

    def own(name):
        nonlocal failure
        if serial and failure is None:
            try:
                one[name], reps[name] = _one_thread_time(sim, name, budget_s)
            except Exception as exc:  # noqa: BLE001 - the engine's phase functions changed
                failure = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1][:200]}"

    engine("forces")
    own("forces")
    engine("rebuild")
    own("rebuild")
    engine("step_b_advance")
    own("integration")
    engine("step_a")
    net = {name: max(raw[name] - overhead[name], 0.0) for name in raw}
    per_rebuild = rebuilds / max(steps, 1)
    engine_summary = _summarise({
        "neighbour_search": net["rebuild"] * per_rebuild,
        "forces": net["forces"],
        "integration": 2.0 * net["step_a"],
    }, contacts, threads, final_step_s)
    engine_summary.update({
        "method": METHOD_ENGINE, "threads": threads, "calls": counts, "raw_per_call_s": raw,
        "launch_overhead_s": {k: overhead[k] for k in raw}, "net_per_call_s": net,
        "step_b_advance_minus_forces_s": raw["step_b_advance"] - raw["forces"],
        "driver_overhead_per_step_s": (overhead["step_a"] + overhead["forces"]
                                       + 2 * overhead["host_read_gi"]
                                       + overhead["rebuild"] * per_rebuild),
    })
    engine_summary["coverage_with_driver_overhead"] = (
        (engine_summary["modelled_step_s"] + engine_summary["driver_overhead_per_step_s"])
        / final_step_s if final_step_s > 0 else None)
    out = {"engine_kernels": engine_summary}
    if serial and failure is None:
        one_summary = _summarise({
            "neighbour_search": one["rebuild"] * per_rebuild,
            "forces": one["forces"],
            "integration": one["integration"],
        }, contacts, 1, final_step_s)
        one_summary.update({"method": METHOD_ONE_THREAD, "threads": 1, "repetitions": reps,
                            "per_call_s": one})
        out["one_thread"] = one_summary
        primary, rebuild_s = one_summary, one["rebuild"]
    else:
        primary, rebuild_s = engine_summary, net["rebuild"]
        if failure:
            out["one_thread_failed"] = failure
    out.update({k: primary[k] for k in ("method", "per_step_s", "shares", "modelled_step_s",
                                        "coverage", "ns_per_contact_forces",
                                        "ns_per_contact_forces_per_thread")})
    out["threads"] = 1 if primary is not engine_summary else threads
    out["measured_with"] = "one_thread" if primary is not engine_summary else "engine_kernels"
    out["rebuild_s"] = rebuild_s
    out["final_chunk_step_s"] = final_step_s
    return out


def _run_case(name, *, x, r, steps, warmup, driver, settings_kw, tiny, threads,
              budget_s, log) -> dict:
    import soil_dem as sd
    raw = sd.preset(PRESET)
    if CASES[name]:
        raw = sd.apply_overrides(raw, [CASES[name]])
    mats = sd.material_set(raw)
    settings = sd.SimulationSettings(parallel=driver, **settings_kw)
    lo, hi = _domain(x, r)
    n = len(x)
    gc.collect()
    rss0, peak0 = _rss_bytes(), _peak_rss_bytes()
    start = time.perf_counter()
    sim = sd.Simulation(mats, positions_m=x, radii_m=r, material="soil", walls=[sd.Plane("soil")],
                        settings=settings, domain_min_m=lo, domain_max_m=hi)
    build_s = time.perf_counter() - start
    rss1, peak1 = _rss_bytes(), _peak_rss_bytes()
    start = time.perf_counter()
    sim._start()  # first neighbour build and forces (not part of a step)
    sim.step(0)
    first_s = time.perf_counter() - start
    warm_s = 0.0
    if warmup:
        if log:
            log(f"  {name}: {warmup} warm-up steps ...")
        start = time.perf_counter()
        sim.run(steps=warmup)
        warm_s = time.perf_counter() - start
    rebuilds0 = sim.stats()["rebuilds"]
    contacts0 = _contact_split(sim)["contacts"]
    chunk = max(1, math.ceil(steps / 10))
    wall, done = 0.0, 0
    timeline = [{"step": sim.step_count, "wall_s": 0.0, "contacts_per_particle": contacts0 / n}]
    while done < steps:
        this = min(chunk, steps - done)
        start = time.perf_counter()
        sim.run(steps=this)
        wall += time.perf_counter() - start
        done += this
        split = _contact_split(sim)  # outside the timed part
        timeline.append({"step": sim.step_count, "wall_s": wall,
                         "contacts_per_particle": split["contacts_per_particle"]})
        if log:
            log(f"  {name}: step {sim.step_count}, {n * done / wall:.3g} particle-steps/s, "
                f"{split['contacts_per_particle']:.2f} contacts/particle")
    peak2 = _peak_rss_bytes()
    stats = sim.stats()
    split = _contact_split(sim)
    mean_cpp = float(np.mean([p["contacts_per_particle"] for p in timeline[1:]]))
    pss = n * steps / wall
    rebuilds = stats["rebuilds"] - rebuilds0
    energy = sim.kinetic_energy()
    active = int(np.count_nonzero(sim.active()))
    if log:
        log(f"  {name}: timing the phases ...")
    last, before = timeline[-1], timeline[-2]
    final_step_s = (last["wall_s"] - before["wall_s"]) / (last["step"] - before["step"])
    final_cpp = 0.5 * (last["contacts_per_particle"] + before["contacts_per_particle"])
    overhead = _launch_overhead(tiny, budget_s)  # now, under the load the phases see
    phases = _phase_times(sim, overhead, rebuilds, steps, split["contacts"], final_step_s,
                          threads, budget_s)
    arrays = _array_bytes(sim)
    del sim
    gc.collect()
    whole_ns = 1e9 * threads / (pss * mean_cpp) if mean_cpp > 0 else None
    final_ns = 1e9 * threads * final_step_s / (n * final_cpp) if final_cpp > 0 else None
    return {
        "name": name,
        "surface_energy_j_m2": float(mats.interaction("soil", "soil").surface_energy_j_m2),
        "particles": n,
        "driver": "parallel" if stats["parallel"] else "serial",
        "steps": steps, "warmup_steps": warmup,
        "wall_s": wall, "build_s": build_s, "first_build_s": first_s, "warmup_wall_s": warm_s,
        "particle_steps_per_s": pss,
        "steps_per_s": steps / wall,
        "ns_per_particle_step": 1e9 / pss,
        "contacts_per_particle": split["contacts_per_particle"],
        "mean_contacts_per_particle": mean_cpp,
        "ns_per_contact_whole_step_per_thread": whole_ns,
        "final_chunk_particle_steps_per_s": n / final_step_s,
        "final_chunk_contacts_per_particle": final_cpp,
        "ns_per_contact_final_chunk_per_thread": final_ns,
        "contacts": split,
        "rebuilds": rebuilds, "rebuilds_total": stats["rebuilds"],
        "steps_per_rebuild": steps / rebuilds if rebuilds else None,
        "lost": stats["lost"], "active": active,
        "kinetic_energy_j": energy,
        "capacity": stats["capacity"],
        "memory": {
            "peak_rss_before_build_bytes": peak0, "peak_rss_after_build_bytes": peak1,
            "peak_rss_after_run_bytes": peak2,
            "peak_increase_bytes_per_particle": (peak2 - peak0) / n,
            "rss_increase_by_build_bytes_per_particle": None if rss0 is None else (rss1 - rss0) / n,
            "engine_array_bytes_per_particle": arrays / n,
        },
        "phases": phases,
        "timeline": timeline,
    }


def benchmark(*, particles: int = BASE_PARTICLES, steps: int | None = None,
              warmup_steps: int | None = None, column_width_m: float | None = None,
              init_csv=None, parallel: str = "auto", threads: int | None = None,
              cases=("jkr", "no-jkr"), time_step_s: float = TIME_STEP_S, seed: int = 1,
              phase_seconds: float = PHASE_SECONDS, log=None) -> dict:
    """Run the benchmark; return the JSON-able result (see the module docstring)."""
    from soil_dem.simulation import PARALLEL_THRESHOLD
    if parallel not in ("serial", "parallel", "auto"):
        raise ValueError(f"--parallel {parallel!r}: allowed serial, parallel, auto")
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        raise ValueError(f"cases {list(cases)}: allowed {', '.join(CASES)}")
    if init_csv is not None:
        x, r = read_init_csv(init_csv)
        width = float((x[:, :2].max(axis=0) - x[:, :2].min(axis=0)).max() + 2 * r.max())
    else:
        if particles < 1:
            raise ValueError(f"--particles {particles} must be >= 1")
        width = column_width_m if column_width_m is not None else default_column_width(particles)
        if not (math.isfinite(width) and width > 0):
            raise ValueError(f"--column-width-m {width} must be > 0")
        x, r = column_packing(particles, width, seed)
    n = len(x)
    d_steps, d_warm = default_steps(n)
    steps = d_steps if steps is None else steps
    warmup = d_warm if warmup_steps is None else warmup_steps
    if steps < 1 or warmup < 0:
        raise ValueError("--steps must be >= 1 and --warmup-steps >= 0")
    if not phase_seconds > 0:
        raise ValueError("--phase-seconds must be > 0")
    driver = "parallel" if parallel == "parallel" or (parallel == "auto" and n >= PARALLEL_THRESHOLD) \
        else "serial"
    wanted = threads if threads is not None else (1 if driver == "serial" else (os.cpu_count() or 1))
    if wanted < 1:
        raise ValueError(f"--threads {wanted} must be >= 1")
    actual_threads = _start_taichi(wanted)
    settings_kw = {"time_step_s": time_step_s}
    if log:
        log(f"bench: {n} particles, {'init ' + str(init_csv) if init_csv else f'column {width:.3f} m'}, "
            f"{driver} driver, {actual_threads} thread(s), {warmup} + {steps} steps")
    import soil_dem as sd
    tiny = _tiny_simulation(sd.material_set(sd.preset(PRESET)),
                            sd.SimulationSettings(parallel=driver, **settings_kw))
    overhead = _launch_overhead(tiny, phase_seconds)
    results = []
    for name in cases:
        results.append(_run_case(name, x=x, r=r, steps=steps, warmup=warmup, driver=driver,
                                 settings_kw=settings_kw, tiny=tiny,
                                 threads=actual_threads, budget_s=phase_seconds, log=log))
    import taichi as ti
    notes = [
        "particle-steps/s = particles x timed steps / wall time of the timed steps (construction, "
        "compilation, first neighbour build and warm-up excluded)",
        "contacts: every stored contact once (a particle pair once, a particle-floor contact "
        "once); with JKR this includes stretched contacts not yet broken (overlap < 0)",
        "phase shares: " + results[0]["phases"]["method"],
        f"phase kernels ran on {actual_threads} thread(s); the serial driver always uses one",
        "peak_increase_bytes_per_particle is meaningful for the first case of a process only",
    ]
    if warmup:
        notes.append(f"shortened run: {warmup} warm-up steps, then {steps} timed steps "
                     f"({steps * time_step_s:.3g} s simulated): the column is still settling and has "
                     "fewer contacts than a full run's heap; compare with a smaller N over the "
                     f"same window (--warmup-steps {warmup} --steps {steps})")
    if actual_threads != wanted:
        notes.append(f"asked for {wanted} thread(s) but Taichi was already running with "
                     f"{actual_threads} in this process")
    return {
        "benchmark": "soil-dem bench",
        "version": 1,
        "setup": {
            "particles": n,
            "source": str(init_csv) if init_csv is not None else "column",
            "column_width_m": width, "seed": seed, "preset": PRESET,
            "time_step_s": time_step_s, "steps": steps, "warmup_steps": warmup,
            "driver": driver, "parallel_option": parallel, "threads": actual_threads,
            "floor": "infinite plane z = 0, material soil (soil-soil parameters)",
            "domain_m": [list(map(float, v)) for v in _domain(x, r)],
        },
        "machine": {
            "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(), "taichi": ".".join(map(str, ti.__version__)),
            "arch": "cpu", "precision": "f64",
        },
        "launch_overhead_s": overhead,
        "cases": results,
        "reference": REFERENCE,
        "notes": notes,
    }


# ---------------------------------------------------------------------------- report


def _fmt(value, spec: str, missing: str = "-") -> str:
    return missing if value is None else format(value, spec)


def format_report(result: dict) -> str:
    """The human-readable table of a :func:`benchmark` result."""
    s = result["setup"]
    where = (f"column {s['column_width_m']:.3f} m wide" if s["source"] == "column"
             else f"from {s['source']}")
    lines = [
        f"soil-dem bench: {s['particles']} particles ({where}), dt {s['time_step_s']:.3g} s, "
        f"{s['warmup_steps']} warm-up + {s['steps']} timed steps, {s['driver']} driver, "
        f"{s['threads']} thread(s)",
        "",
        f"{'case':<7} {'particle-steps/s':>16} {'wall s':>8} {'contacts/p':>10} "
        f"{'ns/contact':>10} {'neighbour':>9} {'forces':>7} {'integr.':>7} {'rebuilds':>8} "
        f"{'peak B/p':>9}",
    ]
    for c in result["cases"]:
        ph = c["phases"]
        sh = ph["shares"]
        lines.append(
            f"{c['name']:<7} {c['particle_steps_per_s']:>16.4g} {c['wall_s']:>8.2f} "
            f"{c['contacts_per_particle']:>10.2f} "
            f"{_fmt(ph['ns_per_contact_forces_per_thread'], '.0f'):>10} "
            f"{100 * sh['neighbour_search']:>8.1f}% {100 * sh['forces']:>6.1f}% "
            f"{100 * sh['integration']:>6.1f}% {c['rebuilds']:>8d} "
            f"{c['memory']['peak_increase_bytes_per_particle']:>9.0f}")
    lines.append("")
    for c in result["cases"]:
        m, ph = c["memory"], c["phases"]
        lines += [
            f"{c['name']}: {c['ns_per_particle_step']:.0f} ns per particle-step; last tenth of the "
            f"run {c['final_chunk_particle_steps_per_s']:.4g} particle-steps/s at "
            f"{c['final_chunk_contacts_per_particle']:.2f} contacts/particle = "
            f"{_fmt(c['ns_per_contact_final_chunk_per_thread'], '.0f')} ns per contact per thread "
            f"(whole step); phases sum to {_fmt(ph['coverage'], '.2f')} x that step time",
            f"  contacts at the end: {c['contacts']['particle_pairs']} pairs + "
            f"{c['contacts']['wall']} floor (coordination {c['contacts']['coordination_number']:.2f}); "
            f"one rebuild every {_fmt(c['steps_per_rebuild'], '.0f')} steps, "
            f"{1e3 * ph['rebuild_s']:.2f} ms each; lost {c['lost']}; build {c['build_s']:.2f} s"
            + (f", warm-up {c['warmup_wall_s']:.1f} s" if c["warmup_steps"] else ""),
            f"  memory per particle: peak +{m['peak_increase_bytes_per_particle']:.0f} B, "
            f"resident +{_fmt(m['rss_increase_by_build_bytes_per_particle'], '.0f')} B by the "
            f"build, engine arrays {m['engine_array_bytes_per_particle']:.0f} B",
        ]
        ek = ph["engine_kernels"]
        if ph["measured_with"] != "engine_kernels":
            es = ek["shares"]
            lines.append(
                f"  engine phase kernels ({ek['threads']} thread(s)): forces "
                f"{1e3 * ek['per_step_s']['forces']:.3f} ms vs {1e3 * ph['per_step_s']['forces']:.3f} "
                f"ms on one thread, {_fmt(ek['ns_per_contact_forces_per_thread'], '.0f')} ns per "
                f"contact per thread; shares {100 * es['neighbour_search']:.1f} / "
                f"{100 * es['forces']:.1f} / {100 * es['integration']:.1f} %; "
                f"sum {_fmt(ek['coverage'], '.2f')} x the step")
        else:
            lines.append(
                f"  driver overhead (launches + host reads) "
                f"{1e3 * ek['driver_overhead_per_step_s']:.3f} ms per step = "
                f"{100 * ek['driver_overhead_per_step_s'] / ph['final_chunk_step_s']:.0f} % of the step; "
                f"phases + overhead = {_fmt(ek['coverage_with_driver_overhead'], '.2f')} x the step")
        if "one_thread_failed" in ph:
            lines.append(f"  one-thread phase timing unavailable: {ph['one_thread_failed']}")
    ref = result["reference"]
    oh = result["launch_overhead_s"]
    lines += [
        "",
        f"reference ({ref['source']}): {ref['particle_steps_per_s_1_core']:.3g} particle-steps/s "
        f"on 1 core, {ref['particle_steps_per_s_2_cores']:.3g} on 2 cores, "
        f"~{ref['ns_per_jkr_contact_per_core']:.0f} ns per JKR contact per core",
        "ns/contact: forces-phase time per step / contacts of the final state, x threads",
        "shares (neighbour / forces / integration): " + result["cases"][0]["phases"]["method"],
        f"launch overhead per call: step_a {1e6 * oh['step_a']:.0f} us, rebuild "
        f"{1e6 * oh['rebuild']:.0f} us, step_b {1e6 * oh['forces']:.0f} us; host read of one "
        f"gi entry {1e6 * oh['host_read_gi']:.0f} us",
    ]
    lines += [f"note: {note}" for note in result["notes"][3:]]
    return "\n".join(lines)
