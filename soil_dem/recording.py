"""Rerun ``.rrd`` recordings of DEM runs for offline inspection.

Writing::

    with RerunRecorder("out/heap.rrd") as rec:
        rec.log_mesh("world/floor", verts, tris, color=(120, 120, 120))
        for t, x in frames:
            rec.log_particles(t, x, radii)        # colours by size class
            rec.log_scalar("stats/kinetic_energy", t, ke)

Open the result with ``rerun out/heap.rrd``.  Data go to a temporary file in
the same folder that is moved onto the final name by :meth:`close`, so an
interrupted run never leaves a half-written file under the final name.  If
the ``with`` block raises, what was logged is kept as ``heap.partial.rrd``
(handy when a run blows up).

Per frame, particles cost about 12 bytes per point (float32 positions):
radii and colours are logged only when they differ from the previous frame
of that entity (the viewer carries them forward).

Reading back (tests, scripts)::

    summary = read_recording("out/heap.rrd")   # {"world/particles": 3, ...}
    recording_times("out/heap.rrd", "world/particles")   # array([0., .1, .2])
    times, rows = read_component("out/heap.rrd", "world/particles", "positions")

Entity paths may be given with or without the leading ``/``.
"""

from __future__ import annotations

import colorsys
import os
import tempfile
import uuid
from collections.abc import Sequence

import numpy as np

__all__ = [
    "RerunRecorder",
    "RecordingSummary",
    "size_colors",
    "read_recording",
    "recording_times",
    "read_component",
    "PALETTE",
]

# Fixed, colour-blind-friendly-ish palette (Tableau 10), smallest size first.
PALETTE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


def _class_color(k: int) -> np.ndarray:
    if k < len(PALETTE):
        return PALETTE[k]
    # beyond the palette: golden-ratio hue sequence (deterministic, distinct)
    h = (0.61803398875 * (k - len(PALETTE)) + 0.13) % 1.0
    rgb = colorsys.hsv_to_rgb(h, 0.65, 0.9)
    return np.array([round(255 * c) for c in rgb], dtype=np.uint8)


def size_colors(radii_m, classes=None, rel_tol: float = 1e-6) -> np.ndarray:
    """RGB colours (N,3) uint8 by particle size class.

    Each distinct radius gets its own colour from :data:`PALETTE` in
    ascending order of radius (smallest = blue, next = orange, ...), then a
    deterministic hue sequence past ten classes.  Radii within ``rel_tol``
    (relative) of each other are the same class.  Pass ``classes`` (the
    class radii) to keep the mapping fixed across calls whose radius sets
    differ; each radius then takes the colour of the nearest class.
    """
    r = np.atleast_1d(np.asarray(radii_m, dtype=np.float64)).reshape(-1)
    if r.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    if classes is None:
        scale = max(float(np.abs(r).max()), np.finfo(float).tiny)
        key = np.rint(r / (rel_tol * scale)).astype(np.int64)
        _, idx = np.unique(key, return_inverse=True)
        idx = idx.reshape(-1)
    else:
        c = np.sort(np.asarray(classes, dtype=np.float64).reshape(-1))
        idx = np.abs(r[:, None] - c[None, :]).argmin(axis=1)
    table = np.stack([_class_color(k) for k in range(int(idx.max()) + 1)])
    return table[idx]


#: bond colours: intact-grain, broken in tension/bending, in shear/torsion, in both
BOND_COLORS = {"intact": (170, 130, 90), "normal": (220, 40, 40), "shear": (40, 90, 230),
               "both": (190, 40, 200)}


def broken_bond_colors(n: int, bonds: dict) -> np.ndarray:
    """RGB colours (n, 3) of the particles by their broken bonds (``Simulation.bonds()``):
    none broken (soil brown), broken in tension/bending (red), shear/torsion (blue), both."""
    state = np.asarray(bonds["state"])
    ends = np.concatenate([np.asarray(bonds["i"]), np.asarray(bonds["j"])])
    twice = np.concatenate([state, state])
    normal = np.bincount(ends[twice == 1], minlength=n)[:n] > 0
    shear = np.bincount(ends[twice == 2], minlength=n)[:n] > 0
    out = np.tile(np.array(BOND_COLORS["intact"], np.uint8), (n, 1))
    out[normal] = BOND_COLORS["normal"]
    out[shear] = BOND_COLORS["shear"]
    out[normal & shear] = BOND_COLORS["both"]
    return out


