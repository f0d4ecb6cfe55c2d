"""Sizing: the domain, its neighbour-search grid, and the per-particle list capacities."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_CELLS = 6e7  # grid cells; a larger grid means a domain far larger than the particles need


@dataclass(frozen=True)
class Grid:
    """Cells of at least ``cut_m`` (the largest centre distance at which two particles may
    interact, skin included) over the domain ``lo_m`` - ``hi_m``."""

    lo_m: np.ndarray
    hi_m: np.ndarray
    dims: np.ndarray  # cells per axis
    cell_m: float

    @property
    def cells(self) -> int:
        return int(np.prod(self.dims))


def domain(x: np.ndarray, walls, r_max: float, domain_min_m=None, domain_max_m=None):
    """(lo, hi) corners (m): as given, else the particles and walls with a margin of 5 % of
    the extent plus 4 largest radii (a particle that leaves the domain is lost)."""
    if domain_min_m is not None and domain_max_m is not None:
        lo, hi = np.asarray(domain_min_m, float), np.asarray(domain_max_m, float)
        if np.any(hi <= lo):
            raise ValueError("domain_max_m must exceed domain_min_m in every axis")
        return lo, hi
    points = [x]
    for wall in walls:
        verts, _ = wall.draw_mesh()
        points.append(np.asarray(verts))
    allp = np.vstack(points)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.05 * (hi - lo).max() + 4 * r_max
    lo, hi = lo - pad, hi + pad
    if domain_min_m is not None:
        lo = np.asarray(domain_min_m, float)
    if domain_max_m is not None:
        hi = np.asarray(domain_max_m, float)
    return lo, hi


def grid(lo: np.ndarray, hi: np.ndarray, cut_m: float) -> Grid:
    """The grid over a domain, refused above :data:`MAX_CELLS` cells."""
    dims = np.maximum(1, np.floor((hi - lo) / cut_m).astype(int))
    if np.prod(dims.astype(float)) > MAX_CELLS:
        raise ValueError(f"the domain {lo.tolist()} - {hi.tolist()} m needs {int(np.prod(dims))} "
                         "grid cells; give a smaller domain_min_m / domain_max_m")
    cell = float(np.min((hi - lo) / dims))
    cell = max(cell, cut_m)
    dims = np.maximum(1, np.floor((hi - lo) / cell).astype(int))
    return Grid(lo, hi, dims, cell)


def check_inside(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    inside = np.all((x >= lo) & (x <= hi), axis=1)
    if not inside.all():
        bad = int(np.flatnonzero(~inside)[0])
        raise ValueError(f"particle {bad} at {x[bad].tolist()} lies outside the domain "
                         f"{lo.tolist()} - {hi.tolist()} m")


def capacities(r_min: float, r_max: float, skin_m: float, reach_m: float, n_walls: int,
               n_triangles: int) -> dict[str, int]:
    """Per-particle capacities: ``neighbours`` (Verlet list) and ``contacts`` (history).

    Neighbours: the smallest spheres at a densest packing (0.74) in the shell a largest
    sphere's list covers (centre distance up to r_max + r_min + skin + reach, in units of
    r_min).  Contacts: the smallest spheres that touch a largest one (spherical caps of half
    angle asin(r_min / (r_max + r_min)) at a packing of 0.82), plus walls.  Meshes add room
    for triangles."""
    ratio = r_max / r_min
    neighbours = int(math.ceil(0.74 * ((ratio + 2 + (skin_m + reach_m) / r_min) ** 3 - ratio**3))) + 4
    alpha = math.asin(1.0 / (ratio + 1.0))
    contacts = int(math.ceil(0.82 * 2.0 / (1.0 - math.cos(alpha)))) + min(n_walls, 8) + 6
    if n_triangles:
        neighbours += 16
        contacts += 4
    return {"neighbours": neighbours, "contacts": contacts}
