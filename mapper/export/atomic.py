"""Atomic outputs: write to a temporary sibling, then rename over the target.

A file is replaced with one ``os.replace``. A directory (a rosbag2 bag) cannot be replaced
atomically by a rename when the target exists, so the old one is renamed aside first and
removed after the new one is in place: a reader sees the old bag or the new one, never a
mixture.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from mapper.export import ExportError


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# read once, at import: os.umask sets the process's mask, which server threads share
_UMASK = _read_umask()


def _check_parent(path: Path, what: str) -> None:
    parent = path.parent
    if not parent.is_dir():
        raise ExportError(f"{what}: folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ExportError(f"{what}: folder {parent} is not writable; choose another path")


@contextmanager
def atomic_file(path: str | Path, what: str = "out") -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that choose the
    format by suffix agree); on success it is renamed to ``path``, on error removed.
    ``what`` names the option in error messages."""
    path = Path(path)
    if path.is_dir():
        raise ExportError(f"{what}: {path} is a folder; give a file name")
    _check_parent(path, what)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    # mkstemp makes the file private; an export is for others to read, as open() would make it
    os.fchmod(fd, 0o666 & ~_UMASK)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    except OSError as e:
        raise ExportError(f"{what}: cannot write {path} ({e.strerror or e})") from None
    finally:
        tmp_path.unlink(missing_ok=True)


@contextmanager
def atomic_dir(
    path: str | Path, what: str = "out", marker: str = "metadata.yaml"
) -> Iterator[Path]:
    """Yield a path (not yet existing) beside ``path`` for a new directory; on success it
    replaces ``path``. An existing ``path`` is replaced only if it holds ``marker`` (it is
    a bag this exporter could have written), so a user's folder is never removed."""
    path = Path(path)
    if path.exists() and not (path.is_dir() and (path / marker).exists()):
        raise ExportError(
            f"{what}: {path} exists and is not a ROS 2 bag; remove it or choose another path"
        )
    _check_parent(path, what)
    work = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    new = work / path.name
    old = work / "previous"
    try:
        yield new
        if path.exists():
            os.replace(path, old)
        try:
            os.replace(new, path)
        except OSError:
            if old.exists():
                os.replace(old, path)
            raise
    except OSError as e:
        raise ExportError(f"{what}: cannot write {path} ({e.strerror or e})") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
