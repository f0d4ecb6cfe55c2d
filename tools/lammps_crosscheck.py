#!/usr/bin/env python
"""The column collapse in soil_dem and in LAMMPS (through the exported deck), same heap measurement.

    python tools/lammps_crosscheck.py [--surface-energies 0,0.01,0.1] [--ranks 1,2]
        [--models lammps:sds,edem:constant_torque] [--threads 1] [--seed 1] [--out DIR]
    python tools/lammps_crosscheck.py --merge OUT1/crosscheck.json OUT2/crosscheck.json[:SEED] ... --out DIR

For each surface energy (soil-soil ``surface_energy_j_m2``): export the collapse
(:mod:`soil_dem.experiments.lammps_decks`: 5,000 paper grains, 60,000 steps of 1.2e-5 s, soil floor)
with soil_dem's LAMMPS conventions (``simulation.jkr_convention = "lammps"``,
``rolling_model = "sds"``: the deck is then the same model), run it with LAMMPS on each rank
count, run the same packing in soil_dem (``--threads``, default 1: the serial driver; more
threads: the parallel driver, ``simulation.parallel = "auto"`` at 5,000 grains) for each
``--models`` entry ``CONVENTION:ROLLING_MODEL`` (default: the LAMMPS conventions, then EDEM's
defaults, edem + type A), and measure every final state with
:func:`soil_dem.experiments.lammps_decks.measure_collapse`.  Prints one line per run as it finishes
and the table at the end (angle, heap height, R95, wall time of the time stepping, load
average at the start of the run); writes
``crosscheck.csv`` and ``crosscheck.json`` (and each deck with its dumps) to ``--out``; every
row carries its ``--seed`` (the packing's).  A collapse is chaotic, so one realisation per engine
decides little: ``--merge`` reads the tables of runs with other seeds (``:SEED`` names the seed
of a table written before rows carried one) and writes ``seeds.md`` / ``seeds.json``, per
surface energy and engine the mean and sd over the seeds, and soil_dem's difference from
LAMMPS on one rank in the means with its standard error (:func:`summarize`).
The whole process runs at ``--nice`` (default 10).  Needs ``pip install lammps mpich``.
:func:`compare` is the agreement the test (tests/engine/test_contact_conventions.py) asks for.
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
    parser.add_argument("--models", default="lammps:sds,edem:constant_torque",
                        help="soil_dem runs, comma-separated CONVENTION:ROLLING_MODEL (simulation.jkr_convention, "
                             "simulation.rolling_model)")
    parser.add_argument("--threads", type=int, default=1,
                        help="soil_dem's CPU threads (simulation.threads; one count per process, default 1)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--nice", type=int, default=10, help="niceness of this process and LAMMPS (default 10)")
    parser.add_argument("--out", type=Path, default=None, help="keep decks, dumps and tables here")
    parser.add_argument("--merge", nargs="+", default=None, metavar="JSON[:SEED]",
                        help="summarise the crosscheck.json tables of several seeds instead of running")
    args = parser.parse_args(argv)
    if args.merge:
        return _merge(args.merge, args.out, parser)
    energies = [float(v) for v in args.surface_energies.split(",")]
    ranks = [int(v) for v in args.ranks.split(",") if v]
    engines = set(args.engines.split(","))
    if not engines <= {"lammps", "soil_dem"}:
        parser.error(f"--engines {args.engines}: allowed lammps, soil_dem")
    models = [tuple(item.split(":")) for item in args.models.split(",") if item]
    if any(len(m) != 2 for m in models):
        parser.error(f"--models {args.models}: each entry is CONVENTION:ROLLING_MODEL")
    if args.nice:
        os.nice(args.nice)
    signal.signal(signal.SIGTERM, _interrupt)  # a LAMMPS run in flight is ended with this process
    from soil_dem.io_utils import atomic_write_text
    from soil_dem.lammps import runner
    if "lammps" in engines and runner.available():
        parser.error(f"LAMMPS: {runner.available()}")
    out = args.out or Path(tempfile.mkdtemp(prefix="soil_dem_crosscheck_"))
    out.mkdir(parents=True, exist_ok=True)  # a soil_dem-only run writes no deck folder into it
    rows = []
    for gamma in energies:
        rows += [{**row, "seed": args.seed} for row in crosscheck(
            gamma, out / f"gamma_{gamma:g}", particles=args.particles, steps=args.steps, seed=args.seed,
            ranks=ranks if "lammps" in engines else [], models=models if "soil_dem" in engines else [],
            threads=args.threads, report=lambda row: print(_line(row), flush=True))]
    table = _csv(rows)
    atomic_write_text(out / "crosscheck.csv", table)
    atomic_write_text(out / "crosscheck.json", json.dumps(rows, indent=2) + "\n")
    print(f"\ncolumn collapse, {args.particles} grains, {args.steps} steps (-> {out})")
    print(_markdown(rows))
    return 0


def collapse_config(gamma: float, particles: int, steps: int, seed: int, convention: str = "lammps",
                    rolling_model: str = "sds", threads: int = 1) -> dict:
    from soil_dem.experiments import lammps_decks
    return lammps_decks.collapse_config(overrides=[
        f"soil-soil.surface_energy_j_m2={gamma}", f"particles.count={particles}", f"collapse.steps={steps}",
        f"simulation.jkr_convention={convention}", f"simulation.rolling_model={rolling_model}",
        f"simulation.threads={threads}"], seed=seed)


def crosscheck(gamma: float, folder: Path, *, particles: int, steps: int, seed: int, ranks, models,
               threads: int = 1, report=None) -> list[dict]:
    """The rows of one surface energy: LAMMPS on each of ``ranks`` (the deck exported with the
    LAMMPS conventions), then soil_dem for each (convention, rolling model) of ``models`` on
    ``threads`` CPU threads (the first simulation of a process fixes them)."""
    from soil_dem.experiments import lammps_decks
    from soil_dem.lammps import runner
    rows = []
    if ranks:
        lammps_decks.export_collapse(collapse_config(gamma, particles, steps, seed), folder)
        for n in ranks:
            load = os.getloadavg()[0]
            done = runner.run_script(folder, "in.collapse", ranks=n)
            dump = (folder / "final.dump").rename(folder / f"final.{n}.dump")
            rows.append(_row("LAMMPS 2025", f"{n} rank(s)", gamma, lammps_decks.measure_dump(dump, folder),
                             done.loop_s, done.steps, load, process_wall_s=round(done.wall_s, 1)))
            if report:
                report(rows[-1])
    for convention, rolling in models:
        load = os.getloadavg()[0]
        result = lammps_decks.run_collapse(collapse_config(gamma, particles, steps, seed, convention, rolling,
                                                           threads))
        rows.append(_row(f"soil_dem ({convention}, {rolling})", f"{threads} thread(s), {result['driver']}", gamma,
                         result, result["wall_s"], result["timed_steps"], load, cpu_s=round(result["cpu_s"], 1)))
        if report:
            report(rows[-1])
    return rows


def compare(lammps_row: dict, soil_dem_row: dict) -> dict:
    """Differences of soil_dem from LAMMPS: angle (deg; the flank mean where a heap is flat),
    heap height and R95 (relative)."""
    key = ("angle_of_repose_deg" if lammps_row["angle_of_repose_deg"] is not None
           and soil_dem_row["angle_of_repose_deg"] is not None else "flank_angle_deg")
    rel = (lambda k: None if not lammps_row[k] or soil_dem_row[k] is None
           else soil_dem_row[k] / lammps_row[k] - 1.0)
    angle = (None if lammps_row[key] is None or soil_dem_row[key] is None
             else soil_dem_row[key] - lammps_row[key])
    return {"angle": key, "angle_diff_deg": angle, "height_rel": rel("heap_height_mm"), "r95_rel": rel("r95_mm")}


TOLERANCE = {"angle_diff_deg": 2.0, "height_rel": 0.05, "r95_rel": 0.05}  # what issue 16 asks
# each measure of a row and the key of its difference in :func:`compare` and :func:`summarize`
MEASURES = (("angle", "angle_diff_deg"), ("heap_height_mm", "height_rel"), ("r95_mm", "r95_rel"))


def summarize(rows, reference: str = "LAMMPS 2025 / 1 rank(s)") -> dict:
    """Per (surface energy, engine / cores): the seeds and the mean and sd of the angle (the
    flank mean where a heap is flat, as :func:`compare`), heap height and R95; and per surface
    energy and other engine its difference from ``reference`` in the means (deg; relative for
    the lengths) with the standard error of that difference (sd / sqrt(n) of both, sd 0 from
    one seed), and whether the difference is within :data:`TOLERANCE`."""
    import numpy as np
    groups: dict = {}
    for row in rows:
        angle = row["angle_of_repose_deg"] if row["angle_of_repose_deg"] is not None else row["flank_angle_deg"]
        values = {"angle": angle, "heap_height_mm": row["heap_height_mm"], "r95_mm": row["r95_mm"]}
        group = groups.setdefault((row["surface_energy_j_m2"], f"{row['engine']} / {row['cores']}"),
                                  {"seeds": [], **{name: [] for name, _ in MEASURES}})
        group["seeds"].append(row["seed"])
        for name, _ in MEASURES:
            group[name].append(np.nan if values[name] is None else float(values[name]))
    stats = []
    for (gamma, engine), group in sorted(groups.items(), key=lambda item: (item[0][0], item[0][1] != reference,
                                                                           item[0][1])):
        entry = {"surface_energy_j_m2": gamma, "engine": engine, "seeds": sorted(group["seeds"])}
        for name, _ in MEASURES:
            values = np.array(group[name])
            entry[name] = {"mean": float(values.mean()), "sd": float(values.std(ddof=1)) if len(values) > 1 else 0.0,
                           "n": len(values), "values": [float(v) for v in values]}
        stats.append(entry)
    comparisons = []
    for entry in stats:
        ref = next((e for e in stats if e["surface_energy_j_m2"] == entry["surface_energy_j_m2"]
                    and e["engine"] == reference), None)
        if ref is None or entry is ref:
            continue
        out = {"surface_energy_j_m2": entry["surface_energy_j_m2"], "engine": entry["engine"], "reference": reference}
        for name, key in MEASURES:
            a, b = entry[name], ref[name]
            diff = a["mean"] - b["mean"]
            se = float(np.hypot(a["sd"] / np.sqrt(a["n"]), b["sd"] / np.sqrt(b["n"])))
            if name != "angle":
                diff, se = diff / b["mean"], se / b["mean"]
            out[key] = {"diff": diff, "se": se, "within": bool(abs(diff) <= TOLERANCE[key])}
        comparisons.append(out)
    return {"groups": stats, "comparisons": comparisons, "tolerance": TOLERANCE}


def _merge(paths, out, parser) -> int:
    from soil_dem.io_utils import atomic_write_text
    rows = []
    for item in paths:
        path, _, seed = item.partition(":")
        for row in json.loads(Path(path).read_text()):
            if "seed" not in row:
                if not seed:
                    parser.error(f"--merge {item}: its rows carry no seed; name it as {path}:SEED")
                row = {**row, "seed": int(seed)}
            rows.append(row)
    summary = summarize(rows)
    text = _summary_markdown(summary)
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "seeds.json", json.dumps({"rows": rows, **summary}, indent=2) + "\n")
        atomic_write_text(out / "seeds.md", text + "\n")
    return 0


def _summary_markdown(summary: dict) -> str:
    lines = ["| gamma J/m^2 | engine | seeds | angle deg | H mm | R95 mm |", "| --- | --- | --- | --- | --- | --- |"]
    for e in summary["groups"]:
        cells = [f"{e[name]['mean']:.2f} +- {e[name]['sd']:.2f}" for name, _ in MEASURES]
        lines.append(f"| {e['surface_energy_j_m2']:g} | {e['engine']} | {','.join(map(str, e['seeds']))} | "
                     + " | ".join(cells) + " |")
    if summary["comparisons"]:
        lines += ["", f"| gamma J/m^2 | engine - {summary['comparisons'][0]['reference']} (means) | angle deg | H | R95 |",
                  "| --- | --- | --- | --- | --- |"]

    def mark(d):
        return "" if d["within"] else " (outside)"

    for c in summary["comparisons"]:
        a, h, r = c["angle_diff_deg"], c["height_rel"], c["r95_rel"]
        lines.append(f"| {c['surface_energy_j_m2']:g} | {c['engine']} | {a['diff']:+.2f} +- {a['se']:.2f}{mark(a)} | "
                     f"{100 * h['diff']:+.1f} +- {100 * h['se']:.1f} %{mark(h)} | "
                     f"{100 * r['diff']:+.1f} +- {100 * r['se']:.1f} %{mark(r)} |")
    tol = summary["tolerance"]
    lines += ["", f"tolerance: angle {tol['angle_diff_deg']} deg, height and R95 {100 * tol['height_rel']:.0f} %; "
              "+- is the standard error of the difference of the means (sd / sqrt(n) of both)"]
    return "\n".join(lines)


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
