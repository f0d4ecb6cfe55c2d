"""The :class:`Simulation`: owner of the state, the walls and the time loop.

    sim = Simulation(materials, positions_m=..., radii_m=..., material="soil",
                     walls=[Disk("steel", radius_m=0.1)], settings=SimulationSettings())
    sim.run(duration_s=0.5, callback=print_progress, every=1000)
    x = sim.positions()

Each step follows the order documented in :mod:`soil_dem.kernels`.  A run stops with
:class:`SimulationBlowUp` (naming the step, the particle and the likely cause) when the state
becomes non-finite or a particle exceeds ``settings.max_speed_m_s``.
"""
from __future__ import annotations

import math
import os
import pickle
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from . import runtime
from .contact.pair_table import PairTable
from .contact.rolling import MODELS as ROLLING_MODELS
from .materials import MaterialSet, rayleigh_time_step
from .settings import SimulationSettings
from .walls import (MESH, MODE_DISABLED, MODE_PRESCRIBED, MODE_SERVO, W_FLOATS, W_INTS, W_OMEGA,
                    W_VEL, Wall)

PARALLEL_THRESHOLD = 20_000  # particles; below it one-thread multi-step launches are faster
SERIAL_CHUNK = 2000  # steps per launch when no callback asks for less


class SimulationBlowUp(RuntimeError):
    """The state became non-finite or ran away; the message says where and why."""


