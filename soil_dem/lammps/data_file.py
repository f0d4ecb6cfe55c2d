"""LAMMPS data file of a packing (``atom_style sphere``, ``units si``).

Atoms: ``id type diameter density x y z`` (ids 1..N in the packing's order, so a dump sorted
by id comes back in that order); ``Velocities``: ``id vx vy vz wx wy wz`` when any is given;
``Atom Type Labels`` name each type ``material_rX.Xmm``.  Numbers are written to full double
precision.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io_utils import atomic_write_text
from .atom_types import TypeTable
from .text import number


def write_data_file(path: str | Path, *, title: str, types: TypeTable, type_ids, positions_m, radii_m,
                    densities_kg_m3, box_min_m, box_max_m, velocities_m_s=None,
                    angular_velocities_rad_s=None) -> Path:
    x = np.asarray(positions_m, float).reshape(-1, 3)
    n = len(x)
    r = np.asarray(radii_m, float).reshape(n)
    rho = np.broadcast_to(np.asarray(densities_kg_m3, float), (n,))
    ids = np.asarray(type_ids, np.int64).reshape(n)
    lo, hi = np.asarray(box_min_m, float), np.asarray(box_max_m, float)
    outside = np.flatnonzero(np.any((x < lo) | (x > hi), axis=1))
    if outside.size:
        k = int(outside[0])
        raise ValueError(f"positions_m[{k}] = {x[k].tolist()} lies outside the LAMMPS box "
                         f"{lo.tolist()} - {hi.tolist()}")
    lines = [f"# {title}", "", f"{n} atoms", f"{len(types.types)} atom types", ""]
    lines += [f"{number(lo[k])} {number(hi[k])} {axis}lo {axis}hi" for k, axis in enumerate("xyz")]
    lines += ["", "Atom Type Labels", ""] + [f"{t.type_id} {t.label}" for t in types.types]
    lines += ["", "Atoms # sphere", ""]
    lines += [f"{k + 1} {ids[k]} {number(2 * r[k])} {number(rho[k])} {number(x[k, 0])} {number(x[k, 1])} {number(x[k, 2])}"
              for k in range(n)]
    if velocities_m_s is not None or angular_velocities_rad_s is not None:
        v = _vectors(velocities_m_s, n, "velocities_m_s")
        w = _vectors(angular_velocities_rad_s, n, "angular_velocities_rad_s")
        lines += ["", "Velocities", ""]
        lines += [f"{k + 1} " + " ".join(number(c) for c in (*v[k], *w[k])) for k in range(n)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _vectors(values, n: int, key: str) -> np.ndarray:
    if values is None:
        return np.zeros((n, 3))
    out = np.asarray(values, float)
    if out.shape != (n, 3) or not np.all(np.isfinite(out)):
        raise ValueError(f"{key} must be finite with shape ({n}, 3), got shape {out.shape}")
    return out
