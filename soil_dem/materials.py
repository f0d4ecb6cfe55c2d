"""Materials, pair interactions and the effective (pair) contact properties.

A *material* is intrinsic (density, elasticity); an *interaction* belongs to a pair of
materials and holds the four EDEM contact parameters a calibration varies: coefficient of
restitution, static friction, rolling friction and JKR surface energy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


def _check_range(name: str, value: float, low: float, high: float, *,
                 low_open: bool = False, high_open: bool = False) -> float:
    """Refuse ``value`` unless it lies in the interval, naming the key and the range."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    ok_low = value > low if low_open else value >= low
    ok_high = value < high if high_open else value <= high
    if not (math.isfinite(value) and ok_low and ok_high):
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ValueError(f"{name} = {value!r} is outside the allowed range {lo}{low}, {high}{hi}")
    return value


@dataclass(frozen=True)
class Material:
    """An intrinsic material: give exactly one of shear or Young's modulus."""

    name: str
    density_kg_m3: float
    poisson_ratio: float
    shear_modulus_pa: float | None = None
    youngs_modulus_pa: float | None = None
    measured_shear_modulus_pa: float | None = None  # informational (e.g. lab value)
    description: str = ""

    def __post_init__(self) -> None:
        p = f"materials.{self.name}"
        _check_range(f"{p}.density_kg_m3", self.density_kg_m3, 0.0, math.inf, low_open=True)
        _check_range(f"{p}.poisson_ratio", self.poisson_ratio, -1.0, 0.5, low_open=True, high_open=True)
        if (self.shear_modulus_pa is None) == (self.youngs_modulus_pa is None):
            raise ValueError(f"{p}: give exactly one of shear_modulus_pa or youngs_modulus_pa")
        for key in ("shear_modulus_pa", "youngs_modulus_pa", "measured_shear_modulus_pa"):
            value = getattr(self, key)
            if value is not None:
                _check_range(f"{p}.{key}", value, 0.0, math.inf, low_open=True)

    @property
    def shear_modulus(self) -> float:
        if self.shear_modulus_pa is not None:
            return float(self.shear_modulus_pa)
        return float(self.youngs_modulus_pa) / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def youngs_modulus(self) -> float:
        if self.youngs_modulus_pa is not None:
            return float(self.youngs_modulus_pa)
        return 2.0 * float(self.shear_modulus_pa) * (1.0 + self.poisson_ratio)


MAX_SURFACE_ENERGY_J_M2 = 1000.0  # far beyond any soil (the paper's: 3-15 J/m^2)


@dataclass(frozen=True)
class Interaction:
    """EDEM contact parameters of one material pair (order of the pair does not matter)."""

    materials: tuple[str, str]
    restitution: float
    static_friction: float
    rolling_friction: float
    surface_energy_j_m2: float = 0.0

    def __post_init__(self) -> None:
        p = f"interactions.{'-'.join(self.materials)}"
        _check_range(f"{p}.restitution", self.restitution, 0.0, 1.0, low_open=True)
        _check_range(f"{p}.static_friction", self.static_friction, 0.0, math.inf)
        _check_range(f"{p}.rolling_friction", self.rolling_friction, 0.0, math.inf)
        _check_range(f"{p}.surface_energy_j_m2", self.surface_energy_j_m2, 0.0, MAX_SURFACE_ENERGY_J_M2)

    @property
    def key(self) -> frozenset:
        return frozenset(self.materials)


def effective_youngs_modulus(m1: Material, m2: Material) -> float:
    """E* of eq. (9): 1/E* = (1 - nu1^2)/E1 + (1 - nu2^2)/E2."""
    return 1.0 / ((1 - m1.poisson_ratio**2) / m1.youngs_modulus
                  + (1 - m2.poisson_ratio**2) / m2.youngs_modulus)


def effective_shear_modulus(m1: Material, m2: Material) -> float:
    """Mindlin's G*: 1/G* = (2 - nu1)/G1 + (2 - nu2)/G2."""
    return 1.0 / ((2 - m1.poisson_ratio) / m1.shear_modulus
                  + (2 - m2.poisson_ratio) / m2.shear_modulus)


def damping_beta(restitution: float) -> float:
    """EDEM's beta = ln e / sqrt(ln^2 e + pi^2) (zero for e = 1)."""
    ln_e = math.log(restitution)
    return ln_e / math.sqrt(ln_e**2 + math.pi**2)


def rayleigh_time_step(radius_m: float, material: Material) -> float:
    """Rayleigh time step pi R sqrt(rho/G) / (0.1631 nu + 0.8766) of the smallest particle."""
    nu = material.poisson_ratio
    return math.pi * radius_m * math.sqrt(material.density_kg_m3 / material.shear_modulus) / (
        0.1631 * nu + 0.8766)


@dataclass
class MaterialSet:
    """Materials and their pair interactions, indexed for the kernels."""

    materials: dict[str, Material] = field(default_factory=dict)
    interactions: dict[frozenset, Interaction] = field(default_factory=dict)

    def add_material(self, material: Material) -> None:
        self.materials[material.name] = material

    def add_interaction(self, interaction: Interaction) -> None:
        for name in interaction.materials:
            if name not in self.materials:
                raise ValueError(f"interaction {'-'.join(interaction.materials)} names unknown "
                                 f"material {name!r}; known: {sorted(self.materials)}")
        self.interactions[interaction.key] = interaction

    def index(self, name: str) -> int:
        try:
            return list(self.materials).index(name)
        except ValueError:
            raise ValueError(f"unknown material {name!r}; known: {sorted(self.materials)}") from None

    def interaction(self, a: str, b: str) -> Interaction:
        try:
            return self.interactions[frozenset((a, b))]
        except KeyError:
            raise ValueError(f"no interaction defined for the material pair {a}-{b}") from None

    def to_dict(self) -> dict:
        """Plain (JSON-able) form: the materials in index order and the interactions."""
        from .config import to_dict
        return {"materials": [to_dict(m) for m in self.materials.values()],
                "interactions": [to_dict(i) for i in self.interactions.values()]}

    @classmethod
    def from_dict(cls, data: dict, path: str = "materials") -> "MaterialSet":
        """The set :meth:`to_dict` describes (same material order); errors name ``path``."""
        from .config import from_dict
        if not isinstance(data, dict) or not all(
                isinstance(data.get(key), list) for key in ("materials", "interactions")):
            raise ValueError(f"{path} must hold the lists 'materials' and 'interactions'")
        mats = cls()
        for k, table in enumerate(data["materials"]):
            mats.add_material(from_dict(Material, table, f"{path}.materials[{k}]"))
        for k, table in enumerate(data["interactions"]):
            mats.add_interaction(from_dict(Interaction, table, f"{path}.interactions[{k}]"))
        return mats
