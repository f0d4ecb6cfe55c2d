"""Form one reference-fidelity heap at the main job's fifth-round point and keep its final
grains (x, r and the measurement's keyword arguments) for measure.py:

    SOIL_DEM_THREADS=1 python form_heaps.py SEED heapSEED.npz
"""
import json
import sys

import numpy as np

import soil_dem.experiments.repose as repose

seed, out = int(sys.argv[1]), sys.argv[2]
measure = repose.measure_heap


def capture(x, r, **kw):
    np.savez(out, x=x, r=r, kw=json.dumps({k: v for k, v in kw.items() if k != "axis"}), axis=str(kw.get("axis")))
    return measure(x, r, **kw)


repose.measure_heap = capture
config = repose.default_config("paper", seed=seed, overrides=[
    "soil-soil.restitution=0.16232", "soil-soil.static_friction=0.22133", "soil-soil.rolling_friction=0.27503",
    "soil-soil.surface_energy_j_m2=0.0034"])
result = repose.run_repose(config, progress=False)
print(seed, result["status"], result["angle_of_repose_deg"], result["angle_sd_deg"], result["cpu_s"], flush=True)
