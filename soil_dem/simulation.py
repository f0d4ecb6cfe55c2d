"""The :class:`Simulation`: owner of the state, the walls and the time loop.

    sim = Simulation(materials, positions_m=..., radii_m=..., material="soil",
                     walls=[Disk("steel", radius_m=0.1)], settings=SimulationSpec())
    sim.run(duration_s=0.5, callback=print_progress, every=1000)
    x = sim.positions()

Each step follows the order documented in :mod:`soil_dem.kernels`.  A run stops with
:class:`SimulationBlowUp` (naming the step, the particle and the likely cause) when the state
becomes non-finite or a particle exceeds ``settings.max_speed_m_s``.

The pieces: the pair-parameter table (:mod:`soil_dem.contact.pair_table`), the domain, grid
and list capacities (:mod:`soil_dem.grid`), the wall rows (:func:`soil_dem.walls.pack_walls`),
the engine arrays (:mod:`soil_dem.state`), bonds (:mod:`soil_dem.bonds`) and checkpoints
(:mod:`soil_dem.checkpoint`).  This module validates the input, builds the state from those
pieces, runs the drivers and reads the observables.
"""
from __future__ import annotations

import os
from typing import Callable

import numpy as np

from . import bonds, checkpoint, drivers, grid, runtime
from .contact.pair_table import PairTable
from .contact.rolling import MODELS as ROLLING_MODELS
from .materials import MaterialSet, rayleigh_time_step
from .settings import SimulationSpec
from .state import (
    ACTIVE,
    FIXED,
    GF_CELL,
    GF_DOMAIN_HI,
    GF_DOMAIN_LO,
    GF_DT,
    GF_GRAVITY,
    GF_MAX_SPEED,
    GF_REACH,
    GF_ROLL_DAMPING,
    GF_SKIN,
    GF_TIME,
    GI_BAD_PARTICLE,
    GI_CHECK_EVERY,
    GI_CONTACT_CAP,
    GI_CONTACT_OVERFLOWS,
    GI_GRID_DIMS,
    GI_HALT,
    GI_LOST,
    GI_NEED_REBUILD,
    GI_NEIGHBOUR_CAP,
    GI_NEIGHBOUR_OVERFLOWS,
    GI_PARTICLES,
    GI_REBUILDS,
    GI_ROLL_MODEL,
    GI_STEP,
    GI_TRIANGLES,
    GI_WALL_ROWS,
    GI_WALLS,
    HALT_NONE,
    HALT_NONFINITE,
    HALT_OVERFLOW,
    INERTIA,
    LOST,
    MASS,
    MAT,
    RADIUS,
    STATE,
    EngineState,
    Sizes,
    used_slots,
    zeros,
)
from .walls import (
    MESH,
    MODE_DISABLED,
    MODE_PRESCRIBED,
    MODE_SERVO,
    W_CENTRE,
    W_OMEGA,
    W_ORIGIN,
    W_SERVO_TARGET,
    W_VEL,
    WT_MODE,
    Wall,
    pack_walls,
    triangle_count,
)

# The fewest grains for which "auto" takes the parallel driver (with more than one CPU thread).
# Measured on 2 cores with the parallel driver's lanes (README "Engine", 2026-12-24): on two
# threads against the serial driver on one, the formed heap 1.50x at 5,000 grains and 1.55x at
# 50,000, the collapsing column 1.15x and 1.38x; whole lifting-cylinder runs 120 s against 126 s
# at 5,000 grains (no gain worth other last bits) and 247 s against 331 s at 10,000.  On one
# thread it is never faster.
PARALLEL_THRESHOLD = 10000


def uses_parallel_driver(choice: str, particles: int, threads: int) -> bool:
    """``simulation.parallel`` = ``choice`` ("auto", "serial", "parallel") for ``particles``
    grains on ``threads`` CPU threads: whether the parallel driver runs."""
    return choice == "parallel" or (choice == "auto" and threads > 1 and particles >= PARALLEL_THRESHOLD)


class SimulationBlowUp(RuntimeError):
    """The state became non-finite or ran away; the message says where and why."""


