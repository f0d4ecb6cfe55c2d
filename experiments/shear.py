"""Virtual direct-shear test (``soil-dem shear``) in a split cylindrical box.

Box (walls, z up, the shear plane at mid-height H/2):
- lower ring (cylinder, 0 .. H/2 - g/2), bottom plate (disk) and a flat flange (annulus) on the
  lower ring's top edge: the *lower box*, displaced along +x during shearing;
- upper ring (cylinder, H/2 + g/2 .. above the poured column) with its flange: fixed;
- top platen (disk) under a servo along +z: it moves so that the particles push on it with
  sigma x A (``Servo``: speed = gain x (pushed - target)).
The gap g between the rings is narrower than the smallest particle; the flanges (as on the real
rings) cover the gap that opens on either side as the lower box moves.

Procedure: the specimen is poured once (jittered lattice, seeded random initial velocities,
settled under gravity with the platen parked above it), seated under ``seating_fraction`` x the
lowest stress (fast approach checked every few steps, then the servo) and checkpointed.  Each
vertical stress restarts from that checkpoint (identical specimens, as cut by one ring; they can
run in parallel processes), servo-consolidates until the mean platen stress over the last window
is within ``consolidation.tolerance`` of the target, then the lower box moves at constant speed
to ``shear.max_displacement_m``.  The particle count makes the specimen H high at the largest
stress (taller at the lower ones: soft particles compress a lot); the shear plane stays at the
ring gap.  An outer integral loop corrects the servo's setpoint so that the platen keeps the
stress while the specimen contracts or dilates.

Measurements (stresses on the nominal area A = pi D^2 / 4, as in the lab):
- shear stress = x-force on the fixed parts (upper ring, its flange, platen) / A; the force on
  the lower box (``shear_stress_lower_kpa``) is reported as a cross-check;
- normal stress = z-force on the platen / A (the servo's measured value, averaged from the start
  of shearing to the peak); the shear-plane normal stress (platen + ring friction + weight of the
  upper half) is reported too;
- peak = maximum of the curve binned in ``shear.bin_width_m`` steps;
- Mohr-Coulomb c, phi by ``soil_dem.experiments.lab.formulas.fit_mohr_coulomb`` on (normal, peak), beside
  the lab points (the paper's Table 1, ``lab.table_csv``).

Checks, reported and warned about: box diameter and height against the largest particle
(ASTM D3080: D >= 10 d_max, H >= 6 d_max); the contact overlap at the target stress, estimated
(Hertz / JKR at the mean contact force of a phi = 0.6, Z = 6 packing) before the run and measured
after consolidation (safe: mean overlap <= 1 % of the smaller radius); the quasi-static inertial
number I = gamma_dot d sqrt(rho_p / sigma), gamma_dot = v / h with h = min(H, 10 d) and d the
mass-mean diameter: a run above ``shear.max_inertial_number`` (1e-3) is refused unless
``shear.allow_dynamic`` (then warned).  The default shear speed gives
``shear.target_inertial_number`` at each stress.

The servo gain is gain = 1 / (K tau): K = E_s A / H from a Hertz (JKR) estimate of the specimen's
constrained modulus E_s = phi Z k_n / (pi d) at the largest stress, tau the servo time constant
(default 4 x the time an elastic wave needs to cross the specimen).  The platen acts on the
specimen as a dashpot of 1 / gain: this is half the critical damping of the specimen's first
mode, a fast approach without overshoot, and far below the step-stability limit
gain x (platen contact stiffness) x dt < 2.
"""
from __future__ import annotations

import copy
import csv
import io
import math
import multiprocessing
import os
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.contact.jkr import jkr_overlap_of_force
from soil_dem.io_utils import atomic_write_json, atomic_write_text
from soil_dem.materials import MaterialSet, effective_youngs_modulus
from soil_dem.settings import BondSpec, SimulationSpec
from soil_dem.walls import Cylinder, Disk, Servo

from .common import (
    BondTracker,
    Progress,
    check_materials,
    check_number,
    engine_info,
    experiment_config,
    parse_sections,
)
from .plotting import figure, save_png
from .specimen import (
    InsertionSpec,
    ParticleSpec,
    PourRecording,
    SettleSpec,
    fill_cylinder,
    fit_time_step,
    random_velocities,
    settle,
)
from .virtual_test import VirtualTest, register

DATA_DIR = Path(__file__).parent / "data"
LAB_TABLE = DATA_DIR / "paper_table1_direct_shear.csv"

# wall order in the simulation
LOWER_RING, BOTTOM, LOWER_FLANGE, UPPER_RING, UPPER_FLANGE, PLATEN = range(6)
LOWER_BOX = (LOWER_RING, BOTTOM, LOWER_FLANGE)
#: time step (x Rayleigh) used when the configured one is refused: loaded contacts with the
#: rigid walls oscillate from step to step near the engine's 0.5 x Rayleigh limit
AUTO_RAYLEIGH_FRACTION = 0.2
#: default servo time constant / elastic wave crossing time: the platen acts on the specimen as
#: a dashpot of 1 / gain; 4 x the crossing time is half the critical damping of the specimen's
#: first mode (omega = 1 / crossing time), fast yet without overshoot
SERVO_WAVE_FACTOR = 4.0
APPROACH_CHECK_STEPS = 3
FIXED_PARTS = (UPPER_RING, UPPER_FLANGE, PLATEN)


def _odd_steps(value, key: str) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1 and value % 2):
        raise ValueError(f"{key} = {value!r} must be an odd integer >= 1 (wall forces can "
                         "alternate from one step to the next; even sampling would alias it)")


@dataclass(frozen=True)
class BoxSpec:
    diameter_m: float = 0.0618  # ZJ strain-controlled apparatus: 61.8 mm x 20 mm
    height_m: float = 0.020
    ring_gap_m: float = 0.001  # between the rings; < the smallest particle diameter
    flange_width_m: float = 0.01
    material: str = "steel"

    def __post_init__(self):
        for key in ("diameter_m", "height_m", "flange_width_m"):
            check_number(getattr(self, key), f"box.{key}")
        check_number(self.ring_gap_m, "box.ring_gap_m", low_open=False)
        if self.ring_gap_m >= self.height_m / 2:
            raise ValueError(f"box.ring_gap_m = {self.ring_gap_m} must be below half the box height")

    @property
    def radius_m(self) -> float:
        return self.diameter_m / 2

    @property
    def area_m2(self) -> float:
        return math.pi * self.radius_m**2


@dataclass(frozen=True)
class ShearSpecimenSpec:
    packing_fraction: float = 0.6  # expected after consolidation, sets the automatic count

    def __post_init__(self):
        check_number(self.packing_fraction, "specimen.packing_fraction", low=0.2, high=0.9)


