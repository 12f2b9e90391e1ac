"""Analytic scenes for the simulator: unions of primitives with an exact signed distance,
exact ray intersection and a triangle-mesh export.

Map frame: z up, the water surface at z = 0, depth = -z. Every primitive is a solid; the
scene is their union. Signed distances are negative inside a solid. Outside all solids
(in the water, where sensors live) the union's distance ``min_i sdf_i`` is exact; inside
overlapping solids it is the usual lower bound.

Primitives: :class:`Cylinder` (vertical), :class:`Box` (axis-aligned), :class:`Sphere`
(buoys; with ``structure=False`` a mound of the seabed), :class:`Capsule` (a segment of
any direction swept by a radius: mooring lines, chains, slanted poles, pipes) and
:class:`HalfSpace` (floor, walls, the water surface). A primitive's ``structure`` flag
says whether it is an obstacle (the ground truth of evaluation) or the background.
:meth:`Scene.surface_samples` gives points on the structure's surfaces with the primitive
id and a "thin" flag (at most 5 cm across), and :attr:`Scene.labels` names each primitive,
so an evaluation can ask a map what it says on each object.

The first three built-in scenes follow McConnell, Martin & Englot, "Fusing Concurrent
Orthogonal Wide-aperture Sonar Images for Dense Underwater 3D Reconstruction" (IROS 2020):

* ``piling``: one 9 cm OD vertical piling in a test tank (flat floor);
* ``bop``: the blowout-preventer mock-up, a 9 cm OD pipe through an 82 x 82 x 45 cm box
  whose centre is 1.2 m above the pipe's bottom (flat tank floor);
* ``pier``: six pier pilings at the junction of two piers, on a river bed that slopes and
  has low mounds.

The fourth, ``mooring``, is what that paper's scenes lack and collision avoidance needs:
thin lines (1.5-5 cm) from anchor blocks up to buoys, and small objects lying on a sloping
seabed, where only the vertical sonar sees them.

Pilings stand on the floor and end at the water surface: the part above water is invisible
to sonar, so the structure mesh (the ground truth for evaluation) is the submerged part.
The optional water surface (z = 0) is a half space of air, which reflects sound: the
vertical sonar sees it.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import asdict, dataclass, field
from typing import ClassVar

import numpy as np

from mapper.errors import MapperError

_EPS = 1e-9


class SceneError(MapperError, ValueError):
    """A scene description or scene-query argument is invalid."""


def _points(points: np.ndarray, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise SceneError(f"{name}: expected shape (N, 3), got {p.shape}")
    return p


def _rays_near(o: np.ndarray, d: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the rays o + t d (t >= 0) that pass within ``radius`` of ``center``: the
    only ones that can meet a solid inside that bounding sphere. A fan of sonar rays
    misses most small objects, so the exact test runs on few rays."""
    oc = center - o
    tc = np.einsum("ij,ij->i", d, oc)
    dd = np.einsum("ij,ij->i", d, d)
    occ = np.einsum("ij,ij->i", oc, oc)
    r2 = radius * radius
    with np.errstate(invalid="ignore", divide="ignore"):
        miss2 = occ - np.where(tc > 0, tc * tc / dd, 0.0)  # squared distance to the half-line
    return np.flatnonzero(miss2 <= r2 * (1 + 1e-9) + 1e-18)


# --------------------------------------------------------------------------------------
# Primitives


