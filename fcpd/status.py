"""The local status endpoint: a small HTTP/1.1 server on the daemon's event loop.

``GET /status`` (the snapshot as JSON), ``GET /metrics`` (Prometheus text), ``POST /rearm``
and ``GET /healthz``. One request per connection (``Connection: close``), no keep-alive,
no framework: the server is a few dozen lines over ``asyncio.start_server`` so that what it
does to the event loop is plain to see. A client gets a bounded request size, a deadline
for its whole request and for reading the answer, and a bounded number of connections at
once, so a slow or hostile client cannot hold the daemon. It listens on loopback by
default; ``POST /rearm`` needs the secret in the daemon's cookie file
(``fcpd.status_cookie``), the reads need nothing (docs/observability.md, "Security").
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any

import structlog

from fcpd import jsonsafe
from fcpd.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from fcpd.metrics import metrics_registry, render_metrics
from fcpd.status_cookie import remove_cookie, tokens_match, write_cookie

log = structlog.get_logger("fcpd.status")

# A request line and headers: a real client (curl, Prometheus, `fcpd status`) sends a few
# hundred bytes.
MAX_HEAD_BYTES = 8192
# POST /rearm takes no body; a small one is read and ignored, a big one refused.
MAX_BODY_BYTES = 1024
# Time a client gets to send its request, and again to take the answer.
READ_TIMEOUT_S = 2.0
WRITE_TIMEOUT_S = 5.0
# After an error answer: how long and how much unread input to drain before closing.
LINGER_S = 0.5
LINGER_MAX_BYTES = 65536
# Connections served at once; more are answered 503 at once and closed.
MAX_CONNECTIONS = 16
# Connections over the cap being answered 503 (each lingers LINGER_S, outside the cap).
MAX_REFUSALS = 64

JSON_TYPE = "application/json"
TEXT_TYPE = "text/plain; charset=utf-8"

# Path -> the methods it takes (HEAD goes with every GET).
ROUTES: dict[str, tuple[str, ...]] = {
    "/status": ("GET", "HEAD"),
    "/metrics": ("GET", "HEAD"),
    "/healthz": ("GET", "HEAD"),
    "/rearm": ("POST",),
}


@dataclass(frozen=True)
class Response:
    status: HTTPStatus
    body: bytes
    content_type: str = TEXT_TYPE
    allow: str | None = None
    www_authenticate: str | None = None


class BadRequestError(Exception):
    """The request cannot be served; ``status`` says how to answer."""

    def __init__(self, status: HTTPStatus, message: str) -> None:
        super().__init__(message)
        self.status = status


def _json(status: HTTPStatus, data: Any) -> Response:
    body = jsonsafe.dumps(data, default=str).encode() + b"\n"
    return Response(status, body, JSON_TYPE)


def _text(status: HTTPStatus, text: str) -> Response:
    return Response(status, text.encode() + b"\n")


def _host_name(host_header: str) -> str:
    """The name in a ``Host`` header, without its port (``[::1]:8767`` -> ``::1``)."""
    if host_header.startswith("["):
        return host_header[1:].partition("]")[0]
    return host_header.rpartition(":")[0] if host_header.count(":") == 1 else host_header


def is_loopback(host: str) -> bool:
    """True for a loopback address or ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class StatusServer:
    """Serve a daemon's status, metrics and re-arm over HTTP.

    ``snapshot`` and ``rearm`` are called on the event loop, one request at a time; both
    must be cheap (``Daemon.snapshot`` and ``Daemon.rearm`` are). ``rearm`` returns None
    when armed, else the reason it was refused.

    ``cookie_path`` (a file, or a function of the bound port that names it): when given,
    ``start`` writes a new secret there and ``POST /rearm`` must carry it as
    ``Authorization: Bearer <secret>``; None lets anyone who reaches the port re-arm.
    """

    def __init__(
        self,
        host: str,
        port: int,
        snapshot: Callable[[], dict[str, Any]],
        rearm: Callable[[], str | None],
        *,
        read_timeout_s: float = READ_TIMEOUT_S,
        max_connections: int = MAX_CONNECTIONS,
        cookie_path: Path | Callable[[int], Path] | None = None,
    ) -> None:
        self.host = host
        self.port = port
        self._snapshot = snapshot
        self._rearm = rearm
        self._registry = metrics_registry(snapshot)
        self.read_timeout_s = read_timeout_s
        self.max_connections = max_connections
        self._cookie_where = cookie_path
        self.cookie_path: Path | None = None  # the file written, once started
        self._token: str | None = None
        self._server: asyncio.Server | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._rejecting: set[asyncio.Task[None]] = set()  # over the cap, being answered 503
        self.requests_n = 0
        self.rejected_n = 0  # malformed, oversized, too slow or over the connection cap
        self.unauthorised_n = 0  # re-arms without the cookie's secret

    async def start(self) -> int:
        """Listen, then write the cookie (if any); returns the bound port (useful with
        ``port=0``, an ephemeral port). Raises OSError if the port is taken and
        ``fcpd.status_cookie.CookieError`` if the cookie cannot be written (then nothing
        listens). The port is bound first, so a second daemon on a taken port never
        overwrites the first one's cookie."""
        if not is_loopback(self.host):
            log.warning("status endpoint listens beyond loopback: anyone who can reach it"
                        " can read the status and metrics, and"
                        + (" a re-arm needs only the cookie's secret (sent in clear text)"
                           if self._cookie_where is not None else
                           " re-arm the extruder (no authentication)"),
                        host=self.host, port=self.port)
        self._server = await asyncio.start_server(
            self._handle, self.host, self.port, limit=MAX_HEAD_BYTES)
        port = int(self._server.sockets[0].getsockname()[1])
        where = self._cookie_where
        if where is not None:
            path = where if isinstance(where, Path) else where(port)
            try:
                self._token = await asyncio.to_thread(write_cookie, path)
            except BaseException:
                await self.close()
                raise
            self.cookie_path = path
        host = f"[{self.host}]" if ":" in self.host else self.host  # IPv6 in a URL
        log.info("status endpoint listening", url=f"http://{host}:{port}/status",
                 metrics=f"http://{host}:{port}/metrics",
                 rearm_cookie=str(self.cookie_path) if self.cookie_path else None)
        return port

    async def close(self) -> None:
        """Stop listening, drop the connections in progress and remove the cookie (if it
        is still this server's); safe to call twice."""
        server, self._server = self._server, None
        if server is None:
            return
        server.close()
        tasks = self._handlers | self._rejecting
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await server.wait_closed()
        path, token, self._token = self.cookie_path, self._token, None
        if path is not None and token is not None:
            await asyncio.to_thread(remove_cookie, path, token)

    # -- one connection ------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        over_cap = len(self._handlers) >= self.max_connections
        (self._rejecting if over_cap else self._handlers).add(task)
        try:
            if over_cap:
                # Outside the cap: a refusal lingering inside it (as it did) held a slot of
                # its own, and a client reconnecting in a loop kept /rearm and /healthz out
                # of reach. Past a bound on refusals in flight, closed unanswered.
                self.rejected_n += 1
                if len(self._rejecting) <= MAX_REFUSALS:
                    await self._send(writer, _text(HTTPStatus.SERVICE_UNAVAILABLE,
                                                   "too many connections"), head_only=False)
                    await self._linger(reader, writer)
                return
            method, response = await self._serve(reader)
            await self._send(writer, response, head_only=method == "HEAD")
            if response.status >= HTTPStatus.BAD_REQUEST:
                await self._linger(reader, writer)
        except (ConnectionError, TimeoutError, asyncio.IncompleteReadError):
            pass  # the client went away or would not take the answer: nothing to tell it
        except asyncio.CancelledError:
            pass  # close() drops this connection; the server is going away
        except Exception:  # a bug here must not print a bare traceback per request
            self.rejected_n += 1
            log.exception("status connection failed")
        finally:
            self._handlers.discard(task)
            self._rejecting.discard(task)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader) -> tuple[str, Response]:
        method = "GET"
        try:
            async with asyncio.timeout(self.read_timeout_s):
                method, path, headers = await self._read_request(reader)
            self._refuse_web_pages(method, headers)
            self.requests_n += 1
            return method, self._route(method, path, headers)
        except BadRequestError as exc:
            self.rejected_n += 1
            return method, _text(exc.status, str(exc))
        except TimeoutError:
            self.rejected_n += 1
            return method, _text(HTTPStatus.REQUEST_TIMEOUT, "request not received in time")

    def _refuse_web_pages(self, method: str, headers: dict[str, str]) -> None:
        """Loopback keeps other machines out, not a web page open in a browser here: a
        page may POST to 127.0.0.1 without asking (a "simple" request needs no CORS
        preflight), and one on a rebound DNS name may read it. Browsers name the page in
        ``Origin`` on every POST and send the page's host as ``Host``; ``fcpd rearm``,
        curl and Prometheus send no ``Origin`` and a loopback ``Host``."""
        if method == "POST" and ("origin" in headers or "sec-fetch-site" in headers):
            raise BadRequestError(HTTPStatus.FORBIDDEN,
                                  "requests from web pages are refused; use `fcpd rearm`")
        host = headers.get("host")
        if host is not None and is_loopback(self.host) and not is_loopback(_host_name(host)):
            raise BadRequestError(HTTPStatus.FORBIDDEN,
                                  f"Host {host[:80]!r} is not a loopback name (this endpoint"
                                  " answers only for 127.0.0.1, ::1 or localhost)")

    async def _read_request(
            self, reader: asyncio.StreamReader) -> tuple[str, str, dict[str, str]]:
        try:
            head = await reader.readuntil(b"\r\n\r\n")
        except asyncio.LimitOverrunError as exc:
            raise BadRequestError(HTTPStatus.REQUEST_HEADER_FIELDS_TOO_LARGE,
                                  f"request head over {MAX_HEAD_BYTES} bytes") from exc
        try:
            lines = head.decode("ascii").split("\r\n")
        except UnicodeDecodeError as exc:
            raise BadRequestError(HTTPStatus.BAD_REQUEST, "request head is not ASCII") from exc
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            raise BadRequestError(HTTPStatus.BAD_REQUEST,
                                  f"bad request line {lines[0][:80]!r}")
        method, target = parts[0], parts[1]
        headers: dict[str, str] = {}
        for line in lines[1:]:
            if not line:
                continue
            name, sep, value = line.partition(":")
            if not sep:
                raise BadRequestError(HTTPStatus.BAD_REQUEST, f"bad header line {line[:80]!r}")
            headers[name.strip().lower()] = value.strip()
        if "transfer-encoding" in headers:
            raise BadRequestError(HTTPStatus.NOT_IMPLEMENTED,
                                  "Transfer-Encoding is not supported; send Content-Length")
        length_text = headers.get("content-length", "0")
        if not length_text.isdigit():
            raise BadRequestError(HTTPStatus.BAD_REQUEST,
                                  f"bad Content-Length {length_text[:20]!r}")
        # Checked before int(), on the digits without leading zeros (they count too): past
        # 4300 digits int() raises ValueError (Python's conversion limit), which escaped
        # the handler with a traceback and no answer.
        length_text = length_text.lstrip("0") or "0"
        if len(length_text) > len(str(MAX_BODY_BYTES)) or int(length_text) > MAX_BODY_BYTES:
            raise BadRequestError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                                  f"request body over {MAX_BODY_BYTES} bytes")
        if int(length_text):
            await reader.readexactly(int(length_text))  # read and ignored
        return method, target.split("?", 1)[0], headers

    def _route(self, method: str, path: str, headers: dict[str, str]) -> Response:
        allowed = ROUTES.get(path)
        if allowed is None:
            return _text(HTTPStatus.NOT_FOUND,
                         f"no such endpoint {path[:80]!r}; try /status, /metrics, /healthz,"
                         " or POST /rearm")
        if method not in allowed:
            return Response(HTTPStatus.METHOD_NOT_ALLOWED,
                            f"{method[:16]} not allowed on {path}\n".encode(),
                            allow=", ".join(allowed))
        if path == "/rearm" and (refused := self._unauthorised(headers)) is not None:
            return refused
        try:
            return self._answer(path)
        except Exception as exc:  # a broken snapshot must not take the server down
            log.exception("status request failed", path=path)
            return _text(HTTPStatus.INTERNAL_SERVER_ERROR, f"internal error: {exc!r}")

    def _answer(self, path: str) -> Response:
        if path == "/rearm":
            return self._do_rearm()
        if path == "/metrics":
            return Response(HTTPStatus.OK, render_metrics(self._registry), METRICS_CONTENT_TYPE)
        snap = self._snapshot()
        if path == "/status":
            return _json(HTTPStatus.OK, snap)
        if snap.get("state") == "faulted":  # /healthz
            kind = (snap.get("fault") or {}).get("kind", "unknown")
            return _text(HTTPStatus.SERVICE_UNAVAILABLE, f"faulted: {kind}")
        return _text(HTTPStatus.OK, "ok")

    def _unauthorised(self, headers: dict[str, str]) -> Response | None:
        """None when a re-arm may go ahead: no cookie is in use, or the request carries
        its secret. Else the 401 (no secret) or 403 (a wrong one) to answer, or 503 while
        the cookie is still being written (the port is bound first: a re-arm then went
        through with no secret at all; found by review)."""
        if self._cookie_where is None:
            return None
        if self._token is None:
            return _text(HTTPStatus.SERVICE_UNAVAILABLE,
                         "starting: the re-arm cookie is not written yet; try again")
        scheme, _, given = headers.get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and tokens_match(given.strip(), self._token):
            return None
        self.unauthorised_n += 1
        where = f"the secret in {self.cookie_path}"
        if not scheme:
            log.warning("re-arm refused: no cookie", cookie=str(self.cookie_path))
            return Response(HTTPStatus.UNAUTHORIZED,
                            f"re-arm needs {where}: use `fcpd rearm`, as a user who can"
                            " read that file\n".encode(), www_authenticate="Bearer")
        log.warning("re-arm refused: wrong cookie", cookie=str(self.cookie_path))
        return _text(HTTPStatus.FORBIDDEN,
                     f"the secret sent is not {where} (a copy from before the daemon"
                     " restarted?)")

    def _do_rearm(self) -> Response:
        why = self._rearm()
        if why is None:
            log.info("re-armed from the status API")
            return _json(HTTPStatus.OK, {"armed": True})
        return _json(HTTPStatus.CONFLICT, {"armed": False, "reason": why})

    @staticmethod
    async def _linger(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """After an error answer, let the client finish sending before closing: closing
        a socket with unread input resets the connection, and the client may then lose
        the answer. Bounded in time and bytes."""
        if writer.can_write_eof():
            writer.write_eof()
        budget = LINGER_MAX_BYTES
        with contextlib.suppress(TimeoutError, ConnectionError):
            async with asyncio.timeout(LINGER_S):
                while budget > 0 and (chunk := await reader.read(min(budget, 4096))):
                    budget -= len(chunk)

    async def _send(
        self, writer: asyncio.StreamWriter, response: Response, *, head_only: bool
    ) -> None:
        head = [
            f"HTTP/1.1 {response.status.value} {response.status.phrase}",
            f"Content-Type: {response.content_type}",
            f"Content-Length: {len(response.body)}",
            "Cache-Control: no-store",
            "Connection: close",
        ]
        if response.allow is not None:
            head.append(f"Allow: {response.allow}")
        if response.www_authenticate is not None:
            head.append(f"WWW-Authenticate: {response.www_authenticate}")
        writer.write(("\r\n".join(head) + "\r\n\r\n").encode("ascii"))
        if not head_only:
            writer.write(response.body)
        async with asyncio.timeout(WRITE_TIMEOUT_S):
            await writer.drain()