def _norm_entity(entity: str) -> str:
    return "/" + str(entity).strip("/")


def _as_rgb(color, n=None) -> np.ndarray:
    c = np.asarray(color)
    if np.issubdtype(c.dtype, np.floating) and c.size and c.max() <= 1.0:
        c = np.rint(c * 255.0)
    c = np.array(c, dtype=np.uint8, copy=True)
    if c.ndim == 1 and c.shape[0] in (3, 4):
        return c
    if c.ndim == 2 and c.shape[1] in (3, 4) and (n is None or c.shape[0] == n):
        return np.ascontiguousarray(c)
    raise ValueError(f"colors must be (3|4,) or (N, 3|4), got shape {c.shape}")


class RerunRecorder:
    """Write a rerun recording (``.rrd``) without a viewer.

    Parameters
    ----------
    path:
        Final ``.rrd`` path; its folder is created if needed.
    application_id:
        Rerun application id (groups recordings in the viewer).
    time_name:
        Name of the simulation-time timeline (a duration, seconds).
    recording_id:
        Optional; a fresh random id by default (the rerun default is shared
        by the whole process).
    """

    def __init__(
        self,
        path,
        application_id: str = "soil_dem",
        time_name: str = "sim_time",
        *,
        recording_id=None,
    ):
        import rerun as rr

        self._rr = rr
        self.path = os.path.abspath(os.fspath(path))
        self.time_name = time_name
        folder = os.path.dirname(self.path)
        os.makedirs(folder, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(
            prefix="." + os.path.basename(self.path) + ".", suffix=".tmp", dir=folder
        )
        os.close(fd)
        self._closed = False
        self._last: dict[str, tuple] = {}  # entity -> (radii, colors) last logged
        try:
            self._rec = rr.RecordingStream(
                application_id,
                recording_id=recording_id if recording_id is not None else uuid.uuid4(),
            )
            if not self._rec.is_enabled():
                raise RuntimeError(
                    "rerun logging is disabled (RERUN=off in the environment?); "
                    f"cannot write {self.path}"
                )
            self._rec.set_log_time_enabled(False)  # only simulation time
            self._rec.save(self._tmp)
        except BaseException:
            os.remove(self._tmp)
            raise

    # -- context manager --------------------------------------------------
    def __enter__(self) -> "RerunRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(success=exc_type is None)

    @property
    def partial_path(self) -> str:
        """Where :meth:`close` with ``success=False`` puts the data."""
        stem, ext = os.path.splitext(self.path)
        return stem + ".partial" + (ext or ".rrd")

    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"recorder for {self.path} is closed")

    def _set_time(self, t_s) -> None:
        self._rec.set_time(self.time_name, duration=float(t_s))

    # -- logging ----------------------------------------------------------
    def log_mesh(
        self,
        entity: str,
        vertices,
        triangles,
        color=None,
        static: bool = True,
        t_s=None,
    ) -> None:
        """Log a triangle mesh (walls, tools).  Static by default; with
        ``static=False`` it is logged at ``t_s`` (or the last time set)."""
        self._check_open()
        rr = self._rr
        v = np.array(vertices, dtype=np.float32, copy=True).reshape(-1, 3)
        t = np.array(triangles, dtype=np.uint32, copy=True).reshape(-1, 3)
        kw = {}
        if color is not None:
            kw["albedo_factor"] = _as_rgb(color)
        if not static and t_s is not None:
            self._set_time(t_s)
        self._rec.log(
            _norm_entity(entity),
            rr.Mesh3D(vertex_positions=v, triangle_indices=t, **kw),
            static=static,
        )

    def log_particles(
        self,
        t_s: float,
        positions_m,
        radii_m,
        colors=None,
        entity: str = "world/particles",
    ) -> None:
        """Log one frame of particles at simulation time ``t_s`` (s).

        ``radii_m`` is a scalar or (N,); ``colors`` is None (by size class,
        :func:`size_colors`), one RGB(A) colour or (N, 3|4).
        """
        self._check_open()
        rr = self._rr
        x = np.array(positions_m, dtype=np.float32, copy=True).reshape(-1, 3)
        n = len(x)
        r = np.array(radii_m, dtype=np.float32, copy=True).reshape(-1)
        if r.size not in (1, n):
            raise ValueError(f"radii: expected 1 or {n} values, got {r.size}")
        if r.size == n and n > 1 and (r == r[0]).all():
            r = r[:1]  # monodisperse: one radius for all
        if colors is None:
            c = size_colors(r)
            if len(c) == 1:
                c = c[0]
            elif len(c) == n and n > 1 and (c == c[0]).all():
                c = c[0]
        else:
            c = _as_rgb(colors, n)
        key = _norm_entity(entity)
        last = self._last.get(key)
        self._set_time(t_s)
        if (
            last is not None
            and last[2] == n
            and np.array_equal(last[0], r)
            and np.array_equal(last[1], c)
        ):
            self._rec.log(key, rr.Points3D.from_fields(positions=x))
        else:
            self._rec.log(key, rr.Points3D(x, radii=r, colors=c))
            self._last[key] = (r, c, n)

    def log_scalar(self, entity: str, t_s: float, value) -> None:
        """Log one sample of a time series (plotted by the viewer)."""
        self._check_open()
        self._set_time(t_s)
        self._rec.log(_norm_entity(entity), self._rr.Scalars(float(value)))

    def log_lines(
        self,
        entity: str,
        strips: Sequence,
        t_s=None,
        color=None,
        radius=None,
    ) -> None:
        """Log line strips (list of (K,3) arrays), e.g. box edges.

        ``t_s=None`` logs them as static (valid for the whole recording).
        """
        self._check_open()
        rr = self._rr
        s = [np.array(p, dtype=np.float32, copy=True).reshape(-1, 3) for p in strips]
        kw = {}
        if color is not None:
            kw["colors"] = _as_rgb(color)
        if radius is not None:
            kw["radii"] = float(radius)
        if t_s is None:
            self._rec.log(_norm_entity(entity), rr.LineStrips3D(s, **kw), static=True)
        else:
            self._set_time(t_s)
            self._rec.log(_norm_entity(entity), rr.LineStrips3D(s, **kw))

    def clear(self, entity: str, t_s: float) -> None:
        """Remove ``entity`` from the view from ``t_s`` on (e.g. a wall switched off)."""
        self._check_open()
        self._set_time(t_s)
        self._rec.log(_norm_entity(entity), self._rr.Clear(recursive=False))
        self._last.pop(_norm_entity(entity), None)

    def log_bonds(self, t_s: float, positions_m, bonds: dict, entity: str = "world/bonds",
                  intact: bool = False) -> None:
        """Log the broken bonds (``Simulation.bonds()``) as segments between the current
        particle centres, red (tension/bending) and blue (shear/torsion), so a crack shows
        as it opens; ``intact=True`` draws the intact bonds too (thin, grey)."""
        x = np.asarray(positions_m, float)
        i, j, state = (np.asarray(bonds[k]) for k in ("i", "j", "state"))
        groups = [("broken_normal", state == 1, BOND_COLORS["normal"], None),
                  ("broken_shear", state == 2, BOND_COLORS["shear"], None)]
        if intact:
            groups.append(("intact", state == 0, (150, 150, 150), 1e-4))
        for name, mask, color, radius in groups:
            segs = np.stack([x[i[mask]], x[j[mask]]], axis=1) if mask.any() else np.zeros((0, 2, 3))
            self.log_lines(f"{entity}/{name}", list(segs), t_s=t_s, color=color, radius=radius)

    # -- finishing --------------------------------------------------------
    def close(self, success: bool = True) -> str:
        """Flush and move the data onto the final path (idempotent).

        With ``success=False`` the data go to :attr:`partial_path` instead
        and the final path is left untouched.  Returns the path written.
        """
        if self._closed:
            return self.path if success else self.partial_path
        self._closed = True
        dest = self.path if success else self.partial_path
        try:
            self._rec.flush()
            self._rec.disconnect()
        except BaseException:
            if os.path.exists(self._tmp):
                os.remove(self._tmp)
            raise
        os.chmod(self._tmp, 0o644)  # mkstemp makes it owner-only
        os.replace(self._tmp, dest)
        return dest

    def __del__(self):  # never publish an unclosed recording
        try:
            if not getattr(self, "_closed", True):
                self._rec.disconnect()
                if os.path.exists(self._tmp):
                    os.remove(self._tmp)
        except Exception:
            pass


