"""The device side of a link: what the stepper agent and the emulator serve.

An endpoint talks to one peer (the PC) at a time and offers the same two things a device
needs: ``on_data`` for received bytes and a non-blocking :meth:`PeerEndpoint.write`.

* :class:`TcpServerEndpoint` listens (``tcp://HOST:PORT``); a new client replaces the old
  one, so a PC that restarts is served at once;
* :class:`PtyEndpoint` owns a pseudo-terminal and publishes its slave as a stable path (a
  symlink, as udev's ``/dev/serial/by-id`` names are), so the PC opens
  ``serial:///that/path``; closing it is an unplug, a new one at the same path a replug;
* :class:`LinkEndpoint` is a serial device the agent opens itself (a Pi's UART or USB
  gadget port), through the reconnecting :class:`~fcpd.drivers.link.Link`.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import socket
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import structlog

from fcpd.drivers.config import LinkConfig
from fcpd.drivers.link import Link, LinkEvent, LinkState
from fcpd.drivers.url import SerialUrl, TcpUrl, parse_link_url

log = structlog.get_logger("fcpd.links")

DataCallback = Callable[[bytes], None]
PeerCallback = Callable[[bool], None]


class PeerEndpoint(ABC):
    """One peer at a time; set ``on_data`` and ``on_peer`` before :meth:`start`."""

    def __init__(self) -> None:
        self.on_data: DataCallback = lambda data: None
        self.on_peer: PeerCallback = lambda connected: None
        self.tx_dropped_n = 0

    @property
    @abstractmethod
    def url(self) -> str:
        """What the PC connects to."""

    @abstractmethod
    async def start(self) -> None: ...

    @abstractmethod
    def write(self, data: bytes) -> bool:
        """Send without blocking; False (and counted) if there is no peer or no room."""

    @abstractmethod
    async def close(self) -> None: ...


class _ServerProtocol(asyncio.Protocol):
    def __init__(self, server: TcpServerEndpoint) -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.server._accept(self)

    def data_received(self, data: bytes) -> None:
        if self.server._peer is self:
            self.server.on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.server._gone(self)


class TcpServerEndpoint(PeerEndpoint):
    """Listens on HOST:PORT (port 0: any free port, see :attr:`url`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0,
                 max_buffer_bytes: int = 65536) -> None:
        super().__init__()
        self.host = host
        self.port = port
        self.max_buffer_bytes = max_buffer_bytes
        self._server: asyncio.Server | None = None
        self._peer: _ServerProtocol | None = None

    @property
    def url(self) -> str:
        return str(TcpUrl(self.host, self.port))

    @property
    def has_peer(self) -> bool:
        return self._peer is not None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: _ServerProtocol(self), self.host, self.port, reuse_address=True)
        self.port = self._server.sockets[0].getsockname()[1]

    def _accept(self, proto: _ServerProtocol) -> None:
        old, self._peer = self._peer, proto
        assert proto.transport is not None
        sock = proto.transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if old is not None:
            if old.transport is not None:
                old.transport.abort()
            # The old peer is gone as surely as if it had dropped: say so before the new
            # one arrives (its connection_lost comes later and finds another peer). Without
            # it the agent kept running on the old peer's last rate until its dead-man.
            self.on_peer(False)
        self.on_peer(True)

    def _gone(self, proto: _ServerProtocol) -> None:
        if self._peer is proto:
            self._peer = None
            self.on_peer(False)

    def write(self, data: bytes) -> bool:
        peer = self._peer
        if peer is None or peer.transport is None or peer.transport.is_closing():
            self.tx_dropped_n += 1
            return False
        if peer.transport.get_write_buffer_size() > self.max_buffer_bytes:
            self.tx_dropped_n += 1
            return False
        peer.transport.write(data)
        return True

    def drop_peer(self, reset: bool = False) -> None:
        """Close the current client's connection; ``reset`` sends a TCP RST (SO_LINGER 0)."""
        peer = self._peer
        if peer is None or peer.transport is None:
            return
        if reset:
            sock = peer.transport.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                                b"\x01\x00\x00\x00\x00\x00\x00\x00")
        peer.transport.abort()

    async def close(self) -> None:
        if self._peer is not None and self._peer.transport is not None:
            self._peer.transport.abort()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None


