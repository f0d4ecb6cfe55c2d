"""Wall geometry: analytic shapes and triangle meshes, with their prescribed motion.

Geometry is kept apart from contact physics: a wall only answers "closest point to x,
normal there, velocity there" (the Taichi functions at the bottom) and can draw itself as a
triangle mesh.  Disk, cylinder and cone frustum are one kind: the surface swept by a
segment of the (radial, axial) half-plane rotated about an axis, a double-sided thin shell.
Planes are one-sided half-spaces; a box is five or six inward planes.  Contacts with curved
walls use the particle radius as R* (wall curvature is neglected, as in EDEM).
"""

import math
from dataclasses import dataclass, field, fields

import numpy as np
import taichi as ti

PLANE, AXI, MESH = 0, 1, 2
MODE_PRESCRIBED, MODE_SERVO, MODE_DISABLED = 0, 1, 2

# layout of one row of the wall parameter array (float)
W_ORIGIN, W_AXIS, W_RHO0, W_Z0, W_RHO1, W_Z1 = 0, 3, 6, 7, 8, 9
W_VEL, W_OMEGA, W_CENTRE = 10, 13, 16
W_SERVO_TARGET, W_SERVO_GAIN, W_SERVO_VMAX, W_SERVO_AXIS = 19, 20, 21, 22
W_DISP = 25  # displacement bound since the last neighbour build (mesh walls)
W_WIDTH = 28
# integer row
WT_KIND, WT_MAT, WT_MODE = 0, 1, 2
WT_WIDTH = 4


def _unit(vec, name: str) -> np.ndarray:
    vec = np.asarray(vec, dtype=float)
    norm = np.linalg.norm(vec)
    if vec.shape != (3,) or not np.isfinite(norm) or norm == 0:
        raise ValueError(f"{name} must be a non-zero 3-vector, got {vec.tolist()}")
    return vec / norm


def _positive(value: float, name: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} = {value!r} must be > 0")
    return float(value)


@dataclass
class Servo:
    """Drive a wall along ``axis`` so that particles push on it with ``target_force_n``.

    Velocity along the axis = gain * (measured force along axis - target), clipped to
    +-max_speed: a platen pushed harder than the target retreats, otherwise it advances.
    """

    axis: tuple = (0.0, 0.0, 1.0)
    target_force_n: float = 0.0
    gain_m_s_per_n: float = 1e-4
    max_speed_m_s: float = 0.05


