"""Engine state: the one table of the arrays the kernels work on, and where their layouts live.

:data:`ARRAYS` lists every array: its name (the kernels' parameter, the key of
:class:`EngineState` and the checkpoint member), the element type, the shape in terms of
:class:`Sizes` and what it holds.  Allocation (:func:`zeros`), the transfer to the device
(:meth:`EngineState.from_host`), checkpoints and restarts all go through this table, and the
arguments of a kernel are looked up by its parameter names (:meth:`EngineState.args`).
``x``, ``v``, ``w``, ``f`` are the letters every DEM code uses (position, velocity, angular
velocity, force); every other array is named for what it holds.

The index layouts, each defined in one place (the named slots of an array's last axis):

=================  ==============================================  =========================
array              slots                                           defined in
=================  ==============================================  =========================
particle_props     RADIUS, MASS, INERTIA                           here
particle_tags      MAT, STATE (INACTIVE / ACTIVE / LOST / FIXED)   here
globals_f          GF_* (time step, gravity, grid, clock, bonds)   here
globals_i          GI_* (counts, grid, flags, diagnostics;         here
                   GI_HALT holds a HALT_* reason)
wall_params        W_* (geometry, motion, servo), W_WIDTH wide     :mod:`soil_dem.walls`
wall_tags          WT_KIND (PLANE / AXI / MESH), WT_MAT,           :mod:`soil_dem.walls`
                   WT_MODE (MODE_*), WT_WIDTH wide
pair_params        named columns (COLUMNS, :func:`column_index`;   :mod:`soil_dem.contact.pair_table`
                   the kernels' P_* in :mod:`soil_dem.contact.law`)
=================  ==============================================  =========================

The parallel driver's own arrays (derived from these, not saved) are described in
:mod:`soil_dem.drivers`; its per-particle reciprocals ``inverse_props`` have the slots
``INV_*`` of :mod:`soil_dem.kernels`.  The per-particle lists (``neighbours``,
``contact_partners``, ``bond_partners``) hold their count in column 0; a contact partner is
coded as a particle id (>= 0), wall k as -1 - k, mesh triangle t as -1 - GI_WALL_ROWS - t.
"""
from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass

import numpy as np

from . import runtime
from .contact import pair_table
from .walls import MESH, MODE_DISABLED, W_WIDTH, WT_KIND, WT_MAT, WT_MODE, WT_WIDTH

# particle scalar properties particle_props[i, :]
RADIUS, MASS, INERTIA = 0, 1, 2  # m, kg, kg m^2
# particle integer properties particle_tags[i, :]: material index, state
MAT, STATE = 0, 1
INACTIVE, ACTIVE, LOST, FIXED = 0, 1, 2, 3  # FIXED: feels forces, moves at its prescribed velocity

# global floats globals_f[:]
GF_DT = 0  # time step (s); 0 while the forces of the initial state are evaluated
GF_GRAVITY = 1  # gravity, 3 slots (m/s^2)
GF_SKIN = 4  # Verlet skin (m): lists are rebuilt when anything moved more than half of it
GF_CELL = 5  # grid cell size (m)
GF_DOMAIN_LO, GF_DOMAIN_HI = 6, 9  # domain corners, 3 slots each (m); a particle outside is lost
GF_TIME = 12  # simulated time (s)
GF_MAX_SPEED = 13  # a free particle faster than this (m/s) is a blow-up
GF_ROLL_DAMPING = 14  # EPSD rolling dashpot ratio
GF_REACH = 17  # largest JKR release distance (m): contacts are looked for this far beyond touching
GF_BOND_KN, GF_BOND_KT = 18, 19  # bond stiffness per unit area, normal / shear (N/m^3)
GF_BOND_SIGMA, GF_BOND_TAU = 20, 21  # critical bond stresses, normal / shear (Pa)
GF_SIZE = 24  # slots 15, 16, 22, 23 unused
# global ints globals_i[:]
GI_PARTICLES = 0  # particles
GI_GRID_DIMS = 1  # grid cells per axis, 3 slots
GI_STEP = 4  # steps taken
GI_ROLL_MODEL = 5  # contact.rolling.MODELS
GI_WALLS, GI_TRIANGLES = 6, 7  # walls, mesh triangles
GI_NEIGHBOUR_OVERFLOWS, GI_CONTACT_OVERFLOWS = 8, 9  # neighbour-list / contact-history overflows (a blow-up)
GI_LOST = 10  # particles that left the domain
GI_REBUILDS = 11  # neighbour-list builds
GI_HALT, GI_BAD_PARTICLE = 12, 13  # HALT_* reason, first offending particle
GI_CHECK_EVERY = 14  # steps between health checks
GI_NEED_REBUILD = 15  # 1: rebuild the lists before the next force evaluation
GI_NEIGHBOUR_CAP, GI_CONTACT_CAP = 16, 17  # neighbour-list and contact-history capacity per particle
GI_WALL_ROWS = 18  # wall rows: triangle t has the contact code -1 - GI_WALL_ROWS - t
GI_BROKEN_NORMAL, GI_BROKEN_SHEAR = 20, 21  # bonds broken, by mode
GI_LONGEST_REVERSE = 22  # parallel driver: the longest reverse neighbour list of the last build
GI_LONGEST_NEIGHBOURS = 23  # parallel driver: the longest neighbour list of the last build
GI_BLOCK = 19  # parallel driver: particles per block of its force loop (one set of wall rows each)
GI_SIZE = 24
HALT_NONE, HALT_NONFINITE, HALT_SPEED, HALT_OVERFLOW = 0, 1, 2, 3