class PtyEndpoint(PeerEndpoint):
    """A pseudo-terminal whose slave is published at ``link_path`` (a symlink).

    The endpoint keeps a slave descriptor of its own open, so the master never sees a
    hang-up while the PC has the port closed; bytes written then fill the tty buffer and,
    once it is full, are dropped and counted (the PC's open flushes the buffer anyway).
    """

    def __init__(self, link_path: str | Path) -> None:
        super().__init__()
        self.link_path = Path(link_path)
        self._master = -1
        self._slave = -1
        self.slave_name = ""

    @property
    def url(self) -> str:
        return f"serial://{self.link_path}"

    async def start(self) -> None:
        master, slave = os.openpty()
        # Raw on both sides: no echo, no line editing, no CR/LF translation.
        tty.setraw(slave)
        tty.setraw(master)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_name = os.ttyname(slave)
        tmp = self.link_path.with_name(self.link_path.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(self.slave_name)
        tmp.replace(self.link_path)  # atomic: the PC never sees a missing path mid-swap
        asyncio.get_running_loop().add_reader(master, self._readable)
        self.on_peer(True)

    def _readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave open (cannot happen while we hold one)
                return
            raise
        if data:
            self.on_data(data)

    def write(self, data: bytes) -> bool:
        if self._master < 0:
            self.tx_dropped_n += 1
            return False
        try:
            n = os.write(self._master, data)
        except (BlockingIOError, OSError):
            self.tx_dropped_n += 1
            return False
        if n < len(data):  # a partial frame is worse than none, but it cannot be undone
            self.tx_dropped_n += 1
        return True

    async def close(self) -> None:
        """Unplug: the PC's open port sees a hang-up; the path disappears."""
        if self._master >= 0:
            asyncio.get_running_loop().remove_reader(self._master)
            os.close(self._master)
            self._master = -1
        if self._slave >= 0:
            os.close(self._slave)
            self._slave = -1
        with contextlib.suppress(FileNotFoundError):
            if self.link_path.is_symlink() and os.readlink(self.link_path) == self.slave_name:
                self.link_path.unlink()
        self.on_peer(False)


class LinkEndpoint(PeerEndpoint):
    """A serial device opened (and re-opened) by the agent itself."""

    def __init__(self, cfg: LinkConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # on_data is assigned after construction: look it up per chunk.
        self.link = Link(cfg, self._forward, name="agent")
        self.link.add_listener(self._on_link)

    @property
    def url(self) -> str:
        return self.cfg.url

    def _forward(self, data: bytes) -> None:
        self.on_data(data)

    async def start(self) -> None:
        self.link.start()

    def _on_link(self, event: LinkEvent) -> None:
        if event.state is LinkState.CONNECTED:
            self.on_peer(True)
        elif event.state in (LinkState.DISCONNECTED, LinkState.FAILED):
            self.on_peer(False)

    def write(self, data: bytes) -> bool:
        ok = self.link.write(data)
        if not ok:
            self.tx_dropped_n += 1
        return ok

    async def close(self) -> None:
        await self.link.close()


def endpoint_for_url(url: str) -> PeerEndpoint:
    """``tcp://HOST:PORT`` → a TCP server there; ``serial:///dev/X`` → that device."""
    parsed = parse_link_url(url, allow_port_zero=True)
    if isinstance(parsed, TcpUrl):
        return TcpServerEndpoint(parsed.host, parsed.port)
    assert isinstance(parsed, SerialUrl)
    # The agent's own device: no idle timeout (the PC may be quiet between prints).
    return LinkEndpoint(LinkConfig(url=url, idle_timeout_s=0.0))
