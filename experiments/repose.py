"""Virtual angle-of-repose test (the paper's calibration experiment), with two apparatus.

``repose.apparatus = "cylinder"`` (the default) fills a glass cylinder standing on the steel
plate and lifts it (:mod:`soil_dem.experiments.cylinder`), which never clogs; ``"funnel"`` pours the
soil through a glass funnel onto the plate (:mod:`soil_dem.experiments.funnel`, the paper's test).  Either way the
heap is measured by :mod:`soil_dem.experiments.heap_angle` (8 sector readings, flank fit over 0.2-0.8
of the heap height).  ``soil-dem repose --apparatus funnel|cylinder``; ``soil-dem funnel``
is the funnel case.

The dimensions follow from the grains and the charge (the particle count): see each
apparatus module.  The plate's diameter is, unless given, twice the base radius of a 15-deg
cone of the charge (the flattest heap still measured on the plate), at least the opening plus
four largest grains.

Statuses: ``heap`` (an angle of repose), ``flat`` (the soil ran out into a layer without a
measurable slope), ``plug`` (a cohesive column: flat-topped walls steeper than 70 deg, or, from
the cylinder, soil that stood where the cylinder was), ``clogged`` (the funnel retained the
soil), ``not_cleared`` (the cylinder was lifted by its whole height without clearing the soil)
and ``no_heap``.  Only ``heap`` carries ``angle_of_repose_deg``; a campaign treats the others as
runs without a response.

Every result reports the dimensionless numbers needed to judge it (``dimensionless``):

* ``bond_number``: pull-off force of two mean grains over the weight of one,
  3 pi gamma R* / (m g) with R* = r/2 and r the mass-weighted mean radius (the sieve's mean
  size; 1.49 mm for the paper's grains, where Bo = 31.9 gamma[J/m^2]);
* ``opening_over_largest_diameter``: the funnel outlet or cylinder diameter over the largest
  grain diameter;
* ``heap_radius_over_mean_diameter``: the measured heap base radius over the mean grain
  diameter 2 r.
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
from soil_dem.io_utils import atomic_write_json
from soil_dem.settings import SimulationSpec

from . import cylinder, funnel
from .common import check_materials, experiment_config, parse_sections
from .heap_angle import cone_radius_height, measure_heap, plot_heap, write_profile_csv
from .specimen import ParticleSpec, PourRecording, SettleSpec
from .virtual_test import VirtualTest, register

APPARATUS = {"funnel": funnel, "cylinder": cylinder}
NOMINAL_PACKING = 0.55  # packing fraction assumed when sizing the apparatus from the charge
PLATE_ANGLE_DEG = 15.0  # the plate holds a cone of the charge this flat
# The fidelities, chosen from the size-convergence study (README, studies/convergence.md): the
# whole lifting cylinder (a quarter between frictionless symmetry walls reads 3-6 deg lower than
# the whole test of the same charge, so the fidelities do not use it), charged with
QUICK_COUNT = 2500  # grains: the search's workhorse (about 50-120 s CPU)
PAPER_COUNT = 5000  # grains: the reference fidelity (about 220-250 s CPU; not converged: README)
CONVERGED_COUNT = 10000  # grains: converged within its seeds' spread at all three points (about 700-880 s CPU)


@dataclass(frozen=True)
class ReposeSpec:
    apparatus: str = "cylinder"  # the lifted cylinder never clogs (see the clog map in README)
    domain_height_m: float = 0.0  # top of the simulation domain above the plate; 0: automatic

    def __post_init__(self):
        if self.apparatus not in APPARATUS:
            raise ValueError(f"repose.apparatus = {self.apparatus!r}: allowed {', '.join(APPARATUS)}")
        value = self.domain_height_m
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"repose.domain_height_m = {value!r} must be >= 0 (0: automatic)")


@dataclass(frozen=True)
class PlateSpec:
    diameter_m: float = 0.0  # 0: twice the base radius of a 15-deg cone of the charge
    material: str = "steel"

    def __post_init__(self):
        if not (isinstance(self.diameter_m, (int, float)) and math.isfinite(self.diameter_m)
                and self.diameter_m >= 0):
            raise ValueError(f"plate.diameter_m = {self.diameter_m!r} must be >= 0 (0: from the charge)")


@dataclass(frozen=True)
class MeasurementSpec:
    n_sectors: int = 8
    lower_fraction: float = 0.2
    upper_fraction: float = 0.8

    def __post_init__(self):
        if not (isinstance(self.n_sectors, int) and self.n_sectors >= 4 and self.n_sectors % 4 == 0):
            raise ValueError(f"measurement.n_sectors = {self.n_sectors!r} must be a positive "
                             "multiple of 4 (to read +X, +Y, -X, -Y)")
        if not 0 <= self.lower_fraction < self.upper_fraction <= 1:
            raise ValueError("measurement: need 0 <= lower_fraction < upper_fraction <= 1")


@dataclass(frozen=True)
class ReposeSetup:
    """The whole declarative description of one angle-of-repose test."""

    repose: ReposeSpec = field(default_factory=ReposeSpec)
    funnel: funnel.FunnelSpec = field(default_factory=funnel.FunnelSpec)
    cylinder: cylinder.CylinderSpec = field(default_factory=cylinder.CylinderSpec)
    plate: PlateSpec = field(default_factory=PlateSpec)
    particles: ParticleSpec = field(default_factory=lambda: ParticleSpec(count=QUICK_COUNT))
    fill: SettleSpec = field(default_factory=lambda: SettleSpec(max_time_s=2.0, settle_hold_s=0.1))
    run: SettleSpec = field(default_factory=SettleSpec)
    measurement: MeasurementSpec = field(default_factory=MeasurementSpec)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)

    @property
    def geometry(self):
        """The chosen apparatus's geometry section (as configured: 0 = derived)."""
        return getattr(self, self.repose.apparatus)

    def bulk_volume_m3(self) -> float:
        return self.particles.bulk_volume_m3(self.particles.count, NOMINAL_PACKING)