REAL, INT = "real", "int32"  # element types: the run's precision (f64 or f32), 32-bit integers


@dataclass(frozen=True)
class Sizes:
    """The dimensions the array shapes are written in."""

    particles: int
    neighbours: int  # neighbour-list capacity per particle
    contacts: int  # contact-history capacity per particle
    bonds: int  # bond slots per particle (>= 1)
    cells: int  # grid cells
    materials: int
    wall_rows: int  # max(walls, 1)
    triangle_rows: int  # max(mesh triangles, 1)


@dataclass(frozen=True)
class EngineArray:
    name: str  # kernel-side name
    dtype: str  # REAL or INT
    shape: tuple  # Sizes field names (optionally "+1") or ints
    vec3: bool  # elements are 3-vectors (a trailing axis of 3 on the host)
    holds: str


ARRAYS = (
    EngineArray("x", REAL, ("particles",), True, "positions of the particle centres (m)"),
    EngineArray("v", REAL, ("particles",), True, "velocities (m/s)"),
    EngineArray("w", REAL, ("particles",), True, "angular velocities (rad/s)"),
    EngineArray("f", REAL, ("particles",), True, "total forces of the last step (N)"),
    EngineArray("torque", REAL, ("particles",), True, "total torques of the last step (N m)"),
    EngineArray("roll_resistance", REAL, ("particles",), False,
                "type A rolling resistance: sum of mu_r F R_i over the contacts (N m), applied "
                "in the kicks as a spin deceleration"),
    EngineArray("pos_at_build", REAL, ("particles",), True,
                "positions the neighbour lists were built from (m)"),
    EngineArray("bond_partners", INT, ("particles", "bonds+1"), False,
                "[bond count, partner ids]: each bond stored once, by its lower-id particle"),
    EngineArray("bond_state", INT, ("particles", "bonds"), False,
                "contact.bond INTACT / BROKEN_NORMAL / BROKEN_SHEAR"),
    EngineArray("bond_loads", REAL, ("particles", "bonds", 4), True,
                "normal force, shear force (N), twisting, bending moment (N m) on the lower-id particle"),
    EngineArray("bond_radius", REAL, ("particles", "bonds"), False, "bond radii (m)"),
    EngineArray("particle_props", REAL, ("particles", 3), False,
                "radius (m), mass (kg), moment of inertia (kg m^2): slots RADIUS, MASS, INERTIA"),
    EngineArray("particle_tags", INT, ("particles", 2), False,
                "material index, state (INACTIVE / ACTIVE / LOST / FIXED): slots MAT, STATE"),
    EngineArray("neighbours", INT, ("particles", "neighbours+1"), False,
                "[count, ids]: Verlet list of the particles j > i and triangle codes near i"),
    EngineArray("contact_partners", INT, ("particles", "contacts+1"), False,
                "[count, partner codes]: particle id >= 0, wall k -1 - k, triangle t -1 - wall rows - t"),
    EngineArray("contact_touched", INT, ("particles", "contacts"), False,
                "1 for a contact resolved in this step; the others are dropped"),
    EngineArray("contact_history", REAL, ("contacts", "particles", 3), True,
                "[slot, particle]: tangential spring (m), EPSD rolling spring (N m), last contact force on "
                "the particle (N); slot-major, so that a step, which reads the first few slots of every "
                "particle in particle order, streams through memory"),
    EngineArray("cell_end", INT, ("cells",), False,
                "end of each cell's range in cell_particles (a fill pointer while the grid is built)"),
    EngineArray("cell_start", INT, ("cells",), False, "start of each cell's range in cell_particles"),
    EngineArray("cell_particles", INT, ("particles",), False,
                "particle ids sorted by cell, ascending inside a cell"),
    EngineArray("pair_params", REAL, ("materials", "materials", pair_table.WIDTH), False,
                "contact parameters of each material pair: contact.pair_table.COLUMNS"),
    EngineArray("wall_params", REAL, ("wall_rows", W_WIDTH), False,
                "geometry, motion and servo of each wall: walls.W_*"),
    EngineArray("wall_tags", INT, ("wall_rows", WT_WIDTH), False, "kind, material, mode: walls.WT_*"),
    EngineArray("wall_loads", REAL, ("wall_rows", 6), False,
                "force (N) and torque about the wall's reference point (N m) from the particles"),
    EngineArray("triangle_corners", REAL, ("triangle_rows", 3), True,
                "current corners of every mesh triangle (m)"),
    EngineArray("triangle_ids", INT, ("triangle_rows", 4), False,
                "wall index and the three vertex ids (shared edges and vertices count once)"),
    EngineArray("globals_f", REAL, (GF_SIZE,), False, "slots GF_*: time step, clock, grid, bonds"),
    EngineArray("globals_i", INT, (GI_SIZE,), False, "slots GI_*: counts, grid, flags, diagnostics"),
)
SPECS = {spec.name: spec for spec in ARRAYS}