@dataclass(frozen=True)
class ConsolidationSpec:
    stresses_kpa: tuple = (100.0, 200.0, 300.0, 400.0)
    servo_time_constant_s: float = 0.0  # 0: 4 x the elastic wave crossing time (see module)
    approach_speed_m_s: float = 0.5  # platen speed limit (the fast approach runs at it)
    servo_integral_factor: float = 50.0  # integral time of the setpoint correction / tau; 0: off
    seating_fraction: float = 0.5  # seating stress (shared specimen) / the lowest stress
    tolerance: float = 0.01  # mean platen stress within this fraction of the target
    max_time_s: float = 1.0
    check_interval_steps: int = 21  # odd: see shear.sample_interval_steps

    def __post_init__(self):
        if not isinstance(self.stresses_kpa, (tuple, list)) or len(self.stresses_kpa) == 0:
            raise ValueError("consolidation.stresses_kpa must be a non-empty list of stresses")
        for k, s in enumerate(self.stresses_kpa):
            check_number(s, f"consolidation.stresses_kpa[{k}]", high=1e5)
        check_number(self.servo_time_constant_s, "consolidation.servo_time_constant_s", low_open=False)
        check_number(self.approach_speed_m_s, "consolidation.approach_speed_m_s", high=10.0)
        check_number(self.servo_integral_factor, "consolidation.servo_integral_factor", low_open=False,
                high=1e4)
        check_number(self.seating_fraction, "consolidation.seating_fraction", high=0.5)
        if 0 < self.servo_integral_factor < 5:
            raise ValueError("consolidation.servo_integral_factor must be 0 (off) or >= 5 "
                             "(a faster integral makes the platen oscillate)")
        check_number(self.tolerance, "consolidation.tolerance", high=0.5)
        check_number(self.max_time_s, "consolidation.max_time_s")
        _odd_steps(self.check_interval_steps, "consolidation.check_interval_steps")


@dataclass(frozen=True)
class ShearSpec:
    velocity_m_s: float = 0.0  # 0: from target_inertial_number at each stress
    target_inertial_number: float = 5e-4
    max_inertial_number: float = 1e-3  # quasi-static limit
    allow_dynamic: bool = False  # run (with a warning) above the limit instead of refusing
    max_displacement_m: float = 0.006
    sample_interval_steps: int = 11  # odd, so that a step-to-step force alternation averages out
    bin_width_m: float = 1e-4
    frame_interval_s: float = 0.002  # recording

    def __post_init__(self):
        check_number(self.velocity_m_s, "shear.velocity_m_s", low_open=False, high=10.0)
        check_number(self.target_inertial_number, "shear.target_inertial_number", high=1.0)
        check_number(self.max_inertial_number, "shear.max_inertial_number", high=1.0)
        if not isinstance(self.allow_dynamic, bool):
            raise ValueError(f"shear.allow_dynamic = {self.allow_dynamic!r} must be true or false")
        if self.target_inertial_number > self.max_inertial_number and not self.allow_dynamic:
            raise ValueError(f"shear.target_inertial_number = {self.target_inertial_number} is above "
                             f"shear.max_inertial_number = {self.max_inertial_number} (not "
                             "quasi-static); lower it or set shear.allow_dynamic = true")
        check_number(self.max_displacement_m, "shear.max_displacement_m", high=0.1)
        check_number(self.bin_width_m, "shear.bin_width_m")
        check_number(self.frame_interval_s, "shear.frame_interval_s")
        _odd_steps(self.sample_interval_steps, "shear.sample_interval_steps")
        if self.bin_width_m > self.max_displacement_m / 4:
            raise ValueError("shear.bin_width_m must be at most a quarter of shear.max_displacement_m")


@dataclass(frozen=True)
class ChecksSpec:
    min_diameter_ratio: float = 10.0  # ASTM D3080: box width >= 10 d_max
    min_height_ratio: float = 6.0  # ASTM D3080: specimen thickness >= 6 d_max
    max_mean_overlap_ratio: float = 0.01  # mean contact overlap / smaller radius
    max_overlap_ratio: float = 0.05  # largest overlap / smaller radius

    def __post_init__(self):
        for key in ("min_diameter_ratio", "min_height_ratio", "max_mean_overlap_ratio",
                    "max_overlap_ratio"):
            check_number(getattr(self, key), f"checks.{key}")


@dataclass(frozen=True)
class LabSpec:
    table_csv: str = ""  # "" : the shipped copy of the paper's Table 1; "none": no lab points

    def __post_init__(self):
        if not isinstance(self.table_csv, str):
            raise ValueError("lab.table_csv must be a path (text)")


BOND_STAGES = ("seated", "consolidated")


@dataclass(frozen=True)
class ShearBondSpec(BondSpec):
    """A bonded specimen (the compacted layer): bonds form once the poured specimen is seated
    (``form_at = "seated"``: one bonded specimen for every stress, as a cut sample) or after
    consolidation at each stress (``"consolidated"``)."""

    enabled: bool = False
    form_at: str = "seated"

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.enabled, bool):
            raise ValueError(f"bonds.enabled = {self.enabled!r} must be true or false")
        if self.form_at not in BOND_STAGES:
            raise ValueError(f"bonds.form_at = {self.form_at!r}: allowed {', '.join(BOND_STAGES)}")


def _default_shear_pour() -> SettleSpec:
    return SettleSpec(max_time_s=1.5, check_interval_s=0.01, settle_speed_m_s=0.05,
                      settle_hold_s=0.05, frame_interval_s=0.005)


@dataclass(frozen=True)
class ShearSetup:
    """The whole declarative description of one direct-shear series."""

    box: BoxSpec = field(default_factory=BoxSpec)
    particles: ParticleSpec = field(default_factory=ParticleSpec)
    specimen: ShearSpecimenSpec = field(default_factory=ShearSpecimenSpec)
    pour: InsertionSpec = field(default_factory=InsertionSpec)
    fill: SettleSpec = field(default_factory=_default_shear_pour)
    consolidation: ConsolidationSpec = field(default_factory=ConsolidationSpec)
    shear: ShearSpec = field(default_factory=ShearSpec)
    checks: ChecksSpec = field(default_factory=ChecksSpec)
    lab: LabSpec = field(default_factory=LabSpec)
    bonds: ShearBondSpec = field(default_factory=ShearBondSpec)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)


FIDELITIES = {
    # a 40 mm x 16 mm box (~1.3k particles), 4 mm of shear
    "quick": {"box": {"diameter_m": 0.040, "height_m": 0.016, "flange_width_m": 0.006},
              "shear": {"max_displacement_m": 0.004}},
    # the ZJ box, 61.8 mm x 20 mm (~4k particles), 6 mm of shear
    "paper": {},
    "converged": {},  # the lab's own box, as "paper"
}

FIDELITY_NOTE = {
    "quick": "quick: a smaller box (40 mm x 16 mm instead of the ZJ 61.8 mm x 20 mm; fewer "
             "particles, box/particle ratios lower) and 4 mm of shear instead of 6 mm; same "
             "particles, contact physics and time step",
    "paper": "paper: the ZJ box (61.8 mm x 20 mm), 6 mm of shear",
    "converged": "converged: the paper fidelity (the ZJ box is the lab's own size)",
}


# ----------------------------------------------------------------------------- configuration

def default_config(fidelity: str = "quick", preset_name: str = "saline-soil",
                   overrides: list[str] | dict | None = None, seed: int = 1,
                   config_file: str | Path | None = None) -> dict:
    """The resolved configuration: test defaults, fidelity, preset materials, a TOML
    ``config_file`` (same keys as the resolved config), then ``overrides``."""
    return experiment_config(ShearSetup(), FIDELITIES, fidelity, preset_name, overrides, seed,
                             config_file)


