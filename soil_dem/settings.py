"""The engine's configuration sections: ``[simulation]`` (:class:`SimulationSpec`) and
``[bonds]`` (:class:`BondSpec`)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from .contact.convention import CONVENTIONS as JKR_CONVENTIONS
from .contact.rolling import MODELS as ROLLING_MODELS
from .runtime import ARCHES, PRECISIONS
from .validation import check_choice, check_integer, check_number


@dataclass(frozen=True)
class SimulationSpec:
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
    # the impact speed at which LAMMPS's "damping viscoelastic" (the normal dashpot of a JKR
    # pair under jkr_convention = "lammps", in soil_dem and in the exported deck) is matched to
    # the pair's restitution (soil_dem.lammps.restitution)
    viscoelastic_reference_speed_m_s: float = 0.5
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
        k = "simulation."
        check_number(self.time_step_s, k + "time_step_s")
        if len(self.gravity_m_s2) != 3:
            raise ValueError(f"simulation.gravity_m_s2 must have 3 components, not {list(self.gravity_m_s2)!r}")
        if not all(isinstance(g, (int, float)) and math.isfinite(g) and abs(g) <= 1e4 for g in self.gravity_m_s2):
            raise ValueError(f"simulation.gravity_m_s2 = {list(self.gravity_m_s2)!r}: every component must be a "
                             "finite number of magnitude <= 1e4 m/s^2")
        check_choice(self.rolling_model, k + "rolling_model", ROLLING_MODELS)
        check_number(self.rolling_damping_ratio, k + "rolling_damping_ratio", low_open=False, high=10)
        check_choice(self.jkr_convention, k + "jkr_convention", JKR_CONVENTIONS)
        check_number(self.viscoelastic_reference_speed_m_s, k + "viscoelastic_reference_speed_m_s", high=100)
        check_number(self.rolling_stiffness_n_m, k + "rolling_stiffness_n_m")
        check_number(self.rolling_damping_n_s_m, k + "rolling_damping_n_s_m", low_open=False)
        check_number(self.max_rayleigh_fraction, k + "max_rayleigh_fraction", high=1)
        check_number(self.skin_fraction, k + "skin_fraction", high=2)
        check_number(self.max_speed_m_s, k + "max_speed_m_s")
        check_integer(self.check_every, k + "check_every", low=1)
        check_choice(self.parallel, k + "parallel", ("auto", "serial", "parallel"))
        check_choice(self.arch, k + "arch", ARCHES)
        check_choice(self.precision, k + "precision", PRECISIONS)
        check_integer(self.threads, k + "threads (0: all cores)")


@dataclass(frozen=True)
class BondSpec:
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
