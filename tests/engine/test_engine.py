"""Conservation laws, walls, checkpoints, reproducibility and blow-up diagnosis."""
import math

import numpy as np
import pytest
from physics_helpers import assert_conserves_momentum, materials

import soil_dem as sd
from soil_dem.stl import write_stl

ZERO_G = (0.0, 0.0, 0.0)


def _cloud(n, seed, box=0.02, radius_range=(1e-3, 1.5e-3)):
    dist = sd.SizeDistribution(radii_m=radius_range, mass_fractions=(0.5, 0.5))
    pk = sd.fill_region(sd.BoxRegion((-box,) * 3, (box,) * 3), dist, seed, count=n)
    rng = np.random.default_rng(seed)
    return pk.positions_m, pk.radii_m, rng.normal(0, 0.3, size=(n, 3))


def _hertz_energy(sim, mats):
    """Kinetic + Hertz elastic energy (8/15 E* sqrt(R*) d^2.5 per contact) of a free cloud."""
    x, r = sim.positions(), sim.radii()
    e_eff = mats.materials["p"].youngs_modulus / (2 * (1 - mats.materials["p"].poisson_ratio ** 2))
    from scipy.spatial import cKDTree
    pairs = cKDTree(x).query_pairs(2 * r.max(), output_type="ndarray")
    d = r[pairs[:, 0]] + r[pairs[:, 1]] - np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    r_eff = r[pairs[:, 0]] * r[pairs[:, 1]] / (r[pairs[:, 0]] + r[pairs[:, 1]])
    touching = d > 0
    elastic = np.sum(8 / 15 * e_eff * np.sqrt(r_eff[touching]) * d[touching] ** 2.5)
    return sim.kinetic_energy() + elastic


def test_elastic_frictionless_cloud_conserves_energy():
    mats = materials(restitution=1.0, friction=0.0)
    x, r, v = _cloud(60, seed=3, box=0.012)
    settings = sd.SimulationSpec(time_step_s=2e-7, gravity_m_s2=ZERO_G)
    sim = sd.Simulation(mats, positions_m=x, radii_m=r, material="p", velocities_m_s=v,
                        settings=settings, domain_min_m=(-0.1,) * 3, domain_max_m=(0.1,) * 3)
    e0 = _hertz_energy(sim, mats)
    collisions_seen = []
    sim.run(duration_s=0.01, callback=lambda s: collisions_seen.append(s.contact_count()), every=500)
    assert max(collisions_seen) > 0  # the cloud did collide
    assert _hertz_energy(sim, mats) == pytest.approx(e0, rel=1e-6)


def test_free_cloud_conserves_linear_momentum_to_round_off():
    mats = materials(restitution=0.3, friction=0.5, rolling=0.2, surface_energy=1.0)
    x, r, v = _cloud(80, seed=5, box=0.01)
    settings = sd.SimulationSpec(time_step_s=2e-6, gravity_m_s2=ZERO_G)
    sim = sd.Simulation(mats, positions_m=x, radii_m=r, material="p", velocities_m_s=v - v.mean(0),
                        settings=settings, domain_min_m=(-0.1,) * 3, domain_max_m=(0.1,) * 3)
    assert_conserves_momentum(sim, 0.02)


def _resting_wall_force(walls, x0, radius=2e-3, duration=0.15, rolling=0.0):
    mats = materials(restitution=0.2, friction=0.5, rolling=rolling)
    settings = sd.SimulationSpec(time_step_s=5e-6, rolling_model="epsd")
    sim = sd.Simulation(mats, positions_m=[x0], radii_m=[radius], material="p", walls=walls,
                        settings=settings)
    sim.run(duration_s=duration)
    weight = sim.masses()[0] * 9.8
    return sim, sim.wall_forces()[:, :3].sum(axis=0), weight


