"""A LAMMPS dump read back: a packing, or a :class:`~soil_dem.simulation.Simulation`.

:func:`read_dump` reads the last frame of a text ``dump custom`` / ``write_dump custom`` file
(``ITEM: TIMESTEP``, ``NUMBER OF ATOMS``, ``BOX BOUNDS``, ``ATOMS`` with named columns); it
needs ``id type x y z radius``, takes ``vx vy vz`` and ``omegax omegay omegaz`` when present,
and sorts the atoms by id (the packing's order when soil_dem wrote the data file).  The atom
type names the material through the export's type table (``types.json``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atom_types import TypeTable

REQUIRED_COLUMNS = ("id", "type", "x", "y", "z", "radius")


@dataclass
class DumpFrame:
    timestep: int
    box_min_m: np.ndarray
    box_max_m: np.ndarray
    columns: dict = field(default_factory=dict)  # name -> array, sorted by id

    @property
    def n(self) -> int:
        return len(self.columns["id"])

    def vectors(self, *names: str) -> np.ndarray | None:
        """(n, 3) of three columns, None when the dump lacks any of them."""
        if not all(name in self.columns for name in names):
            return None
        return np.column_stack([self.columns[name] for name in names])


@dataclass
class DumpPacking:
    """Grains of a dump in id order: positions, radii, material names, velocities (zero when
    the dump has none)."""

    ids: np.ndarray
    positions_m: np.ndarray
    radii_m: np.ndarray
    materials: list
    velocities_m_s: np.ndarray
    angular_velocities_rad_s: np.ndarray
    box_min_m: np.ndarray
    box_max_m: np.ndarray
    timestep: int


def read_dump(path: str | Path) -> DumpFrame:
    """The last frame of a text dump."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such dump file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text LAMMPS dump") from None
    starts = [k for k, line in enumerate(lines) if line.startswith("ITEM: TIMESTEP")]
    if not starts:
        raise ValueError(f"{path}: not a LAMMPS dump (no 'ITEM: TIMESTEP')")
    return _frame(lines[starts[-1]:], path)


def _frame(lines: list[str], path: Path) -> DumpFrame:
    try:
        timestep = int(lines[1].split()[0])
        if not lines[2].startswith("ITEM: NUMBER OF ATOMS"):
            raise ValueError("NUMBER OF ATOMS")
        n = int(lines[3].split()[0])
        if not lines[4].startswith("ITEM: BOX BOUNDS"):
            raise ValueError("BOX BOUNDS")
        bounds = np.array([[float(v) for v in lines[5 + k].split()[:2]] for k in range(3)])
        head = lines[8]
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{path}: damaged dump header ({exc})") from None
    if not head.startswith("ITEM: ATOMS"):
        raise ValueError(f"{path}: the box bounds are not followed by 'ITEM: ATOMS' (a triclinic box?)")
    names = head.split()[2:]
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise ValueError(f"{path}: the dump lacks the column(s) {', '.join(missing)}; write it with "
                         f"'dump custom ... {' '.join(REQUIRED_COLUMNS)}'")
    rows = lines[9:9 + n]
    if len(rows) < n:
        raise ValueError(f"{path}: the last frame announces {n} atoms but holds {len(rows)} (cut short?)")
    try:
        table = np.array([row.split() for row in rows], float).reshape(n, len(names))
    except ValueError:
        raise ValueError(f"{path}: an atom row of the last frame is not {len(names)} numbers") from None
    order = np.argsort(table[:, names.index("id")], kind="stable")
    columns = {name: table[order, k] for k, name in enumerate(names)}
    for name in ("id", "type"):
        columns[name] = columns[name].astype(np.int64)
    if len(np.unique(columns["id"])) != n:
        raise ValueError(f"{path}: atom ids repeat in the last frame")
    if not all(np.all(np.isfinite(columns[c])) for c in ("x", "y", "z", "radius")):
        raise ValueError(f"{path}: non-finite positions or radii in the last frame")
    return DumpFrame(timestep, bounds[:, 0], bounds[:, 1], columns)


def packing_from_dump(dump: str | Path | DumpFrame, types: TypeTable | str | Path) -> DumpPacking:
    """The grains of a dump, their materials named by ``types`` (a table or its types.json)."""
    frame = dump if isinstance(dump, DumpFrame) else read_dump(dump)
    table = types if isinstance(types, TypeTable) else TypeTable.read(types)
    known = {t.type_id for t in table.types}
    unknown = sorted(set(frame.columns["type"].tolist()) - known)
    if unknown:
        raise ValueError(f"the dump has atom type {unknown[0]}, which the type table does not name "
                         f"(types 1-{len(table.types)}): the dump and types.json come from different decks")
    n = frame.n
    zeros = np.zeros((n, 3))
    v = frame.vectors("vx", "vy", "vz")
    w = frame.vectors("omegax", "omegay", "omegaz")
    return DumpPacking(ids=frame.columns["id"], positions_m=frame.vectors("x", "y", "z"),
                       radii_m=frame.columns["radius"].copy(),
                       materials=[table.get(int(t)).material for t in frame.columns["type"]],
                       velocities_m_s=zeros if v is None else v,
                       angular_velocities_rad_s=zeros if w is None else w,
                       box_min_m=frame.box_min_m, box_max_m=frame.box_max_m, timestep=frame.timestep)


def simulation_from_dump(dump, types, materials, *, walls=(), settings=None, with_velocities: bool = True):
    """A :class:`~soil_dem.simulation.Simulation` of a dump's state (in the dump's box, the
    walls given), e.g. to measure a heap LAMMPS computed or to go on from it in soil_dem."""
    from ..simulation import Simulation
    packing = packing_from_dump(dump, types)
    return Simulation(materials, positions_m=packing.positions_m, radii_m=packing.radii_m,
                      material=packing.materials, walls=list(walls), settings=settings,
                      velocities_m_s=packing.velocities_m_s if with_velocities else None,
                      angular_velocities_rad_s=packing.angular_velocities_rad_s if with_velocities else None,
                      domain_min_m=packing.box_min_m, domain_max_m=packing.box_max_m)
