"""Analytic scenes for the simulator: unions of primitives with an exact signed distance,
exact ray intersection and a triangle-mesh export.

Map frame: z up, the water surface at z = 0, depth = -z. Every primitive is a solid; the
scene is their union. Signed distances are negative inside a solid. Outside all solids
(in the water, where sensors live) the union's distance ``min_i sdf_i`` is exact; inside
overlapping solids it is the usual lower bound.

The three built-in scenes follow McConnell, Martin & Englot, "Fusing Concurrent Orthogonal
Wide-aperture Sonar Images for Dense Underwater 3D Reconstruction" (IROS 2020):

* ``piling``: one 9 cm OD vertical piling in a test tank;
* ``bop``: the blowout-preventer mock-up, a 9 cm OD pipe through an 82 x 82 x 45 cm box
  whose centre is 1.2 m above the pipe's bottom;
* ``pier``: six pier pilings at the junction of two piers, on a river bed.

Pilings stand on the floor and end at the water surface: the part above water is invisible
to sonar, so the structure mesh (the ground truth for evaluation) is the submerged part.
The optional water surface (z = 0) is a half space of air, which reflects sound: the
vertical sonar sees it.
"""

from __future__ import annotations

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


Primitive = Cylinder | Box | HalfSpace
_KINDS = {c.kind: c for c in (Cylinder, Box, HalfSpace)}


# --------------------------------------------------------------------------------------
# Scene


@dataclass(frozen=True)
class Scene:
    """A union of analytic primitives. ``surface_id`` of a hit is the primitive's index.

    ``reflectivity[i]`` is primitive i's relative acoustic backscatter strength (1 for a
    steel pipe; sediment floors are weaker), used by the sonar image model.
    """

    name: str
    primitives: tuple[Primitive, ...]
    reflectivity: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if not self.primitives:
            raise SceneError("primitives: a scene needs at least one primitive")
        if not self.reflectivity:
            object.__setattr__(self, "reflectivity", (1.0,) * len(self.primitives))
        if len(self.reflectivity) != len(self.primitives):
            raise SceneError(
                f"reflectivity: expected {len(self.primitives)} values, got {len(self.reflectivity)}"
            )

    @property
    def structure_ids(self) -> np.ndarray:
        """Ids of the primitives that are structure (not floor or walls)."""
        return np.array([i for i, p in enumerate(self.primitives) if p.structure], dtype=int)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m) of ``points`` (N, 3, map frame) to the scene; < 0 inside."""
        p = _points(points)
        return np.min([prim.sdf(p) for prim in self.primitives], axis=0)

    def intersect(
        self, origins: np.ndarray, directions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hit of rays ``origins + t * directions`` (both (N, 3), directions unit).

        Returns ``t`` (N,) in metres (inf on a miss), outward unit ``normals`` (N, 3) and
        ``surface_id`` (N,) int (-1 on a miss). Rays starting inside a solid do not hit it.
        """
        o = _points(origins, "origins")
        d = _points(directions, "directions")
        if o.shape != d.shape:
            raise SceneError(f"directions: shape {d.shape} does not match origins {o.shape}")
        n = o.shape[0]
        ts = np.stack([prim.intersect(o, d) for prim in self.primitives])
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
        return {"name": self.name, "primitives": prims, "reflectivity": list(self.reflectivity)}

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
            return cls(name=str(d["name"]), primitives=tuple(prims), reflectivity=refl)
        except (KeyError, TypeError) as e:
            raise SceneError(f"scene dict: malformed ({type(e).__name__}: {e})") from None


# --------------------------------------------------------------------------------------
# Built-in scenes

