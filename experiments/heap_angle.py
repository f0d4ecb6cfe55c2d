"""Angle of repose of a DEM heap (virtual funnel test), measured automatically.

Soil falls from a funnel onto a round steel plate and forms a heap.  The paper reads the
angle with a protractor in the X and Y views, four readings per view (the left and right
flank in each view, twice).  Here the same readings are taken from the particle positions:

1. **Plate filter.**  Particles whose centre lies outside the plate radius (horizontally,
   from the plate centre) or whose centre is lower than ``plate_top - radius`` (they fell
   past the plate) rolled off; they are excluded and counted in ``particles_lost``.
   Non-finite positions are counted as lost too.
2. **Heap axis.**  By default the *top-weighted centroid*: the centroid of the particles
   whose top (``z + r``) lies in the upper 25 % of the heap height, each weighted by how far
   its top is above that level.  It sits on the apex of a symmetric heap and on the centre
   of the plateau of a truncated heap or plug.  ``axis="plate"`` uses the plate centre and
   ``axis=(x, y)`` a given point.  A centroid further than half the plate radius from the
   plate centre is rejected (the plate centre is used and the message says so).
3. **Surface profile per sector.**  ``n_sectors`` azimuthal sectors around the axis, sector
   ``k`` centred on azimuth ``2*pi*k/n_sectors`` (so sectors 0, n/4, n/2, 3n/4 are the
   ``+X``, ``+Y``, ``-X``, ``-Y`` readings of the paper's X and Y views; ``n_sectors`` must
   be a multiple of 4), of half-width ``sector_half_width_deg`` (default ``180/n_sectors``:
   the sectors tile the circle) and capped to a slice of lateral half-width
   ``sector_max_half_width_m`` (default ``STRIP_HALF_WIDTH_DIAMETERS`` = 3 mean diameters)
   about the sector's centre line -- like the vertical plane a protractor is held in.  The cap
   matters: the highest of *k* rough surface particles lies higher the larger *k* is, and in
   an uncapped wedge *k* grows with the radius, which tilts the profile and biases the angle
   low (about -0.3 deg for a surface roughness of 0.3 particle radii); in a slice of constant
   width the bias is the same at every radius and cancels in the slope.  Pass ``math.inf``
   to use the whole wedge.  Within each sector, radial bins of width ``radial_bin_m``; in
   every bin the highest particle top ``z + r`` is the surface height.  The fit uses the
   radial position of that particle (not the bin centre), which removes the bin
   quantisation; both are kept in the profile.  The default bin is *half* the mean particle
   diameter (``RADIAL_BIN_DIAMETERS``): since the top particle's own position is used, finer
   bins just add surface points to the fit (on synthetic heaps with a roughness of 0.3
   radii the scatter of a single reading drops from ~0.35 to ~0.27 deg compared with
   1-diameter bins); much finer bins would mostly pick interior particles.
4. **Apex height** ``H`` (above the plate top): the median of the five highest tops within
   two mean diameters of the axis -- robust to a single particle perched on the apex.
5. **Flank fit.**  A straight line ``z = a + b r`` is fitted to the profile points of one
   flank whose height above the plate lies between ``lower_fraction * H`` and
   ``upper_fraction * H`` (defaults 0.2 and 0.8); the angle is ``atan(-b)``.  The flank is
   the contiguous run of bins from the outermost bin above the band (outward of any crater)
   to the *toe* (the first of two consecutive bins below the band), so debris on the plate
   outside the toe is never fitted.  Surface holes -- bins more than ``HOLE_TOL_DIAMETERS``
   (0.5) diameters lower than some bin further out, which only caught interior particles
   (a void, or the narrow tip of a sector near the axis) -- are dropped, as the silhouette a
   protractor is laid against would ignore them.  The line is robust: a Theil-Sen start,
   then points beyond 3 robust sd (1.4826 MAD, floored at 0.1 diameter) are dropped and the
   rest refitted by least squares (twice).  R^2, point count and residual sd refer to the
   points kept.

   *Why 0.2-0.8:* the top of a poured heap is shaped by the funnel outlet (the heap grows
   up to the outlet and is truncated or cratered there, and the apex is rounded on the scale
   of a few particles) and the toe is concave (particles that roll down spread out on the
   plate, and at the plate rim they fall off).  Both regions bias the slope; the central
   60 % of the height is the straight flank a protractor is laid against.

   *Steep walls:* when the ``z(r)`` fit is steeper than ``STEEP_SWITCH_DEG`` (60 deg) or has
   fewer than ``MIN_FIT_POINTS`` points (a near-vertical wall spans one or two radial bins),
   the flank is refitted the other way round: in height bins of half a mean diameter within
   the band, the outermost particle edge ``rho + r`` is fitted as ``rho = a + b z`` and the angle
   is ``atan2(1, -b)`` (90 deg for a vertical wall, > 90 deg for an overhang).  Its R^2 is
   that of the ``rho``-on-``z`` regression and is *not* meaningful for a vertical wall (there
   is nothing to explain); use the residual sd there.
6. **Global cone fit.**  The flank points of all sectors (the per-sector inliers; ``r`` is
   the distance from the heap axis) fitted by plain least squares as one line
   ``z_top = H0 - r tan(theta)`` (or ``r(z)`` when most sectors needed the steep-wall fit).
   It reports ``angle_deg``, ``r2``, ``apex_height_m`` (``H0`` above the plate; ``None`` for
   a near-vertical ``r(z)`` fit), ``n_points`` and ``method``.  On an asymmetric heap it
   mixes flanks of different slope (R^2 drops well below the sectors'); trust the sector
   readings there.
7. **Axis refinement** (``refine_axis=True``, only for ``axis="centroid"``; a given axis is
   used as given): once the flanks are fitted, the apex is put
   where the two flank lines of each view meet (+X with -X, +Y with -Y, as the protractor's
   legs would) and the profiles are measured again about it.  Skipped when a flank needed the
   steep-wall fit or the shift exceeds ``AXIS_REFINE_MAX_DIAMETERS`` (5) diameters.  The
   top-weighted centroid alone leans towards the shallow side of an asymmetric heap, which
   mixes shallow-side particles into the top of the steep flank.

Status and thresholds (module constants, overridable by keyword):

* ``"no_heap"`` -- fewer than ``MIN_PARTICLES`` (30) particles on the plate (funnel clogged,
  nothing fell), or no flank could be fitted.  ``angle_of_repose_deg`` is ``None``.
* ``"flat"`` -- a layer without a measurable slope: the height band ``(upper - lower) * H``
  is thinner than ``FLAT_MIN_BAND_DIAMETERS`` (3) mean particle diameters (too thin to carry
  a slope), or the mean flank angle is below ``FLAT_ANGLE_DEG`` (5 deg), or the "wall" is the
  plate rim under a flat top (a layer covering the whole plate: the edge is where particles
  fell off, not a slope).  ``angle_of_repose_deg`` is ``0.0`` (the heap angle is ~0, which is
  the useful number for a calibration objective); the per-sector readings are kept when they
  were fitted and are NaN (``None`` in JSON) otherwise.
* ``"plug"`` -- a cohesive column: mean flank (wall) angle above ``PLUG_WALL_ANGLE_DEG`` (70)
  *and* a flat top (the run of radial bins, over all azimuths, from the axis out whose tops
  are within ``FLAT_TOP_TOL_DIAMETERS`` (1.5) diameters of the apex) at least
  ``PLUG_MIN_TOP_DIAMETERS`` (4) diameters wide, with the wall inside the plate (more than
  ``RIM_MARGIN_DIAMETERS`` (2) diameters from the rim).  The wall angle is reported in
  ``wall_angle_deg`` and ``angles_deg``; ``angle_of_repose_deg`` is ``None`` on purpose: a
  plug is not an angle of repose and must not be averaged with one.
* ``"heap"`` -- otherwise; ``angle_of_repose_deg`` is the mean of the sector readings.  A mean
  above 70 deg without a flat top stays a heap, with a warning in the message.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soil_dem.io_utils import atomic_write_text

from .plotting import figure, save_png

__all__ = [
    "HeapMeasurement",
    "SectorProfile",
    "measure_heap",
    "write_profile_csv",
    "write_measurement_json",
    "plot_heap",
    "cone_radius_height",
    "STATUS_HEAP",
    "STATUS_FLAT",
    "STATUS_NO_HEAP",
    "STATUS_PLUG",
]

STATUS_HEAP = "heap"
STATUS_FLAT = "flat"
STATUS_NO_HEAP = "no_heap"
STATUS_PLUG = "plug"

# -- thresholds (see the module docstring) -------------------------------------------
MIN_PARTICLES = 30
FLAT_MIN_BAND_DIAMETERS = 3.0
FLAT_ANGLE_DEG = 5.0
PLUG_WALL_ANGLE_DEG = 70.0
PLUG_MIN_TOP_DIAMETERS = 4.0
FLAT_TOP_TOL_DIAMETERS = 1.5
RIM_MARGIN_DIAMETERS = 2.0
STEEP_SWITCH_DEG = 60.0
MIN_FIT_POINTS = 4
APEX_REGION_DIAMETERS = 2.0
RADIAL_BIN_DIAMETERS = 0.5
WALL_BIN_DIAMETERS = 0.5
APEX_TOP_COUNT = 5
AXIS_TOP_FRACTION = 0.75
AXIS_REFINE_MAX_DIAMETERS = 5.0
CLIP_SIGMA = 3.0
HOLE_TOL_DIAMETERS = 0.5
STRIP_HALF_WIDTH_DIAMETERS = 3.0

FIT_Z_OF_R = "z(r)"
FIT_R_OF_Z = "r(z)"


# -- results ---------------------------------------------------------------------------
@dataclass
class SectorProfile:
    """Surface profile and flank fit of one azimuthal sector.

    Heights are absolute (same frame as the positions).  ``z_top_m`` is NaN in empty bins.
    ``used_in_fit`` marks the bins of the ``z(r)`` flank band; for a steep-wall ``r(z)`` fit
    the fitted points are ``wall_z_m`` / ``wall_r_m`` (``wall_used`` marks them).
    """

    label: str
    azimuth_deg: float
    r_bin_m: np.ndarray
    z_top_m: np.ndarray
    r_top_m: np.ndarray
    n_particles: np.ndarray
    used_in_fit: np.ndarray
    wall_z_m: np.ndarray
    wall_r_m: np.ndarray
    wall_used: np.ndarray
    fit_method: str | None = None
    slope: float = math.nan
    intercept: float = math.nan
    angle_deg: float = math.nan
    r2: float = math.nan
    n_points: int = 0
    residual_sd_m: float = math.nan
    base_radius_m: float = math.nan
    flat_top_radius_m: float = 0.0

    def fit_line(self, z_lo: float, z_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Two points (r, z) of the fitted flank line across the height band."""
        if self.fit_method is None or not math.isfinite(self.slope):
            return np.array([]), np.array([])
        z = np.array([z_lo, z_hi])
        if self.fit_method == FIT_Z_OF_R:
            if self.slope == 0.0:
                return np.array([]), np.array([])
            r = (z - self.intercept) / self.slope
        else:
            r = self.intercept + self.slope * z
        return r, z


