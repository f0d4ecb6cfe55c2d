"""The pair-parameter table and the host-side JKR law (against the facts in NOTES and the kernels)."""
import math

import numpy as np
import pytest
from physics_helpers import materials

import soil_dem as sd
from soil_dem.contact import jkr
from soil_dem.contact.pair_table import COLUMNS, PairTable, column_index
from soil_dem.materials import damping_beta, effective_shear_modulus, effective_youngs_modulus

E_EFF, GAMMA, R_EFF = 1.26e7, 10.0, 0.75e-3  # paper-like soil pair, two 1.5 mm grains


def test_columns_are_named_once_and_indexed_in_order():
    names = [c.name for c in COLUMNS]
    assert len(set(names)) == len(names)
    assert [column_index(name) for name in names] == list(range(len(names)))
    with pytest.raises(ValueError, match="unknown pair column 'nope'"):
        column_index("nope")


def test_table_rows_follow_the_materials():
    mats = materials(restitution=0.4, friction=0.5, rolling=0.1, surface_energy=2.0)
    mats.add_material(sd.Material("lonely", 2000.0, 0.3, shear_modulus_pa=1e7))  # no interactions
    table = PairTable.from_materials(mats)
    p, w = mats.materials["p"], mats.materials["w"]
    row = table.row("w", "p")
    assert row == table.row("p", "w")
    assert row["youngs_modulus_pa"] == effective_youngs_modulus(p, w)
    assert row["shear_modulus_pa"] == effective_shear_modulus(p, w)
    assert row["damping_beta"] == damping_beta(0.4)
    assert (row["static_friction"], row["rolling_friction"], row["surface_energy_j_m2"]) == (0.5, 0.1, 2.0)
    assert row["jkr_break_overlap_m_per_cbrt_m"] == jkr.jkr_break_overlap(1.0, row["youngs_modulus_pa"], 2.0)
    lonely = table.materials.index("lonely")
    assert not table.defined[lonely].any() and not table.values[lonely].any()
    with pytest.raises(ValueError, match="no interaction defined for the material pair lonely-p"):
        table.row("lonely", "p")
    # the deepest release overlap over the pairs (the softest pair's), at the given radius
    softest = table.values[..., column_index("youngs_modulus_pa")][table.defined].min()
    assert table.contact_reach_m(1e-3) == -jkr.jkr_break_overlap(1e-3, softest, 2.0)
    assert PairTable.from_materials(materials()).contact_reach_m(1e-3) == 0.0  # no cohesion


def test_simulation_packs_the_table():
    mats = materials(surface_energy=1.0)
    sim = sd.Simulation(mats, positions_m=[[0, 0, 0.002]], radii_m=[1e-3], material="p",
                        walls=[sd.Plane("w")], domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
    np.testing.assert_array_equal(sim.pair_table.values, PairTable.from_materials(mats).values)


def test_host_jkr_law_reproduces_the_noted_facts():
    unit = jkr.jkr_length_scale(R_EFF, E_EFF, GAMMA)
    scale = math.pi * GAMMA * R_EFF
    a = np.linspace(1e-3, 20, 200001) * unit
    force = jkr.jkr_force_of_contact_radius(a, R_EFF, E_EFF, GAMMA)
    overlap = jkr.jkr_overlap_of_contact_radius(a, R_EFF, E_EFF, GAMMA)
    assert -force.min() == pytest.approx(jkr.jkr_pull_off_force(R_EFF, GAMMA), rel=1e-6)
    assert jkr.jkr_pull_off_force(R_EFF, GAMMA) == pytest.approx(3 * scale)
    assert overlap[np.argmin(force)] / unit == pytest.approx(-1.2277, abs=1e-3)
    assert overlap.min() / unit == pytest.approx(-2.5538, abs=1e-3)  # end of the stable branch
    d_c = jkr.jkr_break_overlap(R_EFF, E_EFF, GAMMA)
    assert d_c / unit == pytest.approx(-2.5449, abs=1e-4)
    assert jkr.jkr_force_of_overlap(d_c, R_EFF, E_EFF, GAMMA) / scale == pytest.approx(-1.832, abs=1e-3)
    assert jkr.jkr_force_of_overlap(0.0, R_EFF, E_EFF, GAMMA) / scale == pytest.approx(-8 / 3, rel=1e-6)
    a_c = jkr.jkr_cutoff_radius(R_EFF, E_EFF, GAMMA)
    assert jkr.jkr_force_of_contact_radius(a_c, R_EFF, E_EFF, GAMMA) / scale == pytest.approx(-1.5, rel=1e-6)
    with pytest.raises(ValueError, match="overlap_m .* below the end of the JKR branch"):
        jkr.jkr_force_of_overlap(-2.6 * unit, R_EFF, E_EFF, GAMMA)
    with pytest.raises(ValueError, match="force_n .* below the JKR pull-off"):
        jkr.jkr_overlap_of_force(-3.1 * scale, R_EFF, E_EFF, GAMMA)


@pytest.mark.parametrize("gamma", [0.0, GAMMA])
def test_overlap_of_force_inverts_force_of_overlap(gamma):
    unit = jkr.jkr_length_scale(R_EFF, E_EFF, max(gamma, 1.0))
    for d in np.array([-1.0, 0.0, 0.5, 3.0, 40.0]) * unit:
        if gamma == 0 and d <= 0:
            assert jkr.jkr_force_of_overlap(d, R_EFF, E_EFF, gamma) == 0.0
            continue
        force = jkr.jkr_force_of_overlap(d, R_EFF, E_EFF, gamma)
        assert jkr.jkr_overlap_of_force(force, R_EFF, E_EFF, gamma) == pytest.approx(d, rel=1e-9, abs=1e-9 * unit)
    if gamma == 0:
        d = 1e-6
        assert jkr.jkr_force_of_overlap(d, R_EFF, E_EFF, 0.0) == pytest.approx(4 / 3 * E_EFF * math.sqrt(R_EFF) * d**1.5)


def test_kernel_force_equals_host_law():
    """Two grains pressed together at rest: the kernels' normal force is the host law's."""
    radius, gamma = 1.5e-3, 5.0
    mats = materials(shear_modulus_pa=5.74e6, density=1622.5, surface_energy=gamma)
    e_eff = PairTable.from_materials(mats).row("p", "p")["youngs_modulus_pa"]
    r_eff = radius / 2
    for d in (2e-7, 3e-6, 2e-5):
        sim = sd.Simulation(mats, positions_m=[[-radius + d / 2, 0, 0], [radius - d / 2, 0, 0]],
                            radii_m=[radius, radius], material="p",
                            settings=sd.SimulationSpec(time_step_s=1e-12, gravity_m_s2=(0, 0, 0)),
                            domain_min_m=(-0.01,) * 3, domain_max_m=(0.01,) * 3)
        sim.step(1)
        assert sim.forces()[1, 0] == pytest.approx(jkr.jkr_force_of_overlap(d, r_eff, e_eff, gamma), rel=1e-8)
