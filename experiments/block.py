"""Virtual compacted-layer block (``soil-dem block``): a bonded soil specimen loaded in
unconfined compression or direct tension, giving a strength and a crack pattern.

The paper models the compacted, stratified saline layer with EDEM's Hertz-Mindlin with
bonding (parallel bonds, eq. 13-14, ``[bonds]`` = :class:`soil_dem.settings.BondSpec`).
The paper gives no test of the bonded material itself; this is the usual one for a
cemented / compacted soil, the unconfined compression test on a 2:1 cylinder (the paper
fidelity is the standard 39.1 mm x 80 mm specimen, quick a 20 mm x 40 mm one).

Procedure:
1. **Pour and pack**: grains (the paper's bonded grains: 1 mm radius) are put on a jittered
   lattice into a steel mould (cylinder + base) and settle under gravity.  By default the
   soil-soil surface energy is off while packing (``specimen.pack_with_cohesion = false``):
   JKR grains at 10 J/m^2 freeze into a loose network (packing fraction 0.17, see the density
   test), not a compacted layer.  Grains whose centre lies above ``specimen.height_m`` are
   trimmed off: a flat top.
2. **Bond**: a new simulation with the configured interactions (cohesion on) starts from the
   packed grains at rest, the mould removed and the base kept; bonds form between grains
   closer than ``bonds.contact_radius_factor`` x (r_i + r_j) (this is the bond-formation
   time), and the specimen relaxes until its RMS speed is below ``loading.relax_speed_m_s``.
3. **Load** at a constant end speed v = strain rate x H0, to ``loading.max_strain`` or until
   the stress has fallen ``loading.stop_drop`` below the peak:
   - ``compression`` with ``ends = platens`` (default): the base and a top platen (disks of
     ``loading.platen_material``); the stress is the z-force on the top platen / A0;
   - ``tension`` (or compression with ``ends = glued``): the grains within
     ``loading.grip_thickness_m`` of each end are clamped (``Simulation.set_fixed``), the top
     grip moves at v; the stress is the force the specimen exerts on the top grip / A0.
   A0 = pi D^2 / 4, H0 = the specimen height when loading starts, strain = end displacement /
   H0; stress and strain are positive in the loading sense.

Measurements (``result.json``, ``curve.csv``, ``broken_bonds.csv``, ``block.png``):
strength = peak of the curve (binned in ``loading.bin_strain`` steps), strain at the peak, the
modulus (the least-squares slope of the curve between 10 % and 50 % of the peak stress,
before the peak), status ``failed`` when the stress fell ``loading.failure_drop`` below the
peak afterwards, else ``strain_limit`` (no clear failure; as in ASTM D2166 the strength is
the largest stress up to the largest strain, 15 % by default); bonds intact and broken by mode along the curve; the crack pattern (midpoint,
mode and strain of every broken bond; the axis of the broken bonds against the loading axis
and the best-fit plane through the crack); the end-force balance (top against bottom, a
quasi-static check).  ``--record`` writes a rerun recording with the grains coloured by
their broken bonds and the broken bonds drawn between the grain centres.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import io
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soil_dem.config import material_set
from soil_dem.io_utils import atomic_write_json, atomic_write_text
from soil_dem.materials import MaterialSet
from soil_dem.settings import BondSpec, SimulationSpec

from .common import (
    BondTracker,
    Progress,
    SettleMonitor,
    check_materials,
    check_number,
    engine_info,
    experiment_config,
    parse_sections,
)
from .plotting import figure, save_png
from .specimen import (
    ParticleSpec,
    PourSpec,
    SettleSpec,
    WallDrawing,
    fill_cylinder,
    fit_time_step,
    random_velocities,
    settle,
    steps_of,
)
from .virtual_test import VirtualTest, register

MODES = ("compression", "tension")
ENDS = ("auto", "platens", "glued")
BASE, PLATEN = 0, 1  # wall order in the loading simulation


@dataclass(frozen=True)
class BlockSpecimenSpec:
    diameter_m: float = 0.020
    height_m: float = 0.040
    mould_material: str = "steel"
    pack_with_cohesion: bool = False  # pack with the soil-soil surface energy on (loose)

    def __post_init__(self):
        check_number(self.diameter_m, "specimen.diameter_m")
        check_number(self.height_m, "specimen.height_m")
        if not isinstance(self.pack_with_cohesion, bool):
            raise ValueError(f"specimen.pack_with_cohesion = {self.pack_with_cohesion!r} must be true or false")

    @property
    def area_m2(self) -> float:
        return math.pi * self.diameter_m**2 / 4


def _bonded_grains() -> ParticleSpec:
    return ParticleSpec(radii_m=(1.0e-3,), mass_fractions=(1.0,))  # the paper's bonded grains


def _pack_settle() -> SettleSpec:
    return SettleSpec(max_time_s=1.0, check_interval_s=0.01, settle_speed_m_s=0.02,
                      settle_hold_s=0.05, frame_interval_s=0.01)


@dataclass(frozen=True)
class LoadingSpec:
    mode: str = "compression"
    ends: str = "auto"  # auto: platens in compression, glued grips in tension
    strain_rate_per_s: float = 0.5
    max_strain: float = 0.15  # ASTM D2166: the strength is the largest stress up to 15 %
    platen_material: str = "steel"
    grip_thickness_m: float = 0.0  # 0: 1.5 x the largest particle diameter
    relax_speed_m_s: float = 0.005
    relax_max_s: float = 0.2
    failure_drop: float = 0.2  # failed: the stress fell this fraction below the peak afterwards
    stop_drop: float = 0.5  # stop once the stress is this fraction below the peak
    bin_strain: float = 0.0  # 0: max_strain / 200
    sample_interval_steps: int = 11  # odd: step-to-step wall-force alternation averages out
    frame_interval_s: float = 0.005  # recording

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"loading.mode = {self.mode!r}: allowed {', '.join(MODES)}")
        if self.ends not in ENDS:
            raise ValueError(f"loading.ends = {self.ends!r}: allowed {', '.join(ENDS)}")
        if self.mode == "tension" and self.ends == "platens":
            raise ValueError("loading.ends = 'platens' cannot pull: tension needs glued ends")
        check_number(self.strain_rate_per_s, "loading.strain_rate_per_s", high=100.0)
        check_number(self.max_strain, "loading.max_strain", high=0.5)
        check_number(self.grip_thickness_m, "loading.grip_thickness_m", low_open=False)
        check_number(self.relax_speed_m_s, "loading.relax_speed_m_s")
        check_number(self.relax_max_s, "loading.relax_max_s", low_open=False)
        check_number(self.failure_drop, "loading.failure_drop", high=1.0)
        check_number(self.stop_drop, "loading.stop_drop", high=1.0)
        if self.stop_drop < self.failure_drop:
            raise ValueError(f"loading.stop_drop = {self.stop_drop} must be >= loading.failure_drop "
                             f"= {self.failure_drop} (the run would stop before failure shows)")
        check_number(self.bin_strain, "loading.bin_strain", low_open=False, high=self.max_strain / 10)
        check_number(self.frame_interval_s, "loading.frame_interval_s")
        v = self.sample_interval_steps
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1 and v % 2):
            raise ValueError(f"loading.sample_interval_steps = {v!r} must be an odd integer >= 1")

    @property
    def glued(self) -> bool:
        return self.ends == "glued" or (self.ends == "auto" and self.mode == "tension")

    @property
    def bin_width(self) -> float:
        return self.bin_strain or self.max_strain / 200


@dataclass(frozen=True)
class BlockSetup:
    """The whole declarative description of one compacted-layer block test."""

    specimen: BlockSpecimenSpec = field(default_factory=BlockSpecimenSpec)
    particles: ParticleSpec = field(default_factory=_bonded_grains)
    pour: PourSpec = field(default_factory=lambda: PourSpec(surplus_fraction=0.15))
    fill: SettleSpec = field(default_factory=_pack_settle)
    bonds: BondSpec = field(default_factory=BondSpec)
    loading: LoadingSpec = field(default_factory=LoadingSpec)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)


FIDELITIES = {
    # a 20 mm x 40 mm cylinder (~2k grains of 1 mm)
    "quick": {},
    # the standard 39.1 mm x 80 mm unconfined-compression specimen (~14k grains)
    "paper": {"specimen": {"diameter_m": 0.0391, "height_m": 0.080}},
    "converged": {"specimen": {"diameter_m": 0.0391, "height_m": 0.080}},  # the lab's own specimen, as "paper"
}

FIDELITY_NOTE = {
    "quick": "quick: a 20 mm x 40 mm cylinder (10 grain diameters wide); same grains, bonds, "
             "contact physics and time step as the paper fidelity",
    "paper": "paper: the standard 39.1 mm x 80 mm unconfined-compression specimen",
    "converged": "converged: the paper fidelity (the standard specimen is the lab's own size)",
}


# ----------------------------------------------------------------------------- configuration

def default_config(fidelity: str = "quick", preset_name: str = "saline-soil",
                   overrides: list[str] | dict | None = None, seed: int = 1,
                   config_file: str | Path | None = None) -> dict:
    """The resolved configuration: test defaults, fidelity, preset materials, a TOML
    ``config_file``, then ``overrides``."""
    return experiment_config(BlockSetup(), FIDELITIES, fidelity, preset_name, overrides, seed,
                             config_file)


def parse(config: dict) -> tuple[BlockSetup, MaterialSet]:
    """Validate a resolved configuration into the test description and its materials."""
    setup = parse_sections(BlockSetup, config)
    mats = material_set(config)
    check_materials(mats, **{"specimen.mould_material": setup.specimen.mould_material,
                             "loading.platen_material": setup.loading.platen_material,
                             "particles.material": setup.particles.material})
    r_max = max(setup.particles.radii_m)
    s = setup.specimen
    if s.diameter_m < 6 * r_max or s.height_m < 6 * r_max:
        raise ValueError(f"specimen.diameter_m = {s.diameter_m} / specimen.height_m = {s.height_m}: "
                         f"at least 3 particle diameters ({6 * r_max:g} m) each way are needed")
    if setup.loading.glued and 2 * grip_thickness(setup) >= 0.6 * s.height_m:
        raise ValueError(f"loading.grip_thickness_m = {grip_thickness(setup):g} m: the two grips "
                         f"would take more than 60 % of specimen.height_m = {s.height_m}")
    return setup, mats


def grip_thickness(setup: BlockSetup) -> float:
    return setup.loading.grip_thickness_m or 3.0 * max(setup.particles.radii_m)


def packing_materials(setup: BlockSetup, mats: MaterialSet) -> MaterialSet:
    """The materials used while packing: the soil-soil surface energy off unless
    ``specimen.pack_with_cohesion``."""
    if setup.specimen.pack_with_cohesion:
        return mats
    name = setup.particles.material
    out = MaterialSet(dict(mats.materials), dict(mats.interactions))
    pair = mats.interaction(name, name)
    out.interactions[pair.key] = dataclasses.replace(pair, surface_energy_j_m2=0.0)
    return out


# ----------------------------------------------------------------------------- stages

def pack(setup: BlockSetup, mats: MaterialSet, seed: int, progress: bool = True):
    """Pour the grains into the mould, settle them and trim the top at the specimen height;
    returns (positions, radii, info)."""
    from soil_dem.simulation import Simulation
    from soil_dem.walls import Cylinder, Disk
    s, p = setup.specimen, setup.particles
    dist = p.distribution
    radius = s.diameter_m / 2
    volume = s.area_m2 * s.height_m * (1.0 + setup.pour.surplus_fraction)
    count = p.count_for_volume(volume, setup.pour.assumed_packing_fraction)
    packing, top = fill_cylinder(radius, 0.0, count, dist, seed, setup.pour.spacing_factor)
    pack_mats = packing_materials(setup, mats)
    settings, note = fit_time_step(setup.simulation, pack_mats, p.material, min(dist.radii_m))
    walls = [Cylinder(s.mould_material, origin_m=(0, 0, 0), radius_m=radius, height_m=top, name="mould"),
             Disk(s.mould_material, origin_m=(0, 0, 0), radius_m=radius, name="base")]
    reach = radius + 4 * max(dist.radii_m)
    sim = Simulation(pack_mats, positions_m=packing.positions_m, radii_m=packing.radii_m,
                     material=p.material, walls=walls, settings=settings,
                     velocities_m_s=random_velocities(count, setup.pour.initial_speed_m_s, seed),
                     domain_min_m=(-reach, -reach, -reach), domain_max_m=(reach, reach, top + reach))
    monitor = settle(sim, setup.fill, label=f"block pack ({count} grains)", progress=progress)
    act = sim.active()
    x, r = sim.positions()[act], sim.radii()[act]
    keep = x[:, 2] <= s.height_m
    x, r = x[keep], r[keep]
    solid = float(np.sum(4.0 / 3.0 * math.pi * r**3))
    height = float((x[:, 2] + r).max())
    info = {"poured": count, "grains": int(keep.sum()), "trimmed": int((~keep).sum()),
            "pack_simulated_s": sim.time_s, "pack_settled": monitor.settled(sim),
            "packing_fraction": solid / (s.area_m2 * height), "packed_height_m": height,
            "time_step_note": note, "lost": int((~act).sum())}
    return x, r, info


def bonded_simulation(setup: BlockSetup, mats: MaterialSet, positions_m, radii_m):
    """The loading simulation: the packed grains at rest on the base, the top platen parked
    above them (disabled with glued ends), bonds formed; returns (sim, info)."""
    from soil_dem.simulation import Simulation
    from soil_dem.walls import Disk
    s, ld = setup.specimen, setup.loading
    x, r = np.asarray(positions_m, float), np.asarray(radii_m, float)
    if len(x) < 2:
        raise ValueError("the specimen has fewer than two grains")
    settings, note = fit_time_step(setup.simulation, mats, setup.particles.material, float(r.min()))
    radius = s.diameter_m / 2
    r_max = float(r.max())
    top = float((x[:, 2] + r).max())
    plate = radius + 2 * r_max
    walls = [Disk(ld.platen_material, origin_m=(0, 0, 0), radius_m=plate, name="base"),
             Disk(ld.platen_material, origin_m=(0, 0, top + r_max), radius_m=plate, name="platen")]
    reach = radius * 1.5 + 6 * r_max
    height = top * (1.0 + 2.0 * ld.max_strain) + 10 * r_max
    sim = Simulation(mats, positions_m=x, radii_m=r, material=setup.particles.material, walls=walls,
                     settings=settings, domain_min_m=(-reach, -reach, -4 * r_max),
                     domain_max_m=(reach, reach, height))
    sim.set_wall_enabled(PLATEN, False)
    n_bonds = sim.form_bonds(**setup.bonds.form_kwargs(r), materials=(setup.particles.material,))
    return sim, {"bonds_formed": n_bonds, "bonds_per_grain": 2.0 * n_bonds / len(x),
                 "time_step_note": note}


def relax(sim, setup: BlockSetup) -> dict:
    """Let the freshly bonded specimen find its equilibrium (cohesion and gravity on)."""
    ld = setup.loading
    monitor = SettleMonitor(ld.relax_speed_m_s, 0.02)
    t0 = sim.time_s
    if ld.relax_max_s > 0:
        sim.run(duration_s=ld.relax_max_s, callback=monitor.update, every=steps_of(sim, 0.005))
    return {"relax_simulated_s": sim.time_s - t0, "relaxed": monitor.settled(sim),
            "rms_speed_m_s": monitor.rms_speed_m_s}


def _grips(sim, thickness_m: float):
    """The grains within ``thickness_m`` of the specimen's ends (lost grains left out), and
    the gauge length between the grips (lowest top-grip centre - highest bottom-grip centre)."""
    x, r = sim.positions(), sim.radii()
    act = sim.active()
    bottom, top = float((x[act, 2] - r[act]).min()), float((x[act, 2] + r[act]).max())
    low = np.flatnonzero(act & (x[:, 2] - r < bottom + thickness_m))
    high = np.flatnonzero(act & (x[:, 2] + r > top - thickness_m))
    return low, high, float(x[high, 2].min() - x[low, 2].max())


def load(sim, setup: BlockSetup, progress: bool = False, recorder=None) -> dict:
    """Load the bonded specimen to ``loading.max_strain`` (or past failure); returns the
    samples, the bond tracker and the loading geometry.  Strain is the end displacement over
    the specimen height between the platens, or over the gauge length between the glued grips
    (the grips are rigid)."""
    ld = setup.loading
    area = setup.specimen.area_m2
    sign = 1.0 if ld.mode == "compression" else -1.0  # +: loading sense
    act = sim.active()
    x, r = sim.positions(), sim.radii()
    g = np.asarray(sim.settings.gravity_m_s2, float)
    m = sim.masses()
    height = float((x[act, 2] + r[act]).max() - (x[act, 2] - r[act]).min())
    if ld.glued:
        low, high, length = _grips(sim, grip_thickness(setup))
        if np.intersect1d(low, high).size or length <= 0:
            raise ValueError("loading.grip_thickness_m: the two grips overlap")
        speed = ld.strain_rate_per_s * length
        sim.set_wall_enabled(BASE, False)
        sim.set_fixed(low)
        sim.set_fixed(high, velocity_m_s=(0.0, 0.0, -sign * speed))
        free = act.copy()
        free[low] = free[high] = False
        free_weight = float(m[free].sum() * abs(g[2]))
        z_start = float(sim.positions()[high, 2].mean())

        def end_forces(sm):
            # (force on the top end, the same from the bottom end's balance, top displacement)
            f = sm.forces()
            top = float((f[high, 2] - m[high] * g[2]).sum())
            bottom = -float((f[low, 2] - m[low] * g[2]).sum()) - free_weight
            disp = z_start - float(sm.positions()[high, 2].mean())
            return top, bottom, disp
    else:
        weight = float(m[act].sum() * abs(g[2]))
        top_z = float((x[act, 2] + r[act]).max())
        length = top_z  # the base is at z = 0
        speed = ld.strain_rate_per_s * length
        sim.translate_wall(PLATEN, (0.0, 0.0, top_z - float(sim.wall_state()[PLATEN, 2])))
        sim.set_wall_enabled(PLATEN, True)
        sim.set_wall_motion(PLATEN, velocity_m_s=(0.0, 0.0, -speed))

        def end_forces(sm):
            f = sm.wall_forces()
            disp = top_z - float(sm.wall_state()[PLATEN, 2])
            return float(f[PLATEN, 2]), -float(f[BASE, 2]) - weight, disp
    tracker = BondTracker(sim)
    rows = []
    peak = [0.0]  # of the running mean over the last 5 samples (one noisy sample cannot stop it)
    stop_at = [math.inf]  # after the stress has dropped: load 5 more bins, then stop
    duration = ld.max_strain / ld.strain_rate_per_s
    bar = Progress(duration, f"block {ld.mode} ({sim.n} grains, {sum(tracker.last.values())} bonds)", progress)
    t0 = sim.time_s

    def sample(sm) -> bool:
        top, bottom, disp = end_forces(sm)
        strain = sign * disp / length
        stress = sign * top / area
        counts = tracker.update(sm, strain)
        rows.append((sm.time_s - t0, strain, stress, sign * bottom / area, counts["intact"],
                     counts["broken_normal"], counts["broken_shear"]))
        smooth = float(np.mean([row[2] for row in rows[-5:]]))
        peak[0] = max(peak[0], smooth)
        bar.show(sm.time_s - t0, f"strain {strain:6.4f} stress {stress / 1e3:8.2f} kPa "
                                 f"broken {counts['broken_normal'] + counts['broken_shear']}")
        if recorder is not None:
            recorder.frame(sm, stress, strain)
        if peak[0] > 0 and smooth < (1 - ld.stop_drop) * peak[0] and strain > 2 * ld.bin_width:
            stop_at[0] = min(stop_at[0], strain + 5 * ld.bin_width)
        return strain >= min(ld.max_strain, stop_at[0])

    try:
        sim.run(duration_s=1.2 * duration, callback=sample, every=ld.sample_interval_steps)
    finally:
        bar.done()
    if ld.glued:
        sim.set_fixed(high, velocity_m_s=(0.0, 0.0, 0.0))
    else:
        sim.set_wall_motion(PLATEN, velocity_m_s=(0.0, 0.0, 0.0))
    cols = ("t_s", "strain", "stress_pa", "bottom_stress_pa", "intact", "broken_normal", "broken_shear")
    samples = {k: np.array([row[i] for row in rows]) for i, k in enumerate(cols)}
    return {"samples": samples, "tracker": tracker, "initial_height_m": height,
            "strain_length_m": length, "speed_m_s": speed,
            "grips": (len(low), len(high)) if ld.glued else None}


# ----------------------------------------------------------------------------- measurement

def reduce_curve(samples: dict, setup: BlockSetup) -> dict:
    """Binned stress-strain curve, strength, modulus and failure status."""
    ld = setup.loading
    strain, stress = samples["strain"], samples["stress_pa"]
    if len(strain) == 0:
        raise ValueError("no loading samples")
    width = ld.bin_width
    idx = np.floor(np.clip(strain, 0.0, None) / width).astype(int)
    curve = []
    for b in np.unique(idx):
        sel = idx == b
        curve.append({"time_s": float(samples["t_s"][sel].mean()),
                      "strain": float(strain[sel].mean()), "stress_kpa": float(stress[sel].mean() / 1e3),
                      "bottom_stress_kpa": float(samples["bottom_stress_pa"][sel].mean() / 1e3),
                      "intact": int(samples["intact"][sel][-1]),
                      "broken_normal": int(samples["broken_normal"][sel][-1]),
                      "broken_shear": int(samples["broken_shear"][sel][-1])})
    s = np.array([c["stress_kpa"] for c in curve])
    e = np.array([c["strain"] for c in curve])
    i_peak = int(np.argmax(s))
    peak = float(s[i_peak])
    after = s[i_peak:]
    failed = bool(peak > 0 and after.min() < (1.0 - ld.failure_drop) * peak)
    band = (s >= 0.1 * peak) & (s <= 0.5 * peak) & (np.arange(len(s)) <= i_peak)
    modulus = None
    if peak > 0 and band.sum() >= 3:
        modulus = float(np.polyfit(e[band], s[band] * 1e3, 1)[0])
    b_top, b_bot = s[i_peak], curve[i_peak]["bottom_stress_kpa"]
    return {
        "status": "failed" if failed else "strain_limit",
        "strength_kpa": peak,
        "peak_stress_kpa": peak,
        "strain_at_peak": float(e[i_peak]),
        "stress_at_max_strain_kpa": float(s[-1]),
        "max_strain": float(e[-1]),
        "residual_stress_kpa": float(after.min()) if failed else None,
        "modulus_pa": modulus,
        "end_force_mismatch_at_peak": abs(b_top - b_bot) / max(abs(b_top), 1e-30),
        "curve": curve,
    }


def crack_pattern(sim, tracker: BondTracker, setup: BlockSetup) -> dict:
    """Where and how the bonds broke under load: midpoints (at the end of the run), modes,
    strain at breaking, the bond axes against the loading axis (z) and the best-fit crack
    plane.  Bonds already broken when loading began (relaxation) are counted apart."""
    b = sim.bonds()
    x = sim.positions()
    broken = (b["state"] != 0) & ~tracker.broken_before
    mid = 0.5 * (x[b["i"]] + x[b["j"]])
    axis = x[b["j"]] - x[b["i"]]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    # angle between the bond axis and the loading axis: 90 deg = a crack across horizontal
    # bonds (axial splitting), 0 deg = across vertical bonds (a crack normal to the load)
    angle = np.degrees(np.arccos(np.clip(np.abs(axis[:, 2]), 0.0, 1.0)))
    rows = [{"x_m": float(p[0]), "y_m": float(p[1]), "z_m": float(p[2]),
             "mode": "tension" if st == 1 else "shear", "strain_at_break": float(e),
             "bond_axis_to_load_deg": float(a)}
            for p, st, e, a in zip(mid[broken], b["state"][broken], tracker.broken_at[broken],
                                   angle[broken])]
    out = {"broken": int(broken.sum()), "total": int(len(broken)),
           "broken_before_loading": int(tracker.broken_before.sum()),
           "broken_fraction": float(broken.mean()) if len(broken) else 0.0,
           "broken_tension": int(np.sum(broken & (b["state"] == 1))),
           "broken_shear": int(np.sum(broken & (b["state"] == 2))),
           "mean_bond_axis_to_load_deg_broken": float(angle[broken].mean()) if broken.any() else None,
           "mean_bond_axis_to_load_deg_all": float(angle.mean()) if len(angle) else None,
           "crack_plane": None, "rows": rows}
    if broken.sum() >= 10:
        pts = mid[broken] - mid[broken].mean(axis=0)
        w, v = np.linalg.eigh(pts.T @ pts / len(pts))
        normal = v[:, 0]
        out["crack_plane"] = {
            "normal": normal.tolist(),
            "dip_deg": float(np.degrees(np.arccos(min(1.0, abs(normal[2]))))),  # 0: horizontal
            "thickness_m": float(math.sqrt(max(w[0], 0.0))),  # rms distance from the plane
            "planarity": float(1.0 - w[0] / w[1]) if w[1] > 0 else 0.0,
            "z_m": float(mid[broken][:, 2].mean()),
        }
    return out


# ----------------------------------------------------------------------------- the test

def run_block(config: dict, out_dir: str | Path | None = None, record: str | Path | None = None,
              progress: bool = True) -> dict:
    """Pack, bond and load one block; write result.json, curve.csv, broken_bonds.csv and
    block.png to ``out_dir`` and, with ``record``, a rerun recording of the loading."""
    setup, mats = parse(config)
    seed = int(config.get("seed", 1))
    fidelity = config.get("fidelity", "?")
    wall_start = time.perf_counter()
    x, r, pack_info = pack(setup, mats, seed, progress)
    pack_wall = time.perf_counter() - wall_start
    sim, bond_info = bonded_simulation(setup, mats, x, r)
    relaxed = relax(sim, setup)
    recorder = _BlockRecording(record, sim, setup.loading.frame_interval_s) if record else None
    try:
        loaded = load(sim, setup, progress, recorder)
    except BaseException:
        if recorder:
            recorder.close(success=False)
        raise
    if recorder:
        recorder.close()
    curve = reduce_curve(loaded["samples"], setup)
    crack = crack_pattern(sim, loaded["tracker"], setup)
    warnings = [n for n in (pack_info["time_step_note"], bond_info["time_step_note"]) if n]
    if not pack_info["pack_settled"]:
        warnings.append("the packing had not settled within fill.max_time_s")
    if curve["end_force_mismatch_at_peak"] > 0.05:
        warnings.append(f"top and bottom end forces differ by {100 * curve['end_force_mismatch_at_peak']:.0f} % "
                        "at the peak: not quasi-static; lower loading.strain_rate_per_s")
    if curve["status"] == "strain_limit":
        warnings.append(f"no clear failure (a {100 * setup.loading.failure_drop:g} % drop after the "
                        f"peak) up to a strain of {curve['max_strain']:.3g}: the strength is the "
                        "largest stress in that range (ASTM D2166)")
    if crack["broken"] == 0:
        warnings.append(f"no bond broke: the strength is carried by the contacts, not the bonds (a "
                        f"bond breaks in pure tension after {setup.bonds.breaking_stretch_m:.3g} m of "
                        "stretch with these bond parameters)")
    lost = sim.lost_count
    if lost:
        warnings.append(f"{lost} grains left the domain")
    result = {
        "mode": setup.loading.mode,
        "ends": "glued" if setup.loading.glued else "platens",
        "status": curve["status"],
        "strength_kpa": curve["strength_kpa"],
        **{k: v for k, v in curve.items() if k not in ("status", "strength_kpa", "curve")},
        "bonds": {"formed": bond_info["bonds_formed"], "per_grain": bond_info["bonds_per_grain"],
                  "broken": crack["broken"], "broken_before_loading": crack["broken_before_loading"],
                  "broken_tension": crack["broken_tension"],
                  "broken_shear": crack["broken_shear"], "broken_fraction": crack["broken_fraction"],
                  "breaking_stretch_m": setup.bonds.breaking_stretch_m},
        "crack": {k: v for k, v in crack.items() if k != "rows"},
        "strain_length_m": loaded["strain_length_m"],
        "specimen": {"diameter_m": setup.specimen.diameter_m, "height_m": loaded["initial_height_m"],
                     "area_m2": setup.specimen.area_m2, "grains": sim.n, **pack_info},
        "relaxation": relaxed,
        "loading_speed_m_s": loaded["speed_m_s"],
        "grips": loaded["grips"],
        "time_step_s": sim.settings.time_step_s,
        "warnings": warnings,
        "pack_wall_s": pack_wall,
        "wall_s": time.perf_counter() - wall_start,
        "seed": seed,
        "fidelity": fidelity,
        "fidelity_note": FIDELITY_NOTE.get(fidelity, ""),
        "recording": str(record) if record else None,
        "config": copy.deepcopy(config),
        "engine": engine_info(),
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        _write_csv(curve["curve"], out / "curve.csv")
        _write_csv(crack["rows"], out / "broken_bonds.csv",
                   ("x_m", "y_m", "z_m", "mode", "strain_at_break", "bond_axis_to_load_deg"))
        _plot(result, curve["curve"], crack["rows"], out / "block.png", sim.positions()[sim.active()])
        atomic_write_json(out / "result.json", result)
    return result


def _write_csv(rows: list[dict], path: Path, columns=None) -> None:
    buf = io.StringIO()
    columns = columns or (list(rows[0]) if rows else [])
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _plot(result: dict, curve: list[dict], cracks: list[dict], path: Path, grains_m=None) -> None:
    """Stress-strain curve with the broken-bond counts; the broken bonds projected on x-z and
    y-z over the grains (grey, at the end of the run)."""
    from matplotlib.ticker import MaxNLocator
    fig = figure((12.0, 4.2))
    axes = [fig.add_subplot(1, 3, k) for k in (1, 2, 3)]
    e = [c["strain"] for c in curve]
    ax = axes[0]
    ax.plot(e, [c["stress_kpa"] for c in curve], "k-", label="top end")
    ax.plot(e, [c["bottom_stress_kpa"] for c in curve], "0.6", lw=0.8, label="bottom end")
    ax.set_xlabel("strain")
    ax.xaxis.set_major_locator(MaxNLocator(5))
    ax.set_ylabel(f"{result['mode']} stress (kPa)")
    ax2 = ax.twinx()
    ax2.plot(e, [c["broken_normal"] for c in curve], "r--", lw=0.8, label="broken: tension")
    ax2.plot(e, [c["broken_shear"] for c in curve], "b--", lw=0.8, label="broken: shear")
    ax2.set_ylabel("broken bonds")
    ax.legend(loc="upper left", fontsize=7)
    ax2.legend(loc="lower right", fontsize=7)
    text = f"strength {result['strength_kpa']:.3g} kPa ({result['status']})"
    ax.set_title(f"{result['mode']}: {text}", fontsize=9)
    for ax, (a, label) in zip(axes[1:], ((0, "x"), (1, "y"))):
        if grains_m is not None and len(grains_m):
            ax.scatter(grains_m[:, a] * 1e3, grains_m[:, 2] * 1e3, s=1, c="0.85", zorder=0)
        if not cracks:
            ax.text(0.5, 0.5, "no bond broke", transform=ax.transAxes, ha="center")
        for mode, color in (("tension", "r"), ("shear", "b")):
            pts = [(c[("x_m", "y_m")[a]], c["z_m"]) for c in cracks if c["mode"] == mode]
            if pts:
                p = np.array(pts) * 1e3
                ax.scatter(p[:, 0], p[:, 1], s=4, c=color, label=f"broken: {mode}")
        ax.set_xlabel(f"{label} (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_aspect("equal")
        ax.set_title(f"broken bonds (crack pattern), {label}-z projection", fontsize=9)
        if cracks:
            ax.legend(fontsize=7)
    save_png(fig, path)


class _BlockRecording:
    """Rerun recording of the loading: the grains coloured by their broken bonds, the broken
    bonds as red (tension) / blue (shear) segments, the platens, stress and bond counts."""

    def __init__(self, path, sim, frame_interval_s: float):
        from soil_dem.recording import RerunRecorder
        self.rec = RerunRecorder(path)
        self.interval = frame_interval_s
        self.next_t = -1.0
        self.walls = WallDrawing()
        self.frame(sim, 0.0, 0.0)

    def frame(self, sim, stress_pa: float, strain: float) -> None:
        from soil_dem.recording import broken_bond_colors
        if sim.time_s + 1e-12 < self.next_t:
            return
        self.next_t = sim.time_s + self.interval
        bonds = sim.bonds()
        x = sim.positions()
        act = sim.active()
        colors = broken_bond_colors(sim.n, bonds)
        self.rec.log_particles(sim.time_s, x[act], sim.radii()[act], colors[act])
        self.rec.log_bonds(sim.time_s, x, bonds)
        self.walls.update(self.rec, sim)  # glued grips: no walls; the parked platen is not drawn
        self.rec.log_scalar("series/stress_kpa", sim.time_s, stress_pa / 1e3)
        self.rec.log_scalar("series/strain", sim.time_s, strain)
        counts = sim.bond_counts()
        self.rec.log_scalar("series/bonds_broken", sim.time_s,
                            counts["broken_normal"] + counts["broken_shear"])
        self.rec.log_scalar("series/bonds_broken_tension", sim.time_s, counts["broken_normal"])
        self.rec.log_scalar("series/bonds_broken_shear", sim.time_s, counts["broken_shear"])

    def close(self, success: bool = True) -> None:
        self.rec.close(success=success)


# ---- command line and registry --------------------------------------------------------------

def _add_arguments(p) -> None:
    p.add_argument("--mode", choices=("compression", "tension"),
                   help="loading mode (default: loading.mode, compression)")


def _overrides_from(args) -> list[str]:
    return [f"loading.mode={args.mode}"] if getattr(args, "mode", None) else []


def _report(result: dict) -> str:
    b = result["bonds"]
    modulus = result["modulus_pa"]
    return (f"{result['mode']} ({result['ends']}): strength {result['strength_kpa']:.3g} kPa "
            f"({result['status']}, peak at strain {result['strain_at_peak']:.4f} of "
            f"{result['max_strain']:.3g}), modulus "
            f"{modulus / 1e6 if modulus else float('nan'):.3g} MPa; bonds {b['formed']} formed, "
            f"{b['broken_tension']} broken in tension, {b['broken_shear']} in shear; "
            f"{result['wall_s']:.0f} s")


TEST = register(VirtualTest(
    name="block", help="bonded compacted-layer block: unconfined compression or tension strength",
    description="Pack a cylinder of grains, bond them with parallel bonds ([bonds]: the "
                "paper's compacted-layer parameters by default) and load it in unconfined "
                "compression between platens or in direct tension between glued grips; "
                "reports the strength, modulus and the crack pattern (broken bonds).",
    responses=("strength_kpa", "modulus_pa"), default_config=default_config, parse=parse, run=run_block,
    fidelity_help="quick: a 20 mm x 40 mm cylinder; paper: the standard 39.1 mm x 80 mm one",
    set_example="bonds.critical_normal_stress_pa=3.1e4 or loading.max_strain=0.05",
    record_help="rerun recording of the loading (.rrd)",
    add_arguments=_add_arguments, overrides_from=_overrides_from, report=_report))
