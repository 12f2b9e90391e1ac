"""Which map ``mapper serve`` starts from, and the clean-up of what a crash left behind.

A restart with ``--map-dir D`` resumes from ``D``'s crash-safety snapshot (the periodic save
would otherwise replace it with an empty map within one interval). Each periodic save first
keeps the snapshot it replaces as ``<name>.prev``; a snapshot that does not load (truncated,
damaged) is set aside as ``<name>.bad`` with a warning and the server starts from the
previous good one. Temporary files of saves that a crash interrupted are removed.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger("mapper.service")


def previous_path(snapshot: Path) -> Path:
    """Where the snapshot before ``snapshot`` is kept."""
    return snapshot.with_name(snapshot.name + ".prev")


def _meta(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


def snapshot_candidates(snapshot: Path) -> list[Path]:
    """The snapshot and its predecessor that exist, newest first."""
    return [p for p in (snapshot, previous_path(snapshot)) if p.is_file()]


def keep_previous(snapshot: Path) -> None:
    """Before ``snapshot`` is overwritten: move it (and its metadata) to ``.prev``."""
    if snapshot.is_file():
        prev = previous_path(snapshot)
        os.replace(snapshot, prev)
        if _meta(snapshot).is_file():
            os.replace(_meta(snapshot), _meta(prev))


def set_aside(path: Path) -> Path:
    """Rename an unusable map file to ``<name>.bad`` (kept for inspection, never loaded)."""
    bad = path.with_name(path.name + ".bad")
    os.replace(path, bad)
    if _meta(path).is_file():
        os.replace(_meta(path), _meta(bad))
    return bad


def remove_temporaries(map_dir: Path) -> list[Path]:
    """Delete the temporary files of interrupted saves in ``map_dir`` (map files are written
    as ``.<name>.<random>.tmp``, metadata as ``<name>.meta.json.tmp``); returns them."""
    removed = []
    for p in [*map_dir.glob(".*.tmp"), *map_dir.glob("*.meta.json.tmp")]:
        if p.is_file():
            try:
                p.unlink()
            except OSError as e:
                log.warning("cannot remove the interrupted save %s: %s", p, e)
                continue
            removed.append(p)
    if removed:
        log.warning(
            "removed %d temporary file(s) of interrupted saves: %s",
            len(removed),
            ", ".join(p.name for p in removed),
        )
    return removed