FIDELITIES = {
    # same physics, time step and apparatus rules; only the charge (and so the size) differs
    "quick": {"particles": {"count": QUICK_COUNT}},
    "paper": {"particles": {"count": PAPER_COUNT}},
    "converged": {"particles": {"count": CONVERGED_COUNT}},
}


def default_config(fidelity: str = "quick", preset_name: str = "saline-soil",
                   overrides: list[str] | dict | None = None, seed: int = 1,
                   config_file: str | Path | None = None) -> dict:
    """The resolved configuration: test defaults, fidelity, preset materials, the values of
    a TOML ``config_file`` (same keys as the resolved config), then ``overrides``."""
    return experiment_config(ReposeSetup(), FIDELITIES, fidelity, preset_name, overrides, seed,
                             config_file)


def parse(config: dict) -> tuple[ReposeSetup, object]:
    """Validate a resolved configuration into the test description and its materials; the
    apparatus and plate dimensions are resolved too, so bad ones are refused here."""
    setup = parse_sections(ReposeSetup, config)
    mats = material_set(config)
    if setup.repose.apparatus == "cylinder" and setup.cylinder.fraction < 1.0:
        check_materials(mats, **{"particles.material": setup.particles.material})
        mats = cylinder.symmetry_materials(mats, setup.particles.material)
    check_materials(mats, **{f"{setup.repose.apparatus}.material": setup.geometry.material,
                             "plate.material": setup.plate.material,
                             "particles.material": setup.particles.material})
    if setup.particles.count < 1:
        raise ValueError(f"particles.count = {setup.particles.count} must be an integer >= 1 (the "
                         "test has no container volume to choose it from; the whole test's charge)")
    resolve(setup)
    return setup, mats


def resolve(setup: ReposeSetup) -> tuple[object, float]:
    """(the apparatus geometry with every dimension concrete, the plate diameter), sized for
    the whole test's charge (also when a cylinder simulates a quarter of it)."""
    d_max = setup.particles.largest_diameter_m
    volume = setup.bulk_volume_m3()
    geometry = setup.geometry.resolve(d_max, volume)
    radius, _ = cone_radius_height(volume, PLATE_ANGLE_DEG)
    plate = setup.plate.diameter_m or max(2.0 * radius, geometry.opening_m + 4.0 * d_max)
    if plate <= geometry.opening_m:
        raise ValueError(f"plate.diameter_m = {plate:.4g} m must exceed the "
                         f"{setup.repose.apparatus} opening ({geometry.opening_m:.4g} m)")
    return geometry, float(plate)