# --------------------------------------------------------------------------
# reading back
# --------------------------------------------------------------------------


class RecordingSummary(dict):
    """``entity path -> number of rows`` (frames; 1 for a static log).

    Keys have no leading ``/``; lookups accept either form.  Internal
    entities (``__properties``) are left out.
    """

    @staticmethod
    def _k(key):
        return str(key).strip("/") if isinstance(key, str) else key

    def __getitem__(self, key):
        return super().__getitem__(self._k(key))

    def __contains__(self, key):
        return super().__contains__(self._k(key))

    def get(self, key, default=None):
        return super().get(self._k(key), default)


def _chunks(path, entity=None):
    import rerun as rr

    want = None if entity is None else _norm_entity(entity)
    for chunk in rr.chunk.RrdReader(os.fspath(path)).stream():
        ep = chunk.entity_path
        if ep.strip("/").startswith("__"):
            continue
        if want is not None and ep != want:
            continue
        yield chunk


def read_recording(path) -> RecordingSummary:
    """Entities in a ``.rrd`` file and how many rows (frames) each holds."""
    out = RecordingSummary()
    for chunk in _chunks(path):
        k = chunk.entity_path.strip("/")
        dict.__setitem__(out, k, out.get(k, 0) + int(chunk.num_rows))
    return out


