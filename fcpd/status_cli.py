"""``fcpd status`` and ``fcpd rearm``: the status endpoint from a shell.

Both talk HTTP to a running daemon's status endpoint (``[status]`` in its config) with the
standard library; a command line may block. Exit codes of ``fcpd status``: 0 armed,
1 disarmed (waiting for ``fcpd rearm``), 3 faulted, 2 the daemon cannot be reached (or
the URL is malformed). ``fcpd rearm``: 0 armed, 1 refused (the reason is printed: the fault
persists, or this user cannot read the daemon's re-arm cookie), 2 cannot be reached.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from fcpd.fileio import stdout_gone
from fcpd.status_cookie import CookieError, candidate_paths, read_cookie

DEFAULT_URL = "http://127.0.0.1:8767"
TIMEOUT_S = 5.0

EXIT_ARMED = 0
EXIT_DISARMED = 1
EXIT_REFUSED = 1
EXIT_UNREACHABLE = 2
EXIT_FAULTED = 3

# What a process engineer checks before re-arming, per fault kind (fcpd.loop.guard).
FAULT_ADVICE = {
    "hard_force_limit": "the force passed the hard limit: check for a jammed or clogged"
                        " nozzle, a tangled spool or a too-cold hot end",
    "sensor_dropout": "force samples stopped arriving: check the load cell's cable and"
                      " amplifier, and the sensor link",
    "sensor_frozen": "the force reading stopped changing: check the load cell and its"
                     " amplifier (a stuck or saturated reading)",
    "sensor_bad_frames": "the sensor sends corrupt frames: check the cable, its shielding"
                         " and grounding, and the baud rate",
    "link_lost": "a link to the hardware dropped: check the cable or network of the link"
                 " named above (and the stepper agent, if it is the feed link)",
    "plc_lost": "the PLC stopped sending the motion state: check the PLC and its ADS route",
    "loop_overrun": "the control loop missed its deadlines: check what else loads this"
                    " machine (CPU, swapping)",
    "task_crashed": "a daemon task crashed (a bug): see `journalctl -u fcpd` and report it",
    "restart_interlock": "fcpd started after a fault nobody re-armed, or after it ended"
                         " without a clean stop: see the fault above and `journalctl -u"
                         " fcpd -b -1` or `-n 200` for what happened, check the printer",
}


def add_status_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``status`` and ``rearm`` to the ``fcpd`` sub-command parser."""
    st = sub.add_parser(
        "status", help="what a running fcpd is doing: state, fault, links, gains, force",
        description="Ask a running fcpd (its [status] endpoint must be enabled) what it is"
        " doing. Exit 0 armed, 1 disarmed, 3 faulted, 2 the daemon cannot be reached.",
    )
    _add_where(st)
    st.add_argument("--json", action="store_true",
                    help="print the daemon's snapshot as JSON instead of the summary")
    ra = sub.add_parser(
        "rearm", help="re-arm a running fcpd after a fault (the extruder resumes)",
        description="Re-arm a running fcpd after a latched fault. Refused while the cause"
        " persists (no samples, force above the soft limit). It sends the secret in the"
        " daemon's re-arm cookie, so it must run as a user who can read that file (the"
        " daemon's user or group; for the service: sudo, or group fcpd). Exit 0 armed,"
        " 1 refused, 2 the daemon cannot be reached.",
    )
    _add_where(ra)
    ra.add_argument("--cookie", metavar="FILE",
                    help="the daemon's re-arm cookie (default: the config's [status]"
                    " cookie_path, else status-<port>.cookie in $XDG_STATE_HOME/fcpd,"
                    " then in /var/lib/fcpd)")


