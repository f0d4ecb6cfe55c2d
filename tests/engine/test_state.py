"""The engine-state table, the kernels' arguments, and the domain and grid sizing."""
import numpy as np
import pytest
from physics_helpers import materials

import soil_dem as sd
from soil_dem import grid
from soil_dem.state import (
    ARRAYS,
    GI_LOST,
    GI_STEP,
    SPECS,
    Sizes,
    check_indices,
    host_shape,
    kernel_arrays,
    sizes_of,
    zeros,
)

SIZES = Sizes(particles=5, neighbours=7, contacts=4, bonds=2, cells=30, materials=3, wall_rows=2,
              triangle_rows=1)


def _kernels():
    sd.Simulation(materials(), positions_m=[[0, 0, 0.002]], radii_m=[1e-3], material="p",
                  domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)  # starts Taichi
    from soil_dem import kernels
    return kernels


def test_every_array_is_a_kernel_argument_and_every_kernel_argument_is_in_the_table():
    k = _kernels()
    assert set(kernel_arrays(k.run_serial)) == set(SPECS)
    for kernel, scalars in ((k.run_serial, ["nsteps", "lammps_law"]), (k.rebuild, []),
                            (k.scatter_forces, ["lammps_law"])):
        import inspect
        params = list(inspect.signature(kernel.__wrapped__).parameters)
        assert params == [*kernel_arrays(kernel), *scalars]
    assert len({spec.name for spec in ARRAYS}) == len(ARRAYS)


def test_allocation_follows_the_table():
    host = zeros(SIZES)
    assert list(host) == [spec.name for spec in ARRAYS]
    assert host["neighbours"].shape == (5, 8) and host["contact_history"].shape == (4, 5, 3, 3)
    assert host["bond_loads"].shape == (5, 2, 4, 3) and host["pair_params"].shape[:2] == (3, 3)
    assert host["x"].dtype == np.float64 and host["globals_i"].dtype == np.int32
    assert sizes_of(host) == SIZES
    assert host_shape(SPECS["triangle_corners"], SIZES) == (1, 3, 3)


def test_sizes_of_names_what_does_not_fit():
    host = zeros(SIZES)
    with pytest.raises(ValueError, match="engine arrays: missing contact_partners; unknown extra"):
        sizes_of({**{k: v for k, v in host.items() if k != "contact_partners"}, "extra": np.zeros(1)})
    with pytest.raises(ValueError, match=r"engine array contact_touched has shape \(5, 3\); "
                                         r"expected \(5, 4\)"):
        sizes_of({**host, "contact_touched": np.zeros((5, 3), np.int32)})
    with pytest.raises(ValueError, match=r"engine array x is int32 .* expected real"):
        sizes_of({**host, "x": np.zeros((5, 3), np.int32)})


def test_a_running_simulation_passes_the_index_checks():
    mats = materials(surface_energy=0.5)
    pk = sd.fill_region(sd.BoxRegion((-0.005, -0.005, 0.0), (0.005, 0.005, 0.01)),
                        sd.SizeDistribution(radii_m=(1e-3,), mass_fractions=(1.0,)), 2, count=20)
    plate = sd.TriangleMesh("w", vertices_m=[[-0.02, -0.02, 0], [0.02, -0.02, 0], [0, 0.03, 0]],
                            triangles=[[0, 1, 2]])
    sim = sd.Simulation(mats, positions_m=pk.positions_m, radii_m=pk.radii_m, material="p",
                        walls=[plate, sd.Cylinder("w", radius_m=0.008, height_m=0.02)],
                        settings=sd.SimulationSpec(time_step_s=1e-5))
    sim.run(steps=6000)
    assert sim.contacts()["is_wall"].any() and sim.contact_count() > sim.contacts()["is_wall"].sum()
    host = sim.state.to_host()
    check_indices(host, sizes_of(host))


def test_domain_and_grid_sizing():
    x = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    lo, hi = grid.domain(x, [sd.Disk("w", radius_m=0.05)], 1e-3)
    assert lo[0] == pytest.approx(-0.05 - 0.005 - 0.004) and hi[0] == pytest.approx(0.05 + 0.009)
    with pytest.raises(ValueError, match="domain_max_m must exceed domain_min_m"):
        grid.domain(x, [], 1e-3, (0, 0, 0), (1, 1, 0))
    cells = grid.grid(np.zeros(3), np.array([0.1, 0.05, 0.02]), 0.0101)
    assert cells.dims.tolist() == [9, 4, 1] and cells.cells == 36 and cells.cell_m >= 0.0101
    with pytest.raises(ValueError, match="needs .* grid cells; give a smaller domain_min_m"):
        grid.grid(np.zeros(3), np.full(3, 10.0), 1e-3)
    with pytest.raises(ValueError, match="particle 1 at .* lies outside the domain"):
        grid.check_inside(x, np.full(3, -0.005), np.full(3, 0.005))
    same = grid.capacities(1e-3, 1e-3, 2.5e-4, 0.0, 1, 0)
    mixed = grid.capacities(1e-3, 2e-3, 2.5e-4, 0.0, 1, 0)
    assert mixed["neighbours"] > same["neighbours"] and mixed["contacts"] > same["contacts"]
    assert grid.capacities(1e-3, 1e-3, 2.5e-4, 0.0, 1, 5)["contacts"] == same["contacts"] + 4


def test_host_view_reads_and_writes_the_arrays_own_memory():
    sim = sd.Simulation(materials(), positions_m=[[0, 0, 0.002], [0.003, 0, 0.002]], radii_m=[1e-3, 1e-3],
                        material="p", domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    sim.run(steps=10)
    for name in ("globals_i", "x", "contact_history"):
        view = sim.state.host_view(name)
        assert np.array_equal(np.asarray(view if isinstance(view, np.ndarray) else view.to_numpy()),
                              sim.state.read(name)), name
    globals_i = sim.state.host_view("globals_i")
    if isinstance(globals_i, np.ndarray):  # the CPU backend: the same memory, both ways
        step = int(globals_i[GI_STEP])
        sim.run(steps=3)
        assert int(globals_i[GI_STEP]) == step + 3 == int(sim.state.read("globals_i")[GI_STEP])
        globals_i[GI_LOST] = 7
        assert int(sim.state["globals_i"][GI_LOST]) == 7
        globals_i[GI_LOST] = 0
        x = sim.state.host_view("x")
        del sim
        import gc
        gc.collect()
        assert x.shape == (2, 3) and abs(x[0, 2] - 0.002) < 1e-3  # the view keeps the memory alive
