"""The lifting-cylinder apparatus of the angle-of-repose test.

A hollow glass cylinder standing on the steel plate is filled with soil; the soil settles;
the cylinder is lifted at a constant speed and the soil runs out under its rim and forms a
heap, which settles and is measured like the funnel's.  Unlike a funnel it cannot clog: a
cohesive soil either slumps into a heap or stands as a plug, and the measurement tells which.
Published virtual tests of cohesive materials use it for that reason (cylinders of 20-40
grain diameters, lifted at a few mm/s to a few cm/s).

Dimensions (a 0 in the configuration means "derive it"):

* diameter: the charge at the nominal packing fraction fills the cylinder ``fill_aspect``
  (1.5) diameters high, so a larger charge is a proportionally larger test;
* height of the wall: the top of the inserted column of grains (they are inserted on a
  loose lattice inside it with seeded random speeds up to ``fill_speed_m_s``, which break
  the lattice's stacks, and fall into place), so no grain starts outside it;
* lift: at ``lift_speed_m_s`` until the rim is ``clearance_grain_diameters`` largest grains
  above the highest grain; the cylinder is then taken away (its wall switched off).  A
  cohesive soil that stands: once the rim is one diameter above the plate with the soil at
  rest and no grain outside the wall, the lift ends there and the result is a ``plug``; one
  that the cylinder carries up with it (held by its friction, or adhesion, on the wall): once
  the soil's top has risen ``CARRIED_GRAIN_DIAMETERS`` largest grains above the settled fill,
  the lift ends there and the result is a ``plug`` too.

``sector_deg = 90`` simulates a quarter of the test: the quarter x > 0, y > 0 of the charge
(``particles.count`` is the whole test's, a quarter of it is simulated) between two
frictionless, cohesionless symmetry walls through the axis (a mirror for a heap that is
axisymmetric on average), measured on the heap mirrored into the other three quarters, about
the cylinder's axis.  It costs a quarter of the whole test; the convergence study in README
compares the two.

Refused before anything runs: a lift speed <= 0, a cylinder narrower than 3 largest grains,
a wall lower than the inserted charge, and a cylinder taller than the simulation domain.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .common import Progress, SettleMonitor
from .specimen import fill_cylinder, random_velocities, settle, steps_of

MIN_GRAIN_DIAMETERS = 3.0
SECTORS_DEG = (360.0, 90.0)
SYMMETRY = "symmetry"  # material of the symmetry walls (added to the materials by the test)
LIFT_CHECK_S = 0.005  # simulated time between checks of the rim during the lift
STANDING_RIM_DIAMETERS = 1.0  # lifted this many diameters with nothing run out and at rest: it stands
CARRIED_GRAIN_DIAMETERS = 2.0  # the soil's top risen this many largest grains above the fill: carried


@dataclass(frozen=True)
class CylinderSpec:
    """Lifting-cylinder dimensions; 0 derives a dimension from the grains and the charge."""

    diameter_m: float = 0.0  # 0: the charge fills fill_aspect x the diameter
    fill_aspect: float = 1.5  # nominal fill height / diameter
    height_m: float = 0.0  # wall height; 0: the top of the inserted column
    lift_speed_m_s: float = 0.05
    clearance_grain_diameters: float = 1.0  # the rim ends this far above the highest grain
    fill_speed_m_s: float = 0.3  # seeded random initial speeds of the inserted charge
    sector_deg: float = 360.0  # 90: a quarter of the test between two symmetry walls
    material: str = "glass"

    def __post_init__(self):
        for key in ("diameter_m", "height_m"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"cylinder.{key} = {value!r} must be >= 0 (0: from the grains)")
        for key, low, high in (("fill_aspect", 0.1, 20.0), ("lift_speed_m_s", 0.0, 10.0),
                               ("clearance_grain_diameters", 0.0, 100.0)):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and low < value <= high):
                raise ValueError(f"cylinder.{key} = {value!r} must be > {low} and <= {high}")
        if not (isinstance(self.fill_speed_m_s, (int, float)) and 0 <= self.fill_speed_m_s <= 10):
            raise ValueError(f"cylinder.fill_speed_m_s = {self.fill_speed_m_s!r} must be in [0, 10]")
        if self.sector_deg not in SECTORS_DEG:
            raise ValueError(f"cylinder.sector_deg = {self.sector_deg!r}: allowed 360 (the whole test) or 90 "
                             "(a quarter between two frictionless symmetry walls)")

    @property
    def fraction(self) -> float:
        """The share of the whole test that is simulated."""
        return self.sector_deg / 360.0

    def resolve(self, largest_diameter_m: float, bulk_volume_m3: float) -> "CylinderSpec":
        """The concrete diameter for grains of ``largest_diameter_m`` and a whole test's charge
        of ``bulk_volume_m3`` (the wall height follows from the insertion, see :func:`insert`)."""
        diameter = self.diameter_m or (4.0 * bulk_volume_m3 / (math.pi * self.fill_aspect)) ** (1.0 / 3.0)
        if diameter < MIN_GRAIN_DIAMETERS * largest_diameter_m:
            raise ValueError(f"cylinder.diameter_m = {diameter:.4g} m is narrower than "
                             f"{MIN_GRAIN_DIAMETERS:g} largest grains ({largest_diameter_m:.4g} m each)")
        return dataclasses.replace(self, diameter_m=float(diameter))

    @property
    def opening_m(self) -> float:
        return self.diameter_m


def simulated_count(geometry: CylinderSpec, particles) -> int:
    """Grains simulated: the whole charge, or a quarter of it."""
    return max(1, int(round(particles.count * geometry.fraction)))


def insert(geometry: CylinderSpec, particles, seed: int):
    """The charge on a jittered lattice inside the cylinder (a quarter of it between the
    symmetry walls), its initial velocities, and the geometry with its wall height."""
    if geometry.fraction == 1.0:
        packing, top = fill_cylinder(geometry.diameter_m / 2, 0.0, particles.count, particles.distribution, seed)
    else:
        packing, top = _fill_quarter(geometry, particles, seed)
    highest = float(np.max(packing.positions_m[:, 2] + packing.radii_m))
    height = geometry.height_m or top
    if height < highest:
        raise ValueError(f"cylinder.height_m = {height:.4g} m is lower than the inserted charge "
                         f"({highest:.4g} m high); give at least that, or 0 (from the charge)")
    velocities = random_velocities(len(packing.radii_m), geometry.fill_speed_m_s, seed)
    return packing, velocities, dataclasses.replace(geometry, height_m=float(height))


def _fill_quarter(geometry: CylinderSpec, particles, seed: int):
    """The first quarter of the charge (from the bottom) of a whole-cylinder insertion that lies
    clear of the two symmetry walls (x > r, y > r)."""
    from soil_dem.particles import Packing
    count = simulated_count(geometry, particles)
    whole = int(math.ceil(1.1 * particles.count)) + 20
    for _ in range(10):
        packing, top = fill_cylinder(geometry.diameter_m / 2, 0.0, whole, particles.distribution, seed)
        x, r = packing.positions_m, packing.radii_m
        keep = np.flatnonzero((x[:, 0] > r) & (x[:, 1] > r))
        if keep.size >= count:
            keep = keep[np.argsort(x[keep, 2], kind="stable")[:count]]
            top = float(np.max(x[keep, 2] + r[keep])) + max(particles.radii_m)
            return Packing(x[keep], r[keep], packing.capacity), top
        whole = int(whole * 1.3)
    raise ValueError(f"could not place {count} particles in a quarter cylinder")


def walls(geometry: CylinderSpec) -> list:
    from soil_dem.walls import Cylinder, Plane
    out = [Cylinder(geometry.material, origin_m=(0, 0, 0), radius_m=geometry.diameter_m / 2,
                    height_m=geometry.height_m, name="cylinder")]
    if geometry.fraction < 1.0:
        out += [Plane(SYMMETRY, point_m=(0, 0, 0), normal=(1, 0, 0), name="symmetry_x"),
                Plane(SYMMETRY, point_m=(0, 0, 0), normal=(0, 1, 0), name="symmetry_y")]
    return out


def symmetry_materials(mats, soil: str):
    """``mats`` plus the symmetry walls' material: the soil's elasticity, and a soil-wall pair
    with the soil's restitution and no friction, rolling friction or cohesion (a mirror)."""
    from soil_dem.materials import Interaction, Material, MaterialSet
    grain = mats.materials[soil]
    out = MaterialSet(dict(mats.materials), dict(mats.interactions))
    out.add_material(Material(SYMMETRY, grain.density_kg_m3, grain.poisson_ratio,
                              shear_modulus_pa=grain.shear_modulus, description="frictionless symmetry wall"))
    own = mats.interaction(soil, soil)
    out.add_interaction(Interaction((soil, SYMMETRY), own.restitution, 0.0, 0.0, 0.0))
    return out