def build(setup: ReposeSetup, mats, seed: int):
    """(simulation, concrete geometry, plate diameter): apparatus and plate walls, the charge."""
    from soil_dem.simulation import Simulation
    from soil_dem.walls import Disk
    apparatus = APPARATUS[setup.repose.apparatus]
    geometry, plate = resolve(setup)
    if apparatus is cylinder:
        packing, velocities, geometry = cylinder.insert(geometry, setup.particles, seed)
    else:
        packing, velocities = funnel.insert(geometry, setup.particles, seed)
    r_max = setup.particles.largest_diameter_m / 2
    top = max(float(packing.positions_m[:, 2].max()) + r_max, getattr(geometry, "height_m", 0.0)) + 0.01
    if setup.repose.domain_height_m:
        if getattr(geometry, "height_m", 0.0) > setup.repose.domain_height_m and apparatus is cylinder:
            raise ValueError(f"cylinder.height_m = {geometry.height_m:.4g} m is taller than the "
                             f"domain (repose.domain_height_m = {setup.repose.domain_height_m:.4g} m)")
        if top - 0.01 > setup.repose.domain_height_m:
            raise ValueError(f"the charge reaches {top - 0.01:.4g} m, above repose.domain_height_m "
                             f"= {setup.repose.domain_height_m:.4g} m")
        top = setup.repose.domain_height_m
    walls = apparatus.walls(geometry) + [
        Disk(setup.plate.material, origin_m=(0, 0, 0), radius_m=plate / 2, name="plate")]
    half = max(plate, geometry.opening_m, getattr(geometry, "top_diameter_m", 0.0)) / 2 + 0.01
    low_xy = -half if getattr(geometry, "fraction", 1.0) == 1.0 else -4 * r_max  # a quarter: x, y > 0
    sim = Simulation(mats, positions_m=packing.positions_m, radii_m=packing.radii_m,
                     material=setup.particles.material, walls=walls, settings=setup.simulation,
                     velocities_m_s=velocities,
                     domain_min_m=(low_xy, low_xy, -4 * r_max), domain_max_m=(half, half, top))
    return sim, geometry, plate


def dimensionless(setup: ReposeSetup, mats, geometry, heap_base_radius_m: float | None) -> dict:
    """Bond number, opening over the largest grain diameter, heap radius in mean diameters
    (definitions in the module docstring)."""
    p = setup.particles
    r = p.mean_radius_m
    soil = mats.materials[p.material]
    gamma = mats.interaction(p.material, p.material).surface_energy_j_m2
    g = float(np.linalg.norm(setup.simulation.gravity_m_s2))
    pull_off = 3.0 * math.pi * gamma * (r / 2.0)
    weight = soil.density_kg_m3 * 4.0 / 3.0 * math.pi * r**3 * g
    radius = heap_base_radius_m if heap_base_radius_m and math.isfinite(heap_base_radius_m) else None
    return {
        "bond_number": pull_off / weight if weight > 0 else math.inf,
        "pull_off_force_n": pull_off,
        "mean_grain_weight_n": weight,
        "mean_radius_m": r,
        "opening_over_largest_diameter": geometry.opening_m / p.largest_diameter_m,
        "heap_radius_over_mean_diameter": radius / (2.0 * r) if radius else None,
        "definitions": ("bond_number = 3 pi gamma (r/2) / (rho 4/3 pi r^3 g), r = mass-weighted mean "
                        "radius; opening = funnel outlet or cylinder diameter; heap radius = measured "
                        "base radius"),
    }


