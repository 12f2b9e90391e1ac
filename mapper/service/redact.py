"""Keep server paths out of the messages a client receives.

Status messages and ack errors are built from exceptions whose text may name a file on the
server (a map file, a temporary export, a folder). A client has no use for those paths and
must not learn the server's layout: every registered folder (the map directory, the working
directory, the temporary folder) is replaced by a placeholder such as ``<map-dir>``, so a
message still names the file (``<map-dir>/dive.map``) without revealing where it lives.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from pathlib import Path

_lock = threading.Lock()
_patterns: dict[str, tuple[re.Pattern, str]] = {}


def _add(text: str, placeholder: str, relative: bool) -> None:
    if len(text) < 2:  # "/" or "." would match everywhere
        return
    # a relative folder ("maps") only counts as a path when a separator follows it
    tail = r"(?=/)" if relative else r"(?![\w.\-])"
    lead = r"(?<![\w./\-])"
    _patterns[text] = (re.compile(lead + re.escape(text) + tail), placeholder)


def register(path: str | Path, placeholder: str) -> None:
    """Replace ``path`` (as given and resolved) with ``placeholder`` in every message."""
    p = Path(path)
    with _lock:
        _add(str(p.resolve()), placeholder, relative=False)
        if not p.is_absolute():
            _add(str(p), placeholder, relative=True)
        elif str(p) != str(p.resolve()):
            _add(str(p), placeholder, relative=False)


def redact(message: str) -> str:
    """``message`` with every registered folder replaced by its placeholder (longest
    first, so a map directory inside the temporary folder is named as the map directory)."""
    with _lock:
        items = sorted(_patterns.items(), key=lambda kv: -len(kv[0]))
    for _, (pattern, placeholder) in items:
        message = pattern.sub(placeholder, message)
    return message


register(tempfile.gettempdir(), "<tmp>")
register(os.getcwd(), "<server-dir>")
