"""Two virtual tests as LAMMPS decks, and their heaps measured the same way in both engines.

* **Column collapse** (the cross-check of NOTES): ``particles.count`` grains (5,000) of the
  paper's sizes on a jittered lattice (spacing 1.05 largest diameters) filling a square
  column ``collapse.column_width_m`` (0.07 m, about 84 mm high) wide from the floor up,
  released at rest onto an infinite floor plane of ``collapse.floor_material`` (the soil
  itself) and run for
  ``collapse.steps`` (60,000) steps of the time step (1.2e-5 s), in a box
  ``collapse.domain_half_width_m`` (0.2 m) to each side of the axis.  The rolling model
  defaults to EPSD here, the one LAMMPS's ``rolling sds`` stands for.  The width matters:
  in LAMMPS without cohesion a 0.07 m column gives a 14 deg heap 16.4 mm high, while a
  0.05 m (175 mm high) and a 0.1 m (40 mm high) column spread into flat layers 10.2 and
  10.8 mm high.
* **Lifting cylinder** (:mod:`soil_dem.experiments.cylinder`, the ``repose`` test's default
  apparatus): the same soil_dem set-up (:func:`soil_dem.experiments.repose.build`: charge, glass
  cylinder, steel plate, symmetry walls of a quarter test), then in LAMMPS the fill settles
  (``fill``: soil_dem's settle criterion as an input-script loop), the cylinder (a moving
  ``region cylinder ... open 1 open 2``) is lifted at ``cylinder.lift_speed_m_s`` until its
  rim is ``cylinder.clearance_grain_diameters`` largest grains above the highest grain (or
  at its height) and taken away, and the heap settles (``run``).  soil_dem's early stop of a
  standing plug is not in the deck: a plug is recognised when the dump is measured.

Both decks write ``final.dump``; :func:`measure_dump` reads it back through a
:class:`~soil_dem.simulation.Simulation` (:func:`soil_dem.lammps.simulation_from_dump`) and
measures it with :func:`soil_dem.experiments.heap_angle.measure_heap`, as :func:`measure_collapse`
measures soil_dem's own run: angle of repose, heap height, R95 (the radius about the column
axis within which 95 % of the grains lie).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.config import from_dict, load_toml, material_set, to_dict
from soil_dem.lammps import deck
from soil_dem.lammps.export import EXPORT_FILE, MATERIALS_FILE, TYPES_FILE, export_simulation, walls_lines, write_script
from soil_dem.settings import SimulationSpec

from . import cylinder, repose
from .common import check_materials, check_number, experiment_config, parse_sections
from .heap_angle import measure_heap
from .repose import MeasurementSpec
from .specimen import ParticleSpec

TESTS = ("collapse", "cylinder")
LIFT_VARIABLE = "lift_z"
R95_FRACTION = 0.95
THERMO_EVERY_S = 0.05


@dataclass(frozen=True)
class CollapseSpec:
    column_width_m: float = 0.07  # aspect ~1.2: a measurable heap (0.05 and 0.1 m spread into flat layers)
    floor_material: str = "soil"
    steps: int = 60_000
    domain_half_width_m: float = 0.2
    spacing_factor: float = 1.05  # lattice spacing over the largest diameter

    def __post_init__(self):
        check_number(self.column_width_m, "collapse.column_width_m", high=10.0)
        check_number(self.domain_half_width_m, "collapse.domain_half_width_m", high=100.0)
        check_number(self.spacing_factor, "collapse.spacing_factor", low=1.0, low_open=False, high=3.0)
        if not (isinstance(self.steps, int) and not isinstance(self.steps, bool) and 1 <= self.steps <= 10**9):
            raise ValueError(f"collapse.steps = {self.steps!r} must be an integer in [1, 1e9]")
        if self.domain_half_width_m <= self.column_width_m / 2:
            raise ValueError(f"collapse.domain_half_width_m = {self.domain_half_width_m!r} must exceed half "
                             f"the column width ({self.column_width_m / 2!r} m)")


@dataclass(frozen=True)
class CollapseSetup:
    collapse: CollapseSpec = field(default_factory=CollapseSpec)
    particles: ParticleSpec = field(default_factory=lambda: ParticleSpec(count=5000))
    measurement: MeasurementSpec = field(default_factory=MeasurementSpec)
    simulation: SimulationSpec = field(default_factory=lambda: SimulationSpec(rolling_model="epsd"))


def collapse_config(preset_name: str = "saline-soil", overrides=None, seed: int = 1,
                    config_file: str | Path | None = None, fidelity: str = "quick") -> dict:
    """The collapse's resolved configuration (one fidelity: ``quick``)."""
    return experiment_config(CollapseSetup(), {"quick": {}}, fidelity, preset_name, overrides, seed, config_file)


def parse_collapse(config: dict) -> tuple[CollapseSetup, object]:
    setup = parse_sections(CollapseSetup, config)
    mats = material_set(config)
    check_materials(mats, **{"particles.material": setup.particles.material,
                             "collapse.floor_material": setup.collapse.floor_material})
    if setup.particles.count < 1:
        raise ValueError(f"particles.count = {setup.particles.count} must be an integer >= 1")
    return setup, mats


