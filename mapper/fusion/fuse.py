"""The per-frame algorithm object: one concurrent image pair -> one fused 3D cloud.

Pipeline (paper Fig. 3): CFAR on both images -> features inside the companion's aperture
-> DBSCAN per image -> cluster association -> bijective feature association -> fused points
p = ((R_h + R_v) / 2, theta_h, phi_v) by Eq. 1 in the horizontal sonar frame -> body frame.
Pure: no I/O, no state between frames (the fast mode's random candidates are seeded by the
object's seed and the frame stamp, so a frame always gives the same cloud).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from mapper.fusion.cfar import cfar_detect
from mapper.fusion.cfar_scan import SCAN_DETECTORS, scan_image
from mapper.fusion.cluster_association import associate_clusters, cluster_descriptors
from mapper.fusion.clustering import cluster_two_images
from mapper.fusion.config import FusionConfig, FusionError
from mapper.fusion.consistency import consistent_matches, unambiguous_elevations
from mapper.fusion.feature_association import (
    bijective_match,
    candidate_edges,
    normalised_descriptors,
)
from mapper.fusion.features import extract_features
from mapper.fusion.free_space import beam_detections, merge_gap_rows
from mapper.fusion.gates import estimate_noise_floor
from mapper.fusion.overlap import (
    ImageOverlap,
    OverlapGeometry,
    check_overlap,
    compute_overlap,
    polar_points,
    refine_vertical,
)
from mapper.rig import Rig
from mapper.sonar import PolarImage, SonarPair
from mapper.transforms import apply


@dataclass(frozen=True)
class FusedCloud:
    """The fused cloud of one image pair.

    ``points`` are in the BODY frame, ``points_sonar`` in the horizontal sonar frame (m).
    ``intensity`` is the mean raw intensity of the two matched features, ``cost`` the
    normalised match cost (Eq. 11), ``cluster_h`` / ``cluster_v`` the DBSCAN labels of the
    two features (-1 without clustering). ``first_return_h`` / ``_v`` give each beam's
    nearest detection over the whole image (m, +inf where the beam saw nothing), and
    ``detections_h`` / ``_v`` every detection as runs ``[beam, r_lo, r_hi]`` (K, 3), for
    the map's free space. ``rejected`` counts matches the consistency checks dropped.
    """

    stamp: float
    points: np.ndarray
    points_sonar: np.ndarray
    intensity: np.ndarray
    cost: np.ndarray
    cluster_h: np.ndarray
    cluster_v: np.ndarray
    first_return_h: np.ndarray
    first_return_v: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)
    detections_h: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    detections_v: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    rejected: int = 0

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _empty_cloud(stamp, detected_h, detected_v, timings) -> FusedCloud:
    (fr_h, runs_h), (fr_v, runs_v) = detected_h, detected_v
    z3 = np.zeros((0, 3))
    return FusedCloud(
        stamp=float(stamp),
        points=z3,
        points_sonar=z3.copy(),
        intensity=np.zeros(0, np.float32),
        cost=np.zeros(0, np.float32),
        cluster_h=np.zeros(0, np.int32),
        cluster_v=np.zeros(0, np.int32),
        first_return_h=fr_h,
        first_return_v=fr_v,
        timings_ms=timings,
        detections_h=runs_h,
        detections_v=runs_v,
    )


def _grey_levels(image: PolarImage, which: str) -> np.ndarray:
    """The image's grey levels, checked: uint8 as they are (the compiled stages read them
    directly: a float32 copy of each image cost 0.1-0.2 ms), else float32."""
    x = image.intensities
    if not isinstance(x, np.ndarray) or x.ndim != 2:
        raise FusionError(f"pair.{which}.intensities: expected a 2-D array")
    if x.dtype == np.uint8:
        return x
    if x.dtype != np.float32:
        raise FusionError(f"pair.{which}.intensities: dtype must be uint8 or float32 ({x.dtype})")
    if not np.isfinite(x).all():
        raise FusionError(f"pair.{which}.intensities: contains NaN or inf; clean the image first")
    return x


_RUN_MERGE_M = 0.1  # detections of one beam this close form one run (about a voxel)


@dataclass(frozen=True)
class _Rows:
    """Per-geometry constants of one image's range bins, cached with the overlap (a median
    and a search over the bins cost more than some stages of a frame)."""

    blank: int  # ring-down rows (nearer than blanking_m)
    merge_gap: int  # empty rows between two detections that still make one run
    bin_m: float  # median bin width (m)

    @classmethod
    def of(cls, ranges: np.ndarray, config: FusionConfig) -> _Rows:
        return cls(
            int(np.searchsorted(ranges, config.blanking_m)),
            merge_gap_rows(ranges, _RUN_MERGE_M),
            float(np.median(np.diff(ranges))) if len(ranges) > 1 else math.nan,
        )


class OrthogonalFusion:
    """Orthogonal sonar fusion after McConnell, Martin & Englot (IROS 2020)."""

    def __init__(self, rig: Rig, config: FusionConfig | None = None, seed: int = 0) -> None:
        if not isinstance(rig, Rig):
            raise FusionError(f"rig: expected a mapper.rig.Rig, got {type(rig).__name__}")
        config = FusionConfig() if config is None else config
        if not isinstance(config, FusionConfig):
            raise FusionError(f"config: expected a FusionConfig, got {type(config).__name__}")
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise FusionError(f"seed: must be a non-negative integer (got {seed!r})")
        self.rig = rig
        self.config = config
        self.seed = int(seed)
        self.T_body_h = rig.T_body_horizontal
        self.T_body_v = rig.T_body_vertical
        self._geom_key: tuple | None = None
        self._geom: OverlapGeometry | None = None
        self._rows: tuple[_Rows, _Rows] | None = None

    # ------------------------------------------------------------------
    def geometry(self, pair: SonarPair) -> OverlapGeometry:
        """Overlap masks and alignment maps for this pair's image geometry (cached)."""
        h, v = pair.horizontal, pair.vertical
        key = (
            h.ranges.tobytes(),
            h.bearings.tobytes(),
            float(h.vertical_aperture),
            v.ranges.tobytes(),
            v.bearings.tobytes(),
            float(v.vertical_aperture),
        )
        if key != self._geom_key:
            self._geom = compute_overlap(h, v, self.T_body_h, self.T_body_v)
            self._rows = (_Rows.of(h.ranges, self.config), _Rows.of(v.ranges, self.config))
            self._geom_key = key
        return self._geom

    def _detect(self, x: np.ndarray, ovl: ImageOverlap, ranges: np.ndarray, rows: _Rows):
        """Detections inside ``mask`` as (rows, cols), each beam's first return (m) and
        every detection at the first-return gate as runs (:func:`beam_detections`).

        Features need CFAR and the feature gate; the first return (free-space carving) uses
        the same CFAR with the lower first-return gate, so that a weak real surface still
        ends the free space. ``gate="noise"`` (default): the gates are SNRs over this
        image's own noise floor and CFAR runs on the SNR scale (:mod:`mapper.fusion.gates`),
        so a change of display gain changes nothing; ``gate="absolute"``: raw grey levels.
        The whole image is tested once (the map needs every detection), by the compiled
        :func:`~mapper.fusion.cfar_scan.scan_image` for 1-D CA/SOCA/GOCA and by
        :func:`cfar_detect` otherwise; the features are its detections inside the overlap
        above the feature gate.
        """
        c = self.config
        args = (c.detector, c.train, c.guard, c.pfa)
        if c.gate == "noise":
            nf = estimate_noise_floor(
                x, c.db_per_count, c.snr_floor_db, c.noise_tile, c.noise_quantile
            )
            # Gates in grey levels of this image (x > g  <=>  SNR above the gate), for
            # picking candidates; the CFAR itself sees the SNR scale.
            g_feat = nf.grey_level(c.min_snr_db)
            g_fr = nf.first_return_gate(c.first_return_min_snr_db)
            transform, snr = nf.to_snr, nf.snr_scale()
        else:
            g_feat, g_fr = c.min_intensity, c.first_return_min_intensity
            transform, snr = None, None
        blank = rows.blank
        if c.window == "1d" and c.detector in SCAN_DETECTORS:
            s = scan_image(
                x,
                c.detector,
                c.train,
                c.guard,
                c.pfa,
                c.exact,
                snr,
                blank,
                g_fr,
                g_feat,
                ovl.mask,
                ranges,
                rows.merge_gap,
            )
            return (s.feat_rows, s.feat_cols), s.first_return, s.runs
        x = x.astype(np.float32, copy=False)  # gates compare in float32, as the scan does
        y = x if transform is None else transform(x)
        # Every detection at the first-return gate, over the whole image: the map's
        # carving stops at each beam's first and is vetoed around all of them.
        det = cfar_detect(y, *args, None, c.window, c.exact, c.os_rank)
        det[:blank] = False
        feat_mask = det & ovl.mask
        if g_feat is not None:
            feat_mask &= x > g_feat
        feat = np.nonzero(feat_mask)
        if g_fr is not None:
            det &= x > g_fr
        return (feat, *beam_detections(det, ranges, _RUN_MERGE_M))

    def _first_only(self, x: np.ndarray, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First returns and detection runs of one image on its own (none for an empty
        image)."""
        if x.size == 0:
            return np.full(x.shape[1], np.inf), np.zeros((0, 3), np.float32)
        ovl = ImageOverlap(np.zeros(x.shape, bool), 0, 0, np.zeros(0, np.intp))
        return self._detect(x, ovl, ranges, _Rows.of(ranges, self.config))[1:]

    def process(self, pair: SonarPair) -> FusedCloud:
        """Fuse one concurrent pair into a body-frame cloud (see :class:`FusedCloud`)."""
        if not isinstance(pair, SonarPair):
            raise FusionError(f"pair: expected a mapper.sonar.SonarPair, got {type(pair).__name__}")
        c = self.config
        h, v = pair.horizontal, pair.vertical
        t0 = time.perf_counter()
        xh, xv = _grey_levels(h, "horizontal"), _grey_levels(v, "vertical")
        timings = {"cfar": 0.0, "cluster": 0.0, "associate": 0.0, "fuse": 0.0}
        if xh.size == 0 or xv.size == 0:
            # Nothing to fuse, but the image that has data still bounds its free space.
            det_h, det_v = self._first_only(xh, h.ranges), self._first_only(xv, v.ranges)
            return _empty_cloud(pair.stamp, det_h, det_v, {**timings, "total": 0.0})
        geom = self.geometry(pair)
        check_overlap(geom)

        rows_h, rows_v = self._rows
        px_h, fr_h, runs_h = self._detect(xh, geom.h, h.ranges, rows_h)
        px_v, fr_v, runs_v = self._detect(xv, geom.v, v.ranges, rows_v)
        fh = extract_features(xh, px_h, h.ranges, h.bearings, c.kernel)
        fv = extract_features(xv, px_v, v.ranges, v.bearings, c.kernel)
        t1 = time.perf_counter()
        timings["cfar"] = (t1 - t0) * 1e3
        if fh.size == 0 or fv.size == 0:
            timings["total"] = timings["cfar"]
            return _empty_cloud(pair.stamp, (fr_h, runs_h), (fr_v, runs_v), timings)
        r_v_al = geom.v_range_h[fv.row, fv.col]  # zero-elevation alignment (paper V-C)

        # Clusters and their association -> candidate groups.
        if c.clustering:
            lab_h, lab_v = cluster_two_images(fh.xy(), fv.xy(), c.eps, c.min_samples)
            ids_h, desc_h = cluster_descriptors(fh.r, lab_h)
            ids_v, desc_v = cluster_descriptors(r_v_al, lab_v)
            ih, iv, _ = associate_clusters(desc_h, desc_v, c.cluster_assignment, c.cluster_gate)
            groups = [
                (np.flatnonzero(lab_h == ids_h[a]), np.flatnonzero(lab_v == ids_v[b]))
                for a, b in zip(ih, iv, strict=True)
            ]
        else:
            lab_h = np.full(fh.size, -1, np.int32)
            lab_v = np.full(fv.size, -1, np.int32)
            groups = [(np.arange(fh.size), np.arange(fv.size))]
        t2 = time.perf_counter()
        timings["cluster"] = (t2 - t1) * 1e3

        D_h, D_v = normalised_descriptors(fh, fv, r_v_al, c.range_scale, c.range_norm)
        seed = [self.seed, int(round(abs(pair.stamp) * 1e6)) % (1 << 62)]
        eh, ev, ec = candidate_edges(
            D_h,
            D_v,
            groups,
            c.mode,
            c.k,
            c.threshold,
            lambda: np.random.default_rng(seed),  # seeded only if a draw is needed
            c.fast_sampling,
        )
        mh, mv, mc = bijective_match(eh, ev, ec, fh.size, fv.size)
        t3 = time.perf_counter()
        timings["associate"] = (t3 - t2) * 1e3

        theta = fh.angle[mh]
        r_h = fh.r[mh]
        r_al, el_al = refine_vertical(
            fv.r[mv], fv.angle[mv], theta, r_h, geom.T_h_v, c.refine_iterations
        )
        # spherical_to_cartesian(0.5 * (r_h + r_al), theta, el_al), in fewer calls
        p_s = polar_points(r_h, r_al, np.cos(el_al), np.sin(el_al), np.cos(theta), np.sin(theta))
        rejected = 0
        if c.consistency:
            tol = max(c.consistency_range_m, 2.0 * rows_h.bin_m)
            keep = consistent_matches(
                r_h,
                r_al,
                p_s,
                geom.T_h_v,
                0.5 * h.vertical_aperture,
                0.5 * v.vertical_aperture,
                tol,
                np.radians(c.aperture_margin_deg),
            )
            # The candidates are the matched vertical cluster's: without clusters the whole
            # overlap is one group, and seabed and structure share every range.
            if c.ambiguity_gap_m is not None and c.clustering:
                keep &= unambiguous_elevations(
                    r_h,
                    fv.angle[mv],
                    lab_v[mv],
                    lab_h[mh],
                    r_v_al,
                    fv.angle,
                    lab_v,
                    fh.r,
                    lab_h,
                    c.consistency_range_m,
                    c.ambiguity_gap_m,
                )
            rejected = int((~keep).sum())
            p_s, mh, mv, mc = p_s[keep], mh[keep], mv[keep], mc[keep]
        p_b = apply(self.T_body_h, p_s)
        t4 = time.perf_counter()
        timings["fuse"] = (t4 - t3) * 1e3
        timings["total"] = (t4 - t0) * 1e3
        return FusedCloud(
            stamp=float(pair.stamp),
            points=p_b,
            points_sonar=p_s,
            intensity=(0.5 * (fh.gamma[mh] + fv.gamma[mv])).astype(np.float32),
            cost=mc.astype(np.float32),
            cluster_h=lab_h[mh].astype(np.int32),
            cluster_v=lab_v[mv].astype(np.int32),
            first_return_h=fr_h,
            first_return_v=fr_v,
            timings_ms=timings,
            detections_h=runs_h,
            detections_v=runs_v,
            rejected=rejected,
        )
