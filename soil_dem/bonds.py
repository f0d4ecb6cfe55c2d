"""Parallel bonds, host side: forming them, the time-step check, their counts and table.

The kernels (:mod:`soil_dem.contact.bond`, ``kernels.bonds``) update the bonds each step; here
they are created between close pairs and read back.  Each bond is stored once, by its
lower-id particle, in the state arrays ``bid`` (count, partners), ``bst`` (state), ``bvec``
(loads) and ``brad`` (radius); see :mod:`soil_dem.state`.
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

BOND_ARRAYS = ("bid", "bst", "bvec", "brad")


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
    prop = state.read("prop").astype(float)
    r = prop[:, RADIUS]
    pint = state.read("pint")
    ok = (pint[:, STATE] == ACTIVE) | (pint[:, STATE] == FIXED)
    if region is not None:
        ok &= region.contains(x, 0.0)
    if bonded_materials is not None:
        ids = [materials.index(name) for name in bonded_materials]
        ok &= np.isin(pint[:, MAT], ids)
    reach = r * 1.01 if contact_radius_m is None else np.broadcast_to(
        np.asarray(contact_radius_m, float), r.shape)
    pairs = cKDTree(x).query_pairs(2 * float(reach.max()), output_type="ndarray")
    if len(pairs):
        pairs = np.sort(pairs, axis=1)
        dist = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
        pairs = pairs[(dist < reach[pairs[:, 0]] + reach[pairs[:, 1]]) & ok[pairs[:, 0]] & ok[pairs[:, 1]]]
    check_time_step(pairs, prop[:, MASS], r, bond_radius_m,
                    max(normal_stiffness_n_m3, shear_stiffness_n_m3), settings)
    arrays, added = _with_new_bonds({name: state.read(name) for name in BOND_ARRAYS}, pairs, bond_radius_m)
    for name, values in arrays.items():
        state.replace(name, values)
    gf = state.read("gf")
    gf[GF_BOND_KN], gf[GF_BOND_KT] = normal_stiffness_n_m3, shear_stiffness_n_m3
    gf[GF_BOND_SIGMA], gf[GF_BOND_TAU] = critical_normal_stress_pa, critical_shear_stress_pa
    state.write("gf", gf)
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
    bid, bst, bvec, brad = (arrays[name] for name in BOND_ARRAYS)
    n = len(bid)
    existing = {(i, int(bid[i, 1 + k])) for i in range(n) for k in range(bid[i, 0])}
    lists = [[(int(bid[i, 1 + k]), bst[i, k], bvec[i, k], brad[i, k]) for k in range(bid[i, 0])]
             for i in range(n)]
    added = 0
    for i, j in pairs:
        if (int(i), int(j)) not in existing:
            lists[i].append((int(j), INTACT, np.zeros((4, 3)), bond_radius_m))
            added += 1
    cap = max(1, max(len(b) for b in lists))
    new = {"bid": np.zeros((n, cap + 1), np.int32), "bst": np.zeros((n, cap), np.int32),
           "bvec": np.zeros((n, cap, 4, 3)), "brad": np.zeros((n, cap))}
    for i, items in enumerate(lists):
        new["bid"][i, 0] = len(items)
        for k, (j, s, vec, rad) in enumerate(items):
            new["bid"][i, 1 + k], new["bst"][i, k], new["bvec"][i, k], new["brad"][i, k] = j, s, vec, rad
    return new, added


def bond_counts(state) -> dict:
    """Bonds intact and broken (by failure mode)."""
    bid, bst = state.read("bid"), state.read("bst")
    mask = np.arange(bst.shape[1])[None, :] < bid[:, :1]
    states = bst[mask]
    return {"intact": int(np.sum(states == INTACT)), "broken_normal": int(np.sum(states == BROKEN_NORMAL)),
            "broken_shear": int(np.sum(states == BROKEN_SHEAR))}


def bond_table(state) -> dict:
    """Every bond: ``i``, ``j``, ``state`` and its loads on i (see :meth:`Simulation.bonds`)."""
    bid, bst, bvec = state.read("bid"), state.read("bst"), state.read("bvec")
    rows, slots = used_slots(bid[:, 0])
    vec = bvec[rows, slots].astype(float)
    return {"i": rows, "j": bid[rows, 1 + slots], "state": bst[rows, slots],
            "normal_force_n": vec[:, 0], "shear_force_n": vec[:, 1],
            "twisting_moment_n_m": vec[:, 2], "bending_moment_n_m": vec[:, 3]}
