#!/usr/bin/env python
"""Hashes of short seeded simulations: run before and after an engine refactor, compare.

``python tools/trajectory_fingerprint.py`` prints one line per case: a SHA-256 (first 16 hex
digits) of the final positions, velocities, angular velocities, wall forces and (where there
are any) bond forces, in float64 bytes.  The serial driver is bit-reproducible, so a change
that is meant to leave the physics alone must leave every hash unchanged.  Cases:

* ``jkr_heap``: 200 JKR grains (two sizes, two particle materials) collapse in a cylinder
  on a disk, EDEM type A rolling friction;
* ``jkr_heap_restart``: the same run checkpointed half-way and continued from the file
  (must print the ``jkr_heap`` hash);
* ``jkr_heap_parallel``: the same run on the parallel driver (informational: it adds in
  another order and evaluates the same law rearranged, so it differs from the serial driver
  by rounding, which the lifted cylinder's flow amplifies; it is reproducible and the same on
  any number of threads);
* ``stl_mesh``: 60 grains dropped onto a tilted, moving STL mesh (written to a temporary
  folder) with EPSD rolling;
* ``bonded_beam``: a bonded cantilever of 10 grains, the root clamped, swinging under gravity;
* ``servo``: a servo platen pressing 100 grains in a box of planes (EPSD rolling).
Takes about a minute on two cores (Taichi's offline cache makes the second run faster).
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a script from a checkout: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import soil_dem as sd  # noqa: E402


def _materials(surface_energy_j_m2: float = 0.0) -> sd.MaterialSet:
    mats = sd.MaterialSet()
    mats.add_material(sd.Material("soil", 1622.5, 0.3, shear_modulus_pa=5.74e6))
    mats.add_material(sd.Material("clod", 1800.0, 0.25, youngs_modulus_pa=3e7))
    mats.add_material(sd.Material("steel", 7800.0, 0.3, shear_modulus_pa=7e10))
    for pair, e, mu, mu_r, gamma in ((("soil", "soil"), 0.3, 0.5, 0.2, surface_energy_j_m2),
                                     (("soil", "clod"), 0.4, 0.45, 0.15, 0.5 * surface_energy_j_m2),
                                     (("clod", "clod"), 0.5, 0.4, 0.1, 0.0),
                                     (("soil", "steel"), 0.5, 0.4, 0.1, 0.0),
                                     (("clod", "steel"), 0.5, 0.35, 0.05, 0.0)):
        mats.add_interaction(sd.Interaction(pair, e, mu, mu_r, gamma))
    return mats


VERBOSE = []


def _digest(sim) -> str:
    if VERBOSE:
        print(f"  steps {sim.step_count}, contacts {sim.contact_count()}, lost {sim.lost_count}, "
              f"bonds {sim.bond_counts()}, wall force z {sim.wall_forces()[:, 2].round(5).tolist()}",
              file=sys.stderr)
    h = hashlib.sha256()
    for arr in (sim.positions(), sim.velocities(), sim.angular_velocities(), sim.wall_forces(),
                sim.wall_state()):
        h.update(np.ascontiguousarray(arr, np.float64).tobytes())
    bonds = sim.bonds()
    for key in ("normal_force_n", "shear_force_n", "twisting_moment_n_m", "bending_moment_n_m"):
        h.update(np.ascontiguousarray(bonds[key], np.float64).tobytes())
    h.update(np.asarray(bonds["state"], np.int64).tobytes())
    h.update(str(sim.step_count).encode())
    return h.hexdigest()[:16]


def jkr_heap(checkpoint_dir: Path | None = None, parallel: str = "serial") -> str:
    pk = sd.fill_region(sd.CylinderRegion((0, 0), 0.0, 0.05, 0.011), sd.SizeDistribution(
        radii_m=(1e-3, 1.5e-3), mass_fractions=(0.5, 0.5)), 21, count=200)
    material = ["clod" if k % 5 == 0 else "soil" for k in range(200)]
    walls = [sd.Cylinder("steel", radius_m=0.012, height_m=0.06), sd.Disk("steel", radius_m=0.03)]
    sim = sd.Simulation(_materials(0.5), positions_m=pk.positions_m, radii_m=pk.radii_m,
                        material=material, walls=walls,
                        settings=sd.SimulationSpec(time_step_s=1e-5, parallel=parallel))
    sim.run(steps=6000)
    sim.set_wall_motion(0, velocity_m_s=(0.0, 0.0, 0.05))
    if checkpoint_dir is not None:
        path = checkpoint_dir / "heap.ckpt"
        sim.checkpoint(path)
        sim = sd.Simulation.restart(path)
    sim.run(steps=4000)
    return _digest(sim)


def stl_mesh(folder: Path) -> str:
    from soil_dem.stl import write_stl
    h = 0.02
    verts = np.array([[0, 0, 0], [h, 0, 0], [h, h, 0], [0, h, 0], [-h, h, 0], [-h, 0, 0],
                      [-h, -h, 0], [0, -h, 0], [h, -h, 0]], float)
    verts[:, 2] = 0.2 * verts[:, 0]  # tilted
    tris = np.array([[0, k, k % 8 + 1] for k in range(1, 9)])
    write_stl(folder / "plate.stl", verts, tris)
    plate = sd.TriangleMesh.from_stl(folder / "plate.stl", material="steel",
                                     velocity_m_s=(0.01, 0.0, 0.0),
                                     angular_velocity_rad_s=(0.0, 0.0, 0.5))
    pk = sd.fill_region(sd.BoxRegion((-0.008, -0.008, 0.006), (0.008, 0.008, 0.02)),
                        sd.SizeDistribution(radii_m=(1e-3,), mass_fractions=(1.0,)), 5, count=60)
    sim = sd.Simulation(_materials(0.0), positions_m=pk.positions_m, radii_m=pk.radii_m,
                        material="soil", walls=[plate],
                        settings=sd.SimulationSpec(time_step_s=1e-5, rolling_model="epsd"),
                        domain_min_m=(-0.05, -0.05, -0.05), domain_max_m=(0.05, 0.05, 0.05))
    sim.run(steps=8000)
    return _digest(sim)


def bonded_beam() -> str:
    n, r, gap = 10, 1e-3, 2.04e-3
    x = np.column_stack([np.arange(n) * gap, np.zeros(n), np.zeros(n)])
    sim = sd.Simulation(_materials(0.0), positions_m=x, radii_m=np.full(n, r), material="soil",
                        settings=sd.SimulationSpec(time_step_s=2e-6),
                        domain_min_m=(-0.01, -0.01, -0.02), domain_max_m=(0.03, 0.01, 0.01))
    sim.form_bonds(bond_radius_m=1e-3, normal_stiffness_n_m3=3.5e7, shear_stiffness_n_m3=2.4e7,
                   critical_normal_stress_pa=3.1e3, critical_shear_stress_pa=2.1e3,
                   contact_radius_m=1.05 * r)
    sim.set_fixed([0, 1])
    sim.run(steps=6000)
    return _digest(sim)


def servo() -> str:
    pk = sd.fill_region(sd.BoxRegion((-0.01, -0.01, 0.0), (0.01, 0.01, 0.02)),
                        sd.SizeDistribution(radii_m=(1e-3, 1.4e-3), mass_fractions=(0.5, 0.5)),
                        9, count=100)
    walls = sd.box("steel", (-0.01, -0.01, 0.0), (0.01, 0.01, 0.04))
    walls.append(sd.Plane("steel", point_m=(0.0, 0.0, 0.015), normal=(0.0, 0.0, -1.0),
                          servo=sd.Servo(axis=(0.0, 0.0, 1.0), target_force_n=0.5,
                                         gain_m_s_per_n=0.4, max_speed_m_s=0.2)))
    sim = sd.Simulation(_materials(0.0), positions_m=pk.positions_m, radii_m=pk.radii_m,
                        material="soil", walls=walls,
                        settings=sd.SimulationSpec(time_step_s=1e-5, rolling_model="epsd"))
    sim.run(steps=4000)
    sim.set_servo_target(len(walls) - 1, 1.0)
    sim.run(steps=4000)
    return _digest(sim)


def fingerprints() -> dict[str, str]:
    with tempfile.TemporaryDirectory(prefix="soil_dem_fingerprint_") as tmp:
        folder = Path(tmp)
        return {"jkr_heap": jkr_heap(), "jkr_heap_restart": jkr_heap(folder),
                "jkr_heap_parallel": jkr_heap(parallel="parallel"),
                "stl_mesh": stl_mesh(folder), "bonded_beam": bonded_beam(), "servo": servo()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--verbose", action="store_true", help="print what each case did (stderr)")
    if parser.parse_args(argv).verbose:
        VERBOSE.append(True)
    for name, digest in fingerprints().items():
        print(f"{name:18s} {digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