def parse(config: dict) -> tuple[ShearSetup, MaterialSet]:
    """Validate a resolved configuration into the test description and its materials."""
    setup = parse_sections(ShearSetup, config)
    from soil_dem.config import material_set
    mats = material_set(config)
    check_materials(mats, **{"box.material": setup.box.material,
                             "particles.material": setup.particles.material})
    r_min, r_max = min(setup.particles.radii_m), max(setup.particles.radii_m)
    if setup.box.ring_gap_m >= 2 * r_min:
        raise ValueError(f"box.ring_gap_m = {setup.box.ring_gap_m} must be smaller than the "
                         f"smallest particle diameter {2 * r_min:g} m (particles would escape)")
    if setup.box.diameter_m < 6 * r_max or setup.box.height_m < 4 * r_max:
        raise ValueError(f"box.diameter_m = {setup.box.diameter_m} / box.height_m = "
                         f"{setup.box.height_m}: the box holds too few particles of radius {r_max} m")
    try:
        lab_points(setup)
    except (OSError, ValueError) as exc:
        raise ValueError(f"lab.table_csv = {setup.lab.table_csv!r}: {exc}") from None
    for k, sigma in enumerate(setup.consolidation.stresses_kpa):
        plan = shear_plan(setup, mats, float(sigma))
        if plan["inertial_number"] > setup.shear.max_inertial_number and not setup.shear.allow_dynamic:
            raise ValueError(
                f"shear.velocity_m_s = {plan['velocity_m_s']:.4g} m/s gives the inertial number "
                f"I = {plan['inertial_number']:.3g} at {sigma:g} kPa "
                f"(consolidation.stresses_kpa[{k}]), above shear.max_inertial_number = "
                f"{setup.shear.max_inertial_number:g}: not quasi-static. Lower the speed (0 = "
                "automatic) or set shear.allow_dynamic = true")
    return setup, mats


# ----------------------------------------------------------------------------- estimates

def mean_diameter_m(setup: ShearSetup) -> float:
    """Mass-mean particle diameter (the 1.5 mm grains of the saline soil: 2.98 mm)."""
    p = setup.particles
    return 2.0 * float(np.dot(p.radii_m, p.mass_fractions))


def shear_band_m(setup: ShearSetup) -> float:
    return min(setup.box.height_m, 10.0 * mean_diameter_m(setup))


def inertial_number(velocity_m_s: float, sigma_pa: float, setup: ShearSetup, density: float) -> float:
    """I = gamma_dot d sqrt(rho_p / sigma) with gamma_dot = v / h (see module)."""
    if sigma_pa <= 0:
        return math.inf
    return velocity_m_s / shear_band_m(setup) * mean_diameter_m(setup) * math.sqrt(density / sigma_pa)


def shear_plan(setup: ShearSetup, mats: MaterialSet, sigma_kpa: float) -> dict:
    """Shear speed and its inertial number at ``sigma_kpa``."""
    density = mats.materials[setup.particles.material].density_kg_m3
    sigma = sigma_kpa * 1e3
    v = setup.shear.velocity_m_s
    if v <= 0:
        v = (setup.shear.target_inertial_number * shear_band_m(setup) / mean_diameter_m(setup)
             * math.sqrt(sigma / density))
    return {"velocity_m_s": v, "inertial_number": inertial_number(v, sigma, setup, density),
            "shear_band_m": shear_band_m(setup), "velocity_source":
                "shear.velocity_m_s" if setup.shear.velocity_m_s > 0 else "shear.target_inertial_number"}


jkr_overlap = jkr_overlap_of_force  # overlap carrying a force: the engine's host-side JKR law


def contact_estimate(setup: ShearSetup, mats: MaterialSet, sigma_pa: float, phi: float = 0.6,
                     coordination: float = 6.0) -> dict:
    """Mean contact force, overlap, contact stiffness and the specimen's constrained modulus at
    a vertical stress, for two particles of the mass-mean size (see module)."""
    name = setup.particles.material
    mat = mats.materials[name]
    inter = mats.interaction(name, name)
    e_eff = effective_youngs_modulus(mat, mat)
    d = mean_diameter_m(setup)
    r_eff = d / 4.0
    force = math.pi * d**2 * sigma_pa / (phi * coordination)
    overlap = jkr_overlap(force, r_eff, e_eff, inter.surface_energy_j_m2)
    k_n = 2.0 * e_eff * math.sqrt(r_eff * max(overlap, 1e-12))
    modulus = phi * coordination * k_n / (math.pi * d)
    wave_s = setup.box.height_m / math.sqrt(modulus / (phi * mat.density_kg_m3))
    return {"contact_force_n": force, "overlap_m": overlap, "overlap_ratio": overlap / (d / 2),
            "contact_stiffness_n_m": k_n, "constrained_modulus_pa": modulus,
            "wave_crossing_s": wave_s}


def servo_setup(setup: ShearSetup, mats: MaterialSet, dt: float) -> dict:
    """Servo gain and time constant (at the largest stress, see module)."""
    sigma_max = max(setup.consolidation.stresses_kpa) * 1e3
    est = contact_estimate(setup, mats, sigma_max)
    stiffness = est["constrained_modulus_pa"] * setup.box.area_m2 / setup.box.height_m
    tau = setup.consolidation.servo_time_constant_s or max(SERVO_WAVE_FACTOR * est["wave_crossing_s"], 20 * dt)
    return {"gain_m_s_per_n": 1.0 / (stiffness * tau), "time_constant_s": tau,
            "stiffness_estimate_n_m": stiffness}


def overlap_stats(x: np.ndarray, r: np.ndarray) -> dict:
    """Particle-particle overlaps as a fraction of the smaller radius."""
    from scipy.spatial import cKDTree
    pairs = cKDTree(x).query_pairs(2 * float(r.max()), output_type="ndarray")
    if len(pairs) == 0:
        return {"contacts": 0, "mean": 0.0, "p95": 0.0, "max": 0.0}
    dist = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    ratio = (r[pairs[:, 0]] + r[pairs[:, 1]] - dist) / np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])
    ratio = ratio[ratio > 0]
    if ratio.size == 0:
        return {"contacts": 0, "mean": 0.0, "p95": 0.0, "max": 0.0}
    return {"contacts": int(ratio.size), "mean": float(ratio.mean()),
            "p95": float(np.percentile(ratio, 95)), "max": float(ratio.max())}


def preflight(setup: ShearSetup, mats: MaterialSet) -> dict:
    """Box/particle ratios and the estimated overlaps, with warnings, before anything runs."""
    d_max = 2 * max(setup.particles.radii_m)
    c = setup.checks
    warnings = []
    ratios = {"diameter_to_largest_particle": setup.box.diameter_m / d_max,
              "height_to_largest_particle": setup.box.height_m / d_max,
              "diameter_to_mean_particle": setup.box.diameter_m / mean_diameter_m(setup)}
    if ratios["diameter_to_largest_particle"] < c.min_diameter_ratio:
        warnings.append(f"box diameter / largest particle diameter = "
                        f"{ratios['diameter_to_largest_particle']:.1f} < {c.min_diameter_ratio:g} "
                        "(ASTM D3080 minimum): size effects likely")
    if ratios["height_to_largest_particle"] < c.min_height_ratio:
        warnings.append(f"box height / largest particle diameter = "
                        f"{ratios['height_to_largest_particle']:.1f} < {c.min_height_ratio:g} "
                        "(ASTM D3080 minimum): the shear zone is only a few grains thick")
    estimates = {}
    for sigma in setup.consolidation.stresses_kpa:
        est = contact_estimate(setup, mats, float(sigma) * 1e3)
        estimates[f"{float(sigma):g}"] = est
        if est["overlap_ratio"] > c.max_mean_overlap_ratio:
            warnings.append(
                f"at {float(sigma):g} kPa the estimated contact overlap is "
                f"{100 * est['overlap_ratio']:.1f} % of a radius (safe <= "
                f"{100 * c.max_mean_overlap_ratio:g} %): particles too soft for this stress "
                f"(shear modulus {mats.materials[setup.particles.material].shear_modulus:.3g} Pa)")
    return {"ratios": ratios, "overlap_estimates": estimates, "warnings": warnings}


