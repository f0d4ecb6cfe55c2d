"""The parallel driver against the serial one (soil_dem.drivers), its reproducibility, the
kernels' law (contact_law_fast) against the reference law, the kernel launcher, and run(every_s=...)."""

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from locations import TESTS_DIR
from physics_helpers import assert_conserves_momentum, assert_laws_agree, compare_laws, materials, random_contacts

import soil_dem as sd
from soil_dem.simulation import PARALLEL_THRESHOLD, uses_parallel_driver

ZERO_G = (0.0, 0.0, 0.0)


def _heap(parallel, n=120, surface_energy=0.5, rolling_model="constant_torque", seed=4):
    mats = materials(restitution=0.3, friction=0.5, rolling=0.2, surface_energy=surface_energy)
    pk = sd.fill_region(sd.CylinderRegion((0, 0), 0.0015, 0.03, 0.0085), sd.SizeDistribution(
        radii_m=(1e-3, 1.4e-3), mass_fractions=(0.5, 0.5)), seed, count=n)
    walls = [sd.Cylinder("w", radius_m=0.01, height_m=0.05), sd.Disk("w", radius_m=0.03)]
    return sd.Simulation(mats, positions_m=pk.positions_m, radii_m=pk.radii_m, material="p",
                         walls=walls, settings=sd.SimulationSpec(
                             time_step_s=1e-5, parallel=parallel, rolling_model=rolling_model))


def _digest(sim) -> str:
    h = hashlib.sha256()
    for arr in (sim.positions(), sim.velocities(), sim.angular_velocities(), sim.wall_forces()):
        h.update(np.ascontiguousarray(arr, np.float64).tobytes())
    return h.hexdigest()[:16]


def test_driver_choice():
    small = _heap("auto", n=20)
    assert small.driver == "serial" and not small.parallel
    assert _heap("parallel", n=20).driver == "parallel"
    side = int(np.ceil(PARALLEL_THRESHOLD ** (1 / 3)))
    x = np.stack(np.meshgrid(*[np.arange(side) * 3e-3] * 3, indexing="ij"), -1).reshape(-1, 3)[:PARALLEL_THRESHOLD]
    big = sd.Simulation(materials(), positions_m=x, radii_m=np.full(len(x), 1e-3), material="p",
                        settings=sd.SimulationSpec(time_step_s=1e-5, gravity_m_s2=ZERO_G))
    from soil_dem import runtime
    expected = "parallel" if runtime.threads() > 1 else "serial"
    assert big.driver == expected and big.stats()["driver"] == expected
    # the rule: parallel from PARALLEL_THRESHOLD grains and only on more than one thread
    assert uses_parallel_driver("auto", PARALLEL_THRESHOLD, 2)
    assert not uses_parallel_driver("auto", PARALLEL_THRESHOLD - 1, 2)
    assert not uses_parallel_driver("auto", 10 ** 6, 1)
    assert uses_parallel_driver("parallel", 10, 1) and not uses_parallel_driver("serial", 10 ** 6, 8)
    with pytest.raises(ValueError, match="simulation.threads"):
        sd.SimulationSpec(threads=-1)


