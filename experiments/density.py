"""Virtual ring-cutter density test (``soil-dem density``).

Particles are poured from a jittered lattice (seeded random initial velocities break its order)
into a ring cutter standing on a base plate (the ring continues upwards as a collar of the same
radius, so there is no seam at the rim), settle
under gravity (``SettleMonitor``), and are struck off at the rim: every particle whose centre
lies above the rim is removed, as a straightedge would.  Reported, with V the ring volume:

- ``bulk_density_kg_m3``  mass of the particles left in the ring / V (the lab's (m1 - m2) / V),
- ``packing_fraction``    their solid volume / V, so bulk = packing_fraction x particle density,
- ``packing_fraction_clipped``  the exact solid fraction inside the ring volume (spheres cut at
  the rim plane), a cross-check of the strike-off rule,
- ``particles``           the count left in the ring; ``layers`` a solid-fraction profile.

The default ring is the standard 100 cm^3 ring cutter (50.46 mm x 50 mm).  The particle count is
chosen to fill the ring plus a surplus at an assumed packing fraction (``pour.*``) unless
``particles.count`` is given; a run whose surface ends below the rim is reported ``underfilled``.

EDEM users usually enter the measured bulk density as the particle density.  The inverse
(``inverse.target_bulk_density_kg_m3`` > 0, ``--target-bulk-density-kg-m3``) finds the particle
density whose packing gives the target bulk density: the first run at the material's density
gives the packing fraction phi, the next uses target / phi, later ones a secant step in
log(bulk) - log(density) (the packing depends on density through gravity, overlap and, for
cohesive grains, the Bond number); it stops within ``inverse.tolerance``.  Every run is a fresh
pour with the same seed; the result reports which particle density the numbers belong to.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.config import material_set
from soil_dem.io_utils import atomic_write_json, atomic_write_text
from soil_dem.materials import MaterialSet
from soil_dem.settings import SimulationSpec

from .common import check_materials, experiment_config, parse_sections
from .specimen import (
    ParticleSpec,
    PourRecording,
    PourSpec,
    SettleSpec,
    fill_cylinder,
    fit_time_step,
    random_velocities,
    settle,
)
from .virtual_test import VirtualTest, register

#: inner diameter and height of the standard 100 cm^3 ring cutter [m]
STANDARD_RING_DIAMETER_M = 0.05046
STANDARD_RING_HEIGHT_M = 0.050


@dataclass(frozen=True)
class RingSpec:
    diameter_m: float = STANDARD_RING_DIAMETER_M
    height_m: float = STANDARD_RING_HEIGHT_M
    material: str = "steel"
    base_material: str = "steel"

    def __post_init__(self):
        for key in ("diameter_m", "height_m"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ring.{key} = {value!r} must be > 0")

    @property
    def volume_m3(self) -> float:
        return math.pi * (self.diameter_m / 2) ** 2 * self.height_m


@dataclass(frozen=True)
class InverseSpec:
    target_bulk_density_kg_m3: float = 0.0  # > 0: find the particle density that gives it
    max_iterations: int = 3  # runs after the first one
    tolerance: float = 0.01  # relative

    def __post_init__(self):
        t = self.target_bulk_density_kg_m3
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t >= 0):
            raise ValueError(f"inverse.target_bulk_density_kg_m3 = {t!r} must be >= 0 (0: off)")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= 20):
            raise ValueError(f"inverse.max_iterations = {self.max_iterations!r} must be an "
                             "integer in [1, 20]")
        if not 0 < self.tolerance < 0.5:
            raise ValueError(f"inverse.tolerance = {self.tolerance} must be in (0, 0.5)")


def _default_density_run() -> SettleSpec:
    return SettleSpec(max_time_s=3.0, check_interval_s=0.02, settle_speed_m_s=0.02,
                      settle_hold_s=0.1, frame_interval_s=0.02)


@dataclass(frozen=True)
class DensitySetup:
    """The whole declarative description of one ring-cutter density test."""

    ring: RingSpec = field(default_factory=RingSpec)
    particles: ParticleSpec = field(default_factory=ParticleSpec)
    pour: PourSpec = field(default_factory=PourSpec)
    inverse: InverseSpec = field(default_factory=InverseSpec)
    run: SettleSpec = field(default_factory=_default_density_run)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)


FIDELITIES = {
    # a 50 cm^3 ring (40 mm x 40 mm, 10 largest diameters wide): ~4k particles
    "quick": {"ring": {"diameter_m": 0.040, "height_m": 0.040}},
    # the standard 100 cm^3 ring cutter (50.46 mm x 50 mm): ~8k particles
    "paper": {"run": {"settle_hold_s": 0.2}},
    # the lab's own apparatus, as "paper": the ring is the real test's size, not a scaled model
    "converged": {"run": {"settle_hold_s": 0.2}},
}

FIDELITY_NOTE = {
    "quick": "quick: a smaller 50 cm^3 ring (40 mm x 40 mm) instead of the standard 100 cm^3 "
             "ring; same particles, contact physics and time step (wall effects are larger)",
    "paper": "paper: the standard 100 cm^3 ring cutter (50.46 mm x 50 mm)",
    "converged": "converged: the paper fidelity (the standard ring cutter is the lab's own size)",
}



# ----------------------------------------------------------------------------- configuration

def with_density(mats: MaterialSet, material: str, density_kg_m3: float) -> MaterialSet:
    """A copy of ``mats`` with ``material``'s particle density replaced."""
    out = MaterialSet(dict(mats.materials), dict(mats.interactions))
    out.materials[material] = dataclasses.replace(mats.materials[material],
                                                  density_kg_m3=float(density_kg_m3))
    return out