@dataclass
class HeapMeasurement:
    """Result of :func:`measure_heap`; ``to_dict()`` is JSON-serialisable."""

    status: str
    message: str
    angle_of_repose_deg: float | None
    angles_deg: np.ndarray
    angle_sd_deg: float
    reading_labels: list[str]
    sector_azimuth_deg: np.ndarray
    fit_r2: np.ndarray
    fit_n_points: np.ndarray
    fit_residual_sd_m: np.ndarray
    fit_method: list[str | None]
    cone_fit: dict[str, Any]
    heap_height_m: float
    base_radius_m: float
    flat_top_radius_m: float
    wall_angle_deg: float | None
    particles_on_plate: int
    particles_lost: int
    lower_fraction: float
    upper_fraction: float
    plate_centre_xy: tuple[float, float]
    plate_radius_m: float
    plate_top_z_m: float
    axis_xy_m: tuple[float, float]
    radial_bin_m: float
    mean_diameter_m: float
    sector_half_width_deg: float
    sector_max_half_width_m: float
    profiles: list[SectorProfile] = field(default_factory=list)

    @property
    def band_z_m(self) -> tuple[float, float]:
        """Absolute heights of the fitted band (lower, upper)."""
        h = self.heap_height_m if math.isfinite(self.heap_height_m) else 0.0
        return (self.plate_top_z_m + self.lower_fraction * h,
                self.plate_top_z_m + self.upper_fraction * h)

    def view_angles_deg(self) -> dict[str, float]:
        """Mean of the two flank readings of the paper's X view (+X, -X) and Y view (+Y, -Y)."""
        out = {}
        for view in ("X", "Y"):
            vals = [self.angles_deg[self.reading_labels.index(s + view)] for s in "+-"
                    if (s + view) in self.reading_labels]
            vals = [v for v in vals if math.isfinite(v)]
            out[view] = float(np.mean(vals)) if vals else math.nan
        return out

    def to_dict(self, include_profiles: bool = False) -> dict[str, Any]:
        d: dict[str, Any] = {
            "status": self.status,
            "message": self.message,
            "angle_of_repose_deg": _num(self.angle_of_repose_deg),
            "angles_deg": _list(self.angles_deg),
            "angle_sd_deg": _num(self.angle_sd_deg),
            "reading_labels": list(self.reading_labels),
            "sector_azimuth_deg": _list(self.sector_azimuth_deg),
            "view_angles_deg": {k: _num(v) for k, v in self.view_angles_deg().items()},
            "fit_r2": _list(self.fit_r2),
            "fit_n_points": [int(n) for n in self.fit_n_points],
            "fit_residual_sd_m": _list(self.fit_residual_sd_m),
            "fit_method": list(self.fit_method),
            "cone_fit": {k: (v if v is None or isinstance(v, (str, int)) else _num(v))
                         for k, v in self.cone_fit.items()},
            "heap_height_m": _num(self.heap_height_m),
            "base_radius_m": _num(self.base_radius_m),
            "flat_top_radius_m": _num(self.flat_top_radius_m),
            "wall_angle_deg": _num(self.wall_angle_deg),
            "particles_on_plate": int(self.particles_on_plate),
            "particles_lost": int(self.particles_lost),
            "lower_fraction": float(self.lower_fraction),
            "upper_fraction": float(self.upper_fraction),
            "plate_centre_xy": [float(v) for v in self.plate_centre_xy],
            "plate_radius_m": float(self.plate_radius_m),
            "plate_top_z_m": float(self.plate_top_z_m),
            "axis_xy_m": [float(v) for v in self.axis_xy_m],
            "radial_bin_m": _num(self.radial_bin_m),
            "mean_diameter_m": _num(self.mean_diameter_m),
            "sector_half_width_deg": float(self.sector_half_width_deg),
            "sector_max_half_width_m": _num(self.sector_max_half_width_m),
        }
        if include_profiles:
            d["profiles"] = [
                {
                    "label": p.label,
                    "azimuth_deg": float(p.azimuth_deg),
                    "r_bin_m": _list(p.r_bin_m),
                    "z_top_m": _list(p.z_top_m),
                    "r_top_m": _list(p.r_top_m),
                    "used_in_fit": [bool(u) for u in p.used_in_fit],
                }
                for p in self.profiles
            ]
        return d


