"""The pair-parameter table: one row of contact parameters per pair of materials.

:data:`COLUMNS` is the one definition of the table: each column's name (with its unit), what
it holds and how it is computed from the two materials and their interaction.  The engine
packs the table with :meth:`PairTable.from_materials` into ``pair_params[a, b, column]``, the kernels
read a column through :func:`column_index` (see :mod:`soil_dem.contact.law`), and host-side
estimates read :meth:`PairTable.row`.  Adding a pair parameter is one :class:`PairColumn`
here plus the law that uses it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..materials import (
    Interaction,
    Material,
    MaterialSet,
    damping_beta,
    effective_shear_modulus,
    effective_youngs_modulus,
)
from .convention import CONVENTIONS, release_overlap_m


@dataclass(frozen=True)
class PairColumn:
    """One column: ``value(material_a, material_b, interaction, row)`` where ``row`` holds
    the columns before it (by name) and the engine settings under ``"settings"``."""

    name: str
    unit: str
    holds: str
    value: Callable[[Material, Material, Interaction, dict], float]


COLUMNS = (
    PairColumn("youngs_modulus_pa", "Pa", "effective Young's modulus E* (eq. 9)",
               lambda a, b, inter, row: effective_youngs_modulus(a, b)),
    PairColumn("shear_modulus_pa", "Pa", "Mindlin's effective shear modulus G*",
               lambda a, b, inter, row: effective_shear_modulus(a, b)),
    PairColumn("damping_beta", "1", "EDEM's beta = ln e / sqrt(ln^2 e + pi^2) (<= 0)",
               lambda a, b, inter, row: damping_beta(inter.restitution)),
    PairColumn("static_friction", "1", "Coulomb coefficient mu_s",
               lambda a, b, inter, row: inter.static_friction),
    PairColumn("rolling_friction", "1", "rolling-friction coefficient mu_r",
               lambda a, b, inter, row: inter.rolling_friction),
    PairColumn("surface_energy_j_m2", "J/m^2", "JKR surface energy gamma (0: Hertz)",
               lambda a, b, inter, row: inter.surface_energy_j_m2),
    PairColumn("jkr_convention", "1", "simulation.jkr_convention (convention.EDEM or LAMMPS): the "
               "friction and rolling normal force and the release point",
               lambda a, b, inter, row: CONVENTIONS[row["settings"].jkr_convention]),
    PairColumn("jkr_break_overlap_m_per_cbrt_m", "m^(2/3)",
               "JKR release overlap d_c / R*^(1/3) (<= 0) of the convention: a contact of "
               "effective radius R* is released below d_c = this x R*^(1/3)",
               lambda a, b, inter, row: release_overlap_m(1.0, row["youngs_modulus_pa"], row["surface_energy_j_m2"],
                                                          row["settings"].jkr_convention)),
    PairColumn("rolling_stiffness_n_m", "N/m", "k_roll of rolling sds (simulation.rolling_stiffness_n_m)",
               lambda a, b, inter, row: row["settings"].rolling_stiffness_n_m),
    PairColumn("rolling_damping_n_s_m", "N s/m", "gamma_roll of rolling sds (simulation.rolling_damping_n_s_m)",
               lambda a, b, inter, row: row["settings"].rolling_damping_n_s_m),
    # derived constants the kernels' law (contact_law_fast) reads instead of recomputing them per contact
    PairColumn("jkr_break_overlap_cubed_m2_per_m", "m^2",
               "(d_c / R*^(1/3))^3 (<= 0): released where d^3 <= this x R* (no cube root)",
               lambda a, b, inter, row: row["jkr_break_overlap_m_per_cbrt_m"] ** 3),
    PairColumn("jkr_overlap_coefficient_sqrt_m", "m^(1/2)",
               "sqrt(4 pi gamma / E*): d = a^2 / R* - this x sqrt(a)",
               lambda a, b, inter, row: math.sqrt(4.0 * math.pi * row["surface_energy_j_m2"]
                                                  / row["youngs_modulus_pa"])),
    PairColumn("jkr_attraction_n_per_m1_5", "N/m^1.5",
               "4 sqrt(pi gamma E*): the attractive JKR force is this x a^1.5",
               lambda a, b, inter, row: 4.0 * math.sqrt(math.pi * row["surface_energy_j_m2"]
                                                        * row["youngs_modulus_pa"])),
    PairColumn("tangential_damping_ratio", "1",
               "sqrt(4 G* / E*) = sqrt(St / Sn): the tangential dashpot over the normal one",
               lambda a, b, inter, row: math.sqrt(4.0 * row["shear_modulus_pa"]
                                                  / row["youngs_modulus_pa"])),
    PairColumn("viscoelastic_damping_scale", "kg^0.6 m^-0.8 s^-1",
               "jkr_convention = \"lammps\", JKR pairs: LAMMPS's damping viscoelastic as s with eta_n0 = "
               "s m*^-0.6 R*^-0.2, matched to the restitution at simulation.viscoelastic_reference_speed_m_s "
               "(soil_dem.lammps.restitution; 0: the EDEM / coeff_restitution dashpot)",
               lambda a, b, inter, row: _viscoelastic_scale(inter, row)),
)
WIDTH = len(COLUMNS)


def _viscoelastic_scale(inter: Interaction, row: dict) -> float:
    settings = row["settings"]
    if settings.jkr_convention != "lammps" or row["surface_energy_j_m2"] <= 0.0:
        return 0.0
    from ..lammps.restitution import viscoelastic_damping_scale  # scipy, only where it is used
    return viscoelastic_damping_scale(inter.restitution, row["youngs_modulus_pa"],
                                      settings.viscoelastic_reference_speed_m_s)
_INDEX = {column.name: k for k, column in enumerate(COLUMNS)}


def column_index(name: str) -> int:
    """Position of column ``name`` in a row of the table."""
    try:
        return _INDEX[name]
    except KeyError:
        raise ValueError(f"unknown pair column {name!r}; columns: {', '.join(_INDEX)}") from None


@dataclass(frozen=True)
class PairTable:
    """``values[a, b, :]`` for materials a, b in the :class:`MaterialSet`'s order;
    ``defined[a, b]`` is False (and the row zero) where the pair has no interaction."""

    materials: tuple[str, ...]
    values: np.ndarray
    defined: np.ndarray
    jkr_convention: str = "edem"

    @classmethod
    def from_materials(cls, materials: MaterialSet, settings=None) -> "PairTable":
        """The table of ``materials`` under ``settings`` (a SimulationSpec; default ones
        if None: the JKR convention and the rolling sds constants)."""
        if settings is None:
            from ..settings import SimulationSpec
            settings = SimulationSpec()
        mats = list(materials.materials.values())
        values = np.zeros((len(mats), len(mats), WIDTH))
        defined = np.zeros((len(mats), len(mats)), bool)
        for a, ma in enumerate(mats):
            for b, mb in enumerate(mats):
                try:
                    inter = materials.interaction(ma.name, mb.name)
                except ValueError:
                    continue
                row: dict = {"settings": settings}
                for column in COLUMNS:
                    row[column.name] = float(column.value(ma, mb, inter, row))
                values[a, b] = [row[column.name] for column in COLUMNS]
                defined[a, b] = True
        return cls(tuple(m.name for m in mats), values, defined, settings.jkr_convention)

    def row(self, material_a: str, material_b: str) -> dict[str, float]:
        """The pair's parameters by column name."""
        a, b = (self._material_index(name) for name in (material_a, material_b))
        if not self.defined[a, b]:
            raise ValueError(f"no interaction defined for the material pair {material_a}-{material_b}")
        return {column.name: float(self.values[a, b, k]) for k, column in enumerate(COLUMNS)}

    def contact_reach_m(self, radius_m: float) -> float:
        """How far apart (m, >= 0) two surfaces may be while a contact of effective radius up
        to ``radius_m`` still holds (the deepest JKR release overlap of the table's convention
        over all pairs)."""
        reach = 0.0
        e_eff, gamma = (self.values[..., column_index(name)]
                        for name in ("youngs_modulus_pa", "surface_energy_j_m2"))
        for a, b in zip(*np.nonzero(self.defined)):
            reach = max(reach, -release_overlap_m(radius_m, float(e_eff[a, b]), float(gamma[a, b]),
                                                  self.jkr_convention))
        return reach

    def _material_index(self, name: str) -> int:
        try:
            return self.materials.index(name)
        except ValueError:
            raise ValueError(f"unknown material {name!r}; known: {sorted(self.materials)}") from None