def build_collapse(setup: CollapseSetup, mats, seed: int):
    """The soil_dem simulation of the column at rest on its floor."""
    from soil_dem.particles import BoxRegion, fill_region
    from soil_dem.simulation import Simulation
    from soil_dem.walls import Plane
    c, p = setup.collapse, setup.particles
    d_max = p.largest_diameter_m
    spacing = c.spacing_factor * d_max
    per_row = max(1, int((c.column_width_m - d_max) / spacing) + 1)
    height = (math.ceil(p.count / per_row**2) + 2) * spacing * 2.0  # room to spare: filled from the bottom
    half = c.column_width_m / 2
    packing = fill_region(BoxRegion((-half, -half, 0.0), (half, half, height)), p.distribution, seed,
                          count=p.count, spacing_factor=c.spacing_factor)
    top = float(np.max(packing.positions_m[:, 2] + packing.radii_m)) + 0.01
    w = c.domain_half_width_m
    return Simulation(mats, positions_m=packing.positions_m, radii_m=packing.radii_m, material=p.material,
                      walls=[Plane(c.floor_material, point_m=(0, 0, 0), normal=(0, 0, 1), name="floor")],
                      settings=setup.simulation, domain_min_m=(-w, -w, -2 * d_max), domain_max_m=(w, w, top))


def measure_collapse(sim, setup: CollapseSetup) -> dict:
    """Heap of a collapsed column (either engine's state as a Simulation): angle, height,
    R95 about the column axis, status, and the mean of the sector readings also where the
    status is ``flat`` (no angle of repose, but the flanks still compare)."""
    act = sim.active()
    x, r = sim.positions()[act], sim.radii()[act]
    m = setup.measurement
    heap = measure_heap(x, r, plate_centre_xy=(0.0, 0.0), plate_radius_m=setup.collapse.domain_half_width_m,
                        plate_top_z_m=0.0, n_sectors=m.n_sectors, lower_fraction=m.lower_fraction,
                        upper_fraction=m.upper_fraction, axis="centroid", refine_axis=True).to_dict()
    readings = [a for a in heap["angles_deg"] if a is not None]
    return {"status": heap["status"], "message": heap["message"],
            "angle_of_repose_deg": heap["angle_of_repose_deg"], "angle_sd_deg": heap["angle_sd_deg"],
            "flank_angle_deg": float(np.mean(readings)) if readings else None,
            "wall_angle_deg": heap["wall_angle_deg"], "heap_height_m": heap["heap_height_m"],
            "r95_m": _r95(x), "particles": int(act.sum())}


def run_collapse(config: dict, *, progress: bool = False) -> dict:
    """The collapse in soil_dem: measurement plus wall and CPU time of the time stepping (the
    first step, which loads the kernels, left out of the times)."""
    setup, mats = parse_collapse(config)
    sim = build_collapse(setup, mats, int(config.get("seed", 1)))
    sim.step(1)
    wall, cpu = time.perf_counter(), time.process_time()
    sim.step(setup.collapse.steps - 1)
    return {**measure_collapse(sim, setup), "wall_s": time.perf_counter() - wall,
            "cpu_s": time.process_time() - cpu, "timed_steps": setup.collapse.steps - 1, "driver": sim.driver}


def _r95(positions_m: np.ndarray) -> float:
    if not len(positions_m):
        return math.nan
    return float(np.quantile(np.hypot(positions_m[:, 0], positions_m[:, 1]), R95_FRACTION))


# ---------------------------------------------------------------------------- the decks


def export_collapse(config: dict, folder: str | Path, options=None):
    setup, mats = parse_collapse(config)
    sim = build_collapse(setup, mats, int(config.get("seed", 1)))
    title = (f"soil_dem column collapse: {sim.n} grains in a {setup.collapse.column_width_m * 1e3:g} mm square "
             f"column onto a {setup.collapse.floor_material} floor, {setup.collapse.steps} steps")
    exported = export_simulation(folder, sim, title=title, options=options)
    dt = setup.simulation.time_step_s
    lines, _ = walls_lines(exported, sim.walls, float(sim.radii().max()))
    lines += deck.motion_lines(setup.simulation.gravity_m_s2)
    lines += deck.monitor_lines(deck.steps_of(THERMO_EVERY_S, dt))
    lines += deck.run_lines(setup.collapse.steps, "collapse") + deck.final_dump_lines()
    return write_script(exported, "collapse", lines, _description("collapse", title, config, setup))


