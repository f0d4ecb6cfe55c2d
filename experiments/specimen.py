"""Specimen-making pieces shared by the virtual tests: particles, insertion on a jittered
lattice with seeded random velocities, a settling run (:func:`settle`), the time step, a
recording of a pour."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from soil_dem.materials import MaterialSet, rayleigh_time_step
from soil_dem.particles import CylinderRegion, SizeDistribution, fill_region
from soil_dem.settings import SimulationSpec

from .common import Progress, SettleMonitor, check_number


@dataclass(frozen=True)
class SettleSpec:
    """A run that ends when the packing has settled (``SettleMonitor``) or at ``max_time_s``."""

    max_time_s: float = 5.0
    check_interval_s: float = 0.05
    settle_speed_m_s: float = 0.02
    settle_hold_s: float = 0.2
    frame_interval_s: float = 0.05  # recording

    def __post_init__(self):
        for key in ("max_time_s", "check_interval_s", "settle_speed_m_s", "settle_hold_s",
                    "frame_interval_s"):
            check_number(getattr(self, key), f"run.{key}")



MAX_PARTICLES = 20_000_000


@dataclass(frozen=True)
class ParticleSpec:
    """Particles of one material; ``count`` 0 chooses the count from the container volume."""

    count: int = 0
    radii_m: tuple = (1.0e-3, 1.5e-3, 2.0e-3)
    mass_fractions: tuple = (0.27, 0.484, 0.246)
    material: str = "soil"

    def __post_init__(self):
        if not (isinstance(self.count, int) and not isinstance(self.count, bool) and self.count >= 0):
            raise ValueError(f"particles.count = {self.count!r} must be an integer >= 0 "
                             "(0: from the container volume)")
        if self.count > MAX_PARTICLES:
            raise ValueError(f"particles.count = {self.count} must be at most {MAX_PARTICLES:,} (memory: "
                             "~4 kB per particle)")
        self.distribution  # validates radii_m / mass_fractions

    @property
    def distribution(self) -> SizeDistribution:
        return SizeDistribution(tuple(self.radii_m), tuple(self.mass_fractions))

    @property
    def largest_diameter_m(self) -> float:
        return 2.0 * max(self.radii_m)

    @property
    def mean_radius_m(self) -> float:
        """Mass-weighted mean radius (the sieve's mean size): the 'mean grain'."""
        return float(np.dot(self.mass_fractions, self.radii_m))

    def bulk_volume_m3(self, count: int, packing_fraction: float) -> float:
        """Bulk volume of ``count`` particles (number fractions of the distribution) packed
        at ``packing_fraction``."""
        return count * self.distribution.mean_particle_mass(1.0) / packing_fraction

    def count_for_volume(self, volume_m3: float, packing_fraction: float) -> int:
        """Particles whose solid volume fills ``volume_m3`` at ``packing_fraction``."""
        if self.count:
            return self.count
        mean_volume = self.distribution.mean_particle_mass(1.0)
        return max(1, int(math.ceil(volume_m3 * packing_fraction / mean_volume)))


@dataclass(frozen=True)
class InsertionSpec:
    """How particles are put in: a jittered lattice, seeded random initial velocities."""

    spacing_factor: float = 1.05  # insertion lattice spacing / largest diameter
    initial_speed_m_s: float = 0.3  # random initial velocities (seeded) break the lattice order

    def __post_init__(self):
        if not 1.0 <= self.spacing_factor <= 3.0:
            raise ValueError(f"pour.spacing_factor = {self.spacing_factor} must be in [1, 3]")
        if not 0 <= self.initial_speed_m_s <= 10:
            raise ValueError(f"pour.initial_speed_m_s = {self.initial_speed_m_s} must be in [0, 10]")


@dataclass(frozen=True)
class PourSpec(InsertionSpec):
    assumed_packing_fraction: float = 0.6  # only for the automatic particle count
    surplus_fraction: float = 0.2  # poured volume above the rim, as a fraction of the ring's

    def __post_init__(self):
        super().__post_init__()
        if not 0.05 <= self.assumed_packing_fraction <= 0.74:
            raise ValueError(f"pour.assumed_packing_fraction = {self.assumed_packing_fraction} "
                             "must be in [0.05, 0.74]")
        if not 0 <= self.surplus_fraction <= 5:
            raise ValueError(f"pour.surplus_fraction = {self.surplus_fraction} must be in [0, 5]")


def steps_of(sim, interval_s: float) -> int:
    """Whole time steps in ``interval_s`` of simulated time (at least one)."""
    return max(1, int(round(interval_s / sim.settings.time_step_s)))


def settle(sim, spec: SettleSpec, *, label: str, progress: bool = True, recorder=None,
           status: Callable | None = None) -> SettleMonitor:
    """Run ``sim`` until its packing has settled (:class:`SettleMonitor` with ``spec``'s speed
    and hold time) or for ``spec.max_time_s``, checking every ``spec.check_interval_s``.

    Each check shows a progress line (``status(sim)``: the text after the time, default the
    count of moving particles) and hands the state to ``recorder.frame(sim, monitor)``.
    Returns the monitor: ``monitor.settled(sim)`` says whether the criterion held."""
    monitor = SettleMonitor(spec.settle_speed_m_s, spec.settle_hold_s)
    t0 = sim.time_s
    bar = Progress(spec.max_time_s, label, progress)

    def observe(s) -> bool:
        done = monitor.update(s)
        bar.show(s.time_s - t0, status(s) if status else f"moving {monitor.moving:6d}/{s.n}")
        if recorder is not None:
            recorder.frame(s, monitor)
        return done

    try:
        sim.run(duration_s=spec.max_time_s, callback=observe, every=steps_of(sim, spec.check_interval_s))
    finally:
        bar.done()
    return monitor


def fit_time_step(settings: SimulationSpec, mats: MaterialSet, material: str,
                  min_radius_m: float, fraction: float | None = None
                  ) -> tuple[SimulationSpec, str | None]:
    """Keep ``settings.time_step_s`` where the engine allows it (<= max_rayleigh_fraction x
    Rayleigh of the smallest particle), else reduce it to ``fraction`` x Rayleigh (default
    0.9 x the allowed fraction); returns the settings to use and a note when changed."""
    rayleigh = rayleigh_time_step(min_radius_m, mats.materials[material])
    limit = settings.max_rayleigh_fraction * rayleigh
    if settings.time_step_s <= limit or settings.force_time_step:
        return settings, None
    use = min(fraction, settings.max_rayleigh_fraction) if fraction else 0.9 * settings.max_rayleigh_fraction
    dt = float(f"{use * rayleigh:.3g}")
    note = (f"simulation.time_step_s = {settings.time_step_s:.3g} s exceeds "
            f"{settings.max_rayleigh_fraction} x the Rayleigh step {rayleigh:.3g} s of the "
            f"smallest particle; using {dt:.3g} s ({use:.2g} x Rayleigh)")
    return dataclasses.replace(settings, time_step_s=dt), note


def random_velocities(count: int, speed_m_s: float, seed: int) -> np.ndarray:
    """Seeded velocities of uniformly random direction and magnitude up to ``speed_m_s``
    (a monodisperse lattice would otherwise fall as stacked columns)."""
    rng = np.random.default_rng([seed, 7])
    v = rng.normal(size=(count, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * speed_m_s * rng.uniform(0.0, 1.0, size=(count, 1)) ** (1 / 3)


def fill_cylinder(radius_m: float, bottom_z_m: float, count: int, dist: SizeDistribution,
                  seed: int, spacing_factor: float = 1.05):
    """Seeded lattice insertion of ``count`` particles into a vertical cylinder as tall as they
    need; returns the packing and the column's top height."""
    r_max = max(dist.radii_m)
    spacing = 2.0 * r_max * spacing_factor
    inner = radius_m - r_max
    if inner < 0.5 * spacing:
        raise ValueError(f"a container of radius {radius_m:.4g} m cannot take particles of "
                         f"radius {r_max:.4g} m")
    height = count * spacing**3 / (math.pi * (inner - 0.3 * spacing) ** 2) + 2 * spacing
    for _ in range(40):
        try:
            packing = fill_region(CylinderRegion((0.0, 0.0), bottom_z_m, height, radius_m), dist,
                                  seed, count=count, spacing_factor=spacing_factor)
            return packing, bottom_z_m + height
        except ValueError:
            height *= 1.15
    raise ValueError(f"could not place {count} particles in a cylinder of radius {radius_m} m")


class WallDrawing:
    """Draws a simulation's walls into a recording as they move (a wall is logged again when
    its state row changed since it was last drawn) and clears a wall once switched off."""

    def __init__(self):
        self.drawn: dict[str, np.ndarray] = {}

    def update(self, rec, sim) -> None:
        rows = sim.wall_state()
        meshes = None
        for k, wall in enumerate(sim.walls):
            entity = f"world/walls/{wall.name or f'wall{k}'}"
            if not sim.wall_enabled(k):
                if entity in self.drawn:  # switched off since the last frame
                    rec.clear(entity, sim.time_s)
                    del self.drawn[entity]
                continue
            last = self.drawn.get(entity)
            if last is None or not np.array_equal(last, rows[k]):
                meshes = meshes or sim.wall_meshes()
                rec.log_mesh(entity, *meshes[k], static=False, t_s=sim.time_s)
                self.drawn[entity] = rows[k].copy()


class PourRecording:
    """Rerun recording of a pour: the walls (as they move), the particles (by size) every
    ``frame_interval_s``, the kinetic energy and the moving-particle count."""

    def __init__(self, path, sim, frame_interval_s: float):
        from soil_dem.recording import RerunRecorder, size_colors
        self.rec = RerunRecorder(path)
        self.interval = frame_interval_s
        self.next_t = 0.0
        radii = sim.radii()
        self.classes = sorted(set(radii.tolist()))
        self.colors = size_colors(radii, classes=self.classes)
        self.walls = WallDrawing()
        self.frame(sim, None)

    def frame(self, sim, settle) -> None:
        if sim.time_s + 1e-12 < self.next_t:
            return
        self.next_t = sim.time_s + self.interval
        self.walls.update(self.rec, sim)
        act = sim.active()
        self.rec.log_particles(sim.time_s, sim.positions()[act], sim.radii()[act], self.colors[act])
        if settle is not None:
            self.rec.log_scalar("series/kinetic_energy_j", sim.time_s, settle.kinetic_energy_j)
            self.rec.log_scalar("series/particles_moving", sim.time_s, settle.moving)
