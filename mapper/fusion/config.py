"""Typed configuration of the orthogonal sonar fusion (defaults follow the paper).

McConnell, Martin & Englot, "Fusing Concurrent Orthogonal Wide-aperture Sonar Images for
Dense Underwater 3D Reconstruction" (IROS 2020): SOCA-CFAR features, DBSCAN clusters,
cluster association by the L2 cost of [mu, sigma^2, r_min, r_max], feature association by
the L2 cost of normalised [r, gamma, mu_x, mu_y] with threshold 0.1, bijective, "fast"
(k = 10 random candidates) or "brute" (every candidate). Where the paper is silent the
choice is documented on the field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from mapper.errors import MapperError


class FusionError(MapperError, ValueError):
    """A fusion argument or setting is invalid."""


DETECTORS = ("ca", "soca", "goca", "os")
WINDOWS = ("1d", "2d")
MODES = ("fast", "brute")
CLUSTER_ASSIGNMENTS = ("greedy", "hungarian")
RANGE_NORMS = ("shared", "per_image")
FAST_SAMPLINGS = ("window", "group")
GATES = ("noise", "absolute")

#: The four configurations of the paper's Tables I and II.
PRESETS: dict[str, dict[str, Any]] = {
    "brute_nocluster": {"mode": "brute", "clustering": False},
    "fast_nocluster": {"mode": "fast", "clustering": False},
    "brute_cluster": {"mode": "brute", "clustering": True},
    "fast_cluster": {"mode": "fast", "clustering": True},
}


@dataclass(frozen=True)
class FusionConfig:
    """Every parameter of :class:`~mapper.fusion.OrthogonalFusion`.

    CFAR (paper IV-A): ``detector`` "ca" | "soca" | "goca" | "os"; ``train`` and ``guard``
      are the TOTAL numbers of training and guard cells of the 1-D window along range
      (half on each side of the cell under test); with ``window="2d"`` each of the four
      arms of the cross window is ``train // 2`` cells deep and ``2 * (guard // 2) + 1``
      wide around a guard box of half-size ``guard // 2``. ``pfa`` is the design
      false-alarm probability; ``exact=False`` uses the paper's Eq. 5 factor
      alpha = N (P_fa^(-1/N) - 1) with N the cells of one group; ``exact=True`` solves the
      exact exponential-noise false-alarm equation of the detector. ``os_rank`` is OS-CFAR's
      order statistic as a fraction of the training cells.
      The paper gives no numbers. train 40 / guard 10 / P_fa 0.1 are the authors' public
      sonar-SLAM values (their stereo code used 20 / 10 / 0.2, which on the simulated
      replica lets speckle and sidelobes through: 50-75 cm MAE).
    Gates (a second test after CFAR; :mod:`mapper.fusion.gates`): ``gate="noise"`` (the
      default) references everything to each image's own noise floor, estimated from the
      image (the ``noise_quantile`` quantile of per-tile estimates on ``noise_tile`` pixel
      tiles): features need an SNR above ``min_snr_db`` (dB over the noise mean power),
      the per-beam first return used for free-space carving ``first_return_min_snr_db``
      (kept low so that weak real surfaces still end the free space; raised to the image's
      own quiet-noise tail where that is heavier than speckle), and CFAR runs on the
      SNR scale, whose zero lies ``snr_floor_db`` below the noise mean, so its
      ``alpha * mu`` no longer moves with the display gain. ``db_per_count`` is the
      display's log compression (dB per grey level; 62 dB over 255 levels on the simulated
      Oculus display), a device setting, not the gain. ``gate="absolute"`` is the old
      behaviour, for reproducing old results: CFAR on raw grey levels, features above
      ``min_intensity`` and first returns above ``first_return_min_intensity`` (grey
      levels; ``None`` disables a gate), which hold only at the display they were tuned on.
      The SNR defaults reproduce the absolute 120 / 50 on the simulated 0 dB display
      (whose noise mean the estimator puts at grey level ~15, 3.6 dB above the floor); the
      authors' real-image absolute gates were 50-65.
    Features (paper IV-C): ``kernel`` is the i of mu_x / mu_y (pixels each side; the
      paper gives no value).
    Clustering (IV-B): DBSCAN ``eps`` (m, in each image's own metric plane) and
      ``min_samples``; ``clustering=False`` takes the whole overlap as candidates.
    Cluster association: ``cluster_assignment`` "greedy" (the paper: each horizontal
      cluster to its cheapest vertical cluster) or "hungarian" (one-to-one,
      ``scipy.optimize.linear_sum_assignment``); pairs costing more than ``cluster_gate``
      (m) are dropped.
    Feature association (IV-C): ``mode`` "fast" | "brute", ``k`` random candidates in fast
      mode drawn among the candidates that can pass the threshold on range
      (``fast_sampling="window"``) or among the whole cluster (``"group"``, the paper's
      wording), ``threshold`` on the normalised L2 cost (Eq. 11). Normalisation of the
      range component: ``range_scale`` (m) fixes it (a range difference of
      ``range_scale`` costs 1; 0.5 m makes the 0.1 threshold a 5 cm range window, about
      what two correct features of the same point differ by); ``None`` uses the min-max
      span, shared by both images (``range_norm="shared"``) or per image
      (``"per_image"``, the most literal reading of the paper). Intensity components are
      always min-max normalised per image.
    Fusion: ``refine_iterations`` re-aligns the matched vertical feature with the
      horizontal bearing instead of the zero-elevation guess (0 = the paper's alignment).
      ``consistency`` drops fused points outside either sonar's aperture or whose two ranges
      differ by more than ``consistency_range_m`` (at least two range bins): wrong
      associations, the source of gross errors (:mod:`mapper.fusion.consistency`); the
      paper has no such test, so ``consistency = false`` reproduces it. With it, points
      within ``aperture_margin_deg`` of either aperture's edge are dropped too, and, with
      clustering, so are matches whose vertical cluster holds features at the same range in
      elevation runs more than ``ambiguity_gap_m`` apart while their horizontal cluster holds
      more features there than the run they took (``None`` disables that test).
    ``blanking_m``: detections nearer than this (m) are dropped, the transducer's
      near-field ring-down (real Oculus pings ring for the first few centimetres); the
      map does not carve there either. 0 disables it.
    """

    detector: str = "soca"
    train: int = 40
    guard: int = 10
    pfa: float = 0.1
    gate: str = "noise"
    min_snr_db: float | None = 25.5
    first_return_min_snr_db: float | None = 8.5
    snr_floor_db: float = 3.6
    db_per_count: float = 62.0 / 255.0
    noise_tile: int = 64
    noise_quantile: float = 0.1
    min_intensity: float | None = 120.0
    first_return_min_intensity: float | None = 50.0
    window: str = "1d"
    exact: bool = False
    os_rank: float = 0.75
    kernel: int = 2
    clustering: bool = True
    eps: float = 0.05
    min_samples: int = 5
    cluster_assignment: str = "greedy"
    cluster_gate: float = math.inf
    mode: str = "fast"
    k: int = 10
    fast_sampling: str = "window"
    threshold: float = 0.1
    range_scale: float | None = 0.5
    range_norm: str = "shared"
    refine_iterations: int = 3
    consistency: bool = True
    consistency_range_m: float = 0.05
    aperture_margin_deg: float = 0.5
    ambiguity_gap_m: float | None = 0.25
    blanking_m: float = 0.1

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> FusionError:
            return FusionError(f"FusionConfig.{name}: {why} (got {getattr(self, name)!r})")

        for name, allowed in (
            ("detector", DETECTORS),
            ("window", WINDOWS),
            ("mode", MODES),
            ("cluster_assignment", CLUSTER_ASSIGNMENTS),
            ("range_norm", RANGE_NORMS),
            ("fast_sampling", FAST_SAMPLINGS),
            ("gate", GATES),
        ):
            if getattr(self, name) not in allowed:
                raise bad(name, f"must be one of {list(allowed)}")
        for name, lo in (
            ("train", 2),
            ("guard", 0),
            ("kernel", 1),
            ("min_samples", 1),
            ("k", 1),
            ("noise_tile", 4),
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise bad(name, f"must be an integer >= {lo}")
        if self.train % 2:
            raise bad("train", "must be even (half the training cells on each side)")
        if not isinstance(self.refine_iterations, int) or not 0 <= self.refine_iterations <= 20:
            raise bad("refine_iterations", "must be an integer in [0, 20]")
        if not (0.0 < self.pfa < 1.0):
            raise bad("pfa", "must lie in (0, 1)")
        if not (0.0 < self.os_rank <= 1.0):
            raise bad("os_rank", "must lie in (0, 1]")
        for name in (
            "min_intensity",
            "first_return_min_intensity",
            "min_snr_db",
            "first_return_min_snr_db",
        ):
            v = getattr(self, name)
            if v is not None and not (
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            ):
                raise bad(name, "must be a finite number or None")
        if not (isinstance(self.snr_floor_db, int | float) and 0 <= self.snr_floor_db < 60):
            raise bad("snr_floor_db", "must be a number of dB in [0, 60)")
        if not (isinstance(self.db_per_count, int | float) and 0 < self.db_per_count <= 10):
            raise bad("db_per_count", "must be the display's dB per grey level, in (0, 10]")
        if not (isinstance(self.noise_quantile, int | float) and 0 <= self.noise_quantile <= 1):
            raise bad("noise_quantile", "must lie in [0, 1]")
        if not (self.eps > 0 and math.isfinite(self.eps)):
            raise bad("eps", "must be a positive distance in metres")
        if not (self.threshold > 0):
            raise bad("threshold", "must be positive")
        if self.range_scale is not None and not (0 < self.range_scale < math.inf):
            raise bad("range_scale", "must be a positive distance in metres or None")
        if not (self.cluster_gate > 0):
            raise bad("cluster_gate", "must be positive (inf disables the gate)")
        if not (0 <= self.blanking_m < 10):
            raise bad("blanking_m", "must be a distance in metres in [0, 10)")
        if not (0 < self.consistency_range_m < math.inf):
            raise bad("consistency_range_m", "must be a positive distance in metres")
        if not (0 <= self.aperture_margin_deg < 5):
            raise bad("aperture_margin_deg", "must be an angle in degrees in [0, 5)")
        if self.ambiguity_gap_m is not None and not (0 < self.ambiguity_gap_m < math.inf):
            raise bad("ambiguity_gap_m", "must be a positive distance in metres or None")
        for name in ("exact", "clustering", "consistency"):
            if not isinstance(getattr(self, name), bool):
                raise bad(name, "must be true or false")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FusionConfig:
        """Strict construction from a (TOML) table: an unknown key raises FusionError."""
        if not isinstance(d, dict):
            raise FusionError(f"fusion config: expected a table, got {type(d).__name__}")
        names = {f.name: f for f in dataclasses.fields(cls)}
        for key in d:
            if key not in names:
                raise FusionError(
                    f"fusion config: {key}: unknown key; allowed keys are {sorted(names)}"
                )
        kwargs = {}
        for key, value in d.items():
            default = names[key].default
            if (
                isinstance(default, float)
                and isinstance(value, int)
                and not isinstance(value, bool)
            ):
                value = float(value)
            if (
                key
                in (
                    "min_intensity",
                    "first_return_min_intensity",
                    "min_snr_db",
                    "first_return_min_snr_db",
                    "range_scale",
                    "ambiguity_gap_m",
                )
                and isinstance(value, int)
                and not isinstance(value, bool)
            ):
                value = float(value)
            kwargs[key] = value
        try:
            return cls(**kwargs)
        except TypeError as e:  # pragma: no cover - defensive
            raise FusionError(f"fusion config: {e}") from None

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> FusionConfig:
        """One of the paper's four configurations: brute|fast _ cluster|nocluster."""
        if name not in PRESETS:
            raise FusionError(f"fusion preset: {name!r} unknown; choose one of {sorted(PRESETS)}")
        return cls.from_dict({**PRESETS[name], **overrides})