WALL = 0  # the cylinder is the first wall of the simulation


def form_heap(sim, setup, geometry: CylinderSpec, *, label: str, progress: bool, recorder) -> dict:
    """Fill (settle inside the cylinder), lift the cylinder clear, let the heap settle."""
    d_max = setup.particles.largest_diameter_m
    filled = settle(sim, setup.fill, label=f"{label} fill", progress=progress, recorder=recorder)
    fill_top = _highest_top(sim)
    fill_end_s = sim.time_s
    sim.set_wall_motion(WALL, velocity_m_s=(0.0, 0.0, geometry.lift_speed_m_s))
    clear_at = geometry.clearance_grain_diameters * d_max
    curve = []
    standing = {"at_rim_m": None}
    carried = {"at_rim_m": None, "top_m": None}
    carried_top = fill_top + CARRIED_GRAIN_DIAMETERS * d_max
    still = SettleMonitor(setup.fill.settle_speed_m_s, 0.0)

    lift_s = (geometry.height_m + clear_at) / geometry.lift_speed_m_s
    bar = Progress(lift_s, f"{label} lift", progress)

    def lift(s) -> bool:
        rim, top = float(s.wall_state()[WALL, 2]), _highest_top(s)
        curve.append((s.time_s, rim, top, float(s.wall_forces()[WALL, 2])))
        bar.show(s.time_s - fill_end_s, f"rim {1e3 * rim:6.1f} mm, soil top {1e3 * top:6.1f} mm")
        if recorder is not None:
            recorder.frame(s, None)
        if rim > STANDING_RIM_DIAMETERS * geometry.diameter_m and still.update(s) and not _ran_out(s, geometry, d_max):
            standing["at_rim_m"] = rim  # lifted a diameter and more, and nothing ran out: it stands
            return True
        if top > carried_top:
            carried.update(at_rim_m=rim, top_m=top)  # the soil rises with the cylinder
            return True
        return rim > top + clear_at or rim > geometry.height_m

    try:
        sim.run(duration_s=lift_s, callback=lift, every=steps_of(sim, LIFT_CHECK_S))
    finally:
        bar.done()
    sim.set_wall_motion(WALL, velocity_m_s=(0.0, 0.0, 0.0))
    cleared = (standing["at_rim_m"] is not None or carried["at_rim_m"] is not None
               or (curve[-1][1] > _highest_top(sim) + clear_at if curve else False))
    sim.set_wall_enabled(WALL, False)  # taken away
    lift_end_s = sim.time_s
    monitor = settle(sim, setup.run, label=f"{label} heap", progress=progress, recorder=recorder)
    ended_by = "settled" if monitor.settled(sim) else "max_time"
    if not cleared:
        ended_by = "not_cleared"
    t, rim, top, force = (np.array(c) for c in zip(*curve)) if curve else (np.zeros(0),) * 4
    return {"ended_by": ended_by, "particles_in_apparatus": 0, "monitor": monitor,
            "fill_settled": filled.settled(sim), "fill_end_s": fill_end_s, "fill_height_m": fill_top,
            "fill_packing_fraction": _packing_fraction(sim, geometry, fill_top),
            "lift_end_s": lift_end_s, "lift_s": lift_end_s - fill_end_s,
            "stood_at_rim_height_m": standing["at_rim_m"],
            "carried_at_rim_height_m": carried["at_rim_m"], "carried_top_m": carried["top_m"],
            "lift_curve": {"time_s": t.tolist(), "rim_height_m": rim.tolist(), "soil_top_m": top.tolist(),
                           "wall_force_z_n": force.tolist()},
            "clog_message": ""}