@dataclass
class Wall:
    material: str
    velocity_m_s: tuple = (0.0, 0.0, 0.0)
    angular_velocity_rad_s: tuple = (0.0, 0.0, 0.0)
    rotation_centre_m: tuple | None = None
    servo: Servo | None = None
    name: str = ""

    kind = PLANE

    def geometry_row(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def reference_point(self) -> np.ndarray:
        return np.zeros(3)

    def rows(self, material_index: int) -> tuple[np.ndarray, np.ndarray]:
        wall_params = np.zeros(W_WIDTH)
        wall_params[:W_VEL] = self.geometry_row()
        wall_params[W_VEL:W_VEL + 3] = self.velocity_m_s
        wall_params[W_OMEGA:W_OMEGA + 3] = self.angular_velocity_rad_s
        centre = self.reference_point() if self.rotation_centre_m is None else self.rotation_centre_m
        wall_params[W_CENTRE:W_CENTRE + 3] = centre
        wall_tags = np.zeros(WT_WIDTH, dtype=np.int32)
        wall_tags[WT_KIND], wall_tags[WT_MAT] = self.kind, material_index
        if self.servo is not None:
            wall_tags[WT_MODE] = MODE_SERVO
            wall_params[W_SERVO_TARGET] = self.servo.target_force_n
            wall_params[W_SERVO_GAIN] = self.servo.gain_m_s_per_n
            wall_params[W_SERVO_VMAX] = self.servo.max_speed_m_s
            wall_params[W_SERVO_AXIS:W_SERVO_AXIS + 3] = _unit(self.servo.axis, "servo.axis")
        return wall_params, wall_tags


@dataclass
class Plane(Wall):
    """Infinite plane; particles live on the side ``normal`` points to."""

    point_m: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 0.0, 1.0)
    draw_half_size_m: float = 0.1

    kind = PLANE

    def geometry_row(self):
        row = np.zeros(W_VEL)
        row[W_ORIGIN:W_ORIGIN + 3] = self.point_m
        row[W_AXIS:W_AXIS + 3] = _unit(self.normal, "plane.normal")
        return row

    def reference_point(self):
        return np.asarray(self.point_m, float)

    def draw_mesh(self, row=None):
        p = np.asarray(self.point_m, float) if row is None else row[0:3]
        n = _unit(self.normal, "normal") if row is None else row[3:6]
        u, v = _basis(n)
        h = self.draw_half_size_m
        verts = np.array([p + h * (su * u + sv * v) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        return verts, np.array([[0, 1, 2], [0, 2, 3]])


@dataclass
class _Axisymmetric(Wall):
    """Surface swept by the segment (rho0, z0)-(rho1, z1) about ``axis`` through ``origin_m``."""

    origin_m: tuple = (0.0, 0.0, 0.0)
    axis: tuple = (0.0, 0.0, 1.0)

    kind = AXI

    def meridian(self) -> tuple[float, float, float, float]:  # pragma: no cover
        raise NotImplementedError

    def geometry_row(self):
        row = np.zeros(W_VEL)
        row[W_ORIGIN:W_ORIGIN + 3] = self.origin_m
        row[W_AXIS:W_AXIS + 3] = _unit(self.axis, f"{type(self).__name__}.axis")
        row[W_RHO0:W_Z1 + 1] = self.meridian()
        return row

    def reference_point(self):
        return np.asarray(self.origin_m, float)

    def draw_mesh(self, row=None, segments: int = 48):
        row = self.geometry_row() if row is None else row
        o, a = row[0:3], row[3:6]
        rho0, z0, rho1, z1 = row[6:10]
        u, v = _basis(a)
        phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        ring = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
        verts = np.vstack([o + z0 * a + rho0 * ring, o + z1 * a + rho1 * ring])
        k = np.arange(segments)
        k1 = (k + 1) % segments
        tris = np.vstack([np.c_[k, k1, segments + k], np.c_[k1, segments + k1, segments + k]])
        return verts, tris


@dataclass
class Disk(_Axisymmetric):
    """Flat disk (a plate) of ``radius_m`` centred on ``origin_m``, normal ``axis``; with
    ``inner_radius_m`` > 0 a flat ring (e.g. the flange of a shear ring)."""

    radius_m: float = 0.05
    inner_radius_m: float = 0.0

    def meridian(self):
        outer = _positive(self.radius_m, "disk.radius_m")
        if not 0 <= self.inner_radius_m < outer:
            raise ValueError(f"disk.inner_radius_m = {self.inner_radius_m} must be >= 0 and below "
                             f"disk.radius_m = {outer}")
        return float(self.inner_radius_m), 0.0, outer, 0.0


@dataclass
class Cylinder(_Axisymmetric):
    """Lateral surface of a cylinder from ``origin_m`` up ``height_m`` along ``axis``."""

    radius_m: float = 0.05
    height_m: float = 0.1

    def meridian(self):
        r = _positive(self.radius_m, "cylinder.radius_m")
        return r, 0.0, r, _positive(self.height_m, "cylinder.height_m")


@dataclass
class ConeFrustum(_Axisymmetric):
    """Open cone frustum (a funnel): radius ``bottom_radius_m`` at ``origin_m``,
    ``top_radius_m`` at ``height_m`` along ``axis``."""

    bottom_radius_m: float = 0.01
    top_radius_m: float = 0.05
    height_m: float = 0.05

    def meridian(self):
        if self.bottom_radius_m < 0 or self.top_radius_m < 0:
            raise ValueError("cone frustum radii must be >= 0")
        if self.bottom_radius_m == self.top_radius_m == 0:
            raise ValueError("cone frustum needs a non-zero radius")
        return (float(self.bottom_radius_m), 0.0, float(self.top_radius_m),
                _positive(self.height_m, "cone.height_m"))


def box(material: str, min_corner_m, max_corner_m, open_top: bool = True, **motion) -> list[Plane]:
    """An axis-aligned box container as inward planes (five with an open top)."""
    lo, hi = np.asarray(min_corner_m, float), np.asarray(max_corner_m, float)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise ValueError(f"box corners must satisfy min < max, got {lo.tolist()} {hi.tolist()}")
    size = float(np.max(hi - lo))
    planes = []
    for axis in range(3):
        for sign, corner in ((1.0, lo), (-1.0, hi)):
            if open_top and axis == 2 and sign < 0:
                continue
            normal = np.zeros(3)
            normal[axis] = sign
            point = 0.5 * (lo + hi)
            point[axis] = corner[axis]
            planes.append(Plane(material=material, point_m=tuple(point), normal=tuple(normal),
                                draw_half_size_m=size / 2, **motion))
    return planes


@dataclass
class TriangleMesh(Wall):
    """A rigid triangle mesh (e.g. from STL).  Vertex indices identify shared edges and
    vertices, so a particle touching several triangles at one edge is counted once."""

    vertices_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))

    kind = MESH

    def __post_init__(self):
        self.vertices_m = np.asarray(self.vertices_m, float).reshape(-1, 3)
        self.triangles = np.asarray(self.triangles, np.int64).reshape(-1, 3)
        if len(self.triangles) == 0:
            raise ValueError("triangle mesh has no triangles")
        if self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices_m):
            raise ValueError("triangle mesh indices out of range")

    @classmethod
    def from_stl(cls, path, material: str, scale: float = 1.0, **kw) -> "TriangleMesh":
        from .stl import read_stl
        vertices, triangles = read_stl(path, scale=scale)
        return cls(material=material, vertices_m=vertices, triangles=triangles, **kw)

    def geometry_row(self):
        row = np.zeros(W_VEL)
        row[W_RHO0] = np.linalg.norm(self.vertices_m - self.reference_point(), axis=1).max()
        return row

    def reference_point(self):
        return self.vertices_m.mean(axis=0)

    def draw_mesh(self, row=None):
        return self.vertices_m, self.triangles