PIPE_OD_M = 0.09
TANK_FLOOR_Z = -3.0
TANK_HALF_SIZE = (4.0, 4.0)  # tank walls at x, y = +-4 m around the structure
PIER_SEABED_Z = -5.0
PIER_PILING_OD_M = 0.35
# The junction of two piers: three pilings along each pier, sharing the corner row.
PIER_PILINGS_XY = ((0.0, 0.0), (2.5, 0.0), (5.0, 0.0), (0.0, 2.5), (0.0, 5.0), (2.5, 2.5))
REFLECTIVITY_STRUCTURE = 1.0
REFLECTIVITY_FLOOR = 0.35
REFLECTIVITY_WALL = 0.6
REFLECTIVITY_SURFACE = 0.3  # the water surface seen from below
SCENE_NAMES = ("piling", "bop", "pier")


def structure_center(scene: Scene) -> np.ndarray:
    """Centre of the bounding box of the scene's structure (m, map frame)."""
    boxes = [p.bounds() for p in scene.primitives if p.structure]
    if not boxes:
        raise SceneError(f"scene {scene.name!r}: has no structure (only floor and walls)")
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return 0.5 * (lo + hi)


def make_scene(name: str, floor: bool = True, walls: bool = False, surface: bool = True) -> Scene:
    """A built-in scene: ``"piling"``, ``"bop"`` or ``"pier"``, with optional floor (seabed),
    walls (tank walls, or a quay wall behind the pier field) and water surface (z = 0, the
    air above it a solid for sound: the vertical sonar sees it, and it bounds the water)."""
    prims: list[Primitive] = []
    refl: list[float] = []
    if name == "piling":
        prims.append(Cylinder((0.0, 0.0), PIPE_OD_M / 2, TANK_FLOOR_Z, 0.0))
        refl.append(REFLECTIVITY_STRUCTURE)
        floor_z, (hx, hy), center = TANK_FLOOR_Z, TANK_HALF_SIZE, (0.0, 0.0)
    elif name == "bop":
        pipe_bottom = TANK_FLOOR_Z
        prims.append(Cylinder((0.0, 0.0), PIPE_OD_M / 2, pipe_bottom, pipe_bottom + 2.2))
        prims.append(Box((0.0, 0.0, pipe_bottom + 1.2), (0.82, 0.82, 0.45)))
        refl += [REFLECTIVITY_STRUCTURE, REFLECTIVITY_STRUCTURE]
        floor_z, (hx, hy), center = TANK_FLOOR_Z, TANK_HALF_SIZE, (0.0, 0.0)
    elif name == "pier":
        for xy in PIER_PILINGS_XY:
            prims.append(Cylinder(xy, PIER_PILING_OD_M / 2, PIER_SEABED_Z, 0.0))
            refl.append(REFLECTIVITY_STRUCTURE)
        floor_z, (hx, hy), center = PIER_SEABED_Z, (15.0, 15.0), (2.5, 2.5)
    else:
        raise SceneError(f"scene: unknown scene {name!r}; choose one of {list(SCENE_NAMES)}")
    cx, cy = center
    ext = (cx - hx, cx + hx, cy - hy, cy + hy, floor_z, 1.0)
    if floor:
        prims.append(HalfSpace((0.0, 0.0, 1.0), floor_z, ext, "floor"))
        refl.append(REFLECTIVITY_FLOOR)
    if surface:
        prims.append(HalfSpace((0.0, 0.0, -1.0), 0.0, ext, "surface"))
        refl.append(REFLECTIVITY_SURFACE)
    if walls:
        if name == "pier":
            # The quay wall the two piers run out from, behind the pier field.
            wall_x = cx - 12.5
            prims.append(HalfSpace((1.0, 0.0, 0.0), wall_x, ext, "wall"))
            refl.append(REFLECTIVITY_WALL)
        else:
            for nrm, off in (
                ((1.0, 0.0, 0.0), cx - hx),
                ((-1.0, 0.0, 0.0), -(cx + hx)),
                ((0.0, 1.0, 0.0), cy - hy),
                ((0.0, -1.0, 0.0), -(cy + hy)),
            ):
                prims.append(HalfSpace(nrm, off, ext, "wall"))
                refl.append(REFLECTIVITY_WALL)
    return Scene(name=name, primitives=tuple(prims), reflectivity=tuple(refl))