# ----------------------------------------------------------------------------- building

def specimen_count(setup: ShearSetup, mats: MaterialSet) -> int:
    """Particles for a specimen of height H at the largest stress (taller at lower ones): the
    consolidated packing fraction, raised by the estimated 1-D overlap strain."""
    sigma_max = max(setup.consolidation.stresses_kpa) * 1e3
    est = contact_estimate(setup, mats, sigma_max)
    strain = min(0.4, est["overlap_m"] / mean_diameter_m(setup))
    phi = setup.specimen.packing_fraction / (1.0 - strain)
    return setup.particles.count_for_volume(setup.box.area_m2 * setup.box.height_m, phi)


def build(setup: ShearSetup, mats: MaterialSet, seed: int):
    """The box, its particles on a lattice and the parked platen; returns (sim, info)."""
    from soil_dem.simulation import Simulation
    b, p = setup.box, setup.particles
    dist = p.distribution
    r_min, r_max = min(dist.radii_m), max(dist.radii_m)
    R, H, g = b.radius_m, b.height_m, b.ring_gap_m
    count = specimen_count(setup, mats)
    packing, column_top = fill_cylinder(R, 0.0, count, dist, seed, setup.pour.spacing_factor)
    settings, note = fit_time_step(setup.simulation, mats, p.material, r_min,
                                   fraction=AUTO_RAYLEIGH_FRACTION)
    servo = servo_setup(setup, mats, settings.time_step_s)
    z_low, z_up = H / 2 - g / 2, H / 2 + g / 2
    platen_z = max(float((packing.positions_m[:, 2] + packing.radii_m).max()), H) + 0.5 * r_max
    top = platen_z + 2 * r_max
    flange_in = R + 0.25 * r_min
    walls = [
        Cylinder(b.material, origin_m=(0, 0, 0), radius_m=R, height_m=z_low, name="lower_ring"),
        Disk(b.material, origin_m=(0, 0, 0), radius_m=R, name="bottom"),
        Disk(b.material, inner_radius_m=flange_in, origin_m=(0, 0, z_low), radius_m=R + b.flange_width_m,
                 name="lower_flange"),
        Cylinder(b.material, origin_m=(0, 0, z_up), radius_m=R, height_m=top - z_up,
                 name="upper_ring"),
        Disk(b.material, inner_radius_m=flange_in, origin_m=(0, 0, z_up), radius_m=R + b.flange_width_m,
                 name="upper_flange"),
        Disk(b.material, origin_m=(0, 0, platen_z), radius_m=R - 0.2 * r_min, name="platen",
             servo=Servo(axis=(0.0, 0.0, 1.0), target_force_n=0.0,
                         gain_m_s_per_n=servo["gain_m_s_per_n"],
                         max_speed_m_s=setup.consolidation.approach_speed_m_s)),
    ]
    reach = R + b.flange_width_m + setup.shear.max_displacement_m + 4 * r_max
    sim = Simulation(mats, positions_m=packing.positions_m, radii_m=packing.radii_m,
                     material=p.material, walls=walls, settings=settings,
                     velocities_m_s=random_velocities(count, setup.pour.initial_speed_m_s, seed),
                     domain_min_m=(-reach, -reach, -4 * r_max), domain_max_m=(reach, reach, top + 4 * r_max))
    return sim, {"time_step_note": note, "servo": servo, "particles": count}


def fill(setup: ShearSetup, mats: MaterialSet, seed: int, progress: bool = True, record=None):
    """Pour and settle the specimen under gravity (platen parked), then seat it under the
    seating stress; returns (sim, info).  ``record``: a rerun recording of the pour."""
    sim, info = build(setup, mats, seed)
    recorder = PourRecording(record, sim, setup.fill.frame_interval_s) if record else None
    bar = Progress(math.inf, f"shear box seating ({sim.n} particles)", progress)
    try:
        settled = settle(sim, setup.fill, label=f"shear box fill ({sim.n} particles)", progress=progress,
                         recorder=recorder).settled(sim)
        seat_kpa = setup.consolidation.seating_fraction * min(setup.consolidation.stresses_kpa)

        def on_check(s, phase, stress):
            bar.show(s.time_s, f"seating {phase:8s} {stress / 1e3:7.2f} kPa")
            if recorder:
                recorder.frame(s, None)

        seat, _ = consolidate(sim, setup, seat_kpa, info["servo"], approach=True, on_check=on_check)
        if setup.bonds.enabled and setup.bonds.form_at == "seated":
            info["bonds_formed"] = form_specimen_bonds(sim, setup)
    except BaseException:
        if recorder:
            recorder.rec.close(success=False)
        raise
    finally:
        bar.done()
    if recorder:
        recorder.next_t = -1.0
        recorder.frame(sim, None)
        recorder.rec.close()
    info.update({"fill_simulated_s": sim.time_s, "fill_settled": settled,
                 "seating_stress_kpa": seat_kpa, "seating": seat})
    return sim, info


# ----------------------------------------------------------------------------- one stress

class PlatenController:
    """Outer integral loop on the engine's servo.  The servo (speed = gain x (pushed - target))
    lags by v / gain while the specimen contracts or dilates at speed v; the setpoint it gets is
    the target plus the integral of the force error over ``integral_time_s`` (0: the plain
    servo).  Anti-windup: it integrates only while the error is within 20 % of the target (not
    during the compaction from the seated state) and stays within +-30 % of the target."""

    def __init__(self, sim, target_n: float, integral_time_s: float):
        self.target, self.integral_time = target_n, integral_time_s
        self.integral = 0.0
        self.last_t = sim.time_s
        sim.set_servo_target(PLATEN, target_n)

    def update(self, sim, force_n: float) -> None:
        step = sim.time_s - self.last_t
        self.last_t = sim.time_s
        if self.integral_time > 0 and abs(self.target - force_n) < 0.2 * self.target:
            limit = 0.3 * self.target
            self.integral = min(limit, max(-limit, self.integral + (self.target - force_n)
                                           * step / self.integral_time))
            sim.set_servo_target(PLATEN, self.target + self.integral)


