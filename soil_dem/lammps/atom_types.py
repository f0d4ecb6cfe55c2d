"""LAMMPS atom types of a soil_dem packing: one per (material, grain radius).

LAMMPS computes R* and m* of each contact itself, but the coefficients soil_dem's laws need
in LAMMPS's form (the viscoelastic dashpot of a JKR pair, the rolling spring) depend on them
(:mod:`.coefficients`), so every size class of every material is a type of its own and each
type pair gets its own ``pair_coeff``.  A size class is a distinct radius (to
``RADIUS_RESOLUTION_M``); a packing with more than ``MAX_TYPES`` classes (a continuous size
distribution) is refused: bin its radii first.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io_utils import atomic_write_json

MAX_TYPES = 32
RADIUS_RESOLUTION_M = 1e-9


@dataclass(frozen=True)
class AtomType:
    type_id: int  # 1-based, as in LAMMPS
    material: str
    radius_m: float

    @property
    def label(self) -> str:
        """LAMMPS type label (``Atom Type Labels``): ``soil_r1.5mm``."""
        return f"{self.material}_r{self.radius_m * 1e3:.6g}mm"


@dataclass(frozen=True)
class TypeTable:
    types: tuple[AtomType, ...]

    @classmethod
    def from_particles(cls, materials, radii_m) -> "TypeTable":
        """Types of the particles whose materials are ``materials`` (one name for all, or one
        per particle) and radii ``radii_m``, ordered by material then radius."""
        radii = np.asarray(radii_m, float).reshape(-1)
        names = _names(materials, len(radii))
        keys = sorted({(name, _rounded(r)) for name, r in zip(names, radii)})
        if len(keys) > MAX_TYPES:
            raise ValueError(f"radii_m: {len(keys)} (material, radius) classes, at most {MAX_TYPES} "
                             "LAMMPS atom types are written; bin the radii into size classes first")
        return cls(tuple(AtomType(k + 1, name, r) for k, (name, r) in enumerate(keys)))

    def type_ids(self, materials, radii_m) -> np.ndarray:
        """The 1-based type of each particle."""
        radii = np.asarray(radii_m, float).reshape(-1)
        index = {(t.material, t.radius_m): t.type_id for t in self.types}
        out = np.empty(len(radii), np.int64)
        for k, (name, r) in enumerate(zip(_names(materials, len(radii)), radii)):
            try:
                out[k] = index[(name, _rounded(r))]
            except KeyError:
                raise ValueError(f"particle {k} ({name}, radius {r!r} m) has no atom type") from None
        return out

    def get(self, type_id: int) -> AtomType:
        if not 1 <= type_id <= len(self.types):
            raise ValueError(f"atom type {type_id} is not in the type table (types 1-{len(self.types)})")
        return self.types[type_id - 1]

    @property
    def materials(self) -> list[str]:
        return sorted({t.material for t in self.types})

    def to_dict(self) -> dict:
        return {"types": [{"type": t.type_id, "label": t.label, "material": t.material,
                           "radius_m": t.radius_m} for t in self.types]}

    @classmethod
    def from_dict(cls, data: dict, path: str = "types") -> "TypeTable":
        rows = data.get("types") if isinstance(data, dict) else None
        if not isinstance(rows, list) or not rows:
            raise ValueError(f"{path}: needs a non-empty list 'types'")
        types = []
        for k, row in enumerate(rows):
            where = f"{path}.types[{k}]"
            if not isinstance(row, dict) or not {"type", "material", "radius_m"} <= set(row):
                raise ValueError(f"{where}: needs the keys type, material, radius_m")
            if row["type"] != k + 1:
                raise ValueError(f"{where}.type = {row['type']!r}: types must be numbered 1, 2, ... in order")
            radius = row["radius_m"]
            if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
                raise ValueError(f"{where}.radius_m = {radius!r} must be > 0")
            types.append(AtomType(k + 1, str(row["material"]), float(radius)))
        return cls(tuple(types))

    def write(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_dict())

    @classmethod
    def read(cls, path: str | Path) -> "TypeTable":
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such type table (types.json of an exported deck)") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not a type table ({exc})") from None
        return cls.from_dict(data, str(path))


def _rounded(radius_m: float) -> float:
    return round(float(radius_m) / RADIUS_RESOLUTION_M) * RADIUS_RESOLUTION_M


def _names(materials, n: int) -> list[str]:
    names = [materials] * n if isinstance(materials, str) else [str(m) for m in materials]
    if len(names) != n:
        raise ValueError(f"material has {len(names)} entries for {n} particles")
    return names
