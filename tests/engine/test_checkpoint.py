"""Checkpoints: JSON header + npz arrays, every wall kind and the materials round-trip, restart
is bit-identical, and damaged, foreign, empty or future files are refused by name."""
import json
import os
import pickle
import zipfile

import numpy as np
import pytest
from physics_helpers import materials

import soil_dem as sd
from soil_dem import checkpoint
from soil_dem.state import ARRAYS
from soil_dem.stl import write_stl
from soil_dem.walls import wall_to_dict


def _mesh(tmp_path):
    h = 0.01
    verts = np.array([[0, 0, 0], [h, 0, 0], [h, h, 0], [0, h, 0], [-h, h, 0], [-h, 0, 0],
                      [-h, -h, 0], [0, -h, 0], [h, -h, 0]], float)
    verts[:, 2] = 0.1 * verts[:, 0] - 0.004
    write_stl(tmp_path / "plate.stl", verts, np.array([[0, k, k % 8 + 1] for k in range(1, 9)]))
    return sd.TriangleMesh.from_stl(tmp_path / "plate.stl", material="w", name="plate",
                                    velocity_m_s=(0.002, 0.0, 0.0), angular_velocity_rad_s=(0, 0, 0.3),
                                    rotation_centre_m=(0.0, 0.0, -0.004))


def _every_wall_kind(tmp_path):
    walls = sd.box("w", (-0.012, -0.012, -0.008), (0.012, 0.012, 0.03))
    walls += [sd.Disk("w", origin_m=(0, 0, 0.02), radius_m=0.011, inner_radius_m=0.002),
              sd.Cylinder("w", origin_m=(0, 0, -0.006), radius_m=0.0115, height_m=0.03,
                          angular_velocity_rad_s=(0, 0, 1.0)),
              sd.ConeFrustum("w", origin_m=(0, 0, 0.021), bottom_radius_m=0.003, top_radius_m=0.01,
                             height_m=0.005),
              sd.Plane("w", point_m=(0, 0, 0.018), normal=(0, 0, -1), name="platen",
                       servo=sd.Servo(axis=(0, 0, 1), target_force_n=0.05, gain_m_s_per_n=0.5,
                                      max_speed_m_s=0.05)),
              _mesh(tmp_path)]
    return walls


