"""Virtual funnel angle-of-repose test (the paper's calibration experiment).

Soil is released from a glass funnel (an open cone frustum) above a 65Mn steel plate and
forms a heap; the angle is measured from the settled particles (:mod:`experiments.heap_angle`).

The paper gives no funnel dimensions.  The defaults follow the usual fixed-funnel test (a
funnel a few times wider at the top than at the outlet, the outlet about one heap height above
the plate) scaled so that the heap is ~20 (quick) or ~45 (paper) mean particle diameters in
radius and stays below the outlet; the outlet is 5 (quick) / 7.5 (paper) times the largest
particle diameter so that a non-cohesive soil flows freely.  Everything can be overridden with
``--set funnel.outlet_diameter_m=...`` and so on.

Particles are inserted above the outlet, in the funnel and in a column above it, on a
jittered lattice (no shutter), and fall through under gravity.  The run ends when the packing
has settled (RMS particle speed below 0.02 m/s for 0.2 s, see ``SettleMonitor``) with the funnel
empty (``settled``; up to 5 % of the soil, or 10 grains, may stay stuck on the funnel wall),
settled with more soil retained in the funnel (``clogged``: then the result
has status ``clogged`` and no angle, whatever the few fallen grains look like), or at the
maximum simulated time (``max_time``).
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.config import material_set
from soil_dem.io_utils import atomic_write_json
from soil_dem.particles import ConeFrustumRegion, CylinderRegion, UnionRegion, fill_region
from soil_dem.settings import SimulationSettings

from .common import Progress, SettleMonitor, check_materials, experiment_config, parse_sections
from .heap_angle import measure_heap, plot_heap, write_profile_csv
from .specimen import ParticleSpec, PourRecording, SettleSpec


@dataclass(frozen=True)
class FunnelGeometry:
    top_diameter_m: float = 0.06
    outlet_diameter_m: float = 0.02
    height_m: float = 0.04
    outlet_height_m: float = 0.035  # outlet above the plate top
    material: str = "glass"

    def __post_init__(self):
        for key in ("top_diameter_m", "outlet_diameter_m", "height_m", "outlet_height_m"):
            if not getattr(self, key) > 0:
                raise ValueError(f"funnel.{key} = {getattr(self, key)} must be > 0")
        if self.outlet_diameter_m >= self.top_diameter_m:
            raise ValueError("funnel.outlet_diameter_m must be smaller than funnel.top_diameter_m")


@dataclass(frozen=True)
class PlateSpec:
    diameter_m: float = 0.14
    material: str = "steel"

    def __post_init__(self):
        if not self.diameter_m > 0:
            raise ValueError(f"plate.diameter_m = {self.diameter_m} must be > 0")


@dataclass(frozen=True)
class MeasurementSpec:
    n_sectors: int = 8
    lower_fraction: float = 0.2
    upper_fraction: float = 0.8

    def __post_init__(self):
        if not 0 <= self.lower_fraction < self.upper_fraction <= 1:
            raise ValueError("measurement: need 0 <= lower_fraction < upper_fraction <= 1")


@dataclass(frozen=True)
class FunnelTest:
    """The whole declarative description of one funnel test."""

    funnel: FunnelGeometry = field(default_factory=FunnelGeometry)
    plate: PlateSpec = field(default_factory=PlateSpec)
    particles: ParticleSpec = field(default_factory=lambda: ParticleSpec(count=2500))
    run: SettleSpec = field(default_factory=SettleSpec)
    measurement: MeasurementSpec = field(default_factory=MeasurementSpec)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)


FIDELITIES = {
    # fewer particles, same physics and time step: ~a minute on one core
    "quick": {},
    # the paper's time step and 5 s, a realistic particle count
    "paper": {
        "funnel": {"top_diameter_m": 0.12, "outlet_diameter_m": 0.03, "height_m": 0.08,
                   "outlet_height_m": 0.07},
        "plate": {"diameter_m": 0.30},
        "particles": {"count": 20000},
    },
}

CLOG_FRACTION = 0.05  # settled with more than this share of the soil in the funnel: clogged

FIDELITY_NOTE = (
    "quick (2,500 particles) and paper (20,000 particles) use the same contact physics and "
    "time step. Measured at the same parameters (saline-soil without cohesion, seed 1): quick "
    "30.7 deg, paper 35.6 deg, i.e. quick reads ~5 deg low; with the paper's cohesion both "
    "clog. See README 'Funnel test: quick vs paper fidelity'.")


def default_config(fidelity: str = "quick", preset_name: str = "saline-soil",
                   overrides: list[str] | dict | None = None, seed: int = 1,
                   config_file: str | Path | None = None) -> dict:
    """The resolved configuration: test defaults, fidelity, preset materials, the values of
    a TOML ``config_file`` (same keys as the resolved config), then ``overrides``."""
    return experiment_config(FunnelTest(), FIDELITIES, fidelity, preset_name, overrides, seed,
                             config_file)


def parse(config: dict) -> tuple[FunnelTest, object]:
    """Validate a resolved configuration into the test description and its materials."""
    test = parse_sections(FunnelTest, config)
    mats = material_set(config)
    check_materials(mats, **{"funnel.material": test.funnel.material,
                             "plate.material": test.plate.material,
                             "particles.material": test.particles.material})
    if test.particles.count < 1:
        raise ValueError(f"particles.count = {test.particles.count} must be an integer >= 1 (the "
                         "funnel has no container volume to choose it from)")
    return test, mats


def build(test: FunnelTest, mats, seed: int):
    """The simulation: funnel and plate walls, particles above the outlet."""
    from soil_dem.simulation import Simulation
    from soil_dem.walls import ConeFrustum, Disk
    f, p = test.funnel, test.plate
    dist = test.particles.distribution
    r_max = max(dist.radii_m)
    funnel_top_z = f.outlet_height_m + f.height_m
    spacing = 2.1 * r_max
    area = math.pi * max(f.top_diameter_m / 2 - 2 * r_max, r_max) ** 2
    column = 1.5 * test.particles.count * spacing**3 / area + 2 * spacing
    region = UnionRegion((
        ConeFrustumRegion((0.0, 0.0), f.outlet_height_m, f.height_m, f.outlet_diameter_m / 2,
                          f.top_diameter_m / 2),
        CylinderRegion((0.0, 0.0), funnel_top_z, column, f.top_diameter_m / 2)))
    packing = fill_region(region, dist, seed, count=test.particles.count)
    walls = [ConeFrustum(f.material, origin_m=(0, 0, f.outlet_height_m),
                         bottom_radius_m=f.outlet_diameter_m / 2, top_radius_m=f.top_diameter_m / 2,
                         height_m=f.height_m, name="funnel"),
             Disk(p.material, origin_m=(0, 0, 0), radius_m=p.diameter_m / 2, name="plate")]
    half = max(p.diameter_m, f.top_diameter_m) / 2 + 0.01
    top = float(packing.positions_m[:, 2].max()) + 0.01
    sim = Simulation(mats, positions_m=packing.positions_m, radii_m=packing.radii_m,
                     material=test.particles.material, walls=walls, settings=test.simulation,
                     domain_min_m=(-half, -half, -4 * r_max), domain_max_m=(half, half, top))
    return sim


def run_funnel(config: dict, out_dir: str | Path | None = None, record: str | Path | None = None,
               progress: bool = True) -> dict:
    """Run one funnel test; write result.json, profile.csv and heap.png to ``out_dir``."""
    test, mats = parse(config)
    seed = int(config.get("seed", 1))
    wall_start = time.perf_counter()
    sim = build(test, mats, seed)
    run = test.run
    dt = test.simulation.time_step_s
    every = max(1, int(round(run.check_interval_s / dt)))
    settle = SettleMonitor(run.settle_speed_m_s, run.settle_hold_s)
    bar = Progress(run.max_time_s, f"funnel ({config.get('fidelity', '?')}, seed {seed})", progress)
    recorder = _FunnelRecording(record, sim, run.frame_interval_s) if record else None
    outlet_z = test.funnel.outlet_height_m
    state = {"ended_by": "max_time"}

    def observe(s) -> bool:
        done = settle.update(s)
        x = s.positions()[s.active()]
        in_funnel = int(np.sum(x[:, 2] > outlet_z))
        bar.show(s.time_s, f"moving {settle.moving:6d}/{s.n}  in funnel {in_funnel:6d}")
        if recorder:
            recorder.frame(s, settle)
        if done:  # a few grains stuck on the funnel wall are no clog
            state["ended_by"] = "clogged" if in_funnel > max(10, CLOG_FRACTION * s.n) else "settled"
        return done

    try:
        sim.run(duration_s=run.max_time_s, callback=observe, every=every)
    finally:
        bar.done()
    x_all, r_all = sim.positions(), sim.radii()
    act = sim.active()
    below = act & (x_all[:, 2] < outlet_z)
    m = test.measurement
    measurement = measure_heap(x_all[below], r_all[below], plate_centre_xy=(0.0, 0.0),
                               plate_radius_m=test.plate.diameter_m / 2, plate_top_z_m=0.0,
                               n_sectors=m.n_sectors, lower_fraction=m.lower_fraction,
                               upper_fraction=m.upper_fraction)
    wall_s = time.perf_counter() - wall_start
    md = measurement.to_dict()
    status, message, angle = md["status"], md["message"], md["angle_of_repose_deg"]
    if state["ended_by"] == "clogged":
        # what little fell is no angle of repose of the soil: report the clog, not an angle
        status, angle = "clogged", None
        message = (f"funnel clogged: {int(np.sum(act & ~below))} of {sim.n} particles stayed in "
                   f"the funnel; the {int(below.sum())} that fell read as: {md['message']}")
    result = {
        "angle_of_repose_deg": angle,
        "angles_deg": md["angles_deg"],
        "reading_labels": md["reading_labels"],
        "angle_sd_deg": md["angle_sd_deg"] if angle is not None else None,
        "status": status,
        "message": message,
        "particles": sim.n,
        "particles_lost": int(md["particles_lost"] + int((~act).sum())),
        "particles_in_funnel": int(np.sum(act & ~below)),
        "simulated_s": sim.time_s,
        "wall_s": wall_s,
        "ended_by": state["ended_by"],
        "seed": seed,
        "fidelity": config.get("fidelity"),
        "fidelity_note": FIDELITY_NOTE,
        "kinetic_energy_j": settle.kinetic_energy_j,
        "rayleigh_time_step_s": sim.rayleigh_time_step_s,
        "engine": sim.stats(),
        "measurement": md,
        "config": copy.deepcopy(config),
    }
    if recorder:
        recorder.finish(sim, measurement)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_profile_csv(measurement, out / "profile.csv")
        plot_heap(measurement, out / "heap.png", title=_title(result))
        atomic_write_json(out / "result.json", result)
    return result


def _title(result: dict) -> str:
    angle = result["angle_of_repose_deg"]
    text = f"{angle:.1f} deg" if angle is not None else result["status"]
    return f"funnel test ({result['fidelity']}, seed {result['seed']}): {text}, {result['ended_by']}"


class _FunnelRecording(PourRecording):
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