def _time_values(batch, timeline: str) -> np.ndarray:
    import pyarrow as pa

    col = batch.column(timeline)
    if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
        ns = np.asarray(col.cast(pa.int64()).to_numpy(zero_copy_only=False))
        unit = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}[col.type.unit]
        return ns.astype(np.float64) * unit
    return np.asarray(col.to_numpy(zero_copy_only=False))


def recording_times(path, entity: str, timeline: str = "sim_time") -> np.ndarray:
    """Sorted distinct time values logged for ``entity`` on ``timeline``
    (seconds for ``sim_time``; empty for a static-only entity)."""
    vals = [
        _time_values(b, timeline)
        for b in (c.to_record_batch() for c in _chunks(path, entity))
        if timeline in b.schema.names
    ]
    if not vals:
        return np.zeros(0)
    return np.unique(np.concatenate(vals))


def _find_column(names, component: str):
    if component in names:
        return component
    hits = [n for n in names if n.split(":")[-1] == component]
    return hits[0] if len(hits) == 1 else None


def _row_to_numpy(scalar) -> np.ndarray:
    import pyarrow as pa

    vals = getattr(scalar, "values", None)
    if vals is None:  # not a list cell
        return np.asarray(scalar.as_py())
    if pa.types.is_fixed_size_list(vals.type):
        k = vals.type.list_size
        return vals.flatten().to_numpy(zero_copy_only=False).reshape(-1, k)
    try:
        return vals.to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, NotImplementedError, TypeError):
        return np.asarray(vals.to_pylist())


def read_component(path, entity: str, component: str, timeline: str = "sim_time"):
    """Rows of one component of ``entity``, ordered by time.

    ``component`` is a column name such as ``"Points3D:positions"`` or its
    short form ``"positions"``.  Returns ``(times, values)``: times (R,)
    (NaN for static rows) and a list of R numpy arrays, one per row that
    holds the component (e.g. (N,3) float32 positions of one frame).
    """
    times, values = [], []
    for chunk in _chunks(path, entity):
        b = chunk.to_record_batch()
        name = _find_column(b.schema.names, component)
        if name is None:
            continue
        col = b.column(name)
        t = (
            _time_values(b, timeline)
            if timeline in b.schema.names
            else np.full(b.num_rows, np.nan)
        )
        for i in range(b.num_rows):
            if not col[i].is_valid:
                continue
            times.append(t[i])
            values.append(_row_to_numpy(col[i]))
    order = np.argsort(np.asarray(times, dtype=np.float64), kind="stable")
    return np.asarray(times, dtype=np.float64)[order], [values[i] for i in order]
