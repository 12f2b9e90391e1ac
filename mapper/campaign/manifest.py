"""The campaign manifest: what ``mapper batch`` did to each dive, and the checksums that decide
whether a dive must be reconstructed again.

``DIR/manifest.json`` holds one entry per dive name: its log, its :class:`Fingerprint`
(SHA-256 of the log, of the config and rig files, and the code version), the outcome (status,
error, frames, points, accuracy, wall time) and when it finished. It is rewritten atomically
(temporary sibling, fsync, rename) after every finished dive, so a campaign killed half-way
keeps what it had done, and a reader never sees half a file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mapper import __version__
from mapper.campaign import CampaignError

MANIFEST_FILE = "manifest.json"
LOCK_FILE = ".manifest.lock"  # held (flock) while a campaign runs on the folder
FORMAT = 1
#: The digest recorded for a config or rig that was not given (the built-in defaults, which
#: the code version covers).
DEFAULT = "default"
#: What a finished reconstruction leaves in its folder (see :mod:`mapper.reconstruct`): a
#: dive missing any of them is reconstructed again; a merge reads the first two.
MAP_FILE, TRAJECTORY_FILE, REPORT_FILE = "map.vmap", "trajectory.tum", "report.md"
OUTPUTS = (MAP_FILE, TRAJECTORY_FILE, REPORT_FILE)
STATUSES = ("pending", "done", "failed")

_CHUNK = 1 << 20  # logs can be GBs: hashed 1 MiB at a time


def _hash_file(path: Path, h) -> None:
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)


def sha256_of(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes, streamed. A directory (a ROS 2 bag) hashes every file
    in it: relative path and bytes, in sorted order."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(f.relative_to(path).as_posix().encode() + b"\0")
            _hash_file(f, h)
            h.update(b"\0")
    else:
        _hash_file(path, h)
    return h.hexdigest()


def settings_digest(path: str | Path | None) -> str:
    """SHA-256 of a config or rig file's contents, or :data:`DEFAULT` when none is given."""
    return DEFAULT if path is None else sha256_of(path)


@functools.cache
def code_version() -> str:
    """``mapper.__version__`` and a digest of the package's ``.py`` sources and its built-in
    rig file: any change to the code that reconstructs reprocesses every dive."""
    import mapper
    from mapper.rig import DEFAULT_RIG

    root = Path(mapper.__file__).resolve().parent
    h = hashlib.sha256()
    sources = sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    for f in [*sources, DEFAULT_RIG]:
        name = f.relative_to(root).as_posix() if f.is_relative_to(root) else f.name
        h.update(name.encode() + b"\0" + f.read_bytes() + b"\0")
    return f"{__version__}+{h.hexdigest()[:16]}"


@dataclass(frozen=True)
class Fingerprint:
    """Everything a dive's outputs depend on. The cores a task uses are not in it: the
    reconstruction is the same on any number (the map sums integer counts)."""

    log_sha256: str
    config_sha256: str
    rig_sha256: str
    code: str
    frame_clouds: bool

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def outputs_present(dive_dir: Path) -> bool:
    """True when every file of :data:`OUTPUTS` is in ``dive_dir``."""
    return all((dive_dir / name).is_file() for name in OUTPUTS)


class Manifest:
    """The entries of ``DIR/manifest.json``, by dive name. Entries of dives that a later run
    does not name are kept: the manifest describes the folder, not the last command."""

    def __init__(self, path: Path, dives: dict[str, dict] | None = None) -> None:
        self.path = Path(path)
        self.dives: dict[str, dict] = dict(dives or {})

    @classmethod
    def load(cls, out_dir: str | Path) -> Manifest:
        """The manifest in ``out_dir``; empty when there is none yet."""
        path = Path(out_dir) / MANIFEST_FILE
        if not path.exists():
            return cls(path)
        what = f"{path}: not a manifest written by mapper batch"
        fix = "move it away (or delete it) to start the campaign afresh"
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CampaignError(f"{what} ({e}); {fix}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise CampaignError(f"{what} (format {got!r}, expected {FORMAT}); {fix}")
        dives = data.get("dives")
        if not isinstance(dives, dict) or not all(isinstance(e, dict) for e in dives.values()):
            raise CampaignError(f"{what} (dives: expected an object of objects); {fix}")
        for name, entry in dives.items():
            if entry.get("status") not in STATUSES:
                raise CampaignError(
                    f"{what} (dives.{name}.status: {entry.get('status')!r}, expected one of "
                    f"{list(STATUSES)}); {fix}"
                )
        return cls(path, dives)

    @classmethod
    @contextlib.contextmanager
    def locked(cls, out_dir: str | Path) -> Iterator[Manifest]:
        """The manifest in ``out_dir``, loaded and held for this process alone until the
        block ends: two campaigns writing one folder would overwrite each other's entries."""
        lock_path = Path(out_dir) / LOCK_FILE
        with open(lock_path, "a") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise CampaignError(
                    f"--out: another mapper batch is running on {out_dir}; wait for it to "
                    "finish or choose another --out"
                ) from None
            try:
                yield cls.load(out_dir)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def is_current(self, name: str, fingerprint: Fingerprint, dive_dir: Path) -> bool:
        """True when ``name`` was done with this very fingerprint and its outputs are still
        in ``dive_dir``: reconstructing it again would give the same files."""
        entry = self.dives.get(name)
        return (
            entry is not None
            and entry.get("status") == "done"
            and entry.get("fingerprint") == fingerprint.to_dict()
            and outputs_present(dive_dir)
        )

    def record(self, name: str, entry: dict) -> None:
        """Set ``name``'s entry (not yet saved)."""
        if entry.get("status") not in STATUSES:
            raise ValueError(f"entry: status must be one of {list(STATUSES)}, got {entry!r}")
        self.dives[name] = entry

    def save(self) -> None:
        """Write the manifest atomically: a temporary sibling, fsynced, renamed over it."""
        text = json.dumps({"format": FORMAT, "dives": self.dives}, indent=2, sort_keys=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        try:
            os.fchmod(fd, 0o644)  # mkstemp's file is private; the manifest is for anyone to read
            with os.fdopen(fd, "w") as f:
                f.write(text + "\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        # the rename itself is durable only once the folder is synced
        dir_fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