def _sim(tmp_path, n=60):
    mats = materials(restitution=0.4, friction=0.5, rolling=0.1, surface_energy=0.5)
    pk = sd.fill_region(sd.BoxRegion((-0.008, -0.008, 0.0), (0.008, 0.008, 0.015)), sd.SizeDistribution(
        radii_m=(1e-3, 1.3e-3), mass_fractions=(0.5, 0.5)), 3, count=n)
    return sd.Simulation(mats, positions_m=pk.positions_m, radii_m=pk.radii_m, material="p",
                         walls=_every_wall_kind(tmp_path),
                         settings=sd.SimulationSpec(time_step_s=1e-5, rolling_model="epsd"))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A checkpoint taken mid-run, and the reference state 300 steps later."""
    tmp_path = tmp_path_factory.mktemp("ckpt")
    sim = _sim(tmp_path)
    sim.run(steps=500)
    sim.form_bonds(bond_radius_m=5e-4, normal_stiffness_n_m3=1e8, shear_stiffness_n_m3=1e8,
                   critical_normal_stress_pa=1e5, critical_shear_stress_pa=1e5, contact_radius_m=2e-3)
    sim.run(steps=100)
    path = tmp_path / "state.ckpt"
    sim.checkpoint(path)
    walls = [wall_to_dict(w) for w in sim.walls]
    sim.run(steps=300)
    return path, sim, walls


def test_restart_round_trips_walls_materials_settings_and_continues_bit_identically(saved):
    path, reference, walls = saved
    again = sd.Simulation.restart(path)
    assert [wall_to_dict(w) for w in again.walls] == walls
    assert type(again.walls[-1]) is sd.TriangleMesh and again.walls[-2].servo is not None
    assert again.materials == reference.materials
    assert list(again.materials.materials) == list(reference.materials.materials)
    assert again.settings == reference.settings
    assert again.step_count == 600 and again.bond_counts()["intact"] > 0
    again.run(steps=300)
    for observe in ("positions", "velocities", "angular_velocities", "wall_state", "wall_forces"):
        np.testing.assert_array_equal(getattr(again, observe)(), getattr(reference, observe)())
    np.testing.assert_array_equal(again.bonds()["normal_force_n"], reference.bonds()["normal_force_n"])
    assert again.capacity == reference.capacity and again.parallel == reference.parallel
    np.testing.assert_array_equal(again.domain_m[0], reference.domain_m[0])


def test_file_is_a_plain_npz_with_a_json_header(saved):
    path = saved[0]
    with np.load(path, allow_pickle=False) as npz:
        assert npz.files[0] == checkpoint.HEADER
        header = json.loads(npz[checkpoint.HEADER].tobytes())
        assert set(npz.files) == {checkpoint.HEADER} | {spec.name for spec in ARRAYS}
    assert header["format"] == "soil_dem checkpoint" and header["format_version"] == 3
    assert header["step_count"] == 600 and header["time_s"] == pytest.approx(600 * 1e-5)
    assert header["walls"][-1]["type"] == "TriangleMesh" and len(header["walls"][-1]["vertices_m"]) == 9
    assert header["walls"][-2]["servo"]["target_force_n"] == 0.05
    assert [m["name"] for m in header["materials"]["materials"]] == ["p", "w"]
    assert header["settings"]["rolling_model"] == "epsd"
    assert header["arrays"]["x"] == {"holds": "positions of the particle centres (m)", "dtype": "float64",
                                     "shape": [60, 3]}
    assert oct(os.stat(path).st_mode & 0o777) == "0o644"


def _refused(path, message):
    with pytest.raises(ValueError, match=message) as info:
        sd.Simulation.restart(path)
    assert str(path) in str(info.value)
    return str(info.value)


def test_empty_text_and_foreign_files_are_not_checkpoints(tmp_path):
    (tmp_path / "empty.ckpt").write_bytes(b"")
    _refused(tmp_path / "empty.ckpt", "not a soil_dem checkpoint .the file is empty")
    (tmp_path / "notes.txt").write_text("x,y,z\n1,2,3\n")
    _refused(tmp_path / "notes.txt", "not a soil_dem checkpoint")
    np.savez(tmp_path / "other.npz", x=np.zeros(3), y=np.arange(4))
    _refused(tmp_path / "other.npz", "not a soil_dem checkpoint .a zip/npz file without a soil_dem header")
    np.save(tmp_path / "array.npy", np.zeros(3))
    _refused(tmp_path / "array.npy", "not a soil_dem checkpoint")
    foreign = {"format": "something else", "format_version": 1}
    np.savez(tmp_path / "foreign.npz", soil_dem_checkpoint=np.frombuffer(json.dumps(foreign).encode(), np.uint8))
    _refused(tmp_path / "foreign.npz", "not a soil_dem checkpoint")
    with pytest.raises(FileNotFoundError):
        sd.Simulation.restart(tmp_path / "missing.ckpt")


class _RunsCode:
    def __reduce__(self):
        return (os.system, (f"touch {_RunsCode.marker}",))


def test_pickles_are_never_unpickled(tmp_path):
    _RunsCode.marker = tmp_path / "code_ran"
    path = tmp_path / "evil.ckpt"
    path.write_bytes(pickle.dumps({"version": 1, "arrays": _RunsCode()}))
    message = _refused(path, "not a soil_dem checkpoint")
    assert "pickle" in message
    assert not _RunsCode.marker.exists()


@pytest.mark.parametrize("keep", [0.5, 0.99, 40 / 1e9])
def test_truncated_checkpoint_is_refused(saved, tmp_path, keep):
    data = saved[0].read_bytes()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(data[:max(20, int(len(data) * keep))])
    _refused(cut, "truncated or damaged soil_dem checkpoint")


def test_damaged_member_is_refused(saved, tmp_path):
    data = bytearray(saved[0].read_bytes())
    with zipfile.ZipFile(saved[0]) as archive:
        start = archive.getinfo("x.npy").header_offset  # its local header: name and extra lengths
    name_length, extra_length = (int.from_bytes(data[start + k:start + k + 2], "little") for k in (26, 28))
    data[start + 30 + name_length + extra_length + 200] ^= 0xFF  # inside x's data
    bad = tmp_path / "flipped.ckpt"
    bad.write_bytes(bytes(data))
    _refused(bad, r"truncated or damaged soil_dem checkpoint \(Bad CRC-32 for file .x.npy.\)")


def _rewritten(path, tmp_path, edit_header=None, edit_arrays=None):
    with np.load(path, allow_pickle=False) as npz:
        header = json.loads(npz[checkpoint.HEADER].tobytes())
        arrays = {name: npz[name] for name in npz.files if name != checkpoint.HEADER}
    if edit_header:
        edit_header(header)
    if edit_arrays:
        edit_arrays(arrays)
    out = tmp_path / "edited.ckpt"
    with open(out, "wb") as handle:  # (a path without .npz would get one appended)
        np.savez(handle, soil_dem_checkpoint=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    return out


@pytest.fixture(scope="module")
def touching(tmp_path_factory):
    """A checkpoint taken once the grains sit on the walls and each other (contact histories
    to carry over), and the reference state 300 steps later."""
    tmp_path = tmp_path_factory.mktemp("touching")
    sim = _sim(tmp_path)
    sim.run(steps=8000)
    assert sim.contact_count() > 30
    path = tmp_path / "state.ckpt"
    sim.checkpoint(path)
    sim.run(steps=300)
    return path, sim


@pytest.mark.parametrize("version", [1, 2])
def test_older_checkpoints_restart_bit_identically(touching, tmp_path, version):
    """Files of format version 2 (contact history particle-major: particles x slots) and 1 (also
    the former array names: ``gf``, ``hid``, ...)."""
    old_name = {new: old for old, new in checkpoint.VERSION_1_NAMES.items()} if version == 1 else {}

    def older(arrays):
        arrays["contact_history"] = np.ascontiguousarray(np.swapaxes(arrays["contact_history"], 0, 1))
        arrays.update({old_name.get(k, k): arrays.pop(k) for k in list(arrays)})

    path = _rewritten(touching[0], tmp_path, edit_header=lambda h: h.update(format_version=version),
                      edit_arrays=older)
    history = "hvec" if version == 1 else "contact_history"
    with np.load(path, allow_pickle=False) as npz:
        n_particles = len(npz["pint" if version == 1 else "particle_tags"])
        assert npz[history].shape[0] == n_particles != npz[history].shape[1]
        assert np.count_nonzero(np.abs(npz[history][:, :, 0]).sum(axis=-1)) > 20  # springs carried over
        if version == 1:
            assert {"gf", "gi", "hid", "wf", "pint"} <= set(npz.files) and "globals_f" not in npz.files
    reference = touching[1]
    again = sd.Simulation.restart(path)
    assert again.step_count == 8000
    again.run(steps=300)
    for observe in ("positions", "velocities", "angular_velocities", "wall_forces"):
        np.testing.assert_array_equal(getattr(again, observe)(), getattr(reference, observe)())
    assert set(checkpoint.VERSION_1_NAMES.values()) <= {spec.name for spec in ARRAYS}


def test_future_version_is_refused(saved, tmp_path):
    path = _rewritten(saved[0], tmp_path, edit_header=lambda h: h.update(format_version=7))
    _refused(path, "version 7 not supported")


def test_inconsistent_contents_are_refused(saved, tmp_path):
    path = _rewritten(saved[0], tmp_path, edit_arrays=lambda a: a.pop("contact_history"))
    _refused(path, "damaged soil_dem checkpoint: engine arrays: missing contact_history")
    path = _rewritten(saved[0], tmp_path, edit_arrays=lambda a: a.update(contact_touched=a["contact_touched"][:, :3]))
    _refused(path, "damaged soil_dem checkpoint: engine array contact_touched has shape")
    path = _rewritten(saved[0], tmp_path, edit_header=lambda h: h["settings"].update(time_step_s=-1.0))
    _refused(path, "damaged soil_dem checkpoint: settings.time_step_s = -1.0 must be > 0")
    path = _rewritten(saved[0], tmp_path, edit_header=lambda h: h["scalars"].pop("capacity"))
    _refused(path, "damaged soil_dem checkpoint: 'capacity'")
    path = _rewritten(saved[0], tmp_path, edit_header=lambda h: h["walls"][0].update(type="Sphere"))
    _refused(path, r"damaged soil_dem checkpoint: walls\[0\].type = 'Sphere': allowed Plane")


def test_checkpoint_is_atomic_and_synced(saved, tmp_path, monkeypatch):
    path, sim, _ = saved
    target = tmp_path / "state.ckpt"
    target.write_bytes(path.read_bytes())
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))

    def broken_savez(stream, **members):
        stream.write(b"PK\x03\x04 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        sim.checkpoint(target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.ckpt"]  # no temporary left
    assert sd.Simulation.restart(target).step_count == 600  # the old checkpoint is intact
    monkeypatch.undo()
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    sim.checkpoint(target)
    assert len(synced) >= 2  # the file and its folder
    assert sd.Simulation.restart(target).step_count == sim.step_count


def _set(name, index, value):
    def edit(arrays):
        arrays[name] = arrays[name].copy()
        arrays[name][index] = value
    return edit


@pytest.mark.parametrize("name, index, value, message", [
    ("neighbours", (0, 0), 10_000, r"neighbours holds indices outside \[0, "),
    ("contact_partners", (0, 0), 1, r"contact_partners holds indices outside"),  # with a stale partner
    ("bond_partners", (0, 1), 60, r"bond_partners holds indices outside \[0, 60\)"),
    ("particle_tags", (5, 0), 2, r"particle_tags holds indices outside \[0, 2\)"),
    ("cell_particles", 3, -1, r"cell_particles holds indices outside"),
    ("globals_i", 16, 3, "globals_i slot 16 = 3, the arrays need"),
])
def test_indices_out_of_range_are_refused(saved, tmp_path, name, index, value, message):
    """The kernels do not check bounds: a restart checks every count and index first."""
    def edit(arrays):
        _set(name, index, value)(arrays)
        if name == "contact_partners":  # a contact with a particle that does not exist
            arrays["contact_partners"][0, 1] = 60
    _refused(_rewritten(saved[0], tmp_path, edit_arrays=edit), "damaged soil_dem checkpoint: engine array " + message)
