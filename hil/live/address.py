"""Where a live server listens: ``--live [HOST:PORT]`` (loopback unless a host is given)."""

from __future__ import annotations

import socket

from machine.params import ParameterError

DEFAULT_LIVE = "127.0.0.1:8765"


def parse_address(text: str | None) -> tuple[str, int]:
    """'HOST:PORT', ':PORT' or 'PORT' (loopback), 'HOST' (port 8765) -> (host, port); ParameterError if bad."""
    text = (text or DEFAULT_LIVE).strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = ("127.0.0.1", text) if text.isdigit() else (text, "8765")
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not 0 <= p <= 65535:
        raise ParameterError(f"--live {text!r}: HOST:PORT with a port 0..65535 (0: a free port), e.g. {DEFAULT_LIVE}")
    return host, p


def check_free(host: str, port: int) -> None:
    """ParameterError when ``host:port`` cannot be listened on now (taken, or not this machine's address)."""
    if port == 0:
        return
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.bind((host, port))
    except OSError as exc:
        raise ParameterError(f"--live {host}:{port}: cannot listen there ({exc.strerror}); give another "
                             "HOST:PORT (port 0: a free one)") from None