# ----------------------------------------------------------------------------- the test

def default_config(fidelity: str = "quick", preset_name: str = "saline-soil",
                   overrides: list[str] | dict | None = None, seed: int = 1,
                   config_file: str | Path | None = None) -> dict:
    """The resolved configuration: test defaults, fidelity, preset materials, a TOML
    ``config_file`` (same keys as the resolved config), then ``overrides``."""
    return experiment_config(DensitySetup(), FIDELITIES, fidelity, preset_name, overrides, seed,
                             config_file)


def parse(config: dict) -> tuple[DensitySetup, MaterialSet]:
    """Validate a resolved configuration into the test description and its materials."""
    setup = parse_sections(DensitySetup, config)
    mats = material_set(config)
    check_materials(mats, **{"ring.material": setup.ring.material,
                             "ring.base_material": setup.ring.base_material,
                             "particles.material": setup.particles.material})
    r_max = max(setup.particles.radii_m)
    if setup.ring.diameter_m < 4 * r_max:
        raise ValueError(f"ring.diameter_m = {setup.ring.diameter_m} is smaller than two of the "
                         f"largest particles (radius {r_max} m)")
    return setup, mats


def particle_count(setup: DensitySetup) -> int:
    poured = setup.ring.volume_m3 * (1.0 + setup.pour.surplus_fraction)
    return setup.particles.count_for_volume(poured, setup.pour.assumed_packing_fraction)


def build(setup: DensitySetup, mats: MaterialSet, seed: int):
    """The simulation: ring (with its collar) on a base plate, particles on a lattice inside."""
    from soil_dem.simulation import Simulation
    from soil_dem.walls import Cylinder, Disk
    ring, p = setup.ring, setup.particles
    dist = p.distribution
    r_max, r_min = max(dist.radii_m), min(dist.radii_m)
    radius = ring.diameter_m / 2
    packing, column_top = fill_cylinder(radius, 0.0, particle_count(setup), dist, seed,
                                        setup.pour.spacing_factor)
    top = max(column_top, ring.height_m) + 2 * r_max
    walls = [Cylinder(ring.material, origin_m=(0, 0, 0), radius_m=radius, height_m=top,
                      name="ring"),  # ring and collar in one piece: no seam at the rim
             Disk(ring.base_material, origin_m=(0, 0, 0), radius_m=radius, name="base")]
    settings, note = fit_time_step(setup.simulation, mats, p.material, r_min)
    pad = radius + 4 * r_max
    sim = Simulation(mats, positions_m=packing.positions_m, radii_m=packing.radii_m,
                     material=p.material, walls=walls, settings=settings,
                     velocities_m_s=random_velocities(len(packing.radii_m),
                                                      setup.pour.initial_speed_m_s, seed),
                     domain_min_m=(-pad, -pad, -4 * r_max), domain_max_m=(pad, pad, top + 4 * r_max))
    return sim, note