@pytest.mark.parametrize("rolling_model", ["constant_torque", "epsd"])
def test_parallel_driver_follows_the_serial_one_to_rounding(rolling_model):
    """Over a short JKR collapse in a cylinder the two drivers differ only by rounding (the
    sums run in another order; both evaluate contact_law_fast, the parallel driver with
    precomputed reciprocals, the serial one with reciprocals worked out per contact)."""
    serial, parallel = _heap("serial", rolling_model=rolling_model), _heap("parallel", rolling_model=rolling_model)
    for sim in (serial, parallel):
        sim.run(steps=5000)
    assert parallel.driver == "parallel" and serial.driver == "serial"
    assert serial.contact_count() > 60 and parallel.contact_count() == serial.contact_count()
    np.testing.assert_allclose(parallel.positions(), serial.positions(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(parallel.velocities(), serial.velocities(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(parallel.wall_forces(), serial.wall_forces(), rtol=1e-6,
                               atol=1e-9 * np.abs(serial.wall_forces()).max())
    assert parallel.stats()["rebuilds"] == serial.stats()["rebuilds"]


def test_parallel_driver_is_reproducible_whatever_the_batches(tmp_path):
    """Same result twice; the same whether run in one call, in callback-sized pieces or across
    a checkpoint (the fused and unfused step sequences are the same operations)."""
    one = _heap("parallel")
    one.run(steps=900)
    pieces = _heap("parallel")
    pieces.run(steps=900, callback=lambda s: None, every=37)
    again = _heap("parallel")
    again.run(steps=450)
    again.checkpoint(tmp_path / "p.ckpt")
    restarted = sd.Simulation.restart(tmp_path / "p.ckpt")
    assert restarted.driver == "parallel"
    restarted.run(steps=450)
    assert _digest(one) == _digest(pieces) == _digest(restarted)


def test_parallel_driver_does_not_depend_on_the_thread_count():
    """A gather-only force loop: the result on one thread equals the result on all of them."""
    here = _heap("parallel")
    here.run(steps=600)
    code = ("import sys; sys.path[:0] = sys.argv[1:]; import test_drivers as t; "
            "s = t._heap('parallel'); s.run(steps=600); print(t._digest(s))")
    env = dict(os.environ, SOIL_DEM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", code, os.path.dirname(__file__), str(TESTS_DIR)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == _digest(here)


def _bonded(parallel):
    n, r, gap = 10, 1e-3, 2.04e-3
    x = np.column_stack([np.arange(n) * gap, np.zeros(n), np.zeros(n)])
    sim = sd.Simulation(materials(), positions_m=x, radii_m=np.full(n, r), material="p",
                        settings=sd.SimulationSpec(time_step_s=2e-6, parallel=parallel),
                        domain_min_m=(-0.01, -0.01, -0.02), domain_max_m=(0.03, 0.01, 0.01))
    assert sim.form_bonds(bond_radius_m=1e-3, normal_stiffness_n_m3=3.5e7,
                          shear_stiffness_n_m3=2.4e7, critical_normal_stress_pa=3.1e4,
                          critical_shear_stress_pa=2.1e4, contact_radius_m=1.05 * r) == 9
    sim.set_fixed([0, 1])
    return sim


def _meshed(parallel):
    plate = sd.TriangleMesh("w", vertices_m=[[-0.02, -0.02, 0], [0.02, -0.02, 0.004],
                                             [0, 0.03, 0.002]], triangles=[[0, 1, 2]],
                            velocity_m_s=(0.005, 0, 0))
    pk = sd.fill_region(sd.BoxRegion((-0.006, -0.006, 0.004), (0.006, 0.006, 0.016)),
                        sd.SizeDistribution(radii_m=(1e-3,), mass_fractions=(1.0,)), 2, count=40)
    walls = [plate, sd.Plane("w", point_m=(0, 0, 0.02), normal=(0, 0, -1),
                             servo=sd.Servo(target_force_n=0.05, gain_m_s_per_n=0.2))]
    return sd.Simulation(materials(friction=0.4, surface_energy=0.2), positions_m=pk.positions_m,
                         radii_m=pk.radii_m, material="p", walls=walls,
                         settings=sd.SimulationSpec(time_step_s=1e-5, parallel=parallel),
                         domain_min_m=(-0.05,) * 3, domain_max_m=(0.05,) * 3)


def _lifted(parallel):
    sim = _heap(parallel)
    sim.set_wall_motion(0, velocity_m_s=(0.0, 0.0, 0.05))  # the cylinder lifts: a wall moves every step
    return sim


@pytest.mark.parametrize("build, steps", [(_heap, 900), (_lifted, 900), (_bonded, 3000), (_meshed, 1500)],
                         ids=["heap", "lifted", "bonded", "mesh-servo"])
def test_lanes_take_the_same_steps_as_a_launch_per_step(build, steps, monkeypatch):
    """On the CPU the parallel driver runs its steps in lanes, one thread each, meeting at
    barriers (kernels.run_lanes); with SOIL_DEM_LANES=0 it launches every step (as on a GPU).
    Every particle sees the same operations in the same order: the same trajectory to the bit,
    with moving walls, bonds (gathered before any drift), a mesh and a servo."""
    from soil_dem import runtime
    lanes = build("parallel")
    assert lanes.driver == "parallel" and lanes._driver.lanes == runtime.threads()  # noqa: SLF001
    monkeypatch.setenv("SOIL_DEM_LANES", "0")
    launches = build("parallel")
    assert launches._driver.lanes == 0  # noqa: SLF001
    for sim in (lanes, launches):
        sim.run(steps=steps)
    assert lanes.stats()["rebuilds"] == launches.stats()["rebuilds"] > 1
    assert _digest(lanes) == _digest(launches)
    if build is _bonded:
        assert lanes.bond_counts() == launches.bond_counts()
        for key, value in lanes.bonds().items():
            np.testing.assert_array_equal(value, launches.bonds()[key])


def test_lanes_share_the_work_and_a_lane_without_a_thread_is_diagnosed():
    """Lane ranges of blocks with about equal work; more lanes than the process has threads
    cannot meet: the barrier gives up and the run stops with the reason."""
    from soil_dem import runtime
    from soil_dem.drivers import lane_bounds
    assert lane_bounds(np.ones(10), 2).tolist() == [0, 5, 10]
    assert lane_bounds(np.array([5, 1, 1, 1, 1, 1]), 2).tolist() == [0, 1, 6]
    assert lane_bounds(np.array([1, 1, 1, 1, 1, 1, 1, 9]), 2).tolist() == [0, 7, 8]
    assert lane_bounds(np.ones(1), 3).tolist() == [0, 0, 1, 1]  # lanes without a block wait at the barriers
    assert lane_bounds(np.zeros(0), 2).tolist() == [0, 0, 0]
    sim = _heap("parallel")
    sim.run(steps=20)
    sim._driver.lanes = runtime.threads() + 1  # noqa: SLF001 - one lane more than there are threads
    sim._driver._version = None  # noqa: SLF001 - rebuild the driver's arrays for that many lanes
    sim._driver.patience = 100_000  # noqa: SLF001 - give up in milliseconds
    with pytest.raises(RuntimeError, match="lanes lost each other.*serial"):
        sim.run(steps=200)


def test_parallel_driver_conserves_momentum_to_round_off():
    mats = materials(restitution=0.3, friction=0.5, rolling=0.2, surface_energy=1.0)
    dist = sd.SizeDistribution(radii_m=(1e-3, 1.5e-3), mass_fractions=(0.5, 0.5))
    pk = sd.fill_region(sd.BoxRegion((-0.01,) * 3, (0.01,) * 3), dist, 5, count=80)
    v = np.random.default_rng(5).normal(0, 0.3, size=(80, 3))
    sim = sd.Simulation(mats, positions_m=pk.positions_m, radii_m=pk.radii_m, material="p",
                        velocities_m_s=v - v.mean(0), domain_min_m=(-0.1,) * 3, domain_max_m=(0.1,) * 3,
                        settings=sd.SimulationSpec(time_step_s=2e-6, gravity_m_s2=ZERO_G,
                                                   parallel="parallel"))
    assert_conserves_momentum(sim, 0.02)


def test_parallel_driver_with_bonds_mesh_and_servo():
    """Bonds (their j side gathered through the reverse bond index), a moving STL-like mesh and
    a servo platen: the same as the serial driver over a short run."""
    for build, steps in ((_bonded, 5000), (_meshed, 2000)):
        serial, parallel = build("serial"), build("parallel")
        for sim in (serial, parallel):
            sim.run(steps=steps)
        assert parallel.driver == "parallel"
        np.testing.assert_allclose(parallel.positions(), serial.positions(), rtol=0, atol=1e-9)
        if serial.walls:
            np.testing.assert_allclose(parallel.wall_forces(), serial.wall_forces(), rtol=1e-5,
                                       atol=1e-9 + 1e-6 * np.abs(serial.wall_forces()).max())
        assert parallel.bond_counts() == serial.bond_counts()
        assert parallel.contact_count() == serial.contact_count()


def test_parallel_law_equals_the_reference_law():
    """contact.law.contact_law_fast (both drivers') against contact_law over random
    contacts: Hertz and JKR, sticking and sliding, both rolling models."""
    from soil_dem import runtime
    runtime.init()
    import taichi as ti

    from soil_dem.contact.normal import jkr_contact_radius, jkr_root
    from soil_dem.contact.pair_table import PairTable, column_index

    mats = materials(restitution=0.26, friction=0.3, rolling=0.2, surface_energy=10.0)
    mats.add_interaction(sd.Interaction(("w", "w"), 0.5, 0.4, 0.1, 0.0))  # a Hertz pair
    table = PairTable.from_materials(mats).values
    inp = random_contacts(4000, seed=1)
    assert column_index("static_friction") < table.shape[2]
    for model in (0, 1):
        for mat in (0, 1):
            assert_laws_agree(compare_laws(table, inp, model, mat))

    # the JKR contact radius: the parallel law's closed-form root against the reference's
    @ti.kernel
    def roots(pair_params: ti.types.ndarray(ndim=3), inp: ti.types.ndarray(ndim=2), out: ti.types.ndarray(ndim=2)):
        for k in range(inp.shape[0]):
            d, r = inp[k, 0], inp[k, 1]
            e = pair_params[0, 0, 0]
            root = jkr_root(d, r, ti.sqrt(4.0 * 3.141592653589793 * 10.0 / e))
            out[k, 0], out[k, 1] = jkr_contact_radius(d, r, e, 10.0), root * root

    out = np.zeros((len(inp), 2))
    roots(table, inp, out)
    jkr = inp[:, 0] > -1e-6  # away from the end of the branch
    np.testing.assert_allclose(out[jkr, 1], out[jkr, 0], rtol=1e-13)


def test_the_kernels_cube_root_is_exact_to_three_ulp():
    """contact.normal.cbrt (the JKR root's cube root, bit-pattern guess and three Halley steps)
    over 300 decades against the correctly rounded cube root (50-digit decimal arithmetic;
    numpy's own cbrt is no reference: numpy 2.4.6's is up to 3 ulp off, where an earlier one
    agreed with the kernel's to 2.25 ulp); 0 for x <= 0.  Measured on 20,000 values: 60 %
    correctly rounded, 38 % 1 ulp off, 2.4 % 2 ulp, 4 values 3 ulp."""
    from soil_dem import runtime
    runtime.init()
    from decimal import Decimal, getcontext

    import taichi as ti

    from soil_dem.contact.normal import cbrt

    @ti.kernel
    def cube_roots(inp: ti.types.ndarray(ndim=1), out: ti.types.ndarray(ndim=1)):
        for k in range(inp.shape[0]):
            out[k] = cbrt(inp[k])

    x = np.concatenate([10.0 ** np.random.default_rng(3).uniform(-150, 150, 20000), [1.0, 8.0, 27e-9, 0.0, -8.0]])
    out = np.zeros_like(x)
    cube_roots(x, out)
    positive = x > 0
    getcontext().prec = 50
    exact = np.array([float(Decimal(float(v)) ** (Decimal(1) / 3)) for v in x[positive]])
    ulps = np.abs(out[positive] - exact) / np.spacing(exact)
    assert np.max(ulps) <= 3.0 and np.mean(ulps <= 1.0) > 0.95
    assert out[-5] == 1.0 and out[-4] == 2.0 and list(out[-2:]) == [0.0, 0.0]


def test_bound_kernels_take_the_fast_path():
    sim = _heap("parallel", n=30)
    sim.run(steps=10)
    bound = sim._driver._bound  # noqa: SLF001 - the launcher's own check
    assert bound and all(kernel.fast_path_error is None for kernel in bound.values())
    plain = subprocess.run(
        [sys.executable, "-c", "import sys; sys.path[:0] = sys.argv[1:]; import test_drivers as t; "
         "s = t._heap('parallel', n=30); s.run(steps=10); print(t._digest(s)); "
         "print(all(k.fast_path_error for k in s._driver._bound.values()))", os.path.dirname(__file__),
         str(TESTS_DIR)],
        env=dict(os.environ, SOIL_DEM_PLAIN_LAUNCH="1"), capture_output=True, text=True, timeout=600)
    assert plain.returncode == 0, plain.stderr[-2000:]
    digest, all_plain = plain.stdout.strip().splitlines()[-2:]
    assert digest == _digest(sim) and all_plain == "True"


def test_run_every_seconds():
    sim = _heap("serial", n=20)
    seen = []
    assert sim.run(duration_s=0.001, callback=lambda s: seen.append(s.step_count), every_s=2.5e-4) == 100
    assert seen == [25, 50, 75, 100]
    seen.clear()
    sim.run(steps=7, callback=lambda s: seen.append(s.step_count), every_s=1e-9)  # at least one step
    assert seen == list(range(101, 108))
    seen.clear()
    sim.run(steps=10, callback=lambda s: seen.append(s.step_count) or True, every_s=3e-5)
    assert seen == [110]  # True stops the run
    with pytest.raises(ValueError, match="at most one of every"):
        sim.run(steps=10, every=2, every_s=1e-4)
    with pytest.raises(ValueError, match="every_s = 0"):
        sim.run(steps=10, every_s=0)
    with pytest.raises(ValueError, match="duration_s"):
        sim.run(duration_s=float("nan"))
    assert json.dumps(sim.stats())  # plain data


@pytest.mark.parametrize("parallel", ["serial", "parallel"])
def test_blow_up_is_diagnosed_by_either_driver(parallel):
    mats = materials(shear_modulus_pa=1e9)
    x = np.array([[0, 0, 0], [1.2e-3, 0, 0]])
    settings = sd.SimulationSpec(time_step_s=5e-5, force_time_step=True, max_speed_m_s=20.0,
                                 gravity_m_s2=ZERO_G, check_every=10, parallel=parallel)
    sim = sd.Simulation(mats, positions_m=x, radii_m=[1e-3, 1e-3], material="p", settings=settings,
                        domain_min_m=(-0.2,) * 3, domain_max_m=(0.2,) * 3)
    with pytest.raises(sd.SimulationBlowUp, match=r"step \d+.*particle \d.*Rayleigh.*overlap"):
        sim.run(steps=2000)
    assert sim.step_count < 2000