def _num(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _list(a: Any) -> list[float | None]:
    return [_num(v) for v in np.asarray(a, dtype=float).ravel()]


# -- fitting helpers -------------------------------------------------------------------
def _linfit(x: np.ndarray, y: np.ndarray, floor: float,
            robust: bool = True) -> dict[str, Any] | None:
    """Robust straight line ``y = a + b x``.

    Theil-Sen start (median of pairwise slopes), then points further than ``CLIP_SIGMA``
    robust standard deviations (1.4826 MAD, floored at ``floor``) from the line are dropped
    and the line is refitted by least squares on the rest (twice).  Surface holes (a bin
    whose highest particle is an interior one) and stray particles thus do not tilt the
    flank.  R^2, the point count and the residual sd refer to the retained points.
    ``robust=False``: plain least squares on all points.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = x.size
    if n < 2 or np.ptp(x) == 0.0:
        return None
    keep = np.ones(n, bool)
    if not robust:
        b, a = (float(v) for v in np.polyfit(x, y, 1))
        return _fit_stats(x, y, a, b, keep)
    i, j = np.triu_indices(n, 1)
    if i.size > 50_000:
        pick = np.random.default_rng(0).choice(i.size, 50_000, replace=False)
        i, j = i[pick], j[pick]
    dx = x[j] - x[i]
    ok = dx != 0.0
    b = float(np.median((y[j] - y[i])[ok] / dx[ok]))
    a = float(np.median(y - b * x))
    for _ in range(2):
        res = y - (a + b * x)
        centre = np.median(res[keep])
        scale = 1.4826 * float(np.median(np.abs(res[keep] - centre)))
        new = np.abs(res - centre) <= CLIP_SIGMA * max(scale, floor)
        if new.sum() < max(MIN_FIT_POINTS, 2) or np.ptp(x[new]) == 0.0:
            break
        keep = new
        b, a = (float(v) for v in np.polyfit(x[keep], y[keep], 1))
    return _fit_stats(x, y, a, b, keep)


def _fit_stats(x: np.ndarray, y: np.ndarray, a: float, b: float,
               keep: np.ndarray) -> dict[str, Any]:
    xs, ys = x[keep], y[keep]
    res = ys - (a + b * xs)
    ss_tot = float(np.sum((ys - ys.mean()) ** 2))
    ss_res = float(np.sum(res ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else math.nan
    dof = max(xs.size - 2, 1)
    return {"a": a, "b": b, "r2": r2, "n": int(xs.size), "sd": math.sqrt(ss_res / dof),
            "keep": keep}


def _angle_z_of_r(b: float) -> float:
    return math.degrees(math.atan(-b))


def _angle_r_of_z(b: float) -> float:
    return math.degrees(math.atan2(1.0, -b))


def _sector_label(k: int, n: int) -> str:
    quarter = n // 4
    names = {0: "+X", quarter: "+Y", 2 * quarter: "-X", 3 * quarter: "-Y"}
    return names.get(k, f"az{360.0 * k / n:05.1f}")


# -- main entry point ------------------------------------------------------------------
def measure_heap(
    positions_m: np.ndarray,
    radii_m: np.ndarray | float,
    *,
    plate_centre_xy: tuple[float, float] = (0.0, 0.0),
    plate_radius_m: float,
    plate_top_z_m: float = 0.0,
    n_sectors: int = 8,
    sector_half_width_deg: float | None = None,
    sector_max_half_width_m: float | None = None,
    radial_bin_m: float | None = None,
    lower_fraction: float = 0.2,
    upper_fraction: float = 0.8,
    axis: str | tuple[float, float] = "centroid",
    refine_axis: bool = True,
    min_particles: int = MIN_PARTICLES,
    flat_angle_deg: float = FLAT_ANGLE_DEG,
    flat_min_band_diameters: float = FLAT_MIN_BAND_DIAMETERS,
    plug_wall_angle_deg: float = PLUG_WALL_ANGLE_DEG,
    plug_min_top_diameters: float = PLUG_MIN_TOP_DIAMETERS,
) -> HeapMeasurement:
    """Measure the angle of repose of the heap formed by spheres on a round plate.

    ``positions_m`` (N, 3) are sphere centres, ``radii_m`` (N,) (or a scalar) their radii.
    ``sector_half_width_deg`` defaults to ``180 / n_sectors`` (the sectors tile the full
    circle), ``sector_max_half_width_m`` to 3 and ``radial_bin_m`` to 0.5 mean particle
    diameters.  See the module docstring for the method, the statuses and the thresholds.
    """
    pos = np.asarray(positions_m, dtype=float)
    if pos.size == 0:
        pos = pos.reshape(0, 3)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions_m must have shape (N, 3), got {pos.shape}")
    rad = np.broadcast_to(np.asarray(radii_m, dtype=float), (pos.shape[0],)).copy()
    if not (plate_radius_m > 0):
        raise ValueError("plate_radius_m must be positive")
    if n_sectors < 4 or n_sectors % 4:
        raise ValueError("n_sectors must be a positive multiple of 4 (to read +X, +Y, -X, -Y)")
    if not (0.0 <= lower_fraction < upper_fraction <= 1.0):
        raise ValueError("need 0 <= lower_fraction < upper_fraction <= 1")
    half_w = 180.0 / n_sectors if sector_half_width_deg is None else float(sector_half_width_deg)
    if not (0.0 < half_w <= 180.0):
        raise ValueError("sector_half_width_deg must be in (0, 180]")

    if isinstance(axis, str) and axis not in ("centroid", "plate"):
        raise ValueError("axis must be 'centroid', 'plate' or an (x, y) pair")
    if radial_bin_m is not None and not (radial_bin_m > 0):
        raise ValueError("radial_bin_m must be positive")
    cx, cy = (float(v) for v in plate_centre_xy)
    finite = np.all(np.isfinite(pos), axis=1) & np.isfinite(rad)
    rho_plate = np.hypot(pos[:, 0] - cx, pos[:, 1] - cy)
    with np.errstate(invalid="ignore"):
        on = finite & (rho_plate <= plate_radius_m) & (pos[:, 2] >= plate_top_z_m - rad)
    n_on = int(on.sum())
    n_lost = int(pos.shape[0] - n_on)
    p = pos[on]
    r = rad[on]
    top = p[:, 2] + r
    mean_d = float(2.0 * r.mean()) if n_on else math.nan
    bin_w = float(radial_bin_m) if radial_bin_m is not None else RADIAL_BIN_DIAMETERS * mean_d
    cap_w = (STRIP_HALF_WIDTH_DIAMETERS * mean_d if sector_max_half_width_m is None
             else float(sector_max_half_width_m))
    labels = [_sector_label(k, n_sectors) for k in range(n_sectors)]
    az_deg = np.arange(n_sectors) * 360.0 / n_sectors
    nan_s = np.full(n_sectors, math.nan)

    def result(status: str, message: str, **kw: Any) -> HeapMeasurement:
        base = dict(
            status=status, message=message, angle_of_repose_deg=None,
            angles_deg=nan_s.copy(), angle_sd_deg=math.nan, reading_labels=labels,
            sector_azimuth_deg=az_deg, fit_r2=nan_s.copy(),
            fit_n_points=np.zeros(n_sectors, int), fit_residual_sd_m=nan_s.copy(),
            fit_method=[None] * n_sectors,
            cone_fit={"angle_deg": None, "r2": None, "apex_height_m": None,
                      "n_points": 0, "method": None},
            heap_height_m=math.nan, base_radius_m=math.nan, flat_top_radius_m=math.nan,
            wall_angle_deg=None, particles_on_plate=n_on, particles_lost=n_lost,
            lower_fraction=float(lower_fraction), upper_fraction=float(upper_fraction),
            plate_centre_xy=(cx, cy), plate_radius_m=float(plate_radius_m),
            plate_top_z_m=float(plate_top_z_m), axis_xy_m=(cx, cy), radial_bin_m=bin_w,
            mean_diameter_m=mean_d, sector_half_width_deg=half_w,
            sector_max_half_width_m=cap_w, profiles=[],
        )
        base.update(kw)
        return HeapMeasurement(**base)

    if n_on < max(int(min_particles), 1):
        return result(STATUS_NO_HEAP,
                      f"only {n_on} particle(s) on the plate (< {min_particles}): no heap "
                      f"formed (funnel clogged or nothing fell); {n_lost} lost")

    # -- heap axis -------------------------------------------------------------------
    notes: list[str] = []
    h_rough = float(np.median(np.sort(top)[-APEX_TOP_COUNT:])) - plate_top_z_m
    estimated = isinstance(axis, str) and axis == "centroid"
    if isinstance(axis, str) and axis == "plate":
        ax, ay = cx, cy
    elif estimated:
        level = plate_top_z_m + AXIS_TOP_FRACTION * h_rough
        w = np.clip(top - level, 0.0, None)
        if w.sum() > 0:
            ax, ay = float(np.sum(w * p[:, 0]) / w.sum()), float(np.sum(w * p[:, 1]) / w.sum())
        else:
            ax, ay = cx, cy
        if math.hypot(ax - cx, ay - cy) > 0.5 * plate_radius_m:
            notes.append("top-weighted centroid far from the plate centre; plate centre used")
            ax, ay = cx, cy
    else:
        ax, ay = (float(v) for v in axis)
    floor = 0.1 * mean_d
    tol_top = FLAT_TOP_TOL_DIAMETERS * mean_d

    def about(ax: float, ay: float) -> tuple[float, float, list[SectorProfile] | None]:
        """Apex height, flat-top radius (all azimuths) and the sector profiles about the
        axis (ax, ay); no profiles when the band is too thin to fit."""
        dx, dy = p[:, 0] - ax, p[:, 1] - ay
        rho = np.hypot(dx, dy)
        phi = np.arctan2(dy, dx)
        central = rho <= APEX_REGION_DIAMETERS * mean_d
        tops_c = np.sort(top[central]) if central.any() else np.sort(top)
        apex_top = float(np.median(tops_c[-APEX_TOP_COUNT:]))
        H = apex_top - plate_top_z_m
        if (upper_fraction - lower_fraction) * H < flat_min_band_diameters * mean_d:
            return H, 0.0, None
        z_lo = plate_top_z_m + lower_fraction * H
        z_hi = plate_top_z_m + upper_fraction * H
        n_bins = int(math.floor(rho.max() / bin_w)) + 1
        r_centres = (np.arange(n_bins) + 0.5) * bin_w
        ibin = np.minimum((rho / bin_w).astype(int), n_bins - 1)
        all_az = np.full(n_bins, -np.inf)
        np.maximum.at(all_az, ibin, top)
        all_az[~np.isfinite(all_az)] = np.nan
        flat_r = _flat_top_radius(all_az, apex_top - tol_top, bin_w)
        profiles: list[SectorProfile] = []
        for k in range(n_sectors):
            phik = 2.0 * math.pi * k / n_sectors
            dphi = np.abs((phi - phik + math.pi) % (2.0 * math.pi) - math.pi)
            insec = dphi <= math.radians(half_w)
            if math.isfinite(cap_w):
                insec &= rho * np.sin(np.minimum(dphi, 0.5 * math.pi)) <= cap_w
            m = np.nonzero(insec)[0]
            z_prof = np.full(n_bins, math.nan)
            r_prof = np.full(n_bins, math.nan)
            counts = np.bincount(ibin[m], minlength=n_bins)
            if m.size:
                o = np.lexsort((top[m], ibin[m]))
                ib = ibin[m][o]
                last = np.r_[ib[1:] != ib[:-1], True]
                sel = m[o[last]]
                z_prof[ibin[sel]] = top[sel]
                r_prof[ibin[sel]] = rho[sel]
            profiles.append(_fit_sector(
                label=labels[k], azimuth_deg=float(az_deg[k]), r_centres=r_centres,
                z_prof=z_prof, r_prof=r_prof, counts=counts, z_lo=z_lo, z_hi=z_hi,
                bin_w=bin_w, floor=floor, plate_top=plate_top_z_m,
                part_rho=rho[m], part_z=p[m, 2], part_r=r[m], part_bin=ibin[m],
                flat_level=apex_top - tol_top, mean_d=mean_d,
            ))
        return H, flat_r, profiles

    H, flat_top_r, profiles = about(ax, ay)
    if refine_axis and estimated and profiles is not None:
        # apex = where the two flank lines of each view meet (like the protractor's apex)
        shift = []
        for k0 in (0, n_sectors // 4):
            a_, b_ = profiles[k0], profiles[k0 + n_sectors // 2]
            ok = (a_.fit_method == b_.fit_method == FIT_Z_OF_R
                  and a_.slope < 0 and b_.slope < 0)
            shift.append((b_.intercept - a_.intercept) / (a_.slope + b_.slope) if ok
                         else math.nan)
        if all(math.isfinite(v) for v in shift):
            sx, sy = shift
            if math.hypot(sx, sy) <= AXIS_REFINE_MAX_DIAMETERS * mean_d:
                ax, ay = ax + sx, ay + sy
                H, flat_top_r, profiles = about(ax, ay)
            else:
                notes.append("flank lines do not meet near the axis; axis not refined")
    band = (upper_fraction - lower_fraction) * H
    common = dict(heap_height_m=H, axis_xy_m=(ax, ay))
    if profiles is None:
        return result(
            STATUS_FLAT,
            f"flat layer: heap height {H * 1e3:.2f} mm gives a fitting band of "
            f"{band / mean_d:.2f} particle diameters (< {flat_min_band_diameters:g}); "
            "no measurable slope, angle ~0",
            angle_of_repose_deg=0.0, **common)

    angles = np.array([pr.angle_deg for pr in profiles])
    valid = np.isfinite(angles)
    r2s = np.array([pr.r2 for pr in profiles])
    npts = np.array([pr.n_points for pr in profiles], int)
    sds = np.array([pr.residual_sd_m for pr in profiles])
    methods = [pr.fit_method for pr in profiles]
    base_r = float(np.nanmedian([pr.base_radius_m for pr in profiles])) if any(
        math.isfinite(pr.base_radius_m) for pr in profiles) else math.nan
    cone = _cone_fit(profiles, floor, plate_top_z_m, H)
    common.update(
        angles_deg=angles, fit_r2=r2s, fit_n_points=npts, fit_residual_sd_m=sds,
        fit_method=methods, cone_fit=cone, base_radius_m=base_r,
        flat_top_radius_m=flat_top_r, profiles=profiles,
    )
    if not valid.any():
        return result(STATUS_NO_HEAP, "no flank could be fitted in any sector", **common)
    mean = float(np.mean(angles[valid]))
    sd = float(np.std(angles[valid], ddof=1)) if valid.sum() > 1 else math.nan
    common.update(angle_sd_deg=sd)
    note = ("; " + "; ".join(notes)) if notes else ""
    miss = "" if valid.all() else f"; {int((~valid).sum())} sector(s) without a fit"
    axis_off = math.hypot(ax - cx, ay - cy)

    if mean < flat_angle_deg:
        return result(STATUS_FLAT,
                      f"flat layer: mean flank angle {mean:.2f} deg < {flat_angle_deg:g} deg"
                      + miss + note, angle_of_repose_deg=0.0, **common)
    wide_top = 2.0 * flat_top_r >= plug_min_top_diameters * mean_d
    if mean > plug_wall_angle_deg and wide_top:
        if (math.isfinite(base_r) and
                base_r + axis_off >= plate_radius_m - RIM_MARGIN_DIAMETERS * mean_d):
            return result(
                STATUS_FLAT,
                f"flat layer covering the plate: its {mean:.1f} deg edge is the plate rim "
                "(particles fell off), not a slope; angle ~0" + miss + note,
                angle_of_repose_deg=0.0, **common)
        return result(
            STATUS_PLUG,
            f"cohesive plug, not a heap: wall angle {mean:.1f} deg > {plug_wall_angle_deg:g}"
            f" deg with a flat top {2e3 * flat_top_r:.1f} mm wide; not an angle of repose"
            + miss + note, wall_angle_deg=mean, **common)
    msg = f"heap: {mean:.2f} +/- {0.0 if not math.isfinite(sd) else sd:.2f} deg over " \
          f"{int(valid.sum())} reading(s)"
    if mean > plug_wall_angle_deg:
        msg += f"; warning: very steep (> {plug_wall_angle_deg:g} deg) but no flat top"
    return result(STATUS_HEAP, msg + miss + note, angle_of_repose_deg=mean, **common)


def _flat_top_radius(z_prof: np.ndarray, flat_level: float, bin_w: float) -> float:
    """Outer edge of the contiguous run of bins, from the axis, whose tops reach
    ``flat_level`` (one low bin -- a surface hole -- does not end it; two consecutive do)."""
    vidx = np.nonzero(np.isfinite(z_prof))[0]
    last_ok = -1
    for j, i in enumerate(vidx):
        if z_prof[i] >= flat_level:
            last_ok = i
        elif j + 1 >= vidx.size or z_prof[vidx[j + 1]] < flat_level:
            break
    return (last_ok + 1) * bin_w if last_ok >= 0 else 0.0


def _fit_sector(*, label, azimuth_deg, r_centres, z_prof, r_prof, counts, z_lo, z_hi,
                bin_w, floor, plate_top, part_rho, part_z, part_r, part_bin,
                flat_level, mean_d) -> SectorProfile:
    n_bins = r_centres.size
    valid = np.isfinite(z_prof)
    prof = SectorProfile(
        label=label, azimuth_deg=azimuth_deg, r_bin_m=r_centres, z_top_m=z_prof,
        r_top_m=r_prof, n_particles=counts, used_in_fit=np.zeros(n_bins, bool),
        wall_z_m=np.array([]), wall_r_m=np.array([]), wall_used=np.array([], bool),
    )
    if not valid.any():
        return prof
    vidx = np.nonzero(valid)[0]

    prof.flat_top_radius_m = _flat_top_radius(z_prof, flat_level, bin_w)

    # flank: from the sector's highest bin outward to the toe
    i_peak = int(vidx[np.argmax(z_prof[vidx])])
    out = vidx[vidx >= i_peak]
    i_toe = n_bins
    for j, i in enumerate(out):
        if z_prof[i] < z_lo and (j + 1 >= out.size or z_prof[out[j + 1]] < z_lo):
            i_toe = int(i)
            break
    inner = out[out < i_toe]
    above = inner[z_prof[inner] > z_hi]
    i_start = int(above[-1]) + 1 if above.size else i_peak
    idx = np.arange(n_bins)
    used = valid & (z_prof >= z_lo) & (z_prof <= z_hi) & (idx >= i_start) & (idx < i_toe)
    # surface holes: on a flank no bin can lie (much) lower than a bin further out; such a
    # bin only holds interior particles (narrow sector near the axis, a void) -- drop it,
    # as the silhouette seen by a protractor would
    flank = np.nonzero(valid & (idx >= i_start) & (idx < i_toe))[0]
    if flank.size > 1:
        outer = np.maximum.accumulate(z_prof[flank][::-1])[::-1]
        outer = np.r_[outer[1:], -np.inf]
        hole = z_prof[flank] < outer - HOLE_TOL_DIAMETERS * mean_d
        used[flank[hole]] = False

    fit = None
    if used.sum() >= MIN_FIT_POINTS:
        fit = _linfit(r_prof[used], z_prof[used], floor)
    steep = fit is None or _angle_z_of_r(fit["b"]) > STEEP_SWITCH_DEG
    if fit is not None:
        keep = np.zeros(n_bins, bool)
        keep[np.nonzero(used)[0][fit["keep"]]] = True
        prof.used_in_fit = keep

    if steep:
        # steep wall: outermost particle edge per height bin, rho = a + b z
        hb = WALL_BIN_DIAMETERS * mean_d
        inside = part_bin < i_toe
        zc = part_z[inside]
        edge = part_rho[inside] + part_r[inside]
        inband = (zc >= z_lo) & (zc <= z_hi)
        wall = None
        if inband.any():
            hbin = ((zc[inband] - z_lo) / hb).astype(int)
            nh = int(hbin.max()) + 1
            w_r = np.full(nh, -np.inf)
            np.maximum.at(w_r, hbin, edge[inband])
            ok = np.isfinite(w_r)
            w_z = z_lo + (np.arange(nh) + 0.5) * hb
            prof.wall_z_m, prof.wall_r_m = w_z[ok], w_r[ok]
            prof.wall_used = np.zeros(int(ok.sum()), bool)
            if ok.sum() >= MIN_FIT_POINTS:
                wall = _linfit(prof.wall_z_m, prof.wall_r_m, floor)
        if wall is not None:
            prof.wall_used = wall["keep"]
            prof.fit_method = FIT_R_OF_Z
            prof.slope, prof.intercept = wall["b"], wall["a"]
            prof.angle_deg = _angle_r_of_z(wall["b"])
            prof.r2, prof.n_points, prof.residual_sd_m = wall["r2"], wall["n"], wall["sd"]
            prof.base_radius_m = wall["a"] + wall["b"] * plate_top
            return prof
    if fit is not None:
        prof.fit_method = FIT_Z_OF_R
        prof.slope, prof.intercept = fit["b"], fit["a"]
        prof.angle_deg = _angle_z_of_r(fit["b"])
        prof.r2, prof.n_points, prof.residual_sd_m = fit["r2"], fit["n"], fit["sd"]
        if fit["b"] < 0:
            prof.base_radius_m = (plate_top - fit["a"]) / fit["b"]
    return prof


def _cone_fit(profiles: list[SectorProfile], floor: float, plate_top: float,
              H: float) -> dict[str, Any]:
    n_wall = sum(p.fit_method == FIT_R_OF_Z for p in profiles)
    n_z = sum(p.fit_method == FIT_Z_OF_R for p in profiles)
    empty = {"angle_deg": None, "r2": None, "apex_height_m": None, "n_points": 0,
             "method": None}
    if n_wall + n_z == 0:
        return empty
    if n_wall > n_z:
        x = np.concatenate([p.wall_z_m[p.wall_used] for p in profiles
                            if p.fit_method == FIT_R_OF_Z])
        y = np.concatenate([p.wall_r_m[p.wall_used] for p in profiles
                            if p.fit_method == FIT_R_OF_Z])
        fit = _linfit(x, y, floor, robust=False) if x.size >= MIN_FIT_POINTS else None
        if fit is None:
            return empty
        # the extrapolated apex of a near-vertical wall is meaningless: kept only in [0, 2H]
        apex = -fit["a"] / fit["b"] - plate_top if fit["b"] < 0 else math.nan
        if not (0.0 <= apex <= 2.0 * H):
            apex = None
        return {"angle_deg": _angle_r_of_z(fit["b"]), "r2": fit["r2"],
                "apex_height_m": apex, "n_points": fit["n"], "method": FIT_R_OF_Z}
    x = np.concatenate([p.r_top_m[p.used_in_fit] for p in profiles
                        if p.fit_method == FIT_Z_OF_R])
    y = np.concatenate([p.z_top_m[p.used_in_fit] for p in profiles
                        if p.fit_method == FIT_Z_OF_R])
    fit = _linfit(x, y, floor, robust=False) if x.size >= MIN_FIT_POINTS else None
    if fit is None:
        return empty
    return {"angle_deg": _angle_z_of_r(fit["b"]), "r2": fit["r2"],
            "apex_height_m": fit["a"] - plate_top, "n_points": fit["n"],
            "method": FIT_Z_OF_R}


def cone_radius_height(volume_m3: float, angle_deg: float) -> tuple[float, float]:
    """Base radius and height of a cone of ``volume_m3`` whose flank rises at ``angle_deg``
    (the heap a charge of that bulk volume forms at that angle of repose)."""
    tan = math.tan(math.radians(angle_deg))
    radius = (3.0 * volume_m3 / (math.pi * tan)) ** (1.0 / 3.0)
    return radius, radius * tan


# -- output ----------------------------------------------------------------------------
def write_profile_csv(measurement: HeapMeasurement, path: str | os.PathLike) -> None:
    """Long-format surface profiles: one row per non-empty (sector, radial bin).

    Columns: ``sector, azimuth_deg, r_m`` (bin centre, from the heap axis), ``z_top_m``
    (highest top in the bin, absolute), ``used_in_fit`` (0/1, the z(r) flank points),
    then ``r_top_m`` (radial position of that top), ``n_particles`` and ``fit_method``.
    """
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["sector", "azimuth_deg", "r_m", "z_top_m", "used_in_fit", "r_top_m",
                "n_particles", "fit_method"])
    for p in measurement.profiles:
        for i in np.nonzero(np.isfinite(p.z_top_m))[0]:
            w.writerow([p.label, f"{p.azimuth_deg:g}", f"{p.r_bin_m[i]:.6g}",
                        f"{p.z_top_m[i]:.6g}", int(bool(p.used_in_fit[i])),
                        f"{p.r_top_m[i]:.6g}", int(p.n_particles[i]),
                        p.fit_method or ""])
    atomic_write_text(path, buf.getvalue())


def write_measurement_json(measurement: HeapMeasurement, path: str | os.PathLike, *,
                           include_profiles: bool = False) -> None:
    """``measurement.to_dict()`` as JSON, written atomically."""
    text = json.dumps(measurement.to_dict(include_profiles=include_profiles), indent=2,
                      allow_nan=False)
    atomic_write_text(path, text + "\n")


def plot_heap(measurement: HeapMeasurement, path_png: str | os.PathLike,
              title: str | None = None) -> None:
    """Sector profiles (height above the plate vs distance from the axis) with the fitted
    flank lines, the band limits and every reading in the legend; written atomically."""
    m = measurement
    fig = figure((8.0, 5.0))
    axp = fig.add_subplot(1, 1, 1)
    z0 = m.plate_top_z_m
    import matplotlib
    colours = matplotlib.colormaps["tab10"]
    for k, p in enumerate(m.profiles):
        c = colours(k % 10)
        ok = np.isfinite(p.z_top_m)
        axp.plot(p.r_top_m[ok] * 1e3, (p.z_top_m[ok] - z0) * 1e3, ".", ms=3, color=c,
                 alpha=0.35)
        if p.fit_method == FIT_Z_OF_R:
            u = p.used_in_fit
            axp.plot(p.r_top_m[u] * 1e3, (p.z_top_m[u] - z0) * 1e3, "o", ms=3, color=c)
        elif p.fit_method == FIT_R_OF_Z:
            u = p.wall_used
            axp.plot(p.wall_r_m[u] * 1e3, (p.wall_z_m[u] - z0) * 1e3, "s", ms=3, color=c)
        lr, lz = p.fit_line(*m.band_z_m)
        lab = f"{p.label}: " + (f"{p.angle_deg:.1f}°" if math.isfinite(p.angle_deg) else "—")
        if lr.size:
            axp.plot(lr * 1e3, (lz - z0) * 1e3, "-", lw=1.5, color=c, label=lab)
        else:
            axp.plot([], [], "-", color=c, label=lab)
    if math.isfinite(m.heap_height_m):
        for zb in m.band_z_m:
            axp.axhline((zb - z0) * 1e3, color="0.6", lw=0.8, ls="--")
    axp.axvline(m.plate_radius_m * 1e3, color="0.3", lw=0.8, ls=":", label="plate rim")
    axp.set_xlabel("distance from heap axis r [mm]")
    axp.set_ylabel("top height above plate [mm]")
    axp.set_xlim(left=0.0)
    axp.set_ylim(bottom=0.0)
    axp.legend(fontsize=7, loc="upper right", ncol=2)
    if m.angle_of_repose_deg is not None:
        head = f"{m.status}: {m.angle_of_repose_deg:.1f}°"
        if math.isfinite(m.angle_sd_deg):
            head += f" ± {m.angle_sd_deg:.1f}°"
    elif m.wall_angle_deg is not None:
        head = f"{m.status}: wall {m.wall_angle_deg:.1f}°"
    else:
        head = m.status
    cone = m.cone_fit.get("angle_deg")
    if cone is not None and math.isfinite(cone):
        head += f"  (cone fit {cone:.1f}°)"
    axp.set_title(head if title is None else f"{title}\n{head}", fontsize=10)
    save_png(fig, path_png, dpi=120)
