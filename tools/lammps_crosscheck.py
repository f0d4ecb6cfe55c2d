#!/usr/bin/env python
"""The column collapse in soil_dem and in LAMMPS (through the exported deck), same heap measurement.

    python tools/lammps_crosscheck.py [--surface-energies 0,0.01,0.1] [--ranks 1,2] [--out DIR]

For each surface energy (soil-soil ``surface_energy_j_m2``): export the collapse
(:mod:`soil_dem.experiments.lammps_decks`: 5,000 paper grains, 60,000 steps of 1.2e-5 s, soil floor),
run it with LAMMPS on each rank count, run the same packing in soil_dem (serial driver, one
thread; ``simulation.rolling_model`` = ``--rolling-model``, default epsd, the closest to
LAMMPS's ``rolling sds``), and measure every final state with
:func:`soil_dem.experiments.lammps_decks.measure_collapse`.  Prints one line per run as it finishes
and the table at the end (angle, heap height, R95, wall time of the time stepping, load
average at the start of the run); writes
``crosscheck.csv`` and ``crosscheck.json`` (and each deck with its dumps) to ``--out``.
The whole process runs at ``--nice`` (default 10).  Needs ``pip install lammps mpich``.
Not a test: the engines' conventions differ (see the deck's comments), and the table shows
by how much.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import signal
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

COLUMNS = ("engine", "cores", "surface_energy_j_m2", "status", "angle_of_repose_deg", "flank_angle_deg",
           "heap_height_mm",
           "r95_mm", "particles", "wall_s", "particle_steps_per_s", "load_average")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--surface-energies", default="0,0.01,0.1", help="J/m^2, comma-separated")
    parser.add_argument("--ranks", default="1,2", help="LAMMPS MPI rank counts, comma-separated")
    parser.add_argument("--engines", default="lammps,soil_dem", help="lammps, soil_dem or both")
    parser.add_argument("--particles", type=int, default=5000)
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--rolling-model", default="epsd", help="soil_dem's simulation.rolling_model")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--nice", type=int, default=10, help="niceness of this process and LAMMPS (default 10)")
    parser.add_argument("--out", type=Path, default=None, help="keep decks, dumps and tables here")
    args = parser.parse_args(argv)
    energies = [float(v) for v in args.surface_energies.split(",")]
    ranks = [int(v) for v in args.ranks.split(",")]
    engines = set(args.engines.split(","))
    if not engines <= {"lammps", "soil_dem"}:
        parser.error(f"--engines {args.engines}: allowed lammps, soil_dem")
    if args.nice:
        os.nice(args.nice)
    signal.signal(signal.SIGTERM, _interrupt)  # a LAMMPS run in flight is ended with this process
    from soil_dem.experiments import lammps_decks
    from soil_dem.lammps import runner
    if "lammps" in engines and runner.available():
        parser.error(f"LAMMPS: {runner.available()}")
    out = args.out or Path(tempfile.mkdtemp(prefix="soil_dem_crosscheck_"))
    rows = []
    for gamma in energies:
        config = lammps_decks.collapse_config(overrides=[
            f"soil-soil.surface_energy_j_m2={gamma}", f"particles.count={args.particles}",
            f"collapse.steps={args.steps}", f"simulation.rolling_model={args.rolling_model}"], seed=args.seed)
        folder = out / f"gamma_{gamma:g}"
        if "lammps" in engines:
            lammps_decks.export_collapse(config, folder)
            for n in ranks:
                load = os.getloadavg()[0]
                done = runner.run_script(folder, "in.collapse", ranks=n)
                dump = (folder / "final.dump").rename(folder / f"final.{n}.dump")
                rows.append(_row("LAMMPS 2025", f"{n} rank(s)", gamma, lammps_decks.measure_dump(dump, folder),
                                 done.loop_s, done.steps, load, process_wall_s=round(done.wall_s, 1)))
                print(_line(rows[-1]), flush=True)
        if "soil_dem" in engines:
            load = os.getloadavg()[0]
            result = lammps_decks.run_collapse(config)
            rows.append(_row(f"soil_dem ({args.rolling_model})", "1 thread", gamma, result, result["wall_s"],
                             result["timed_steps"], load, cpu_s=round(result["cpu_s"], 1)))
            print(_line(rows[-1]), flush=True)
    table = _csv(rows)
    (out / "crosscheck.csv").write_text(table)
    (out / "crosscheck.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"\ncolumn collapse, {args.particles} grains, {args.steps} steps (-> {out})")
    print(_markdown(rows))
    return 0


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _row(engine, cores, gamma, measured, wall_s, steps, load, **extra) -> dict:
    """One table row; ``wall_s`` is the time stepping's (LAMMPS's loop time, soil_dem's timed
    steps), ``extra`` goes into the JSON only."""
    mm = (lambda v: None if v is None else round(1e3 * v, 2))
    angle, flank = measured["angle_of_repose_deg"], measured["flank_angle_deg"]
    return {"engine": engine, "cores": cores, "surface_energy_j_m2": gamma, "status": measured["status"],
            "angle_of_repose_deg": None if angle is None else round(angle, 2),
            "flank_angle_deg": None if flank is None else round(flank, 2),
            "heap_height_mm": mm(measured["heap_height_m"]), "r95_mm": mm(measured["r95_m"]),
            "particles": measured["particles"], "wall_s": round(wall_s, 1),
            "particle_steps_per_s": round(measured["particles"] * steps / wall_s), "load_average": round(load, 1),
            "wall_angle_deg": measured.get("wall_angle_deg"), **extra}


def _line(row: dict) -> str:
    return "  ".join(f"{key}={row[key]}" for key in COLUMNS)


def _csv(rows) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def _markdown(rows) -> str:
    head = ("| engine | cores | gamma J/m^2 | status | angle deg | flanks deg | H mm | R95 mm | wall s | "
            "particle-steps/s | load |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    body = [f"| {r['engine']} | {r['cores']} | {r['surface_energy_j_m2']:g} | {r['status']} | "
            f"{'-' if r['angle_of_repose_deg'] is None else r['angle_of_repose_deg']} | "
            f"{'-' if r['flank_angle_deg'] is None else r['flank_angle_deg']} | {r['heap_height_mm']} | "
            f"{r['r95_mm']} | {r['wall_s']} | {r['particle_steps_per_s']:.3g} | {r['load_average']} |" for r in rows]
    return "\n".join([head, *body])


if __name__ == "__main__":
    sys.exit(main())
