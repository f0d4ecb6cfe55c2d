"""Analytic virtual tests with seeded noise: test problems for the calibration strategies.

``synthetic-funnel`` (response ``synthetic_angle_deg``), ``synthetic-density`` and
``synthetic-shear`` behave like the real tests in a campaign (configuration, seeds, statuses,
an optional cohesive-plug region) but cost nothing, so the strategies can be tested and
benchmarked against a known answer.  They are registered virtual tests without a command.
"""
from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np

from soil_dem.config import apply_overrides

from .virtual_test import VirtualTest, register

SYNTHETIC_BOX = {"restitution": (0.12, 0.40), "static_friction": (0.05, 0.25),
                 "rolling_friction": (0.10, 0.30), "surface_energy_j_m2": (0.0, 0.3)}
SYNTHETIC_FACTORS = ",".join(f"synthetic.{k}={lo}:{hi}" for k, (lo, hi) in SYNTHETIC_BOX.items())


def synthetic_config(fidelity: str = "quick", preset_name: str = "synthetic", overrides=None, seed: int = 1,
                     config_file=None) -> dict:
    """Configuration of the synthetic tests: the four paper factors, a noise scale, an optional
    plug region (``synthetic.plug = true``) and how much lower the quick fidelity reads than the
    reference one (``synthetic.quick_offset_deg``, applied to the angle at fidelity ``quick``),
    how much lower the reference (``paper``) reads than the converged one
    (``synthetic.paper_offset_deg``; every other fidelity reads the noise-free angle plus noise);
    ``synthetic.run_time_s`` makes each run take that long (to test interrupts);
    ``synthetic.booked_wall_s.<fidelity>`` is the wall time a run at that fidelity reports without
    taking it (to test time budgets; 0: the 0 s it takes)."""
    base = {"synthetic": {"restitution": 0.26, "static_friction": 0.15, "rolling_friction": 0.2,
                          "surface_energy_j_m2": 0.15, "noise": 1.0, "plug": False, "quick_offset_deg": 0.0,
                          "quick_offset_spread_deg": 0.0, "paper_offset_deg": 0.0, "run_time_s": 0.0,
                          "booked_wall_s": {"quick": 0.0, "paper": 0.0, "converged": 0.0}},
            "seed": seed, "fidelity": fidelity, "preset": preset_name}
    return apply_overrides(base, overrides or [])


def _synthetic_unit(config: dict) -> np.ndarray:
    p = config["synthetic"]
    return np.array([(p[k] - lo) / (hi - lo) for k, (lo, hi) in SYNTHETIC_BOX.items()])


def _synthetic_rng(config: dict, salt: str) -> np.random.Generator:
    p = config["synthetic"]
    text = salt + repr([round(float(p[k]), 12) for k in SYNTHETIC_BOX]) + repr(int(config.get("seed", 1)))
    return np.random.default_rng(zlib.crc32(text.encode()))


def synthetic_angle(u: np.ndarray) -> np.ndarray:
    """Noise-free synthetic 'angle of repose' (deg) on the unit cube (e, mu_s, mu_r, gamma):
    saturating in static friction, enhanced by rolling friction, a ridge of solutions."""
    u = np.atleast_2d(u)
    e, s, r, g = u[:, 0], u[:, 1], u[:, 2], u[:, 3]
    return 22.0 + 16.0 * (1 - np.exp(-3 * s)) / (1 - np.exp(-3)) * (0.7 + 0.3 * r) + 6.0 * r - 2.0 * e + 3.0 * g**2


def synthetic_density(u):
    u = np.atleast_2d(u)
    e, s, r, g = u[:, 0], u[:, 1], u[:, 2], u[:, 3]
    return 1480.0 + 120.0 * r + 60.0 * s - 50.0 * e + 90.0 * g - 40.0 * g * s


def synthetic_cohesion(u):
    u = np.atleast_2d(u)
    return 0.5 + 9.0 * u[:, 3] ** 1.5 + 0.5 * u[:, 1]


def synthetic_friction(u):
    u = np.atleast_2d(u)
    return 24.0 + 14.0 * u[:, 1] + 4.0 * u[:, 2] - 1.5 * u[:, 0]


