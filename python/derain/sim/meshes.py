"""Triangle-mesh primitives for the town builder, written straight into flat vertex arrays.

Every vertex is 16 float32s: position (3), normal (3), colour (3, sRGB 0..1), uv (2, metres on the
surface), material id (1), material parameters (4). The renderer's shader interprets the last two,
so that windows, lane markings and tiles are drawn procedurally instead of as extra geometry.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

VERTEX_FLOATS = 16
CELL_SIZE_M = 100.0

# material ids, mirrored in shaders.py
MAT_PLAIN = 0
MAT_ROAD = 1
MAT_FACADE = 2
MAT_GROUND = 3
MAT_SIDEWALK = 4
MAT_WATER = 5
MAT_FIELD = 6
MAT_EMISSIVE = 7
MAT_FOLIAGE = 8
MAT_METAL = 9
MAT_ROOF = 10

NO_EXTRA = (0.0, 0.0, 0.0, 0.0)


def _vertices(pos, normal, color, uv, mat, extra) -> np.ndarray:
    """Pack per-vertex arrays (broadcasting constants) into an (N, 16) float32 block."""
    pos = np.asarray(pos, dtype=np.float32).reshape(-1, 3)
    n = len(pos)
    out = np.empty((n, VERTEX_FLOATS), dtype=np.float32)
    out[:, 0:3] = pos
    out[:, 3:6] = np.broadcast_to(np.asarray(normal, dtype=np.float32).reshape(-1, 3), (n, 3))
    out[:, 6:9] = np.broadcast_to(np.asarray(color, dtype=np.float32).reshape(-1, 3), (n, 3))
    out[:, 9:11] = np.broadcast_to(np.asarray(uv, dtype=np.float32).reshape(-1, 2), (n, 2))
    out[:, 11] = mat
    out[:, 12:16] = np.broadcast_to(np.asarray(extra, dtype=np.float32).reshape(-1, 4), (n, 4))
    return out


def quad(p0, p1, p2, p3, color, mat=MAT_PLAIN, uv=None, extra=NO_EXTRA, normal=None) -> np.ndarray:
    """Two triangles over corners given counter-clockwise as seen from the front."""
    p = np.asarray([p0, p1, p2, p3], dtype=np.float64)
    if normal is None:
        normal = np.cross(p[1] - p[0], p[3] - p[0])
        normal = normal / (np.linalg.norm(normal) + 1e-12)
    if uv is None:
        uv = np.zeros((4, 2))
    uv = np.asarray(uv, dtype=np.float64)
    order = [0, 1, 2, 0, 2, 3]
    return _vertices(p[order], normal, color, uv[order], mat, extra)


def strip(left: np.ndarray, right: np.ndarray, uv_left, uv_right, color, mat, extra=NO_EXTRA, up=None):
    """Triangles between two polylines of equal length (N, 3), front face seen from ``up`` side."""
    left = np.asarray(left, dtype=np.float64)
    right = np.asarray(right, dtype=np.float64)
    a, b, c, d = left[:-1], right[:-1], right[1:], left[1:]
    uva, uvb = np.asarray(uv_left, dtype=np.float64), np.asarray(uv_right, dtype=np.float64)
    ua, ub, uc, ud = uva[:-1], uvb[:-1], uvb[1:], uva[1:]
    normal = np.cross(b - a, d - a)
    norm = np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    normal = normal / norm
    if up is not None:
        flip = (normal @ np.asarray(up, dtype=np.float64)) < 0
        normal[flip] *= -1
        # keep winding consistent with the normal so back-face culling could be used
    pos = np.stack([a, b, c, a, c, d], axis=1).reshape(-1, 3)
    uv = np.stack([ua, ub, uc, ua, uc, ud], axis=1).reshape(-1, 2)
    nrm = np.repeat(normal, 6, axis=0)
    col = np.asarray(color, dtype=np.float64)
    if col.ndim == 2:  # one colour per strip segment
        col = np.repeat(col, 6, axis=0)
    ext = np.asarray(extra, dtype=np.float64)
    if ext.ndim == 2:
        ext = np.stack([ext[:-1], ext[:-1], ext[1:], ext[:-1], ext[1:], ext[1:]], axis=1).reshape(-1, 4)
    return _vertices(pos, nrm, col, uv, mat, ext)


def box(
    cx,
    cy,
    heading,
    length,
    depth,
    z0,
    height,
    color,
    mat=MAT_FACADE,
    extra=NO_EXTRA,
    roof=True,
    roof_color=None,
) -> np.ndarray:
    """An upright box rotated by ``heading``; side faces carry facade uv in metres (u along, v up)."""
    ch, sh = np.cos(heading), np.sin(heading)
    fx, fy = np.array([ch, sh]) * length / 2, np.array([-sh, ch]) * depth / 2
    c = np.array([cx, cy])
    corners = [c - fx - fy, c + fx - fy, c + fx + fy, c - fx + fy]  # counter-clockwise from above
    z1 = z0 + height
    parts = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        w = float(np.linalg.norm(b - a))
        parts.append(
            quad(
                (a[0], a[1], z0),
                (b[0], b[1], z0),
                (b[0], b[1], z1),
                (a[0], a[1], z1),
                color,
                mat,
                uv=[(0, 0), (w, 0), (w, height), (0, height)],
                extra=extra,
            )
        )
    if roof:
        rc = roof_color if roof_color is not None else np.asarray(color) * 0.7
        parts.append(
            quad(*[(p[0], p[1], z1) for p in corners], rc, MAT_ROOF, uv=[(p[0], p[1]) for p in corners])
        )
    return np.concatenate(parts)


def gable_roof(cx, cy, heading, length, depth, z0, rise, color) -> np.ndarray:
    """A pitched roof over a box footprint, ridge along ``heading``."""
    ch, sh = np.cos(heading), np.sin(heading)
    fx, fy = np.array([ch, sh]) * (length / 2 + 0.3), np.array([-sh, ch]) * (depth / 2 + 0.4)
    c = np.array([cx, cy])
    a, b, cc, d = c - fx - fy, c + fx - fy, c + fx + fy, c - fx + fy
    r0, r1 = c - fx, c + fx
    z1 = z0 + rise
    P = lambda p, z: (p[0], p[1], z)  # noqa: E731
    parts = [
        quad(
            P(a, z0),
            P(b, z0),
            P(r1, z1),
            P(r0, z1),
            color,
            MAT_ROOF,
            uv=[(0, 0), (length, 0), (length, 4), (0, 4)],
        ),
        quad(
            P(cc, z0),
            P(d, z0),
            P(r0, z1),
            P(r1, z1),
            color,
            MAT_ROOF,
            uv=[(0, 0), (length, 0), (length, 4), (0, 4)],
        ),
    ]
    gable_col = np.asarray(color) * 0.8
    for tri in ((d, a, r0), (b, cc, r1)):
        p = np.array([P(tri[0], z0), P(tri[1], z0), P(tri[2], z1)])
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n /= np.linalg.norm(n) + 1e-12
        parts.append(_vertices(p, n, gable_col, np.zeros((3, 2)), MAT_PLAIN, NO_EXTRA))
    return np.concatenate(parts)


def cylinder(cx, cy, z0, z1, r0, r1, color, sides=6, mat=MAT_PLAIN, cap=False) -> np.ndarray:
    """A (possibly tapered) upright prism; ``r1 = 0`` gives a cone."""
    ang = np.linspace(0, 2 * np.pi, sides + 1)
    ca, sa = np.cos(ang), np.sin(ang)
    lo = np.stack([cx + r0 * ca, cy + r0 * sa, np.full_like(ca, z0)], axis=1)
    hi = np.stack([cx + r1 * ca, cy + r1 * sa, np.full_like(ca, z1)], axis=1)
    a, b, c, d = lo[:-1], lo[1:], hi[1:], hi[:-1]
    slope = (r0 - r1) / max(z1 - z0, 1e-6)
    mid = (ang[:-1] + ang[1:]) / 2
    n = np.stack([np.cos(mid), np.sin(mid), np.full_like(mid, slope)], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pos = np.stack([a, b, c, a, c, d], axis=1).reshape(-1, 3)
    h = z1 - z0
    u = ang * max(r0, r1)
    uv = np.stack(
        [
            np.stack([u[:-1], np.zeros(sides)], 1),
            np.stack([u[1:], np.zeros(sides)], 1),
            np.stack([u[1:], np.full(sides, h)], 1),
            np.stack([u[:-1], np.zeros(sides)], 1),
            np.stack([u[1:], np.full(sides, h)], 1),
            np.stack([u[:-1], np.full(sides, h)], 1),
        ],
        axis=1,
    ).reshape(-1, 2)
    out = [_vertices(pos, np.repeat(n, 6, axis=0), color, uv, mat, NO_EXTRA)]
    if cap and r1 > 0:
        centre = np.array([cx, cy, z1])
        tri = np.stack([np.broadcast_to(centre, d.shape), d, c], axis=1).reshape(-1, 3)
        out.append(_vertices(tri, (0, 0, 1), color, np.zeros((len(tri), 2)), mat, NO_EXTRA))
    return np.concatenate(out)


def blob(cx, cy, cz, rx, rz, color, rng: np.random.Generator, mat=MAT_FOLIAGE, rings=4, sides=7):
    """A lumpy ellipsoid (a tree crown or a bush) with jittered radii."""
    th = np.linspace(0, np.pi, rings + 1)
    ph = np.linspace(0, 2 * np.pi, sides + 1)
    jitter = 1.0 + 0.18 * rng.standard_normal((rings + 1, sides + 1))
    jitter[:, -1] = jitter[:, 0]
    jitter[0, :] = jitter[0, 0]
    jitter[-1, :] = jitter[-1, 0]
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    dx = st * np.cos(ph)[None, :]
    dy = st * np.sin(ph)[None, :]
    dz = np.broadcast_to(ct, dx.shape)
    px = cx + rx * jitter * dx
    py = cy + rx * jitter * dy
    pz = cz + rz * jitter * dz
    P = np.stack([px, py, pz], axis=-1)
    N = np.stack([dx, dy, dz], axis=-1)
    a, b, c, d = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
    na, nb, nc, nd = N[:-1, :-1], N[1:, :-1], N[1:, 1:], N[:-1, 1:]
    pos = np.stack([a, b, c, a, c, d], axis=2).reshape(-1, 3)
    nrm = np.stack([na, nb, nc, na, nc, nd], axis=2).reshape(-1, 3)
    uv = pos[:, :2] - np.array([cx, cy])
    return _vertices(pos, nrm, color, uv, mat, NO_EXTRA)


class CellMeshes:
    """Vertex blocks grouped into square cells, so that the renderer draws only nearby cells."""

    def __init__(self) -> None:
        self._parts: dict[tuple[int, int], list[np.ndarray]] = defaultdict(list)

    def add(self, vertices: np.ndarray, x: float | None = None, y: float | None = None) -> None:
        if len(vertices) == 0:
            return
        if x is None or y is None:
            x, y = float(vertices[:, 0].mean()), float(vertices[:, 1].mean())
        key = (int(np.floor(x / CELL_SIZE_M)), int(np.floor(y / CELL_SIZE_M)))
        self._parts[key].append(vertices)

    def add_per_triangle(self, vertices: np.ndarray) -> None:
        """Split a large block (a long road strip) into cells by each triangle's centroid."""
        tri = vertices.reshape(-1, 3, VERTEX_FLOATS)
        cen = tri[:, :, :2].mean(axis=1)
        keys = np.floor(cen / CELL_SIZE_M).astype(np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        keys, tri = keys[order], tri[order]
        change = np.nonzero(np.any(np.diff(keys, axis=0) != 0, axis=1))[0] + 1
        for start, stop in zip(np.r_[0, change], np.r_[change, len(tri)], strict=True):
            self._parts[(int(keys[start, 0]), int(keys[start, 1]))].append(
                tri[start:stop].reshape(-1, VERTEX_FLOATS)
            )

    def cells(self) -> dict[tuple[int, int], np.ndarray]:
        return {k: np.ascontiguousarray(np.concatenate(v)) for k, v in sorted(self._parts.items())}