class Simulation:
    def __init__(self, materials: MaterialSet, *, positions_m, radii_m, material="soil",
                 velocities_m_s=None, angular_velocities_rad_s=None, walls: list[Wall] = (),
                 settings: SimulationSpec | None = None, domain_min_m=None, domain_max_m=None):
        settings = settings or SimulationSpec()
        runtime.init(settings.arch, settings.precision, settings.threads)
        walls = list(walls)
        x, r, mat_ids = _checked_particles(materials, positions_m, radii_m, material, walls)
        rayleigh = _checked_time_step(materials, r, mat_ids, settings)
        overlap = _max_overlap_ratio(x, r)
        pairs = PairTable.from_materials(materials, settings)
        r_min, r_max = float(r.min()), float(r.max())
        reach = pairs.contact_reach_m(r_max)  # the largest R* of any contact: a wall's, r
        skin = settings.skin_fraction * r_min
        n_triangles = triangle_count(walls)
        capacity = grid.capacities(r_min, r_max, skin, reach, len(walls), n_triangles)
        lo, hi = grid.domain(x, walls, r_max, domain_min_m, domain_max_m)
        cells = grid.grid(lo, hi, 2 * r_max + skin + reach)
        grid.check_inside(x, lo, hi)
        sizes = Sizes(particles=len(x), neighbours=capacity["neighbours"],
                      contacts=capacity["contacts"], bonds=1, cells=cells.cells,
                      materials=len(materials.materials), wall_rows=max(len(walls), 1),
                      triangle_rows=max(n_triangles, 1))
        host = zeros(sizes)
        host.update(pack_walls(walls, materials.index), pair_params=pairs.values)
        _set_particles(host, x, r, mat_ids, materials, velocities_m_s, angular_velocities_rad_s)
        _set_globals(host, settings, cells, skin, reach, capacity, len(walls), n_triangles)
        n = len(x)
        self._assemble(materials, walls, settings, EngineState.from_host(host), {
            "n": n, "started": False, "rayleigh_time_step_s": rayleigh,
            "initial_max_overlap_ratio": overlap, "domain_m": (lo, hi), "capacity": capacity,
            "parallel": uses_parallel_driver(settings.parallel, n, runtime.threads())})

    def _assemble(self, materials: MaterialSet, walls: list[Wall], settings: SimulationSpec,
                  state: EngineState, scalars: dict) -> None:
        """Attach the pieces (construction and restart)."""
        self.materials, self.walls, self.settings, self.state = materials, walls, settings, state
        self.pair_table = PairTable.from_materials(materials, settings)
        self.n = int(scalars["n"])
        self.rayleigh_time_step_s = float(scalars["rayleigh_time_step_s"])
        self.initial_max_overlap_ratio = float(scalars["initial_max_overlap_ratio"])
        self.domain_m = tuple(np.asarray(corner, float) for corner in scalars["domain_m"])
        self.capacity = {key: int(value) for key, value in scalars["capacity"].items()}
        self.parallel = bool(scalars["parallel"])
        self._started = bool(scalars["started"])
        self._driver = drivers.DRIVERS["parallel" if self.parallel else "serial"](
            state, settings, self._raise_if_halted, self.capacity)

    def _scalars(self) -> dict:
        """What :meth:`_assemble` needs besides the pieces (for checkpoints)."""
        return {"n": self.n, "started": self._started,
                "rayleigh_time_step_s": self.rayleigh_time_step_s,
                "initial_max_overlap_ratio": self.initial_max_overlap_ratio,
                "domain_m": [corner.tolist() for corner in self.domain_m],
                "capacity": dict(self.capacity), "parallel": self.parallel}

    # ------------------------------------------------------------------ running

    @property
    def driver(self) -> str:
        """"serial" (one thread, bit-reproducible) or "parallel" (see :mod:`soil_dem.drivers`)."""
        return self._driver.name

    def _start(self):
        if not self._started:
            # forces of the initial state: with dt = 0, so that no history (tangential and
            # rolling springs, bond forces) is integrated by what is not a time step
            globals_f = self.state["globals_f"]
            globals_f[GF_DT] = 0.0
            self._driver.start()
            globals_f[GF_DT] = self.settings.time_step_s
            self._started = True
            self._raise_if_halted()

    def step(self, steps: int = 1) -> None:
        """Advance ``steps`` time steps."""
        self._start()
        self._driver.advance(int(steps))

    def run(self, duration_s: float | None = None, *, steps: int | None = None,
            callback: Callable[["Simulation"], bool | None] | None = None, every: int | None = None,
            every_s: float | None = None) -> int:
        """Run for a simulated duration or a number of steps; return the steps taken.

        ``callback(sim)`` is called every ``every`` steps, or every ``every_s`` simulated
        seconds (rounded to whole steps, at least one), and at the end; returning True stops
        the run early (e.g. a settling criterion).  Default: every 1000 steps.
        """
        if (duration_s is None) == (steps is None):
            raise ValueError("give exactly one of duration_s or steps")
        if steps is None:
            if not (np.isfinite(duration_s) and duration_s >= 0):
                raise ValueError(f"duration_s = {duration_s!r} must be finite and >= 0")
            steps = int(round(duration_s / self.settings.time_step_s))
        if every is not None and every_s is not None:
            raise ValueError("give at most one of every (steps) or every_s (seconds)")
        if every_s is not None:
            if not (np.isfinite(every_s) and every_s > 0):
                raise ValueError(f"every_s = {every_s!r} must be > 0")
            every = max(1, int(round(every_s / self.settings.time_step_s)))
        every = 1000 if every is None else every
        if every < 1:
            raise ValueError("every must be >= 1")
        done = 0
        while done < steps:
            chunk = min(every, steps - done) if callback else steps - done
            self.step(chunk)
            done += chunk
            if callback is not None and callback(self):
                break
        return done

    def _raise_if_halted(self) -> None:
        globals_i = self.state.read("globals_i")
        if globals_i[GI_HALT] == HALT_NONE:
            return
        step = int(globals_i[GI_STEP])
        t = self.time_s
        if globals_i[GI_HALT] == HALT_OVERFLOW:
            raise SimulationBlowUp(
                f"step {step} (t = {t:.6g} s): contact storage overflowed (neighbour list "
                f"{globals_i[GI_NEIGHBOUR_OVERFLOWS]} times, contact history "
                f"{globals_i[GI_CONTACT_OVERFLOWS]} times; capacities "
                f"{self.capacity}); the packing is far denser or more overlapped than spheres "
                f"allow: likely time step too large or particles inserted overlapping")
        p = int(globals_i[GI_BAD_PARTICLE])
        what = "a non-finite position or velocity" if globals_i[GI_HALT] == HALT_NONFINITE else (
            f"a speed above simulation.max_speed_m_s = {self.settings.max_speed_m_s} m/s")
        fraction = self.settings.time_step_s / self.rayleigh_time_step_s
        x = self.state.read("x")[p]
        v = self.state.read("v")[p]
        raise SimulationBlowUp(
            f"simulation blew up at step {step} (t = {t:.6g} s): particle {p} at {x.tolist()} has "
            f"{what} (velocity {v.tolist()}). Likely cause: the time step "
            f"({self.settings.time_step_s:.3g} s = {fraction:.2f} x Rayleigh) is too large for the "
            f"stiffness or speeds, or particles were inserted overlapping (largest initial "
            f"overlap {100 * self.initial_max_overlap_ratio:.1f} % of a radius)")

    def set_state(self, *, positions_m=None, velocities_m_s=None, angular_velocities_rad_s=None) -> None:
        """Overwrite particle positions / velocities (e.g. to drive a quasi-static test)."""
        for name, value in (("x", positions_m), ("v", velocities_m_s), ("w", angular_velocities_rad_s)):
            if value is not None:
                arr = np.asarray(value, float).reshape(self.n, 3)
                if not np.all(np.isfinite(arr)):
                    raise ValueError(f"{name}: non-finite values")
                self.state.write(name, arr)

    def set_fixed(self, indices, fixed: bool = True, velocity_m_s=(0.0, 0.0, 0.0)) -> None:
        """Clamp particles: they exert and feel forces but move only at the prescribed
        ``velocity_m_s`` (default: held in place), e.g. the grips of a tension test.  Their
        spin is zero.  ``fixed=False`` releases them (they keep the prescribed velocity)."""
        particle_tags = self.state.read("particle_tags")
        idx = np.atleast_1d(np.asarray(indices, int))
        if np.any(particle_tags[idx, STATE] == LOST):
            raise ValueError("cannot fix a particle that left the domain")
        particle_tags[idx, STATE] = FIXED if fixed else ACTIVE
        if fixed:
            vel = np.broadcast_to(np.asarray(velocity_m_s, float), (len(idx), 3))
            if not np.all(np.isfinite(vel)):
                raise ValueError(f"velocity_m_s = {velocity_m_s!r} must be finite")
            for name, value in (("v", vel), ("w", np.zeros((len(idx), 3)))):
                arr = self.state.read(name)
                arr[idx] = value
                self.state.write(name, arr)
        self.state.write("particle_tags", particle_tags)

    # ------------------------------------------------------------------ bonds

    def form_bonds(self, *, bond_radius_m: float, normal_stiffness_n_m3: float,
                   shear_stiffness_n_m3: float, critical_normal_stress_pa: float,
                   critical_shear_stress_pa: float, contact_radius_m=None, region=None,
                   materials: tuple[str, ...] | None = None) -> int:
        """Bond every pair closer than the sum of their contact radii (default: the particle
        radii, +1 %), optionally only inside ``region`` (both centres) and between the given
        materials.  Call it at the bond-formation time; returns the number of bonds.  One
        set of bond parameters per simulation; bonds formed earlier are kept.  Refused when
        the bonds are too stiff for the time step."""
        return bonds.form_bonds(
            self.state, self.materials, self.settings, bond_radius_m=bond_radius_m,
            normal_stiffness_n_m3=normal_stiffness_n_m3, shear_stiffness_n_m3=shear_stiffness_n_m3,
            critical_normal_stress_pa=critical_normal_stress_pa,
            critical_shear_stress_pa=critical_shear_stress_pa, contact_radius_m=contact_radius_m,
            region=region, bonded_materials=materials)

    def bond_counts(self) -> dict:
        """Bonds intact and broken (by failure mode)."""
        return bonds.bond_counts(self.state)

    def bonds(self) -> dict:
        """Every bond: ``i``, ``j``, ``state`` (0 intact, 1 broken in tension/bending, 2 in
        shear/torsion) and its normal force, shear force, twisting and bending moment on i."""
        return bonds.bond_table(self.state)

    # ------------------------------------------------------------------ walls

    def _check_wall(self, index: int) -> None:
        if not 0 <= index < len(self.walls):
            raise ValueError(f"wall index {index} out of range 0..{len(self.walls) - 1}")

    def set_wall_motion(self, index: int, velocity_m_s=None, angular_velocity_rad_s=None) -> None:
        """Prescribe a wall's translation and/or rotation velocity (from the next step on)."""
        wall_params = self.state.read("wall_params")
        wall_tags = self.state.read("wall_tags")
        self._check_wall(index)
        if velocity_m_s is not None:
            if wall_tags[index, WT_MODE] == MODE_SERVO:
                raise ValueError(f"wall {index} is servo-controlled; its velocity follows the servo")
            wall_params[index, W_VEL:W_VEL + 3] = velocity_m_s
        if angular_velocity_rad_s is not None:
            wall_params[index, W_OMEGA:W_OMEGA + 3] = angular_velocity_rad_s
        self.state.write("wall_params", wall_params)

    def translate_wall(self, index: int, offset_m) -> None:
        """Shift a wall by ``offset_m`` at once, e.g. to bring a platen onto a specimen before
        loading it.  Not a motion: the wall's velocity is unchanged, and contact history is
        kept (the tangential springs grow from relative velocity only, so the jump adds none)."""
        self._check_wall(index)
        offset = np.asarray(offset_m, float).reshape(3)
        if not np.all(np.isfinite(offset)):
            raise ValueError(f"offset_m = {offset_m!r} must be finite")
        wall_params = self.state.read("wall_params")
        for col in (W_ORIGIN, W_CENTRE):
            wall_params[index, col:col + 3] += offset
        self.state.write("wall_params", wall_params)
        if self.walls[index].kind == MESH:
            globals_i = self.state.read("globals_i")
            triangle_ids = self.state.read("triangle_ids")[: int(globals_i[GI_TRIANGLES])]
            triangle_corners = self.state.read("triangle_corners")
            triangle_corners[: len(triangle_ids)][triangle_ids[:, 0] == index] += offset
            self.state.write("triangle_corners", triangle_corners)
            globals_i[GI_NEED_REBUILD] = 1
            self.state.write("globals_i", globals_i)

    def wall_enabled(self, index: int) -> bool:
        """False for a wall switched off with :meth:`set_wall_enabled`."""
        return int(self.state.read("wall_tags")[index, WT_MODE]) != MODE_DISABLED

    def set_wall_enabled(self, index: int, enabled: bool) -> None:
        """Disable a wall (e.g. pull the funnel's shutter) or enable it again."""
        wall_tags = self.state.read("wall_tags")
        own_mode = MODE_SERVO if self.walls[index].servo is not None else MODE_PRESCRIBED
        wall_tags[index, WT_MODE] = own_mode if enabled else MODE_DISABLED
        self.state.write("wall_tags", wall_tags)

    def set_servo_target(self, index: int, target_force_n: float) -> None:
        wall_params = self.state.read("wall_params")
        if self.state.read("wall_tags")[index, WT_MODE] != MODE_SERVO:
            raise ValueError(f"wall {index} has no servo")
        wall_params[index, W_SERVO_TARGET] = target_force_n
        self.state.write("wall_params", wall_params)

    def wall_forces(self) -> np.ndarray:
        """(walls, 6): force (N) and torque about the wall's reference point (N m) that the
        particles exerted on each wall in the last step."""
        return self.state.read("wall_loads")[: len(self.walls)].copy()

    def wall_state(self) -> np.ndarray:
        """(walls, 28) raw wall rows: origin 0:3, axis 3:6, velocity 10:13, centre 16:19 ..."""
        return self.state.read("wall_params")[: len(self.walls)].copy()

    def wall_meshes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The walls' current triangle meshes (for drawing)."""
        rows = self.wall_state()
        triangle_corners = self.state.read("triangle_corners")
        triangle_ids = self.state.read("triangle_ids")[: int(self.state["globals_i"][GI_TRIANGLES])]
        out = []
        for idx, wall in enumerate(self.walls):
            if wall.kind == MESH:
                sel = triangle_ids[:, 0] == idx
                verts = triangle_corners[: len(sel)][sel].reshape(-1, 3)
                out.append((verts, np.arange(len(verts)).reshape(-1, 3)))
            else:
                out.append(wall.draw_mesh(rows[idx]))
        return out

    # ------------------------------------------------------------------ state out

    @property
    def time_s(self) -> float:
        return float(self.state["globals_f"][GF_TIME])

    @property
    def step_count(self) -> int:
        return int(self.state["globals_i"][GI_STEP])

    def _get(self, name):
        return self.state.read(name).astype(float)

    def positions(self) -> np.ndarray:
        return self._get("x")

    def velocities(self) -> np.ndarray:
        return self._get("v")

    def angular_velocities(self) -> np.ndarray:
        return self._get("w")

    def forces(self) -> np.ndarray:
        return self._get("f")

    def torques(self) -> np.ndarray:
        return self._get("torque")

    def radii(self) -> np.ndarray:
        return self._get("particle_props")[:, RADIUS]

    def masses(self) -> np.ndarray:
        return self._get("particle_props")[:, MASS]

    def material_ids(self) -> np.ndarray:
        return self.state.read("particle_tags")[:, MAT].copy()

    def active(self) -> np.ndarray:
        """True for particles still simulated, free or clamped (False: left the domain)."""
        state = self.state.read("particle_tags")[:, STATE]
        return (state == ACTIVE) | (state == FIXED)

    def fixed(self) -> np.ndarray:
        """True for clamped particles (:meth:`set_fixed`)."""
        return self.state.read("particle_tags")[:, STATE] == FIXED

    @property
    def lost_count(self) -> int:
        return int(self.state["globals_i"][GI_LOST])

    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy of the free particles (J; clamped ones,
        moving at a prescribed velocity, are left out)."""
        particle_props = self._get("particle_props")
        act = self.active() & ~self.fixed()
        v, w = self.velocities()[act], self.angular_velocities()[act]
        return float(0.5 * np.sum(particle_props[act, MASS] * np.sum(v * v, axis=1))
                     + 0.5 * np.sum(particle_props[act, INERTIA] * np.sum(w * w, axis=1)))

    def contacts(self) -> dict[str, np.ndarray]:
        """Current contacts: ``i``, ``partner`` (particle id, or -1 - wall index for walls,
        or a triangle code), ``is_wall`` and the ``force_n`` (3-vector on particle i)."""
        contact_partners = self.state.read("contact_partners")
        contact_history = self.state.read("contact_history")
        rows, slots = used_slots(contact_partners[:, 0])
        partner = contact_partners[rows, 1 + slots]
        wcap = int(self.state["globals_i"][GI_WALL_ROWS])
        wall_of = np.where(partner >= -wcap, -1 - partner, -1)
        if np.any(partner < -wcap):  # triangles -> their mesh wall
            triangle_ids = self.state.read("triangle_ids")
            tri = -1 - wcap - partner[partner < -wcap]
            wall_of[partner < -wcap] = triangle_ids[tri, 0]
        return {"i": rows, "partner": np.where(partner >= 0, partner, -1 - wall_of),
                "is_wall": partner < 0, "force_n": contact_history[slots, rows, 2].astype(float)}

    def memory_bytes(self) -> dict[str, int]:
        """Bytes held on the device: ``state`` (the engine arrays, what a checkpoint saves) and
        ``driver`` (the parallel driver's own arrays, derived from the state)."""
        return {"state": self.state.nbytes(), "driver": self._driver.nbytes()}

    def contact_count(self) -> int:
        return int(self.state.read("contact_partners")[:, 0].sum())

    def stats(self) -> dict:
        globals_i = self.state.read("globals_i")
        return {**runtime.describe(), "steps": int(globals_i[GI_STEP]), "rebuilds": int(globals_i[GI_REBUILDS]),
                "lost": int(globals_i[GI_LOST]), "contacts": self.contact_count(),
                "parallel": self.parallel, "driver": self.driver, "capacity": dict(self.capacity),
                "lists": {"neighbours": self.state["neighbours"].shape[1] - 1,
                          "contacts": self.state["contact_partners"].shape[1] - 1}}

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self, path: str | os.PathLike) -> None:
        """Write the complete state atomically (:mod:`soil_dem.checkpoint`: a JSON header and
        the arrays, no pickles); :meth:`restart` continues bit-identically."""
        self._start()
        checkpoint.write(path, checkpoint.Saved(self.materials, self.walls, self.settings,
                                                self._scalars(), self.state.to_host()))

    @classmethod
    def restart(cls, path: str | os.PathLike) -> "Simulation":
        """The simulation a :meth:`checkpoint` wrote; ValueError naming the file for an empty,
        foreign, truncated, damaged or newer-format file."""
        saved = checkpoint.read(path)
        runtime.init(saved.settings.arch, saved.settings.precision, saved.settings.threads)
        sim = cls.__new__(cls)
        sim._assemble(saved.materials, saved.walls, saved.settings,
                      EngineState.from_host(saved.arrays), saved.scalars)
        return sim