def consolidate(sim, setup: ShearSetup, sigma_kpa: float, servo: dict, on_check=None,
                approach: bool = False):
    """Servo consolidation to ``sigma_kpa`` (with ``approach``: first a fast approach of the
    parked platen, checked every few steps, until it carries half the load): done when, after
    at least max(6 tau, integral time), the mean platen stress over the last window is within
    the tolerance.  Returns the verdict and the platen controller (kept for the shear)."""
    c = setup.consolidation
    area = setup.box.area_m2
    target = sigma_kpa * 1e3 * area
    gain, tau = servo["gain_m_s_per_n"], servo["time_constant_s"]
    integral_time = c.servo_integral_factor * tau
    dt = sim.settings.time_step_s
    state = {"phase": "approach", "since": None, "converged": False, "control": None}
    if approach:
        sim.set_servo_target(PLATEN, max(target, 2.0 * c.approach_speed_m_s / gain))
    else:
        state["control"] = PlatenController(sim, target, integral_time)
        state["phase"], state["since"] = "servo", sim.time_s
    t_hist, f_hist = [], []
    window = max(2.0 * tau, 20 * c.check_interval_steps * dt)
    hold = max(6.0 * tau, integral_time)
    t0 = sim.time_s

    def check(s) -> bool:
        force = float(s.wall_forces()[PLATEN, 2])
        if on_check:
            on_check(s, state["phase"], force / area)
        if state["phase"] == "approach":
            if force >= 0.5 * target:
                state["control"] = PlatenController(s, target, integral_time)
                state["phase"], state["since"] = "servo", s.time_s
            return False
        state["control"].update(s, force)
        t_hist.append(s.time_s)
        f_hist.append(force)
        if s.time_s - state["since"] < hold:
            return False
        t = np.asarray(t_hist)
        recent = np.asarray(f_hist)[t >= s.time_s - window]
        if abs(recent.mean() / target - 1.0) <= c.tolerance:
            state["converged"] = True
            return True
        return False

    end = sim.time_s + c.max_time_s
    if state["phase"] == "approach":  # fine checks: the load must not overshoot much
        sim.run(duration_s=c.max_time_s, callback=lambda s: check(s) or state["phase"] != "approach",
                every=APPROACH_CHECK_STEPS)
    if state["phase"] == "servo" and not state["converged"] and end - sim.time_s > 0:
        sim.run(duration_s=end - sim.time_s, callback=check, every=c.check_interval_steps)
    if state["control"] is None:
        state["control"] = PlatenController(sim, target, integral_time)
    t = np.asarray(t_hist)
    f = np.asarray(f_hist)
    recent = f[t >= sim.time_s - window] if len(t) else np.zeros(1)
    mean = float(recent.mean()) / area if len(t) else 0.0
    return {"converged": state["converged"], "reached_servo": state["phase"] == "servo",
            "time_s": sim.time_s - t0, "window_s": window, "integral_time_s": integral_time,
            "steady_normal_stress_kpa": mean / 1e3,
            "steady_normal_stress_sd_kpa": float(recent.std()) / area / 1e3 if len(t) else 0.0,
            "steady_stress_error": mean / (sigma_kpa * 1e3) - 1.0,
            "platen_z_m": float(sim.wall_state()[PLATEN, 2])}, state["control"]


def step_alternation(sim, reference_force_n: float, steps: int = 64) -> dict:
    """Step-to-step (period-2) alternation of the wall forces over ``steps`` steps: the largest
    |mean over even steps - mean over odd steps| of a wall's force, and its ratio to
    ``reference_force_n``.  A stable integration gives ~0; a time step too large for the
    loaded wall contacts gives a persistent alternation."""
    rows = []

    def grab(s) -> bool:
        rows.append(s.wall_forces()[:, :3].copy())
        return False

    sim.run(steps=steps, callback=grab, every=1)
    f = np.asarray(rows)
    half = len(f) // 2
    diff = np.linalg.norm(f[0:2 * half:2].mean(axis=0) - f[1:2 * half:2].mean(axis=0), axis=1)
    k = int(np.argmax(diff))
    return {"max_force_n": float(diff[k]), "wall": sim.walls[k].name,
            "ratio": float(diff[k] / reference_force_n) if reference_force_n > 0 else math.inf}


def shear_phase(sim, setup: ShearSetup, velocity: float, control: PlatenController | None = None,
                on_sample=None) -> dict:
    """Move the lower box at ``velocity`` to the maximum displacement; sample the wall forces."""
    s = setup.shear
    for k in LOWER_BOX:
        sim.set_wall_motion(k, velocity_m_s=(velocity, 0.0, 0.0))
    x0 = float(sim.wall_state()[BOTTOM, 0])
    z0 = float(sim.wall_state()[PLATEN, 2])
    rows = []

    def sample(sm) -> bool:
        forces = sm.wall_forces()
        walls = sm.wall_state()
        disp = float(walls[BOTTOM, 0]) - x0
        rows.append((sm.time_s, disp, float(forces[list(FIXED_PARTS), 0].sum()),
                     -float(forces[list(LOWER_BOX), 0].sum()), float(forces[PLATEN, 2]),
                     float(forces[UPPER_RING, 2]), float(walls[PLATEN, 2]) - z0))
        if control is not None:
            control.update(sm, float(forces[PLATEN, 2]))
        if on_sample:
            on_sample(sm, disp)
        return disp >= s.max_displacement_m

    duration = 1.5 * s.max_displacement_m / velocity
    sim.run(duration_s=duration, callback=sample, every=s.sample_interval_steps)
    for k in LOWER_BOX:
        sim.set_wall_motion(k, velocity_m_s=(0.0, 0.0, 0.0))
    cols = ("t_s", "displacement_m", "shear_force_n", "shear_force_lower_n", "normal_force_n",
            "upper_ring_z_force_n", "platen_rise_m")
    return {k: np.array([r[i] for r in rows]) for i, k in enumerate(cols)}