class Simulation:
    def __init__(self, materials: MaterialSet, *, positions_m, radii_m, material="soil",
                 velocities_m_s=None, angular_velocities_rad_s=None, walls: list[Wall] = (),
                 settings: SimulationSettings | None = None, domain_min_m=None, domain_max_m=None):
        self.settings = settings or SimulationSettings()
        runtime.init(self.settings.arch, self.settings.precision)
        from . import kernels  # imported after ti.init
        self._k = kernels
        self.materials = materials
        self.walls = list(walls)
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
        mat_names = [material] * n if isinstance(material, str) else list(material)
        if len(mat_names) != n:
            raise ValueError(f"material has {len(mat_names)} entries for {n} particles")
        mat_ids = np.array([materials.index(m) for m in mat_names], np.int32)
        self._check_pairs(set(mat_names))
        self.rayleigh_time_step_s = min(
            rayleigh_time_step(float(r[mat_ids == k].min()), materials.materials[name])
            for k, name in enumerate(materials.materials) if np.any(mat_ids == k))
        fraction = self.settings.time_step_s / self.rayleigh_time_step_s
        if fraction > self.settings.max_rayleigh_fraction and not self.settings.force_time_step:
            raise ValueError(
                f"simulation.time_step_s = {self.settings.time_step_s:.3g} s is {fraction:.2f} x the "
                f"Rayleigh time step {self.rayleigh_time_step_s:.3g} s; allowed up to "
                f"{self.settings.max_rayleigh_fraction} x (set force_time_step = true to override)")
        self.initial_max_overlap_ratio = _max_overlap_ratio(x, r)
        self.n = n
        self._build_arrays(x, r, mat_ids, velocities_m_s, angular_velocities_rad_s,
                           domain_min_m, domain_max_m)
        self._started = False

    # ------------------------------------------------------------------ construction

    def _check_pairs(self, particle_materials: set[str]) -> None:
        names = set(particle_materials) | {w.material for w in self.walls}
        for a in particle_materials:
            for b in names:
                self.materials.interaction(a, b)

    def _build_arrays(self, x, r, mat_ids, vel, omega, dmin, dmax):
        import taichi as ti
        k = self._k
        s = self.settings
        fdt = runtime.numpy_float()
        n = self.n
        mats = list(self.materials.materials.values())
        dens = np.array([mats[i].density_kg_m3 for i in mat_ids])
        mass = dens * 4.0 / 3.0 * np.pi * r**3
        prop = np.column_stack([r, mass, 0.4 * mass * r**2])
        self.pair_table = PairTable.from_materials(self.materials)
        pair = self.pair_table.values
        # walls see R* = r, the largest effective radius of any contact
        reach = self.pair_table.contact_reach_m(r.max())
        # walls and triangles
        wall_rows = [w.rows(self.materials.index(w.material)) for w in self.walls]
        nw = len(self.walls)
        wf = np.zeros((max(nw, 1), W_FLOATS))
        wi = np.zeros((max(nw, 1), W_INTS), np.int32)
        tris, tinfo = [], []
        vbase = 0
        for idx, (wall, (rf, ri)) in enumerate(zip(self.walls, wall_rows)):
            wf[idx], wi[idx] = rf, ri
            if wall.kind == MESH:
                tris.append(wall.vertices_m[wall.triangles])
                tinfo.append(np.column_stack([np.full(len(wall.triangles), idx), wall.triangles + vbase,
                                              np.zeros(len(wall.triangles), int)]))
                vbase += len(wall.vertices_m)
        tv = np.concatenate(tris) if tris else np.zeros((1, 3, 3))
        tinfo_arr = np.concatenate(tinfo).astype(np.int32) if tinfo else np.zeros((1, 4), np.int32)
        ntri = sum(len(t) for t in tris)
        # capacities
        r_min, r_max = float(r.min()), float(r.max())
        skin = s.skin_fraction * r_min
        cut = 2 * r_max + skin + reach
        ratio = r_max / r_min
        kn = int(math.ceil(0.74 * ((ratio + 2 + (skin + reach) / r_min) ** 3 - ratio**3))) + 4
        alpha = math.asin(1.0 / (ratio + 1.0))
        kc = int(math.ceil(0.82 * 2.0 / (1.0 - math.cos(alpha)))) + min(nw, 8) + 6
        if ntri:
            kn += 16
            kc += 4
        # domain and grid
        lo, hi = self._domain(x, r_max, dmin, dmax)
        dims = np.maximum(1, np.floor((hi - lo) / cut).astype(int))
        if np.prod(dims.astype(float)) > 6e7:
            raise ValueError(f"the domain {lo.tolist()} - {hi.tolist()} m needs {int(np.prod(dims))} "
                             "grid cells; give a smaller domain_min_m / domain_max_m")
        cell = float(np.min((hi - lo) / dims))
        cell = max(cell, cut)
        dims = np.maximum(1, np.floor((hi - lo) / cell).astype(int))
        self.domain_m = (lo, hi)
        self.capacity = {"neighbours": kn, "contacts": kc}
        gf = np.zeros(k.G_SIZE)
        gf[k.G_DT] = s.time_step_s
        gf[k.G_GRAV:k.G_GRAV + 3] = s.gravity_m_s2
        gf[k.G_SKIN] = skin
        gf[k.G_CELL] = cell
        gf[k.G_LO:k.G_LO + 3] = lo
        gf[k.G_HI:k.G_HI + 3] = hi
        gf[k.G_VMAX] = s.max_speed_m_s
        gf[k.G_ROLL_DAMP] = s.rolling_damping_ratio
        gf[k.G_REACH] = reach
        gi = np.zeros(k.I_SIZE, np.int32)
        gi[k.I_N] = n
        gi[k.I_DIMS:k.I_DIMS + 3] = dims
        gi[k.I_ROLL_MODEL] = ROLLING_MODELS[s.rolling_model]
        gi[k.I_NWALL] = nw
        gi[k.I_NTRI] = ntri
        gi[k.I_KN], gi[k.I_KC] = kn, kc
        gi[k.I_WCAP] = max(nw, 1)
        gi[k.I_CHECK_EVERY] = s.check_every
        gi[k.I_BAD] = np.iinfo(np.int32).max
        pint = np.column_stack([mat_ids, np.full(n, k.ACTIVE)]).astype(np.int32)
        inside = np.all((x >= lo) & (x <= hi), axis=1)
        if not inside.all():
            bad = int(np.flatnonzero(~inside)[0])
            raise ValueError(f"particle {bad} at {x[bad].tolist()} lies outside the domain "
                             f"{lo.tolist()} - {hi.tolist()} m")
        vec = ti.math.vec3
        ncell = int(np.prod(dims))
        zeros3 = np.zeros((n, 3))
        host = {
            "x": x, "v": zeros3 if vel is None else np.asarray(vel, float).reshape(n, 3),
            "w": zeros3 if omega is None else np.asarray(omega, float).reshape(n, 3),
            "f": zeros3, "tq": zeros3, "roll": np.zeros(n), "xb": x,
            "bid": np.zeros((n, 2), np.int32), "bst": np.zeros((n, 1), np.int32),
            "bvec": np.zeros((n, 1, 4, 3)), "brad": np.zeros((n, 1)), "prop": prop, "pint": pint,
            "nbr": np.zeros((n, kn + 1), np.int32), "hid": np.zeros((n, kc + 1), np.int32),
            "hflag": np.zeros((n, kc), np.int32), "hvec": np.zeros((n, kc, 3, 3)),
            "cell_count": np.zeros(ncell, np.int32), "cell_start": np.zeros(ncell, np.int32),
            "cell_idx": np.zeros(n, np.int32), "pair": pair, "wf": wf, "wi": wi,
            "wout": np.zeros((max(nw, 1), 6)), "tv": tv, "tinfo": tinfo_arr, "gf": gf, "gi": gi,
        }
        self.a = {}
        for name, arr in host.items():
            arr = np.ascontiguousarray(arr)
            if arr.dtype.kind == "f":
                arr = arr.astype(fdt)
                vec_dims = 1 if name in ("x", "v", "w", "f", "tq", "xb") else (
                    2 if name == "tv" else 3 if name in ("hvec", "bvec") else 0)
                if vec_dims:
                    nd = ti.ndarray(vec, arr.shape[:-1])
                else:
                    nd = ti.ndarray(ti.f64 if fdt == np.float64 else ti.f32, arr.shape)
            else:
                nd = ti.ndarray(ti.i32, arr.shape)
            nd.from_numpy(arr)
            self.a[name] = nd
        parallel = s.parallel == "parallel" or (s.parallel == "auto" and n >= PARALLEL_THRESHOLD)
        self.parallel = parallel

    def _domain(self, x, r_max, dmin, dmax):
        if dmin is not None and dmax is not None:
            lo, hi = np.asarray(dmin, float), np.asarray(dmax, float)
            if np.any(hi <= lo):
                raise ValueError("domain_max_m must exceed domain_min_m in every axis")
            return lo, hi
        points = [x]
        for wall in self.walls:
            verts, _ = wall.draw_mesh()
            points.append(np.asarray(verts))
        allp = np.vstack(points)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        pad = 0.05 * (hi - lo).max() + 4 * r_max
        lo, hi = lo - pad, hi + pad
        if dmin is not None:
            lo = np.asarray(dmin, float)
        if dmax is not None:
            hi = np.asarray(dmax, float)
        return lo, hi

    # ------------------------------------------------------------------ running

    def _args(self, *names):
        return [self.a[name] for name in names]

    _SERIAL = ("x", "v", "w", "f", "tq", "roll", "bid", "bst", "bvec", "brad", "xb", "prop", "pint", "nbr", "hid", "hflag", "hvec",
               "cell_count", "cell_start", "cell_idx", "pair", "wf", "wi", "wout", "tv", "tinfo",
               "gf", "gi")
    _STEP_A = ("x", "v", "w", "f", "tq", "roll", "xb", "prop", "pint", "wf", "wi", "wout", "tv", "tinfo",
               "gf", "gi")
    _REBUILD = ("x", "xb", "prop", "pint", "nbr", "cell_count", "cell_start", "cell_idx", "wf",
                "tv", "gf", "gi")
    _STEP_B = ("x", "v", "w", "f", "tq", "roll", "bid", "bst", "bvec", "brad", "prop", "pint", "nbr", "hid", "hflag", "hvec", "pair",
               "wf", "wi", "wout", "tv", "tinfo", "gf", "gi")

    def _start(self):
        if not self._started:
            self._k.rebuild(*self._args(*self._REBUILD))
            # forces of the initial state: with dt = 0, so that no history (tangential and
            # rolling springs, bond forces) is integrated by what is not a time step
            gf = self.a["gf"]
            gf[self._k.G_DT] = 0.0
            self._k.step_b(*self._args(*self._STEP_B), 0, 0)
            gf[self._k.G_DT] = self.settings.time_step_s
            self._started = True
            self._raise_if_halted()

    def step(self, steps: int = 1) -> None:
        """Advance ``steps`` time steps."""
        self._start()
        k = self._k
        if not self.parallel:
            done = 0
            while done < steps:
                chunk = min(SERIAL_CHUNK, steps - done)
                k.run_serial(*self._args(*self._SERIAL), chunk)
                done += chunk
                self._raise_if_halted()
            return
        gi = self.a["gi"]
        every = self.settings.check_every
        for _ in range(steps):
            k.step_a(*self._args(*self._STEP_A))
            if gi[k.I_NEED_REBUILD]:
                k.rebuild(*self._args(*self._REBUILD))
            check = int((gi[k.I_STEP] + 1) % every == 0)
            k.step_b(*self._args(*self._STEP_B), 1, check)
            if check:
                self._raise_if_halted()

    def run(self, duration_s: float | None = None, *, steps: int | None = None,
            callback: Callable[["Simulation"], bool | None] | None = None, every: int = 1000) -> int:
        """Run for a simulated duration or a number of steps; return the steps taken.

        ``callback(sim)`` is called every ``every`` steps (and at the end); returning True
        stops the run early (e.g. a settling criterion).
        """
        if (duration_s is None) == (steps is None):
            raise ValueError("give exactly one of duration_s or steps")
        if steps is None:
            steps = int(round(duration_s / self.settings.time_step_s))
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
        k = self._k
        gi = self.a["gi"].to_numpy()
        if gi[k.I_HALT] == k.HALT_NONE:
            return
        step = int(gi[k.I_STEP])
        t = self.time_s
        if gi[k.I_HALT] == k.HALT_OVERFLOW:
            raise SimulationBlowUp(
                f"step {step} (t = {t:.6g} s): contact storage overflowed (neighbour list "
                f"{gi[k.I_OVF_NBR]} times, contact history {gi[k.I_OVF_HIST]} times; capacities "
                f"{self.capacity}); the packing is far denser or more overlapped than spheres "
                f"allow: likely time step too large or particles inserted overlapping")
        p = int(gi[k.I_BAD])
        what = "a non-finite position or velocity" if gi[k.I_HALT] == k.HALT_NONFINITE else (
            f"a speed above simulation.max_speed_m_s = {self.settings.max_speed_m_s} m/s")
        fraction = self.settings.time_step_s / self.rayleigh_time_step_s
        x = self.a["x"].to_numpy()[p]
        v = self.a["v"].to_numpy()[p]
        raise SimulationBlowUp(
            f"simulation blew up at step {step} (t = {t:.6g} s): particle {p} at {x.tolist()} has "
            f"{what} (velocity {v.tolist()}). Likely cause: the time step "
            f"({self.settings.time_step_s:.3g} s = {fraction:.2f} x Rayleigh) is too large for the "
            f"stiffness or speeds, or particles were inserted overlapping (largest initial "
            f"overlap {100 * self.initial_max_overlap_ratio:.1f} % of a radius)")

    def set_state(self, *, positions_m=None, velocities_m_s=None, angular_velocities_rad_s=None) -> None:
        """Overwrite particle positions / velocities (e.g. to drive a quasi-static test)."""
        fdt = runtime.numpy_float()
        for name, value in (("x", positions_m), ("v", velocities_m_s), ("w", angular_velocities_rad_s)):
            if value is not None:
                arr = np.asarray(value, float).reshape(self.n, 3)
                if not np.all(np.isfinite(arr)):
                    raise ValueError(f"{name}: non-finite values")
                self.a[name].from_numpy(np.ascontiguousarray(arr.astype(fdt)))

    def set_fixed(self, indices, fixed: bool = True, velocity_m_s=(0.0, 0.0, 0.0)) -> None:
        """Clamp particles: they exert and feel forces but move only at the prescribed
        ``velocity_m_s`` (default: held in place), e.g. the grips of a tension test.  Their
        spin is zero.  ``fixed=False`` releases them (they keep the prescribed velocity)."""
        pint = self.a["pint"].to_numpy()
        idx = np.atleast_1d(np.asarray(indices, int))
        state = pint[idx, 1]
        if np.any(state == self._k.LOST):
            raise ValueError("cannot fix a particle that left the domain")
        pint[idx, 1] = self._k.FIXED if fixed else self._k.ACTIVE
        if fixed:
            vel = np.broadcast_to(np.asarray(velocity_m_s, float), (len(idx), 3))
            if not np.all(np.isfinite(vel)):
                raise ValueError(f"velocity_m_s = {velocity_m_s!r} must be finite")
            for name, value in (("v", vel), ("w", np.zeros((len(idx), 3)))):
                arr = self.a[name].to_numpy()
                arr[idx] = value
                self.a[name].from_numpy(arr)
        self.a["pint"].from_numpy(pint)

    # ------------------------------------------------------------------ bonds

    def form_bonds(self, *, bond_radius_m: float, normal_stiffness_n_m3: float,
                   shear_stiffness_n_m3: float, critical_normal_stress_pa: float,
                   critical_shear_stress_pa: float, contact_radius_m=None, region=None,
                   materials: tuple[str, ...] | None = None) -> int:
        """Bond every pair closer than the sum of their contact radii (default: the particle
        radii, +1 %), optionally only inside ``region`` (both centres) and between the given
        materials.  Call it at the bond-formation time; returns the number of bonds.  One
        set of bond parameters per simulation; bonds formed earlier are kept."""
        from scipy.spatial import cKDTree
        for key, value in (("bond_radius_m", bond_radius_m), ("normal_stiffness_n_m3", normal_stiffness_n_m3),
                           ("shear_stiffness_n_m3", shear_stiffness_n_m3),
                           ("critical_normal_stress_pa", critical_normal_stress_pa),
                           ("critical_shear_stress_pa", critical_shear_stress_pa)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"bonds.{key} = {value!r} must be > 0")
        x, r = self.positions(), self.radii()
        state = self.a["pint"].to_numpy()
        ok = (state[:, 1] == self._k.ACTIVE) | (state[:, 1] == self._k.FIXED)
        if region is not None:
            ok &= region.contains(x, 0.0)
        if materials is not None:
            ids = [self.materials.index(name) for name in materials]
            ok &= np.isin(state[:, 0], ids)
        reach = r * 1.01 if contact_radius_m is None else np.broadcast_to(
            np.asarray(contact_radius_m, float), r.shape)
        pairs = cKDTree(x).query_pairs(2 * float(reach.max()), output_type="ndarray")
        if len(pairs):
            pairs = np.sort(pairs, axis=1)
            dist = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
            pairs = pairs[(dist < reach[pairs[:, 0]] + reach[pairs[:, 1]]) & ok[pairs[:, 0]] & ok[pairs[:, 1]]]
        self._check_bond_time_step(pairs, bond_radius_m, max(normal_stiffness_n_m3, shear_stiffness_n_m3))
        bid, bst = self.a["bid"].to_numpy(), self.a["bst"].to_numpy()
        bvec, brad = self.a["bvec"].to_numpy(), self.a["brad"].to_numpy()
        existing = {(i, int(bid[i, 1 + k])) for i in range(self.n) for k in range(bid[i, 0])}
        lists = [[(int(bid[i, 1 + k]), bst[i, k], bvec[i, k], brad[i, k]) for k in range(bid[i, 0])]
                 for i in range(self.n)]
        added = 0
        for i, j in pairs:
            if (int(i), int(j)) not in existing:
                lists[i].append((int(j), 0, np.zeros((4, 3)), bond_radius_m))
                added += 1
        cap = max(1, max(len(b) for b in lists))
        new_bid = np.zeros((self.n, cap + 1), np.int32)
        new_bst = np.zeros((self.n, cap), np.int32)
        new_bvec = np.zeros((self.n, cap, 4, 3))
        new_brad = np.zeros((self.n, cap))
        for i, items in enumerate(lists):
            new_bid[i, 0] = len(items)
            for k, (j, s, vec, rad) in enumerate(items):
                new_bid[i, 1 + k], new_bst[i, k], new_bvec[i, k], new_brad[i, k] = j, s, vec, rad
        import taichi as ti
        fdt = runtime.numpy_float()
        for name, arr, dtype in (("bid", new_bid, ti.i32), ("bst", new_bst, ti.i32),
                                 ("brad", new_brad.astype(fdt), ti.f64 if fdt == np.float64 else ti.f32)):
            nd = ti.ndarray(dtype, arr.shape)
            nd.from_numpy(arr)
            self.a[name] = nd
        nd = ti.ndarray(ti.math.vec3, new_bvec.shape[:-1])
        nd.from_numpy(new_bvec.astype(fdt))
        self.a["bvec"] = nd
        gf = self.a["gf"].to_numpy()
        k = self._k
        gf[k.G_BOND_KN], gf[k.G_BOND_KT] = normal_stiffness_n_m3, shear_stiffness_n_m3
        gf[k.G_BOND_SIGMA], gf[k.G_BOND_TAU] = critical_normal_stress_pa, critical_shear_stress_pa
        self.a["gf"].from_numpy(gf)
        return added

    def _check_bond_time_step(self, pairs, bond_radius_m: float, stiffness_n_m3: float) -> None:
        """Refuse bonds too stiff for the time step: the Rayleigh step knows nothing of them.

        Stiffest mode estimate: z bonds of stiffness k A acting on the smallest inertia a bond
        end sees (translation coupled with spin, 1/m_t = 1/m_i + r_i^2/I_i + 1/m_j + r_j^2/I_j,
        = 7/m for equal spheres); explicit Verlet needs omega dt < 2, we allow half of that."""
        if len(pairs) == 0:
            return
        z = np.bincount(pairs.ravel(), minlength=self.n).max()
        m, r = self.masses(), self.radii()
        inertia = 0.4 * m * r**2
        inv = 1.0 / m + r**2 / inertia
        m_t = 1.0 / (inv[pairs[:, 0]] + inv[pairs[:, 1]]).max()
        omega = math.sqrt(z * stiffness_n_m3 * math.pi * bond_radius_m**2 / m_t)
        limit = 1.0 / omega
        if self.settings.time_step_s > limit and not self.settings.force_time_step:
            raise ValueError(
                f"simulation.time_step_s = {self.settings.time_step_s:.3g} s is too large for these "
                f"bonds: their stiffest mode needs dt <= {limit:.3g} s (set force_time_step = true to override)")

    def bond_counts(self) -> dict:
        """Bonds intact and broken (by failure mode)."""
        bid, bst = self.a["bid"].to_numpy(), self.a["bst"].to_numpy()
        mask = np.arange(bst.shape[1])[None, :] < bid[:, :1]
        states = bst[mask]
        return {"intact": int(np.sum(states == 0)), "broken_normal": int(np.sum(states == 1)),
                "broken_shear": int(np.sum(states == 2))}

    def bonds(self) -> dict:
        """Every bond: ``i``, ``j``, ``state`` (0 intact, 1 broken in tension/bending, 2 in
        shear/torsion) and its normal force, shear force, twisting and bending moment on i."""
        bid, bst, bvec = self.a["bid"].to_numpy(), self.a["bst"].to_numpy(), self.a["bvec"].to_numpy()
        counts = bid[:, 0]
        rows = np.repeat(np.arange(self.n), counts)
        slots = np.concatenate([np.arange(c) for c in counts]) if counts.sum() else np.zeros(0, int)
        vec = bvec[rows, slots].astype(float)
        return {"i": rows, "j": bid[rows, 1 + slots], "state": bst[rows, slots],
                "normal_force_n": vec[:, 0], "shear_force_n": vec[:, 1],
                "twisting_moment_n_m": vec[:, 2], "bending_moment_n_m": vec[:, 3]}

    # ------------------------------------------------------------------ walls

    def set_wall_motion(self, index: int, velocity_m_s=None, angular_velocity_rad_s=None) -> None:
        """Prescribe a wall's translation and/or rotation velocity (from the next step on)."""
        wf = self.a["wf"].to_numpy()
        wi = self.a["wi"].to_numpy()
        if not 0 <= index < len(self.walls):
            raise ValueError(f"wall index {index} out of range 0..{len(self.walls) - 1}")
        if velocity_m_s is not None:
            if wi[index, 2] == MODE_SERVO:
                raise ValueError(f"wall {index} is servo-controlled; its velocity follows the servo")
            wf[index, W_VEL:W_VEL + 3] = velocity_m_s
        if angular_velocity_rad_s is not None:
            wf[index, W_OMEGA:W_OMEGA + 3] = angular_velocity_rad_s
        self.a["wf"].from_numpy(wf)
        self.a["wi"].from_numpy(wi)

    def translate_wall(self, index: int, offset_m) -> None:
        """Shift a wall by ``offset_m`` at once, e.g. to bring a platen onto a specimen before
        loading it.  Not a motion: the wall's velocity is unchanged, and contact history is
        kept (the tangential springs grow from relative velocity only, so the jump adds none)."""
        from .walls import W_CENTRE, W_ORIGIN
        if not 0 <= index < len(self.walls):
            raise ValueError(f"wall index {index} out of range 0..{len(self.walls) - 1}")
        offset = np.asarray(offset_m, float).reshape(3)
        if not np.all(np.isfinite(offset)):
            raise ValueError(f"offset_m = {offset_m!r} must be finite")
        wf = self.a["wf"].to_numpy()
        for col in (W_ORIGIN, W_CENTRE):
            wf[index, col:col + 3] += offset
        self.a["wf"].from_numpy(wf)
        if self.walls[index].kind == MESH:
            gi = self.a["gi"].to_numpy()
            tinfo = self.a["tinfo"].to_numpy()[: int(gi[self._k.I_NTRI])]
            tv = self.a["tv"].to_numpy()
            tv[: len(tinfo)][tinfo[:, 0] == index] += offset
            self.a["tv"].from_numpy(tv)
            gi[self._k.I_NEED_REBUILD] = 1
            self.a["gi"].from_numpy(gi)

    def wall_enabled(self, index: int) -> bool:
        """False for a wall switched off with :meth:`set_wall_enabled`."""
        return int(self.a["wi"].to_numpy()[index, 2]) != MODE_DISABLED

    def set_wall_enabled(self, index: int, enabled: bool) -> None:
        """Disable a wall (e.g. pull the funnel's shutter) or enable it again."""
        wi = self.a["wi"].to_numpy()
        own_mode = MODE_SERVO if self.walls[index].servo is not None else MODE_PRESCRIBED
        wi[index, 2] = own_mode if enabled else MODE_DISABLED
        self.a["wi"].from_numpy(wi)

    def set_servo_target(self, index: int, target_force_n: float) -> None:
        from .walls import W_SERVO_TARGET
        wf = self.a["wf"].to_numpy()
        wi = self.a["wi"].to_numpy()
        if wi[index, 2] != MODE_SERVO:
            raise ValueError(f"wall {index} has no servo")
        wf[index, W_SERVO_TARGET] = target_force_n
        self.a["wf"].from_numpy(wf)

    def wall_forces(self) -> np.ndarray:
        """(walls, 6): force (N) and torque about the wall's reference point (N m) that the
        particles exerted on each wall in the last step."""
        return self.a["wout"].to_numpy()[: len(self.walls)].copy()

    def wall_state(self) -> np.ndarray:
        """(walls, 28) raw wall rows: origin 0:3, axis 3:6, velocity 10:13, centre 16:19 ..."""
        return self.a["wf"].to_numpy()[: len(self.walls)].copy()

    def wall_meshes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The walls' current triangle meshes (for drawing)."""
        rows = self.wall_state()
        tv = self.a["tv"].to_numpy()
        tinfo = self.a["tinfo"].to_numpy()
        out = []
        for idx, wall in enumerate(self.walls):
            if wall.kind == MESH:
                sel = tinfo[: int(self.a["gi"][self._k.I_NTRI])][:, 0] == idx
                verts = tv[: len(sel)][sel].reshape(-1, 3)
                out.append((verts, np.arange(len(verts)).reshape(-1, 3)))
            else:
                out.append(wall.draw_mesh(rows[idx]))
        return out

    # ------------------------------------------------------------------ state out

    @property
    def time_s(self) -> float:
        return float(self.a["gf"][self._k.G_TIME])

    @property
    def step_count(self) -> int:
        return int(self.a["gi"][self._k.I_STEP])

    def _get(self, name):
        return self.a[name].to_numpy().astype(float)

    def positions(self) -> np.ndarray:
        return self._get("x")

    def velocities(self) -> np.ndarray:
        return self._get("v")

    def angular_velocities(self) -> np.ndarray:
        return self._get("w")

    def forces(self) -> np.ndarray:
        return self._get("f")

    def torques(self) -> np.ndarray:
        return self._get("tq")

    def radii(self) -> np.ndarray:
        return self._get("prop")[:, 0]

    def masses(self) -> np.ndarray:
        return self._get("prop")[:, 1]

    def material_ids(self) -> np.ndarray:
        return self.a["pint"].to_numpy()[:, 0].copy()

    def active(self) -> np.ndarray:
        """True for particles still simulated, free or clamped (False: left the domain)."""
        state = self.a["pint"].to_numpy()[:, 1]
        return (state == self._k.ACTIVE) | (state == self._k.FIXED)

    def fixed(self) -> np.ndarray:
        """True for clamped particles (:meth:`set_fixed`)."""
        return self.a["pint"].to_numpy()[:, 1] == self._k.FIXED

    @property
    def lost_count(self) -> int:
        return int(self.a["gi"][self._k.I_LOST])

    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy of the free particles (J; clamped ones,
        moving at a prescribed velocity, are left out)."""
        prop = self._get("prop")
        act = self.active() & ~self.fixed()
        v, w = self.velocities()[act], self.angular_velocities()[act]
        return float(0.5 * np.sum(prop[act, 1] * np.sum(v * v, axis=1))
                     + 0.5 * np.sum(prop[act, 2] * np.sum(w * w, axis=1)))

    def contacts(self) -> dict[str, np.ndarray]:
        """Current contacts: ``i``, ``partner`` (particle id, or -1 - wall index for walls,
        or a triangle code), ``is_wall`` and the ``force_n`` (3-vector on particle i)."""
        hid = self.a["hid"].to_numpy()
        hvec = self.a["hvec"].to_numpy()
        counts = hid[:, 0]
        rows = np.repeat(np.arange(self.n), counts)
        slots = np.concatenate([np.arange(c) for c in counts]) if counts.sum() else np.zeros(0, int)
        partner = hid[rows, 1 + slots]
        wcap = int(self.a["gi"][self._k.I_WCAP])
        wall_of = np.where(partner >= -wcap, -1 - partner, -1)
        if np.any(partner < -wcap):  # triangles -> their mesh wall
            tinfo = self.a["tinfo"].to_numpy()
            tri = -1 - wcap - partner[partner < -wcap]
            wall_of[partner < -wcap] = tinfo[tri, 0]
        return {"i": rows, "partner": np.where(partner >= 0, partner, -1 - wall_of),
                "is_wall": partner < 0, "force_n": hvec[rows, slots, 2].astype(float)}

    def contact_count(self) -> int:
        return int(self.a["hid"].to_numpy()[:, 0].sum())

    def stats(self) -> dict:
        gi = self.a["gi"].to_numpy()
        k = self._k
        return {"steps": int(gi[k.I_STEP]), "rebuilds": int(gi[k.I_REBUILDS]),
                "lost": int(gi[k.I_LOST]), "contacts": self.contact_count(),
                "parallel": self.parallel, "capacity": dict(self.capacity)}

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self, path: str | os.PathLike) -> None:
        """Write the complete state atomically; :meth:`restart` continues bit-identically."""
        self._start()
        payload = {
            "version": 1,
            "materials": self.materials, "walls": self.walls, "settings": self.settings,
            "n": self.n, "started": self._started,
            "rayleigh": self.rayleigh_time_step_s, "overlap": self.initial_max_overlap_ratio,
            "domain": self.domain_m, "capacity": self.capacity, "parallel": self.parallel,
            "arrays": {name: nd.to_numpy() for name, nd in self.a.items()},
        }
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                pickle.dump(payload, handle, protocol=pickle.HIGHEST_PROTOCOL)
            os.chmod(tmp, 0o644)  # mkstemp makes it owner-only
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def restart(cls, path: str | os.PathLike) -> "Simulation":
        with open(path, "rb") as handle:
            payload = pickle.load(handle)
        if payload.get("version") != 1:
            raise ValueError(f"{path}: not a soil_dem checkpoint")
        arrays = payload["arrays"]
        sim = cls.__new__(cls)
        sim.settings = payload["settings"]
        runtime.init(sim.settings.arch, sim.settings.precision)
        from . import kernels
        import taichi as ti
        sim._k = kernels
        sim.materials, sim.walls, sim.n = payload["materials"], payload["walls"], payload["n"]
        sim.pair_table = PairTable.from_materials(sim.materials)
        sim.rayleigh_time_step_s = payload["rayleigh"]
        sim.initial_max_overlap_ratio = payload["overlap"]
        sim.domain_m, sim.capacity, sim.parallel = payload["domain"], payload["capacity"], payload["parallel"]
        sim.a = {}
        for name, arr in arrays.items():
            if arr.dtype.kind == "f" and arr.shape[-1] == 3 and name in (
                    "x", "v", "w", "f", "tq", "xb", "tv", "hvec", "bvec"):
                nd = ti.ndarray(ti.math.vec3, arr.shape[:-1])
            elif arr.dtype.kind == "f":
                nd = ti.ndarray(ti.f64 if arr.dtype == np.float64 else ti.f32, arr.shape)
            else:
                nd = ti.ndarray(ti.i32, arr.shape)
            nd.from_numpy(arr)
            sim.a[name] = nd
        sim._started = payload["started"]
        return sim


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