def pack_walls(walls: list[Wall], material_index) -> dict[str, np.ndarray]:
    """The walls' rows of the engine state: ``wall_params`` / ``wall_tags`` (one row per wall, at least one)
    and the mesh triangles ``triangle_corners`` (corners) / ``triangle_ids`` (wall, vertex ids; at least one row).
    ``material_index(name)`` gives a material's index."""
    rows = max(len(walls), 1)
    wall_params, wall_tags = np.zeros((rows, W_WIDTH)), np.zeros((rows, WT_WIDTH), np.int32)
    corners, ids = [], []
    vertex_base = 0
    for k, wall in enumerate(walls):
        wall_params[k], wall_tags[k] = wall.rows(material_index(wall.material))
        if wall.kind == MESH:
            corners.append(wall.vertices_m[wall.triangles])
            ids.append(np.column_stack([np.full(len(wall.triangles), k), wall.triangles + vertex_base]))
            vertex_base += len(wall.vertices_m)
    return {"wall_params": wall_params, "wall_tags": wall_tags,
            "triangle_corners": np.concatenate(corners) if corners else np.zeros((1, 3, 3)),
            "triangle_ids": np.concatenate(ids).astype(np.int32) if ids else np.zeros((1, 4), np.int32)}


def triangle_count(walls: list[Wall]) -> int:
    return sum(len(wall.triangles) for wall in walls if wall.kind == MESH)


WALL_TYPES = {cls.__name__: cls for cls in (Plane, Disk, Cylinder, ConeFrustum, TriangleMesh)}


def wall_to_dict(wall: Wall) -> dict:
    """Plain (JSON-able) form of a wall: its type and every field; :func:`wall_from_dict`
    rebuilds it."""
    if type(wall).__name__ not in WALL_TYPES:
        raise ValueError(f"cannot serialise a wall of type {type(wall).__name__}; "
                         f"known: {', '.join(WALL_TYPES)}")
    out = {"type": type(wall).__name__}
    for f in fields(wall):
        value = getattr(wall, f.name)
        out[f.name] = _plain({g.name: getattr(value, g.name) for g in fields(value)}
                             if isinstance(value, Servo) else value)
    return out


def wall_from_dict(data: dict, path: str = "wall") -> Wall:
    """The wall :func:`wall_to_dict` describes; errors name ``path`` and the key."""
    from .config import from_dict
    kind = data.get("type") if isinstance(data, dict) else None
    if kind not in WALL_TYPES:
        raise ValueError(f"{path}.type = {kind!r}: allowed {', '.join(WALL_TYPES)}")
    data = {key: value for key, value in data.items() if key != "type"}
    if isinstance(data.get("servo"), dict):
        data["servo"] = from_dict(Servo, data["servo"], f"{path}.servo")
    return from_dict(WALL_TYPES[kind], data, path)


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _basis(n):
    n = np.asarray(n, float)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