def test_sphere_at_rest_in_cylinder_on_plate():
    walls = [sd.Cylinder("w", radius_m=0.01, height_m=0.02), sd.Disk("w", radius_m=0.01)]
    sim, total, weight = _resting_wall_force(walls, (0.005, 0.0, 0.003))
    assert total[2] == pytest.approx(-weight, rel=1e-3)
    assert np.hypot(total[0], total[1]) < 1e-3 * weight
    assert np.linalg.norm(sim.velocities()) < 1e-4


def test_sphere_at_rest_on_funnel_wall():
    """Held on the inside of a shallow cone (19 deg) by friction and EPSD rolling friction."""
    walls = [sd.ConeFrustum("w", origin_m=(0, 0, 0), bottom_radius_m=1e-3, top_radius_m=0.03,
                            height_m=0.01)]
    slope = math.atan2(0.01, 0.029)
    rho = 0.015
    z_wall = (rho - 1e-3) / 0.029 * 0.01
    x0 = (rho - 2e-3 * math.sin(slope), 0.0, z_wall + 2.0005e-3 * math.cos(slope))
    sim, total, weight = _resting_wall_force(walls, x0, rolling=0.5)
    assert total[2] == pytest.approx(-weight, rel=1e-3)
    assert np.hypot(total[0], total[1]) < 1e-3 * weight
    assert np.linalg.norm(sim.positions()[0] - x0) < 1e-4  # it stayed where it was put


def test_sphere_on_stl_plate_counts_shared_vertex_once(tmp_path):
    """Eight triangles meet at the centre vertex under the sphere: one contact, not eight."""
    h = 0.02
    verts = np.array([[0, 0, 0], [h, 0, 0], [h, h, 0], [0, h, 0], [-h, h, 0], [-h, 0, 0],
                      [-h, -h, 0], [0, -h, 0], [h, -h, 0]], float)
    tris = np.array([[0, k, k % 8 + 1] for k in range(1, 9)])
    path = tmp_path / "plate.stl"
    write_stl(path, verts, tris)
    plate = sd.TriangleMesh.from_stl(path, material="w")
    sim, total, weight = _resting_wall_force([plate], (0.0, 0.0, 2.001e-3), duration=0.1)
    assert total[2] == pytest.approx(-weight, rel=1e-3)
    contacts = sim.contacts()
    assert contacts["is_wall"].sum() == 1
    # and on a shared edge (between two triangles)
    sim, total, weight = _resting_wall_force([plate], (0.01, 0.0, 2.001e-3), duration=0.1)
    assert total[2] == pytest.approx(-weight, rel=1e-3)


def _heap(seed, n=150):
    mats = materials(restitution=0.4, friction=0.5, rolling=0.1, surface_energy=0.5)
    pk = sd.fill_region(sd.CylinderRegion((0, 0), 0.0, 0.05, 0.01), sd.SizeDistribution(
        radii_m=(1e-3, 1.5e-3), mass_fractions=(0.5, 0.5)), seed, count=n)
    settings = sd.SimulationSpec(time_step_s=1e-5)
    return sd.Simulation(mats, positions_m=pk.positions_m, radii_m=pk.radii_m, material="p",
                         walls=[sd.Disk("w", radius_m=0.03)], settings=settings)


def test_checkpoint_restart_gives_identical_trajectory(tmp_path):
    sim = _heap(seed=11)
    sim.run(steps=3000)
    sim.checkpoint(tmp_path / "state.ckpt")
    sim.run(steps=4000)
    reference = sim.positions()
    restarted = sd.Simulation.restart(tmp_path / "state.ckpt")
    assert restarted.step_count == 3000
    restarted.run(steps=4000)
    np.testing.assert_array_equal(restarted.positions(), reference)
    np.testing.assert_array_equal(restarted.velocities(), sim.velocities())


def test_same_seed_same_result_different_seed_differs():
    a, b, c = _heap(seed=7), _heap(seed=7), _heap(seed=8)
    for sim in (a, b, c):
        sim.run(steps=3000)
    np.testing.assert_array_equal(a.positions(), b.positions())
    assert not np.array_equal(a.positions()[: len(c.positions())], c.positions())


