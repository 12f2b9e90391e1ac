"""The reconstructed dives a merge starts from, and each one's site fix.

``mapper merge DIR...`` takes folders written by ``mapper batch`` (a ``manifest.json``
naming its dives; the reconstructed ones are taken) or by ``mapper reconstruct`` (one dive:
its ``map.vmap`` and ``trajectory.tum``). Each dive's start fix is ``site_prior.json`` in its
folder, or else the sidecar ``<log stem>.site.json`` beside the log the manifest names.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapper.campaign import CampaignError
from mapper.campaign.manifest import MANIFEST_FILE, MAP_FILE, TRAJECTORY_FILE
from mapper.campaign.site_prior import DIVE_PRIOR_FILE, SitePrior, sidecar_path


@dataclass(frozen=True)
class DiveFolder:
    """One reconstructed dive: its name, folder, log (None when no manifest names it) and
    its site fix."""

    name: str
    folder: Path
    log: Path | None
    prior: SitePrior

    @property
    def map_path(self) -> Path:
        return self.folder / MAP_FILE

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (s) and poses ``T_dive_body`` (F, 4, 4) of the dive's frames."""
        from mapper.eval.trajectory import read_tum

        return read_tum(self.folder / TRAJECTORY_FILE)


def _prior(folder: Path, log: Path | None) -> SitePrior:
    own = folder / DIVE_PRIOR_FILE
    if own.exists():
        return SitePrior.load(own)
    if log is not None and sidecar_path(log).exists():
        return SitePrior.load(sidecar_path(log))
    beside = f" or {sidecar_path(log)}" if log is not None else ""
    raise CampaignError(
        f"{folder}: no site fix for this dive; write {own}{beside} with x_m, y_m, yaw_deg, "
        "sigma_xy_m and sigma_yaw_deg (see README, Survey campaigns)"
    )


def _dive(folder: Path, name: str, log: Path | None) -> DiveFolder:
    for f in (MAP_FILE, TRAJECTORY_FILE):
        if not (folder / f).is_file():
            raise CampaignError(
                f"{folder}: {f} is missing; reconstruct the dive first (mapper reconstruct or "
                "mapper batch)"
            )
    return DiveFolder(name, folder, log, _prior(folder, log))


def find_dives(dirs: Sequence[str | Path]) -> tuple[list[DiveFolder], list[str]]:
    """The dives in ``dirs``, in order, and notes on what was left out (dives a campaign
    failed or has not finished). CampaignError when a folder holds no dive, a dive lacks its
    fix, or two dives share a name."""
    if isinstance(dirs, str | Path) or not dirs:
        raise CampaignError("DIR: no folder given; name the folders of mapper batch or reconstruct")
    dives: list[DiveFolder] = []
    notes: list[str] = []
    for d in dirs:
        folder = Path(d).expanduser().resolve()
        if not folder.is_dir():
            raise CampaignError(
                f"DIR: {d}: not a folder; give mapper batch's or reconstruct's --out"
            )
        manifest = folder / MANIFEST_FILE
        if manifest.is_file():
            try:
                entries = json.loads(manifest.read_text())["dives"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise CampaignError(
                    f"{manifest}: unreadable manifest ({e}); run mapper batch again"
                ) from None
            for name, entry in sorted(entries.items()):
                if entry.get("status") != "done":
                    notes.append(f"{name}: left out, its reconstruction is {entry.get('status')}")
                    continue
                log = Path(entry["log"]) if entry.get("log") else None
                dives.append(_dive(folder / name, name, log))
        elif (folder / MAP_FILE).is_file():
            dives.append(_dive(folder, folder.name, None))
        else:
            raise CampaignError(
                f"DIR: {d}: neither a campaign ({MANIFEST_FILE}) nor a dive ({MAP_FILE}); give "
                "mapper batch's or reconstruct's --out"
            )
    names = [dv.name for dv in dives]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CampaignError(f"DIR: two dives are named {twice[0]}; merge each dive once")
    if not dives:
        raise CampaignError("DIR: no reconstructed dive to merge (" + "; ".join(notes) + ")")
    return dives, notes


def dive_in_site(prior: SitePrior, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The fix's guess of ``T_site_dive`` (4, 4): the level transform (x, y, heading, and
    ``z_m`` up) taking the dive's own pose at the fix's stamp (its first pose without one;
    the nearest end outside the trajectory) onto the fixed position and heading."""
    from mapper.eval.trajectory import poses_at
    from mapper.transforms import planar_alignment, rpy_to_matrix

    t = float(stamps[0]) if prior.stamp is None else float(prior.stamp)
    T_body = poses_at(np.array([t]), stamps, poses)[0]
    T_fix = np.eye(4)
    T_fix[:3, :3] = rpy_to_matrix(0.0, 0.0, math.radians(prior.yaw_deg))
    T_fix[:2, 3] = (prior.x_m, prior.y_m)
    T = planar_alignment(T_fix, T_body)
    T[2, 3] = prior.z_m
    return T