@dataclass(frozen=True)
class Cylinder:
    """Solid vertical (z-aligned) capped cylinder: axis at ``center_xy``, z in
    ``[z_min, z_max]``, radius ``radius`` (m)."""

    center_xy: tuple[float, float]
    radius: float
    z_min: float
    z_max: float
    kind: ClassVar[str] = "cylinder"
    structure: ClassVar[bool] = True

    def sdf(self, p: np.ndarray) -> np.ndarray:
        dxy = np.hypot(p[:, 0] - self.center_xy[0], p[:, 1] - self.center_xy[1]) - self.radius
        zc, h = 0.5 * (self.z_min + self.z_max), 0.5 * (self.z_max - self.z_min)
        dz = np.abs(p[:, 2] - zc) - h
        outside = np.hypot(np.maximum(dxy, 0.0), np.maximum(dz, 0.0))
        return outside + np.minimum(np.maximum(dxy, dz), 0.0)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Entry distance t (N,) of rays o + t d (inf where they miss)."""
        n = o.shape[0]
        t_out = np.full(n, np.inf)
        ox, oy = o[:, 0] - self.center_xy[0], o[:, 1] - self.center_xy[1]
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (ox * d[:, 0] + oy * d[:, 1])
        c = ox * ox + oy * oy - self.radius**2
        disc = b * b - 4.0 * a * c
        # A ray that meets the solid (side or caps) passes within the radius in plan view,
        # or runs vertically: cull all the others first.
        idx = np.flatnonzero((disc >= 0) | (a <= _EPS))
        if idx.size == 0:
            return t_out
        o, d, ox, oy = o[idx], d[idx], ox[idx], oy[idx]
        a, b, disc = a[idx], b[idx], disc[idx]
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-b - np.sqrt(disc)) / (2.0 * a)
        z_side = o[:, 2] + t_side * d[:, 2]
        ok = (disc >= 0) & (a > _EPS) & (t_side > _EPS)
        ok &= (z_side >= self.z_min) & (z_side <= self.z_max)
        t = np.where(ok, t_side, np.inf)
        # Caps: the top is entered going down, the bottom going up.
        for z_cap, sign in ((self.z_max, 1.0), (self.z_min, -1.0)):
            with np.errstate(invalid="ignore", divide="ignore"):
                tc = (z_cap - o[:, 2]) / d[:, 2]
                xc, yc = ox + tc * d[:, 0], oy + tc * d[:, 1]
            okc = (sign * d[:, 2] < 0) & (tc > _EPS) & (xc * xc + yc * yc <= self.radius**2)
            t = np.where(okc & (tc < t), tc, t)
        t_out[idx] = t
        return t_out

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normal (N, 3) at surface points p."""
        dx, dy = p[:, 0] - self.center_xy[0], p[:, 1] - self.center_xy[1]
        side = np.sqrt(dx * dx + dy * dy) - self.radius
        top, bottom = p[:, 2] - self.z_max, self.z_min - p[:, 2]
        n = np.zeros_like(p)
        n[:, 0], n[:, 1] = dx / self.radius, dy / self.radius
        cap_top = (top > side) & (top >= bottom)
        cap_bottom = (bottom > side) & (bottom > top)
        n[cap_top] = (0.0, 0.0, 1.0)
        n[cap_bottom] = (0.0, 0.0, -1.0)
        return n

    @property
    def min_extent(self) -> float:
        """Smallest extent across the solid (m): the diameter or the height."""
        return min(2.0 * self.radius, self.z_max - self.z_min)

    def surface_samples(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) on the side and both caps about ``spacing`` m apart, and their
        normals."""
        r, h = self.radius, self.z_max - self.z_min
        cx, cy = self.center_xy
        n_around = _ring_counts(2 * np.pi * r, spacing, 8)
        n_z = _ring_counts(h, spacing, 1)
        phi = np.arange(n_around) * (2 * np.pi / n_around)
        z = self.z_min + (np.arange(n_z) + 0.5) * (h / n_z)
        c, s = np.tile(np.cos(phi), n_z), np.tile(np.sin(phi), n_z)
        side = np.c_[cx + r * c, cy + r * s, np.repeat(z, n_around)]
        nrm = [np.c_[c, s, np.zeros_like(c)]]
        pts = [side]
        # Caps: concentric rings at cell centres, each ring about ``spacing`` apart.
        n_rings = _ring_counts(r, spacing, 1)
        rho = (np.arange(n_rings) + 0.5) * (r / n_rings)
        counts = [_ring_counts(2 * np.pi * q, spacing, 3) for q in rho]
        ang = np.concatenate([np.arange(k) * (2 * np.pi / k) for k in counts])
        rr = np.repeat(rho, counts)
        disc = np.c_[cx + rr * np.cos(ang), cy + rr * np.sin(ang)]
        for zc, sign in ((self.z_max, 1.0), (self.z_min, -1.0)):
            pts.append(np.c_[disc, np.full(len(disc), zc)])
            nrm.append(np.tile([0.0, 0.0, sign], (len(disc), 1)))
        return np.vstack(pts), np.vstack(nrm)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo, hi), m."""
        cx, cy, r = self.center_xy[0], self.center_xy[1], self.radius
        return np.array([cx - r, cy - r, self.z_min]), np.array([cx + r, cy + r, self.z_max])

    def mesh(self, resolution: int = 64) -> tuple[np.ndarray, np.ndarray]:
        from mapper._open3d import o3d

        h = self.z_max - self.z_min
        m = o3d.geometry.TriangleMesh.create_cylinder(self.radius, h, resolution, 1)
        v = np.asarray(m.vertices) + [self.center_xy[0], self.center_xy[1], self.z_min + h / 2]
        return v, np.asarray(m.triangles, dtype=np.int32)


