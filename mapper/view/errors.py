"""The live view's error family."""

from __future__ import annotations

from mapper.errors import MapperError


class ViewError(MapperError, ValueError):
    """A view option is invalid or the view cannot start (address, port, MCAP path, extra)."""
