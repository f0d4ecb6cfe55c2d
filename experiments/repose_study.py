"""Studies of the angle-of-repose apparatus, run as resumable campaigns (``soil-dem repose-study``).

* ``clog-map``: a scan of the soil-soil surface energy (log-scaled) at the preset's other
  parameters, for each apparatus variant (``funnel:10`` = a funnel whose outlet is 10 largest
  grain diameters, ``cylinder``): status, angle, Bond number per point.  It maps where each
  apparatus gives an angle, where the funnel clogs and where the soil stands as a plug.
* ``convergence``: the angle (mean and sd over seeds) against the size of the test (the
  particle count; the apparatus is sized from the charge) at a few parameter points, for each
  apparatus variant, with the wall and CPU time of every run.  From it the quick and the
  reference (``paper``) fidelities are chosen.

Every run is a row of ``DIR/runs.csv`` (:mod:`soil_dem.experiments.campaign`): a study killed part-way
resumes where it stopped, and a larger one (more sizes, more seeds) reuses the runs it shares.
``DIR/summary.md`` and ``DIR/<study>.png`` are rewritten from the runs at the end.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from soil_dem.config import apply_overrides
from soil_dem.io_utils import atomic_write_text

from .calibrate import check_workers
from .campaign import (
    TEST_KEY,
    CampaignFolder,
    PlannedRun,
    check_output_folder,
    execute,
    number,
    plan_tests,
    test_worker,
)
from .common import help_formatter, seed_number
from .plotting import figure, save_png

ENERGY_KEY = "soil-soil.surface_energy_j_m2"
CLOG_MAP_ENERGIES = (0.0, 1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0)
CLOG_MAP_VARIANTS = ("funnel:5", "funnel:10", "cylinder")
CONVERGENCE_COUNTS = (2500, 5000, 10000, 20000)
CONVERGENCE_POINTS = {"no-cohesion": 0.0, "weak-cohesion": 0.0094}  # Bo ~ 0.3 for the paper's grains
LABELS = ("_variant", "_point", "particles.count")  # run-log columns that identify a run in a study


def variant_overrides(variant: str) -> dict:
    """``funnel:K`` -> a funnel whose outlet is K largest grain diameters; ``cylinder``, or
    ``cylinder:90``, a quarter of it between symmetry walls."""
    name, _, outlet = variant.partition(":")
    if name == "cylinder" and outlet in ("", "360", "90"):
        return {"repose.apparatus": "cylinder", "cylinder.sector_deg": 90.0 if outlet == "90" else 360.0}
    if name == "funnel":
        try:
            k = float(outlet) if outlet else 10.0
        except ValueError:
            raise ValueError(f"apparatus variant {variant!r}: expected funnel:OUTLET_GRAIN_DIAMETERS") from None
        return {"repose.apparatus": "funnel", "funnel.outlet_grain_diameters": k}
    raise ValueError(f"apparatus variant {variant!r}: allowed funnel:K (K largest grain diameters), cylinder "
                     "or cylinder:90 (a quarter)")



def _label(value: float) -> str:
    return f"{value:g}"


def clog_map_specs(variants, energies, seed: int, count: int) -> list[PlannedRun]:
    specs = []
    for variant in variants:
        for energy in energies:
            point = {**variant_overrides(variant), ENERGY_KEY: float(energy),
                     "particles.count": int(count),
                     TEST_KEY: "repose", "_variant": variant, "_point": _label(energy)}
            specs.append(PlannedRun(f"map-{variant}-g{_label(energy)}", "clog-map", seed, point))
    return specs


def seeds_for(count: int, seeds: int, large_seeds: int, large_from: int) -> int:
    return large_seeds if count >= large_from else seeds


def convergence_specs(variants, counts, points: dict, seed: int, seeds: int = 3, large_seeds: int = 2,
                      large_from: int = 20000) -> list[PlannedRun]:
    specs = []
    for variant in variants:
        for name, energy in points.items():
            for count in counts:
                for k in range(seeds_for(count, seeds, large_seeds, large_from)):
                    point = {**variant_overrides(variant), ENERGY_KEY: float(energy),
                             "particles.count": int(count),
                             TEST_KEY: "repose", "_variant": variant, "_point": name}
                    specs.append(PlannedRun(f"conv-{variant}-{name}-n{count}-s{seed + k}", "convergence",
                                         seed + k, point))
    return specs


def _strip(spec: PlannedRun) -> PlannedRun:
    """The run as the worker sees it: the study's labels are not configuration keys."""
    return PlannedRun(spec.run_id, spec.kind, spec.seed,
                   {k: v for k, v in spec.point.items() if k not in ("_variant", "_point")})