SYNTHETIC_NOISE_SD = {"synthetic_angle_deg": 0.5, "synthetic_density_kg_m3": 4.0,
                      "synthetic_cohesion_kpa": 0.15, "synthetic_friction_deg": 0.4}


def synthetic_funnel(config: dict, progress: bool = False) -> dict:
    u = _synthetic_unit(config)
    scale = float(config["synthetic"]["noise"])
    if config["synthetic"].get("plug") and u[3] > 0.75 and u[1] + u[2] > 1.0:
        return {"status": "plug", "synthetic_angle_deg": None, "message": "synthetic cohesive plug",
                "wall_s": _booked(config)}
    y = synthetic_angle(u)[0] + scale * SYNTHETIC_NOISE_SD["synthetic_angle_deg"] * _synthetic_rng(config, "a").normal()
    if config.get("fidelity") == "quick":
        y -= quick_offset(u, float(config["synthetic"].get("quick_offset_deg", 0.0)),
                          float(config["synthetic"].get("quick_offset_spread_deg", 0.0)))[0]
    elif config.get("fidelity") == "paper":
        y -= float(config["synthetic"].get("paper_offset_deg", 0.0))
    # no engine here; the threads its process was given, as a simulation would report them
    engine = {"threads": int(os.environ.get("SOIL_DEM_THREADS") or 1), "driver": "none (synthetic)"}
    return {"status": "heap", "synthetic_angle_deg": float(y), "wall_s": _booked(config), "engine": engine}


def _booked(config: dict) -> float:
    return float(config["synthetic"]["booked_wall_s"].get(config.get("fidelity"), 0.0))


def quick_offset(u, offset_deg: float, spread_deg: float = 0.0):
    """How much lower the quick synthetic funnel reads than the reference one at ``u``: the
    nominal offset, 20 % larger at the highest static friction than at the lowest, and (like
    the real soil's, which changes sign over the box) ``spread_deg`` more from the corner of
    low restitution and rolling friction to the opposite one."""
    u = np.atleast_2d(u)
    return offset_deg * (0.9 + 0.2 * u[:, 1]) + spread_deg * ((1 - u[:, 0]) + u[:, 2] - 1.0) / 2


def synthetic_density_test(config: dict, progress: bool = False) -> dict:
    u = _synthetic_unit(config)
    scale = float(config["synthetic"]["noise"])
    y = synthetic_density(u)[0] + scale * SYNTHETIC_NOISE_SD["synthetic_density_kg_m3"] * _synthetic_rng(config, "d").normal()
    return {"status": "ok", "synthetic_density_kg_m3": float(y), "wall_s": 0.0}


def synthetic_shear(config: dict, progress: bool = False) -> dict:
    u = _synthetic_unit(config)
    scale = float(config["synthetic"]["noise"])
    rng = _synthetic_rng(config, "s")
    c = synthetic_cohesion(u)[0] + scale * SYNTHETIC_NOISE_SD["synthetic_cohesion_kpa"] * rng.normal()
    phi = synthetic_friction(u)[0] + scale * SYNTHETIC_NOISE_SD["synthetic_friction_deg"] * rng.normal()
    return {"status": "ok", "synthetic_cohesion_kpa": float(c), "synthetic_friction_deg": float(phi), "wall_s": 0.0}


def _no_check(config: dict) -> None:
    return None


def run_synthetic_funnel(config, out_dir=None, record=None, progress=False):
    import time
    time.sleep(float(config["synthetic"].get("run_time_s", 0.0)))
    return synthetic_funnel(config)


def run_synthetic_density(config, out_dir=None, record=None, progress=False):
    return synthetic_density_test(config)


def run_synthetic_shear(config, out_dir=None, record=None, progress=False):
    return synthetic_shear(config)


for _name, _run, _responses in (("synthetic-funnel", run_synthetic_funnel, ("synthetic_angle_deg",)),
                                ("synthetic-density", run_synthetic_density, ("synthetic_density_kg_m3",)),
                                ("synthetic-shear", run_synthetic_shear,
                                 ("synthetic_cohesion_kpa", "synthetic_friction_deg"))):
    register(VirtualTest(name=_name, help="analytic test problem with seeded noise (benchmarks, tests)",
                         responses=_responses, default_config=synthetic_config, parse=_no_check, run=_run,
                         command=False))