# ----------------------------------------------------------------------------- Taichi side

@ti.func
def _vec(arr: ti.template(), w, k):
    return ti.Vector([arr[w, k], arr[w, k + 1], arr[w, k + 2]])


@ti.func
def analytic_closest(wall_params: ti.template(), wall_tags: ti.template(), w, pos):
    """(distance, unit normal towards the particle, closest point) for plane / axisymmetric."""
    origin = _vec(wall_params, w, W_ORIGIN)
    axis = _vec(wall_params, w, W_AXIS)
    dist = 0.0
    normal = axis
    point = pos
    if wall_tags[w, WT_KIND] == PLANE:
        dist = (pos - origin).dot(axis)
        point = pos - dist * axis
    else:
        rel = pos - origin
        z = rel.dot(axis)
        radial = rel - z * axis
        rho = radial.norm()
        e_r = ti.Vector([0.0, 0.0, 0.0])
        if rho > 0.0:
            e_r = radial / rho
        else:  # on the axis: any perpendicular direction
            helper = ti.Vector([1.0, 0.0, 0.0])
            if ti.abs(axis[0]) > 0.9:
                helper = ti.Vector([0.0, 1.0, 0.0])
            e_r = axis.cross(helper).normalized()
        r0, z0, r1, z1 = wall_params[w, W_RHO0], wall_params[w, W_Z0], wall_params[w, W_RHO1], wall_params[w, W_Z1]
        seg_r, seg_z = r1 - r0, z1 - z0
        t = ((rho - r0) * seg_r + (z - z0) * seg_z) / (seg_r * seg_r + seg_z * seg_z)
        t = ti.math.clamp(t, 0.0, 1.0)
        q_r, q_z = r0 + t * seg_r, z0 + t * seg_z
        point = origin + q_z * axis + q_r * e_r
        diff = pos - point
        dist = diff.norm()
        if dist > 0.0:
            normal = diff / dist
        else:  # on the surface: take the segment's normal in the meridian plane
            normal = (seg_z * e_r - seg_r * axis).normalized()
    return dist, normal, point


@ti.func
def triangle_closest(a, b, c, p):
    """Closest point on triangle abc to p and its feature: 0 face, 1 edge ab, 2 edge bc,
    3 edge ca, 4 vertex a, 5 vertex b, 6 vertex c (Ericson, Real-Time Collision Detection)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab.dot(ap), ac.dot(ap)
    q = a
    feature = 4
    done = False
    if d1 <= 0.0 and d2 <= 0.0:
        q, feature, done = a, 4, True
    bp = p - b
    d3, d4 = ab.dot(bp), ac.dot(bp)
    if not done and d3 >= 0.0 and d4 <= d3:
        q, feature, done = b, 5, True
    vc = d1 * d4 - d3 * d2
    if not done and vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        q, feature, done = a + (d1 / (d1 - d3)) * ab, 1, True
    cp = p - c
    d5, d6 = ab.dot(cp), ac.dot(cp)
    if not done and d6 >= 0.0 and d5 <= d6:
        q, feature, done = c, 6, True
    vb = d5 * d2 - d1 * d6
    if not done and vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        q, feature, done = a + (d2 / (d2 - d6)) * ac, 3, True
    va = d3 * d6 - d5 * d4
    if not done and va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        q, feature, done = b + ((d4 - d3) / ((d4 - d3) + (d5 - d6))) * (c - b), 2, True
    if not done:
        denom = 1.0 / (va + vb + vc)
        q, feature = a + ab * (vb * denom) + ac * (vc * denom), 0
    return q, feature


@ti.func
def wall_velocity_at(wall_params: ti.template(), w, point):
    return _vec(wall_params, w, W_VEL) + _vec(wall_params, w, W_OMEGA).cross(point - _vec(wall_params, w, W_CENTRE))


@ti.func
def rotate(vec, omega, dt):
    """Rotate ``vec`` by the angle |omega| dt about omega (Rodrigues)."""
    out = vec
    w = omega.norm()
    if w > 0.0:
        k = omega / w
        ang = w * dt
        out = vec * ti.cos(ang) + k.cross(vec) * ti.sin(ang) + k * k.dot(vec) * (1.0 - ti.cos(ang))
    return out
