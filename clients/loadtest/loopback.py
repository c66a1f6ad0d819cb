"""The load test only ever talks to this machine: a URL check and a free-port finder."""

from __future__ import annotations

import ipaddress
import socket
from urllib.parse import urlsplit


class NotLoopbackError(ValueError):
    """The URL points somewhere other than this machine's loopback interface."""


def require_loopback_url(url: str) -> str:
    """Return ``url`` without a trailing slash if its host is loopback, else raise ``NotLoopbackError``.

    Host names are not resolved (DNS could point anywhere): only ``localhost`` and literal loopback
    addresses (127.0.0.0/8, ::1) are accepted.
    """
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https"):
        raise NotLoopbackError(f"URL must start with http:// or https://, got {url!r}")
    host = parts.hostname
    if host is None:
        raise NotLoopbackError(f"URL has no host: {url!r}")
    if host != "localhost":
        try:
            address = ipaddress.ip_address(host)
        except ValueError:
            raise NotLoopbackError(
                f"the load test only runs against loopback (localhost, 127.0.0.1, ::1); got host {host!r}"
            ) from None
        if not address.is_loopback:
            raise NotLoopbackError(
                f"the load test only runs against loopback (localhost, 127.0.0.1, ::1); got {host}"
            )
    return url.rstrip("/")


def free_loopback_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
