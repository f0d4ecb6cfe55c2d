"""Seed scatter of the heap angle by estimator, on the same final heaps (heap*.npz of
form_heaps.py): the default 8 sectors that tile the circle, more of them, fixed-width strips
(every sector capped to a slice 3 mean diameters either side of its centre line) and the
cone fit.  python measure.py > table.md"""
import glob
import json

import numpy as np

from soil_dem.experiments.heap_angle import measure_heap

files = sorted(glob.glob("heap*.npz"), key=lambda f: int(f.split("heap")[1].split(".")[0]))
est = {}
for f in files:
    d = np.load(f)
    kw = json.loads(str(d["kw"]))
    kw.pop("n_sectors")
    for n in (8, 16, 32, 64):
        for half_width, name in ((None, "tiling wedges"), (89.0, "fixed 6 d strips")):
            m = measure_heap(d["x"], d["r"], n_sectors=n, axis="centroid", sector_half_width_deg=half_width, **kw)
            est.setdefault(f"{n:2d} sectors, {name}", []).append(m.to_dict()["angle_of_repose_deg"])
    m = measure_heap(d["x"], d["r"], n_sectors=8, axis="centroid", **kw).to_dict()
    est.setdefault(" 8 sectors: cone fit", []).append(m["cone_fit"]["angle_deg"])
    est.setdefault(" 8 sectors: within-heap sd", []).append(m["angle_sd_deg"])
print(f"{len(files)} heaps (5,000-grain reference cylinder, e 0.1623, mu_s 0.2213, mu_r 0.275, gamma 0.0034 J/m^2, "
      f"seeds 1-{len(files)})\n")
print("| estimator | mean (deg) | seed sd (deg) | se of a 4-seed mean |")
print("|---|---|---|---|")
for k in sorted(est):
    v = np.array(est[k], float)
    print(f"| {k} | {v.mean():.2f} | {v.std(ddof=1):.2f} | {v.std(ddof=1) / 2:.2f} |")
a, b = np.array(est[" 8 sectors, tiling wedges"]), np.array(est["64 sectors, fixed 6 d strips"])
print(f"\n64 strips - 8 sectors, per heap: {(b - a).mean():.2f} +- {(b - a).std(ddof=1) / np.sqrt(len(a)):.2f} "
      f"(sd {(b - a).std(ddof=1):.2f})")
