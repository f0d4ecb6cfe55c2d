"""CSV readers with validation, and the reduction of each kind of lab sheet.

Every reader accepts a file path (or an ``importlib.resources`` traversable), skips blank lines and
lines starting with ``#`` (the first ``# source: ...`` comment is kept as the file's provenance),
checks the columns (an error names the missing column and the columns found) and every value
(an error names the data row, counted from 1 after the header, its file line, the column and the
value). Column names and their units are listed in :mod:`soil_dem.experiments.lab`.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import formulas as F
from .texture import SUM_TOLERANCE_PCT, classify_texture_international


class LabDataError(ValueError):
    """A lab sheet is malformed or holds a reading that cannot be right."""


@dataclass
class Sheet:
    """A CSV table read as strings, with the file line of each data row."""

    label: str
    frame: pd.DataFrame
    lines: list[int]
    source_note: str = ""
    comments: list[str] = field(default_factory=list)

    def where(self, i: int) -> str:
        return f"{self.label}: row {i + 1} (line {self.lines[i]})"

    def has(self, column: str) -> bool:
        return column in self.frame.columns

    def pick(self, alternatives: dict[str, float], what: str) -> tuple[str, float]:
        """The one column present among ``alternatives`` (name -> factor to SI / base unit)."""
        present = [c for c in alternatives if self.has(c)]
        if not present:
            raise LabDataError(
                f"{self.label}: missing column for {what}: need one of "
                f"{', '.join(repr(c) for c in alternatives)} (columns found: "
                f"{', '.join(repr(c) for c in self.frame.columns)})")
        if len(present) > 1:
            raise LabDataError(f"{self.label}: give only one of the columns "
                               f"{', '.join(repr(c) for c in present)} for {what}")
        return present[0], alternatives[present[0]]

    def require(self, *columns: str) -> None:
        for c in columns:
            if not self.has(c):
                raise LabDataError(f"{self.label}: missing column {c!r} (columns found: "
                                   f"{', '.join(repr(x) for x in self.frame.columns)})")

    def text(self, column: str) -> list[str]:
        out = []
        for i, v in enumerate(self.frame[column].tolist()):
            if v is None or pd.isna(v) or str(v).strip() == "":
                raise LabDataError(f"{self.where(i)}: column {column!r} is empty")
            out.append(str(v).strip())
        return out

    def numbers(self, column: str, *, what: str = "", nonnegative: bool = True,
                positive: bool = False, scale: float = 1.0) -> np.ndarray:
        """Column as floats (times ``scale``), refusing blanks, non-numbers and bad signs."""
        what = what or column
        out = np.empty(len(self.frame))
        for i, raw in enumerate(self.frame[column].tolist()):
            s = "" if raw is None or pd.isna(raw) else str(raw).strip()
            if s == "":
                raise LabDataError(f"{self.where(i)}: {what} ({column}) is empty")
            try:
                v = float(s)
            except ValueError:
                raise LabDataError(f"{self.where(i)}: {what} ({column}) = {s!r} is not a number") \
                    from None
            if not math.isfinite(v):
                raise LabDataError(f"{self.where(i)}: {what} ({column}) = {s!r} is not finite")
            if positive and not v > 0:
                raise LabDataError(f"{self.where(i)}: {what} ({column}) = {v:g} must be positive")
            if nonnegative and v < 0:
                raise LabDataError(f"{self.where(i)}: negative {what} ({column}) = {v:g}")
            out[i] = v * scale
        return out


def read_sheet(source: Any, label: str | None = None) -> Sheet:
    """Read a CSV lab sheet (comment lines start with ``#``) into a :class:`Sheet` of strings."""
    label = label or str(source)
    try:
        text = source.read_text(encoding="utf-8-sig") if hasattr(source, "read_text") \
            else Path(source).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(f"lab data file not found: {label}") from None
    except (IsADirectoryError, UnicodeDecodeError) as exc:
        raise LabDataError(f"{label}: cannot read as a UTF-8 CSV file ({exc})") from None
    kept: list[tuple[int, str]] = []
    comments: list[str] = []
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            comments.append(stripped[1:].strip())
            continue
        kept.append((n, line))
    if not kept:
        raise LabDataError(f"{label}: no header line (file is empty or only comments)")
    try:
        frame = pd.read_csv(io.StringIO("\n".join(line for _, line in kept)), dtype=str,
                            keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise LabDataError(f"{label}: malformed CSV ({str(exc).strip()})") from None
    frame.columns = [str(c).strip().lower() for c in frame.columns]
    if len(frame) != len(kept) - 1:
        raise LabDataError(f"{label}: quoted fields spanning lines are not supported")
    if frame.empty:
        raise LabDataError(f"{label}: no data rows after the header")
    note_parts: list[str] = []
    for c in comments:  # the "source:" comment and its continuation lines, up to "columns:"
        if not note_parts:
            if c.lower().startswith("source:"):
                note_parts.append(c.split(":", 1)[1].strip())
        elif c.lower().startswith("columns:"):
            break
        else:
            note_parts.append(c)
    note = " ".join(p for p in note_parts if p)
    return Sheet(label, frame, [n for n, _ in kept[1:]], note, comments)


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=float)
    std = float(v.std(ddof=1)) if v.size > 1 else None
    mean = float(v.mean())
    return {
        "n": int(v.size),
        "mean": mean,
        "std": std,
        "min": float(v.min()),
        "max": float(v.max()),
        "cv_pct": (100.0 * std / mean) if std is not None and mean else None,
    }


# --------------------------------------------------------------------------- density (eq. 1)

MASS_UNITS = {"_g": 1e-3, "_kg": 1.0}
VOLUME_UNITS = {"volume_cm3": 1e-6, "volume_m3": 1.0}


def reduce_density(sheet: Sheet, ring_volume_cm3: float = F.RING_VOLUME_CM3) -> dict:
    """Ring-cutter density per (area, layer) group, per area, per layer and overall [kg/m^3]."""
    sheet.require("area")
    layer_col = "layer_cm" if sheet.has("layer_cm") else ("layer" if sheet.has("layer") else None)
    if layer_col is None:
        raise LabDataError(f"{sheet.label}: missing column 'layer_cm' (or 'layer') (columns "
                           f"found: {', '.join(repr(c) for c in sheet.frame.columns)})")
    c1, f1 = sheet.pick({f"m1{u}": f for u, f in MASS_UNITS.items()}, "m1 (ring + soil mass)")
    c2, f2 = sheet.pick({f"m2{u}": f for u, f in MASS_UNITS.items()}, "m2 (clean ring mass)")
    m1 = sheet.numbers(c1, what="mass m1", scale=f1)
    m2 = sheet.numbers(c2, what="mass m2", scale=f2)
    vol_cols = [c for c in VOLUME_UNITS if sheet.has(c)]
    if len(vol_cols) > 1:
        raise LabDataError(f"{sheet.label}: give only one of the columns {vol_cols}")
    if vol_cols:
        vol = sheet.numbers(vol_cols[0], what="ring volume", positive=True,
                            scale=VOLUME_UNITS[vol_cols[0]])
    else:
        if not ring_volume_cm3 > 0:
            raise LabDataError(f"ring volume must be positive, got {ring_volume_cm3} cm^3")
        vol = np.full(len(m1), ring_volume_cm3 * 1e-6)
    for i in range(len(m1)):
        if not m1[i] > m2[i]:
            raise LabDataError(
                f"{sheet.where(i)}: m1 (ring + soil) = {m1[i] / f1:g} must exceed m2 (clean ring) = "
                f"{m2[i] / f2:g} ({c1} < {c2} or equal: no soil in the ring)")
    rho = F.ring_cutter_density(m1, m2, vol)
    df = pd.DataFrame({"area": sheet.text("area"), "layer": sheet.text(layer_col), "rho": rho})
    groups = []
    for (area, layer), g in df.groupby(["area", "layer"], sort=False):
        st = _stats(g["rho"].to_numpy())
        groups.append({"area": area, "layer": layer, "n": st["n"], "mean_kg_m3": st["mean"],
                       "std_kg_m3": st["std"]})
    by_area = {a: _stats(g["rho"].to_numpy()) for a, g in df.groupby("area", sort=False)}
    by_layer = {lay: _stats(g["rho"].to_numpy()) for lay, g in df.groupby("layer", sort=False)}
    overall = _stats(rho)
    group_means = np.array([g["mean_kg_m3"] for g in groups])
    return {
        "density_kg_m3": overall["mean"],
        "std_kg_m3": overall["std"],
        "min_kg_m3": overall["min"],
        "max_kg_m3": overall["max"],
        "cv_pct": overall["cv_pct"],
        "n_samples": overall["n"],
        "std_of_group_means_kg_m3": float(group_means.std(ddof=1)) if group_means.size > 1 else None,
        "range_of_area_means_kg_m3": float(np.ptp([s["mean"] for s in by_area.values()])),
        "range_of_layer_means_kg_m3": float(np.ptp([s["mean"] for s in by_layer.values()])),
        "by_area_layer": groups,
        "by_area": by_area,
        "by_layer": by_layer,
    }


# ------------------------------------------------------------------ direct shear (eq. 2, 3)

def _tau_from_sheet(sheet: Sheet, ring_coefficient: float, strength_col: str) -> np.ndarray:
    """Shear stress [kPa] from the ring readings (cross-checked against a printed strength)."""
    has_r = sheet.has("ring_reading_0p01mm")
    has_t = sheet.has(strength_col)
    if not (has_r or has_t):
        raise LabDataError(
            f"{sheet.label}: missing column: need 'ring_reading_0p01mm' or {strength_col!r} "
            f"(columns found: {', '.join(repr(c) for c in sheet.frame.columns)})")
    if has_r:
        reading = sheet.numbers("ring_reading_0p01mm", what="proving-ring reading")
        tau = F.proving_ring_stress_kpa(reading, ring_coefficient)
        if has_t:
            printed = sheet.numbers(strength_col, what="shear stress")
            for i, (a, b) in enumerate(zip(tau, printed)):
                if abs(a - b) > max(0.01, 1e-3 * abs(a)):
                    raise LabDataError(
                        f"{sheet.where(i)}: {strength_col} = {b:g} kPa disagrees with C x R = "
                        f"{ring_coefficient:g} x {reading[i]:g} = {a:.4g} kPa (eq. 2)")
        return np.atleast_1d(tau)
    return sheet.numbers(strength_col, what="shear stress")


def reduce_direct_shear(sheet: Sheet,
                        ring_coefficient: float = F.RING_COEFFICIENT_KPA_PER_0P01MM) -> dict:
    """Peak strengths per vertical stress (eq. 2) and the Mohr-Coulomb fit."""
    sheet.require("vertical_stress_kpa")
    sigma = sheet.numbers("vertical_stress_kpa", what="vertical stress")
    tau = _tau_from_sheet(sheet, ring_coefficient, "shear_strength_kpa")
    try:
        fit = F.fit_mohr_coulomb(sigma, tau)
    except ValueError as exc:
        raise LabDataError(f"{sheet.label}: {exc}") from None
    reading = sheet.numbers("ring_reading_0p01mm") if sheet.has("ring_reading_0p01mm") else None
    printed = (sheet.numbers("shear_strength_kpa")
               if reading is not None and sheet.has("shear_strength_kpa") else None)
    rows = []
    for i in range(len(sigma)):
        pred = fit.cohesion_kpa + fit.tan_phi * sigma[i]
        row = {"vertical_stress_kpa": float(sigma[i]), "shear_strength_kpa": float(tau[i]),
               "fit_residual_kpa": float(tau[i] - pred)}
        if reading is not None:
            row["ring_reading_0p01mm"] = float(reading[i])
        if printed is not None:
            row["printed_shear_strength_kpa"] = float(printed[i])
        rows.append(row)
    return {"ring_coefficient_kpa_per_0p01mm": ring_coefficient, "points": rows,
            "mohr_coulomb": fit.as_dict()}


def reduce_shear_curves(sheet: Sheet, *, specimen_height_m: float = F.SPECIMEN_HEIGHT_M,
                        ring_coefficient: float = F.RING_COEFFICIENT_KPA_PER_0P01MM,
                        shear_rate_mm_per_min: float = F.SHEAR_RATE_MM_PER_MIN,
                        initial_fraction: float = 0.5) -> dict:
    """Shear stress-displacement curves: peak per vertical stress and initial-slope modulus."""
    sheet.require("vertical_stress_kpa")
    sigma = sheet.numbers("vertical_stress_kpa", what="vertical stress")
    xcol, _ = sheet.pick({"time_s": 1.0, "displacement_mm": 1.0}, "the shear displacement")
    x = sheet.numbers(xcol, what="time" if xcol == "time_s" else "shear displacement")
    if xcol == "time_s":
        if not shear_rate_mm_per_min > 0:
            raise LabDataError(f"shear rate must be positive, got {shear_rate_mm_per_min} mm/min")
        disp = np.atleast_1d(F.shear_displacement_mm(x, shear_rate_mm_per_min))
    else:
        disp = x
    tau = _tau_from_sheet(sheet, ring_coefficient, "shear_stress_kpa")
    order: list[float] = []
    index: dict[float, list[int]] = {}
    for i, s in enumerate(sigma):
        if s not in index:
            order.append(s)
            index[s] = []
        elif index[s][-1] != i - 1:
            raise LabDataError(f"{sheet.where(i)}: rows of the curve at vertical stress {s:g} kPa "
                               f"must be contiguous")
        else:
            j = index[s][-1]
            if not disp[i] > disp[j]:
                raise LabDataError(
                    f"{sheet.where(i)}: {xcol} = {x[i]:g} does not increase along the curve at "
                    f"{s:g} kPa (previous row {x[j]:g})")
        index[s].append(i)
    curves = []
    for s in order:
        idx = index[s]
        if len(idx) < 2:
            raise LabDataError(f"{sheet.where(idx[0])}: the curve at {s:g} kPa has only one point")
        try:
            res = F.initial_shear_modulus_pa(disp[idx], tau[idx], specimen_height_m, initial_fraction)
        except ValueError as exc:
            raise LabDataError(f"{sheet.label}: curve at {s:g} kPa: {exc}") from None
        curves.append({"vertical_stress_kpa": float(s), "n_points": len(idx), **res})
    g = np.array([c["shear_modulus_pa"] for c in curves])
    return {
        "specimen_height_m": specimen_height_m,
        "shear_rate_mm_per_min": shear_rate_mm_per_min if xcol == "time_s" else None,
        "initial_fraction_of_peak": initial_fraction,
        "method": ("G = least-squares slope of tau [Pa] vs shear strain gamma = dL/h over the "
                   "leading points with tau <= initial_fraction x peak (at least two); "
                   "shear_modulus_pa is the mean over the vertical stresses"),
        "shear_modulus_pa": float(g.mean()),
        "shear_modulus_std_pa": float(g.std(ddof=1)) if g.size > 1 else None,
        "curves": curves,
        "reduced": {"vertical_stress_kpa": sigma, "displacement_mm": disp,
                    "shear_strain": disp * 1e-3 / specimen_height_m, "shear_stress_kpa": tau},
    }


# ---------------------------------------------------------------------------- sieve (eq. 4)

def reduce_sieve(sheet: Sheet) -> dict:
    """Mass percentage per size class (eq. 4) for each sample, and their mean."""
    ap_col = "aperture_mm"
    sheet.require(ap_col)
    mcol, mf = sheet.pick({"retained_mass_g": 1e-3, "retained_mass_kg": 1.0}, "the retained mass")
    ap = sheet.numbers(ap_col, what="sieve aperture")
    mass = sheet.numbers(mcol, what="retained mass", scale=mf)
    samples = sheet.text("sample") if sheet.has("sample") else ["all"] * len(ap)
    order: list[str] = []
    index: dict[str, list[int]] = {}
    for i, s in enumerate(samples):
        if s not in index:
            order.append(s)
            index[s] = []
        elif index[s][-1] != i - 1:
            raise LabDataError(f"{sheet.where(i)}: rows of sample {s!r} must be contiguous")
        else:
            j = index[s][-1]
            if not ap[i] < ap[j]:
                raise LabDataError(
                    f"{sheet.where(i)}: sieve data not monotone: aperture {ap[i]:g} mm does not "
                    f"decrease after {ap[j]:g} mm in sample {s!r} (list sieves coarse to fine, "
                    f"pan = 0 last)")
        index[s].append(i)
    ref = [float(a) for a in ap[index[order[0]]]]
    labels = []
    for k, a in enumerate(ref):
        if k == 0:
            labels.append(f"> {a:g} mm")
        elif a == 0:
            labels.append(f"< {ref[k - 1]:g} mm (pan)")
        else:
            labels.append(f"{a:g}-{ref[k - 1]:g} mm")
    if ref[-1] != 0:
        labels_note = "no pan row (aperture 0): material finer than the last sieve is not counted"
    else:
        labels_note = ""
    per_sample = {}
    for s in order:
        idx = index[s]
        if [float(a) for a in ap[idx]] != ref:
            raise LabDataError(f"{sheet.where(idx[0])}: sample {s!r} uses sieves "
                               f"{[float(a) for a in ap[idx]]} mm, not the first sample's {ref}")
        total = float(mass[idx].sum())
        if not total > 0:
            raise LabDataError(f"{sheet.where(idx[0])}: sample {s!r} has zero total mass")
        pct = F.mass_percentages(mass[idx])
        per_sample[s] = {"total_mass_kg": total, "mass_pct": [float(p) for p in pct]}
    mean_pct = np.mean([v["mass_pct"] for v in per_sample.values()], axis=0)
    out = {
        "apertures_mm": ref,
        "classes": labels,
        "mass_pct_mean": [float(p) for p in mean_pct],
        "samples": per_sample,
    }
    if labels_note:
        out["note"] = labels_note
    return out


# ------------------------------------------------------------------------- texture (Table 2)

TEXTURE_COLUMNS = {
    "clay": ("clay_lt_0p002mm_pct", "clay_pct"),
    "silt": ("silt_0p002_0p02mm_pct", "silt_pct"),
    "sand": ("sand_gt_0p02mm_pct", "sand_pct"),
}


def reduce_texture(sheet: Sheet) -> dict:
    """International texture class of every sampling area and of the mean composition."""
    area_col = "sampling_area" if sheet.has("sampling_area") else ("area" if sheet.has("area")
                                                                  else None)
    areas = sheet.text(area_col) if area_col else [str(i + 1) for i in range(len(sheet.frame))]
    vals = {}
    for name, alts in TEXTURE_COLUMNS.items():
        col, _ = sheet.pick({a: 1.0 for a in alts}, f"the {name} percentage")
        v = sheet.numbers(col, what=f"{name} percentage")
        for i, x in enumerate(v):
            if x > 100:
                raise LabDataError(f"{sheet.where(i)}: {name} percentage ({col}) = {x:g} exceeds 100")
        vals[name] = v
    rows = []
    for i, area in enumerate(areas):
        c, si, sa = vals["clay"][i], vals["silt"][i], vals["sand"][i]
        total = c + si + sa
        if abs(total - 100.0) > SUM_TOLERANCE_PCT:
            raise LabDataError(f"{sheet.where(i)}: clay + silt + sand = {total:g} %, not 100 % "
                               f"(tolerance {SUM_TOLERANCE_PCT:g})")
        rows.append({"area": area, "clay_pct": float(c), "silt_pct": float(si),
                     "sand_pct": float(sa),
                     "texture_class": classify_texture_international(c, si, sa)})
    mean = {k: float(np.mean(v)) for k, v in vals.items()}
    return {
        "system": "international (Atterberg/ISSS): clay < 0.002 mm, silt 0.002-0.02 mm, "
                  "sand 0.02-2 mm",
        "areas": rows,
        "mean_clay_pct": mean["clay"],
        "mean_silt_pct": mean["silt"],
        "mean_sand_pct": mean["sand"],
        "texture_class": classify_texture_international(mean["clay"], mean["silt"], mean["sand"]),
    }
