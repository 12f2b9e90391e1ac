"""Single-sonar baseline after Westman & Kaess, "Wide aperture imaging sonar reconstruction
using generative models" (IROS 2019), as the paper's Table I compares against it.

One sonar (the horizontal one) at a downward grazing angle, with the same CFAR front end as
the fusion. Per beam column:

1. The leading edge, the nearest surface pixel, takes the aperture's upper elevation limit
   (with the sonar tilted down, the closest return of an object comes from the top of the
   beam).
2. The surface is the contiguous run of detections from the leading edge (gaps of at most
   ``max_gap`` pixels bridged). Down the run the elevation follows the Lambertian generative
   model I = k cos(alpha), dr = r tan(alpha) dphi, range increasing monotonically as the
   elevation decreases: dphi = -dr / (r tan(alpha)), alpha = arccos(clip(I / k)). k is
   estimated per image as the ``k_quantile`` of its surface-pixel intensities. The model is
   linear in echo power: for log-compressed images set ``db_per_count`` (the display's dB
   per grey level) to undo the compression first.
3. Points are (r, theta, phi) by Eq. 1 in the sonar frame, then the body frame.

The method is only valid where its assumptions hold. Where they fail it says so per column:
``no_surface`` (no leading edge), ``left_aperture`` (the integrated elevation passed the lower
aperture limit before the run ended: the surface is not monotonic in range / not
Lambertian; those pixels are dropped), ``extra_returns`` (detections after the first run,
e.g. a second object or a self-occlusion, which the model cannot place; not reconstructed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from mapper.fusion.cfar import cfar_detect
from mapper.fusion.config import DETECTORS, WINDOWS, FusionError
from mapper.rig import Rig
from mapper.sonar import PolarImage, spherical_to_cartesian
from mapper.transforms import apply

#: Column status codes of :class:`BaselineCloud`.
STATUS = {0: "ok", 1: "no_surface", 2: "left_aperture", 3: "extra_returns"}


@dataclass(frozen=True)
class BaselineConfig:
    """CFAR front end (same meaning and defaults as :class:`~mapper.fusion.FusionConfig`:
    the paper runs both methods on the same SOCA-CFAR features) and the model."""

    detector: str = "soca"
    train: int = 40
    guard: int = 10
    pfa: float = 0.1
    min_intensity: float | None = 120.0
    window: str = "1d"
    exact: bool = False
    k_quantile: float = 0.99
    max_gap: int = 2
    min_cos: float = 0.05
    db_per_count: float | None = None

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS or self.detector == "os":
            raise FusionError(f"BaselineConfig.detector: one of ca/soca/goca ({self.detector!r})")
        if self.window not in WINDOWS:
            raise FusionError(f"BaselineConfig.window: one of {list(WINDOWS)} ({self.window!r})")
        if not 0.0 < self.k_quantile <= 1.0:
            raise FusionError(f"BaselineConfig.k_quantile: must lie in (0, 1] ({self.k_quantile})")
        if not isinstance(self.max_gap, int) or self.max_gap < 0:
            raise FusionError(f"BaselineConfig.max_gap: integer >= 0 ({self.max_gap!r})")
        if self.db_per_count is not None and not self.db_per_count > 0:
            raise FusionError(
                f"BaselineConfig.db_per_count: positive or None ({self.db_per_count})"
            )
        if not 0.0 < self.min_cos < 1.0:
            raise FusionError(f"BaselineConfig.min_cos: must lie in (0, 1) ({self.min_cos})")

    @classmethod
    def from_dict(cls, d: dict) -> BaselineConfig:
        names = {f.name for f in cls.__dataclass_fields__.values()}
        for key in d:
            if key not in names:
                raise FusionError(f"baseline config: {key}: unknown key; allowed {sorted(names)}")
        return cls(**d)


@dataclass(frozen=True)
class BaselineCloud:
    """Baseline output: points (body and sonar frame, m) and where the assumptions failed."""

    stamp: float
    points: np.ndarray  # (N, 3) body frame
    points_sonar: np.ndarray  # (N, 3) sonar frame
    intensity: np.ndarray  # (N,) float32
    beam: np.ndarray  # (N,) int32 beam index of each point
    column_status: np.ndarray  # (n_beams,) int8, codes in STATUS
    k: float  # the Lambertian k estimated for this image
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def failures(self) -> dict[str, int]:
        """Number of beam columns per status."""
        counts = np.bincount(self.column_status, minlength=len(STATUS))
        return {name: int(counts[c]) for c, name in STATUS.items()}


class WestmanKaessBaseline:
    """Leading edge + Lambertian generative elevation model on one sonar image."""

    def __init__(
        self, rig: Rig, config: BaselineConfig | None = None, sonar: str = "horizontal"
    ) -> None:
        if not isinstance(rig, Rig):
            raise FusionError(f"rig: expected a mapper.rig.Rig, got {type(rig).__name__}")
        if sonar not in ("horizontal", "vertical"):
            raise FusionError(f"sonar: 'horizontal' or 'vertical' (got {sonar!r})")
        self.rig = rig
        self.config = BaselineConfig() if config is None else config
        self.T_body_sonar = rig.sonar_mount(sonar)

    def process(self, image: PolarImage) -> BaselineCloud:
        if not isinstance(image, PolarImage):
            raise FusionError(f"image: expected a PolarImage, got {type(image).__name__}")
        c = self.config
        t0 = time.perf_counter()
        x = image.intensities
        if x.dtype == np.float32 and not np.isfinite(x).all():
            raise FusionError("image.intensities: contains NaN or inf; clean the image first")
        x = x.astype(np.float32)
        n_r, n_b = x.shape
        status = np.ones(n_b, np.int8)
        if x.size == 0:
            z = np.zeros((0, 3))
            return BaselineCloud(
                image.stamp, z, z.copy(), np.zeros(0, np.float32), np.zeros(0, np.int32),
                status, float("nan"), {"total": 0.0},
            )  # fmt: skip
        det = cfar_detect(
            x, c.detector, c.train, c.guard, c.pfa, c.min_intensity, c.window, c.exact
        )
        hit = det.any(axis=0)
        i0 = np.where(hit, det.argmax(axis=0), n_r)
        rows = np.arange(n_r)[:, None]
        # Contiguous run from the leading edge, bridging gaps of <= max_gap pixels.
        closed = det
        if c.max_gap > 0:
            st = np.ones((c.max_gap + 2, 1), bool)
            closed = det | ndimage.binary_closing(det, structure=st)
        after = rows >= i0[None, :]
        broken = after & ~closed
        end = np.where(broken.any(axis=0), broken.argmax(axis=0), n_r)
        seg = after & (rows < end[None, :])
        extra = (det & (rows >= end[None, :])).any(axis=0)

        surf = seg & det
        lin = x if c.db_per_count is None else 10.0 ** (x * (c.db_per_count / 10.0))
        k = float(np.quantile(lin[surf], c.k_quantile)) if surf.any() else float("nan")
        cos_a = np.clip(lin / k, c.min_cos, 1.0) if np.isfinite(k) and k > 0 else np.ones_like(x)
        tan_a = np.sqrt(1.0 - cos_a**2) / cos_a
        r = image.ranges[:, None]
        dr = image.range_resolution
        dphi = np.where(seg, dr / (r * np.maximum(tan_a, 1e-6)), 0.0)
        phi_top = image.vertical_aperture / 2
        phi = phi_top - (np.cumsum(dphi, axis=0) - dphi)
        inside = phi >= -image.vertical_aperture / 2
        keep = surf & inside
        left = (seg & ~inside).any(axis=0)

        status[:] = 0
        status[extra] = 3
        status[left] = 2
        status[~hit] = 1
        ri, bi = np.nonzero(keep)
        p_s = spherical_to_cartesian(image.ranges[ri], image.bearings[bi], phi[ri, bi])
        p_s = p_s.reshape(-1, 3)
        t1 = time.perf_counter()
        return BaselineCloud(
            stamp=float(image.stamp),
            points=apply(self.T_body_sonar, p_s),
            points_sonar=p_s,
            intensity=x[ri, bi].astype(np.float32),
            beam=bi.astype(np.int32),
            column_status=status,
            k=k,
            timings_ms={"total": (t1 - t0) * 1e3},
        )
