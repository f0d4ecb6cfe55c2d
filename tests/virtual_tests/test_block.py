"""The compacted-layer block: a bonded lattice against the column formulas, a bonded random
pack in tension and in compression, the paper's bonds, bad input."""
import json
import math

import numpy as np
import pytest

from soil_dem.experiments import block
from soil_dem.experiments.cli import main
from soil_dem.recording import BOND_COLORS, read_component, read_recording, recording_times

R = 1e-3
RB = 2e-3  # the paper's bonded-disk radius
SPACING = 2.04 * R  # lattice grains do not touch: only the bonds act
KN = 3.5e7
SIGMA_C, TAU_C = 3.1e3, 2.1e3  # 1e-4 x the paper's, so that bonds break after ~0.09 mm
WEAK = [f"bonds.critical_normal_stress_pa={SIGMA_C}", f"bonds.critical_shear_stress_pa={TAU_C}"]
LATTICE = WEAK + [
    "simulation.gravity_m_s2=[0, 0, 0]", "soil-soil.surface_energy_j_m2=0",
    "specimen.diameter_m=0.012", "specimen.height_m=0.02", "loading.grip_thickness_m=0.0015",
    "loading.strain_rate_per_s=0.1", "loading.bin_strain=0.0001",
]
# a random pack of ~350 grains, 12 mm x 24 mm
SMALL = ["specimen.diameter_m=0.012", "specimen.height_m=0.024", "loading.frame_interval_s=0.01"]