def reduce_curve(samples: dict, setup: ShearSetup) -> dict:
    """Bin the samples by displacement; the peak and the normal stress up to it."""
    area = setup.box.area_m2
    width = setup.shear.bin_width_m
    disp = samples["displacement_m"]
    edges = np.arange(0.0, disp.max() + width, width)
    idx = np.clip(np.digitize(disp, edges) - 1, 0, len(edges) - 2)
    rows = []
    for k in range(len(edges) - 1):
        sel = idx == k
        if not sel.any():
            continue
        rows.append({
            "displacement_mm": float(disp[sel].mean() * 1e3),
            "shear_stress_kpa": float(samples["shear_force_n"][sel].mean() / area / 1e3),
            "shear_stress_lower_kpa": float(samples["shear_force_lower_n"][sel].mean() / area / 1e3),
            "normal_stress_kpa": float(samples["normal_force_n"][sel].mean() / area / 1e3),
            "platen_rise_mm": float(samples["platen_rise_m"][sel].mean() * 1e3),
            "samples": int(sel.sum())})
    tau = np.array([r["shear_stress_kpa"] for r in rows])
    i_peak = int(np.argmax(tau))
    peak_disp = rows[i_peak]["displacement_mm"]
    upto = disp * 1e3 <= peak_disp + 0.5 * width * 1e3
    sigma = samples["normal_force_n"][upto] / area / 1e3
    last = tau[-max(1, len(tau) // 10):].mean()
    return {
        "curve": rows,
        "peak_shear_kpa": float(tau[i_peak]),
        "peak_shear_lower_kpa": float(rows[i_peak]["shear_stress_lower_kpa"]),
        "peak_displacement_mm": peak_disp,
        "clear_peak": bool(peak_disp < 0.9 * disp.max() * 1e3 and last < 0.98 * tau[i_peak]),
        "final_shear_kpa": float(last),
        "normal_stress_kpa": float(sigma.mean()),
        "normal_stress_sd_kpa": float(sigma.std()),
        "dilation_at_peak_mm": float(rows[i_peak]["platen_rise_mm"]),
    }


def run_one_stress(config: dict, checkpoint: str, sigma_kpa: float, out_dir: str | None = None,
                   record: str | None = None, progress: bool = False) -> dict:
    """Consolidate and shear the checkpointed specimen at ``sigma_kpa`` (runs in a worker)."""
    from soil_dem.simulation import Simulation
    setup, mats = parse(config)
    wall_start = time.perf_counter()
    sim = Simulation.restart(checkpoint)
    servo = servo_setup(setup, mats, sim.settings.time_step_s)  # as built into the platen
    plan = shear_plan(setup, mats, sigma_kpa)
    rec = _ShearRecording(record, sim, setup.shear.frame_interval_s) if record else None
    total = setup.consolidation.max_time_s + 1.5 * setup.shear.max_displacement_m / plan["velocity_m_s"]
    bar = Progress(total, f"shear {sigma_kpa:g} kPa", progress)
    t_start = sim.time_s

    def on_check(s, phase, stress):
        bar.show(s.time_s - t_start, f"{phase:8s} platen stress {stress / 1e3:8.1f} kPa")
        if rec:
            rec.frame(s)

    def on_sample(s, disp):
        bar.show(s.time_s - t_start, f"shear {disp * 1e3:6.3f} mm")
        if tracker is not None:
            tracker.update(s, disp)
        if rec:
            rec.frame(s)

    try:
        cons, control = consolidate(sim, setup, sigma_kpa, servo, on_check, approach=False)
        if setup.bonds.enabled and setup.bonds.form_at == "consolidated":
            form_specimen_bonds(sim, setup)
        tracker = BondTracker(sim) if setup.bonds.enabled else None
        alternation = step_alternation(sim, sigma_kpa * 1e3 * setup.box.area_m2)
        act = sim.active()
        x, r = sim.positions()[act], sim.radii()[act]
        overlaps = overlap_stats(x, r)
        height = cons["platen_z_m"]
        upper_weight = float((sim.masses()[act] * (x[:, 2] > setup.box.height_m / 2)).sum()
                             * abs(sim.settings.gravity_m_s2[2]))
        samples = shear_phase(sim, setup, plan["velocity_m_s"], control, on_sample)
    except BaseException:
        if rec:
            rec.close(success=False)
        raise
    finally:
        bar.done()
    if rec:
        rec.close()
    curve = reduce_curve(samples, setup)
    if tracker is not None:  # bonds broken in shearing up to each bin's end
        half_bin_mm = setup.shear.bin_width_m * 1e3 / 2
        for row in curve["curve"]:
            row["bonds_broken"] = int(np.sum(tracker.broken_at * 1e3 <= row["displacement_mm"] + half_bin_mm))
    density = mats.materials[setup.particles.material].density_kg_m3
    area = setup.box.area_m2
    plane = (samples["normal_force_n"] + samples["upper_ring_z_force_n"]) / area / 1e3 \
        + upper_weight / area / 1e3
    result = {
        "target_normal_stress_kpa": float(sigma_kpa),
        "normal_stress_kpa": curve["normal_stress_kpa"],
        "normal_stress_sd_kpa": curve["normal_stress_sd_kpa"],
        "shear_plane_normal_stress_kpa": float(plane.mean()),
        "peak_shear_kpa": curve["peak_shear_kpa"],
        "peak_shear_lower_kpa": curve["peak_shear_lower_kpa"],
        "peak_displacement_mm": curve["peak_displacement_mm"],
        "clear_peak": curve["clear_peak"],
        "final_shear_kpa": curve["final_shear_kpa"],
        "dilation_at_peak_mm": curve["dilation_at_peak_mm"],
        "velocity_m_s": plan["velocity_m_s"],
        "velocity_source": plan["velocity_source"],
        "inertial_number": inertial_number(plan["velocity_m_s"], curve["normal_stress_kpa"] * 1e3,
                                           setup, density),
        "consolidation": cons,
        "specimen_height_mm": height * 1e3,
        "overlap_ratio": overlaps,
        "step_alternation": alternation,
        "particles": sim.n,
        "particles_lost": int((~sim.active()).sum()),
        "simulated_s": sim.time_s - t_start,
        "wall_s": time.perf_counter() - wall_start,
        "curve": curve["curve"],
        "bonds": bond_summary(sim, tracker, setup) if tracker is not None else None,
        "recording": record,
    }
    if out_dir is not None:
        stem = Path(out_dir) / f"curve_{sigma_kpa:g}kpa"
        _write_curve_csv(curve["curve"], stem.with_suffix(".csv"))
        _plot_curve(result, stem.with_suffix(".png"))
        result["csv"], result["png"] = str(stem.with_suffix(".csv")), str(stem.with_suffix(".png"))
    return result


def form_specimen_bonds(sim, setup: ShearSetup) -> int:
    """Bond the specimen's touching grains (``[bonds]``); returns the number of bonds."""
    return sim.form_bonds(**setup.bonds.form_kwargs(sim.radii()), materials=(setup.particles.material,))


def bond_summary(sim, tracker: BondTracker, setup: ShearSetup) -> dict:
    """Bonds broken before / during shearing (``broken_tension`` / ``broken_shear``: all
    broken bonds by mode, before and during) and how closely the breaks in shearing gather at
    the shear plane: ``localisation`` = (share of the bonds broken in shearing that lie within one
    largest grain diameter of the plane) / (share of all bonds there); 1 = no localisation."""
    b = sim.bonds()
    x = sim.positions()
    dist = np.abs(0.5 * (x[b["i"], 2] + x[b["j"], 2]) - setup.box.height_m / 2)
    band = 2.0 * max(setup.particles.radii_m)
    during = ~np.isnan(tracker.broken_at)
    near_all = float(np.mean(dist <= band)) if len(dist) else 0.0
    near_broken = float(np.mean(dist[during] <= band)) if during.any() else None
    return {
        "formed": int(len(b["state"])),
        "broken_before_shearing": int(tracker.broken_before.sum()),
        "broken_in_shearing": int(during.sum()),
        "broken_tension": int(np.sum(b["state"] == 1)),
        "broken_shear": int(np.sum(b["state"] == 2)),
        "median_distance_to_plane_broken_mm": float(np.median(dist[during]) * 1e3) if during.any() else None,
        "median_distance_to_plane_all_mm": float(np.median(dist) * 1e3) if len(dist) else None,
        "band_half_width_mm": band * 1e3,
        "localisation": near_broken / near_all if near_broken is not None and near_all > 0 else None,
    }


# ----------------------------------------------------------------------------- the series

def lab_points(setup: ShearSetup) -> dict | None:
    """The lab's peak strengths and Mohr-Coulomb fit (``soil_dem.experiments.lab``), or None."""
    if setup.lab.table_csv.lower() == "none":
        return None
    from .lab.tables import read_sheet, reduce_direct_shear
    path = Path(setup.lab.table_csv) if setup.lab.table_csv else LAB_TABLE
    reduced = reduce_direct_shear(read_sheet(path))
    return {"source": str(path), "points": reduced["points"], "mohr_coulomb": reduced["mohr_coulomb"]}


def mohr_coulomb(sigma, tau) -> dict | None:
    from .lab.formulas import fit_mohr_coulomb
    if len(set(np.round(sigma, 9))) < 2:
        return None
    return fit_mohr_coulomb(sigma, tau).as_dict()


def run_shear(config: dict, out_dir: str | Path | None = None, record: str | Path | None = None,
              progress: bool = True, workers: int = 1) -> dict:
    """Run the direct-shear series; write result.json, a curve CSV + PNG per stress,
    curves.png and mohr_coulomb.png to ``out_dir``.  ``record``: a rerun recording per stress
    (``<stem>_<stress>kpa.rrd``, the pour in ``<stem>_fill.rrd``).  ``workers`` > 1 runs the
    stresses in parallel processes (spawned: a calling script needs the usual
    ``if __name__ == "__main__":`` guard); the engine's serial mode makes them identical to
    in-process runs."""
    setup, mats = parse(config)
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers = {workers!r} must be an integer >= 1")
    seed = int(config.get("seed", 1))
    fidelity = config.get("fidelity", "?")
    wall_start = time.perf_counter()
    pre = preflight(setup, mats)
    warnings = list(pre["warnings"])
    lab = lab_points(setup)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    stresses = [float(s) for s in setup.consolidation.stresses_kpa]
    work = tempfile.mkdtemp(prefix="soil_dem_shear_")
    try:
        sim, info = fill(setup, mats, seed, progress, _record_path(record, "fill") if record else None)
        checkpoint = os.path.join(work, "specimen.ckpt")
        sim.checkpoint(checkpoint)
        fill_wall_s = time.perf_counter() - wall_start
        if info["time_step_note"]:
            warnings.append(info["time_step_note"])
        if not info["fill_settled"]:
            warnings.append("the poured specimen had not settled within fill.max_time_s; "
                            "consolidation continues from where it was")
        rec_paths = {s: (_record_path(record, s) if record else None) for s in stresses}
        args = [(copy.deepcopy(config), checkpoint, s, str(out) if out else None, rec_paths[s])
                for s in stresses]
        if workers == 1 or len(stresses) == 1:
            runs = [run_one_stress(*a, progress=progress) for a in args]
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(stresses)), mp_context=ctx) as pool:
                runs = list(pool.map(run_one_stress, *zip(*args)))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    c = setup.checks
    for run in runs:
        s = run["target_normal_stress_kpa"]
        cons = run["consolidation"]
        if not cons["converged"]:
            warnings.append(f"{s:g} kPa: consolidation did not reach the target within "
                            f"{100 * setup.consolidation.tolerance:g} % in consolidation.max_time_s "
                            f"(error {100 * cons['steady_stress_error']:+.1f} %)")
        ov = run["overlap_ratio"]
        if ov["mean"] > c.max_mean_overlap_ratio or ov["max"] > c.max_overlap_ratio:
            warnings.append(f"{s:g} kPa: measured overlaps mean {100 * ov['mean']:.1f} %, max "
                            f"{100 * ov['max']:.1f} % of a radius (safe: mean <= "
                            f"{100 * c.max_mean_overlap_ratio:g} %, max <= "
                            f"{100 * c.max_overlap_ratio:g} %)")
        alt = run["step_alternation"]
        if alt["ratio"] > 0.01:
            warnings.append(f"{s:g} kPa: wall forces alternate from step to step by "
                            f"{100 * alt['ratio']:.1f} % of the normal load (on the {alt['wall']}): "
                            "the time step is too large for the loaded contacts; lower "
                            "simulation.time_step_s (odd sampling keeps the means unbiased)")
        if run["inertial_number"] > setup.shear.max_inertial_number:
            warnings.append(f"{s:g} kPa: inertial number {run['inertial_number']:.2g} above "
                            f"{setup.shear.max_inertial_number:g}: not quasi-static")
        upper = run["specimen_height_mm"] / 1e3 - setup.box.height_m / 2
        if upper < 2 * max(setup.particles.radii_m) * 1.5:
            warnings.append(f"{s:g} kPa: the upper half of the specimen is only {upper * 1e3:.1f} mm "
                            "thick; raise specimen.packing_fraction's count (particles.count)")
        if run["particles_lost"]:
            warnings.append(f"{s:g} kPa: {run['particles_lost']} particles left the box")
        if not run["clear_peak"]:
            warnings.append(f"{s:g} kPa: no clear peak within {setup.shear.max_displacement_m * 1e3:g} "
                            "mm; the maximum shear stress is reported")
    sigma = np.array([r["normal_stress_kpa"] for r in runs])
    tau = np.array([r["peak_shear_kpa"] for r in runs])
    fit = mohr_coulomb(sigma, tau)
    fit_nominal = mohr_coulomb(np.array(stresses), tau)
    fit_plane = mohr_coulomb(np.array([r["shear_plane_normal_stress_kpa"] for r in runs]), tau)
    comparison = None
    if fit and lab:
        lm = lab["mohr_coulomb"]
        comparison = {"cohesion_difference_kpa": fit["cohesion_kpa"] - lm["cohesion_kpa"],
                      "friction_angle_difference_deg": fit["friction_angle_deg"] - lm["friction_angle_deg"]}
    mats_soil = mats.materials[setup.particles.material]
    result = {
        "cohesion_kpa": fit["cohesion_kpa"] if fit else None,
        "friction_angle_deg": fit["friction_angle_deg"] if fit else None,
        "mohr_coulomb": fit,
        "mohr_coulomb_nominal_stress": fit_nominal,
        "mohr_coulomb_shear_plane_stress": fit_plane,
        "stresses": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
        "lab": lab,
        "comparison_to_lab": comparison,
        "checks": {"ratios": pre["ratios"], "overlap_estimates": pre["overlap_estimates"],
                   "overlap_measured": {f"{r['target_normal_stress_kpa']:g}": r["overlap_ratio"]
                                        for r in runs},
                   "max_inertial_number": max(r["inertial_number"] for r in runs),
                   "limits": {"min_diameter_ratio": c.min_diameter_ratio,
                              "min_height_ratio": c.min_height_ratio,
                              "max_mean_overlap_ratio": c.max_mean_overlap_ratio,
                              "max_overlap_ratio": c.max_overlap_ratio,
                              "max_inertial_number": setup.shear.max_inertial_number}},
        "warnings": warnings,
        "box": {"diameter_m": setup.box.diameter_m, "height_m": setup.box.height_m,
                "ring_gap_m": setup.box.ring_gap_m, "area_m2": setup.box.area_m2},
        "particles": info["particles"],
        "bonded": setup.bonds.enabled,
        "bonds_formed_seated": info.get("bonds_formed"),
        "particle_shear_modulus_pa": mats_soil.shear_modulus,
        "particle_density_kg_m3": mats_soil.density_kg_m3,
        "time_step_s": sim.settings.time_step_s,
        "rayleigh_time_step_s": sim.rayleigh_time_step_s,
        "servo": info["servo"],
        "fill_simulated_s": info["fill_simulated_s"],
        "fill_wall_s": fill_wall_s,
        "wall_s": time.perf_counter() - wall_start,
        "workers": workers,
        "seed": seed,
        "fidelity": fidelity,
        "fidelity_note": FIDELITY_NOTE.get(fidelity, ""),
        "config": copy.deepcopy(config),
        "engine": engine_info(),
    }
    if out is not None:
        _plot_curves(runs, out / "curves.png")
        _plot_mohr(result, out / "mohr_coulomb.png")
        atomic_write_json(out / "result.json", result)
    return result


