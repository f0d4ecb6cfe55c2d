#!/usr/bin/env python
"""soil_dem against LAMMPS on the same machine, in one run: the formed 5,000-grain JKR heap.

``python tools/lammps_bench/compare.py [--steps 20000] [--ranks 1,2] [--threads 1,2]`` writes
the LAMMPS data file of ``soil_dem/data/bench_heap_5000.csv`` (same domain as ``soil-dem
bench``), runs ``lmp -in in.jkr_heap`` on each number of MPI ranks (``mpirun -np N``), then
``soil-dem bench --states heap`` on each thread count (``--driver``), alternating (LAMMPS 1, soil_dem 1,
LAMMPS 2, soil_dem 2, ...) ``--repeats`` times, and prints the best of each with the load
average.  Needs ``pip install lammps mpich`` (LAMMPS 2025 with GRANULAR, and mpirun) in the
environment's ``bin`` folder or on the PATH.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
if __package__ in (None, ""):
    sys.path.insert(0, str(HERE.parents[1]))

from soil_dem import bench  # noqa: E402

DENSITY_KG_M3 = 1622.5


def write_data(path: Path) -> int:
    x, r = bench.heap_state(bench.BASE_PARTICLES)
    lo, hi = bench.domain_around(x, r)
    lines = ["soil_dem bench heap (soil_dem/data/bench_heap_5000.csv)", "",
             f"{len(x)} atoms", "1 atom types", "",
             f"{lo[0]:.10g} {hi[0]:.10g} xlo xhi", f"{lo[1]:.10g} {hi[1]:.10g} ylo yhi",
             f"{lo[2]:.10g} {hi[2]:.10g} zlo zhi", "", "Atoms # sphere", ""]
    lines += [f"{k + 1} 1 {2 * rk:.10g} {DENSITY_KG_M3} {p[0]:.10g} {p[1]:.10g} {p[2]:.10g}"
              for k, (p, rk) in enumerate(zip(x, r))]
    path.write_text("\n".join(lines) + "\n")
    return len(x)


def _tool(name: str) -> str:
    local = Path(sys.executable).parent / name
    found = str(local) if local.exists() else shutil.which(name)
    if not found:
        raise SystemExit(f"{name} not found: pip install lammps mpich")
    return found


def run_lammps(data: Path, ranks: int, steps: int, work: Path) -> dict:
    cmd = [_tool("mpirun"), "-np", str(ranks), _tool("lmp"), "-in", str(HERE / "in.jkr_heap"),
           "-var", "data", str(data), "-var", "steps", str(steps), "-log", str(work / f"log.{ranks}"),
           "-screen", "none", "-nocite"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=work,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    log = (work / f"log.{ranks}").read_text() if (work / f"log.{ranks}").exists() else ""
    match = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", log)
    if done.returncode != 0 or not match:
        raise RuntimeError(f"LAMMPS failed ({done.returncode}): {done.stderr[-2000:]}{log[-2000:]}")
    wall, _, nsteps, atoms = float(match[1]), int(match[2]), int(match[3]), int(match[4])
    neigh = re.search(r"Ave neighs/atom = ([0-9.]+)", log)
    return {"ranks": ranks, "wall_s": wall, "atoms": atoms, "steps": nsteps,
            "particle_steps_per_s": atoms * nsteps / wall,
            "neighbours_per_atom": float(neigh[1]) if neigh else None,
            "load_average": os.getloadavg()[0]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--ranks", default="1,2")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--driver", default="auto",
                        help="soil_dem's driver (auto, serial, parallel), one for all thread counts or one per "
                             "--threads value (serial,parallel: the serial driver on 1 thread, the parallel on 2)")
    args = parser.parse_args(argv)
    ranks = [int(v) for v in args.ranks.split(",")]
    threads = [int(v) for v in args.threads.split(",")]
    drivers = args.driver.split(",")
    if len(drivers) == 1:
        drivers *= len(threads)
    if len(drivers) != len(threads) or not set(drivers) <= {"auto", "serial", "parallel"}:
        parser.error(f"--driver {args.driver}: auto, serial or parallel, one or one per --threads value")
    best_lmp: dict = {}
    best_ours: dict = {}
    with tempfile.TemporaryDirectory(prefix="soil_dem_lammps_") as tmp:
        work = Path(tmp)
        data = work / "heap.data"
        write_data(data)
        for repeat in range(args.repeats):
            for k in range(max(len(ranks), len(threads))):
                if k < len(ranks):
                    res = run_lammps(data, ranks[k], args.steps, work)
                    print(f"LAMMPS {ranks[k]} rank(s): {res['particle_steps_per_s']:.3g} particle-steps/s "
                          f"(load {res['load_average']:.1f})", file=sys.stderr, flush=True)
                    if res["particle_steps_per_s"] > best_lmp.get(ranks[k], {}).get("particle_steps_per_s", 0):
                        best_lmp[ranks[k]] = res
                if k < len(threads):
                    res = bench.run_isolated({"state": "heap", "particles": bench.BASE_PARTICLES,
                                              "threads": threads[k], "steps": args.steps, "driver": drivers[k]})
                    print(f"soil_dem {threads[k]} thread(s): {res['particle_steps_per_s']:.3g} "
                          f"particle-steps/s, {res['driver']} driver (load {res['load_average'][0]:.1f})",
                          file=sys.stderr, flush=True)
                    if res["particle_steps_per_s"] > best_ours.get(threads[k], {}).get("particle_steps_per_s", 0):
                        best_ours[threads[k]] = res
    print(f"5,000-grain JKR heap, {args.steps} steps, f64, best of {args.repeats}")
    print(f"{'code':<10} {'cores':>5} {'particle-steps/s':>17} {'wall s':>8} {'load':>5}")
    for n, res in sorted(best_lmp.items()):
        print(f"{'LAMMPS':<10} {n:>5} {res['particle_steps_per_s']:>17.3g} {res['wall_s']:>8.2f} "
              f"{res['load_average']:>5.1f}")
    for n, res in sorted(best_ours.items()):
        print(f"{'soil_dem':<10} {n:>5} {res['particle_steps_per_s']:>17.3g} {res['wall_s']:>8.2f} "
              f"{res['load_average'][0]:>5.1f}   ({res['driver']} driver, "
              f"{res['contacts_after']['contacts_per_grain']:.2f} contacts/grain)")
    for n in sorted(set(best_lmp) & set(best_ours)):
        print(f"soil_dem / LAMMPS on {n} core(s): "
              f"{best_ours[n]['particle_steps_per_s'] / best_lmp[n]['particle_steps_per_s']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
