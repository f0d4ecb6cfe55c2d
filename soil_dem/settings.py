"""Engine settings (the ``[simulation]`` table of a configuration)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from .contact.convention import CONVENTIONS as JKR_CONVENTIONS
from .contact.rolling import MODELS as ROLLING_MODELS
from .runtime import ARCHES, PRECISIONS


@dataclass(frozen=True)
class SimulationSettings:
    time_step_s: float = 1.2e-5
    gravity_m_s2: tuple = (0.0, 0.0, -9.8)
    rolling_model: str = "constant_torque"  # EDEM type A; "epsd" = type C; "sds" = LAMMPS rolling sds
    rolling_damping_ratio: float = 0.3  # EPSD dashpot ratio (Ai et al. 2011)
    # LAMMPS rolling sds (k_roll, gamma_roll of every pair): the defaults are the EPSD
    # equivalents of two 1.5 mm paper grains (2.25 mu_r^2 S_n at a 0.5 m/s impact, ratio 0.3)
    rolling_stiffness_n_m: float = 360.0
    rolling_damping_n_s_m: float = 0.09
    # which normal force caps friction and rolling, and where a JKR contact lets go
    # (soil_dem.contact.convention): "edem" (default) or "lammps" (pair granular jkr)
    jkr_convention: str = "edem"
    max_rayleigh_fraction: float = 0.5  # refuse a time step above this x Rayleigh ...
    force_time_step: bool = False  # ... unless forced
    skin_fraction: float = 0.25  # Verlet skin as a fraction of the smallest radius
    max_speed_m_s: float = 100.0  # a particle faster than this is a blow-up
    check_every: int = 100  # steps between health checks
    parallel: str = "auto"  # "serial", "parallel" or "auto" (parallel from PARALLEL_THRESHOLD grains on > 1 thread)
    arch: str = "cpu"
    precision: str = "f64"
    threads: int = 0  # CPU threads of the process (0: all cores); fixed by its first simulation

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_step_s) and self.time_step_s > 0):
            raise ValueError(f"simulation.time_step_s = {self.time_step_s} must be > 0")
        if len(self.gravity_m_s2) != 3:
            raise ValueError("simulation.gravity_m_s2 must have 3 components")
        if not all(isinstance(g, (int, float)) and math.isfinite(g) and abs(g) <= 1e4 for g in self.gravity_m_s2):
            raise ValueError(f"simulation.gravity_m_s2 = {list(self.gravity_m_s2)!r}: every component must be a "
                             "finite number of magnitude <= 1e4 m/s^2")
        if self.rolling_model not in ROLLING_MODELS:
            raise ValueError(f"simulation.rolling_model = {self.rolling_model!r}: allowed "
                             f"{', '.join(ROLLING_MODELS)}")
        if not 0 <= self.rolling_damping_ratio <= 10:
            raise ValueError("simulation.rolling_damping_ratio must be in [0, 10]")
        if self.jkr_convention not in JKR_CONVENTIONS:
            raise ValueError(f"simulation.jkr_convention = {self.jkr_convention!r}: allowed "
                             f"{', '.join(JKR_CONVENTIONS)}")
        for key, low_open in (("rolling_stiffness_n_m", True), ("rolling_damping_n_s_m", False)):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and (value > 0 if low_open else value >= 0)):
                raise ValueError(f"simulation.{key} = {value!r} must be a finite number "
                                 f"{'> 0' if low_open else '>= 0'}")
        if not 0 < self.max_rayleigh_fraction <= 1:
            raise ValueError("simulation.max_rayleigh_fraction must be in (0, 1]")
        if not 0 < self.skin_fraction <= 2:
            raise ValueError("simulation.skin_fraction must be in (0, 2]")
        if not self.max_speed_m_s > 0:
            raise ValueError("simulation.max_speed_m_s must be > 0")
        if not (isinstance(self.check_every, int) and self.check_every >= 1):
            raise ValueError("simulation.check_every must be an integer >= 1")
        if self.parallel not in ("auto", "serial", "parallel"):
            raise ValueError("simulation.parallel must be auto, serial or parallel")
        if self.arch not in ARCHES:
            raise ValueError(f"simulation.arch = {self.arch!r}: allowed {', '.join(ARCHES)}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"simulation.precision = {self.precision!r}: allowed {', '.join(PRECISIONS)}")
        if not (isinstance(self.threads, int) and not isinstance(self.threads, bool)
                and self.threads >= 0):
            raise ValueError(f"simulation.threads = {self.threads!r} must be an integer >= 0 "
                             "(0: all cores)")


@dataclass(frozen=True)
class BondSettings:
    """Parallel-bond parameters (a ``[bonds]`` table), for :meth:`Simulation.form_bonds`.

    Defaults: the paper's compacted saline layer (eq. 13-14): bonded-disk radius 2 mm on
    1 mm grains, stiffness per unit area 3.5e7 / 2.4e7 N/m^3, critical stresses 3.1e7 /
    2.1e7 Pa.  Note that with these a bond breaks only after critical stress / stiffness =
    0.89 m of stretch (0.875 m of shear): effectively never.  Pairs closer than
    ``contact_radius_factor`` x (r_i + r_j) are bonded (EDEM's "contact radius")."""

    bond_radius_m: float = 2.0e-3
    normal_stiffness_n_m3: float = 3.5e7
    shear_stiffness_n_m3: float = 2.4e7
    critical_normal_stress_pa: float = 3.1e7
    critical_shear_stress_pa: float = 2.1e7
    contact_radius_factor: float = 1.05

    def __post_init__(self) -> None:
        for key in ("bond_radius_m", "normal_stiffness_n_m3", "shear_stiffness_n_m3",
                    "critical_normal_stress_pa", "critical_shear_stress_pa"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise ValueError(f"bonds.{key} = {value!r} must be > 0")
        if not (isinstance(self.contact_radius_factor, (int, float))
                and 1.0 <= self.contact_radius_factor <= 3.0):
            raise ValueError(f"bonds.contact_radius_factor = {self.contact_radius_factor!r} "
                             "must be in [1, 3]")

    @property
    def breaking_stretch_m(self) -> float:
        """Axial stretch at which a bond in pure tension breaks (critical stress / kn)."""
        return self.critical_normal_stress_pa / self.normal_stiffness_n_m3

    def form_kwargs(self, radii_m) -> dict:
        """Keyword arguments of :meth:`Simulation.form_bonds` for particles of ``radii_m``."""
        import numpy as np
        return {"bond_radius_m": float(self.bond_radius_m),
                "normal_stiffness_n_m3": float(self.normal_stiffness_n_m3),
                "shear_stiffness_n_m3": float(self.shear_stiffness_n_m3),
                "critical_normal_stress_pa": float(self.critical_normal_stress_pa),
                "critical_shear_stress_pa": float(self.critical_shear_stress_pa),
                "contact_radius_m": self.contact_radius_factor * np.asarray(radii_m, float)}