def _ran_out(sim, geometry: CylinderSpec, largest_diameter_m: float) -> bool:
    """Some grain lies outside the cylinder's wall (by more than a grain diameter)."""
    x = sim.positions()[sim.active()]
    return bool(np.any(np.hypot(x[:, 0], x[:, 1]) > geometry.diameter_m / 2 + largest_diameter_m))


def heap(sim, geometry: CylinderSpec):
    """(positions, radii, axis) of the heap to measure: every grain; a quarter mirrored into
    the other three quarters, about the cylinder's axis."""
    act = sim.active()
    x, r = sim.positions()[act], sim.radii()[act]
    if geometry.fraction == 1.0:
        return x, r, "centroid"
    mirrors = [x * np.array(s) for s in ((1, 1, 1), (-1, 1, 1), (1, -1, 1), (-1, -1, 1))]
    return np.vstack(mirrors), np.tile(r, 4), (0.0, 0.0)


def stood(geometry: CylinderSpec, base_radius_m, largest_diameter_m: float) -> bool:
    """The soil stood as a column after the lift: the heap's base is no wider than the
    cylinder plus two grains (a cohesive plug, not an angle of repose)."""
    return base_radius_m is not None and base_radius_m < geometry.diameter_m / 2 + 2 * largest_diameter_m


def _highest_top(sim) -> float:
    act = sim.active()
    return float(np.max(sim.positions()[act][:, 2] + sim.radii()[act])) if act.any() else 0.0


def _packing_fraction(sim, geometry: CylinderSpec, height_m: float) -> float:
    """Solid fraction of the settled fill (grains over the cylinder volume up to their top)."""
    act = sim.active()
    solid = float(np.sum(4.0 / 3.0 * math.pi * sim.radii()[act] ** 3))
    volume = geometry.fraction * math.pi * (geometry.diameter_m / 2) ** 2 * height_m
    return solid / volume if height_m > 0 else math.nan