@dataclass(frozen=True)
class Box:
    """Solid axis-aligned box: centre ``center`` and full ``size`` (m)."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    kind: ClassVar[str] = "box"
    structure: ClassVar[bool] = True

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(p - np.asarray(self.center)) - 0.5 * np.asarray(self.size)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Entry distance t (N,) of rays o + t d (inf where they miss)."""
        t = np.full(len(o), np.inf)
        c = np.asarray(self.center, float)
        idx = _rays_near(o, d, c, 0.5 * float(np.linalg.norm(self.size)))
        if idx.size:
            t[idx] = self._slabs(o[idx], d[idx])
        return t

    def _slabs(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The slab test: entry distance of every ray (inf where it misses)."""
        lo = np.asarray(self.center) - 0.5 * np.asarray(self.size)
        hi = np.asarray(self.center) + 0.5 * np.asarray(self.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = 1.0 / d
            t1, t2 = (lo - o) * inv, (hi - o) * inv
        tmin = np.fmin(t1, t2)
        tmax = np.fmax(t1, t2)
        # A ray parallel to a slab: inside it the slab imposes nothing, outside it misses.
        par = np.abs(d) < _EPS
        if par.any():
            inside = (o >= lo) & (o <= hi)
            tmin = np.where(par, np.where(inside, -np.inf, np.inf), tmin)
            tmax = np.where(par, np.where(inside, np.inf, -np.inf), tmax)
        t_near = tmin.max(axis=1)
        t_far = tmax.min(axis=1)
        ok = (t_near <= t_far) & (t_near > _EPS)
        return np.where(ok, t_near, np.inf)

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normal (N, 3) at surface points p: the face nearest each point."""
        q = (p - np.asarray(self.center)) / (0.5 * np.asarray(self.size))
        axis = np.argmax(np.abs(q), axis=1)
        n = np.zeros_like(p)
        rows = np.arange(len(p))
        n[rows, axis] = np.sign(q[rows, axis])
        return n

    @property
    def min_extent(self) -> float:
        """Smallest extent across the solid (m): its smallest side."""
        return float(min(self.size))

    def surface_samples(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) on the six faces at the centres of a grid of about ``spacing`` m
        cells, and their normals."""
        c, h = np.asarray(self.center, float), 0.5 * np.asarray(self.size, float)
        pts, nrm = [], []
        for ax in range(3):
            u, w = [i for i in range(3) if i != ax]
            nu = _ring_counts(2 * h[u], spacing, 1)
            nw = _ring_counts(2 * h[w], spacing, 1)
            gu = -h[u] + (np.arange(nu) + 0.5) * (2 * h[u] / nu)
            gw = -h[w] + (np.arange(nw) + 0.5) * (2 * h[w] / nw)
            uu, ww = np.meshgrid(gu, gw, indexing="ij")
            for sign in (1.0, -1.0):
                q = np.zeros((uu.size, 3))
                q[:, u], q[:, w], q[:, ax] = uu.ravel(), ww.ravel(), sign * h[ax]
                n = np.zeros_like(q)
                n[:, ax] = sign
                pts.append(c + q)
                nrm.append(n)
        return np.vstack(pts), np.vstack(nrm)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo, hi), m."""
        c, h = np.asarray(self.center, float), 0.5 * np.asarray(self.size, float)
        return c - h, c + h

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        from mapper._open3d import o3d

        m = o3d.geometry.TriangleMesh.create_box(*self.size)
        v = np.asarray(m.vertices) + (np.asarray(self.center) - 0.5 * np.asarray(self.size))
        return v, np.asarray(m.triangles, dtype=np.int32)


@dataclass(frozen=True)
class HalfSpace:
    """Solid half space ``{x : normal . x <= offset}`` (a floor, seabed or wall); the unit
    ``normal`` points into the water. ``extent`` bounds its mesh (``(xmin, xmax, ymin, ymax,
    zmin, zmax)``, m), not its geometry."""

    normal: tuple[float, float, float]
    offset: float
    extent: tuple[float, float, float, float, float, float]
    role: str = "floor"
    kind: ClassVar[str] = "halfspace"
    structure: ClassVar[bool] = False

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return p @ np.asarray(self.normal) - self.offset

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Entry distance t (N,) of rays o + t d (inf where they miss)."""
        nrm = np.asarray(self.normal)
        dn = d @ nrm
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (self.offset - o @ nrm) / dn
        ok = (dn < -_EPS) & (t > _EPS)
        return np.where(ok, t, np.inf)

    @property
    def min_extent(self) -> float:
        """A half space is unbounded (m)."""
        return float("inf")

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.normal, dtype=float), p.shape).copy()

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The part of the boundary plane inside ``extent``, as two triangles."""
        nrm = np.asarray(self.normal, dtype=float)
        ext = np.asarray(self.extent, dtype=float).reshape(3, 2)
        ax = int(np.argmax(np.abs(nrm)))
        u, w = [i for i in range(3) if i != ax]
        corners = []
        for a, b in ((0, 0), (1, 0), (1, 1), (0, 1)):
            c = np.zeros(3)
            c[u], c[w] = ext[u, a], ext[w, b]
            rest = self.offset - nrm[u] * c[u] - nrm[w] * c[w]
            c[ax] = rest / nrm[ax]
            corners.append(c)
        v = np.array(corners)
        tri = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
        if np.cross(v[1] - v[0], v[2] - v[0]) @ nrm < 0:
            tri = tri[:, ::-1].copy()
        return v, tri


def _check_radius(radius: float, name: str = "radius") -> None:
    if not (np.isfinite(radius) and radius > 0):
        raise SceneError(f"{name}: must be a positive finite number of metres (got {radius})")


def _check_vec3(v, name: str) -> None:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise SceneError(f"{name}: expected 3 finite coordinates (m), got {v!r}")


def _perpendicular_frame(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit vector ``u`` to a right-handed frame."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[2]) > 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(u, ref)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def _fibonacci(n: int, z_lo: float) -> np.ndarray:
    """``n`` near-uniform unit vectors with z in ``(z_lo, 1]`` (Fibonacci lattice): z_lo = -1
    covers the sphere, 0 the upper hemisphere."""
    k = np.arange(n) + 0.5
    z = 1.0 - (1.0 - z_lo) * k / n
    rho = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))  # the golden angle
    return np.c_[rho * np.cos(phi), rho * np.sin(phi), z]


def _ring_counts(length: float, spacing: float, minimum: int) -> int:
    return max(minimum, int(np.ceil(length / spacing - 1e-9)))


def _sphere_entry(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Smaller root t of |o + t d - c| = r where it is > eps (inf otherwise)."""
    oc = o - c
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", d, oc)
    disc = b * b - a * (np.einsum("ij,ij->i", oc, oc) - r * r)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (a > _EPS) & (t > _EPS), t, np.inf)


def _lathe(
    profile_axial: np.ndarray,
    profile_radial: np.ndarray,
    n_around: int,
    origin: np.ndarray,
    u: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a surface of revolution about the axis ``origin + s u``: the profile
    runs from pole to pole (radial 0 at both ends), ``n_around`` vertices per ring."""
    e1, e2 = _perpendicular_frame(u)
    phi = np.arange(n_around) * (2 * np.pi / n_around)
    ring = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2  # (n_around, 3)
    inner = slice(1, len(profile_axial) - 1)
    rings = (
        origin
        + profile_axial[inner, None, None] * u
        + profile_radial[inner, None, None] * ring[None]
    ).reshape(-1, 3)
    poles = origin + np.outer(profile_axial[[0, -1]], u)
    v = np.vstack([poles[:1], rings, poles[1:]])
    n_rings = len(profile_axial) - 2
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    tris = [np.c_[np.zeros(n_around, int), 1 + jn, 1 + j]]
    for k in range(n_rings - 1):
        a0, a1 = 1 + k * n_around, 1 + (k + 1) * n_around
        tris.append(np.c_[a0 + j, a0 + jn, a1 + j])
        tris.append(np.c_[a0 + jn, a1 + jn, a1 + j])
    last, top = 1 + (n_rings - 1) * n_around, len(v) - 1
    tris.append(np.c_[last + j, last + jn, np.full(n_around, top)])
    t = np.vstack(tris).astype(np.int32)
    return v, t


@dataclass(frozen=True)
class Sphere:
    """Solid sphere: centre ``center`` (m, map frame) and ``radius`` (m). A buoy when
    ``structure`` is True; with ``structure=False`` (and ``role="relief"``) a large sphere
    mostly below the floor is a low mound of the seabed, not an obstacle."""

    center: tuple[float, float, float]
    radius: float
    structure: bool = True
    role: str = "object"
    kind: ClassVar[str] = "sphere"

    def __post_init__(self) -> None:
        _check_vec3(self.center, "center")
        _check_radius(self.radius)

    @property
    def min_extent(self) -> float:
        """Smallest extent across the solid (m): the diameter."""
        return 2.0 * self.radius

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - np.asarray(self.center), axis=1) - self.radius

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Entry distance t (N,) of rays o + t d (inf where they miss or start inside)."""
        t = np.full(len(o), np.inf)
        c = np.asarray(self.center, float)
        idx = _rays_near(o, d, c, self.radius)
        if idx.size:
            t[idx] = _sphere_entry(o[idx], d[idx], c, self.radius)
        return t

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normal (N, 3) at surface points p."""
        return (p - np.asarray(self.center)) / self.radius

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo, hi), m."""
        c = np.asarray(self.center, float)
        return c - self.radius, c + self.radius

    def mesh(self, resolution: int = 32) -> tuple[np.ndarray, np.ndarray]:
        """UV-sphere mesh with its vertices on the sphere (inscribed)."""
        th = np.linspace(0.0, np.pi, resolution + 1)
        c = np.asarray(self.center, float) - np.array([0.0, 0.0, self.radius])
        return _lathe(
            self.radius * (1 - np.cos(th)),
            self.radius * np.sin(th),
            2 * resolution,
            c,
            np.array([0.0, 0.0, 1.0]),
        )

    def surface_samples(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) on the surface about ``spacing`` m apart, and their normals."""
        n = _ring_counts(4 * np.pi * self.radius**2, spacing * spacing, 8)
        u = _fibonacci(n, -1.0)
        return np.asarray(self.center) + self.radius * u, u


