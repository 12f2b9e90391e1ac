"""``--view [HOST:]PORT``: the address the live view listens on."""

from __future__ import annotations

from mapper.view.errors import ViewError

DEFAULT_HOST = "127.0.0.1"


def parse_view_address(text: str, option: str = "--view") -> tuple[str, int]:
    """``"8765"``, ``":8765"``, ``"0.0.0.0:8765"`` or ``"[::1]:8765"`` -> (host, port);
    the host defaults to 127.0.0.1 (this machine only). Port 0 lets the system pick one."""
    s = str(text).strip()
    host, sep, port_s = s.rpartition(":")
    if not sep:
        host, port_s = "", s
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise ViewError(f"{option}: {text!r}: write an IPv6 host in brackets, e.g. [::1]:8765")
    try:
        port = int(port_s)
    except ValueError:
        raise ViewError(
            f"{option}: {text!r} is not [HOST:]PORT; give a port number, e.g. {option} 8765 "
            f"or {option} 0.0.0.0:8765"
        ) from None
    if not 0 <= port <= 65535:
        raise ViewError(f"{option}: port {port} is outside 0-65535; e.g. {option} 8765")
    return host or DEFAULT_HOST, port
