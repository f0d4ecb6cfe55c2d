import struct
import warnings

import numpy as np
import pytest

from soil_dem.stl import StlError, read_stl, weld_vertices, write_stl

# unit cube, 12 outward-facing triangles, coordinates exact in float32
CUBE_V = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
     [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=np.float64) * 0.25
CUBE_T = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7],
     [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
     [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int64)


def _facet_coords(v, t):
    return np.asarray(v)[np.asarray(t)]


def _ascii(facets, name="x"):
    lines = [f"solid {name}"]
    for tri in facets:
        lines += ["facet normal 0 0 0", " outer loop"]
        lines += [f"  vertex {p[0]!r} {p[1]!r} {p[2]!r}" for p in tri]
        lines += [" endloop", "endfacet"]
    lines.append(f"endsolid {name}")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip(tmp_path, binary):
    p = tmp_path / "cube.stl"
    write_stl(p, CUBE_V, CUBE_T, binary=binary, name="cube")
    v, t, info = read_stl(p, return_info=True)
    assert info.format == ("binary" if binary else "ascii")
    assert "cube" in info.name
    assert v.dtype == np.float64 and t.dtype == np.int64
    assert v.shape == (8, 3) and t.shape == (12, 3)
    assert info.n_facets == 12 and info.n_degenerate == 0
    # same facets with the same winding (index numbering may differ)
    np.testing.assert_array_equal(_facet_coords(v, t), _facet_coords(CUBE_V, CUBE_T))
    # closed manifold: every edge shared by exactly two triangles
    edges = np.sort(t[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()


def test_ascii_round_trip_exact_float64(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.random((5, 3))
    t = np.array([[0, 1, 2], [2, 3, 4]])
    p = tmp_path / "r.stl"
    write_stl(p, v, t, binary=False)
    v2, t2 = read_stl(p)
    np.testing.assert_array_equal(v2[t2], v[t])


def test_binary_is_float32_and_sized(tmp_path):
    p = tmp_path / "c.stl"
    write_stl(p, CUBE_V, CUBE_T)
    data = p.read_bytes()
    assert len(data) == 84 + 50 * 12
    assert struct.unpack_from("<I", data, 80)[0] == 12
    assert not data.startswith(b"solid")


def test_scale_mm(tmp_path):
    p = tmp_path / "mm.stl"
    write_stl(p, CUBE_V * 1000.0, CUBE_T)  # 250 mm cube
    v, _ = read_stl(p, scale=1e-3)
    np.testing.assert_allclose(v.max(axis=0), [0.25, 0.25, 0.25])
    write_stl(p, CUBE_V, CUBE_T, scale=1e3)
    v, _ = read_stl(p)
    np.testing.assert_allclose(v.max(axis=0), [250.0] * 3)


def test_welding_square(tmp_path):
    # two facets written separately (6 vertex copies) -> 4 shared vertices
    sq = [[(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0)],
          [(0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 0.0)]]
    p = tmp_path / "sq.stl"
    p.write_text(_ascii(sq))
    v, t = read_stl(p)
    assert v.shape == (4, 3) and t.shape == (2, 3)
    shared = set(t[0]) & set(t[1])
    assert len(shared) == 2  # the diagonal edge shares vertex indices
    np.testing.assert_array_equal(v[t], np.array(sq))


def test_welding_tolerance():
    pts = np.array([[0, 0, 0], [1, 0, 0], [1 + 1e-13, 0, 0], [1 + 1e-6, 0, 0]])
    u, inv = weld_vertices(pts)
    assert len(u) == 3 and inv[1] == inv[2] != inv[3]
    u, inv = weld_vertices(pts, rel_tol=1e-3)
    assert len(u) == 2


def test_degenerate_dropped(tmp_path):
    facets = [
        [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0)],
        [(0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 0.0)],
        [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (1.0, 0.0, 0.0)],  # collinear
        [(0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (2.0, 2.0, 2.0)],  # repeated vertex
    ]
    p = tmp_path / "deg.stl"
    p.write_text(_ascii(facets))
    with pytest.warns(UserWarning, match="dropped 2 degenerate"):
        v, t, info = read_stl(p, return_info=True)
    assert t.shape == (2, 3) and info.n_degenerate == 2 and info.n_facets == 4
    assert v.shape == (4, 3)  # unused vertices (0.5,0,0), (2,2,2) removed
    assert t.max() == len(v) - 1


def test_no_warning_when_clean(tmp_path):
    p = tmp_path / "c.stl"
    write_stl(p, CUBE_V, CUBE_T)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_stl(p)


def test_binary_header_starting_with_solid(tmp_path):
    p = tmp_path / "sw.stl"
    write_stl(p, CUBE_V, CUBE_T)
    data = bytearray(p.read_bytes())
    data[:80] = b"solid exported by CAD".ljust(80, b" ")
    p.write_bytes(bytes(data))
    v, t, info = read_stl(p, return_info=True)
    assert info.format == "binary" and t.shape == (12, 3)


@pytest.mark.parametrize(
    "text, line",
    [
        ("solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 0\n  vertex 1 0\n", 5),
        ("solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 0\n  vertex 1 0 0\n"
         "  vertex 1 1 0\n  vertex 0 1 0\n endloop\nendfacet\nendsolid x\n", 7),
        ("solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 zz\n", 4),
        ("solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 0\n", 4),
        ("solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 nan\n  vertex 1 0 0\n"
         "  vertex 1 1 0\n endloop\nendfacet\nendsolid x\n", 4),
        ("solid x\nbogus\n", 2),
    ],
)
def test_malformed_ascii(tmp_path, text, line):
    p = tmp_path / "bad.stl"
    p.write_text(text)
    with pytest.raises(StlError, match=rf"line {line}\b"):
        read_stl(p)


def test_malformed_binary(tmp_path):
    p = tmp_path / "c.stl"
    write_stl(p, CUBE_V, CUBE_T)
    data = p.read_bytes()
    p.write_bytes(data[:-20])  # truncated
    with pytest.raises(StlError, match=r"byte offset 634"):  # 84 + 11*50
        read_stl(p)
    p.write_bytes(data + b"xx")
    with pytest.raises(StlError, match="trailing bytes"):
        read_stl(p)
    p.write_bytes(b"\x00" * 10)
    with pytest.raises(StlError, match="too short"):
        read_stl(p)
    bad = bytearray(data)
    bad[84 + 3 * 50 + 12:84 + 3 * 50 + 16] = struct.pack("<f", np.inf)
    p.write_bytes(bytes(bad))
    with pytest.raises(StlError, match=r"facet 3 .*byte offset 246"):
        read_stl(p)


def test_write_validates(tmp_path):
    with pytest.raises(ValueError, match="out of range"):
        write_stl(tmp_path / "x.stl", CUBE_V, CUBE_T + 1)
    with pytest.raises(ValueError, match="shape"):
        write_stl(tmp_path / "x.stl", CUBE_V[:, :2], CUBE_T)
    assert not list(tmp_path.iterdir())


def test_empty_mesh(tmp_path):
    p = tmp_path / "e.stl"
    write_stl(p, np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    v, t = read_stl(p)
    assert v.shape == (0, 3) and t.shape == (0, 3)