@dataclass(frozen=True)
class Capsule:
    """Solid capsule: every point within ``radius`` (m) of the segment from ``a`` to ``b``
    (m, map frame, any direction): a cylinder of that radius with hemispherical ends.
    Mooring lines and chains (1-5 cm diameter), slanted poles, debris pipes."""

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float
    kind: ClassVar[str] = "capsule"
    structure: ClassVar[bool] = True

    def __post_init__(self) -> None:
        _check_vec3(self.a, "a")
        _check_vec3(self.b, "b")
        _check_radius(self.radius)

    @property
    def length(self) -> float:
        """Length of the axis segment (m), the hemispherical ends excluded."""
        return float(np.linalg.norm(np.subtract(self.b, self.a)))

    @property
    def min_extent(self) -> float:
        """Smallest extent across the solid (m): the diameter."""
        return 2.0 * self.radius

    def _closest_on_axis(self, p: np.ndarray) -> np.ndarray:
        a, ba = np.asarray(self.a, float), np.subtract(self.b, self.a)
        L2 = float(ba @ ba)
        h = np.clip((p - a) @ ba / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(p))
        return a + h[:, None] * ba

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - self._closest_on_axis(p), axis=1) - self.radius

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Entry distance t (N,) of rays o + t d (inf where they miss or start inside).

        The capsule is the union of its side (a finite cylinder) and two end spheres, and
        convex: from outside, its entry is the first of the side hit (axial parameter on
        the segment) and the two spheres' entries, all of which lie in the closed solid."""
        a, b = np.asarray(self.a, float), np.asarray(self.b, float)
        t_out = np.full(len(o), np.inf)
        idx = _rays_near(o, d, 0.5 * (a + b), 0.5 * self.length + self.radius)
        if idx.size:
            t_out[idx] = self._exact(o[idx], d[idx], a, b)
        return t_out

    def _exact(self, o: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Entry distance of every ray (inf where it misses or starts inside)."""
        r = self.radius
        ba = b - a
        baba = float(ba @ ba)
        t = np.minimum(_sphere_entry(o, d, a, r), _sphere_entry(o, d, b, r))
        if baba > 0:
            oa = o - a
            bard, baoa = d @ ba, oa @ ba
            A = baba * np.einsum("ij,ij->i", d, d) - bard * bard
            B = baba * np.einsum("ij,ij->i", d, oa) - baoa * bard
            C = baba * np.einsum("ij,ij->i", oa, oa) - baoa * baoa - r * r * baba
            h = B * B - A * C
            with np.errstate(invalid="ignore", divide="ignore"):
                ts = (-B - np.sqrt(h)) / A
            y = baoa + ts * bard
            ok = (h >= 0) & (A > _EPS * baba) & (ts > _EPS) & (y >= 0) & (y <= baba)
            t = np.minimum(t, np.where(ok, ts, np.inf))
        # A ray from inside would find the far sphere's entry inside the solid: no hit.
        return np.where(self.sdf(o) < 0, np.inf, t)

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normal (N, 3) at surface points p."""
        v = p - self._closest_on_axis(p)
        return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo, hi), m."""
        a, b = np.asarray(self.a, float), np.asarray(self.b, float)
        return np.minimum(a, b) - self.radius, np.maximum(a, b) + self.radius

    def _axis(self) -> np.ndarray:
        ba = np.subtract(self.b, self.a).astype(float)
        n = np.linalg.norm(ba)
        return ba / n if n > 0 else np.array([0.0, 0.0, 1.0])

    def mesh(self, resolution: int = 24) -> tuple[np.ndarray, np.ndarray]:
        """Mesh with its vertices on the surface: two hemispheres joined by the side."""
        r, L = self.radius, self.length
        th = np.linspace(0.0, np.pi / 2, max(2, resolution // 4) + 1)
        top = th if L > 0 else th[1:]  # a zero-length capsule is a sphere: one equator
        axial = np.r_[r * (1 - np.cos(th)), L + r + r * np.sin(top)]
        radial = np.r_[r * np.sin(th), r * np.cos(top)]
        u = self._axis()
        return _lathe(axial, radial, resolution, np.asarray(self.a, float) - r * u, u)

    def surface_samples(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) on the surface about ``spacing`` m apart (at least 8 around even
        the thinnest line), and their normals."""
        r, L = self.radius, self.length
        u = self._axis()
        e1, e2 = _perpendicular_frame(u)
        n_around = _ring_counts(2 * np.pi * r, spacing, 8)
        n_along = _ring_counts(L, spacing, 1)
        phi = np.arange(n_around) * (2 * np.pi / n_around)
        s = (np.arange(n_along) + 0.5) * (L / n_along)
        radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
        nrm_side = np.tile(radial, (n_along, 1))
        side = np.asarray(self.a) + np.repeat(s, n_around)[:, None] * u + r * nrm_side
        n_cap = _ring_counts(2 * np.pi * r * r, spacing * spacing, 4)
        hemi = _fibonacci(n_cap, 0.0)
        local = hemi[:, :1] * e1 + hemi[:, 1:2] * e2
        cap_b = local + hemi[:, 2:] * u
        cap_a = local - hemi[:, 2:] * u
        nrm = np.vstack([nrm_side, cap_a, cap_b])
        pts = np.vstack([side, np.asarray(self.a) + r * cap_a, np.asarray(self.b) + r * cap_b])
        return pts, nrm