def _record_path(record, sigma_kpa) -> str:
    p = Path(record)
    tag = sigma_kpa if isinstance(sigma_kpa, str) else f"{sigma_kpa:g}kpa"
    return str(p.with_name(f"{p.stem}_{tag}{p.suffix or '.rrd'}"))


# ----------------------------------------------------------------------------- outputs

def _write_curve_csv(rows: list[dict], path: Path) -> None:
    buf = io.StringIO()
    keys = ("displacement_mm", "shear_stress_kpa", "shear_stress_lower_kpa", "normal_stress_kpa",
            "platen_rise_mm", "samples") + (("bonds_broken",) if rows and "bonds_broken" in rows[0] else ())
    w = csv.writer(buf)
    w.writerow(keys)
    for row in rows:
        w.writerow([row[k] if k in ("samples", "bonds_broken") else f"{row[k]:.6g}" for k in keys])
    atomic_write_text(path, buf.getvalue())


def _plot_curve(run: dict, path: Path) -> None:
    fig = figure()
    ax = fig.add_subplot(2, 1, 1)
    d = [r["displacement_mm"] for r in run["curve"]]
    ax.plot(d, [r["shear_stress_kpa"] for r in run["curve"]], "-", label="upper box (fixed)")
    ax.plot(d, [r["shear_stress_lower_kpa"] for r in run["curve"]], "-", lw=0.8, alpha=0.6,
            label="lower box (moving)")
    ax.plot([run["peak_displacement_mm"]], [run["peak_shear_kpa"]], "o", color="C3",
            label=f"peak {run['peak_shear_kpa']:.1f} kPa")
    ax.set_ylabel("shear stress [kPa]")
    ax.legend(fontsize=7)
    ax.set_title(f"direct shear at {run['target_normal_stress_kpa']:g} kPa (measured "
                 f"{run['normal_stress_kpa']:.1f} kPa), I = {run['inertial_number']:.1e}", fontsize=9)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax)
    ax2.plot(d, [r["platen_rise_mm"] for r in run["curve"]], "-", color="C2")
    ax2.set_ylabel("platen rise [mm]")
    ax2.set_xlabel("shear displacement [mm]")
    save_png(fig, path)