def test_servo_wall_holds_target_force():
    """A platen pressing a small packing settles at the target force within 2 %."""
    mats = materials(restitution=0.3, friction=0.3, shear_modulus_pa=5e7)
    pk = sd.fill_region(sd.CylinderRegion((0, 0), 0.0, 0.03, 0.01),
                        sd.SizeDistribution(radii_m=(1e-3,), mass_fractions=(1.0,)), 1, count=120)
    target = 5.0  # N, pushing the platen upwards
    top = pk.positions_m[:, 2].max() + 1.05e-3
    walls = [sd.Cylinder("w", radius_m=0.01, height_m=0.05), sd.Disk("w", radius_m=0.01),
             sd.Disk("w", origin_m=(0, 0, top), radius_m=0.01,
                     servo=sd.Servo(axis=(0, 0, 1), target_force_n=target, gain_m_s_per_n=1e-2,
                                    max_speed_m_s=0.05))]
    sim = sd.Simulation(mats, positions_m=pk.positions_m, radii_m=pk.radii_m, material="p",
                        walls=walls, settings=sd.SimulationSpec(time_step_s=5e-6))
    sim.run(duration_s=0.3)
    samples = []
    sim.run(duration_s=0.05, callback=lambda s: samples.append(s.wall_forces()[2, 2]), every=200)
    assert np.mean(samples) == pytest.approx(target, rel=0.02)


def test_prescribed_wall_motion_moves_the_wall():
    mats = materials()
    walls = [sd.Plane("w", point_m=(0, 0, 0), normal=(0, 0, 1), velocity_m_s=(0, 0, 0.1))]
    sim = sd.Simulation(mats, positions_m=[[0, 0, 0.05]], radii_m=[1e-3], material="p", walls=walls,
                        settings=sd.SimulationSpec(time_step_s=1e-5, gravity_m_s2=ZERO_G))
    sim.run(steps=1000)
    assert sim.wall_state()[0, 2] == pytest.approx(0.1 * 1000 * 1e-5, rel=1e-9)


@pytest.mark.parametrize("kind", ["disk", "stl"])
def test_translated_wall_carries_the_resting_sphere_down(kind, tmp_path):
    """A wall shifted 1 mm down at once: the sphere falls onto it and rests 1 mm lower (the
    mesh's vertices move with it and its neighbour lists are rebuilt)."""
    if kind == "disk":
        wall = sd.Disk("w", radius_m=0.02)
    else:
        h = 0.02
        verts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)
        write_stl(tmp_path / "plate.stl", verts, np.array([[0, 1, 2], [0, 2, 3]]))
        wall = sd.TriangleMesh.from_stl(tmp_path / "plate.stl", material="w")
    sim, _, weight = _resting_wall_force([wall], (0.003, 0.002, 2.001e-3), duration=0.1)
    z_rest = sim.positions()[0, 2]
    before = sim.wall_meshes()[0][0]
    sim.translate_wall(0, (0.0, 0.0, -1e-3))
    np.testing.assert_allclose(sim.wall_meshes()[0][0], before + [0.0, 0.0, -1e-3], atol=1e-12)
    sim.run(duration_s=0.15)
    assert sim.positions()[0, 2] == pytest.approx(z_rest - 1e-3, abs=2e-6)
    assert sim.wall_forces()[0, 2] == pytest.approx(-weight, rel=1e-3)
    with pytest.raises(ValueError, match="offset_m"):
        sim.translate_wall(0, (0.0, math.nan, 0.0))