Primitive = Cylinder | Box | HalfSpace | Sphere | Capsule
_KINDS = {c.kind: c for c in (Cylinder, Box, HalfSpace, Sphere, Capsule)}


# --------------------------------------------------------------------------------------
# Scene

THIN_EXTENT_M = 0.05
"""A structure primitive at most this thick (m) is "thin": a mooring line or chain."""
_EXPOSED_TOL_M = 1e-6  # a sample this close to another primitive touches it: not in water
_GROUND_ROLES = ("floor", "relief")


@dataclass(frozen=True)
class SurfaceSamples:
    """Points on the structure's surfaces (map frame, m): ``points`` (N, 3), outward unit
    ``normals`` (N, 3), ``primitive_id`` (N,) int64 (the scene's primitive index; its name
    is ``scene.labels[id]``) and ``thin`` (N,) bool (the point's primitive is thin)."""

    points: np.ndarray
    normals: np.ndarray
    primitive_id: np.ndarray
    thin: np.ndarray


@dataclass(frozen=True)
class Scene:
    """A union of analytic primitives. ``surface_id`` of a hit is the primitive's index.

    ``reflectivity[i]`` is primitive i's relative acoustic backscatter strength (1 for a
    steel pipe; sediment floors are weaker), used by the sonar image model. ``labels[i]``
    names what primitive i is ("mooring line", "anchor block", "floor", ...) so that an
    evaluation can report per object; by default a structure primitive is named by its
    kind and any other by its role.
    """

    name: str
    primitives: tuple[Primitive, ...]
    reflectivity: tuple[float, ...] = field(default=())
    labels: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if not self.primitives:
            raise SceneError("primitives: a scene needs at least one primitive")
        if not self.reflectivity:
            object.__setattr__(self, "reflectivity", (1.0,) * len(self.primitives))
        if len(self.reflectivity) != len(self.primitives):
            raise SceneError(
                f"reflectivity: expected {len(self.primitives)} values, got {len(self.reflectivity)}"
            )
        if not self.labels:
            default = tuple(p.kind if p.structure else p.role for p in self.primitives)
            object.__setattr__(self, "labels", default)
        if len(self.labels) != len(self.primitives):
            raise SceneError(
                f"labels: expected {len(self.primitives)} names, got {len(self.labels)}"
            )

    @property
    def primitive_names(self) -> tuple[str, ...]:
        """What each primitive is, by id (the same as ``labels``)."""
        return self.labels

    def thin_mask(self, max_extent_m: float = THIN_EXTENT_M) -> np.ndarray:
        """(n_primitives,) bool: structure primitives whose smallest extent across is at
        most ``max_extent_m`` (default 5 cm: a 4 cm mooring line is thin, a 10 cm pole is
        not). Floors, walls, the surface and relief are never thin."""
        return np.array(
            [p.structure and p.min_extent <= max_extent_m + 1e-12 for p in self.primitives],
            dtype=bool,
        )

    def surface_samples(
        self, spacing_m: float, exposed: bool = True, max_thin_extent_m: float = THIN_EXTENT_M
    ) -> SurfaceSamples:
        """Points on the surface of every structure primitive, about ``spacing_m`` apart
        (m, map frame), for evaluating a map against the truth.

        With ``exposed`` (default) only points in the water are kept: a point inside or on
        another primitive (the part of a piling in the seabed or above the water surface,
        the face of a block resting on the floor, a line's end inside its buoy) cannot be
        seen and is dropped. Thin lines get at least 8 points around their circumference.
        """
        if not (np.isfinite(spacing_m) and spacing_m > 0):
            raise SceneError(f"spacing_m: must be a positive number of metres (got {spacing_m})")
        thin = self.thin_mask(max_thin_extent_m)
        pts, nrm, ids = [], [], []
        for i in self.structure_ids:
            p, n = self.primitives[i].surface_samples(float(spacing_m))
            if exposed and len(self.primitives) > 1:
                others = np.min([q.sdf(p) for j, q in enumerate(self.primitives) if j != i], axis=0)
                keep = others > _EXPOSED_TOL_M
                p, n = p[keep], n[keep]
            pts.append(p)
            nrm.append(n)
            ids.append(np.full(len(p), i, dtype=np.int64))
        if not pts:
            z = np.zeros((0, 3))
            return SurfaceSamples(z, z.copy(), np.zeros(0, np.int64), np.zeros(0, bool))
        pid = np.concatenate(ids)
        return SurfaceSamples(np.vstack(pts), np.vstack(nrm), pid, thin[pid])

    def seabed_z(self, xy: np.ndarray) -> np.ndarray:
        """Height z (m, map frame) of the seabed -- the floor and its relief, no structure
        -- under the points ``xy`` (N, 2); -inf where there is none."""
        q = np.asarray(xy, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 2:
            raise SceneError(f"xy: expected shape (N, 2), got {q.shape}")
        ground = [p for p in self.primitives if getattr(p, "role", "") in _GROUND_ROLES]
        if not ground:
            return np.full(len(q), -np.inf)
        top = 1e4  # far above any scene: a vertical ray down from there meets the ground
        o = np.c_[q, np.full(len(q), top)]
        d = np.tile([0.0, 0.0, -1.0], (len(q), 1))
        t = np.min([p.intersect(o, d) for p in ground], axis=0)
        return top - t

    @property
    def structure_ids(self) -> np.ndarray:
        """Ids of the primitives that are structure (not floor or walls)."""
        return np.array([i for i, p in enumerate(self.primitives) if p.structure], dtype=int)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m) of ``points`` (N, 3, map frame) to the scene; < 0 inside."""
        p = _points(points)
        return np.min([prim.sdf(p) for prim in self.primitives], axis=0)

    def intersect(
        self, origins: np.ndarray, directions: np.ndarray, skip: Collection[int] = ()
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hit of rays ``origins + t * directions`` (both (N, 3), directions unit).

        Returns ``t`` (N,) in metres (inf on a miss), outward unit ``normals`` (N, 3) and
        ``surface_id`` (N,) int (-1 on a miss). Rays starting inside a solid do not hit it.
        The primitives whose ids are in ``skip`` are transparent (the sonar model renders
        thin lines separately); ids keep their meaning.
        """
        o = _points(origins, "origins")
        d = _points(directions, "directions")
        if o.shape != d.shape:
            raise SceneError(f"directions: shape {d.shape} does not match origins {o.shape}")
        n = o.shape[0]
        bad = [i for i in skip if not 0 <= int(i) < len(self.primitives)]
        if bad:
            raise SceneError(
                f"skip: primitive id {bad[0]} out of range [0, {len(self.primitives)})"
            )
        skipped = {int(i) for i in skip}
        ts = np.stack(
            [
                np.full(n, np.inf) if i in skipped else prim.intersect(o, d)
                for i, prim in enumerate(self.primitives)
            ]
        )
        ids = np.argmin(ts, axis=0)
        t = ts[ids, np.arange(n)]
        ids = np.where(np.isfinite(t), ids, -1)
        normals = np.zeros((n, 3))
        for i, prim in enumerate(self.primitives):
            sel = np.flatnonzero(ids == i)
            if sel.size:
                normals[sel] = prim.normal_at(o[sel] + t[sel, None] * d[sel])
        return t, normals, ids

    def _mesh(self, keep) -> tuple[np.ndarray, np.ndarray]:
        verts, tris, offset = [], [], 0
        for prim in self.primitives:
            if not keep(prim):
                continue
            v, t = prim.mesh()
            verts.append(v)
            tris.append(t + offset)
            offset += len(v)
        if not verts:
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32)
        return np.concatenate(verts).astype(np.float64), np.concatenate(tris).astype(np.int32)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Triangle mesh of every primitive (floor and walls clipped to their extent)."""
        return self._mesh(lambda p: True)

    def structure_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Triangle mesh of the structure alone (no floor or walls): the ground truth."""
        return self._mesh(lambda p: p.structure)

    def to_dict(self) -> dict:
        """JSON-able description (recorded in simulated logs)."""
        prims = []
        for p in self.primitives:
            d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(p).items()}
            prims.append({"kind": p.kind, **d})
        return {
            "name": self.name,
            "primitives": prims,
            "reflectivity": list(self.reflectivity),
            "labels": list(self.labels),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Scene:
        """Inverse of :meth:`to_dict`; raises :class:`SceneError` on a malformed dict."""
        try:
            prims = []
            for p in d["primitives"]:
                p = dict(p)
                kind = _KINDS[p.pop("kind")]
                prims.append(
                    kind(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in p.items()})
                )
            refl = tuple(float(r) for r in d.get("reflectivity", ()))
            labels = tuple(str(s) for s in d.get("labels", ()))  # older logs have none
            return cls(
                name=str(d["name"]), primitives=tuple(prims), reflectivity=refl, labels=labels
            )
        except (KeyError, TypeError) as e:
            raise SceneError(f"scene dict: malformed ({type(e).__name__}: {e})") from None


