"""Lab-data reduction (the library behind ``soil-dem lab``): reduce the sheets to a summary,
a table and a simulator material, and write them."""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from soil_dem.io_utils import atomic_write_text

from ..plotting import figure, save_png
from . import formulas as F
from .tables import (
    LabDataError,
    read_sheet,
    reduce_density,
    reduce_direct_shear,
    reduce_shear_curves,
    reduce_sieve,
    reduce_texture,
)

#: Shipped example inputs (``experiments/data``), per input kind.
EXAMPLE_FILES = {
    "density": "example_ring_cutter_density.csv",
    "shear": "paper_table1_direct_shear.csv",
    "shear_curves": "example_shear_curves.csv",
    "sieve": "example_sieve.csv",
    "texture": "paper_table2_particle_fractions.csv",
}

#: What the paper itself states (for comparison only; never used as a result).
PAPER_REPORTED = {
    "density_kg_m3": 1622.5,
    "shear_modulus_pa": 3.76e7,
    "poisson_ratio": 0.30,
    "k0": 0.43,
    "texture_class_table2": "sandy loam",
    "texture_class_text": "silty clay ('chalky clay' / 'chalky sandy clay' in text and conclusions)",
    "particle_distribution": {"radii_m": list(F.PAPER_PARTICLE_RADII_M),
                              "mass_fractions": [p / 100 for p in F.PAPER_PARTICLE_MASS_PCT]},
    "notes": [
        "Table 3 lists the soil shear modulus as 5.74e6 MPa, inconsistent with the text's 3.76e7 Pa.",
        "The paper does not tabulate the ring-cutter masses (Fig. 2), the shear curves (Fig. 4) "
        "or the sieve masses (Fig. 5).",
    ],
}

MATERIAL_DESCRIPTION = "saline soil, reduced from lab data by soil-dem lab"


@dataclass
class LabResult:
    """Everything ``reduce_lab`` produces."""

    summary: dict
    material: dict | None
    curves: dict | None = None          # reduced shear curves (arrays), for the CSV and the plot
    table_rows: list[tuple[str, str, str, str]] = field(default_factory=list)


# ----------------------------------------------------------------------------- helpers