def _worker(spec: PlannedRun, plan: dict) -> dict:
    return test_worker(_strip(spec), plan)


def run_study(study: str, out: str | Path, *, variants=None, energies=None, counts=None, points=None,
              seeds: int = 3, large_seeds: int = 2, large_from: int = 20000, fidelity: str = "quick",
              preset: str = "saline-soil", overrides=None, seed: int = 1, workers: int | None = None,
              progress: bool = True) -> dict:
    """Run (or resume) a study; returns the summary rows and writes summary.md and the PNG."""
    out = check_output_folder(out)
    if study not in ("clog-map", "convergence"):
        raise ValueError(f"study {study!r}: allowed clog-map, convergence")
    plan = plan_tests(["angle_of_repose_deg"], [], fidelity=fidelity, preset=preset, overrides=overrides,
                      seed=seed)
    test, base, _ = plan["repose"]
    if study == "clog-map":
        specs = clog_map_specs(variants or CLOG_MAP_VARIANTS, energies or CLOG_MAP_ENERGIES, seed,
                               base["particles"]["count"])
    elif study == "convergence":
        specs = convergence_specs(variants or ("funnel:10", "cylinder"), counts or CONVERGENCE_COUNTS,
                                  points or CONVERGENCE_POINTS, seed, seeds, large_seeds, large_from)
    keys = list(LABELS) + sorted({k for s in specs for k in s.point if k not in LABELS and k != TEST_KEY})
    for s in specs:  # every run's configuration is valid before anything runs
        test.parse(apply_overrides(base, {k: v for k, v in _strip(s).point.items() if k != TEST_KEY}))
    extra = ["test", "test_status", "angle_of_repose_deg", *test.extra_columns]
    varied = {k for s in specs for k in s.point if k not in ("_variant", "_point", TEST_KEY)}
    with CampaignFolder(out, {"study": study, "configs": {"repose": _without(base, varied)}}) as folder:
        log = folder.run_log(keys, extra)
        execute(specs, _worker, (plan,), log, workers=check_workers(workers), progress=progress,
                label=f"{study} runs")
        rows = [r for r in log.of_kind(study) if r["run_id"] in {s.run_id for s in specs}]
        summary = summarise(study, rows)
        write_summary(study, summary, out)
    return {"study": study, "runs": len(rows), "summary": summary}


def _without(config: dict, keys) -> dict:
    """``config`` without the dotted ``keys`` the study sets run by run (they are not part of
    its identity: a study with more points or sizes resumes the same folder)."""
    import copy

    from soil_dem.config import _resolve
    out = copy.deepcopy(config)
    for key in keys:
        found = _resolve(out, key, allow_new=False)
        if found is not None:
            node, last = found
            node.pop(last, None)
    return out