# --------------------------------------------------------------------------------------
# Built-in scenes
#
# Floors: the two tank replicas keep the flat floor of a test tank. The field scenes have a
# seabed that slopes (a tilted half space) with low mounds (large spheres mostly below it,
# role "relief", not structure), and the vehicle flies about 1 m above it, so the level
# horizontal sonar (20 deg vertical aperture) has the seabed in its lower beams beyond
# about 5-8 m all the way round: a field sonar image always has a floor in it.

PIPE_OD_M = 0.09
TANK_FLOOR_Z = -3.0
TANK_HALF_SIZE = (4.0, 4.0)  # tank walls at x, y = +-4 m around the structure
PIER_SEABED_Z = -5.0  # seabed depth at the pier field's centre (m); it slopes, see below
PIER_CENTER_XY = (2.5, 2.5)
# The river bed deepens away from the quay (at -x) by 2 deg, a typical river bank.
PIER_SEABED_GRADIENT = (-math.tan(math.radians(2.0)), 0.0)  # dz/dx, dz/dy
PIER_PILING_OD_M = 0.35
# The junction of two piers: three pilings along each pier, sharing the corner row.
PIER_PILINGS_XY = ((0.0, 0.0), (2.5, 0.0), (5.0, 0.0), (0.0, 2.5), (0.0, 5.0), (2.5, 2.5))
# Mounds (centre xy, sphere radius, height above the plane), m: between the pilings and
# the vehicle's loop, at least 1 m clear of every piling.
PIER_MOUNDS = (((5.5, 5.5), 4.0, 0.35), ((-3.5, 1.5), 3.0, 0.25), ((3.5, -3.0), 3.5, 0.3))
MOORING_SEABED_Z = -7.0  # seabed depth at the mooring field's centre (0, 0), m
# A 3 deg slope deepening to +x with a slight cross slope.
MOORING_SEABED_GRADIENT = (-math.tan(math.radians(3.0)), math.tan(math.radians(1.0)))
# Moorings: anchor block centre xy and size (m), line diameter (m), buoy xy offset from the
# anchor (the current leans the lines), buoy centre depth and diameter (m).
MOORINGS = (
    ((0.0, 0.0), (0.5, 0.5, 0.3), 0.03, (0.6, 0.3), 2.5, 1.0),
    ((2.5, 2.0), (0.35, 0.35, 0.25), 0.05, (0.3, 0.3), 4.0, 0.5),
    ((-2.0, 2.5), (0.25, 0.25, 0.2), 0.015, (0.1, 0.1), 5.0, 0.3),
    ((1.5, -2.5), (0.3, 0.3, 0.25), 0.02, (0.2, 0.15), 3.5, 0.4),
)
MOORING_MOUNDS = (((4.5, -3.5), 3.0, 0.3), ((-4.5, -2.5), 4.0, 0.4), ((0.5, 4.5), 2.5, 0.25))
REFLECTIVITY_STRUCTURE = 1.0
REFLECTIVITY_ROPE = 0.5  # synthetic rope scatters less than steel (chain, plate, pipe)
REFLECTIVITY_FLOOR = 0.35
REFLECTIVITY_WALL = 0.6
REFLECTIVITY_SURFACE = 0.3  # the water surface seen from below
SCENE_NAMES = ("piling", "bop", "pier", "mooring")


