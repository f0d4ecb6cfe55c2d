"""The funnel apparatus of the angle-of-repose test (the paper's experiment).

Soil falls from a glass funnel (an open cone frustum) onto the steel plate and forms a heap.
The paper gives no funnel dimensions; they follow from the grains (a 0 in the configuration
means "derive it"):

* outlet diameter: ``outlet_grain_diameters`` (10) x the largest grain diameter.  Below about
  5-10 grain diameters even a cohesionless soil clogs intermittently, and a cohesive soil
  arches over an outlet that is not several times wider than its arching span; the clog map in
  README (surface energy against status) shows where the 10 x outlet stops passing the soil;
* top diameter: 2 x the outlet; height: top minus outlet diameter, i.e. a wall 26.6 deg
  from the vertical;
* outlet height above the plate: the height of the cone the charge forms at 55 deg plus one
  largest grain diameter, so that a heap up to 55 deg stays clear of the outlet (a heap that
  reaches the outlet is shaped by it).

Particles are inserted in the funnel and in a column above it on a jittered lattice (no
shutter) and fall through under gravity.  The pour ends when the packing has settled
(``run``: RMS speed below ``settle_speed_m_s`` for ``settle_hold_s``): ``settled`` with the
funnel empty (up to 5 % of the soil, or 10 grains, may stay stuck on the wall), ``clogged``
with more soil retained in the funnel (the result then has status ``clogged`` and no angle,
whatever the few fallen grains look like), or ``max_time``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from soil_dem.particles import ConeFrustumRegion, CylinderRegion, UnionRegion, fill_region

from .heap_angle import cone_radius_height
from .specimen import settle

OUTLET_GRAIN_DIAMETERS = 10.0
TOP_OVER_OUTLET = 2.0
CLEAR_ANGLE_DEG = 55.0  # the outlet clears the top of a heap this steep
CLOG_FRACTION = 0.05  # settled with more than this share of the soil in the funnel: clogged
CLOG_MIN_GRAINS = 10


@dataclass(frozen=True)
class FunnelSpec:
    """Funnel dimensions; 0 derives a dimension from the grains and the charge."""

    outlet_diameter_m: float = 0.0  # 0: outlet_grain_diameters x the largest grain diameter
    outlet_grain_diameters: float = OUTLET_GRAIN_DIAMETERS
    top_diameter_m: float = 0.0  # 0: 2 x the outlet diameter
    height_m: float = 0.0  # 0: top minus outlet diameter (wall 26.6 deg from the vertical)
    outlet_height_m: float = 0.0  # 0: clear of a 55-deg cone of the charge (+ one grain)
    material: str = "glass"

    def __post_init__(self):
        for key in ("outlet_diameter_m", "top_diameter_m", "height_m", "outlet_height_m"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"funnel.{key} = {value!r} must be >= 0 (0: from the grains)")
        if not (isinstance(self.outlet_grain_diameters, (int, float))
                and 1.0 <= self.outlet_grain_diameters <= 1000.0):
            raise ValueError(f"funnel.outlet_grain_diameters = {self.outlet_grain_diameters!r} "
                             "must be in [1, 1000]")

    def resolve(self, largest_diameter_m: float, bulk_volume_m3: float) -> "FunnelSpec":
        """The concrete funnel for grains of ``largest_diameter_m`` and a charge of
        ``bulk_volume_m3``."""
        outlet = self.outlet_diameter_m or self.outlet_grain_diameters * largest_diameter_m
        top = self.top_diameter_m or TOP_OVER_OUTLET * outlet
        if outlet >= top:
            raise ValueError(f"funnel.outlet_diameter_m = {outlet:.4g} m must be smaller than "
                             f"funnel.top_diameter_m = {top:.4g} m")
        height = self.height_m or top - outlet
        _, heap_height = cone_radius_height(bulk_volume_m3, CLEAR_ANGLE_DEG)
        outlet_height = self.outlet_height_m or heap_height + largest_diameter_m
        return dataclasses.replace(self, outlet_diameter_m=float(outlet), top_diameter_m=float(top),
                                   height_m=float(height), outlet_height_m=float(outlet_height))

    @property
    def opening_m(self) -> float:
        return self.outlet_diameter_m


def insert(geometry: FunnelSpec, particles, seed: int):
    """The charge on a jittered lattice in the funnel and a column above it, at rest (the
    funnel wall breaks up the lattice's stacks)."""
    f = geometry
    dist = particles.distribution
    r_max = max(dist.radii_m)
    spacing = 2.1 * r_max
    area = math.pi * max(f.top_diameter_m / 2 - 2 * r_max, r_max) ** 2
    column = 1.5 * particles.count * spacing**3 / area + 2 * spacing
    region = UnionRegion((
        ConeFrustumRegion((0.0, 0.0), f.outlet_height_m, f.height_m, f.outlet_diameter_m / 2,
                          f.top_diameter_m / 2),
        CylinderRegion((0.0, 0.0), f.outlet_height_m + f.height_m, column, f.top_diameter_m / 2)))
    return fill_region(region, dist, seed, count=particles.count), None


def walls(geometry: FunnelSpec) -> list:
    from soil_dem.walls import ConeFrustum
    f = geometry
    return [ConeFrustum(f.material, origin_m=(0, 0, f.outlet_height_m),
                        bottom_radius_m=f.outlet_diameter_m / 2, top_radius_m=f.top_diameter_m / 2,
                        height_m=f.height_m, name="funnel")]


def form_heap(sim, setup, geometry: FunnelSpec, *, label: str, progress: bool, recorder) -> dict:
    """Let the charge pour through the funnel; how the pour ended and what stayed inside."""
    outlet_z = geometry.outlet_height_m

    def in_funnel(s) -> int:
        return int(np.sum(s.positions()[s.active()][:, 2] > outlet_z))

    monitor = settle(sim, setup.run, label=f"{label} pour", progress=progress, recorder=recorder,
                     status=lambda s: f"in funnel {in_funnel(s):6d}/{s.n}")
    retained = in_funnel(sim)
    ended_by = "max_time"
    if monitor.settled(sim):  # a few grains stuck on the funnel wall are no clog
        ended_by = "clogged" if retained > max(CLOG_MIN_GRAINS, CLOG_FRACTION * sim.n) else "settled"
    return {"ended_by": ended_by, "particles_in_apparatus": retained, "monitor": monitor,
            "clog_message": f"funnel clogged: {retained} of {sim.n} particles stayed in the funnel"}


def heap(sim, geometry: FunnelSpec):
    """(positions, radii, axis) of the heap to measure: the grains below the outlet."""
    below = sim.active() & (sim.positions()[:, 2] < geometry.outlet_height_m)
    return sim.positions()[below], sim.radii()[below], "centroid"
