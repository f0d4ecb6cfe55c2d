#!/usr/bin/env python
"""Make the formed JKR heap that ``soil-dem bench --init`` and the LAMMPS comparison start from.

``python tools/make_heap_state.py [--out soil_dem/data/bench_heap_5000.csv]`` writes
``x,y,z,radius_m`` (m) of 5,000 grains at rest, in two stages on the serial driver (so the
file is reproducible bit for bit):

1. the bench column (``soil_dem.bench.column_packing``, 0.05 m wide, seed 1: the paper's
   radii 1 / 1.5 / 2 mm) settles inside a box of the same width on the floor plane with the
   saline-soil stiffness and restitution but no friction, rolling friction or cohesion, so it
   packs densely (coordination ~6);
2. the box is removed and the dense block, now with the saline-soil preset as published
   (friction 0.263, rolling friction 0.234, JKR 10.084 J/m^2), relaxes at rest on the floor:
   a free-standing cohesive plug (as LAMMPS and soil_dem both make at this surface energy),
   with about 5 contacts per grain counted at both grains.
About three minutes on two cores.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script from a checkout: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import soil_dem as sd  # noqa: E402

WIDTH_M, PARTICLES, SEED = 0.05, 5000, 1
SETTLE_STEPS, RELAX_STEPS = 40_000, 30_000
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "soil_dem" / "data" / "bench_heap_5000.csv"


def _report(stage: str, sim) -> None:
    c = sim.contacts()
    pairs, walls = int(np.count_nonzero(~c["is_wall"])), int(np.count_nonzero(c["is_wall"]))
    n = sim.n
    print(f"{stage}: step {sim.step_count}, kinetic energy {sim.kinetic_energy():.3g} J, "
          f"{pairs / n:.2f} pair + {walls / n:.2f} floor contacts per grain (coordination "
          f"{(2 * pairs + walls) / n:.2f}), top {sim.positions()[:, 2].max() * 1e3:.1f} mm",
          file=sys.stderr, flush=True)


def make(out: Path) -> Path:
    from soil_dem.bench import column_packing, domain_around
    x, r = column_packing(PARTICLES, WIDTH_M, SEED)
    half = 0.5 * WIDTH_M
    slick = sd.apply_overrides(sd.preset("saline-soil"), [
        "soil-soil.static_friction=0", "soil-soil.rolling_friction=0",
        "soil-soil.surface_energy_j_m2=0"])
    lo, hi = domain_around(x, r)
    settings = sd.SimulationSpec(time_step_s=1.2e-5, parallel="serial")
    sim = sd.Simulation(sd.material_set(slick), positions_m=x, radii_m=r, material="soil",
                        walls=sd.box("soil", (-half, -half, 0.0), (half, half, 0.2)),
                        settings=settings, domain_min_m=lo, domain_max_m=hi)
    sim.run(steps=SETTLE_STEPS)
    _report("settled in the box", sim)
    x = sim.positions()
    lo, hi = domain_around(x, r)
    sim = sd.Simulation(sd.material_set(sd.preset("saline-soil")), positions_m=x, radii_m=r,
                        material="soil", walls=[sd.Plane("soil")], settings=settings,
                        domain_min_m=lo, domain_max_m=hi)
    sim.run(steps=RELAX_STEPS)
    _report("relaxed with JKR, box removed", sim)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = np.column_stack([sim.positions(), sim.radii()])
    np.savetxt(out, data, delimiter=",", header="x,y,z,radius_m", comments="", fmt="%.10g")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    print(make(parser.parse_args(argv).out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