# ---------------------------------------------------------------------- construction pieces


def _checked_particles(materials: MaterialSet, positions_m, radii_m, material, walls):
    """(positions, radii, material ids) after checking them and that every pair of a
    particle material with the particle and wall materials has an interaction."""
    x = np.asarray(positions_m, float).reshape(-1, 3)
    r = np.asarray(radii_m, float).reshape(-1)
    n = len(x)
    if n == 0:
        raise ValueError("a simulation needs at least one particle")
    if r.shape != (n,):
        raise ValueError(f"radii_m has {r.size} entries for {n} particles")
    if np.any(~np.isfinite(r)) or np.any(r <= 0):
        bad = int(np.flatnonzero(~(r > 0))[0])
        raise ValueError(f"radii_m[{bad}] = {r[bad]!r}: particle radii must be > 0")
    if not np.all(np.isfinite(x)):
        raise ValueError("positions_m contains non-finite values")
    names = [material] * n if isinstance(material, str) else list(material)
    if len(names) != n:
        raise ValueError(f"material has {len(names)} entries for {n} particles")
    mat_ids = np.array([materials.index(m) for m in names], np.int32)
    partners = set(names) | {w.material for w in walls}
    for a in set(names):
        for b in partners:
            materials.interaction(a, b)
    return x, r, mat_ids


