"""The status endpoint's re-arm cookie: a secret in a file only the daemon's user and group
can read.

Loopback keeps other machines out, not other users of the printer PC. So ``POST /rearm``
needs the secret a daemon writes at each start (the cookie authentication of Tor's control
port and Bitcoin Core's RPC): whoever can read the file may re-arm. It is fresh at every
start, so a copy is worth nothing after a restart, and it is removed at a clean stop.
``GET`` requests (status, metrics, health) stay open to local readers.
"""

from __future__ import annotations

import contextlib
import hmac
import os
import secrets
from pathlib import Path

from fcpd.statedir import state_dir

# The file: the daemon's user reads and writes it, its group reads it (the service's
# operators, in group fcpd), nobody else. The service's UMask=0027 agrees.
COOKIE_MODE = 0o640
# 32 random bytes as hex: no guessing it over loopback.
TOKEN_BYTES = 32
# What a token can be: the hex of TOKEN_BYTES, nothing else (a file holding anything else
# is not a cookie of ours; its content is never echoed).
_TOKEN_CHARS = frozenset("0123456789abcdef")

# The service's state directory: its unit sets XDG_STATE_HOME=/var/lib.
SERVICE_STATE_DIR = Path("/var/lib/fcpd")


class CookieError(Exception):
    """The cookie cannot be written or read; the message names the file and why."""


def cookie_name(port: int) -> str:
    """One file per port, so two daemons on one machine (two printers) keep theirs."""
    return f"status-{port}.cookie"


def default_cookie_path(port: int) -> Path:
    """``$XDG_STATE_HOME/fcpd/status-<port>.cookie`` (``/var/lib/fcpd/...`` for the
    service)."""
    return state_dir() / cookie_name(port)


def candidate_paths(port: int) -> list[Path]:
    """Where ``fcpd rearm`` looks when not told: this user's state directory, then the
    service's."""
    paths = [default_cookie_path(port), SERVICE_STATE_DIR / cookie_name(port)]
    return list(dict.fromkeys(paths))


def write_cookie(path: Path) -> str:
    """A new token in ``path`` (mode 0640), written to a new file and renamed over any
    old one, so a reader sees the old token or the new one, never a part. Blocking: call
    it off the event loop."""
    token = secrets.token_hex(TOKEN_BYTES)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, COOKIE_MODE)
        try:
            os.write(fd, token.encode("ascii") + b"\n")
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise CookieError(f"cannot write the status cookie {path}: {exc.strerror or exc}"
                          " ([status] cookie_path, or rearm_auth = \"none\")") from exc
    return token


def read_cookie(path: Path) -> str:
    """The token in ``path``. Raises FileNotFoundError if there is none, CookieError if
    it cannot be read or is not a cookie."""
    try:
        text = path.read_text(encoding="ascii", errors="replace").strip()
    except FileNotFoundError:
        raise
    except PermissionError as exc:
        raise CookieError(
            f"cannot read the status cookie {path}: permission denied. Re-arm as the"
            " daemon's user or a member of its group (for the service: sudo fcpd rearm,"
            " or add yourself to group fcpd)") from exc
    except OSError as exc:
        raise CookieError(f"cannot read the status cookie {path}:"
                          f" {exc.strerror or exc}") from exc
    if len(text) != 2 * TOKEN_BYTES or not set(text) <= _TOKEN_CHARS:
        raise CookieError(f"{path} is not a status cookie (expected {2 * TOKEN_BYTES} hex"
                          " digits)")
    return text


def remove_cookie(path: Path, token: str) -> None:
    """Remove ``path`` if it still holds ``token`` (not a newer daemon's). Blocking."""
    with contextlib.suppress(OSError, CookieError):
        if tokens_match(read_cookie(path), token):
            path.unlink()


def tokens_match(given: str, expected: str) -> bool:
    """Constant-time comparison: the time an answer takes tells nothing of the token."""
    return hmac.compare_digest(given.encode("utf-8", "replace"), expected.encode("ascii"))
