"""A simulated survey campaign: several dives of one site, each with its start fix.

The dives fly the site's loop (pier or mooring field) from different places on it, in
either direction, at different stand-offs and for different lengths, each with its own
noise seed. Beside each log goes its site fix (:mod:`mapper.campaign.site_prior`): the
true start position and heading plus Gaussian noise of the stated sigmas, as a GPS fix at
the surface and a compass would give. ``campaign.json`` records every dive's settings and
true start pose (the scene frame is the site frame), for tests and benchmarks.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mapper.sim.dive import DIVES, DiveSpec, SimError, simulate_dive
from mapper.transforms import yaw_of

CAMPAIGN_FILE = "campaign.json"
CAMPAIGN_SCENES = ("pier", "mooring")


@dataclass(frozen=True)
class CampaignDive:
    """One planned dive: its log's name, its spec, and the noise added to its site fix
    (m east, m north, deg)."""

    name: str
    spec: DiveSpec
    fix_error: tuple[float, float, float]


def plan_campaign(
    n_dives: int,
    scene: str = "pier",
    duration_s: float = 120.0,
    seed: int = 0,
    sigma_xy_m: float = 1.0,
    sigma_yaw_deg: float = 2.0,
) -> list[CampaignDive]:
    """``n_dives`` dives of ``scene``: starts spread round the loop (with jitter), the
    direction alternating, stand-offs within +-10 % of the default, lengths from half of
    ``duration_s`` (s) to all of it, seeds ``seed * 1000 + k``."""
    if isinstance(n_dives, bool) or not isinstance(n_dives, int) or n_dives < 1:
        raise SimError(f"--campaign: expected a number of dives >= 1, got {n_dives!r}")
    if scene not in CAMPAIGN_SCENES:
        raise SimError(
            f"--scene: a campaign flies a loop site, one of {list(CAMPAIGN_SCENES)} (got {scene!r})"
        )
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise SimError(f"--duration: must be a positive number of seconds (got {duration_s})")
    for name, v in (("sigma_xy_m", sigma_xy_m), ("sigma_yaw_deg", sigma_yaw_deg)):
        if not (math.isfinite(v) and v > 0):
            raise SimError(f"{name}: must be a positive number (got {v})")
    rng = np.random.default_rng([seed, 77])
    base = DIVES[scene]
    standoff = 8.5 if scene == "pier" else 7.0
    plan = []
    for k in range(n_dives):
        spec = DiveSpec(
            scene=base.scene,
            trajectory=base.trajectory,
            duration_s=float(round(duration_s * rng.uniform(0.5, 1.0), 1)),
            preset=base.preset,
            pitch_deg=base.pitch_deg,
            seed=int(seed) * 1000 + k,
            start_deg=float(round(180.0 + 360.0 * k / n_dives + rng.uniform(-10, 10), 2)),
            direction=1 if k % 2 == 0 else -1,
            standoff_m=float(round(standoff * rng.uniform(0.9, 1.1), 2)),
        )
        err = rng.normal(0.0, [sigma_xy_m, sigma_xy_m, sigma_yaw_deg])
        plan.append(
            CampaignDive(f"dive_{k:02d}", spec, (float(err[0]), float(err[1]), float(err[2])))
        )
    return plan


def write_campaign(
    plan: list[CampaignDive],
    out_dir: str | Path,
    sigma_xy_m: float = 1.0,
    sigma_yaw_deg: float = 2.0,
    rig=None,
    overwrite: bool = False,
    progress: bool = False,
    workers: int = 1,
    ping_format: str = "jpeg",
) -> dict:
    """Simulate and write every dive of ``plan`` into ``out_dir``: ``<name>.bag``,
    ``<name>.site.json`` and ``campaign.json``; returns what ``campaign.json`` holds."""
    from mapper.campaign.site_prior import SitePrior, sidecar_path
    from mapper.sim.record import write_dive

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SimError(f"--out: {out} is a file; a campaign is written into a folder")
    out.mkdir(parents=True, exist_ok=True)
    record: dict = {"scene": plan[0].spec.scene if plan else None, "dives": []}
    for k, dive_plan in enumerate(plan):
        bag = out / f"{dive_plan.name}.bag"
        if bag.exists() and not overwrite:
            raise SimError(f"--out: {bag} exists already; pass --force to overwrite it")
        dive = simulate_dive(dive_plan.spec, rig)
        if progress:
            print(f"dive {k + 1}/{len(plan)}: {bag.name}, {dive_plan.spec.duration_s:g} s")
        write_dive(
            dive,
            bag,
            overwrite=overwrite,
            progress=progress,
            workers=workers,
            ping_format=ping_format,
        )
        # The fix is of the vehicle at the start of the dive's trajectory (its first pose).
        T0 = dive.trajectory.pose(np.zeros(1))[0]
        x, y, z = (float(v) for v in T0[:3, 3])
        yaw = math.degrees(yaw_of(T0))
        ex, ey, eyaw = dive_plan.fix_error
        SitePrior(
            x_m=x + ex,
            y_m=y + ey,
            yaw_deg=yaw + eyaw,
            sigma_xy_m=sigma_xy_m,
            sigma_yaw_deg=sigma_yaw_deg,
            stamp=0.0,
            source="simulated GPS fix and compass (truth plus Gaussian noise)",
        ).save(sidecar_path(bag))
        record["dives"].append(
            {
                "name": dive_plan.name,
                "log": bag.name,
                "spec": asdict(dive_plan.spec),
                "true_start": {"x_m": x, "y_m": y, "z_m": z, "yaw_deg": yaw},
                "fix_error": {"x_m": ex, "y_m": ey, "yaw_deg": eyaw},
            }
        )
    (out / CAMPAIGN_FILE).write_text(json.dumps(record, indent=2) + "\n")
    return record
