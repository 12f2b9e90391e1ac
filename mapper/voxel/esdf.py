"""A Euclidean distance field over the occupied voxels: O(1) nearest-obstacle lookups.

Built once per map version (the map caches it beside the exact KD-tree index) with
``scipy.ndimage.distance_transform_edt(..., return_indices=True)``: for every voxel of a
dense grid covering the obstacle voxels' key box padded by ``R = reach / resolution``
voxels (plus one layer), the grid stores the integer vector (3 x int8, voxel units) to the
centre of its nearest obstacle voxel, or a sentinel when that centre is more than ``R``
voxels away (``R <= 127``).

Memory: ``4 bytes x nx x ny x nz`` for the stored field (three int8 offsets and a pad
byte, gathered as one int32: 3x fewer cache misses than three int8 grids; e.g. 647 MB for a
110 x 110 m terrain at 0.10 m with a 5 m reach). A grid above ``max_bytes`` is not built and every
query goes to the exact path. The transform runs in x-slabs with an ``R``-voxel halo, so
the transient working set (input int8 + scipy's int32 feature transform, 13 B/voxel) stays
within ``build_bytes`` (default 768 MB; at least one slab). Measured on a 1.25 M-voxel
terrain at 0.10 m: 31 CPU s to build, 647 MB (benchmarks/voxel_map.py).

Query at a point p: the candidates are the nearest obstacles stored at the 8 voxel centres
around p (the dual cell, which contains p's own voxel) or at p's 27-neighbourhood; the
answer is the exact float64 distance from p to the best candidate centre. Batches of
at least 40 k points are split over two threads (NumPy releases the GIL).

Error bound. Let c be the centre of p's own voxel (|p - c| <= h, the half-diagonal
``sqrt(3)/2 * resolution``), n_c its stored nearest obstacle and n* p's true nearest. Then
|p - n_c| <= |p - c| + |c - n_c| <= |p - c| + |c - n*| <= 2 |p - c| + |p - n*|, and the
answer is the minimum over a candidate set containing n_c, an actual obstacle centre:
``d* <= d_field <= d* + 2 h = d* + sqrt(3) * resolution``. More candidates make the answer
exact far more often (measured in the tests), not the worst case smaller.

Points whose own voxel holds the sentinel (or lies outside the grid) are at least
``R * resolution - h`` from every obstacle: they are capped when ``max_distance`` does not
exceed that, otherwise answered by the caller's exact fallback.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import ndimage

from mapper.voxel.threads import THREADS, run_parts

_SENTINEL = -128
_MAX_REACH_VOXELS = 127
_MIN_SPLIT = 20_000  # rows per thread below which one thread answers the batch
# candidate offsets around the query
_DUAL8 = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(-1, 3)
_N27 = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)

ExactFallback = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray, np.ndarray]]


class DistanceField:
    """Nearest obstacle voxel centre for every voxel within ``reach`` m of an obstacle.

    ``keys`` (M, 3) int voxel coordinates of the obstacle voxels, ``resolution`` (m),
    ``reach`` (m, rounded down to whole voxels, at most 127 voxels), ``max_bytes`` bounds the
    stored field, ``build_bytes`` the transient memory of one slab of the transform.
    """

    def __init__(
        self,
        keys: np.ndarray,
        resolution: float,
        reach: float,
        max_bytes: int = 1 << 30,
        build_bytes: int = 768 << 20,
    ) -> None:
        self.resolution = float(resolution)
        self.R = int(min(max(np.floor(reach / resolution + 1e-9), 1), _MAX_REACH_VOXELS))
        self.reach = self.R * self.resolution
        self.half_diag = 0.5 * np.sqrt(3.0) * self.resolution
        self.n_obstacles = int(len(keys))
        self.lo = np.zeros(3, np.int64)
        self.shape = np.zeros(3, np.int64)
        self.field: np.ndarray | None = None  # (nx, ny, nz) int32 = 4 x int8 offsets
        self.too_large = False
        self.build_s = 0.0
        if self.n_obstacles == 0:
            return
        keys = np.asarray(keys, np.int64)
        pad = self.R + 1
        self.lo = keys.min(axis=0) - pad
        self.shape = keys.max(axis=0) + pad - self.lo + 1
        if 4 * int(np.prod(self.shape)) > max_bytes:
            self.too_large = True
            return
        self._build(keys - self.lo, build_bytes)

    @property
    def nbytes(self) -> int:
        return 0 if self.field is None else int(self.field.nbytes)

    @property
    def available(self) -> bool:
        """Whether the field answers queries (False: above ``max_bytes``)."""
        return self.field is not None or self.n_obstacles == 0

    def _build(self, rel: np.ndarray, build_bytes: int) -> None:
        nx, ny, nz = (int(s) for s in self.shape)
        R = self.R
        # (nx, ny, nz, 4) int8: offsets x, y, z and a zero byte, gathered as one int32
        out = np.zeros((nx, ny, nz, 4), np.int8)
        order = np.argsort(rel[:, 0], kind="stable")
        starts = np.concatenate([[0], np.cumsum(np.bincount(rel[:, 0], minlength=nx))])
        per_x = 13 * ny * nz  # int8 input + (3, ...) int32 feature transform per x layer
        # (plus the int32 squared distances of the output slab)
        chunk = max(1, build_bytes // per_x - 2 * R)
        grids = (
            None,
            np.arange(ny, dtype=np.int32)[:, None],
            np.arange(nz, dtype=np.int32)[None, :],
        )
        for x0 in range(0, nx, chunk):
            x1 = min(nx, x0 + chunk)
            a, b = max(0, x0 - R), min(nx, x1 + R)
            sel = rel[order[starts[a] : starts[b]]]
            if len(sel) == 0:
                out[x0:x1, ..., 0] = _SENTINEL
                continue
            free = np.ones((b - a, ny, nz), np.int8)
            free[sel[:, 0] - a, sel[:, 1], sel[:, 2]] = 0
            ft = ndimage.distance_transform_edt(free, return_distances=False, return_indices=True)
            del free
            ft = ft[:, x0 - a : x1 - a]
            d2 = np.zeros(ft.shape[1:], np.int32)
            for ax in range(3):
                g = (
                    np.arange(x0 - a, x1 - a, dtype=np.int32)[:, None, None]
                    if ax == 0
                    else grids[ax]
                )
                dv = ft[ax]
                dv -= g
                d2 += dv * dv
                out[x0:x1, ..., ax] = dv
            del ft
            out[x0:x1, ..., 0][d2 > R * R] = _SENTINEL
        self.field = out.view(np.int32)[..., 0]

    def query(
        self,
        points: np.ndarray,
        max_distance: float,
        exact: ExactFallback | None = None,
        neighbourhood: int = 8,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (N,) m, unit gradient (N, 3) away from the obstacle and the obstacle
        voxel centre (N, 3) for map-frame points (N, 3) float64. Beyond ``max_distance``:
        the distance is ``max_distance``, the gradient 0 and the centre NaN. Rows the field
        cannot decide (outside its reach while ``max_distance`` exceeds it, or every row if
        the field was not built) go to ``exact(points, max_distance)``.
        ``neighbourhood``: 1 (own voxel), 8 (dual cell) or 27 candidates."""
        if neighbourhood not in (1, 8, 27):
            raise ValueError(f"neighbourhood: expected 1, 8 or 27, got {neighbourhood}")
        n = len(points)
        if n == 0 or self.n_obstacles == 0:
            return np.full(n, max_distance, np.float64), np.zeros((n, 3)), np.full((n, 3), np.nan)
        if self.field is None:
            return _call_exact(exact, points, max_distance)
        # NumPy's gathers and arithmetic release the GIL: the parts run on two cores
        outs = run_parts(
            lambda part: self._lookup(part, max_distance, neighbourhood),
            np.array_split(points, THREADS if n >= 2 * _MIN_SPLIT else 1),
        )
        dist, grad, nearest, near = (np.concatenate(x) for x in zip(*outs, strict=True))
        far_rows = np.flatnonzero(~near)
        if len(far_rows) and max_distance > self.reach - self.half_diag:
            d_f, g_f, n_f = _call_exact(exact, points[far_rows], max_distance)
            dist[far_rows], grad[far_rows], nearest[far_rows] = d_f, g_f, n_f
        return dist, grad, nearest

    def _lookup(self, points: np.ndarray, max_distance: float, neighbourhood: int):
        """Field answers for points (n, 3) and whether each row's own voxel was near."""
        n = len(points)
        res = self.resolution
        shp = self.shape
        q = points / res - self.lo  # continuous grid coordinates (voxel units)
        # Points outside the grid are clipped onto its outer layer, which holds the
        # sentinel (R + 1 voxels from every obstacle): they come out as "far".
        own = np.floor(q).astype(np.int64)
        np.clip(own, 0, shp - 1, out=own)
        fl = self.field.reshape(-1)
        own_off = np.take(fl, (own[:, 0] * shp[1] + own[:, 1]) * shp[2] + own[:, 2])
        own_off = own_off.view(np.int8).reshape(n, 4)
        near = own_off[:, 0] != _SENTINEL
        if neighbourhood == 1:
            ck = own + own_off[:, :3]
        else:
            # A near own voxel is within R of an obstacle, so it is not in the grid's outer
            # layer and all its candidate voxels lie inside the grid; far rows read clipped
            # garbage that is discarded below.
            if neighbourhood == 8:
                base = np.floor(q - 0.5).astype(np.int64)
                offs = _DUAL8
                np.clip(base, 0, shp - 2, out=base)
            else:
                base = np.clip(own, 1, shp - 2)
                offs = _N27 + 1
                base -= 1
            step = (offs[:, 0] * shp[1] + offs[:, 1]) * shp[2] + offs[:, 2]
            cf = ((base[:, 0] * shp[1] + base[:, 1]) * shp[2] + base[:, 2])[:, None] + step
            o4 = np.take(fl, cf).view(np.int8).reshape(n, len(offs), 4)
            rel = (base - q + 0.5).astype(np.float32)  # (n, 3): base centre minus query
            offs32 = offs.astype(np.float32)
            d2 = None
            for ax in range(3):
                # candidate centre minus the query along this axis (voxel units)
                c = rel[:, ax, None] + offs32[:, ax]
                c += o4[..., ax]
                c *= c
                d2 = c if d2 is None else d2 + c
            d2[o4[..., 0] == _SENTINEL] = np.inf
            best = np.argmin(d2, axis=1)
            ck = base + offs[best] + o4[np.arange(n), best, :3]
        cand = (ck + self.lo + 0.5) * res
        diff = points - cand
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        ok = near & (d <= max_distance)
        dist = np.where(ok, d, max_distance)
        nearest = np.where(ok[:, None], cand, np.nan)
        pos = ok & (d > 0)
        grad = np.where(pos[:, None], diff / np.where(pos, d, 1.0)[:, None], 0.0)
        return dist, grad, nearest, near


def _call_exact(exact: ExactFallback | None, points: np.ndarray, max_distance: float):
    if exact is None:
        raise ValueError("exact: the distance field needs an exact fallback for these points")
    return exact(points, max_distance)