def _checked_time_step(materials: MaterialSet, r: np.ndarray, mat_ids: np.ndarray,
                       settings: SimulationSpec) -> float:
    """The Rayleigh time step of the smallest particle of each material (s); a time step
    above ``max_rayleigh_fraction`` of it is refused unless forced."""
    rayleigh = min(rayleigh_time_step(float(r[mat_ids == k].min()), materials.materials[name])
                   for k, name in enumerate(materials.materials) if np.any(mat_ids == k))
    fraction = settings.time_step_s / rayleigh
    if fraction > settings.max_rayleigh_fraction and not settings.force_time_step:
        raise ValueError(
            f"simulation.time_step_s = {settings.time_step_s:.3g} s is {fraction:.2f} x the "
            f"Rayleigh time step {rayleigh:.3g} s; allowed up to "
            f"{settings.max_rayleigh_fraction} x (set force_time_step = true to override)")
    return rayleigh


def _set_particles(host: dict, x, r, mat_ids, materials: MaterialSet, velocities_m_s,
                   angular_velocities_rad_s) -> None:
    n = len(x)
    mats = list(materials.materials.values())
    mass = np.array([mats[i].density_kg_m3 for i in mat_ids]) * 4.0 / 3.0 * np.pi * r**3
    host["x"][:] = x
    host["pos_at_build"][:] = x
    for name, value in (("v", velocities_m_s), ("w", angular_velocities_rad_s)):
        if value is not None:
            host[name][:] = np.asarray(value, float).reshape(n, 3)
    host["particle_props"][:] = np.column_stack([r, mass, 0.4 * mass * r**2])
    host["particle_tags"][:, MAT] = mat_ids
    host["particle_tags"][:, STATE] = ACTIVE