def export_cylinder(config: dict, folder: str | Path, options=None):
    setup, mats = repose.parse(config)
    if setup.repose.apparatus != "cylinder":
        raise ValueError(f"repose.apparatus = {setup.repose.apparatus!r}: only the lifting cylinder is exported "
                         "to LAMMPS (set repose.apparatus=cylinder)")
    sim, geometry, plate = repose.build(setup, mats, int(config.get("seed", 1)))
    title = (f"soil_dem lifting cylinder: {sim.n} grains in a {geometry.diameter_m * 1e3:.4g} mm glass cylinder "
             f"({geometry.sector_deg:g} deg sector) on a {plate * 1e3:.4g} mm {setup.plate.material} plate, lifted "
             f"at {geometry.lift_speed_m_s:g} m/s")
    exported = export_simulation(folder, sim, title=title, options=options)
    dt = setup.simulation.time_step_s
    d_max = setup.particles.largest_diameter_m
    lines = [f"variable        {LIFT_VARIABLE} equal 0.0", ""]
    wall_lines, fix_ids = walls_lines(exported, sim.walls, d_max / 2, moved={cylinder.WALL: LIFT_VARIABLE})
    lines += wall_lines
    lines += deck.motion_lines(setup.simulation.gravity_m_s2)
    lines += deck.monitor_lines(deck.steps_of(THERMO_EVERY_S, dt)) + [""]
    lines += deck.settle_lines("fill", time_step_s=dt, **_settle(setup.fill)) + [""]
    lines += deck.lift_lines(LIFT_VARIABLE, speed_m_s=geometry.lift_speed_m_s, time_step_s=dt,
                             check_interval_s=cylinder.LIFT_CHECK_S,
                             clearance_m=geometry.clearance_grain_diameters * d_max, height_m=geometry.height_m)
    lines += [f"unfix           {fix_id}" for fix_id in fix_ids[cylinder.WALL]] + [""]
    lines += deck.settle_lines("heap", time_step_s=dt, **_settle(setup.run)) + [""]
    lines += deck.final_dump_lines()
    description = _description("cylinder", title, config, setup)
    description.update(geometry=dataclasses.asdict(geometry), plate_diameter_m=plate)
    return write_script(exported, "cylinder", lines, description)


def export_test(name: str, config: dict, folder: str | Path, options=None):
    if name not in TESTS:
        raise ValueError(f"test = {name!r}: allowed {', '.join(TESTS)}")
    return (export_collapse if name == "collapse" else export_cylinder)(config, folder, options)


def _settle(spec) -> dict:
    return {"max_time_s": spec.max_time_s, "check_interval_s": spec.check_interval_s,
            "settle_speed_m_s": spec.settle_speed_m_s, "settle_hold_s": spec.settle_hold_s}


def _description(name: str, title: str, config: dict, setup) -> dict:
    return {"test": name, "title": title, "config": config, "settings": to_dict(setup.simulation)}


# ---------------------------------------------------------------------------- back in


def measure_dump(dump: str | Path, folder: str | Path | None = None) -> dict:
    """The heap of a LAMMPS dump of an exported test (``folder``: the deck, default the dump's
    own folder), measured as soil_dem measures its own run of the test."""
    from soil_dem.lammps import simulation_from_dump
    dump = Path(dump)
    folder = Path(folder) if folder is not None else dump.parent
    try:
        description = json.loads((folder / EXPORT_FILE).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{folder / EXPORT_FILE}: not an exported deck (give --deck, the folder "
                                "soil-dem export lammps wrote)") from None
    name = description.get("test")
    if name not in TESTS:
        raise ValueError(f"{folder / EXPORT_FILE}: test {name!r} has no heap to measure (tests: {', '.join(TESTS)})")
    mats = material_set(load_toml(folder / MATERIALS_FILE))
    settings = from_dict(SimulationSpec, description["settings"], "settings")
    sim = simulation_from_dump(dump, folder / TYPES_FILE, mats, settings=settings)
    if name == "collapse":
        setup, _ = parse_collapse(description["config"])
        return {**measure_collapse(sim, setup), "test": name, "dump": str(dump)}
    setup, _ = repose.parse(description["config"])
    geometry = cylinder.CylinderSpec(**description["geometry"])
    plate = float(description["plate_diameter_m"])
    x, r, axis = cylinder.heap(sim, geometry)
    m = setup.measurement
    heap = measure_heap(x, r, plate_centre_xy=(0.0, 0.0), plate_radius_m=plate / 2, plate_top_z_m=0.0,
                        n_sectors=m.n_sectors, lower_fraction=m.lower_fraction, upper_fraction=m.upper_fraction,
                        axis=axis, refine_axis=axis == "centroid").to_dict()
    status, angle, message = heap["status"], heap["angle_of_repose_deg"], heap["message"]
    if status == "heap" and cylinder.stood(geometry, heap["base_radius_m"], setup.particles.largest_diameter_m):
        status, angle = "plug", None
        message = f"the soil stood as a column (heap base radius {heap['base_radius_m'] * 1e3:.1f} mm): {message}"
    if status == "flat":
        angle = None
    return {"test": name, "dump": str(dump), "status": status, "message": message, "angle_of_repose_deg": angle,
            "angle_sd_deg": heap["angle_sd_deg"] if angle is not None else None,
            "wall_angle_deg": heap["wall_angle_deg"], "heap_height_m": heap["heap_height_m"],
            "base_radius_m": heap["base_radius_m"], "particles": int(sim.active().sum())}
