"""Checkpoints: files that restore a simulation bit for bit and cannot run code when read.

Format "soil_dem checkpoint", version 3: an uncompressed ``.npz`` (a zip of ``.npy``
members), read with ``allow_pickle=False``.  Its first member, ``soil_dem_checkpoint.npy``,
is the header, UTF-8 JSON stored as bytes (uint8):

    format            "soil_dem checkpoint"
    format_version    3
    soil_dem_version  the package version that wrote it
    materials         MaterialSet.to_dict(): the materials in index order, the interactions
    walls             walls.wall_to_dict() of each wall: its type and fields (a mesh with its
                      vertices and triangles, a servo with its fields)
    settings          the SimulationSpec fields
    scalars           n, started, rayleigh_time_step_s, initial_max_overlap_ratio, domain_m,
                      capacity, parallel: what the Simulation keeps besides the arrays
    time_s, step_count  for a reader (the clock itself is in the arrays)
    arrays            what each array holds, its dtype and shape, for a reader

The other members are the engine arrays (:data:`soil_dem.state.ARRAYS`) by name.  Version 2
differs only in the layout of ``contact_history``, particle-major (particles x slots) where
version 3 stores it slot-major; version 1 also in the array names (the kernels' short names of
before, ``gf``, ``hid``, ...).  :func:`read` renames (:data:`VERSION_1_NAMES`) and transposes
them, so those files still restart.
A checkpoint is written atomically and flushed to disk (:func:`soil_dem.io_utils.atomic_write`).
:func:`read` refuses, with a ValueError naming the file, an empty or foreign file ("not a
soil_dem checkpoint"), a cut or damaged one ("truncated or damaged") and a newer format
("version N not supported").
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import from_dict, to_dict
from .io_utils import atomic_write, json_default
from .materials import MaterialSet
from .settings import SimulationSpec
from .state import GF_TIME, GI_STEP, SPECS, check_indices, sizes_of
from .walls import Wall, wall_from_dict, wall_to_dict

FORMAT = "soil_dem checkpoint"
VERSION = 3
# version 1 named the arrays by the kernels' former short names
VERSION_1_NAMES = {
    "tq": "torque", "roll": "roll_resistance", "xb": "pos_at_build", "bid": "bond_partners",
    "bst": "bond_state", "bvec": "bond_loads", "brad": "bond_radius", "prop": "particle_props",
    "pint": "particle_tags", "nbr": "neighbours", "hid": "contact_partners", "hflag": "contact_touched",
    "hvec": "contact_history", "cell_count": "cell_end", "cell_idx": "cell_particles", "pair": "pair_params",
    "wf": "wall_params", "wi": "wall_tags", "wout": "wall_loads", "tv": "triangle_corners",
    "tinfo": "triangle_ids", "gf": "globals_f", "gi": "globals_i",
}
HEADER = "soil_dem_checkpoint"  # the header member (HEADER + ".npy" in the zip)
_ZIP_MAGIC = b"PK\x03\x04"
_SCALARS = ("n", "started", "rayleigh_time_step_s", "initial_max_overlap_ratio", "domain_m",
            "capacity", "parallel")


@dataclass(frozen=True)
class Saved:
    """What a checkpoint holds: the pieces a :class:`~soil_dem.simulation.Simulation` is
    assembled from."""

    materials: MaterialSet
    walls: list[Wall]
    settings: SimulationSpec
    scalars: dict
    arrays: dict[str, np.ndarray]


def write(path: str | os.PathLike, saved: Saved) -> Path:
    """Write ``saved`` to ``path`` atomically (see the module for the format)."""
    header = {
        "format": FORMAT, "format_version": VERSION, "soil_dem_version": _package_version(),
        "materials": saved.materials.to_dict(),
        "walls": [wall_to_dict(wall) for wall in saved.walls],
        "settings": to_dict(saved.settings),
        "scalars": {key: saved.scalars[key] for key in _SCALARS},
        "time_s": float(saved.arrays["globals_f"][GF_TIME]), "step_count": int(saved.arrays["globals_i"][GI_STEP]),
        "arrays": {name: {"holds": SPECS[name].holds, "dtype": str(arr.dtype), "shape": list(arr.shape)}
                   for name, arr in saved.arrays.items()},
    }
    text = json.dumps(header, indent=1, default=json_default)
    members = {HEADER: np.frombuffer(text.encode("utf-8"), np.uint8), **saved.arrays}
    return atomic_write(path, lambda stream: np.savez(stream, **members))


def read(path: str | os.PathLike) -> Saved:
    """The checkpoint at ``path``; ValueError (naming the file) for anything that is not a
    complete soil_dem checkpoint of a supported version."""
    path = Path(path)
    with open(path, "rb") as handle:  # a missing file stays a FileNotFoundError
        head = handle.read(len(_ZIP_MAGIC) + 26 + len(HEADER) + 4)
    if not head:
        raise ValueError(f"{path}: not a soil_dem checkpoint (the file is empty)")
    if not head.startswith(_ZIP_MAGIC):
        hint = (" (a pickle file: soil_dem no longer loads pickled checkpoints, which can run "
                "code when read; write the checkpoint again)" if head[:1] == b"\x80" else "")
        raise ValueError(f"{path}: not a soil_dem checkpoint{hint}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            if HEADER not in npz.files:
                raise _Foreign("a zip/npz file without a soil_dem header")
            header = _header(npz[HEADER])
            arrays = {name: npz[name] for name in npz.files if name != HEADER}
            if header["format_version"] == 1:
                arrays = {VERSION_1_NAMES.get(name, name): arr for name, arr in arrays.items()}
            if header["format_version"] <= 2 and np.ndim(arrays.get("contact_history")) == 4:
                # particle-major (particles, slots, 3, 3) before version 3
                arrays["contact_history"] = np.ascontiguousarray(np.swapaxes(arrays["contact_history"], 0, 1))
    except _Foreign as exc:
        raise ValueError(f"{path}: not a soil_dem checkpoint ({exc})") from None
    except _Unsupported as exc:
        raise ValueError(f"{path}: {exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, OSError) as exc:
        if not _written_by_us(head):
            raise ValueError(f"{path}: not a soil_dem checkpoint ({exc})") from None
        raise ValueError(f"{path}: truncated or damaged soil_dem checkpoint ({exc})") from None
    try:
        return _saved(header, arrays)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: damaged soil_dem checkpoint: {exc}") from None


class _Foreign(Exception):
    pass


class _Unsupported(ValueError):
    pass


def _written_by_us(head: bytes) -> bool:
    """The file starts with a zip entry named like our header (the first member we write)."""
    name_length = int.from_bytes(head[26:28], "little") if len(head) >= 28 else 0
    return head[30:30 + name_length] == f"{HEADER}.npy".encode() or len(head) < 30 + name_length


def _header(raw) -> dict:
    try:
        header = json.loads((raw.tobytes() if isinstance(raw, np.ndarray) else bytes(raw)).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"unreadable header: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise _Foreign(f"its header does not name the format {FORMAT!r}")
    version = header.get("format_version")
    if not (isinstance(version, int) and 1 <= version <= VERSION):
        raise _Unsupported(f"soil_dem checkpoint format version {version!r} not supported "
                           f"(this soil_dem {_package_version()} reads versions 1 to {VERSION})")
    return header


def _saved(header: dict, arrays: dict[str, np.ndarray]) -> Saved:
    settings = from_dict(SimulationSpec, header["settings"], "settings")
    materials = MaterialSet.from_dict(header["materials"], "materials")
    walls = [wall_from_dict(data, f"walls[{k}]") for k, data in enumerate(header["walls"])]
    scalars = {key: header["scalars"][key] for key in _SCALARS}
    sizes = sizes_of(arrays)
    check_indices(arrays, sizes)
    real = np.float64 if settings.precision == "f64" else np.float32
    for name, arr in arrays.items():
        if arr.dtype.kind == "f" and arr.dtype != real:
            raise ValueError(f"array {name} is {arr.dtype} in a {settings.precision} simulation")
    if scalars["n"] != sizes.particles or len(walls) > sizes.wall_rows:
        raise ValueError(f"{scalars['n']} particles and {len(walls)} walls in the header, arrays "
                         f"for {sizes.particles} particles and {sizes.wall_rows} wall rows")
    return Saved(materials, walls, settings, scalars, arrays)


def _package_version() -> str:
    from importlib import metadata
    try:
        return metadata.version("soil-dem")
    except metadata.PackageNotFoundError:
        return "unknown"