def _set_globals(host: dict, settings: SimulationSpec, cells: grid.Grid, skin: float,
                 reach: float, capacity: dict, n_walls: int, n_triangles: int) -> None:
    globals_f, globals_i = host["globals_f"], host["globals_i"]
    globals_f[GF_DT] = settings.time_step_s
    globals_f[GF_GRAVITY:GF_GRAVITY + 3] = settings.gravity_m_s2
    globals_f[GF_SKIN] = skin
    globals_f[GF_CELL] = cells.cell_m
    globals_f[GF_DOMAIN_LO:GF_DOMAIN_LO + 3] = cells.lo_m
    globals_f[GF_DOMAIN_HI:GF_DOMAIN_HI + 3] = cells.hi_m
    globals_f[GF_MAX_SPEED] = settings.max_speed_m_s
    globals_f[GF_ROLL_DAMPING] = settings.rolling_damping_ratio
    globals_f[GF_REACH] = reach
    globals_i[GI_PARTICLES] = len(host["x"])
    globals_i[GI_GRID_DIMS:GI_GRID_DIMS + 3] = cells.dims
    globals_i[GI_ROLL_MODEL] = ROLLING_MODELS[settings.rolling_model]
    globals_i[GI_WALLS] = n_walls
    globals_i[GI_TRIANGLES] = n_triangles
    globals_i[GI_NEIGHBOUR_CAP], globals_i[GI_CONTACT_CAP] = capacity["neighbours"], capacity["contacts"]
    globals_i[GI_WALL_ROWS] = max(n_walls, 1)
    globals_i[GI_CHECK_EVERY] = settings.check_every
    globals_i[GI_BAD_PARTICLE] = np.iinfo(np.int32).max


def _max_overlap_ratio(x: np.ndarray, r: np.ndarray) -> float:
    """Largest overlap between two particles, as a fraction of the smaller radius."""
    from scipy.spatial import cKDTree
    if len(x) < 2:
        return 0.0
    tree = cKDTree(x)
    pairs = tree.query_pairs(2 * float(r.max()), output_type="ndarray")
    if len(pairs) == 0:
        return 0.0
    dist = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    overlap = r[pairs[:, 0]] + r[pairs[:, 1]] - dist
    ratio = overlap / np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])
    return float(max(0.0, ratio.max()))