def host_dtype(spec: EngineArray):
    return runtime.numpy_float() if spec.dtype == REAL else np.int32


def host_shape(spec: EngineArray, sizes: Sizes) -> tuple[int, ...]:
    dims = []
    for dim in spec.shape:
        if isinstance(dim, str):
            field, _, extra = dim.partition("+")
            dim = getattr(sizes, field) + int(extra or 0)
        dims.append(dim)
    return (*dims, 3) if spec.vec3 else tuple(dims)


def zeros(sizes: Sizes) -> dict[str, np.ndarray]:
    """Every array of the table, zero, on the host."""
    return {spec.name: np.zeros(host_shape(spec, sizes), host_dtype(spec)) for spec in ARRAYS}


def sizes_of(host: dict[str, np.ndarray]) -> Sizes:
    """The sizes of a set of host arrays, after checking it against the table (names, element
    types, shapes); ValueError naming the first array that does not fit."""
    missing = [name for name in SPECS if name not in host]
    unknown = [name for name in host if name not in SPECS]
    if missing or unknown:
        raise ValueError("engine arrays: " + "; ".join(
            f"{what} {', '.join(names)}" for what, names in (("missing", missing), ("unknown", unknown))
            if names))
    found: dict[str, int] = {}
    for spec in ARRAYS:
        arr = np.asarray(host[spec.name])
        kind = "f" if spec.dtype == REAL else "i"
        if arr.dtype.kind != kind or arr.ndim != len(spec.shape) + spec.vec3:
            raise ValueError(f"engine array {spec.name} is {arr.dtype} with shape "
                             f"{arr.shape}; expected {spec.dtype} with axes {_axes(spec)}")
        for dim, length in zip(spec.shape, arr.shape):
            if isinstance(dim, str):
                field, _, extra = dim.partition("+")
                found.setdefault(field, length - int(extra or 0))
    if any(value < 0 for value in found.values()):
        raise ValueError(f"engine arrays with negative sizes: {found}")
    sizes = Sizes(**found)
    for spec in ARRAYS:
        shape = np.shape(host[spec.name])
        if shape != host_shape(spec, sizes):
            raise ValueError(f"engine array {spec.name} has shape {shape}; expected "
                             f"{host_shape(spec, sizes)} (axes {_axes(spec)})")
    return sizes


def _axes(spec: EngineArray) -> str:
    return " x ".join(map(str, spec.shape + ((3,) if spec.vec3 else ())))