def run_repose(config: dict, out_dir: str | Path | None = None, record: str | Path | None = None,
               progress: bool = True) -> dict:
    """Run one angle-of-repose test; write result.json, profile.csv and heap.png to ``out_dir``."""
    setup, mats = parse(config)
    seed = int(config.get("seed", 1))
    name = setup.repose.apparatus
    apparatus = APPARATUS[name]
    wall_start, cpu_start = time.perf_counter(), time.process_time()
    sim, geometry, plate = build(setup, mats, seed)
    recorder = _HeapRecording(record, sim, setup.run.frame_interval_s) if record else None
    label = f"{name} ({config.get('fidelity', '?')}, seed {seed})"
    try:
        formed = apparatus.form_heap(sim, setup, geometry, label=label, progress=progress, recorder=recorder)
    except BaseException:
        if recorder:
            recorder.rec.close(success=False)
        raise
    monitor = formed.pop("monitor")
    x_heap, r_heap, axis = apparatus.heap(sim, geometry)
    m = setup.measurement
    measurement = measure_heap(x_heap, r_heap, plate_centre_xy=(0.0, 0.0), plate_radius_m=plate / 2,
                               plate_top_z_m=0.0, n_sectors=m.n_sectors, lower_fraction=m.lower_fraction,
                               upper_fraction=m.upper_fraction, axis=axis, refine_axis=axis == "centroid")
    md = measurement.to_dict()
    status, message, angle = md["status"], md["message"], md["angle_of_repose_deg"]
    clog_message = formed.pop("clog_message")
    if status == "flat":  # no slope to read: not a 0-deg angle of repose
        angle = None
    if formed["ended_by"] == "clogged":
        # what little fell is no angle of repose of the soil: report the clog, not an angle
        status, angle = "clogged", None
        message = f"{clog_message}; the {len(x_heap)} that fell read as: {md['message']}"
    elif formed["ended_by"] == "not_cleared":
        status, angle = "not_cleared", None
        message = f"the cylinder was lifted by its whole height without clearing the soil; {md['message']}"
    elif apparatus is cylinder and formed.get("stood_at_rim_height_m") is not None:
        status, angle = "plug", None
        message = (f"the soil stood as a column: with the cylinder lifted {1e3 * formed['stood_at_rim_height_m']:.0f} mm "
                   f"(more than its diameter) it was at rest and none had run out; a cohesive plug, not an "
                   f"angle of repose")
    elif apparatus is cylinder and formed.get("carried_at_rim_height_m") is not None:
        status, angle = "plug", None
        message = (f"the soil rose with the cylinder: with the rim lifted {1e3 * formed['carried_at_rim_height_m']:.0f} "
                   f"mm its top stood at {1e3 * formed['carried_top_m']:.0f} mm, "
                   f"{1e3 * (formed['carried_top_m'] - formed['fill_height_m']):.0f} mm above the settled fill "
                   f"(the wall carries a cohesive column); a plug, not an angle of repose")
    elif (apparatus is cylinder and status == "heap"
          and cylinder.stood(geometry, md.get("base_radius_m"), setup.particles.largest_diameter_m)):
        status, angle = "plug", None
        message = (f"the soil stood as a column when the cylinder was lifted (heap base radius "
                   f"{1e3 * md['base_radius_m']:.1f} mm, cylinder radius {500 * geometry.diameter_m:.1f} mm): "
                   f"a cohesive plug, not an angle of repose; the flanks read {md['message']}")
    result = {
        "angle_of_repose_deg": angle,
        "angles_deg": md["angles_deg"],
        "reading_labels": md["reading_labels"],
        "angle_sd_deg": md["angle_sd_deg"] if angle is not None else None,
        "status": status,
        "message": message,
        "apparatus": name,
        "geometry": dataclasses.asdict(geometry),
        "plate_diameter_m": plate,
        "dimensionless": dimensionless(setup, mats, geometry, md.get("base_radius_m")),
        "particles": sim.n,
        "whole_test_particles": setup.particles.count,
        "particles_lost": _lost(sim, plate),
        "particles_in_apparatus": int(formed.pop("particles_in_apparatus")),
        "simulated_s": sim.time_s,
        "wall_s": time.perf_counter() - wall_start,
        "cpu_s": time.process_time() - cpu_start,
        "seed": seed,
        "fidelity": config.get("fidelity"),
        "kinetic_energy_j": monitor.kinetic_energy_j,
        "rayleigh_time_step_s": sim.rayleigh_time_step_s,
        "engine": sim.stats(),
        **formed,
        "measurement": md,
        "config": copy.deepcopy(config),
    }
    for key in ("bond_number", "opening_over_largest_diameter", "heap_radius_over_mean_diameter"):
        result[key] = result["dimensionless"][key]
    result["wall_angle_deg"] = md.get("wall_angle_deg")
    if recorder:
        recorder.finish(sim, measurement)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_profile_csv(measurement, out / "profile.csv")
        plot_heap(measurement, out / "heap.png", title=_title(result))
        atomic_write_json(out / "result.json", result)
    return result