def slab_volumes(z: np.ndarray, r: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """Volume of each sphere (centre height z, radius r) between the planes z0 < z1."""
    a = np.clip(z0 - z, -r, r)
    b = np.clip(z1 - z, -r, r)
    # integral of pi (r^2 - u^2) du from a to b
    return np.pi * (r**2 * (b - a) - (b**3 - a**3) / 3.0)


def measure(x: np.ndarray, r: np.ndarray, mass: np.ndarray, ring: RingSpec,
            particle_density: float) -> dict:
    """Strike off at the rim and measure; ``x``, ``r``, ``mass`` of the active particles."""
    radius, height = ring.diameter_m / 2, ring.height_m
    volume = ring.volume_m3
    rho = np.hypot(x[:, 0], x[:, 1])
    kept = (x[:, 2] <= height) & (x[:, 2] >= 0) & (rho <= radius)
    solid = 4.0 / 3.0 * np.pi * r**3
    phi = float(solid[kept].sum() / volume)
    clipped = float(slab_volumes(x[:, 2], r, 0.0, height).sum() / volume)
    d_max = 2 * float(r.max())
    above = float(slab_volumes(x[:, 2], r, height, height + d_max).sum()
                  / (math.pi * radius**2 * d_max))
    edges = np.arange(0.0, float((x[:, 2] + r).max()) + d_max, d_max)
    layers = [{"z_bottom_m": float(lo), "z_top_m": float(hi),
               "packing_fraction": float(slab_volumes(x[:, 2], r, lo, hi).sum()
                                         / (math.pi * radius**2 * (hi - lo)))}
              for lo, hi in zip(edges[:-1], edges[1:])]
    filled = above >= 0.8 * clipped
    return {
        "bulk_density_kg_m3": float(mass[kept].sum() / volume),
        "packing_fraction": phi,
        "packing_fraction_clipped": clipped,
        "particles": int(kept.sum()),
        "particles_struck_off": int((~kept).sum()),
        "sample_mass_g": float(mass[kept].sum() * 1e3),
        "particle_density_kg_m3": float(particle_density),
        "packing_fraction_above_rim": above,
        "fill_status": "filled" if filled else "underfilled",
        "layers": layers,
        "kept": kept,
    }


def next_particle_density(history: list[tuple[float, float]], target: float) -> float:
    """Next particle density for the inverse from [(particle density, bulk density), ...]:
    target / packing fraction after one run, a secant step in log-log after two."""
    rho_k, bulk_k = history[-1]
    if len(history) >= 2:
        rho_j, bulk_j = history[-2]
        if rho_k != rho_j and bulk_k > 0 and bulk_j > 0:
            slope = math.log(bulk_k / bulk_j) / math.log(rho_k / rho_j)
            if 0.25 <= slope <= 4.0:  # otherwise noise dominates: fall back to the fixed point
                return rho_k * (target / bulk_k) ** (1.0 / slope)
    return rho_k * target / bulk_k


def _pour(setup: DensitySetup, mats: MaterialSet, seed: int, density: float, record, progress: bool,
          label: str) -> dict:
    """One pour, settle and strike-off at particle density ``density``."""
    wall_start = time.perf_counter()
    p = setup.particles
    sim, note = build(setup, with_density(mats, p.material, density), seed)
    recorder = _DensityRecording(record, sim, setup.run.frame_interval_s) if record else None
    monitor = settle(sim, setup.run, label=label, progress=progress, recorder=recorder)
    ended_by = "settled" if monitor.settled(sim) else "max_time"
    act = sim.active()
    m = measure(sim.positions()[act], sim.radii()[act], sim.masses()[act], setup.ring, density)
    kept = np.zeros(sim.n, bool)
    kept[np.flatnonzero(act)[m.pop("kept")]] = True
    if recorder:
        recorder.finish(sim, kept, setup.ring)
    m.update({
        "particles_poured": sim.n,
        "particles_lost": int((~act).sum()),
        "ended_by": ended_by,
        "simulated_s": sim.time_s,
        "wall_s": time.perf_counter() - wall_start,
        "time_step_s": sim.settings.time_step_s,
        "rayleigh_time_step_s": sim.rayleigh_time_step_s,
        "time_step_note": note,
        "kinetic_energy_j": monitor.kinetic_energy_j,
        "engine": sim.stats(),
    })
    return m


def run_density(config: dict, out_dir: str | Path | None = None, record: str | Path | None = None,
                progress: bool = True) -> dict:
    """Run the ring-cutter test (and the inverse if a target is set); write result.json and
    profile.csv to ``out_dir``.  A recording holds the last pour."""
    setup, mats = parse(config)
    seed = int(config.get("seed", 1))
    fidelity = config.get("fidelity", "?")
    wall_start = time.perf_counter()
    material = setup.particles.material
    density = mats.materials[material].density_kg_m3
    target = float(setup.inverse.target_bulk_density_kg_m3)
    runs = []
    while True:
        k = len(runs)
        label = f"density ({fidelity}, seed {seed}, particle density {density:.0f} kg/m3)"
        run = _pour(setup, mats, seed, density, record, progress, label)
        runs.append(run)
        if target <= 0:
            break
        error = run["bulk_density_kg_m3"] / target - 1.0
        if abs(error) <= setup.inverse.tolerance or k >= setup.inverse.max_iterations:
            break
        if run["bulk_density_kg_m3"] <= 0:
            break
        density = next_particle_density([(r["particle_density_kg_m3"], r["bulk_density_kg_m3"])
                                         for r in runs], target)
    final = runs[-1]
    warnings = []
    if final["fill_status"] != "filled":
        warnings.append(
            f"underfilled: the settled surface is below the rim (solid fraction just above the "
            f"rim {final['packing_fraction_above_rim']:.3f} vs {final['packing_fraction_clipped']:.3f} "
            "in the ring); raise pour.surplus_fraction or particles.count")
    if final["ended_by"] != "settled":
        warnings.append(f"the packing had not settled after run.max_time_s = {setup.run.max_time_s} s")
    if final["time_step_note"]:
        warnings.append(final["time_step_note"])
    r_max = max(setup.particles.radii_m)
    ratio = setup.ring.diameter_m / (2 * r_max)
    if ratio < 10:
        warnings.append(f"ring diameter / largest particle diameter = {ratio:.1f} < 10: the wall "
                        "zone lowers the packing fraction noticeably")
    inverse = None
    if target > 0:
        rel = final["bulk_density_kg_m3"] / target - 1.0
        converged = abs(rel) <= setup.inverse.tolerance
        inverse = {
            "target_bulk_density_kg_m3": target,
            "converged": converged,
            "relative_error": rel,
            "tolerance": setup.inverse.tolerance,
            "iterations": [{k: r[k] for k in ("particle_density_kg_m3", "bulk_density_kg_m3",
                                              "packing_fraction", "particles", "fill_status",
                                              "ended_by", "simulated_s", "wall_s")}
                           for r in runs],
        }
        if not converged:
            warnings.append(f"inverse not converged: bulk density {final['bulk_density_kg_m3']:.1f} "
                            f"vs target {target:.1f} kg/m3 after {len(runs)} runs")
    result = {k: v for k, v in final.items() if k != "layers"}
    result.update({
        "mode": "inverse" if target > 0 else "forward",
        "particle_density_source": (
            "inverse: found to give inverse.target_bulk_density_kg_m3" if target > 0 else
            f"material: materials.{material}.density_kg_m3"),
        "material_density_kg_m3": mats.materials[material].density_kg_m3,
        "target_bulk_density_kg_m3": target if target > 0 else None,
        "inverse": inverse,
        "ring": {"diameter_m": setup.ring.diameter_m, "height_m": setup.ring.height_m,
                 "volume_cm3": setup.ring.volume_m3 * 1e6,
                 "diameter_to_largest_particle": ratio},
        "layers": final["layers"],
        "warnings": warnings,
        "seed": seed,
        "fidelity": fidelity,
        "fidelity_note": FIDELITY_NOTE.get(fidelity, ""),
        "total_wall_s": time.perf_counter() - wall_start,
        "config": copy.deepcopy(config),
    })
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        lines = ["z_bottom_m,z_top_m,packing_fraction"] + [
            f"{row['z_bottom_m']:.6g},{row['z_top_m']:.6g},{row['packing_fraction']:.6f}"
            for row in final["layers"]]
        atomic_write_text(out / "profile.csv", "\n".join(lines) + "\n")
        atomic_write_json(out / "result.json", result)
    return result


class _DensityRecording(PourRecording):
    """The funnel's recording (walls, particles every frame, KE / moving series); at the end
    the struck-off particles apart and the rim."""

    def finish(self, sim, kept, ring: RingSpec) -> None:  # type: ignore[override]
        self.next_t = -1.0
        act = sim.active()
        x, r = sim.positions(), sim.radii()
        self.rec.log_particles(sim.time_s, x[act & kept], r[act & kept], self.colors[act & kept])
        off = act & ~kept
        if off.any():
            self.rec.log_particles(sim.time_s, x[off], r[off], (160, 160, 160),
                                   entity="world/struck_off")
        phi = np.linspace(0, 2 * np.pi, 65)
        rim = np.column_stack([ring.diameter_m / 2 * np.cos(phi), ring.diameter_m / 2 * np.sin(phi),
                               np.full_like(phi, ring.height_m)])
        self.rec.log_lines("world/rim", [rim], color=(255, 40, 40))
        self.rec.close()


# ---- command line and registry --------------------------------------------------------------

def _add_arguments(p) -> None:
    p.add_argument("--target-bulk-density-kg-m3", type=float, default=None, metavar="RHO",
                   help="find the particle density giving this bulk density "
                        "(= --set inverse.target_bulk_density_kg_m3=RHO; default: no inverse)")


def _overrides_from(args) -> list[str]:
    if getattr(args, "target_bulk_density_kg_m3", None) is None:
        return []
    return [f"inverse.target_bulk_density_kg_m3={args.target_bulk_density_kg_m3!r}"]


def _report(result: dict) -> str:
    line = (f"bulk density {result['bulk_density_kg_m3']:.1f} kg/m3  packing fraction "
            f"{result['packing_fraction']:.4f}  particles {result['particles']} (of "
            f"{result['particles_poured']} poured)  particle density "
            f"{result['particle_density_kg_m3']:.1f} kg/m3 ({result['mode']})")
    if result["inverse"]:
        inv = result["inverse"]
        line += (f"  target {inv['target_bulk_density_kg_m3']:.1f} kg/m3: "
                 f"{'converged' if inv['converged'] else 'NOT converged'} "
                 f"({100 * inv['relative_error']:+.2f} %, {len(inv['iterations'])} runs)")
    return f"{line}  {result['fill_status']}, {result['total_wall_s']:.0f} s"


TEST = register(VirtualTest(
    name="density", help="virtual ring-cutter density test",
    description="Pour particles into a ring cutter, let them settle, strike off at the rim "
                "and report bulk density, packing fraction and particle count.  With "
                "--target-bulk-density-kg-m3, find the particle density that gives that bulk "
                "density (EDEM users often enter the measured bulk density, e.g. 1622.5 kg/m3 "
                "for the saline soil, as the particle density).",
    responses=("bulk_density_kg_m3",), default_config=default_config, parse=parse, run=run_density,
    fidelity_help="quick: a 50 cm^3 ring; paper: the standard 100 cm^3 ring cutter",
    set_example="ring.diameter_m=0.0618 or soil-soil.surface_energy_j_m2=0",
    record_help="write a rerun .rrd recording (of the last pour) to this file",
    add_arguments=_add_arguments, overrides_from=_overrides_from, report=_report,
    extra_columns=("packing_fraction", "particles", "fill_status")))