def check_indices(host: dict[str, np.ndarray], sizes: Sizes) -> None:
    """Refuse host arrays whose counts and indices point outside the arrays (the kernels do
    not check bounds): a restart must not trust a file.  ValueError naming the array."""
    globals_i, n = host["globals_i"], sizes.particles

    def within(name: str, values, low: int, high: int) -> None:
        values = np.asarray(values)
        if values.size and (values.min() < low or values.max() >= high):
            raise ValueError(f"engine array {name} holds indices outside [{low}, {high})")

    expected = {GI_PARTICLES: n, GI_NEIGHBOUR_CAP: sizes.neighbours, GI_CONTACT_CAP: sizes.contacts,
                GI_WALL_ROWS: sizes.wall_rows}
    for slot, value in expected.items():
        if globals_i[slot] != value:
            raise ValueError(f"engine array globals_i slot {slot} = {globals_i[slot]}, the arrays need {value}")
    n_walls, n_tri = int(globals_i[GI_WALLS]), int(globals_i[GI_TRIANGLES])
    within("globals_i", [n_walls], 0, sizes.wall_rows + 1)
    within("globals_i", [n_tri], 0, sizes.triangle_rows + 1)
    dims = globals_i[GI_GRID_DIMS:GI_GRID_DIMS + 3]
    if dims.min() < 1 or int(np.prod(dims.astype(np.int64))) != sizes.cells or globals_i[GI_CHECK_EVERY] < 1:
        raise ValueError(f"engine array globals_i: grid {dims.tolist()} for {sizes.cells} cells")
    globals_f = host["globals_f"]
    if not (np.all(np.isfinite(globals_f)) and globals_f[GF_CELL] > 0 and np.all(np.isfinite(host["pos_at_build"]))):
        raise ValueError("engine arrays globals_f / pos_at_build: non-finite values or a grid cell <= 0")
    within("particle_tags", host["particle_tags"][:, MAT], 0, sizes.materials)
    within("particle_tags", host["particle_tags"][:, STATE], INACTIVE, FIXED + 1)
    wall_tags = host["wall_tags"][:n_walls]
    within("wall_tags", wall_tags[:, WT_KIND], 0, MESH + 1)
    within("wall_tags", wall_tags[:, WT_MAT], 0, sizes.materials)
    within("wall_tags", wall_tags[:, WT_MODE], 0, MODE_DISABLED + 1)
    within("triangle_ids", host["triangle_ids"][:n_tri, 0], 0, n_walls)
    for name, capacity in (("neighbours", sizes.neighbours), ("contact_partners", sizes.contacts),
                           ("bond_partners", sizes.bonds)):
        counts = host[name][:, 0]
        within(name, counts, 0, capacity + 1)
        codes = host[name][:, 1:][np.arange(capacity)[None, :] < counts[:, None]]
        if name == "bond_partners":  # partner ids
            within(name, codes, 0, n)
            continue
        # particle ids >= 0, wall k as -1 - k (contacts only), triangle t as -1 - wall rows - t
        within(name, codes, -sizes.wall_rows - n_tri, n)
        walls = -1 - codes[(codes < 0) & (codes >= -sizes.wall_rows)]
        within(name, walls, 0, n_walls if name == "contact_partners" else 0)
    within("cell_start", host["cell_start"], 0, n + 1)
    within("cell_end", host["cell_end"], 0, n + 1)
    within("cell_particles", host["cell_particles"], 0, max(n, 1))


