"""soil_dem's contact parameters as LAMMPS ``pair_style granular`` coefficients.

One :class:`ContactCoefficients` per atom-type pair (``pair_coeff I J``) or per (atom type,
wall) (``fix wall/gran``).  The conversions, each also written into the deck:

* **Elasticity.**  soil_dem (EDEM) takes G and nu per material, E = 2 G (1 + nu);
  E* = 1 / ((1 - nu_i^2)/E_i + (1 - nu_j^2)/E_j) and Mindlin's G* = 1 / ((2 - nu_i)/G_i +
  (2 - nu_j)/G_j).  For an explicit ``pair_coeff I J`` (and for a wall) LAMMPS treats the
  given E, nu as *both* bodies' material, E* = E / (2 (1 - nu^2)); so the deck gives
  nu_L = (nu_i + nu_j)/2 and E_L = 2 (1 - nu_L^2) E*, which is the material's own E for a
  pair of one material.  The Mindlin stiffness is given explicitly, k_t = 8 G*
  (``tangential mindlin k_t``; F_t = -k_t a xi), not from E_L, nu_L.
* **Normal law.**  ``hertz/material`` (F = 4/3 E* sqrt(R*) d^1.5) when the surface energy is
  0, else ``jkr`` with gamma = soil_dem's surface energy (the same two JKR equations, pull-off
  3 pi gamma R*).  LAMMPS releases a JKR contact at the force minimum, d = -1.2277
  (R* gamma^2/E*^2)^(1/3); soil_dem (EDEM) at d_c = -2.5449 (same unit) on the stable branch.
* **Normal damping.**  Hertz pairs: ``damping coeff_restitution`` with e: LAMMPS's
  sqrt(3/2) 2 sqrt(5/6) |ln e| / sqrt(ln^2 e + pi^2) sqrt(m* F_n/d) is EDEM's
  2 sqrt(5/6) |beta| sqrt(S_n m*) (S_n = 2 E* sqrt(R* d) = 3/2 F_n/d), exactly.  JKR pairs
  (LAMMPS refuses coeff_restitution with cohesion): ``damping viscoelastic`` with eta_n0 from
  :mod:`.restitution` (a Hertz impact at the reference speed rebounds with e), the dashpot
  soil_dem's ``jkr_convention = "lammps"`` uses at ``simulation.viscoelastic_reference_speed_m_s``.
* **Tangential damping.**  x_gamma = sqrt(4 G*/E*): EDEM's tangential dashpot is the normal
  one with S_t = 8 G* sqrt(R* d) for S_n (soil_dem's EDEM law integrates it implicitly, the
  same for eta dt << m; its ``"lammps"`` law explicitly, with k_t = 8 G* a, as LAMMPS).  Coulomb limit mu_s |F_n,total| for Hertz (soil_dem: the elastic force),
  mu_s |F_ne + 2 F_pulloff| for JKR (soil_dem/EDEM: the repulsive part 4 E* a^3/(3 R*)).
* **Rolling.**  ``rolling sds k_roll gamma_roll mu_r``: torque R* x (spring on the rolling
  displacement R* int(w_rel) dt + dashpot), capped at mu_r F_ncrit R* (F_ncrit as for the
  Coulomb limit).  With ``simulation.rolling_model = "sds"`` (soil_dem's own copy of it,
  :func:`soil_dem.contact.rolling.sds`) k_roll and gamma_roll are ``simulation.
  rolling_stiffness_n_m`` and ``rolling_damping_n_s_m`` for every pair: the same model.
  Otherwise it stands in for soil_dem's EPSD (type C, ``"epsd"``, and, with a warning, for
  type A): k_r = 2.25 S_n mu_r^2 R*^2 (N m/rad) gives k_roll = 2.25 mu_r^2 S_n(a_ref) with
  S_n = 2 E* a at the reference contact radius a_ref (:func:`.restitution.
  reference_contact_radius_m`), and C_r = 2 eta_r sqrt(I_r k_r) gives gamma_roll = 2 eta_r
  sqrt(I_r k_roll) / R*, I_r = 1 / (1/(1.4 m_i r_i^2) + 1/(1.4 m_j r_j^2)) (a wall: 1.4 m_i
  r_i^2).  Type A rolling (constant torque mu_r F R_i, braking the absolute spin) has no
  LAMMPS counterpart.
* **Conventions.**  LAMMPS's Coulomb and rolling limits use F_ncrit = |F_ne + 2 F_pulloff|
  (JKR) or |F_n,total| (Hertz) and it releases a JKR contact at the force minimum: soil_dem's
  ``simulation.jkr_convention = "lammps"`` (:mod:`soil_dem.contact.convention`); the default
  ``"edem"`` differs (repulsive part 4 E* a^3/(3 R*), release at d_c), and the export warns.
* No twisting model (soil_dem has none).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..materials import Interaction, Material, effective_shear_modulus, effective_youngs_modulus
from .restitution import reference_contact_radius_m, viscoelastic_damping_per_m_s
from .text import number

DAMPING_CHOICES = ("auto", "viscoelastic")
INERTIA_FACTOR = 0.4  # solid sphere
MAX_REFERENCE_SPEED_M_S = 100.0


@dataclass(frozen=True)
class ExportOptions:
    """How the laws that LAMMPS cannot express exactly are matched.

    ``reference_speed_m_s``: the impact speed whose Hertz contact sets the viscoelastic
    dashpot of JKR pairs (and of every pair with ``damping = "viscoelastic"``) and the rolling
    stiffness (None: ``simulation.viscoelastic_reference_speed_m_s``, the speed at which
    soil_dem's ``jkr_convention = "lammps"`` matches the same dashpot); ``damping``: ``"auto"`` (coeff_restitution wherever LAMMPS allows it) or
    ``"viscoelastic"`` (one dashpot model for every pair); ``rolling_damping_ratio``: eta_r of
    soil_dem's EPSD (``simulation.rolling_damping_ratio``); the rest are soil_dem's
    ``simulation`` settings of the same names."""

    reference_speed_m_s: float | None = None
    damping: str = "auto"
    rolling_damping_ratio: float = 0.3
    # soil_dem's settings the deck stands for (export.write_model copies them from the
    # SimulationSpec): the rolling model, its sds constants, the JKR convention
    rolling_model: str = "epsd"
    rolling_stiffness_n_m: float = 360.0
    rolling_damping_n_s_m: float = 0.09
    jkr_convention: str = "edem"
    viscoelastic_reference_speed_m_s: float = 0.5

    def __post_init__(self):
        v = self.reference_speed_m_s
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)
                                  and 0 < v <= MAX_REFERENCE_SPEED_M_S):
            raise ValueError(f"reference_speed_m_s = {v!r} must be > 0 and <= {MAX_REFERENCE_SPEED_M_S:g} m/s")
        if self.damping not in DAMPING_CHOICES:
            raise ValueError(f"damping = {self.damping!r}: allowed {', '.join(DAMPING_CHOICES)}")
        eta = self.rolling_damping_ratio
        if not (isinstance(eta, (int, float)) and math.isfinite(eta) and 0 <= eta <= 10):
            raise ValueError(f"rolling_damping_ratio = {eta!r} must be in [0, 10]")
        from ..settings import SimulationSpec
        SimulationSpec(rolling_model=self.rolling_model, rolling_stiffness_n_m=self.rolling_stiffness_n_m,
                       rolling_damping_n_s_m=self.rolling_damping_n_s_m, jkr_convention=self.jkr_convention,
                       viscoelastic_reference_speed_m_s=self.viscoelastic_reference_speed_m_s)

    @property
    def speed_m_s(self) -> float:
        """The reference impact speed the deck uses (m/s)."""
        return (self.viscoelastic_reference_speed_m_s if self.reference_speed_m_s is None
                else float(self.reference_speed_m_s))

    @classmethod
    def of_settings(cls, settings, **choices) -> "ExportOptions":
        """The options of a deck for soil_dem ``settings`` (``choices``: reference_speed_m_s,
        damping)."""
        return cls(rolling_damping_ratio=settings.rolling_damping_ratio, rolling_model=settings.rolling_model,
                   rolling_stiffness_n_m=settings.rolling_stiffness_n_m,
                   rolling_damping_n_s_m=settings.rolling_damping_n_s_m, jkr_convention=settings.jkr_convention,
                   viscoelastic_reference_speed_m_s=settings.viscoelastic_reference_speed_m_s, **choices)

    def warnings(self, cohesive: bool) -> tuple[str, ...]:
        """Where the deck's LAMMPS model is not soil_dem's (``cohesive``: some pair is JKR)."""
        out = []
        if self.rolling_model == "constant_torque":
            out.append("simulation.rolling_model = 'constant_torque' (EDEM type A) has no LAMMPS counterpart: the "
                       "deck uses rolling sds with EPSD-equivalent constants; for the same model in both engines "
                       "set simulation.rolling_model = 'sds'")
        elif self.rolling_model == "epsd":
            out.append("simulation.rolling_model = 'epsd' is only approximated by LAMMPS's rolling sds (stiffness "
                       "matched at the reference contact, the dashpot and the cap differ); for the same model in "
                       "both engines set simulation.rolling_model = 'sds'")
        if self.jkr_convention != "lammps" and cohesive:
            out.append(f"simulation.jkr_convention = {self.jkr_convention!r}: soil_dem caps friction and rolling "
                       "with the repulsive JKR part and releases at d_c, LAMMPS's jkr with |F_ne + 2 F_pulloff| "
                       "and at the force minimum (and EDEM's dashpots, Mindlin stiffness and lever arms differ from "
                       "LAMMPS's); for the same model set simulation.jkr_convention = 'lammps'")
        if self.jkr_convention == "lammps" and cohesive and self.speed_m_s != self.viscoelastic_reference_speed_m_s:
            out.append(f"reference_speed_m_s = {self.speed_m_s:g} m/s: the deck's viscoelastic dashpot is matched "
                       f"at another speed than soil_dem's (simulation.viscoelastic_reference_speed_m_s = "
                       f"{self.viscoelastic_reference_speed_m_s:g}); for the same model set that instead")
        return tuple(out)


@dataclass(frozen=True)
class ContactCoefficients:
    """The LAMMPS granular model of one type pair or (type, wall), with what it came from."""

    label: str
    r_eff_m: float
    m_eff_kg: float
    e_eff_pa: float
    g_eff_pa: float
    youngs_modulus_pa: float  # E_L, with poisson_ratio nu_L: LAMMPS's E* = E_L / (2 (1 - nu_L^2))
    poisson_ratio: float
    surface_energy_j_m2: float
    restitution: float
    damping_model: str  # "coeff_restitution" or "viscoelastic"
    damping_value: float  # e, or eta_n0 (1/(m s))
    tangential_stiffness_pa: float  # k_t = 8 G*
    tangential_damping_ratio: float  # x_gamma
    static_friction: float
    rolling_stiffness_n_m: float
    rolling_damping_n_s_m: float
    rolling_friction: float
    reference_contact_radius_m: float

    @property
    def normal_model(self) -> str:
        return "jkr" if self.surface_energy_j_m2 > 0 else "hertz/material"

    def granular_args(self) -> str:
        """The model part of ``pair_coeff I J ...`` / ``fix ... wall/gran granular ...``."""
        normal = " ".join([self.normal_model, number(self.youngs_modulus_pa), number(self.damping_value),
                           number(self.poisson_ratio)])
        if self.surface_energy_j_m2 > 0:
            normal += f" {number(self.surface_energy_j_m2)}"
        out = (f"{normal} damping {self.damping_model} tangential mindlin {number(self.tangential_stiffness_pa)} "
               f"{number(self.tangential_damping_ratio)} {number(self.static_friction)}")
        if self.rolling_friction > 0:
            out += (f" rolling sds {number(self.rolling_stiffness_n_m)} {number(self.rolling_damping_n_s_m)} "
                    f"{number(self.rolling_friction)}")
        return out

    def comment(self) -> str:
        """One comment line: where the numbers came from."""
        damping = (f"e {self.restitution:g}" if self.damping_model == "coeff_restitution" else
                   f"eta_n0 {self.damping_value:.5g} /(m s) gives e {self.restitution:g} at the reference impact")
        return (f"# {self.label}: R* {self.r_eff_m * 1e3:.5g} mm, m* {self.m_eff_kg:.5g} kg, "
                f"E* {self.e_eff_pa:.5g} Pa, G* {self.g_eff_pa:.5g} Pa, gamma {self.surface_energy_j_m2:g} J/m^2; "
                f"{damping}; a_ref {self.reference_contact_radius_m * 1e6:.4g} um")


def contact_coefficients(label: str, material_i: Material, radius_i_m: float, partner: Material,
                         radius_j_m: float | None, interaction: Interaction,
                         options: ExportOptions) -> ContactCoefficients:
    """Coefficients of a grain (``material_i``, ``radius_i_m``) against another grain
    (``radius_j_m``) or a wall of ``partner`` (``radius_j_m = None``: R* = r_i, m* = m_i)."""
    m_i = _mass(material_i, radius_i_m)
    inertia_i = (1.0 + INERTIA_FACTOR) * m_i * radius_i_m**2  # about the contact point
    if radius_j_m is None:
        r_eff, m_eff, inertia_roll = radius_i_m, m_i, inertia_i
    else:
        m_j = _mass(partner, radius_j_m)
        r_eff = radius_i_m * radius_j_m / (radius_i_m + radius_j_m)
        m_eff = m_i * m_j / (m_i + m_j)
        inertia_roll = 1.0 / (1.0 / inertia_i + 1.0 / ((1.0 + INERTIA_FACTOR) * m_j * radius_j_m**2))
    e_eff = effective_youngs_modulus(material_i, partner)
    g_eff = effective_shear_modulus(material_i, partner)
    nu = 0.5 * (material_i.poisson_ratio + partner.poisson_ratio)
    gamma = float(interaction.surface_energy_j_m2)
    e = float(interaction.restitution)
    speed = options.speed_m_s
    a_ref = reference_contact_radius_m(r_eff, m_eff, e_eff, speed)
    if gamma > 0 or options.damping == "viscoelastic":
        damping_model = "viscoelastic"
        damping_value = viscoelastic_damping_per_m_s(e, r_eff, m_eff, e_eff, speed)
    else:
        damping_model, damping_value = "coeff_restitution", e
    mu_r = float(interaction.rolling_friction)
    if options.rolling_model == "sds":  # soil_dem's own rolling sds: the same constants
        k_roll, gamma_roll = float(options.rolling_stiffness_n_m), float(options.rolling_damping_n_s_m)
    else:  # EPSD's spring and dashpot at the reference contact
        k_roll = 2.25 * mu_r**2 * 2.0 * e_eff * a_ref
        gamma_roll = 2.0 * options.rolling_damping_ratio * math.sqrt(inertia_roll * k_roll) / r_eff
    return ContactCoefficients(
        label=label, r_eff_m=r_eff, m_eff_kg=m_eff, e_eff_pa=e_eff, g_eff_pa=g_eff,
        youngs_modulus_pa=2.0 * (1.0 - nu**2) * e_eff, poisson_ratio=nu, surface_energy_j_m2=gamma,
        restitution=e, damping_model=damping_model, damping_value=damping_value,
        tangential_stiffness_pa=8.0 * g_eff, tangential_damping_ratio=math.sqrt(4.0 * g_eff / e_eff),
        static_friction=float(interaction.static_friction), rolling_stiffness_n_m=k_roll,
        rolling_damping_n_s_m=gamma_roll, rolling_friction=mu_r, reference_contact_radius_m=a_ref)


def _mass(material: Material, radius_m: float) -> float:
    return material.density_kg_m3 * 4.0 / 3.0 * math.pi * radius_m**3
