"""``soil-dem lab``: reduce soil laboratory sheets to a summary and a simulator material.

Implements the lab part of "Calibration and testing of saline soil parameters based on EDEM":
ring-cutter density (eq. 1), direct shear with a proving ring (eq. 2-3) and a Mohr-Coulomb fit,
sieve mass percentages (eq. 4), international texture classes (Table 2), Poisson's ratio from the
at-rest coefficient K0 (eq. 7) with Jaky's K0 = 1 - sin(phi) as a cross-check.

Input files are CSV; blank lines and lines starting with ``#`` are skipped, and a comment
``# source: ...`` records where the numbers come from. Column names are case-insensitive and
carry their unit; where two spellings are listed, give exactly one.

density (``--density``), one row per ring-cutter sample
    ``area``            sampling area (text)
    ``layer_cm``        depth layer, e.g. ``0-5`` (text; ``layer`` also accepted)
    ``m1_g`` | ``m1_kg``  ring + soil mass
    ``m2_g`` | ``m2_kg``  clean ring mass (m1 must exceed m2; negative masses are refused)
    ``volume_cm3`` | ``volume_m3``  ring volume (optional; default ``--ring-volume-cm3``)
    rho = (m1 - m2) / V  [kg/m^3]   (eq. 1 without the paper's "x 100 %")

direct shear (``--shear``), one row per specimen (the paper's Table 1)
    ``vertical_stress_kpa``   vertical (normal) stress sigma [kPa]
    ``ring_reading_0p01mm``   maximum proving-ring reading R [0.01 mm], and/or
    ``shear_strength_kpa``    shear strength [kPa]; with both, C x R must match it
    tau = C R with C = ``--ring-coefficient`` [kPa per 0.01 mm] (eq. 2); at least two distinct
    stresses are needed for tau = c + sigma tan(phi).

shear curves (``--shear-curves``), rows of each curve contiguous, in shearing order
    ``vertical_stress_kpa``   identifies the curve [kPa]
    ``time_s`` | ``displacement_mm``  elapsed time (dL = t v, v = ``--shear-rate-mm-min``) or dL
    ``ring_reading_0p01mm`` | ``shear_stress_kpa``  proving-ring reading or shear stress
    G [Pa] = initial slope of tau versus gamma = dL / h, h = ``--specimen-height-m`` (eq. 3).

sieve (``--sieve``), rows of each sample contiguous, sieves coarse to fine
    ``sample``                sample name (optional)
    ``aperture_mm``           sieve opening [mm], strictly decreasing; 0 = pan
    ``retained_mass_g`` | ``retained_mass_kg``  mass retained on that sieve
    x_i = m_i / m_A x 100 % (eq. 4), m_A = sum over the sample's rows.

texture (``--texture``), one row per sampling area (the paper's Table 2)
    ``sampling_area`` | ``area``   name (optional)
    ``clay_lt_0p002mm_pct`` | ``clay_pct``       clay < 0.002 mm [% by mass]
    ``silt_0p002_0p02mm_pct`` | ``silt_pct``     silt 0.002-0.02 mm [%]
    ``sand_gt_0p02mm_pct`` | ``sand_pct``        sand 0.02-2 mm [%]; the three sum to 100 +/- 1

Inputs not given fall back to the copies shipped in ``experiments/data`` (the paper's Table 1 and
Table 2, and clearly labelled illustrative sheets where the paper prints no numbers) unless
``--no-examples`` is given; ``summary.json``'s ``sources`` says which is which.
"""
from __future__ import annotations

from .command import add_command, run_lab
from .formulas import (
    MohrCoulombFit,
    fit_mohr_coulomb,
    initial_shear_modulus_pa,
    k0_jaky,
    lump_sieve_classes,
    mass_percentages,
    poisson_from_k0,
    proving_ring_stress_kpa,
    ring_cutter_density,
    shear_displacement_mm,
)
from .reduction import LabResult, reduce_lab, write_outputs
from .tables import LabDataError, read_sheet
from .texture import INTERNATIONAL_TEXTURE_CLASSES, classify_texture_international

__all__ = [
    "INTERNATIONAL_TEXTURE_CLASSES",
    "LabDataError",
    "LabResult",
    "MohrCoulombFit",
    "add_command",
    "classify_texture_international",
    "fit_mohr_coulomb",
    "initial_shear_modulus_pa",
    "k0_jaky",
    "lump_sieve_classes",
    "mass_percentages",
    "poisson_from_k0",
    "proving_ring_stress_kpa",
    "read_sheet",
    "reduce_lab",
    "ring_cutter_density",
    "run_lab",
    "shear_displacement_mm",
    "write_outputs",
]
