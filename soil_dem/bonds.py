"""Parallel bonds, host side: forming them, the time-step check, their counts and table.

The kernels (:mod:`soil_dem.contact.bond`, ``kernels.bonds``) update the bonds each step; here
they are created between close pairs and read back.  Each bond is stored once, by its
lower-id particle, in the state arrays ``bond_partners`` (count, partners), ``bond_state``,
``bond_loads`` and ``bond_radius``; see :mod:`soil_dem.state`.
"""
from __future__ import annotations

import math

import numpy as np

from .contact.bond import BROKEN_NORMAL, BROKEN_SHEAR, INTACT
from .state import (
    ACTIVE,
    FIXED,
    GF_BOND_KN,
    GF_BOND_KT,
    GF_BOND_SIGMA,
    GF_BOND_TAU,
    MASS,
    MAT,
    RADIUS,
    STATE,
    used_slots,
)

BOND_ARRAYS = ("bond_partners", "bond_state", "bond_loads", "bond_radius")


def form_bonds(state, materials, settings, *, bond_radius_m: float, normal_stiffness_n_m3: float,
               shear_stiffness_n_m3: float, critical_normal_stress_pa: float,
               critical_shear_stress_pa: float, contact_radius_m=None, region=None,
               bonded_materials: tuple[str, ...] | None = None) -> int:
    """:meth:`Simulation.form_bonds` on an :class:`~soil_dem.state.EngineState`."""
    from scipy.spatial import cKDTree
    for key, value in (("bond_radius_m", bond_radius_m), ("normal_stiffness_n_m3", normal_stiffness_n_m3),
                       ("shear_stiffness_n_m3", shear_stiffness_n_m3),
                       ("critical_normal_stress_pa", critical_normal_stress_pa),
                       ("critical_shear_stress_pa", critical_shear_stress_pa)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"bonds.{key} = {value!r} must be > 0")
    x = state.read("x").astype(float)
    particle_props = state.read("particle_props").astype(float)
    r = particle_props[:, RADIUS]
    particle_tags = state.read("particle_tags")
    ok = (particle_tags[:, STATE] == ACTIVE) | (particle_tags[:, STATE] == FIXED)
    if region is not None:
        ok &= region.contains(x, 0.0)
    if bonded_materials is not None:
        ids = [materials.index(name) for name in bonded_materials]
        ok &= np.isin(particle_tags[:, MAT], ids)
    reach = r * 1.01 if contact_radius_m is None else np.broadcast_to(
        np.asarray(contact_radius_m, float), r.shape)
    pairs = cKDTree(x).query_pairs(2 * float(reach.max()), output_type="ndarray")
    if len(pairs):
        pairs = np.sort(pairs, axis=1)
        dist = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
        pairs = pairs[(dist < reach[pairs[:, 0]] + reach[pairs[:, 1]]) & ok[pairs[:, 0]] & ok[pairs[:, 1]]]
    check_time_step(pairs, particle_props[:, MASS], r, bond_radius_m,
                    max(normal_stiffness_n_m3, shear_stiffness_n_m3), settings)
    arrays, added = _with_new_bonds({name: state.read(name) for name in BOND_ARRAYS}, pairs, bond_radius_m)
    for name, values in arrays.items():
        state.replace(name, values)
    globals_f = state.read("globals_f")
    globals_f[GF_BOND_KN], globals_f[GF_BOND_KT] = normal_stiffness_n_m3, shear_stiffness_n_m3
    globals_f[GF_BOND_SIGMA], globals_f[GF_BOND_TAU] = critical_normal_stress_pa, critical_shear_stress_pa
    state.write("globals_f", globals_f)
    return added


