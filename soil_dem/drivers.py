"""The two drivers of the time loop: how the phases of :mod:`soil_dem.kernels` are launched.

* :class:`SerialDriver` (``simulation.parallel = "serial"``, the deterministic mode): up to
  :data:`SERIAL_CHUNK` whole steps inside one kernel launch, every loop on one thread, every
  sum in particle order.  Bit-reproducible, and the reference the fingerprints
  (``tools/trajectory_fingerprint.py``) are taken with.
* :class:`ParallelDriver` (``"parallel"``): the phases of a step are parallel over the
  particles.  On the CPU one launch (``kernels.run_lanes``) runs every step until the next
  health check or neighbour-list build, one thread per lane of particles, the lanes meeting
  at barriers between the phases; elsewhere (or with ``SOIL_DEM_LANES=0``) a step costs two
  launches (the forces with the second half kick and the next step's first half kick and
  drift in one, ``gather_step``; the walls in the other, skipped while no wall moves).  Both
  take the same operations in the same order for every particle (the same trajectories to
  the bit), plus a neighbour-list build when anything moved more than half the skin.  No loop scatters
  into another particle's rows (see the note in :mod:`soil_dem.kernels`), so its results do
  not depend on the number of threads and are reproducible from run to run; they differ from
  the serial driver's by rounding (sums in another order), which a chaotic granular flow
  amplifies.
Both keep the same state (:mod:`soil_dem.state`) with the same meaning, so a checkpoint of
one restarts under either.  The parallel driver's own arrays are derived from the state
(and not saved): ``reverse_neighbours`` (for each particle, the list entries that name it),
``reverse_place`` (each list entry's place there), ``inbox`` (the shares its lower-id
partners leave for a particle; ``inbox_set`` marks the places filled this step),
``block_wall_loads`` (the wall rows of each block of
particles), ``reverse_bonds`` (the bonds that name a particle), ``inverse_props``
(reciprocals of radius, mass and inertia: slots ``kernels.INV_*``) and, with lanes,
``lane_blocks`` (each lane's first block) and ``lane_sync`` (the barriers' counter).
"""
from __future__ import annotations

import os

import numpy as np

from . import runtime
from .launch import BoundKernel
from .state import (
    GI_BLOCK,
    GI_HALT,
    GI_LONGEST_NEIGHBOURS,
    GI_LONGEST_REVERSE,
    GI_NEED_REBUILD,
    GI_NEIGHBOUR_OVERFLOWS,
    GI_REBUILDS,
    GI_STEP,
    GI_WALLS,
    HALT_NONE,
    SPECS,
    host_dtype,
    numpy_view,
)
from .walls import MESH, MODE_SERVO, W_OMEGA, W_VEL, WT_KIND, WT_MODE

SERIAL_CHUNK = 2000  # steps per launch of the serial driver
INBOX_MIN = 8  # places per particle inbox, grown in steps of this as the reverse lists need
INBOX_WIDTH = 7  # force (3), torque (3), rolling resistance (1) left by one partner
LAW_KERNELS = ("run_serial", "scatter_forces", "gather_step", "run_lanes")  # their last parameter: lammps_law


def lane_count() -> int:
    """Lanes of the parallel driver: one per CPU thread on the CPU, none (a launch per step)
    on other backends or with ``SOIL_DEM_LANES=0`` (for comparisons)."""
    if not runtime.on_cpu() or os.environ.get("SOIL_DEM_LANES", "") == "0":
        return 0
    return runtime.threads()


def lane_bounds(work: np.ndarray, lanes: int) -> np.ndarray:
    """The first block of each lane and the end (``lanes + 1`` values): contiguous ranges of
    blocks whose sums of ``work`` (one value per block) come as near the equal share as the
    block edges allow."""
    prefix = np.concatenate([[0.0], np.cumsum(work, dtype=np.float64)])
    goals = prefix[-1] * np.arange(1, lanes) / lanes
    after = np.clip(np.searchsorted(prefix, goals, side="left"), 1, len(prefix) - 1)
    nearer_before = goals - prefix[after - 1] < prefix[after] - goals
    cuts = np.where(nearer_before, after - 1, after)
    bounds = np.concatenate([[0], cuts, [len(work)]]).astype(np.int64)
    return np.maximum.accumulate(bounds).astype(np.int32)


def _arguments(kernel, arrays: dict) -> list:
    """The leading array arguments of ``kernel``, by parameter name."""
    import inspect
    names = []
    for param in inspect.signature(kernel.__wrapped__).parameters:
        if param not in arrays:
            break
        names.append(arrays[param])
    return names