def _add_where(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", help=f"the status endpoint (default: {DEFAULT_URL}, or the"
                       " one --config names)")
    where.add_argument("--config", metavar="FILE",
                       help="the daemon's config: its [status] host, port and cookie")


class UnreachableError(Exception):
    """No answer we can use from the endpoint; the message says what was tried."""


class MalformedUrlError(UnreachableError):
    """The endpoint's URL cannot be parsed, so nothing was asked; the message names it."""


def _check_url(base: str) -> None:
    """Raise :class:`MalformedUrlError` unless ``base`` (as ``_endpoint`` completes it) is
    an http(s) URL with a host and a valid port: caught here, a typo is not reported as a
    daemon that did not answer."""
    scheme = base.split("://", 1)[0] if "://" in base else "http"
    try:
        split = urllib.parse.urlsplit(_endpoint(base, ""))
        split.port  # noqa: B018 - raises ValueError for a port that is no number 0-65535
        reason = (f"scheme {scheme!r}, not http or https" if scheme not in ("http", "https")
                  else "" if split.hostname else "no host")
    except ValueError as exc:
        reason = str(exc)
    if reason:
        raise MalformedUrlError(f"fcpd: the status URL {base!r} is malformed ({reason});"
                                f" --url takes e.g. {DEFAULT_URL}")


# Never through http_proxy / HTTPS_PROXY: urlopen honours them even for 127.0.0.1 without a
# no_proxy entry, and a re-arm's Authorization header (the cookie's secret) then went to the
# proxy in clear text, which also answered in fcpd's place (found by review 2026-12-21).
_NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def _request(url: str, method: str, token: str | None = None) -> tuple[int, bytes]:
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    try:
        req = urllib.request.Request(url, method=method,
                                     data=b"" if method == "POST" else None, headers=headers)
    except ValueError as exc:  # what _check_url did not catch: still not a daemon's fault
        raise MalformedUrlError(f"fcpd: the status URL {url!r} is malformed ({exc})") from exc
    try:
        with _NO_PROXY.open(req, timeout=TIMEOUT_S) as resp:
            return int(resp.status), bytes(resp.read())
    except urllib.error.HTTPError as exc:  # an answer, with a status code that says no
        return int(exc.code), bytes(exc.read())
    except (urllib.error.URLError, OSError, ValueError) as exc:
        reason = getattr(exc, "reason", exc)
        raise UnreachableError(
            f"fcpd: cannot reach the status endpoint at {url} ({reason}).\n"
            "Is fcpd running, and is [status] enabled in its config (enabled = true,"
            " and the host and port match --url)?") from exc


def _endpoint(base: str, path: str) -> str:
    if not base.startswith(("http://", "https://")):
        base = "http://" + base
    return base.rstrip("/") + path


def _fmt(value: Any, digits: int = 3, unit: str = "") -> str:
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return f"{value:.{digits}f}{unit}"
    return "-"


def _ms(seconds: Any) -> float | None:
    ok = isinstance(seconds, int | float) and not isinstance(seconds, bool)
    return 1e3 * seconds if ok else None


def _gains(gains: Any) -> str:
    if not isinstance(gains, Mapping):
        return "-"
    return " ".join(f"{label}={_fmt(gains.get(key), 2)}"
                    for key, label in (("kp", "Kp"), ("ki", "Ki"), ("kd", "Kd"), ("kdd", "Kdd")))


def _link(name: str, info: Any) -> str:
    if not isinstance(info, Mapping):
        return f"{name} ?"
    text = f"{name} {'up' if info.get('up') else 'DOWN'}"
    extra = [f"{k} {v}" for k, v in info.items()
             if k != "up" and isinstance(v, int | float) and not isinstance(v, bool) and v]
    if isinstance(info.get("state"), str):
        extra.insert(0, info["state"])
    return text + (f" ({', '.join(extra)})" if extra else "")


def _best(best: Any, last: Any, window: Mapping[str, Any] | None = None) -> str:
    """The best controller, or why there is none without contradicting the window line."""
    if isinstance(best, Mapping):
        return (f"{_gains(best.get('gains'))}, RMSE {_fmt(best.get('rmse_n'), 4, ' N')}"
                f" (window {best.get('window', '-')})")
    if isinstance(last, Mapping) and last.get("status") == "ok":
        if last.get("relay"):  # measured, but not a PID trial: nothing to be best
            return f"none yet (window #{last.get('index')} was the relay autotune)"
        # The daemon names the best once the window is told (with a tuner, after its
        # next proposal), so for a moment a scored window has no judgement yet.
        return f"not judged yet (window #{last.get('index')} has just ended)"
    if window is not None and window.get("completed"):
        # "1 completed" beside "no window scored" read as a contradiction once later
        # windows were partial (a review, 2026-12-21): the completed windows count the
        # relay's, which is measured, not scored, and aborted ones, never best.
        why = [w for w, on in (("the relay autotune's is measured, not scored",
                                window.get("relay_done")),
                               ("aborted ones are never best", window.get("aborted")))
               if on]
        return "none yet (no PID window scored" + (": " + "; ".join(why) if why else "") + ")"
    return "none yet (no window scored)"


def format_status(snap: Mapping[str, Any], url: str) -> str:
    """The summary ``fcpd status`` prints: plain words, units, what to do next."""
    state = str(snap.get("state"))
    fault = snap.get("fault") or {}
    lines: list[str] = []
    if state == "faulted":
        kind = str(fault.get("kind", "unknown"))
        lines += [f"fcpd at {url}: FAULTED ({kind}), the extruder is stopped",
                  f"  fault      {fault.get('message', '')}",
                  f"  check      {FAULT_ADVICE.get(kind, 'see the journal: journalctl -u fcpd')}",
                  "  then       fcpd rearm   (refused while the cause persists)"]
    elif state == "disarmed":
        lines += [f"fcpd at {url}: DISARMED, the extruder is held at zero",
                  "  then       fcpd rearm   to start controlling"]
    else:
        lines.append(f"fcpd at {url}: {state.upper()}, controlling the extrusion force")
    force = snap.get("force") or {}
    lines.append(f"  force      {_fmt(force.get('last_n'), unit=' N')} now, reference"
                 f" {_fmt(snap.get('reference_n'), unit=' N')}; feed"
                 f" {_fmt(force.get('feed_mm3_s'), 2, ' mm³/s')}; oscillation"
                 f" {_fmt(force.get('oscillation_rms_n'), unit=' N')} rms")
    window = snap.get("window") or {}
    last = window.get("last")
    # A daemon that is faulted, disarmed or warming up has no window open: "#3 running"
    # there told of a window that was not.
    running = "running" if window.get("open", True) else "next, none open"
    text = (f"  window     #{window.get('current', '-')} {running};"
            f" {window.get('completed', 0)} completed, {window.get('aborted', 0)} aborted")
    if window.get("retried"):
        text += f", {window['retried']} retried"
    if isinstance(last, Mapping):
        text += (f"; last #{last.get('index')} {last.get('status')}, RMSE"
                 f" {_fmt(last.get('rmse_n'), 4, ' N')}, peak"
                 f" {_fmt(last.get('force_max_n'), unit=' N')}")
    lines.append(text)
    lines.append(f"  gains now  {_gains(snap.get('gains'))}")
    lines.append(f"  best       {_best(snap.get('best'), last, window)}")
    loop = snap.get("loop") or {}
    period_ms, jitter_ms = (_ms(loop.get(k)) for k in ("period_mean_s", "jitter_max_s"))
    lines.append(f"  loop       {_fmt(loop.get('rate_hz'), 0, ' Hz')}, {loop.get('ticks', 0)}"
                 f" ticks, {loop.get('missed_cycles', 0)} missed cycles; period mean"
                 f" {_fmt(period_ms, 3, ' ms')}, jitter max {_fmt(jitter_ms, 3, ' ms')}")
    links = snap.get("links") or {}
    lines.append("  links      " + ("; ".join(_link(n, i) for n, i in links.items()) or "-"))
    tuner = snap.get("tuner") or {}
    if tuner.get("enabled"):
        lines.append(f"  tuner      {tuner.get('observations', 0)} windows told,"
                     f" {tuner.get('failures', 0)} failures in a row")
    else:
        lines.append("  tuner      off (manual gains)")
    faults = {k: v for k, v in (snap.get("faults_total") or {}).items() if v}
    aborts = {k: v for k, v in (snap.get("aborts_total") or {}).items() if v}
    lines.append("  faults     " + (", ".join(f"{k} {v}" for k, v in faults.items()) or "none")
                 + "; window aborts " + (", ".join(f"{k} {v}" for k, v in aborts.items())
                                         or "none"))
    return "\n".join(lines)


def _where(args: argparse.Namespace) -> tuple[str, Any]:
    """The endpoint's base URL, checked, and the daemon's [status] section if --config
    gave one. Raises ConfigError, or MalformedUrlError before anything is asked (and
    before the cookie's path, which needs the URL's port)."""
    if not args.config:
        base, status = args.url or DEFAULT_URL, None
    else:
        from fcpd.config import load_config

        status = load_config(args.config).status
        # Listening everywhere: ask on loopback, of the same family (asyncio binds "::"
        # with IPV6_V6ONLY, so 127.0.0.1 would find nothing there).
        host = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(status.host,
                                                                          status.host)
        base = (f"http://[{host}]:{status.port}" if ":" in host
                else f"http://{host}:{status.port}")
    _check_url(base)
    return base, status


@dataclass
class _Cookies:
    """The re-arm secrets to try, in order, and what was looked at."""

    tokens: list[str]
    looked_at: list[Path]
    unreadable: CookieError | None = None  # a file that exists but cannot be read


def _cookies(args: argparse.Namespace, base: str, status: Any) -> _Cookies:
    """Every readable cookie where the daemon's may be (none: the daemon needs none, or
    none was found). Raises CookieError for a --cookie that cannot be read."""
    if args.cookie:
        path = Path(args.cookie)
        try:
            return _Cookies([read_cookie(path)], [path])
        except FileNotFoundError:
            raise CookieError(f"no status cookie at {path} (the daemon writes it when it"
                              " starts; [status] cookie_path names it)") from None
    if status is not None and status.rearm_auth == "none":
        return _Cookies([], [])
    if status is not None and status.cookie_path:
        paths = [Path(status.cookie_path)]
    else:
        paths = candidate_paths(urllib.parse.urlsplit(_endpoint(base, "")).port or 80)
    found = _Cookies([], paths)
    for path in paths:
        try:
            found.tokens.append(read_cookie(path))
        except FileNotFoundError:
            continue
        except CookieError as exc:  # kept: the daemon's may be the one it cannot read
            found.unreadable = found.unreadable or exc
    return found


def _post_rearm(url: str, found: _Cookies) -> tuple[int, bytes]:
    """POST /rearm with each cookie found until one is not refused as wrong (a stale
    cookie of an earlier daemon, in this user's state directory, must not hide the
    service's), or with none. Raises CookieError when nothing was sent that could work:
    no cookie could be read and one exists that cannot."""
    if not found.tokens and found.unreadable is not None:
        raise found.unreadable
    code, body = 0, b""
    tries: list[str | None] = list(found.tokens) or [None]
    for token in tries:
        code, body = _request(url, "POST", token)
        if code != 403:
            break
    if code == 403 and found.unreadable is not None:
        raise found.unreadable
    return code, body


def _status(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from fcpd.config import ConfigError

    try:
        base, _ = _where(args)
    except (ConfigError, MalformedUrlError) as exc:
        print(exc if isinstance(exc, MalformedUrlError) else f"fcpd: {exc}", file=err)
        return EXIT_UNREACHABLE
    url = _endpoint(base, "/status")
    try:
        code, body = _request(url, "GET")
        if code != 200:
            raise UnreachableError(f"fcpd: {url} answered HTTP {code}: {body[:200]!r}")
        snap = json.loads(body)
        if not isinstance(snap, dict):
            raise ValueError("not a JSON object")
    except UnreachableError as exc:
        print(exc, file=err)
        return EXIT_UNREACHABLE
    except ValueError as exc:
        print(f"fcpd: {url} did not answer with a status ({exc}); is it fcpd?", file=err)
        return EXIT_UNREACHABLE
    try:
        if args.json:
            print(json.dumps(snap, indent=2), file=out)
        else:
            print(format_status(snap, base), file=out)
        out.flush()
    except BrokenPipeError:
        # `fcpd status | head`: a traceback until 2026-12-21 (a review); the exit code
        # still says the state, which is what a script piping it wants.
        if out is sys.stdout:
            stdout_gone()
    state = snap.get("state")
    return {"armed": EXIT_ARMED, "faulted": EXIT_FAULTED}.get(str(state), EXIT_DISARMED)


def _rearm(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from fcpd.config import ConfigError

    try:
        base, status = _where(args)
        url = _endpoint(base, "/rearm")
        found = _cookies(args, base, status)
        code, body = _post_rearm(url, found)
    except (ConfigError, UnreachableError) as exc:
        print(exc if isinstance(exc, UnreachableError) else f"fcpd: {exc}", file=err)
        return EXIT_UNREACHABLE
    except CookieError as exc:
        print(f"fcpd: {exc}", file=err)
        return EXIT_REFUSED
    if code in (401, 403):
        text = body.decode("utf-8", "replace").strip()[:300]
        hint = ""
        if not found.tokens and found.looked_at:
            hint = ("\nNo re-arm cookie found at " + ", ".join(map(str, found.looked_at))
                    + ": pass --cookie FILE or --config FILE (the daemon's config)")
        print(f"re-arm refused: {text}{hint}", file=err)
        return EXIT_REFUSED
    try:
        answer = json.loads(body)
    except ValueError:
        answer = {}
    if code == 200 and isinstance(answer, dict) and answer.get("armed") is True:
        print("re-armed: fcpd is controlling again", file=out)
        return EXIT_ARMED
    if code == 409 and isinstance(answer, dict):
        print(f"re-arm refused: {answer.get('reason', 'no reason given')}", file=err)
        return EXIT_REFUSED
    print(f"fcpd: {url} answered HTTP {code}: {body[:200]!r}", file=err)
    return EXIT_UNREACHABLE


def run_status_command(
    args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None
) -> int:
    """Run ``fcpd status`` or ``fcpd rearm`` (``args.command``); returns the exit code."""
    stdout, stderr = out or sys.stdout, err or sys.stderr
    if args.command == "rearm":
        return _rearm(args, stdout, stderr)
    return _status(args, stdout, stderr)