@dataclass(frozen=True)
class _Seabed:
    """A planar seabed ``z = z0 + g . (xy - center)`` (m, map frame)."""

    center: tuple[float, float]
    z0: float
    gradient: tuple[float, float]

    def z(self, x: float, y: float) -> float:
        gx, gy = self.gradient
        return self.z0 + gx * (x - self.center[0]) + gy * (y - self.center[1])

    def lowest_under(self, x: float, y: float, half_width: float) -> float:
        """Lowest seabed height within ``half_width`` (m) of (x, y) in plan view: a solid
        standing there reaches down to it, so no gap opens under its low side."""
        return self.z(x, y) - half_width * math.hypot(*self.gradient)

    def halfspace(self, ext: tuple) -> HalfSpace:
        gx, gy = self.gradient
        norm = math.sqrt(1.0 + gx * gx + gy * gy)
        nrm = (-gx / norm, -gy / norm, 1.0 / norm)
        offset = (self.z0 - gx * self.center[0] - gy * self.center[1]) / norm
        return HalfSpace(nrm, offset, ext, "floor")

    def mound(self, xy: tuple[float, float], radius: float, height: float) -> Sphere:
        """A low mound: a sphere of ``radius`` whose top is ``height`` above the plane."""
        return Sphere(
            (xy[0], xy[1], self.z(*xy) + height - radius), radius, structure=False, role="relief"
        )


def structure_center(scene: Scene) -> np.ndarray:
    """Centre of the bounding box of the scene's structure (m, map frame)."""
    boxes = [p.bounds() for p in scene.primitives if p.structure]
    if not boxes:
        raise SceneError(f"scene {scene.name!r}: has no structure (only floor and walls)")
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return 0.5 * (lo + hi)


def _mooring_field(seabed: _Seabed) -> list[tuple[Primitive, float, str]]:
    """Moorings (anchor block, line, buoy) and debris on the floor, with reflectivities and
    labels. Lines end at their buoy's centre and at the top of their anchor block."""
    out: list[tuple[Primitive, float, str]] = []
    for (ax, ay), size, line_d, (bx, by), buoy_depth, buoy_d in MOORINGS:
        bottom = seabed.lowest_under(ax, ay, 0.5 * math.hypot(size[0], size[1]))
        top = bottom + size[2]
        out.append(
            (Box((ax, ay, bottom + size[2] / 2), size), REFLECTIVITY_STRUCTURE, "anchor block")
        )
        buoy = (ax + bx, ay + by, -buoy_depth)
        chain = line_d >= 0.045  # the thickest is a steel chain, the others rope
        label, refl = (
            ("mooring chain", REFLECTIVITY_STRUCTURE)
            if chain
            else ("mooring line", REFLECTIVITY_ROPE)
        )
        out.append((Capsule((ax, ay, top), buoy, line_d / 2), refl, label))
        out.append((Sphere(buoy, buoy_d / 2, role="buoy"), REFLECTIVITY_STRUCTURE, "buoy"))

    def on_floor(x: float, y: float, r: float) -> tuple[float, float, float]:
        # Bedded 1 cm into the sediment, as debris settles.
        return (x, y, seabed.z(x, y) + r - 0.01)

    crate = (0.6, 0.4, 0.4)
    cz = seabed.lowest_under(-1.5, -1.5, 0.5 * math.hypot(crate[0], crate[1])) + crate[2] / 2
    out.append((Box((-1.5, -1.5, cz), crate), REFLECTIVITY_STRUCTURE, "crate"))
    bz = seabed.lowest_under(-0.5, 1.5, 0.1 * math.sqrt(2)) + 0.1
    out.append((Box((-0.5, 1.5, bz), (0.2, 0.2, 0.2)), REFLECTIVITY_STRUCTURE, "block"))
    # A 10 cm pole leaning 15 deg, its foot in the sediment.
    foot = (-3.0, -0.5, seabed.z(-3.0, -0.5) - 0.1)
    out.append((Capsule(foot, (-2.6, -0.1, foot[2] + 2.0), 0.05), REFLECTIVITY_STRUCTURE, "pole"))
    # A short 15 cm pipe and a 4 cm chain lying on the floor (a plane holds the segment).
    out.append(
        (Capsule(on_floor(0.8, 1.2, 0.075), on_floor(1.8, 0.8, 0.075), 0.075),
         REFLECTIVITY_STRUCTURE, "pipe")
    )  # fmt: skip
    out.append(
        (Capsule(on_floor(2.7, 1.6, 0.02), on_floor(3.6, -0.6, 0.02), 0.02),
         REFLECTIVITY_STRUCTURE, "ground chain")
    )  # fmt: skip
    return out