# ---- benchmark: runs to a verified target, bayes vs the CCD campaign, on the synthetic test ----

def synthetic_bayes_runs(seed: int, out: str | Path, target: float = 36.6, tolerance: float = 0.5,
                         budget: int = 15, noise: float = 1.0, **kwargs) -> dict:
    """One bayes campaign on the synthetic funnel; runs used to a verified target (None if not)."""
    from .bayes import ResponseTarget, bayes_calibrate
    report = bayes_calibrate(factors=SYNTHETIC_FACTORS, responses=[ResponseTarget("synthetic_angle_deg", target, tolerance)],
                             preset="synthetic", out=out, seed=seed, budget=budget, workers=1, progress=False,
                             overrides=[f"synthetic.noise={noise}"], **kwargs)
    truth = None
    if report.get("verification"):
        x = np.array(list(report["verification"]["point"].values()))
        lo = np.array([b[0] for b in SYNTHETIC_BOX.values()])
        hi = np.array([b[1] for b in SYNTHETIC_BOX.values()])
        truth = float(synthetic_angle((x - lo) / (hi - lo))[0])
    return {"seed": seed, "calibrated": report["calibrated"], "runs_to_target": report.get("runs_to_target"),
            "runs": report["runs"], "true_response_at_point": truth,
            "consistent_fraction": (report.get("consistent_set") or {}).get("fraction_of_box")}


def synthetic_ccd_runs(seed: int, out: str | Path, target: float = 36.6, tolerance: float = 0.5,
                       noise: float = 1.0, design: str = "ccd", replicates: int = 1) -> dict:
    """The real CCD campaign (:func:`soil_dem.experiments.calibrate.calibrate`) on the synthetic funnel;
    runs used and outcome."""
    from .calibrate import calibrate
    report = calibrate(factors=SYNTHETIC_FACTORS, design=design, response="synthetic_angle_deg",
                       preset="synthetic", target=target, tolerance=tolerance, replicates=replicates,
                       workers=1, out=out, seed=seed, overrides=[f"synthetic.noise={noise}"],
                       verification_seeds=3, progress=False)
    v = report.get("verification") or {}
    runs = report["runs"] + (v.get("runs") or 0)
    return {"seed": seed, "design": design, "runs": runs, "calibrated_claim": report.get("calibrated"),
            "verified": bool(v.get("within_tolerance")), "verification_mean": v.get("mean"),
            "runs_to_target": runs if v.get("within_tolerance") else None}


def benchmark(seeds, out: str | Path, budget: int = 15, noise: float = 1.0, tolerance: float = 0.5,
              target: float = 36.6, ccd_designs=("ccd", "pb"), **kwargs) -> dict:
    """Runs-to-target distribution of bayes (budget ``budget``) and of the CCD campaign code."""
    out = Path(out)
    bayes = [synthetic_bayes_runs(s, out / f"bayes_{s}", target, tolerance, budget, noise, **kwargs) for s in seeds]
    ccd = {d: [synthetic_ccd_runs(s, out / f"{d}_{s}", target, tolerance, noise, d) for s in seeds] for d in ccd_designs}

    def summary(items, budget_limit=None):
        runs = [i["runs_to_target"] for i in items]
        hit = [r for r in runs if r is not None and (budget_limit is None or r <= budget_limit)]
        return {"n": len(items), "reached": len(hit), "runs_to_target": runs,
                "median_runs_when_reached": float(np.median(hit)) if hit else None,
                "success_within_budget": len(hit) / len(items) if items else None}
    return {"budget": budget, "noise_scale": noise, "tolerance": tolerance, "target": target,
            "bayes": summary(bayes, budget), "bayes_runs": bayes,
            "ccd": {d: dict(summary(v), runs_needed=v[0]["runs"] if v else None) for d, v in ccd.items()},
            "ccd_runs": ccd}
