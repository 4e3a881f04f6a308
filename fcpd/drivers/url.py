"""Link addresses: ``serial:///dev/ttyUSB0?baudrate=921600`` or ``tcp://10.0.0.5:7010``."""

from __future__ import annotations

import urllib.parse
from dataclasses import dataclass

DEFAULT_BAUDRATE = 115_200
_MAX_BAUDRATE = 12_000_000


class LinkUrlError(ValueError):
    """A link URL is malformed; the message says which part and what is expected."""


@dataclass(frozen=True, slots=True)
class SerialUrl:
    """A serial device (a USB adapter, a UART, a pseudo-terminal)."""

    path: str
    baudrate: int = DEFAULT_BAUDRATE

    def __str__(self) -> str:
        return f"serial://{self.path}?baudrate={self.baudrate}"


@dataclass(frozen=True, slots=True)
class TcpUrl:
    """A TCP endpoint; for a server, port 0 lets the OS pick one."""

    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"tcp://{host}:{self.port}"


LinkUrl = SerialUrl | TcpUrl


def parse_link_url(text: str, *, allow_port_zero: bool = False) -> LinkUrl:
    """Parse a link URL; raise :class:`LinkUrlError` naming what is wrong."""
    parts = urllib.parse.urlsplit(text.strip())
    if parts.scheme == "serial":
        if parts.netloc:
            raise LinkUrlError(
                f"{text!r}: a serial URL has three slashes and an absolute path,"
                " e.g. serial:///dev/ttyUSB0?baudrate=921600")
        if not parts.path.startswith("/"):
            raise LinkUrlError(f"{text!r}: the serial device path must be absolute")
        query = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
        unknown = sorted(set(query) - {"baudrate"})
        if unknown:
            raise LinkUrlError(f"{text!r}: unknown option(s) {', '.join(unknown)};"
                               " only baudrate is understood")
        baudrate = DEFAULT_BAUDRATE
        if "baudrate" in query:
            raw = query["baudrate"][-1]
            if not raw.isdigit() or not 50 <= int(raw) <= _MAX_BAUDRATE:
                raise LinkUrlError(
                    f"{text!r}: baudrate must be a whole number in [50, {_MAX_BAUDRATE}]"
                    f" (got {raw!r})")
            baudrate = int(raw)
        return SerialUrl(parts.path, baudrate)
    if parts.scheme == "tcp":
        if parts.path not in ("", "/") or parts.query:
            raise LinkUrlError(f"{text!r}: a TCP URL is tcp://HOST:PORT, nothing after it")
        try:
            port = parts.port
        except ValueError as exc:
            raise LinkUrlError(f"{text!r}: the port is not a number in [0, 65535]") from exc
        if not parts.hostname or port is None:
            raise LinkUrlError(f"{text!r}: a TCP URL needs a host and a port, tcp://HOST:PORT")
        if port == 0 and not allow_port_zero:
            raise LinkUrlError(f"{text!r}: port 0 is only for a server that lets the OS pick")
        try:
            parts.hostname.encode("idna")  # what the resolver will do with it
        except UnicodeError as exc:
            raise LinkUrlError(f"{text!r}: {parts.hostname!r} is not a valid host name"
                               " (each dot-separated label must be 1-63 characters)") from exc
        return TcpUrl(parts.hostname, port)
    raise LinkUrlError(
        f"{text!r}: unknown scheme {parts.scheme!r}; use serial:///dev/... or tcp://HOST:PORT")
