"""G-code to a list of straight moves and dwells, each tagged with its source line.

What is understood (Marlin/RepRap dialect, millimetres unless G20):

* ``G0``/``G1`` X Y Z E F — straight moves; F in mm/min, modal. ``G0`` never extrudes.
* ``G2``/``G3`` X Y (Z) I J or R — arcs in the XY plane (G17), cut into chords of at most
  :data:`ARC_SEGMENT_MM` (Klipper's default arc resolution); Z and E spread along the arc.
* ``G4`` P(ms) or S(s) — dwell: the head stops, then waits.
* ``G90``/``G91`` — absolute/relative X Y Z and E, as Marlin reads them (a G90 after M83
  makes E absolute again; Klipper would keep it relative).
* ``M82``/``M83`` — absolute/relative E.  ``G92`` — set the position of the named axes.
* ``G20``/``G21`` — inches/millimetres.  ``G28`` — home: the named axes (all if none) are
  set to 0 at once (homing is not printing; its time is not simulated).
* ``M204`` S/P/T — accelerations (S both, P printing moves, T travel).

Klipper's extended commands (``PRINT_START``, ``EXCLUDE_OBJECT_DEFINE NAME=...``, macros)
are skipped, except ``SET_VELOCITY_LIMIT ACCEL=...``, read as M204 S.

Ignored on purpose: every other M-code, with whatever follows it on its line (``M117
Printing``, ``M862.3 P "MK3S"``, ``M84 X Y E``), and T-codes (temperatures, fans,
messages: no head motion); ``G17``, ``G29`` and its variants (bed probing), ``G80``,
``G10``/``G11`` (firmware retraction), ``%`` program markers, ``N`` line numbers and ``*``
checksums. ``G28 X Y`` names axes without numbers. Anything else (``G18``, ``G5``, a second
command on a line, a malformed number, a number with an exponent such as ``1e3``, one
too large for a float) is an error naming the file and line.

Lines end at ``\n`` only (a form feed or U+2028 inside a comment is text of that
comment); a UTF-8 byte-order mark is skipped. A program is read line by line, and only as
far as ``max_time_s`` of motion reaches (a lower bound: each move's length over its
feedrate, plus dwells), so a long slicer file costs memory for the part the simulation
prints, not for the whole file. Arcs are cut into at most :data:`ARC_MAX_CHORDS` chords.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

ARC_SEGMENT_MM = 1.0
# A full circle of a 573 mm radius at 1 mm chords; larger arcs get longer chords (one line
# with a radius of 1e6 mm had made 6 million chords, 53 s and 5.3 GB).
ARC_MAX_CHORDS = 3600
_INCH_MM = 25.4
_IGNORED_G = {17, 10, 11}
# Skipped with whatever follows them: bed probing and meshes (G29 P1 X23 Y5 W80 H20 C, in
# Prusa's stock start code, has bare letters) and G80 (Prusa's mesh, or a canned cycle end).
_SKIPPED_G = {29, 80}
# Larger than any coordinate or feedrate (1000 km, or mm/min): past it a value overflowed
# the arc and junction arithmetic, and the control task crashed on the NaN.
_MAX_VALUE = 1e9
# A ( ) comment, or a ; comment to the end of the line: the first that starts wins.
_COMMENTS = re.compile(r"\([^)]*\)|;.*")
_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))\s*")
# A number followed at once by a lowercase exponent (1e3, 2.5e-4): G-code has none, and
# read word by word it was X1 and E3, an extrusion.
_EXPONENT = re.compile(r"(?:\d|\.)e[-+]?\d")
# The command of a line, to skip ignored M-codes (and G29.1, G29.2) with all they carry.
_HEAD = re.compile(r"\s*(?:[Nn]\s*\d+\s*)?([GgMm])\s*(\d+)(\.\d+)?")
_AXIS_LETTERS = re.compile(r"[XYZxyz]")
# Klipper's extended commands (PRINT_START, EXCLUDE_OBJECT_DEFINE NAME=..., a macro): a
# name of two or more letters before any digit, which no G/M/T code has. OrcaSlicer's
# Klipper flavour writes them by default.
_EXTENDED = re.compile(r"([A-Za-z_][A-Za-z_][A-Za-z0-9_.]*)(?:\s+(.*))?$")
_KEY_VALUE = re.compile(r"([A-Za-z_]+)\s*=\s*(\S+)")

Vec3 = tuple[float, float, float]


class GcodeError(ValueError):
    """A G-code file could not be read or planned; the message names ``file:line``."""


@dataclass(frozen=True, slots=True)
class Move:
    """A straight head move (``length > 0``) or a stop-and-wait (``dwell_s > 0`` or a
    zero-length move such as an E-only retraction)."""

    line: int
    start: Vec3
    end: Vec3
    feed_mm_s: float
    accel_mm_s2: float
    extruding: bool
    dwell_s: float = 0.0

    @property
    def length_mm(self) -> float:
        return math.dist(self.start, self.end)


@dataclass
class _State:
    pos: list[float]
    e_mm: float = 0.0
    absolute: bool = True
    absolute_e: bool = True
    scale: float = 1.0  # mm per unit (G20: 25.4)
    feed_mm_s: float | None = None
    accel_print_mm_s2: float = 0.0
    accel_travel_mm_s2: float = 0.0


def _code_text(text: str) -> str:
    """A line without its comments and checksum. Read left to right (one regex, whichever
    comes first): a ``;`` inside a ``( )`` comment is part of that comment (the line was
    cut at it, and the rest of the parenthesis failed the line; a review, 2026-12-21); an
    unclosed ``(`` stays, for :func:`_words` to refuse."""
    text = _COMMENTS.sub(lambda m: " " if m.group(0)[0] == "(" else "", text)
    return text.split("*", 1)[0].strip()


def _words(text: str, where: str) -> list[tuple[str, float]]:
    """The letter/number words of a line's code text."""
    if (e := _EXPONENT.search(text)) is not None:
        raise GcodeError(f"{where}: a number with an exponent ({text[e.start():e.end()]}...)"
                         " is not G-code: write it out, e.g. 1000 for 1e3 (an E word after a"
                         " number, as in x10e1.5, must be a capital E)")
    words: list[tuple[str, float]] = []
    pos = 0
    while pos < len(text):
        m = _WORD.match(text, pos)
        if m is None:
            raise GcodeError(f"{where}: cannot read {text[pos:]!r} (expected a letter and"
                             " a number, e.g. X10.5)")
        value = float(m.group(2))
        if not abs(value) <= _MAX_VALUE and m.group(1) not in "Nn":  # N: line numbers
            raise GcodeError(f"{where}: the number after {m.group(1)} is too large (over"
                             f" {_MAX_VALUE:g})")
        words.append((m.group(1).upper(), value))
        pos = m.end()
    return words


def _skipped(code_text: str) -> bool:
    """Whether a line is one of the commands skipped with all that follows them."""
    if code_text == "%":
        return True
    head = _HEAD.match(code_text)
    if head is None:
        return False
    letter, number, fraction = head.group(1).upper(), int(head.group(2)), head.group(3)
    if letter == "M":
        return not (fraction is None and number in (82, 83, 204))
    return number in _SKIPPED_G


def _homed_axes(code_text: str) -> list[int] | None:
    """The axes of a ``G28`` line (all when it names none); None for any other line. Its
    axis letters may come without numbers (``G28 X Y``)."""
    head = _HEAD.match(code_text)
    if (head is None or head.group(1).upper() != "G" or int(head.group(2)) != 28
            or head.group(3) is not None):
        return None
    named = {"XYZ".index(a.upper()) for a in _AXIS_LETTERS.findall(code_text[head.end():])}
    return sorted(named) or [0, 1, 2]


def parse_gcode(lines: str | Iterable[str], source: str, accel_mm_s2: float,
                max_time_s: float = math.inf) -> list[Move]:
    """Moves of a G-code program (its text, or its lines); ``accel_mm_s2`` until an M204
    changes it. Lines past ``max_time_s`` of motion (a lower bound: length over feedrate
    plus dwells) are not read."""
    st = _State(pos=[0.0, 0.0, 0.0], accel_print_mm_s2=accel_mm_s2,
                accel_travel_mm_s2=accel_mm_s2)
    moves: list[Move] = []
    if isinstance(lines, str):
        lines = lines.removeprefix("\ufeff").split("\n")
    time_s, moved, cr_only = 0.0, False, False
    for lineno, raw in enumerate(lines, start=1):
        if time_s > max_time_s and moved:
            break  # (not before a head move: a long dwell first is not the whole program)
        where = f"{source}:{lineno}"
        line = raw.rstrip("\r\n")
        code_text = _code_text(line)
        if "\r" in code_text:
            # Lines ended by CR alone (a classic Mac's) read as one line: "one command
            # per line, found G90 and M83", or "no head moves" when it began with a
            # comment (a review, 2026-12-21). Say what the file is.
            raise GcodeError(f"{where}: a carriage return inside the line: does the file"
                             " end its lines with CR alone (a classic Mac's)? Convert them"
                             " to LF or CRLF")
        cr_only = cr_only or "\r" in line  # inside a comment: said if nothing moves
        if not code_text or _skipped(code_text):
            continue
        if (extended := _EXTENDED.match(code_text)) is not None:
            _extended(extended.group(1).upper(), extended.group(2) or "", st, where)
            continue
        homed = _homed_axes(code_text)
        if homed is not None:
            for i in homed:
                st.pos[i] = 0.0
            continue
        words = [w for w in _words(code_text, where) if w[0] != "N"]
        if not words:
            continue
        letter, number = words[0]
        if letter == "T":
            continue  # tool select: no motion
        if letter not in "GM":
            raise GcodeError(f"{where}: a line must start with a G or M command"
                             f" (got {letter}{number:g})")
        if number != int(number):
            raise GcodeError(f"{where}: unsupported command {letter}{number:g}")
        code = int(number)
        params: dict[str, float] = {}
        for p, v in words[1:]:
            if p in "GM":
                raise GcodeError(f"{where}: one command per line, found {letter}{code} and"
                                 f" {p}{v:g}")
            if p in params:
                raise GcodeError(f"{where}: {p} given twice")
            params[p] = v
        if letter == "M":
            _m_code(code, params, st, where)
        else:
            new = _g_code(code, params, st, where, lineno)
            moves.extend(new)
            time_s += sum(m.length_mm / m.feed_mm_s + m.dwell_s for m in new)
            moved = moved or any(m.length_mm > 0 for m in new)
    if not moved:
        raise GcodeError(f"{source}: no head moves (G0/G1/G2/G3) found" + (
            "; a comment held a carriage return: does the file end its lines with CR"
            " alone (a classic Mac's)? Convert them to LF or CRLF" if cr_only else ""))
    return moves


def _m_code(code: int, params: dict[str, float], st: _State, where: str) -> None:
    if code == 82:
        st.absolute_e = True
    elif code == 83:
        st.absolute_e = False
    elif code == 204:
        for key in ("S", "P", "T"):
            if key in params and not params[key] > 0:
                raise GcodeError(f"{where}: M204 {key} must be > 0 (got {params[key]:g})")
        # In the units G20/G21 set, as Marlin reads them (value_linear_units): after G20
        # they were taken as mm/s² while X and F were scaled (a review, 2026-12-21).
        if "S" in params:
            st.accel_print_mm_s2 = st.accel_travel_mm_s2 = params["S"] * st.scale
        if "P" in params:
            st.accel_print_mm_s2 = params["P"] * st.scale
        if "T" in params:
            st.accel_travel_mm_s2 = params["T"] * st.scale


def _extended(name: str, args: str, st: _State, where: str) -> None:
    """A Klipper extended command: ``SET_VELOCITY_LIMIT ACCEL=...`` sets the acceleration
    of every move, as M204 S does; every other one is skipped (no head motion)."""
    if name != "SET_VELOCITY_LIMIT":
        return
    for key, value in _KEY_VALUE.findall(args):
        if key.upper() != "ACCEL":
            continue
        try:
            accel = float(value)
        except ValueError:
            raise GcodeError(f"{where}: SET_VELOCITY_LIMIT ACCEL={value!r} is no number"
                             ) from None
        if not 0 < accel <= _MAX_VALUE:
            raise GcodeError(f"{where}: SET_VELOCITY_LIMIT ACCEL must be > 0 (got {value})")
        st.accel_print_mm_s2 = st.accel_travel_mm_s2 = accel


def _target(params: dict[str, float], st: _State) -> tuple[list[float], float]:
    """The end position and end E of a move, honouring G90/G91, M82/M83 and units."""
    end = list(st.pos)
    for i, axis in enumerate("XYZ"):
        if axis in params:
            v = params[axis] * st.scale
            end[i] = v if st.absolute else st.pos[i] + v
    e = st.e_mm
    if "E" in params:
        v = params["E"] * st.scale
        e = v if st.absolute_e else st.e_mm + v
    return end, e


def _feed(params: dict[str, float], st: _State, where: str) -> float:
    if "F" in params:
        if not params["F"] > 0:
            raise GcodeError(f"{where}: feedrate F must be > 0 mm/min (got {params['F']:g})")
        st.feed_mm_s = params["F"] * st.scale / 60.0
    if st.feed_mm_s is None:
        raise GcodeError(f"{where}: move without a feedrate (no F on this line or before)")
    return st.feed_mm_s


def _g_code(code: int, params: dict[str, float], st: _State, where: str,
            lineno: int) -> list[Move]:
    if code in (0, 1, 2, 3):
        bad = sorted(set(params) - set("XYZEF" + ("IJR" if code >= 2 else "")))
        if bad:
            raise GcodeError(f"{where}: G{code} does not take {', '.join(bad)}")
        feed = _feed(params, st, where)
        end, e = _target(params, st)
        extruding = code != 0 and e > st.e_mm
        accel = st.accel_print_mm_s2 if extruding else st.accel_travel_mm_s2
        start = (st.pos[0], st.pos[1], st.pos[2])
        if code >= 2:
            points = _arc_points(code, params, st, end, where)
        else:
            points = [(end[0], end[1], end[2])]
        d_e = e - st.e_mm
        st.pos, st.e_mm = end, e
        if math.dist(start, points[-1]) == 0 and len(points) == 1:
            if d_e == 0:
                return []  # a feedrate-only line
            # An E-only move (retraction, prime): the head stands still meanwhile.
            return [Move(lineno, start, start, feed, accel, extruding, abs(d_e) / feed)]
        out = []
        prev = start
        for p in points:
            out.append(Move(lineno, prev, p, feed, accel, extruding))
            prev = p
        return out
    if code == 4:
        bad = sorted(set(params) - {"P", "S"})
        if bad:
            # A CNC-style G4 X2 (2 s) planned a dwell of 0 without a word (a review).
            raise GcodeError(f"{where}: G4 takes P (ms) or S (s), not {', '.join(bad)}")
        dwell = params["S"] if "S" in params else params.get("P", 0.0) / 1000.0
        if dwell < 0:
            raise GcodeError(f"{where}: G4 dwell must be >= 0")
        p = (st.pos[0], st.pos[1], st.pos[2])
        return [Move(lineno, p, p, 1.0, st.accel_travel_mm_s2, False, dwell)]
    if code in (20, 21):
        st.scale = _INCH_MM if code == 20 else 1.0
    elif code in (90, 91):
        st.absolute = st.absolute_e = code == 90
    elif code == 92:
        for i, axis in enumerate("XYZ"):
            if axis in params:
                st.pos[i] = params[axis] * st.scale
        if "E" in params:
            st.e_mm = params["E"] * st.scale
    elif code in (18, 19):
        raise GcodeError(f"{where}: G{code} (arcs outside the XY plane) is not supported")
    elif code not in _IGNORED_G:
        raise GcodeError(f"{where}: unsupported G-code G{code}")
    return []


def _arc_points(code: int, params: dict[str, float], st: _State, end: list[float],
                where: str) -> list[Vec3]:
    """Chord end points of a G2 (clockwise) or G3 (counter-clockwise) arc."""
    x0, y0, z0 = st.pos
    x1, y1, z1 = end
    clockwise = code == 2
    if "R" in params:
        if "I" in params or "J" in params:
            raise GcodeError(f"{where}: G{code} takes either R or I/J, not both")
        r = params["R"] * st.scale
        chord = math.hypot(x1 - x0, y1 - y0)
        # A radius short of half the chord by 10⁻³ of the chord or less (a slicer's
        # rounding: R2.5 to X3 Y4.001) is a half circle, as Marlin takes it; it was refused
        # (a review, 2026-12-21). R0 is no arc at all.
        if chord == 0 or r == 0 or abs(r) < chord / 2 - 1e-3 * chord:
            raise GcodeError(f"{where}: G{code} R{params['R']:g} cannot reach the end point"
                             f" (chord {chord:.4g} mm)")
        h = math.sqrt(max(r * r - chord * chord / 4, 0.0))
        # Centre on the side that makes the short arc (R > 0) or the long one (R < 0).
        sign = (1 if clockwise else -1) * (1 if r > 0 else -1)
        mx, my = (x0 + x1) / 2, (y0 + y1) / 2
        cx = mx + sign * h * (y1 - y0) / chord
        cy = my - sign * h * (x1 - x0) / chord
    else:
        if "I" not in params and "J" not in params:
            raise GcodeError(f"{where}: G{code} needs I/J (centre offset) or R")
        cx = x0 + params.get("I", 0.0) * st.scale
        cy = y0 + params.get("J", 0.0) * st.scale
    radius = math.hypot(x0 - cx, y0 - cy)
    if radius == 0:
        raise GcodeError(f"{where}: G{code} has zero radius")
    if abs(math.hypot(x1 - cx, y1 - cy) - radius) > max(0.01, 1e-3 * radius):
        raise GcodeError(f"{where}: G{code} end point is not on the arc (radius"
                         f" {radius:.4g} mm at the start, {math.hypot(x1 - cx, y1 - cy):.4g}"
                         " mm at the end)")
    a0 = math.atan2(y0 - cy, x0 - cx)
    a1 = math.atan2(y1 - cy, x1 - cx)
    sweep = a1 - a0
    if clockwise:
        if sweep >= 0:
            sweep -= 2 * math.pi
    elif sweep <= 0:
        sweep += 2 * math.pi
    n = min(ARC_MAX_CHORDS, max(1, math.ceil(abs(sweep) * radius / ARC_SEGMENT_MM)))
    pts: list[Vec3] = []
    for k in range(1, n):
        a = a0 + sweep * k / n
        pts.append((cx + radius * math.cos(a), cy + radius * math.sin(a),
                    z0 + (z1 - z0) * k / n))
    pts.append((x1, y1, z1))
    return pts


def load_gcode(path: str | Path, accel_mm_s2: float,
               max_time_s: float = math.inf) -> list[Move]:
    """Read and parse a G-code file, line by line and as far as ``max_time_s`` of motion
    reaches (see :func:`parse_gcode`); errors name ``file:line``."""
    p = Path(path)

    def decoded(f: Iterable[bytes]) -> Iterator[str]:
        # Line by line, so a byte that is not UTF-8 is named by its line (decoded in
        # 8 kB chunks it was "after line 230" for line 251; a review, 2026-12-21).
        for lineno, line in enumerate(f, 1):
            raw = line.removeprefix(b"\xef\xbb\xbf") if lineno == 1 else line  # a BOM
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise GcodeError(f"{p}:{lineno}: not UTF-8 text (byte 0x{raw[exc.start]:02x}"
                                 f" at byte {exc.start + 1} of the line): is it a G-code"
                                 " file?") from None
            yield text

    try:
        # Lines end at LF only (a CR before it is stripped), never at the form feeds or
        # U+2028 that str.splitlines() also split on: a binary file's lines are split so.
        with p.open("rb") as f:
            return parse_gcode(decoded(f), str(p), accel_mm_s2, max_time_s)
    except OSError as exc:
        raise GcodeError(f"{p}: cannot read: {exc.strerror}") from exc