class _Driver:
    """What both drivers hold: the engine state, the settings, the halt check, the list
    capacities, the kernels and the kernel bindings of the state's current version."""

    def __init__(self, state, settings, raise_if_halted, capacity: dict):
        self.state, self.settings, self.raise_if_halted = state, settings, raise_if_halted
        self.capacity = capacity
        from . import kernels
        self.k = kernels
        self._bound: dict = {}
        self._version = None

    def _templates(self, name: str) -> tuple:
        """The compile-time switches of kernel ``name``: for the force kernels whether some pair
        has LAMMPS's law (``jkr_convention = "lammps"``; :mod:`soil_dem.contact.law`)."""
        if name not in LAW_KERNELS:
            return ()
        from .contact.convention import LAMMPS
        from .contact.law import P_CONVENTION
        return (bool(np.any(self.state.read("pair_params")[..., P_CONVENTION] == LAMMPS)),)


class SerialDriver(_Driver):
    name = "serial"

    def _kernel(self, name):
        if self._version != self.state.version:
            # its lists cannot grow inside a launch: restore the worst-case capacities (a state
            # the parallel driver left holds lists sized to what they held)
            kn, kc = self.state["neighbours"].shape[1] - 1, self.state["contact_partners"].shape[1] - 1
            if kn < self.capacity["neighbours"] or kc < self.capacity["contacts"]:
                self.state.resize_lists(neighbours=max(kn, self.capacity["neighbours"]),
                                        contacts=max(kc, self.capacity["contacts"]))
            self._bound, self._version = {}, self.state.version
        if name not in self._bound:
            kernel = getattr(self.k, name)
            self._bound[name] = BoundKernel(kernel, self.state.args(kernel), self._templates(name))
        return self._bound[name]

    def nbytes(self) -> int:
        return 0

    def start(self) -> None:
        """Lists and forces of the initial state (the caller sets dt = 0 around this)."""
        self._kernel("rebuild")()
        self._kernel("scatter_forces")()

    def advance(self, steps: int) -> None:
        done = 0
        while done < steps:
            chunk = min(SERIAL_CHUNK, steps - done)
            self._kernel("run_serial")(chunk)
            done += chunk
            self.raise_if_halted()