def _lattice(diameter_m: float, layers: int):
    """Simple-cubic columns inside the specimen circle; returns (positions, columns)."""
    reach = diameter_m / 2 - R
    m = int(reach // SPACING)
    grid = SPACING * np.arange(-m, m + 1)
    xy = [(a, b) for a in grid for b in grid if a * a + b * b <= reach * reach]
    pos = np.array([(a, b, 1.001 * R + k * SPACING) for k in range(layers) for a, b in xy])
    return pos, len(xy)


def _load_lattice(mode: str, max_strain: float, layers: int = 10):
    config = block.default_config(overrides=LATTICE + [f"loading.mode={mode}", "loading.ends=glued",
                                                       f"loading.max_strain={max_strain}"])
    test, mats = block.parse(config)
    pos, columns = _lattice(test.specimen.diameter_m, layers)
    sim, info = block.bonded_simulation(test, mats, pos, np.full(len(pos), R))
    loaded = block.load(sim, test)
    return test, sim, info, loaded, block.reduce_curve(loaded["samples"], test), columns


def _column_modulus(test, columns: int) -> float:
    """Columns of bonds (kn A each, spacing s) in series between rigid grips, strain over the
    gauge length between the grips: stress / strain = N kn A s / A0."""
    return columns * KN * math.pi * RB**2 * SPACING / test.specimen.area_m2


@pytest.mark.slow
def test_bonded_lattice_in_tension_matches_the_column_formulas():
    """Young's modulus = N kn A s / A0; every column breaks at once when its bonds reach the
    critical normal stress: strength = N sigma_c A / A0, in tension, at strain sigma_c / (kn s)."""
    test, sim, info, loaded, curve, columns = _load_lattice("tension", 0.08)
    assert info["bonds_formed"] > 0 and loaded["grips"] == (columns, columns)
    assert loaded["strain_length_m"] == pytest.approx(9 * SPACING, rel=1e-6)  # the gauge length
    assert curve["modulus_pa"] == pytest.approx(_column_modulus(test, columns), rel=0.03)
    strength = columns * SIGMA_C * math.pi * RB**2 / test.specimen.area_m2
    assert curve["status"] == "failed"
    assert curve["strength_kpa"] * 1e3 == pytest.approx(strength, rel=0.03)
    counts = sim.bond_counts()
    assert counts["broken_normal"] >= columns  # each column broke somewhere, in tension
    assert counts["broken_shear"] == 0
    # strain at failure: every bond stretched by sigma_c / kn over its length s
    assert curve["strain_at_peak"] == pytest.approx(SIGMA_C / KN / SPACING, rel=0.05)


def test_bonded_lattice_in_compression_has_the_same_modulus():
    test, sim, _, loaded, curve, columns = _load_lattice("compression", 0.01)
    assert curve["modulus_pa"] == pytest.approx(_column_modulus(test, columns), rel=0.03)
    assert curve["status"] == "strain_limit"  # bonds do not break in pure compression
    assert sum(sim.bond_counts().values()) == sim.bond_counts()["intact"]


@pytest.fixture(scope="module")
def tension(tmp_path_factory):
    out = tmp_path_factory.mktemp("block")
    config = block.default_config(overrides=SMALL + WEAK + ["loading.mode=tension"])
    return out, block.run_block(config, out_dir=out, record=out / "block.rrd", progress=False)


@pytest.mark.slow
def test_random_bonded_pack_fails_in_tension_across_the_load(tension):
    out, result = tension
    assert result["status"] == "failed" and result["strength_kpa"] > 0
    assert result["end_force_mismatch_at_peak"] < 0.05  # quasi-static
    crack = result["crack"]
    assert crack["broken"] > 10 and crack["broken_tension"] > 0
    # bonds along the load carry the tension: the broken ones are better aligned than average
    assert crack["mean_bond_axis_to_load_deg_broken"] < crack["mean_bond_axis_to_load_deg_all"] - 10
    # one crack across the specimen, closer to horizontal than vertical
    assert crack["crack_plane"]["dip_deg"] < 45
    assert crack["crack_plane"]["thickness_m"] < 0.2 * result["specimen"]["height_m"]
    # the stress fell after the peak; the curve rows agree with the result
    rows = list(csv_rows(out / "curve.csv"))
    assert max(float(r["stress_kpa"]) for r in rows) == pytest.approx(result["strength_kpa"])
    assert float(rows[-1]["stress_kpa"]) < 0.5 * result["strength_kpa"]


def csv_rows(path):
    import csv
    with open(path) as fh:
        yield from csv.DictReader(fh)


@pytest.mark.slow
def test_block_outputs_and_recording_coloured_by_broken_bonds(tension):
    out, result = tension
    saved = json.loads((out / "result.json").read_text())
    assert saved["strength_kpa"] == pytest.approx(result["strength_kpa"])
    cracks = list(csv_rows(out / "broken_bonds.csv"))
    assert len(cracks) == result["crack"]["broken"]
    assert {c["mode"] for c in cracks} <= {"tension", "shear"}
    assert all(0 <= float(c["strain_at_break"]) <= result["max_strain"] + 1e-9 for c in cracks)
    assert (out / "block.png").stat().st_size > 10_000
    summary = read_recording(out / "block.rrd")
    for entity in ("world/particles", "world/bonds/broken_normal",
                   "series/stress_kpa", "series/bonds_broken_tension", "series/bonds_broken_shear"):
        assert entity in summary, entity
    assert "world/walls/platen" not in summary  # glued grips: the parked platen is not drawn
    # the base is drawn while the specimen relaxes on it, then cleared when the grips take over
    assert len(recording_times(out / "block.rrd", "world/walls/base")) == 2
    colors = read_component(out / "block.rrd", "world/particles", "colors")
    last = np.asarray(colors[-1]).reshape(-1)
    packed = [int.from_bytes(bytes(c), "big") for c in
              (list(BOND_COLORS["normal"]) + [255], list(BOND_COLORS["intact"]) + [255])]
    assert packed[0] in set(last.tolist())  # grains with a broken bond are red at the end
    assert packed[1] in set(last.tolist())


@pytest.mark.slow
def test_paper_bonds_never_break_in_compression():
    """kn = 3.5e7 N/m^3 and sigma_c = 3.1e7 Pa: a bond breaks only after 0.89 m of stretch, so
    a block compressed by 3 % keeps every bond."""
    config = block.default_config(overrides=SMALL + ["loading.max_strain=0.03"])
    result = block.run_block(config, progress=False)
    assert result["bonds"]["formed"] > 3 * result["specimen"]["grains"] / 2
    assert result["bonds"]["broken"] == 0
    assert result["status"] == "strain_limit"
    # no failure: the stress still rises at 3 %, the strength is the largest stress (ASTM D2166)
    assert result["strength_kpa"] > 0 and result["max_strain"] >= 0.03 - 1e-3
    assert result["strain_at_peak"] > 0.9 * result["max_strain"]
    assert any("no bond broke" in w for w in result["warnings"])


@pytest.mark.parametrize("extra, pattern", [
    (["loading.mode=bending"], r"loading\.mode = 'bending': allowed compression, tension"),
    (["loading.mode=tension", "loading.ends=platens"], "tension needs glued ends"),
    (["bonds.critical_shear_stress_pa=0"], r"bonds\.critical_shear_stress_pa = 0 must be > 0"),
    (["bonds.contact_radius_factor=0.5"], r"bonds\.contact_radius_factor = 0\.5 must be in \[1, 3\]"),
    (["bonds.bond_radius"], "KEY=VALUE"),
    (["specimen.diameter_m=0.004"], "specimen.diameter_m"),
    (["loading.mode=tension", "loading.grip_thickness_m=0.015"], "grip_thickness_m"),
    (["loading.sample_interval_steps=10"], "odd integer"),
    (["loading.stop_drop=0.1"], "stop_drop"),
    (["loading.platen_material=wood"], "loading.platen_material = 'wood'"),
])
def test_bad_block_input_refused_before_running(extra, pattern, tmp_path):
    with pytest.raises(ValueError, match=pattern):
        block.parse(block.default_config(overrides=extra))


def test_block_command_prints_config_and_refuses_bad_input(tmp_path, capsys):
    assert main(["block", "--out", str(tmp_path), "--mode", "tension", "--print-config"]) == 0
    config = json.loads(capsys.readouterr().out)
    assert config["loading"]["mode"] == "tension" and config["bonds"]["normal_stiffness_n_m3"] == 3.5e7
    assert main(["block", "--out", str(tmp_path), "--set", "bonds.normal_stiffness_n_m3=-1"]) == 2
    assert "bonds.normal_stiffness_n_m3" in capsys.readouterr().err


def test_settling_ignores_clamped_grains():
    """A grip moving at its prescribed speed is not 'motion' of the packing."""
    from physics_helpers import materials

    import soil_dem as sd
    from soil_dem.experiments.common import SettleMonitor
    sim = sd.Simulation(materials(), positions_m=[[0, 0, 0.001], [0.01, 0, 0.001]], radii_m=[1e-3, 1e-3],
                        material="p", walls=[sd.Disk("w", radius_m=0.05)],
                        settings=sd.SimulationSpec(time_step_s=1e-5))
    sim.set_fixed([1], velocity_m_s=(0.0, 0.0, 0.5))
    monitor = SettleMonitor(speed_m_s=0.01, hold_s=0.001)
    sim.run(steps=300, callback=monitor.update, every=50)
    assert monitor.moving == 0 and monitor.rms_speed_m_s < 0.01 and monitor.settled(sim)