def summarise(study: str, rows: list) -> list[dict]:
    """One row per (variant, point, count): statuses, angle mean and sd over the seeds that gave
    one, heap size, Bond number, mean wall and CPU time."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((str(r["_variant"]), _label(r["_point"]) if isinstance(r["_point"], (int, float))
                           else str(r["_point"]), int(number(r["particles.count"]))), []).append(r)
    out = []
    for (variant, point, count), members in groups.items():
        angles = np.array([number(r["angle_of_repose_deg"]) for r in members if r["status"] == "ok"])
        angles = angles[np.isfinite(angles)]
        statuses: dict = {}
        for r in members:
            key = r["test_status"] or r["status"]
            statuses[key] = statuses.get(key, 0) + 1
        out.append({
            "variant": variant, "point": point, "count": count, "runs": len(members),
            "statuses": statuses, "n_angles": int(angles.size),
            "angle_mean_deg": float(angles.mean()) if angles.size else None,
            "angle_sd_deg": float(angles.std(ddof=1)) if angles.size > 1 else None,
            "bond_number": _mean(members, "bond_number"),
            "heap_radius_over_mean_diameter": _mean(members, "heap_radius_over_mean_diameter"),
            "opening_over_largest_diameter": _mean(members, "opening_over_largest_diameter"),
            "wall_s": _mean(members, "wall_s"), "cpu_s": _mean(members, "cpu_s"),
        })
    order = {"clog-map": lambda r: (r["variant"], float(r["point"]) if _is_number(r["point"]) else 0.0),
             "convergence": lambda r: (r["variant"], r["point"], r["count"])}[study]
    return sorted(out, key=order)


def _is_number(text) -> bool:
    return math.isfinite(number(text))


def _mean(rows, key):
    values = np.array([number(r.get(key)) for r in rows])
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else None


def _fmt(value, spec=".1f", missing="-"):
    return missing if value is None else format(value, spec)


def write_summary(study: str, summary: list, out: Path) -> None:
    if study == "clog-map":
        head = ["apparatus", "surface energy (J/m^2)", "Bo", "status", "angle (deg)", "heap radius / d",
                "wall (s)", "CPU (s)"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in summary:
            lines.append("| " + " | ".join([
                r["variant"], r["point"], _fmt(r["bond_number"], ".3g"),
                ", ".join(f"{k}" + (f" x{v}" if v > 1 else "") for k, v in r["statuses"].items()),
                _fmt(r["angle_mean_deg"]), _fmt(r["heap_radius_over_mean_diameter"]),
                _fmt(r["wall_s"], ".0f"), _fmt(r["cpu_s"], ".0f")]) + " |")
    else:
        head = ["apparatus", "point", "particles (whole test)", "seeds (angles)", "angle mean (deg)", "sd (deg)",
                "heap radius / d", "opening / d_max", "wall per run (s)", "CPU per run (s)", "statuses"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in summary:
            lines.append("| " + " | ".join([
                r["variant"], r["point"], f"{r['count']:,}", f"{r['runs']} ({r['n_angles']})",
                _fmt(r["angle_mean_deg"], ".2f"), _fmt(r["angle_sd_deg"], ".2f"),
                _fmt(r["heap_radius_over_mean_diameter"]), _fmt(r["opening_over_largest_diameter"]),
                _fmt(r["wall_s"], ".0f"), _fmt(r["cpu_s"], ".0f"),
                ", ".join(f"{k} x{v}" for k, v in r["statuses"].items())]) + " |")
    atomic_write_text(out / "summary.md", f"# {study}\n\n" + "\n".join(lines) + "\n")
    plot(study, summary, out / f"{study}.png")


def plot(study: str, summary: list, path: Path) -> None:
    fig = figure((8.0, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    groups: dict = {}
    for r in summary:
        key = r["variant"] if study == "clog-map" else f"{r['variant']}, {r['point']}"
        groups.setdefault(key, []).append(r)
    xs = []
    for index, (key, rows) in enumerate(groups.items()):
        if study == "clog-map":
            x = np.array([max(float(r["point"]), 3e-5) for r in rows])
            ax.set_xscale("log")
            ax.set_xlabel("soil-soil surface energy (J/m^2; 0 drawn at 3e-5)")
        else:
            x = np.array([r["count"] for r in rows], float)
            ax.set_xscale("log")
            ax.set_xlabel("particles (the whole test's charge)")
        y = np.array([r["angle_mean_deg"] if r["angle_mean_deg"] is not None else np.nan for r in rows])
        sd = np.array([r["angle_sd_deg"] if r["angle_sd_deg"] is not None else 0.0 for r in rows])
        xs += list(x)
        line = ax.errorbar(x, y, yerr=sd, marker="o", capsize=3, label=key)
        if study == "clog-map":  # runs without an angle: their status at the bottom, one row per variant
            for xi, r in zip(x, rows):
                if r["angle_mean_deg"] is None:
                    ax.plot([xi], [1.5 + 4.0 * index], marker="x", color=line[0].get_color())
                    ax.annotate(next(iter(r["statuses"])), (xi * 1.08, 1.0 + 4.0 * index), fontsize=7,
                                color=line[0].get_color())
    if xs:
        ax.set_xlim(min(xs) / 1.6, max(xs) * 2.5)
    ax.axhline(36.6, color="0.5", ls="--", lw=0.8, label="real soil 36.6 deg")
    ax.set_ylabel("angle of repose (deg)")
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=7)
    ax.set_title(f"angle-of-repose apparatus: {study}")
    save_png(fig, path, dpi=110)


def read_study_rows(folder: str | Path) -> list[dict]:
    """The finished runs of a study folder (its ``runs.csv``)."""
    import csv
    path = Path(folder) / "runs.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{folder}: no runs.csv (not a study folder, or nothing finished yet)")
    with path.open(newline="", encoding="utf-8") as stream:
        return list(csv.DictReader(stream))


def _difference_se(a: dict, b: dict) -> float:
    """Standard error of the difference of two summary rows' mean angles (their standard errors combined)."""
    return math.sqrt(sum((x["angle_sd_deg"] or 0.0) ** 2 / max(x["n_angles"], 1) for x in (a, b)))