class ParallelDriver(_Driver):
    name = "parallel"

    def __init__(self, state, settings, raise_if_halted, capacity: dict):
        super().__init__(state, settings, raise_if_halted, capacity)
        self.scratch: dict = {}
        self.lanes = lane_count()
        self.patience = self.k.LANE_SPIN_LIMIT  # reads of a barrier before it gives up

    # ------------------------------------------------------------------ derived arrays

    def _prepare(self) -> None:
        """(Re)build the derived arrays and the kernel bindings when the state changed."""
        if self._version == self.state.version:
            return
        import taichi as ti
        st = self.state
        n = st["x"].shape[0]
        kn = st["neighbours"].shape[1] - 1
        rows = st["wall_params"].shape[0]
        fp = ti.f64 if host_dtype(SPECS["x"]) == np.float64 else ti.f32
        block = self.k.block_size(n)
        st["globals_i"][GI_BLOCK] = block
        blocks = (n + block - 1) // block
        reverse_bonds = _reverse_bonds(st.read("bond_partners"), st["bond_state"].shape[1])
        particle_props = st.read("particle_props").astype(np.float64)
        r, m, inertia = particle_props[:, 0], particle_props[:, 1], particle_props[:, 2]
        inverse_props = np.column_stack([1.0 / r, 1.0 / m, 1.0 / m + r * r / inertia,
                                         1.0 / (inertia + m * r * r), 1.0 / inertia])
        assert inverse_props.shape[1] == self.k.INV_WIDTH
        self._fp = fp
        self.scratch = {"reverse_neighbours": ti.ndarray(ti.i32, (n, kn + 1)),
                        "reverse_place": ti.ndarray(ti.i32, (n, kn)),
                        "inverse_props": ti.ndarray(fp, inverse_props.shape),
                        "inbox": ti.ndarray(fp, (n, INBOX_MIN, INBOX_WIDTH)),
                        "inbox_set": ti.ndarray(ti.i32, (n, INBOX_MIN)),
                        "block_wall_loads": ti.ndarray(fp, (blocks * rows, 6)),
                        "reverse_bonds": ti.ndarray(ti.i32, reverse_bonds.shape)}
        if self.lanes:
            self.scratch["lane_blocks"] = ti.ndarray(ti.i32, (self.lanes + 1,))
            self.scratch["lane_sync"] = ti.ndarray(ti.i32, (2,))
            self._lane_blocks = numpy_view(self.scratch["lane_blocks"], np.int32, (self.lanes + 1,))
            self._lane_sync = numpy_view(self.scratch["lane_sync"], np.int32, (2,))
        self.scratch["reverse_bonds"].from_numpy(reverse_bonds)
        self.scratch["inverse_props"].from_numpy(inverse_props.astype(host_dtype(SPECS["x"])))
        self._bind()
        self._version = st.version
        self._bound["reverse"]()
        self._fit_inbox()
        self._balance()

    def _bind(self) -> None:
        arrays = {**{name: self.state[name] for name in SPECS}, **self.scratch}
        names = ("walls_step", "drift", "relist", "reverse", "gather_step", "health") + (
            ("run_lanes",) if self.lanes else ())
        self._bound = {name: BoundKernel(getattr(self.k, name), _arguments(getattr(self.k, name), arrays),
                                         self._templates(name))
                       for name in names}

    def _balance(self) -> None:
        """Lanes of about equal work: a block's work is its particles' list entries, plus one
        per particle (its walls, inbox and integration)."""
        if not self.lanes:
            return
        n = self.state["x"].shape[0]
        block = int(self.state.host_view("globals_i")[GI_BLOCK])
        per = self.state.host_view("neighbours")[:, 0].astype(np.int64) + 1
        blocks = (n + block - 1) // block
        work = np.add.reduceat(per, np.arange(0, blocks * block, block)) if n else np.zeros(0, np.int64)
        self._lane_blocks[:] = lane_bounds(work, self.lanes)

    def _fit_inbox(self) -> None:
        """Room in every inbox for the longest reverse list of the last build (grown, never
        shrunk, in steps of INBOX_MIN)."""
        need = int(self.state.host_view("globals_i")[GI_LONGEST_REVERSE])
        inbox = self.scratch["inbox"]
        if need > inbox.shape[1]:
            import taichi as ti
            width = INBOX_MIN * -(-need // INBOX_MIN)
            self.scratch["inbox"] = ti.ndarray(self._fp, (inbox.shape[0], width, INBOX_WIDTH))
            self.scratch["inbox_set"] = ti.ndarray(ti.i32, (inbox.shape[0], width))
            self._bind()

    def _relist(self) -> None:
        """Build the lists; grow them while they overflow, then size the lists and the
        histories to what they hold (see :meth:`_fit_lists`)."""
        globals_i = self.state.host_view("globals_i")
        while True:
            self._bound["relist"]()
            if int(globals_i[GI_NEIGHBOUR_OVERFLOWS]) == 0:
                break
            globals_i[GI_NEIGHBOUR_OVERFLOWS] = 0
            globals_i[GI_REBUILDS] = int(globals_i[GI_REBUILDS]) - 1  # the build is done again
            self._resize(neighbours=2 * (self.state["neighbours"].shape[1] - 1) + 8)
        self._fit_lists()
        self._fit_inbox()
        self._balance()

    def _fit_lists(self) -> None:
        """Capacities to fit the lists just built, with room to spare: the neighbour lists
        (and reverse lists) to the longest one, the contact histories to the longest list plus
        the analytic walls (a particle's contacts until the next build are among those), shrunk
        when they are more than twice that.  Compact lists keep what a step touches close
        together in memory (the worst-case capacities the serial driver needs are several
        times larger)."""
        globals_i = self.state.host_view("globals_i")
        longest = max(int(globals_i[GI_LONGEST_NEIGHBOURS]), int(globals_i[GI_LONGEST_REVERSE]))
        kn = self.state["neighbours"].shape[1] - 1
        if kn > 2 * longest + 16:
            self._resize(neighbours=longest + longest // 4 + 8)
            self._bound["reverse"]()
        n_walls = int(globals_i[GI_WALLS])
        walls = int(np.count_nonzero(self.state.read("wall_tags")[:n_walls, WT_KIND] != MESH))
        need = int(globals_i[GI_LONGEST_NEIGHBOURS]) + walls + 2
        kc = self.state["contact_partners"].shape[1] - 1
        if kc < need or kc > 2 * need + 8:
            self._resize(contacts=need + need // 4 + 2)

    def _resize(self, *, neighbours: int | None = None, contacts: int | None = None) -> None:
        import taichi as ti
        self.state.resize_lists(neighbours=neighbours, contacts=contacts)
        if neighbours is not None:
            n = self.state["x"].shape[0]
            self.scratch["reverse_neighbours"] = ti.ndarray(ti.i32, (n, neighbours + 1))
            self.scratch["reverse_place"] = ti.ndarray(ti.i32, (n, neighbours))
        self._version = self.state.version
        self._bind()

    def nbytes(self) -> int:
        return int(sum(nd._get_nelement() * nd._get_element_size() for nd in self.scratch.values()))

    def _walls_move(self) -> bool:
        wall_params, wall_tags = self.state.read("wall_params"), self.state.read("wall_tags")
        n_walls = len(wall_params)
        moving = (np.any(wall_params[:, W_VEL:W_VEL + 3] != 0, axis=1)
                  | np.any(wall_params[:, W_OMEGA:W_OMEGA + 3] != 0, axis=1))
        return bool(np.any(moving[:n_walls]) or np.any(wall_tags[:, WT_MODE] == MODE_SERVO))

    # ------------------------------------------------------------------ stepping

    def start(self) -> None:
        self._prepare()
        self._relist()
        self._bound["gather_step"](0)

    def advance(self, steps: int) -> None:
        if steps <= 0:
            return
        self._prepare()
        globals_i = self.state.host_view("globals_i")
        every = self.settings.check_every
        step = int(globals_i[GI_STEP])
        moving = self._walls_move()
        done = 0
        while done < steps:
            # a run of steps that ends at the next health check or at the end
            run = min(steps - done, every - step % every)
            b = self._bound
            if moving:
                b["walls_step"]()
            b["drift"]()
            if self.lanes:
                self._run_lanes(run, moving)
            else:
                for s in range(run):
                    if globals_i[GI_NEED_REBUILD]:
                        self._relist()
                        b = self._bound
                    last = s == run - 1
                    b["gather_step"](1 if last else 2)
                    if moving and not last:
                        b["walls_step"]()
            b = self._bound
            step += run
            done += run
            if step % every == 0:
                b["health"]()
            if step % every == 0 or done == steps:
                if globals_i[GI_HALT] != HALT_NONE:
                    self.raise_if_halted()
        self.raise_if_halted()

    def _run_lanes(self, run: int, moving: bool) -> None:
        """``run`` steps (the first already drifted) in launches of ``run_lanes``, each until
        the lists must be rebuilt."""
        globals_i = self.state.host_view("globals_i")
        left = run
        while left > 0:
            if globals_i[GI_NEED_REBUILD]:
                self._relist()
            before = int(globals_i[GI_STEP])
            self._lane_sync[:] = 0
            self._bound["run_lanes"](left, self.lanes, int(moving), 0, self.patience)
            if self._lane_sync[1]:
                raise RuntimeError(
                    f"the parallel driver's {self.lanes} lanes lost each other (a barrier waited for seconds: "
                    f"fewer CPU threads ran this process's kernels than it has lanes); run with "
                    f"simulation.parallel = \"serial\" or SOIL_DEM_LANES=0")
            left -= int(globals_i[GI_STEP]) - before


def _reverse_bonds(bond_partners: np.ndarray, bond_slots: int) -> np.ndarray:
    """reverse_bonds[j] = [count, codes i * bond_slots + k of the bonds (i, slot k) whose partner is j]
    in ascending order (bonds are stored by their lower-id particle)."""
    n = len(bond_partners)
    counts = bond_partners[:, 0]
    rows = np.repeat(np.arange(n), counts)
    slots = np.concatenate([np.arange(c) for c in counts]) if counts.sum() else np.zeros(0, int)
    partners = bond_partners[rows, 1 + slots] if len(rows) else np.zeros(0, int)
    codes = rows * bond_slots + slots
    per = np.bincount(partners, minlength=n) if len(partners) else np.zeros(n, int)
    out = np.zeros((n, int(per.max()) + 1 if len(partners) else 1), np.int32)  # one column: no bonds
    order = np.lexsort((codes, partners))
    partners, codes = partners[order], codes[order]
    starts = np.concatenate([[0], np.cumsum(per)[:-1]])
    position = np.arange(len(partners)) - starts[partners] if len(partners) else np.zeros(0, int)
    out[:, 0] = per
    out[partners, 1 + position] = codes
    return out


DRIVERS = {"serial": SerialDriver, "parallel": ParallelDriver}