def _plot_curves(runs: list[dict], path: Path) -> None:
    fig = figure()
    ax = fig.add_subplot(1, 1, 1)
    for run in runs:
        ax.plot([r["displacement_mm"] for r in run["curve"]],
                [r["shear_stress_kpa"] for r in run["curve"]], "-",
                label=f"{run['target_normal_stress_kpa']:g} kPa")
    ax.set_xlabel("shear displacement [mm]")
    ax.set_ylabel("shear stress [kPa]")
    ax.legend(fontsize=8)
    save_png(fig, path)


def _plot_mohr(result: dict, path: Path) -> None:
    fig = figure((6.0, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    s = [r["normal_stress_kpa"] for r in result["stresses"]]
    t = [r["peak_shear_kpa"] for r in result["stresses"]]
    top = max(s + [1.0])
    ax.plot(s, t, "o", color="C0", label="DEM peaks")
    fit = result["mohr_coulomb"]
    xs = np.linspace(0, 1.1 * top, 20)
    if fit:
        ax.plot(xs, fit["cohesion_kpa"] + fit["tan_phi"] * xs, "-", color="C0",
                label=f"DEM: c = {fit['cohesion_kpa']:.1f} kPa, phi = {fit['friction_angle_deg']:.1f} deg")
    lab = result["lab"]
    if lab:
        ax.plot([p["vertical_stress_kpa"] for p in lab["points"]],
                [p["shear_strength_kpa"] for p in lab["points"]], "s", color="C3", label="lab (Table 1)")
        lm = lab["mohr_coulomb"]
        ax.plot(xs, lm["cohesion_kpa"] + lm["tan_phi"] * xs, "--", color="C3",
                label=f"lab: c = {lm['cohesion_kpa']:.1f} kPa, phi = {lm['friction_angle_deg']:.1f} deg")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("normal stress [kPa]")
    ax.set_ylabel("peak shear stress [kPa]")
    ax.legend(fontsize=7)
    ax.set_title(f"Mohr-Coulomb ({result['fidelity']})", fontsize=9)
    save_png(fig, path)


class _ShearRecording:
    """Rerun recording of one stress: the walls (moving ones every frame) and the particles
    (by size; on a bonded specimen by their broken bonds, with the broken bonds drawn)."""

    def __init__(self, path, sim, frame_interval_s: float):
        from soil_dem.recording import RerunRecorder, size_colors
        self.rec = RerunRecorder(path)
        self.interval = frame_interval_s
        self.next_t = -1.0
        radii = sim.radii()
        self.colors = size_colors(radii, classes=sorted(set(radii.tolist())))
        for k, (wall, (verts, tris)) in enumerate(zip(sim.walls, sim.wall_meshes())):
            if k not in LOWER_BOX and k != PLATEN:
                self.rec.log_mesh(f"world/walls/{wall.name}", verts, tris)
        self.frame(sim)

    def frame(self, sim) -> None:
        if sim.time_s + 1e-12 < self.next_t:
            return
        self.next_t = sim.time_s + self.interval
        act = sim.active()
        x = sim.positions()
        bonds = sim.bonds()
        colors = self.colors
        if len(bonds["state"]):  # a bonded specimen: colour the grains by their broken bonds
            from soil_dem.recording import broken_bond_colors
            colors = broken_bond_colors(sim.n, bonds)
            self.rec.log_bonds(sim.time_s, x, bonds)
        self.rec.log_particles(sim.time_s, x[act], sim.radii()[act], colors[act])
        meshes = sim.wall_meshes()
        for k in (*LOWER_BOX, PLATEN):
            verts, tris = meshes[k]
            self.rec.log_mesh(f"world/walls/{sim.walls[k].name}", verts, tris, static=False,
                              t_s=sim.time_s)

    def close(self, success: bool = True) -> None:
        if success:
            self.next_t = -1.0
        self.rec.close(success=success)


# ---- command line and registry --------------------------------------------------------------

def parse_stresses(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"--stresses {text!r}: expected comma-separated numbers in kPa") from None
    if not values:
        raise ValueError("--stresses: give at least one stress")
    return values


def _add_arguments(p) -> None:
    p.add_argument("--stresses", metavar="KPA,KPA,...",
                   help="vertical stresses in kPa (default 100,200,300,400)")
    p.add_argument("--workers", type=int, default=1,
                   help="run the stresses in this many parallel processes (default 1)")


def _overrides_from(args) -> list[str]:
    if getattr(args, "workers", 1) < 1:
        raise ValueError(f"--workers {args.workers}: must be >= 1")
    if not getattr(args, "stresses", None):
        return []
    return [f"consolidation.stresses_kpa={parse_stresses(args.stresses)!r}"]


def _run_options(args) -> dict:
    return {"workers": args.workers}


def _report(result: dict) -> str:
    lines = [f"{s['target_normal_stress_kpa']:7.1f} kPa: measured normal {s['normal_stress_kpa']:7.1f} "
             f"kPa  peak shear {s['peak_shear_kpa']:7.2f} kPa at {s['peak_displacement_mm']:.2f} mm"
             f"  I = {s['inertial_number']:.1e}  overlap mean {100 * s['overlap_ratio']['mean']:.1f} %"
             for s in result["stresses"]]
    if result["cohesion_kpa"] is not None:
        text = (f"Mohr-Coulomb: c = {result['cohesion_kpa']:.2f} kPa, phi = "
                f"{result['friction_angle_deg']:.2f} deg")
        if result["lab"]:
            lab = result["lab"]["mohr_coulomb"]
            text += f"  (lab: c = {lab['cohesion_kpa']:.2f} kPa, phi = {lab['friction_angle_deg']:.2f} deg)"
    else:
        text = "Mohr-Coulomb: needs at least two distinct stresses"
    return "\n".join(lines + [f"{text}  {result['wall_s']:.0f} s"])


TEST = register(VirtualTest(
    name="shear", help="virtual direct-shear test (Mohr-Coulomb c and phi)",
    description="Fill a split cylindrical shear box, consolidate it under a servo-controlled "
                "platen to each vertical stress, shear it quasi-statically and fit "
                "Mohr-Coulomb c and phi to the peak strengths; compared with the lab points "
                "(the paper's Table 1).",
    responses=("cohesion_kpa", "friction_angle_deg"), default_config=default_config, parse=parse,
    run=run_shear,
    fidelity_help="quick: a 40 mm x 16 mm box, 4 mm of shear; paper: the ZJ 61.8 mm x 20 mm box, 6 mm",
    set_example="soil.shear_modulus_pa=3.76e7, shear.max_displacement_m=0.004 or bonds.enabled=true "
                "(a bonded specimen)",
    record_help="rerun recordings, one per stress: FILE_<stress>kpa.rrd",
    add_arguments=_add_arguments, overrides_from=_overrides_from, run_options=_run_options,
    report=_report))