def _jsonable(obj: Any) -> Any:
    """numpy -> Python, non-finite floats -> None, recursively."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _toml_float(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot write a non-finite number ({x}) to the material file")
    return repr(float(f"{x:.6g}"))


def material_toml(name: str, material: dict) -> str:
    """The ``[materials.NAME]`` table the simulator reads, written by hand (no dependency)."""
    if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        raise ValueError(f"material name {name!r} must use only letters, digits, '_' and '-'")
    lines = ["# written by soil-dem lab", f"[materials.{name}]"]
    for key, value in material.items():
        if isinstance(value, str):
            lines.append(f"{key} = {json.dumps(value, ensure_ascii=False)}")
        else:
            lines.append(f"{key} = {_toml_float(value)}")
    return "\n".join(lines) + "\n"


def _open_input(kind: str, path: str | os.PathLike | None, use_examples: bool):
    """(sheet, source record) for one input kind, or (None, None) when not available."""
    if path is not None:
        sheet = read_sheet(Path(path), str(path))
        src = {"file": str(path), "kind": "user"}
        if sheet.source_note:
            src["note"] = sheet.source_note
        return sheet, src
    if not use_examples:
        return None, None
    name = EXAMPLE_FILES[kind]
    label = f"experiments/data/{name}"
    sheet = read_sheet(resources.files("experiments").joinpath("data", name), label)
    note = sheet.source_note
    kind_label = ("paper" if note.lower().startswith("paper")
                  else "illustrative" if "illustrative" in note.lower() else "shipped")
    return sheet, {"file": label, "kind": kind_label, "note": note}


def _fmt(x: float | None, digits: int = 4) -> str:
    if x is None:
        return "-"
    if abs(x) >= 1e5 or (abs(x) < 1e-3 and x != 0):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _src_short(src: dict | None) -> str:
    if not src:
        return "-"
    if src["kind"] == "paper":
        m = re.match(r"paper (Table \d+)", src.get("note", ""))
        return f"paper {m.group(1)}" if m else "paper"
    if src["kind"] == "illustrative":
        return "ILLUSTRATIVE example"
    return f"user: {Path(src['file']).name}"


# ----------------------------------------------------------------------------- reduction

def reduce_lab(density=None, shear=None, shear_curves=None, sieve=None, texture=None, *,
               use_examples: bool = True,
               k0: float = F.PAPER_K0,
               specimen_height_m: float = F.SPECIMEN_HEIGHT_M,
               ring_volume_cm3: float = F.RING_VOLUME_CM3,
               ring_coefficient: float = F.RING_COEFFICIENT_KPA_PER_0P01MM,
               shear_rate_mm_per_min: float = F.SHEAR_RATE_MM_PER_MIN,
               initial_fraction: float = 0.5,
               particle_distribution: str = "auto",
               particle_radii_m=F.PAPER_PARTICLE_RADII_M,
               sim_shear_modulus_pa: float | None = None,
               material_name: str = "soil") -> LabResult:
    """Reduce the lab sheets (paths; ``None`` -> shipped example unless ``use_examples`` is off).

    ``particle_distribution``: ``"paper"`` (the paper's 27 / 48.4 / 24.6 % at 1.0 / 1.5 / 2.0 mm),
    ``"sieve"`` (sieve classes lumped onto ``particle_radii_m``, see
    :func:`~soil_dem.experiments.lab.formulas.lump_sieve_classes`) or ``"auto"`` (sieve when a sieve file
    was given, else paper).
    """
    if not ring_coefficient > 0:
        raise LabDataError(f"proving-ring coefficient must be positive, got {ring_coefficient}")
    if not specimen_height_m > 0:
        raise LabDataError(f"specimen height must be positive, got {specimen_height_m} m")
    if particle_distribution not in ("auto", "paper", "sieve"):
        raise LabDataError(f"particle_distribution must be auto, paper or sieve, "
                           f"got {particle_distribution!r}")
    if sim_shear_modulus_pa is not None and not (math.isfinite(sim_shear_modulus_pa)
                                                 and sim_shear_modulus_pa > 0):
        raise LabDataError(f"simulator shear modulus must be positive, got {sim_shear_modulus_pa}")
    try:
        poisson = F.poisson_from_k0(k0)
    except ValueError as exc:
        raise LabDataError(str(exc)) from None
    sources: dict[str, Any] = {}
    warnings: list[str] = []
    s: dict[str, Any] = {}

    sheet, src = _open_input("density", density, use_examples)
    dens = reduce_density(sheet, ring_volume_cm3) if sheet is not None else None
    sources["density"] = src

    sheet, src = _open_input("shear", shear, use_examples)
    ds = reduce_direct_shear(sheet, ring_coefficient) if sheet is not None else None
    sources["direct_shear"] = src

    sheet, src = _open_input("shear_curves", shear_curves, use_examples)
    curves = (reduce_shear_curves(sheet, specimen_height_m=specimen_height_m,
                                  ring_coefficient=ring_coefficient,
                                  shear_rate_mm_per_min=shear_rate_mm_per_min,
                                  initial_fraction=initial_fraction)
              if sheet is not None else None)
    sources["shear_curves"] = src
    reduced_curves = curves.pop("reduced") if curves else None

    sheet, src = _open_input("sieve", sieve, use_examples)
    sv = reduce_sieve(sheet) if sheet is not None else None
    sources["sieve"] = src

    sheet, src = _open_input("texture", texture, use_examples)
    tx = reduce_texture(sheet) if sheet is not None else None
    sources["texture"] = src

    # Mohr-Coulomb: from the strength table, else from the curves' peaks
    mc = None
    if ds is not None:
        mc = ds["mohr_coulomb"]
        sources["mohr_coulomb"] = "direct-shear strengths (" + _src_short(sources["direct_shear"]) + ")"
    if curves is not None:
        peaks = [(c["vertical_stress_kpa"], c["peak_shear_stress_kpa"]) for c in curves["curves"]]
        if len({p[0] for p in peaks}) >= 2:
            fit = F.fit_mohr_coulomb([p[0] for p in peaks], [p[1] for p in peaks]).as_dict()
            curves["mohr_coulomb_from_peaks"] = fit
            if mc is None:
                mc = fit
                sources["mohr_coulomb"] = ("shear-curve peaks ("
                                           + _src_short(sources["shear_curves"]) + ")")
        if ds is not None:
            table = {p["vertical_stress_kpa"]: p["shear_strength_kpa"] for p in ds["points"]}
            curves["peak_vs_strength_table"] = [
                {"vertical_stress_kpa": sig, "curve_peak_kpa": pk, "table_kpa": table[sig],
                 "difference_kpa": pk - table[sig]} for sig, pk in peaks if sig in table]
    if mc is None:
        warnings.append("no direct-shear data: cohesion and friction angle not determined")
    else:
        if mc["cohesion_kpa"] < 0:
            warnings.append(f"negative cohesion {mc['cohesion_kpa']:.3g} kPa from the fit")
        if mc["friction_angle_deg"] <= 0:
            warnings.append(f"non-positive friction angle {mc['friction_angle_deg']:.3g} deg")

    k0j = F.k0_jaky(mc["friction_angle_deg"]) if mc is not None else None
    if k0j is not None and not k0j > 0:
        k0j = None

    # particle distribution
    derived = None
    if sv is not None:
        try:
            derived = F.lump_sieve_classes(list(reversed(sv["mass_pct_mean"])), particle_radii_m,
                                           list(reversed(sv["classes"])))
        except ValueError as exc:
            if particle_distribution == "sieve" or (particle_distribution == "auto"
                                                    and sieve is not None):
                raise LabDataError(f"sieve -> particle distribution: {exc}") from None
            warnings.append(f"sieve -> particle distribution: {exc}")
        if derived is not None:
            sv["derived_particle_distribution"] = derived
    mode = particle_distribution
    if mode == "auto":
        mode = "sieve" if sieve is not None else "paper"
    if mode == "sieve":
        if derived is None:
            raise LabDataError("particle_distribution 'sieve' needs sieve data")
        pd_out = {"radii_m": derived["radii_m"], "mass_fractions": derived["mass_fractions"]}
        sources["particle_distribution"] = ("sieve classes lumped by rank onto the radii ("
                                            + _src_short(sources["sieve"]) + ")")
    else:
        pd_out = {"radii_m": list(F.PAPER_PARTICLE_RADII_M),
                  "mass_fractions": [p / 100 for p in F.PAPER_PARTICLE_MASS_PCT]}
        sources["particle_distribution"] = ("paper: simplified EDEM setting 27 % / 48.4 % / "
                                            "24.6 % at radius 1.0 / 1.5 / 2.0 mm")
    sources["poisson_ratio"] = f"eq. 7 from K0 = {k0:g} (--k0; the paper's handbook value is 0.43)"

    g_lab = curves["shear_modulus_pa"] if curves else None
    s.update({
        "density_kg_m3": dens["density_kg_m3"] if dens else None,
        "density_std_kg_m3": dens["std_kg_m3"] if dens else None,
        "cohesion_kpa": mc["cohesion_kpa"] if mc else None,
        "friction_angle_deg": mc["friction_angle_deg"] if mc else None,
        "mohr_coulomb_r2": mc["r2"] if mc else None,
        "shear_modulus_pa": g_lab,
        "poisson_ratio": poisson,
        "k0": float(k0),
        "k0_jaky": k0j,
        "poisson_ratio_from_jaky_k0": F.poisson_from_k0(k0j) if k0j else None,
        "texture_class": tx["texture_class"] if tx else None,
        "texture_classes_by_area": ({r["area"]: r["texture_class"] for r in tx["areas"]}
                                    if tx else None),
        "particle_distribution": pd_out,
        "sources": sources,
        "density": dens,
        "direct_shear": ds,
        "shear_curves": curves,
        "sieve": sv,
        "texture": tx,
        "parameters": {
            "k0": float(k0), "specimen_height_m": specimen_height_m,
            "ring_volume_cm3": ring_volume_cm3,
            "ring_coefficient_kpa_per_0p01mm": ring_coefficient,
            "shear_rate_mm_per_min": shear_rate_mm_per_min,
            "initial_fraction_of_peak": initial_fraction,
            "particle_radii_m": [float(r) for r in particle_radii_m],
            "particle_distribution": mode,
        },
        "paper_reported": PAPER_REPORTED,
        "warnings": warnings,
    })

    material = None
    if dens is not None and (g_lab is not None or sim_shear_modulus_pa is not None):
        material = {"density_kg_m3": dens["density_kg_m3"], "poisson_ratio": poisson}
        if sim_shear_modulus_pa is not None:
            material["shear_modulus_pa"] = float(sim_shear_modulus_pa)
            if g_lab is not None:
                material["measured_shear_modulus_pa"] = g_lab
        else:
            material["shear_modulus_pa"] = g_lab
        material["description"] = MATERIAL_DESCRIPTION
        material_toml(material_name, material)  # refuses a bad name or a non-finite number now
    else:
        warnings.append("material.toml not written: it needs density and shear-modulus data")
    s["material"] = {"name": material_name, **material} if material else None

    rows = [
        ("density", _fmt(s["density_kg_m3"], 5), "kg/m^3", _src_short(sources["density"])),
        ("density std", _fmt(s["density_std_kg_m3"], 3), "kg/m^3", _src_short(sources["density"])),
        ("cohesion c", _fmt(s["cohesion_kpa"]), "kPa", sources.get("mohr_coulomb", "-")),
        ("friction angle phi", _fmt(s["friction_angle_deg"]), "deg",
         sources.get("mohr_coulomb", "-")),
        ("Mohr-Coulomb R^2", _fmt(s["mohr_coulomb_r2"]), "-", sources.get("mohr_coulomb", "-")),
        ("shear modulus G (initial slope)", _fmt(g_lab), "Pa", _src_short(sources["shear_curves"])),
        ("Poisson's ratio (eq. 7)", _fmt(poisson, 3), "-", f"K0 = {k0:g}"),
        ("K0 Jaky = 1 - sin(phi)", _fmt(k0j, 3), "-", "cross-check"),
        ("Poisson's ratio from Jaky K0", _fmt(s["poisson_ratio_from_jaky_k0"], 3), "-",
         "cross-check"),
        ("texture class (mean)", s["texture_class"] or "-", "-", _src_short(sources["texture"])),
    ]
    if tx:
        for r in tx["areas"]:
            rows.append((f"  texture, area {r['area']}", r["texture_class"], "-",
                         _src_short(sources["texture"])))
    rows.append(("particle radii", " / ".join(f"{r * 1e3:g}" for r in pd_out["radii_m"]), "mm",
                 "paper" if mode == "paper" else _src_short(sources["sieve"])))
    rows.append(("particle mass fractions",
                 " / ".join(f"{100 * f:.1f}" for f in pd_out["mass_fractions"]), "%",
                 "paper" if mode == "paper" else _src_short(sources["sieve"])))
    return LabResult(_jsonable(s), material, reduced_curves, rows)


def format_table(rows) -> str:
    header = ("quantity", "value", "unit", "source")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(4)]
    line = "  ".join("-" * w for w in widths)
    out = ["  ".join(str(h).ljust(w) for h, w in zip(header, widths)), line]
    out += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(out)


def write_outputs(result: LabResult, out_dir: str | os.PathLike, material_name: str = "soil",
                  plot: bool = False) -> list[Path]:
    """summary.json, material.toml (when complete), shear_curves_reduced.csv, optional plot."""
    out = Path(out_dir)
    written = []
    p = out / "summary.json"
    atomic_write_text(p, json.dumps(result.summary, indent=2, allow_nan=False) + "\n")
    written.append(p)
    if result.material is not None:
        p = out / "material.toml"
        atomic_write_text(p, material_toml(material_name, result.material))
        written.append(p)
    if result.curves is not None:
        c = result.curves
        lines = ["vertical_stress_kpa,displacement_mm,shear_strain,shear_stress_kpa"]
        lines += [f"{a:g},{b:.6g},{d:.6g},{e:.6g}" for a, b, d, e in
                  zip(c["vertical_stress_kpa"], c["displacement_mm"], c["shear_strain"],
                      c["shear_stress_kpa"])]
        p = out / "shear_curves_reduced.csv"
        atomic_write_text(p, "\n".join(lines) + "\n")
        written.append(p)
    if plot:
        written.append(_plot(result, out / "lab_plots.png"))
    return written


def _plot(result: LabResult, path: Path) -> Path:
    s = result.summary
    fig = figure((10.0, 4.0))
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    ax = axes[0]
    if result.curves is not None:
        c = result.curves
        sig = np.asarray(c["vertical_stress_kpa"])
        for v in dict.fromkeys(sig.tolist()):
            m = sig == v
            ax.plot(np.asarray(c["displacement_mm"])[m], np.asarray(c["shear_stress_kpa"])[m],
                    label=f"{v:g} kPa")
        ax.legend(title="vertical stress")
    ax.set(xlabel="shear displacement dL [mm]", ylabel="shear stress [kPa]",
           title="shear stress-displacement")
    ax = axes[1]
    ds = s.get("direct_shear")
    if ds and s.get("cohesion_kpa") is not None:
        sig = np.array([p["vertical_stress_kpa"] for p in ds["points"]])
        tau = np.array([p["shear_strength_kpa"] for p in ds["points"]])
        ax.plot(sig, tau, "o", label="strength")
        xs = np.linspace(0, sig.max() * 1.05, 50)
        ax.plot(xs, s["cohesion_kpa"] + xs * math.tan(math.radians(s["friction_angle_deg"])),
                label=(f"c = {s['cohesion_kpa']:.2f} kPa, phi = {s['friction_angle_deg']:.2f} deg"))
        ax.legend()
    ax.set(xlabel="vertical stress [kPa]", ylabel="shear strength [kPa]", title="Mohr-Coulomb")
    save_png(fig, path, dpi=120)
    return path