def check_time_step(pairs: np.ndarray, masses_kg: np.ndarray, radii_m: np.ndarray,
                    bond_radius_m: float, stiffness_n_m3: float, settings) -> None:
    """Refuse bonds too stiff for the time step: the Rayleigh step knows nothing of them.

    Stiffest mode estimate: z bonds of stiffness k A acting on the smallest inertia a bond
    end sees (translation coupled with spin, 1/m_t = 1/m_i + r_i^2/I_i + 1/m_j + r_j^2/I_j,
    = 7/m for equal spheres); explicit Verlet needs omega dt < 2, we allow half of that."""
    if len(pairs) == 0:
        return
    z = np.bincount(pairs.ravel(), minlength=len(masses_kg)).max()
    inertia = 0.4 * masses_kg * radii_m**2
    inv = 1.0 / masses_kg + radii_m**2 / inertia
    m_t = 1.0 / (inv[pairs[:, 0]] + inv[pairs[:, 1]]).max()
    omega = math.sqrt(z * stiffness_n_m3 * math.pi * bond_radius_m**2 / m_t)
    limit = 1.0 / omega
    if settings.time_step_s > limit and not settings.force_time_step:
        raise ValueError(
            f"simulation.time_step_s = {settings.time_step_s:.3g} s is too large for these "
            f"bonds: their stiffest mode needs dt <= {limit:.3g} s (set force_time_step = true to override)")


def _with_new_bonds(arrays: dict, pairs: np.ndarray, bond_radius_m: float) -> tuple[dict, int]:
    """The bond arrays with a bond added for each pair not bonded yet (appended after the
    particle's existing bonds; the slot count grows to the largest number per particle)."""
    bond_partners, bond_state, bond_loads, bond_radius = (arrays[name] for name in BOND_ARRAYS)
    n = len(bond_partners)
    existing = {(i, int(bond_partners[i, 1 + k])) for i in range(n) for k in range(bond_partners[i, 0])}
    lists = [[(int(bond_partners[i, 1 + k]), bond_state[i, k], bond_loads[i, k],
               bond_radius[i, k]) for k in range(bond_partners[i, 0])] for i in range(n)]
    added = 0
    for i, j in pairs:
        if (int(i), int(j)) not in existing:
            lists[i].append((int(j), INTACT, np.zeros((4, 3)), bond_radius_m))
            added += 1
    cap = max(1, max(len(b) for b in lists))
    new = {"bond_partners": np.zeros((n, cap + 1), np.int32), "bond_state": np.zeros((n, cap), np.int32),
           "bond_loads": np.zeros((n, cap, 4, 3)), "bond_radius": np.zeros((n, cap))}
    for i, items in enumerate(lists):
        new["bond_partners"][i, 0] = len(items)
        for k, (j, s, vec, rad) in enumerate(items):
            new["bond_partners"][i, 1 + k], new["bond_state"][i, k] = j, s
            new["bond_loads"][i, k], new["bond_radius"][i, k] = vec, rad
    return new, added


def bond_counts(state) -> dict:
    """Bonds intact and broken (by failure mode)."""
    bond_partners, bond_state = state.read("bond_partners"), state.read("bond_state")
    mask = np.arange(bond_state.shape[1])[None, :] < bond_partners[:, :1]
    states = bond_state[mask]
    return {"intact": int(np.sum(states == INTACT)), "broken_normal": int(np.sum(states == BROKEN_NORMAL)),
            "broken_shear": int(np.sum(states == BROKEN_SHEAR))}


def bond_table(state) -> dict:
    """Every bond: ``i``, ``j``, ``state`` and its loads on i (see :meth:`Simulation.bonds`)."""
    bond_partners, bond_state, bond_loads = (state.read(name) for name in BOND_ARRAYS[:3])
    rows, slots = used_slots(bond_partners[:, 0])
    vec = bond_loads[rows, slots].astype(float)
    return {"i": rows, "j": bond_partners[rows, 1 + slots], "state": bond_state[rows, slots],
            "normal_force_n": vec[:, 0], "shear_force_n": vec[:, 1],
            "twisting_moment_n_m": vec[:, 2], "bending_moment_n_m": vec[:, 3]}