def used_slots(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, slot) of every used entry of a per-particle list whose counts are ``counts``
    (the first column of ``neighbours``, ``contact_partners``, ``bond_partners``), in row order."""
    rows = np.repeat(np.arange(len(counts)), counts)
    slots = np.concatenate([np.arange(c) for c in counts]) if counts.sum() else np.zeros(0, int)
    return rows, slots


@functools.cache
def kernel_arrays(kernel) -> tuple[str, ...]:
    """Names of the state arrays a kernel takes: its leading parameters."""
    names = []
    for param in inspect.signature(kernel.__wrapped__).parameters:
        if param not in SPECS:
            break
        names.append(param)
    return tuple(names)


def numpy_view(nd, dtype, shape: tuple) -> np.ndarray:
    """A numpy view of the memory of taichi ndarray ``nd`` (CPU backend only), which keeps
    ``nd`` alive (see :meth:`EngineState.host_view`)."""
    import ctypes

    from taichi.lang import impl
    address = impl.get_runtime().prog.get_ndarray_data_ptr_as_int(nd.arr)
    dtype = np.dtype(dtype)
    buffer = (ctypes.c_byte * (dtype.itemsize * int(np.prod(shape)))).from_address(address)
    buffer.ndarray = nd  # the memory stays while the view does
    return np.frombuffer(buffer, dtype).reshape(shape)


class EngineState:
    """The arrays of :data:`ARRAYS` on the device (Taichi ndarrays), by kernel-side name."""

    def __init__(self, arrays: dict):
        self._arrays = arrays
        self.version = 0  # counts :meth:`replace` calls: kernel bindings made before are stale

    @classmethod
    def from_host(cls, host: dict[str, np.ndarray]) -> "EngineState":
        sizes_of(host)
        return cls({spec.name: _to_device(spec, host[spec.name]) for spec in ARRAYS})

    def to_host(self) -> dict[str, np.ndarray]:
        return {name: nd.to_numpy() for name, nd in self._arrays.items()}

    def __getitem__(self, name: str):
        return self._arrays[name]

    def read(self, name: str) -> np.ndarray:
        return self._arrays[name].to_numpy()

    def host_view(self, name: str):
        """Array ``name`` for element reads and writes from Python each step: on the CPU backend a
        numpy view of the ndarray's own memory (0.2 us a read, where an ndarray element read maps
        and unmaps the memory each time: 13-65 us, and TLB shootdowns on the threads running),
        elsewhere the ndarray itself.  The view keeps the ndarray alive; after :meth:`replace`
        of ``name`` ask again."""
        nd = self._arrays[name]
        if not runtime.on_cpu():
            return nd
        return numpy_view(nd, host_dtype(SPECS[name]), tuple(nd.shape) + ((3,) if SPECS[name].vec3 else ()))

    def write(self, name: str, values) -> None:
        """Overwrite an array (same shape) from host values."""
        spec = SPECS[name]
        self._arrays[name].from_numpy(np.ascontiguousarray(np.asarray(values).astype(host_dtype(spec))))

    def replace(self, name: str, values: np.ndarray) -> None:
        """Swap an array for one of another shape (e.g. more bond slots)."""
        self._arrays[name] = _to_device(SPECS[name], values)
        self.version += 1

    def resize_lists(self, *, neighbours: int | None = None, contacts: int | None = None) -> None:
        """Give the per-particle lists another capacity: the neighbour lists (``neighbours``) and
        the contact histories (``contact_partners``, ``contact_touched``, ``contact_history``);
        the used entries are kept (the caller makes sure they fit), ``globals_i`` records the
        capacities."""
        globals_i = self._arrays["globals_i"]
        plans = []
        if neighbours is not None:
            plans.append((("neighbours",), neighbours, GI_NEIGHBOUR_CAP))
        if contacts is not None:
            plans.append((("contact_partners", "contact_touched", "contact_history"), contacts, GI_CONTACT_CAP))
        for names, capacity, slot in plans:
            for name in names:
                old = self.read(name)
                axis, extra = _capacity_axis(SPECS[name])
                shape = list(old.shape)
                shape[axis] = capacity + extra
                new = np.zeros(shape, old.dtype)
                keep = (slice(None),) * axis + (slice(0, min(old.shape[axis], capacity + extra)),)
                new[keep] = old[keep]
                self.replace(name, new)
            globals_i[slot] = capacity

    def args(self, kernel) -> list:
        """The arrays ``kernel`` takes, in its parameter order."""
        return [self._arrays[name] for name in kernel_arrays(kernel)]

    def nbytes(self) -> int:
        return int(sum(nd._get_nelement() * nd._get_element_size() for nd in self._arrays.values()))


def _capacity_axis(spec: EngineArray) -> tuple[int, int]:
    """(axis, extra entries) of a per-particle list's capacity ("neighbours+1", "contacts", ...)."""
    for axis, dim in enumerate(spec.shape):
        if isinstance(dim, str) and dim.partition("+")[0] in ("neighbours", "contacts"):
            return axis, int(dim.partition("+")[2] or 0)
    raise ValueError(f"engine array {spec.name} has no list capacity axis")


def _to_device(spec: EngineArray, values: np.ndarray):
    import taichi as ti
    arr = np.ascontiguousarray(np.asarray(values).astype(host_dtype(spec)))
    if spec.vec3:
        nd = ti.ndarray(ti.math.vec3, arr.shape[:-1])
    elif spec.dtype == REAL:
        nd = ti.ndarray(ti.f64 if arr.dtype == np.float64 else ti.f32, arr.shape)
    else:
        nd = ti.ndarray(ti.i32, arr.shape)
    nd.from_numpy(arr)
    return nd
