"""Where a dive starts in the site frame: the sidecar file beside its log.

A survey campaign's dives each have their own map frame: level, z up from the pressure
depth, with x, y and heading starting at the vehicle's first pose. What ties them to one
site frame (x east, y north, z up, m; REP 103) is a fix of the vehicle's start: a GPS fix
at the surface before it dived, or a known launch point. ``mapper merge`` reads it from a
JSON sidecar next to the log, ``<log stem>.site.json``::

    {"x_m": 12.3, "y_m": -4.1, "yaw_deg": 87.0,
     "sigma_xy_m": 1.0, "sigma_yaw_deg": 2.0, "source": "GPS fix at the surface"}

``z_m`` / ``sigma_z_m`` (default 0 / 0.3 m) carry a depth datum offset such as the tide
between days. ``stamp`` (s, log time) says when the fix holds; without it, at the start of
the dive's trajectory.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from mapper.campaign import CampaignError
from mapper.export.atomic import atomic_file

SIDECAR_SUFFIX = ".site.json"
#: The sidecar's name in a dive's output folder, where ``mapper merge`` also looks.
DIVE_PRIOR_FILE = "site_prior.json"


@dataclass(frozen=True)
class SitePrior:
    """The vehicle's start in the site frame: position (m), heading (deg, anticlockwise
    from east), their 1-sigma uncertainties, the log time it holds at (None: the first
    pose) and where it came from."""

    x_m: float
    y_m: float
    yaw_deg: float
    sigma_xy_m: float
    sigma_yaw_deg: float
    z_m: float = 0.0
    sigma_z_m: float = 0.3
    stamp: float | None = None
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_deg", "z_m"):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value):
                raise CampaignError(f"{name}: expected a finite number, got {value!r}")
        for name in ("sigma_xy_m", "sigma_yaw_deg", "sigma_z_m"):
            value = getattr(self, name)
            if not _is_number(value) or not (math.isfinite(value) and value > 0):
                raise CampaignError(
                    f"{name}: expected a positive number (the fix's 1-sigma uncertainty), "
                    f"got {value!r}"
                )
        if self.stamp is not None and (not _is_number(self.stamp) or not math.isfinite(self.stamp)):
            raise CampaignError(f"stamp: expected the log time in s or null, got {self.stamp!r}")
        if not isinstance(self.source, str):
            raise CampaignError(f"source: expected text, got {type(self.source).__name__}")

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        """Write the sidecar atomically."""
        with atomic_file(path, "site fix") as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> SitePrior:
        """Read a sidecar; CampaignError names the file, the field and the fix."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as e:
            raise CampaignError(f"{path}: cannot read the site fix ({e.strerror or e})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CampaignError(f"{path}: not JSON ({e}); see README, Survey campaigns") from None
        if not isinstance(data, dict):
            raise CampaignError(f"{path}: expected a JSON object with x_m, y_m, yaw_deg, ...")
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CampaignError(f"{path}: {unknown[0]}: unknown field; fields are {sorted(known)}")
        missing = [
            f for f in ("x_m", "y_m", "yaw_deg", "sigma_xy_m", "sigma_yaw_deg") if f not in data
        ]
        if missing:
            raise CampaignError(f"{path}: {missing[0]}: missing; the sidecar needs it")
        try:
            return cls(**data)
        except CampaignError as e:
            raise CampaignError(f"{path}: {e}") from None


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def sidecar_path(log: str | Path) -> Path:
    """``dive07.bag`` -> ``dive07.site.json`` (a ROS 2 bag folder ``dive07`` -> ``dive07.site.json``)."""
    log = Path(log)
    stem = log.name if log.is_dir() else log.stem
    return log.with_name(stem + SIDECAR_SUFFIX)
