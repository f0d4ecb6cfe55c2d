"""Tests of the automatic angle-of-repose measurement (soil_dem.experiments.heap_angle).

Synthetic heaps: spheres with radii uniform in 1-2 mm (seeded).  The *surface layer* has
its particle tops exactly on the cone ``z_top = H - rho tan(theta)`` (centre at
``cone - r``, so the true angle of the surface of tops is ``theta`` by construction); the
inside is filled with a jittered lattice of particles whose tops are at least one diameter
below the surface.  Every particle then gets isotropic Gaussian positional noise of
0.3 of its radius.  Noise-free heaps come out exact (to < 0.01 deg); the noise costs about
-0.1 deg (the highest of a few rough particles lies above the cone).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from soil_dem.experiments.heap_angle import (
    STATUS_FLAT,
    STATUS_HEAP,
    STATUS_NO_HEAP,
    STATUS_PLUG,
    measure_heap,
    plot_heap,
    write_measurement_json,
    write_profile_csv,
)

R_MIN, R_MAX = 1e-3, 2e-3
D = R_MIN + R_MAX  # mean diameter
NOISE = 0.3  # positional noise, in particle radii


def _radii(rng, n):
    return rng.uniform(R_MIN, R_MAX, n)


def _noisy(rng, pos, rad):
    return pos + rng.normal(0.0, 1.0, pos.shape) * (NOISE * rad)[:, None], rad


def _lattice(rng, extent, zmax):
    g = np.arange(-extent, extent + D, D)
    X, Y, Z = np.meshgrid(g, g, np.arange(0.0, zmax + D, D), indexing="ij")
    X, Y, Z = X.ravel(), Y.ravel(), Z.ravel() + R_MAX
    X = X + rng.uniform(-0.15, 0.15, X.size) * D
    Y = Y + rng.uniform(-0.15, 0.15, X.size) * D
    return X, Y, Z, _radii(rng, X.size)


def cone_heap(theta_deg, base_radius, seed=0, *, theta_neg_x_deg=None, truncate_at=None):
    """Heap whose tops lie on a cone of ``theta_deg`` (``theta_neg_x_deg`` on the x < 0
    half, same apex height), apex at the origin, base on z = 0.  ``truncate_at`` (fraction
    of the apex height) cuts the top flat, as a funnel outlet does."""
    rng = np.random.default_rng(seed)
    tp = math.tan(math.radians(theta_deg))
    tn = tp if theta_neg_x_deg is None else math.tan(math.radians(theta_neg_x_deg))
    H = base_radius * tp
    z_cut = H if truncate_at is None else truncate_at * H

    def surface(x, y):
        t = np.where(x >= 0.0, tp, tn)
        return np.minimum(H - np.hypot(x, y) * t, z_cut)

    r_out = H / min(tp, tn)
    n_s = int(1.2 * math.pi * r_out ** 2 / D ** 2)  # surface particles per projected area
    rho = r_out * np.sqrt(rng.uniform(0.0, 1.0, n_s))
    phi = rng.uniform(0.0, 2.0 * math.pi, n_s)
    x, y = rho * np.cos(phi), rho * np.sin(phi)
    zs = surface(x, y)
    r = _radii(rng, n_s)
    ok = zs > 0.0
    surf = np.c_[x[ok], y[ok], np.maximum(zs[ok] - r[ok], r[ok])]
    X, Y, Z, rr = _lattice(rng, r_out, H)
    inner = (Z + rr <= surface(X, Y) - D) & (Z >= rr)
    pos = np.r_[surf, np.c_[X[inner], Y[inner], Z[inner]]]
    rad = np.r_[r[ok], rr[inner]]
    return _noisy(rng, pos, rad)


def plug(radius, height, seed=0):
    rng = np.random.default_rng(seed)
    X, Y, Z, rr = _lattice(rng, radius, height)
    ok = (np.hypot(X, Y) + rr <= radius) & (Z + rr <= height) & (Z >= rr)
    return _noisy(rng, np.c_[X[ok], Y[ok], Z[ok]], rr[ok])


def layer(radius, n_layers, seed=0):
    rng = np.random.default_rng(seed)
    X, Y, Z, rr = _lattice(rng, radius, (n_layers - 1) * D)
    ok = (np.hypot(X, Y) <= radius) & (Z < n_layers * D)
    return _noisy(rng, np.c_[X[ok], Y[ok], Z[ok]], rr[ok])


# -- heaps of known angle --------------------------------------------------------------
@pytest.mark.parametrize("theta, base, plate, seed", [
    (25.0, 0.10, 0.13, 1),
    (36.6, 0.08, 0.12, 2),
    (45.0, 0.08, 0.15, 3),
])
def test_cone_angle_within_half_degree(theta, base, plate, seed):
    pos, rad = cone_heap(theta, base, seed)
    m = measure_heap(pos, rad, plate_radius_m=plate)
    assert m.status == STATUS_HEAP, m.message
    assert m.angle_of_repose_deg == pytest.approx(theta, abs=0.5)
    assert m.cone_fit["angle_deg"] == pytest.approx(theta, abs=0.5)
    assert m.cone_fit["r2"] > 0.99
    assert m.cone_fit["apex_height_m"] == pytest.approx(base * math.tan(math.radians(theta)),
                                                        abs=1.5 * D)
    # eight readings, the paper's views labelled, every reading sane
    assert len(m.angles_deg) == 8
    assert [m.reading_labels[k] for k in (0, 2, 4, 6)] == ["+X", "+Y", "-X", "-Y"]
    assert np.all(np.abs(m.angles_deg - theta) < 1.5)
    assert 0.0 < m.angle_sd_deg < 1.0
    assert np.all(m.fit_r2 > 0.97)
    assert np.all(m.fit_n_points >= 10)
    assert all(meth == "z(r)" for meth in m.fit_method)
    assert m.heap_height_m == pytest.approx(base * math.tan(math.radians(theta)), abs=D)
    assert m.base_radius_m == pytest.approx(base, abs=2 * D)
    assert m.particles_lost == 0 and m.particles_on_plate == len(rad)
    assert math.hypot(*m.axis_xy_m) < D
    views = m.view_angles_deg()
    assert views["X"] == pytest.approx(theta, abs=1.0)
    assert views["Y"] == pytest.approx(theta, abs=1.0)


def test_noise_free_cone_is_exact():
    global NOISE
    saved, NOISE = NOISE, 0.0
    try:
        pos, rad = cone_heap(36.6, 0.08, seed=0)
    finally:
        NOISE = saved
    m = measure_heap(pos, rad, plate_radius_m=0.12)
    assert m.angle_of_repose_deg == pytest.approx(36.6, abs=0.05)
    assert m.cone_fit["angle_deg"] == pytest.approx(36.6, abs=0.05)


def test_asymmetric_heap_per_reading():
    pos, rad = cone_heap(30.0, 0.09, seed=4, theta_neg_x_deg=40.0)
    m = measure_heap(pos, rad, plate_radius_m=0.15)
    assert m.status == STATUS_HEAP
    reading = dict(zip(m.reading_labels, m.angles_deg))
    assert reading["+X"] == pytest.approx(30.0, abs=1.0)
    assert reading["-X"] == pytest.approx(40.0, abs=1.0)
    # the Y flanks cut across both halves; in the X view the mean is the average
    assert m.view_angles_deg()["X"] == pytest.approx(35.0, abs=1.0)
    assert m.angle_sd_deg > 3.0


def test_truncated_top_and_offset_frame():
    """A funnel-truncated top (flat at 85 % of the height) is not a plug, and the result
    does not depend on where the plate is."""
    pos, rad = cone_heap(36.6, 0.08, seed=5, truncate_at=0.85)
    ref = measure_heap(pos, rad, plate_radius_m=0.12)
    assert ref.status == STATUS_HEAP
    assert ref.angle_of_repose_deg == pytest.approx(36.6, abs=0.5)
    shift = np.array([0.3, -0.2, 0.05])
    m = measure_heap(pos + shift, rad, plate_centre_xy=(0.3, -0.2), plate_radius_m=0.12,
                     plate_top_z_m=0.05)
    assert m.status == STATUS_HEAP
    assert m.angle_of_repose_deg == pytest.approx(ref.angle_of_repose_deg, abs=1e-6)
    assert m.heap_height_m == pytest.approx(ref.heap_height_m, abs=1e-9)
    assert m.axis_xy_m[0] == pytest.approx(0.3 + ref.axis_xy_m[0], abs=1e-9)


def test_heap_wider_than_plate_and_lost_particles():
    """Fixed-base heap: the flank runs off the plate rim; what lies beyond the rim or fell
    below the plate is counted as lost and does not disturb the angle."""
    pos, rad = cone_heap(36.6, 0.10, seed=6)
    plate = 0.085
    rng = np.random.default_rng(7)
    beyond = np.hypot(pos[:, 0], pos[:, 1]) > plate
    phi = rng.uniform(0, 2 * math.pi, 50)
    off_plate = np.c_[0.1 * np.cos(phi), 0.1 * np.sin(phi), rng.uniform(0.0, 0.01, 50)]
    fallen = np.c_[rng.uniform(-0.05, 0.05, (20, 2)), rng.uniform(-0.3, -0.01, 20)]
    all_pos = np.r_[pos, off_plate, fallen]
    all_rad = np.r_[rad, _radii(rng, 70)]
    m = measure_heap(all_pos, all_rad, plate_radius_m=plate)
    assert m.particles_lost == 70 + int(beyond.sum())
    assert m.particles_on_plate == len(rad) - int(beyond.sum())
    assert m.status == STATUS_HEAP
    assert m.angle_of_repose_deg == pytest.approx(36.6, abs=0.5)
    assert m.cone_fit["angle_deg"] == pytest.approx(36.6, abs=0.5)


def test_particle_perched_on_apex_is_ignored():
    pos, rad = cone_heap(36.6, 0.08, seed=8)
    ref = measure_heap(pos, rad, plate_radius_m=0.12)
    top = pos[np.argmax(pos[:, 2] + rad)]
    extra = np.r_[pos, [top + [0.0, 0.0, 0.02]]]
    m = measure_heap(extra, np.r_[rad, 1.5e-3], plate_radius_m=0.12)
    assert m.heap_height_m == pytest.approx(ref.heap_height_m, abs=0.5 * D)  # not +20 mm
    assert m.angle_of_repose_deg == pytest.approx(ref.angle_of_repose_deg, abs=0.1)


# -- non-heaps -------------------------------------------------------------------------
def test_thin_flat_layer_is_flat():
    pos, rad = layer(0.09, 3)
    m = measure_heap(pos, rad, plate_radius_m=0.1)
    assert m.status == STATUS_FLAT
    assert m.angle_of_repose_deg == 0.0
    assert np.all(np.isnan(m.angles_deg))
    d = m.to_dict()
    assert d["status"] == "flat" and d["angle_of_repose_deg"] == 0.0
    assert "flat" in d["message"]


def test_layer_covering_the_plate_is_flat_not_plug():
    pos, rad = layer(0.1, 6)  # thick enough to be fitted; its edge is the plate rim
    m = measure_heap(pos, rad, plate_radius_m=0.1)
    assert m.status == STATUS_FLAT, m.message
    assert m.angle_of_repose_deg == 0.0


def test_very_low_mound_is_flat():
    pos, rad = cone_heap(4.5, 0.22, seed=9)  # 17 mm high: thick enough to be fitted
    m = measure_heap(pos, rad, plate_radius_m=0.25)
    assert m.status == STATUS_FLAT, m.message
    assert m.angle_of_repose_deg == 0.0
    assert np.nanmax(m.angles_deg) < 5.0  # the readings, where fitted, are small, not garbage


@pytest.mark.parametrize("n", [0, 10])
def test_nothing_fell_is_no_heap(n):
    pos, rad = cone_heap(36.6, 0.08, seed=0)
    m = measure_heap(pos[:n], rad[:n], plate_radius_m=0.1)
    assert m.status == STATUS_NO_HEAP
    assert m.angle_of_repose_deg is None
    assert m.particles_on_plate == n
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["angle_of_repose_deg"] is None
    assert d["angles_deg"] == [None] * 8
    assert d["cone_fit"]["angle_deg"] is None
    assert "no heap" in d["message"]


def test_all_particles_lost_is_no_heap():
    pos, rad = cone_heap(36.6, 0.08, seed=0)
    m = measure_heap(pos + [0.5, 0.0, 0.0], rad, plate_radius_m=0.1)
    assert m.status == STATUS_NO_HEAP and m.particles_lost == len(rad)


def test_cohesive_plug_is_reported_as_plug():
    pos, rad = plug(0.03, 0.05)
    m = measure_heap(pos, rad, plate_radius_m=0.1)
    assert m.status == STATUS_PLUG, m.message
    assert m.angle_of_repose_deg is None  # never to be mistaken for an angle of repose
    assert m.wall_angle_deg == pytest.approx(90.0, abs=5.0)
    assert all(meth == "r(z)" for meth in m.fit_method)
    assert 2 * m.flat_top_radius_m > 4 * D
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["status"] == "plug" and d["wall_angle_deg"] > 80.0
    assert "plug" in d["message"]


# -- output and validation -------------------------------------------------------------
def test_to_dict_and_files(tmp_path):
    pos, rad = cone_heap(36.6, 0.08, seed=2)
    m = measure_heap(pos, rad, plate_radius_m=0.12)
    d = json.loads(json.dumps(m.to_dict(include_profiles=True), allow_nan=False))
    for key in ("status", "angle_of_repose_deg", "angles_deg", "angle_sd_deg",
                "reading_labels", "fit_r2", "cone_fit", "heap_height_m", "base_radius_m",
                "particles_on_plate", "particles_lost", "lower_fraction", "upper_fraction",
                "message", "profiles"):
        assert key in d
    assert set(d["cone_fit"]) >= {"angle_deg", "r2", "apex_height_m"}
    assert len(d["profiles"]) == 8 and d["profiles"][0]["label"] == "+X"

    csv_path = tmp_path / "out" / "profile.csv"
    write_profile_csv(m, csv_path)
    import pandas as pd

    df = pd.read_csv(csv_path)
    assert list(df.columns[:5]) == ["sector", "azimuth_deg", "r_m", "z_top_m", "used_in_fit"]
    assert set(df["sector"]) >= {"+X", "-X", "+Y", "-Y"}
    assert int(df["used_in_fit"].sum()) == int(m.fit_n_points.sum())

    png = tmp_path / "heap.png"
    plot_heap(m, png, title="synthetic 36.6 deg")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    js = tmp_path / "heap.json"
    write_measurement_json(m, js)
    assert json.loads(js.read_text())["status"] == "heap"
    # atomic writes leave no temporary files behind
    assert sorted(os.listdir(tmp_path)) == ["heap.json", "heap.png", "out"]
    assert os.listdir(tmp_path / "out") == ["profile.csv"]


def test_plot_non_heaps(tmp_path):
    pos, rad = plug(0.03, 0.05)
    plot_heap(measure_heap(pos, rad, plate_radius_m=0.1), tmp_path / "plug.png")
    plot_heap(measure_heap(np.zeros((0, 3)), np.zeros(0), plate_radius_m=0.1),
              tmp_path / "empty.png")
    assert (tmp_path / "plug.png").stat().st_size > 0
    assert (tmp_path / "empty.png").stat().st_size > 0


def test_input_validation():
    pos, rad = np.zeros((40, 3)), np.full(40, 1e-3)
    with pytest.raises(ValueError):
        measure_heap(pos, rad, plate_radius_m=0.1, n_sectors=6)
    with pytest.raises(ValueError):
        measure_heap(pos, rad, plate_radius_m=0.1, lower_fraction=0.8, upper_fraction=0.2)
    with pytest.raises(ValueError):
        measure_heap(pos[:, :2], rad, plate_radius_m=0.1)
    with pytest.raises(ValueError):
        measure_heap(pos, rad, plate_radius_m=0.0)
    m = measure_heap(pos, 1e-3, plate_radius_m=0.1, n_sectors=12)  # scalar radius
    assert len(m.reading_labels) == 12
    assert [m.reading_labels[k] for k in (0, 3, 6, 9)] == ["+X", "+Y", "-X", "-Y"]