def make_scene(name: str, floor: bool = True, walls: bool = False, surface: bool = True) -> Scene:
    """A built-in scene (``SCENE_NAMES``), with optional floor (seabed), walls (tank walls,
    or a quay wall behind the pier field; the open-water mooring field has none) and water
    surface (z = 0, the air above it a solid for sound: the vertical sonar sees it, and it
    bounds the water).

    * ``piling``, ``bop``: the paper's tank replicas, flat tank floor 3 m down.
    * ``pier``: six 35 cm pilings on a river bed 5 m down at the field centre, sloping 2 deg
      (deeper away from the quay), with three low mounds.
    * ``mooring``: a mooring field 7 m down on a 3 deg slope with mounds: four moorings
      (anchor blocks 25-50 cm, lines 1.5-5 cm in diameter, buoys 0.3-1 m at 2.5-5 m
      depth) and debris on the floor -- a crate, a 20 cm block, a leaning 10 cm pole, a
      15 cm pipe and a 4 cm chain lying on the seabed.
    """
    items: list[tuple[Primitive, float, str]] = []
    seabed: _Seabed | None = None
    if name == "piling":
        items.append(
            (Cylinder((0.0, 0.0), PIPE_OD_M / 2, TANK_FLOOR_Z, 0.0), REFLECTIVITY_STRUCTURE, "pipe")
        )
        floor_z, (hx, hy), center = TANK_FLOOR_Z, TANK_HALF_SIZE, (0.0, 0.0)
    elif name == "bop":
        pipe_bottom = TANK_FLOOR_Z
        cyl = Cylinder((0.0, 0.0), PIPE_OD_M / 2, pipe_bottom, pipe_bottom + 2.2)
        items.append((cyl, REFLECTIVITY_STRUCTURE, "pipe"))
        box = Box((0.0, 0.0, pipe_bottom + 1.2), (0.82, 0.82, 0.45))
        items.append((box, REFLECTIVITY_STRUCTURE, "box"))
        floor_z, (hx, hy), center = TANK_FLOOR_Z, TANK_HALF_SIZE, (0.0, 0.0)
    elif name == "pier":
        seabed = _Seabed(PIER_CENTER_XY, PIER_SEABED_Z, PIER_SEABED_GRADIENT)
        r = PIER_PILING_OD_M / 2
        for x, y in PIER_PILINGS_XY:
            cyl = Cylinder((x, y), r, seabed.lowest_under(x, y, r), 0.0)
            items.append((cyl, REFLECTIVITY_STRUCTURE, "piling"))
        floor_z, (hx, hy), center = PIER_SEABED_Z, (15.0, 15.0), PIER_CENTER_XY
        mounds = PIER_MOUNDS
    elif name == "mooring":
        seabed = _Seabed((0.0, 0.0), MOORING_SEABED_Z, MOORING_SEABED_GRADIENT)
        items += _mooring_field(seabed)
        floor_z, (hx, hy), center = MOORING_SEABED_Z, (15.0, 15.0), (0.0, 0.0)
        mounds = MOORING_MOUNDS
    else:
        raise SceneError(f"scene: unknown scene {name!r}; choose one of {list(SCENE_NAMES)}")
    cx, cy = center
    if seabed is not None:
        # The floor mesh spans the extent at the plane's own heights: its z range is loose.
        z_lo = min(seabed.z(cx + sx * hx, cy + sy * hy) for sx in (-1, 1) for sy in (-1, 1))
        ext = (cx - hx, cx + hx, cy - hy, cy + hy, z_lo, 1.0)
    else:
        ext = (cx - hx, cx + hx, cy - hy, cy + hy, floor_z, 1.0)
    if floor:
        if seabed is None:
            items.append(
                (HalfSpace((0.0, 0.0, 1.0), floor_z, ext, "floor"), REFLECTIVITY_FLOOR, "floor")
            )
        else:
            items.append((seabed.halfspace(ext), REFLECTIVITY_FLOOR, "floor"))
            for xy, radius, height in mounds:
                items.append((seabed.mound(xy, radius, height), REFLECTIVITY_FLOOR, "mound"))
    if surface:
        items.append(
            (HalfSpace((0.0, 0.0, -1.0), 0.0, ext, "surface"), REFLECTIVITY_SURFACE, "surface")
        )
    if walls:
        if name == "pier":
            # The quay wall the two piers run out from, behind the pier field.
            wall_x = cx - 12.5
            items.append(
                (HalfSpace((1.0, 0.0, 0.0), wall_x, ext, "wall"), REFLECTIVITY_WALL, "wall")
            )
        elif name != "mooring":
            for nrm, off in (
                ((1.0, 0.0, 0.0), cx - hx),
                ((-1.0, 0.0, 0.0), -(cx + hx)),
                ((0.0, 1.0, 0.0), cy - hy),
                ((0.0, -1.0, 0.0), -(cy + hy)),
            ):
                items.append((HalfSpace(nrm, off, ext, "wall"), REFLECTIVITY_WALL, "wall"))
    prims, refl, labels = zip(*items, strict=True)
    return Scene(name=name, primitives=prims, reflectivity=refl, labels=labels)