def test_clamped_particle_moves_at_its_prescribed_velocity():
    """A clamped particle ignores gravity and contacts and moves at the prescribed velocity;
    released, it falls freely again."""
    mats = materials()
    sim = sd.Simulation(mats, positions_m=[[0, 0, 0.01], [0, 0, 0.0121]], radii_m=[1e-3, 1e-3],
                        material="p", settings=sd.SimulationSpec(time_step_s=1e-5))
    sim.set_fixed([0], velocity_m_s=(0.0, 0.0, 0.2))  # drives into particle 1 above it
    sim.run(steps=1000)
    assert sim.positions()[0] == pytest.approx([0.0, 0.0, 0.01 + 0.2 * 1000 * 1e-5], abs=1e-12)
    assert sim.velocities()[0] == pytest.approx([0.0, 0.0, 0.2], abs=1e-15)
    assert sim.velocities()[1, 2] > 0.2  # pushed ahead of it, against gravity
    assert sim.fixed().tolist() == [True, False] and sim.active().all()
    sim.set_fixed([0], False)
    v0 = sim.velocities()[0, 2]
    sim.run(steps=100)
    assert sim.velocities()[0, 2] == pytest.approx(v0 - 9.8 * 100 * 1e-5, rel=1e-6)


def test_blow_up_is_diagnosed():
    """A time step forced far above the Rayleigh limit with overlapping insertion explodes
    and is stopped with a message naming step, particle and cause."""
    mats = materials(shear_modulus_pa=1e9)
    x = np.array([[0, 0, 0], [1.2e-3, 0, 0]])
    settings = sd.SimulationSpec(time_step_s=5e-5, force_time_step=True, max_speed_m_s=20.0,
                                 gravity_m_s2=ZERO_G, check_every=10)
    sim = sd.Simulation(mats, positions_m=x, radii_m=[1e-3, 1e-3], material="p", settings=settings,
                        domain_min_m=(-0.2,) * 3, domain_max_m=(0.2,) * 3)
    with pytest.raises(sd.SimulationBlowUp, match=r"step \d+.*particle \d.*Rayleigh.*overlap"):
        sim.run(steps=2000)


def test_time_step_above_rayleigh_refused():
    mats = materials()
    with pytest.raises(ValueError, match="time_step_s.*Rayleigh"):
        sd.Simulation(mats, positions_m=[[0, 0, 0]], radii_m=[1e-3], material="p",
                      settings=sd.SimulationSpec(time_step_s=1e-3))


@pytest.mark.parametrize("radius", [0.0, -1e-3, float("nan")])
def test_non_positive_radius_refused(radius):
    with pytest.raises(ValueError, match=r"radii_m\[0\].*> 0"):
        sd.Simulation(materials(), positions_m=[[0, 0, 0]], radii_m=[radius], material="p")


def test_particles_leaving_domain_are_counted_lost():
    mats = materials()
    sim = sd.Simulation(mats, positions_m=[[0, 0, 0.0], [0.005, 0, 0]], radii_m=[1e-3, 1e-3],
                        material="p", velocities_m_s=[[0, 0, -1.0], [0, 0, 0]],
                        settings=sd.SimulationSpec(time_step_s=1e-5, gravity_m_s2=ZERO_G),
                        domain_min_m=(-0.01, -0.01, -0.01), domain_max_m=(0.01, 0.01, 0.01))
    sim.run(steps=2000)
    assert sim.lost_count == 1
    assert sim.active().tolist() == [False, True]


def test_rayleigh_time_step_of_paper_soil():
    mats = sd.material_set(sd.preset("saline-soil"))
    dt = sd.materials.rayleigh_time_step(1e-3, mats.materials["soil"])
    g, rho, nu = 5.74e6, 1622.5, 0.3
    assert dt == pytest.approx(math.pi * 1e-3 * math.sqrt(rho / g) / (0.1631 * nu + 0.8766))
    assert 1.2e-5 / dt < 0.25  # the paper's step is ~21 % of Rayleigh


def test_the_engine_description_names_a_cpu_fallback(monkeypatch):
    from soil_dem import runtime
    runtime.init()  # the suite's process runs on the CPU
    assert runtime.describe()["arch"] == "cpu" and runtime.describe()["backend"] in ("x64", "arm64")
    monkeypatch.setitem(runtime._STATE, "arch", "cuda")  # as if cuda had been asked for, on a CPU-only machine
    info = runtime.describe()
    assert info["arch_requested"] == "cuda" and info["arch"] == "cpu"
    assert "simulation.arch = cuda is not available here; ran on cpu" in info["note"]