def _lost(sim, plate_diameter_m: float) -> int:
    """Grains that left the domain or rolled off the plate."""
    act = sim.active()
    x, r = sim.positions()[act], sim.radii()[act]
    off = (np.hypot(x[:, 0], x[:, 1]) > plate_diameter_m / 2) | (x[:, 2] < -r)
    return int((~act).sum() + off.sum())


def _title(result: dict) -> str:
    angle = result["angle_of_repose_deg"]
    text = f"{angle:.1f} deg" if angle is not None else result["status"]
    return (f"{result['apparatus']} test ({result['fidelity']}, seed {result['seed']}): {text}, "
            f"{result['ended_by']}")


class _HeapRecording(PourRecording):
    """The pour recording; at the end the heap's flank lines."""

    def finish(self, sim, measurement) -> None:
        self.next_t = -1.0
        self.frame(sim, None)
        lo, hi = measurement.band_z_m
        ax, ay = measurement.axis_xy_m
        strips = []
        for prof in measurement.profiles:
            r, z = prof.fit_line(lo, hi)
            if len(r):
                phi = math.radians(prof.azimuth_deg)
                strips.append(np.column_stack([ax + r * math.cos(phi), ay + r * math.sin(phi), z]))
        if strips:
            self.rec.log_lines("world/flank_lines", strips, t_s=sim.time_s, color=(255, 40, 40))
        self.rec.close()


# ---- command line and registry --------------------------------------------------------------

def _add_arguments(p) -> None:
    p.add_argument("--apparatus", choices=tuple(APPARATUS), default=None,
                   help="cylinder (a lifted hollow cylinder, never clogs) or funnel (the paper's test); "
                        "default: repose.apparatus (cylinder)")


def _overrides_from(args) -> list[str]:
    return [f"repose.apparatus={args.apparatus}"] if getattr(args, "apparatus", None) else []


def _report(result: dict) -> str:
    angle = result["angle_of_repose_deg"]
    shown = f"{angle:.2f} deg (sd {result['angle_sd_deg']:.2f})" if angle is not None else "none"
    d = result["dimensionless"]
    radius = d["heap_radius_over_mean_diameter"]
    return (f"angle of repose: {shown}  status: {result['status']}  ended by: {result['ended_by']}  "
            f"{result['apparatus']}, particles: {result['particles']} (lost {result['particles_lost']}, "
            f"in {result['apparatus']} {result['particles_in_apparatus']})  Bo {d['bond_number']:.3g}, "
            f"opening {d['opening_over_largest_diameter']:.1f} d_max, heap radius "
            f"{f'{radius:.1f}' if radius else '-'} mean diameters  simulated {result['simulated_s']:.2f} s "
            f"in {result['wall_s']:.0f} s")


TEST = register(VirtualTest(
    name="repose", help="virtual angle-of-repose test (funnel or lifting cylinder)",
    description="Form a heap of soil on a steel plate, by pouring it through a funnel (the "
                "paper's test) or by lifting a filled cylinder, and measure its angle of repose.",
    responses=("angle_of_repose_deg",), default_config=default_config, parse=parse, run=run_repose,
    fidelity_help=(f"quick: a {QUICK_COUNT:,}-grain charge; paper (the reference): {PAPER_COUNT:,}; converged: "
                   f"{CONVERGED_COUNT:,}; the apparatus is sized from the charge (README: size convergence)"),
    set_example="soil-soil.restitution=0.3 or cylinder.lift_speed_m_s=0.02",
    add_arguments=_add_arguments, overrides_from=_overrides_from, report=_report,
    aliases={"funnel": ("repose.apparatus=funnel",)},
    extra_columns=("apparatus", "ended_by", "angle_sd_deg", "wall_angle_deg", "bond_number",
                   "opening_over_largest_diameter", "heap_radius_over_mean_diameter", "particles_lost",
                   "particles_in_apparatus", "simulated_s", "cpu_s")))
