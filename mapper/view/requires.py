"""The ``viz`` extra: foxglove-sdk for the view and the MCAP recording."""

from __future__ import annotations

from mapper.view.errors import ViewError

INSTALL = "pip install 'mapper[viz]' (in a checkout: pip install -e '.[viz]')"


def require_foxglove(option: str = "--view") -> None:
    """Raise :class:`ViewError` naming ``option`` and the pip command when foxglove-sdk is
    missing."""
    try:
        import foxglove  # noqa: F401
        import foxglove.channels  # noqa: F401
    except ImportError:
        raise ViewError(f"{option}: needs the viz extra (foxglove-sdk); {INSTALL}") from None