def convergence_report(folders, out: str | Path) -> list[dict]:
    """One convergence table and plot from several study folders (e.g. the quarter and the whole
    cylinder): ``out/convergence.md`` and ``out/convergence.png``.  Each row also gives the
    difference of its mean from the mean at the largest size of the same apparatus and point,
    with the standard error of that difference (the two means' standard errors combined)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r for folder in folders for r in read_study_rows(folder)]
    summary = summarise("convergence", rows)
    largest: dict = {}
    for r in summary:
        if r["angle_mean_deg"] is not None and r["count"] >= largest.get((r["variant"], r["point"]), {"count": 0})["count"]:
            largest[(r["variant"], r["point"])] = r
    for r in summary:
        ref = largest.get((r["variant"], r["point"]))
        r["vs_largest_deg"] = r["vs_largest_se_deg"] = None
        if ref is not None and r is not ref and r["angle_mean_deg"] is not None:
            r["vs_largest_deg"] = r["angle_mean_deg"] - ref["angle_mean_deg"]
            r["vs_largest_se_deg"] = _difference_se(r, ref)
    head = ["apparatus", "point", "Bo", "particles (whole test)", "seeds (angles)", "angle mean (deg)", "sd (deg)",
            "minus largest size (deg)", "heap radius / d", "wall per run (s)", "CPU per run (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in summary:
        diff = ("-" if r["vs_largest_deg"] is None else f"{r['vs_largest_deg']:+.2f} +- {r['vs_largest_se_deg']:.2f}")
        lines.append("| " + " | ".join([
            r["variant"], r["point"], _fmt(r["bond_number"], ".2g"), f"{r['count']:,}", f"{r['runs']} ({r['n_angles']})",
            _fmt(r["angle_mean_deg"], ".2f"), _fmt(r["angle_sd_deg"], ".2f"), diff,
            _fmt(r["heap_radius_over_mean_diameter"]), _fmt(r["wall_s"], ".0f"), _fmt(r["cpu_s"], ".0f")]) + " |")
    atomic_write_text(out / "convergence.md", "# convergence\n\n" + "\n".join(lines) + "\n")
    plot("convergence", summary, out / "convergence.png")
    return summary


def precision_report(f64_folders, f32_folders, out: str | Path) -> list[dict]:
    """The f32 check: the same study (apparatus, points, sizes, seeds) run in f64 and in f32
    (``simulation.precision``), group by group: both means and sds, the difference with its
    standard error, and whether the difference is below the seed spread (the two sds pooled).
    Writes ``out/precision.md``; returns the rows."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {name: {(r["variant"], r["point"], r["count"]): r
                   for r in summarise("convergence", [row for folder in folders for row in read_study_rows(folder)])}
            for name, folders in (("f64", f64_folders), ("f32", f32_folders))}
    rows = []
    for key in sorted(set(runs["f64"]) & set(runs["f32"])):
        a, b = runs["f64"][key], runs["f32"][key]
        row = {"variant": key[0], "point": key[1], "count": key[2], "f64": a, "f32": b,
               "diff_deg": None, "diff_se_deg": None, "spread_deg": None, "within_spread": None}
        if a["angle_mean_deg"] is not None and b["angle_mean_deg"] is not None:
            row["diff_deg"] = b["angle_mean_deg"] - a["angle_mean_deg"]
            row["diff_se_deg"] = _difference_se(a, b)
            if a["angle_sd_deg"] is not None and b["angle_sd_deg"] is not None:
                dof = [x["n_angles"] - 1 for x in (a, b)]
                row["spread_deg"] = math.sqrt((dof[0] * a["angle_sd_deg"] ** 2 + dof[1] * b["angle_sd_deg"] ** 2)
                                              / sum(dof))
                row["within_spread"] = abs(row["diff_deg"]) < row["spread_deg"]
        rows.append(row)
    head = ["apparatus", "point", "particles", "f64 mean +- sd (n)", "f32 mean +- sd (n)", "f32 - f64 (deg)",
            "seed spread (deg)", "within spread", "CPU per run f64 / f32 (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cell(x):
        return f"{_fmt(x['angle_mean_deg'], '.2f')} +- {_fmt(x['angle_sd_deg'], '.2f')} ({x['n_angles']})"

    for r in rows:
        diff = "-" if r["diff_deg"] is None else f"{r['diff_deg']:+.2f} +- {r['diff_se_deg']:.2f}"
        verdict = {None: "-", True: "yes", False: "no"}[r["within_spread"]]
        lines.append("| " + " | ".join([
            r["variant"], r["point"], f"{r['count']:,}", cell(r["f64"]), cell(r["f32"]), diff,
            _fmt(r["spread_deg"], ".2f"), verdict,
            f"{_fmt(r['f64']['cpu_s'], '.0f')} / {_fmt(r['f32']['cpu_s'], '.0f')}"]) + " |")
    atomic_write_text(out / "precision.md", "# f32 against f64\n\n" + "\n".join(lines) + "\n")
    return rows


# ---- command line -----------------------------------------------------------------------------

def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected comma-separated numbers") from None


def _points(text: str) -> dict:
    out = {}
    for item in [t for t in text.split(",") if t.strip()]:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--points {item!r}: expected NAME=SURFACE_ENERGY")
        out[name.strip()] = _floats(value, "--points")[0]
    return out


def add_command(subparsers) -> None:
    p = subparsers.add_parser(
        "repose-study", help="clog map and size convergence of the angle-of-repose apparatus",
        description=__doc__.split("\n\n")[1], formatter_class=help_formatter())
    p.add_argument("study", choices=("clog-map", "convergence"), help="which study")
    p.add_argument("--out", required=True, help="study folder (resumed if it exists)")
    p.add_argument("--variants", default=None,
                   help="apparatus variants, e.g. funnel:10,cylinder (default: clog-map "
                        f"{','.join(CLOG_MAP_VARIANTS)}; convergence funnel:10,cylinder)")
    p.add_argument("--energies", default=None, help="clog-map surface energies in J/m^2 (default "
                                                    f"{','.join(map(_label, CLOG_MAP_ENERGIES))})")
    p.add_argument("--counts", default=None, help="convergence particle counts (default "
                                                  f"{','.join(map(str, CONVERGENCE_COUNTS))})")
    p.add_argument("--points", default=None, help="convergence points NAME=SURFACE_ENERGY,... (default "
                                                  + ",".join(f"{k}={v:g}" for k, v in CONVERGENCE_POINTS.items()) + ")")
    p.add_argument("--seeds", type=int, default=3, help="seeds per convergence size")
    p.add_argument("--large-seeds", type=int, default=2, help="seeds at the sizes from --large-from on")
    p.add_argument("--large-from", type=int, default=20000, help="particle count from which --large-seeds apply")
    p.add_argument("--preset", default="saline-soil", help="material preset")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="configuration override for every run (repeatable)")
    p.add_argument("--seed", type=seed_number, default=1, help="first seed")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: must be >= 1")
    for name in ("seeds", "large_seeds"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    result = run_study(
        args.study, args.out,
        variants=[v.strip() for v in args.variants.split(",") if v.strip()] if args.variants else None,
        energies=_floats(args.energies, "--energies") if args.energies else None,
        counts=[int(c) for c in _floats(args.counts, "--counts")] if args.counts else None,
        points=_points(args.points) if args.points else None, seeds=args.seeds, large_seeds=args.large_seeds,
        large_from=args.large_from, preset=args.preset, overrides=args.overrides, seed=args.seed,
        workers=args.workers, progress=not args.quiet)
    print((Path(args.out) / "summary.md").read_text())
    print(f"{result['runs']} runs -> {args.out}/runs.csv, summary.md, {args.study}.png")
    return 0
