"""The dive-log exception family."""

from __future__ import annotations

from mapper.errors import MapperError


class LogError(MapperError):
    """A dive log cannot be read or written: the message names the file, topic and message."""


class LogArgumentError(LogError, ValueError):
    """A bad argument to a log writer (wrong dtype, shape or a value the format cannot hold)."""
