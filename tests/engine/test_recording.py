import numpy as np
import pytest

from soil_dem.recording import (
    PALETTE,
    RerunRecorder,
    read_component,
    read_recording,
    recording_times,
    size_colors,
)

N = 7


def _write(path, rng=None):
    rng = rng or np.random.default_rng(1)
    radii = np.where(np.arange(N) % 2 == 0, 0.002, 0.003)
    frames = []
    with RerunRecorder(path) as rec:
        v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
        rec.log_mesh("world/floor", v, [[0, 1, 2], [0, 2, 3]], color=(90, 90, 90))
        rec.log_lines("world/box", [np.zeros((2, 3)), np.ones((3, 3))], color=(255, 0, 0))
        x = rng.random((N, 3))
        for k in range(3):
            t = 0.1 * k
            x += 0.01  # the same array mutated in place: recorder must copy
            frames.append(x.copy())
            rec.log_particles(t, x, radii)
            rec.log_scalar("stats/kinetic_energy", t, float(k) ** 2)
        rec.log_lines("world/tool_path", [x[:3]], t_s=0.2)
        assert not path.exists()  # atomic: nothing under the final name yet
    return frames


def test_write_and_read_back(tmp_path):
    path = tmp_path / "run.rrd"
    frames = _write(path)
    assert path.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"]  # temp moved
    assert path.stat().st_mode & 0o044 == 0o044  # readable by others, not mkstemp's 0600

    summary = read_recording(path)
    assert set(summary) == {
        "world/floor", "world/box", "world/particles",
        "stats/kinetic_energy", "world/tool_path",
    }
    assert summary["world/particles"] == 3
    assert summary["/world/particles"] == 3 and "/stats/kinetic_energy" in summary
    assert summary["stats/kinetic_energy"] == 3
    assert summary["world/floor"] == 1 and summary["world/box"] == 1

    np.testing.assert_allclose(recording_times(path, "world/particles"), [0.0, 0.1, 0.2])
    assert recording_times(path, "world/floor").size == 0

    t, pos = read_component(path, "world/particles", "Points3D:positions")
    np.testing.assert_allclose(t, [0.0, 0.1, 0.2])
    assert [p.shape for p in pos] == [(N, 3)] * 3
    for got, want in zip(pos, frames):
        np.testing.assert_allclose(got, want.astype(np.float32))

    # radii/colours logged once (carried forward), per point
    t, radii = read_component(path, "world/particles", "radii")
    assert len(radii) == 1 and radii[0].shape == (N,)
    np.testing.assert_allclose(radii[0][:2], [0.002, 0.003])

    t, ke = read_component(path, "stats/kinetic_energy", "scalars")
    np.testing.assert_allclose(np.concatenate(ke), [0.0, 1.0, 4.0])

    _, tris = read_component(path, "world/floor", "triangle_indices")
    assert tris[0].shape == (2, 3)
    _, strips = read_component(path, "world/box", "strips")
    assert len(strips[0]) == 2


def test_batches_via_rrd_reader(tmp_path):
    import rerun as rr

    path = tmp_path / "run.rrd"
    _write(path)
    store = rr.chunk.RrdReader(path).stream().collect()
    assert len(store) > 0
    rows = 0
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == "/world/particles":
            b = chunk.to_record_batch()
            assert "sim_time" in b.schema.names
            rows += sum(len(v) == N for v in b.column("Points3D:positions").to_pylist())
    assert rows == 3


def test_radii_relogged_when_changed(tmp_path):
    path = tmp_path / "r.rrd"
    with RerunRecorder(path) as rec:
        rec.log_particles(0.0, np.zeros((3, 3)), 0.01)
        rec.log_particles(0.1, np.ones((3, 3)), 0.01)
        rec.log_particles(0.2, np.ones((4, 3)), [0.01, 0.01, 0.02, 0.02])
    _, radii = read_component(path, "world/particles", "radii")
    assert [r.shape for r in radii] == [(1,), (4,)]
    t, pos = read_component(path, "world/particles", "positions")
    assert [p.shape[0] for p in pos] == [3, 3, 4]


def test_error_in_block_keeps_partial(tmp_path):
    path = tmp_path / "boom.rrd"
    with pytest.raises(ZeroDivisionError):
        with RerunRecorder(path) as rec:
            rec.log_particles(0.0, np.zeros((2, 3)), 0.01)
            1 / 0
    assert not path.exists()
    partial = tmp_path / "boom.partial.rrd"
    assert partial.exists() and read_recording(partial)["world/particles"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["boom.partial.rrd"]


def test_close_idempotent_and_closed_refuses(tmp_path):
    path = tmp_path / "sub" / "c.rrd"
    rec = RerunRecorder(path, time_name="t")
    rec.log_scalar("s", 0.5, 1.0)
    assert rec.close() == str(path)
    rec.close()
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_scalar("s", 1.0, 1.0)
    np.testing.assert_allclose(recording_times(path, "s", timeline="t"), [0.5])


def test_size_colors():
    r = np.array([0.003, 0.001, 0.002, 0.001, 0.003])
    c = size_colors(r)
    assert c.dtype == np.uint8 and c.shape == (5, 3)
    np.testing.assert_array_equal(c[1], PALETTE[0])  # smallest first
    np.testing.assert_array_equal(c[2], PALETTE[1])
    np.testing.assert_array_equal(c[0], c[4])
    np.testing.assert_array_equal(c[1], c[3])
    assert len({tuple(x) for x in c}) == 3
    np.testing.assert_array_equal(size_colors(r), c)  # deterministic
    # fixed classes: same colour for a radius whatever else is present
    cls = [0.001, 0.002, 0.003]
    np.testing.assert_array_equal(size_colors([0.003], classes=cls)[0], PALETTE[2])
    many = size_colors(np.arange(1, 31) * 1e-3)
    assert len({tuple(x) for x in many}) == 30
