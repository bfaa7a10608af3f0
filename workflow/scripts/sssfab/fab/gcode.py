"""The project's G-code: milling programs for one piece, and a reader of them.

Coordinates are the piece's machine frame (:mod:`sssfab.fab.heightfield`) in
the work offset's system: origin at the stock's corner x = y = 0, Z = 0 on the
table under the piece's flat side, Z up, mm. Programs use a small subset of
RS-274/NGC (LinuxCNC's dialect), which :func:`parse_program` reads:

* G0 (rapid), G1 (feed) with X, Y, Z, absolute (G90), mm (G21), XY plane
  (G17), feed per minute (G94) F; G54 to G59; G43 H (tool length offset),
  G49; G40 (no cutter compensation), G80 (no canned cycle), G64 P (path
  blending, within a tolerance P mm where given); G53 G0 Z (a rapid in machine
  coordinates: read as straight up, out of the work frame); T, M6 (tool
  change); S, M3, M5 (spindle); M7, M8, M9 (coolant); M2, M30; N line
  numbers, an O program number alone on its line, comments in parentheses or
  after ";", "%" delimiters.

Every program starts with the safety line ``G21 G90 G17 G94 G40 G80 G64 P<t>``
(t: ``chord_tolerance_mm``; the ``fanuc`` post writes G64 without P, and wraps
the program between "%" lines with an O program number after the first),
changes the tool only where the next operation's
differs, runs the configured coolant (``coolant``: M8 flood, M7 mist or air
blast, nothing dry) while cutting, and ends with the spindle and coolant off,
the length offset cancelled and the spindle raised to the machine's top of
travel (``G53 G0 Z0.0000``) before M30.

The milling settings are the config's (:class:`sssfab.fab.mill.MillSettings`):
the tools, the safe height above the top of the thickest block within the
stock's tolerance (every rapid across the piece happens there), the work offset, the coolant, the rapid speed of the time
estimate and each tool's cutting data in the piece's material
(:meth:`sssfab.fab.mill.MillSettings.cutting`), set at its tool change.

A cut is reached by a rapid to the safe height, across, and down to just
above the material near its first point, then a plunge at the plunge feed
to that point, which lies beside the stock or where no material is left
(:mod:`sssfab.fab.toolpath`): tools enter material sideways or on a
ramp, never straight down. Feed moves use the plunge feed where they go down more
steeply than 45 degrees, the cutting feed otherwise. Numbers have four
decimals (0.0001 mm).
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

import numpy as np

from ..io import atomic_path
from . import cuts, toolpath
from .heightfield import Piece
from .machining import Stock
from .mill import CuttingData, MillSettings
from .tools import Tool

DECIMALS = 4
#: The M code that starts each ``coolant`` setting but dry (the air blast on the mist output).
COOLANT_ON = {"flood": "M8", "mist": "M7", "air": "M7"}
_SCALE = 10**DECIMALS
_UNKNOWN = (math.nan, math.nan, math.nan)


class Move(NamedTuple):
    """One straight move (mm, work coordinates; nan where the position is unknown).

    kind: "rapid" (G0) or "feed" (G1); tool: the tool in the spindle (None
    before the first change); length_offset: H of the active G43 (None
    without); feed_mm_min: None for rapids; spindle_rpm: 0 when stopped;
    work_offset: "G54".."G59"; line: 1-based line of the program.
    """

    kind: str
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    tool: int | None
    length_offset: int | None
    feed_mm_min: float | None
    spindle_rpm: float
    work_offset: str
    line: int


def _number(q: int) -> str:
    """A coordinate in units of 10^-DECIMALS mm, written with DECIMALS decimals."""
    sign = "-" if q < 0 else ""
    whole, fraction = divmod(abs(q), _SCALE)
    return f"{sign}{whole}.{fraction:0{DECIMALS}d}"


class _Program:
    """Lines of a program being written, its modal state and what its moves add up to."""

    def __init__(self, rapid_mm_min: float):
        self.lines: list[str] = []
        self.cutting: CuttingData | None = None  # the tool's in the spindle
        self.rapid_mm_min = rapid_mm_min
        self.position: list[int | None] = [None, None, None]  # in units of 10^-DECIMALS mm; None: unknown
        self.motion: str | None = None
        self.feed: float | None = None
        self.counts = {"rapid": 0, "feed": 0}
        self.lengths = {"rapid": 0.0, "feed": 0.0}
        self.minutes = 0.0

    def emit(self, line: str):
        self.lines.append(line)

    def forget_position(self):
        self.position = [None, None, None]

    def raise_to_machine_top(self):
        """A rapid to the machine's Z0, the top of its travel (G53: machine coordinates; its length is unknown)."""
        self.lines.append("G53 G0 Z0.0000")
        self.motion = "G0"
        self.counts["rapid"] += 1
        self.forget_position()

    def move(self, kind: str, target):
        """A G0 ("rapid") or G1 ("feed") to ``target`` (x, y, z in mm; None keeps an axis)."""
        self._go(kind, [self.position[a] if target[a] is None else int(round(target[a] * _SCALE)) for a in range(3)])

    def cut(self, points: np.ndarray):
        """Feed moves through ``points`` [n, 3] (mm) from the current position."""
        for q in np.rint(points * _SCALE).astype(np.int64).tolist():
            self._go("feed", q)

    def _go(self, kind: str, q: list):
        """The line of a move to ``q`` (10^-DECIMALS mm): changed axes only, the feed by the move's slope."""
        position = self.position
        words = ["XYZ"[a] + _number(q[a]) for a in range(3) if q[a] is not None and q[a] != position[a]]
        if not words:
            return
        code = "G0" if kind == "rapid" else "G1"
        if code != self.motion:
            words.insert(0, code)
            self.motion = code
        known = None not in position
        run = math.hypot(q[0] - position[0], q[1] - position[1]) / _SCALE if known else 0.0
        drop = (position[2] - q[2]) / _SCALE if known else 0.0
        length = math.hypot(run, drop)
        if kind == "feed":
            feed = self.cutting.plunge_mm_min if drop > run else self.cutting.feed_mm_min
            if feed != self.feed:
                words.append(f"F{feed:.1f}")
                self.feed = feed
            self.minutes += length / feed
        else:
            self.minutes += length / self.rapid_mm_min
        self.counts[kind] += 1
        self.lengths[kind] += length
        self.position = q
        self.lines.append(" ".join(words))


def _comment(text: str) -> str:
    """A G-code comment of ``text`` (parentheses in it would end it early)."""
    return "(" + text.replace("(", "[").replace(")", "]") + ")"


def _cutting_words(cutting: CuttingData) -> str:
    return (f"spindle {cutting.spindle_rpm:.0f} rpm, feed {cutting.feed_mm_min:.1f} mm/min, plunge "
            f"{cutting.plunge_mm_min:.1f} mm/min")


def _tool_words(tool: Tool) -> str:
    return f"T{tool.number} {tool.kind} {tool.diameter_mm:.3f} mm, flutes {tool.flute_length_mm:.1f} mm"


def program_text(piece: Piece, stock: Stock, mill: MillSettings, operations: list[cuts.Operation],
                 number: int = 1) -> tuple[str, dict]:
    """The program that runs ``operations`` (from :func:`toolpath.plan`), and its statistics (see write_program);
    ``number``: the program number of the ``fanuc`` post (O<number>)."""
    program = _Program(mill.rapid_mm_min)
    if mill.post == "fanuc":
        if not 1 <= number <= 9999:
            raise ValueError(f"program number {number}: a Fanuc O number is 1 to 9999")
        program.emit("%")
        program.emit(f"O{number:04d} {_comment(piece.name)}")
    safe = stock.max_top_mm + mill.safe_height_mm
    x_size, y_size = stock.size_mm
    header = [
        "sssfab milling program",
        f"piece {piece.name}: layer {piece.layer}, material {piece.material}, flat side {piece.flat}",
        f"stock {x_size:.3f} x {y_size:.3f} x {stock.top_mm:.3f} mm (x, y, Z), thickness within +-"
        f"{stock.tolerance_mm:.3f} mm: safe for any block up to {stock.max_top_mm:.3f} mm",
        f"work offset {mill.work_offset}: origin at the stock corner x = y = 0, Z = 0 on the table "
        "under the flat side, Z up; units mm",
        f"safe height Z {safe:.3f} mm; coolant: {mill.coolant}",
    ] + ["tool " + _tool_words(op.tool) + f": {op.name}; " + _cutting_words(mill.cutting(op.tool, piece.material))
         for op in operations]
    for text in header:
        program.emit(_comment(text))
    blending = f" P{mill.chord_tolerance_mm:.4f}" if mill.post == "linuxcnc" else ""
    program.emit(f"G21 G90 G17 G94 G40 G80 G64{blending}")
    program.emit(mill.work_offset)
    program.emit("G49")
    per_operation = []
    spindle_tool = None
    for operation in operations:
        tool = operation.tool
        before = (dict(program.counts), dict(program.lengths), program.minutes)
        program.emit(_comment(f"{operation.name}: {_tool_words(tool)}, {len(operation.cuts)} cuts"))
        if tool.number != spindle_tool:
            program.emit("M5")
            program.emit(f"T{tool.number} M6")
            program.emit(f"G43 H{tool.number}")
            program.forget_position()
            program.cutting = mill.cutting(tool, piece.material)
            program.feed = None
            program.emit(f"S{program.cutting.spindle_rpm:.0f} M3")
            if mill.coolant in COOLANT_ON:
                program.emit(COOLANT_ON[mill.coolant])
            spindle_tool = tool.number
        for cut in operation.cuts:
            first = cut.points[0]
            approach = min(safe, cut.material_top_mm + cuts.CLEARANCE_MM)
            program.move("rapid", (None, None, safe))
            program.move("rapid", (first[0], first[1], None))
            if first[2] >= approach:
                program.move("rapid", (None, None, first[2]))
            else:
                program.move("rapid", (None, None, approach))
                program.move("feed", (None, None, first[2]))
            program.cut(cut.points[1:])
            program.move("rapid", (None, None, safe))
        per_operation.append({
            "operation": operation.name,
            "tool": tool.number,
            "cuts": len(operation.cuts),
            "feed_moves": program.counts["feed"] - before[0]["feed"],
            "feed_length_mm": program.lengths["feed"] - before[1]["feed"],
            "minutes": program.minutes - before[2],
        })
    program.emit("M5")
    if mill.coolant in COOLANT_ON:
        program.emit("M9")
    program.emit("G49")
    program.raise_to_machine_top()
    program.emit("M30")
    if mill.post == "fanuc":
        program.emit("%")
    text = "\n".join(program.lines) + "\n"
    stats = {
        "lines": len(program.lines),
        "bytes": len(text.encode()),
        "moves": dict(program.counts),
        "length_mm": dict(program.lengths),
        "minutes": program.minutes,
        "operations": per_operation,
    }
    return text, stats


def write_program(path, piece: Piece, stock: Stock, mill: MillSettings, number: int = 1) -> dict:
    """Plan and write the milling program of ``piece``.

    Returns statistics: "lines", "bytes"; "moves" and "length_mm" ({"rapid", "feed"},
    mm); "minutes" (estimated: feed moves at their feed, rapids at
    rapid_mm_min, tool changes not counted); "operations" (per operation:
    tool, cuts, feed_moves, feed_length_mm, minutes). ``number``: the program
    number of the ``fanuc`` post.
    """
    operations = toolpath.plan(piece, stock, mill)
    text, stats = program_text(piece, stock, mill, operations, number)
    with atomic_path(path) as temporary:
        temporary.write_text(text)
    return stats


# --- Reading -------------------------------------------------------------------------------------

_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")
#: A line of upper-case words separated by single spaces (what the writer emits): read without further checks.
_PLAIN_LINE = re.compile(r"(?:[A-Z][-+]?(?:\d+\.?\d*|\.\d+) ?)+")
_G_CODES = {0, 1, 17, 21, 40, 43, 49, 53, 54, 55, 56, 57, 58, 59, 64, 80, 90, 94}
_M_CODES = {2, 3, 5, 6, 7, 8, 9, 30}
_LETTERS = set("GMNTSFHPXYZ")
_PROGRAM_NUMBER = re.compile(r"O\d{1,4}")


def _strip_comments(text: str, where: str) -> str:
    out, depth = [], False
    for char in text:
        if depth:
            if char == ")":
                depth = False
            continue
        if char == "(":
            depth = True
        elif char == ";":
            break
        elif char == ")":
            raise ValueError(f"{where}: ')' without '('")
        else:
            out.append(char)
    if depth:
        raise ValueError(f"{where}: comment not closed with ')'")
    return "".join(out)


def _words(code: str, where: str) -> list[tuple[str, float]]:
    if _PLAIN_LINE.fullmatch(code):
        return [(letter, float(value)) for letter, value in _WORD.findall(code)]
    code = "".join(code.split()).upper()
    words, at = [], 0
    for match in _WORD.finditer(code):
        if match.start() != at:
            raise ValueError(f"{where}: cannot read {code[at:match.start()]!r}")
        words.append((match.group(1), float(match.group(2))))
        at = match.end()
    if at != len(code):
        raise ValueError(f"{where}: cannot read {code[at:]!r}")
    return words


def _code(letter: str, value: float, allowed: set, where: str) -> int:
    if value != int(value) or int(value) not in allowed:
        raise ValueError(f"{where}: unsupported word {letter}{value:g}; this reader knows {letter} "
                         f"{sorted(allowed)}")
    return int(value)


class _Modal:
    """The modal state of a program being read (see :func:`parse_program`)."""

    def __init__(self):
        self.position = list(_UNKNOWN)
        self.motion = self.feed = self.selected = self.tool = self.length_offset = self.speed = None
        self.work_offset = "G54"
        self.units = self.distance = self.ended = False
        self.spindle = 0.0

    def apply(self, seen: dict, g_codes: list, m_codes: list, where: str):
        """The effect of a line's words other than X, Y, Z, in LinuxCNC's order of execution."""
        motions = [g for g in g_codes if g in (0, 1)]
        offsets = [g for g in g_codes if g in (43, 49)]
        systems = [g for g in g_codes if 54 <= g <= 59]
        if len(motions) > 1 or len(offsets) > 1 or len(systems) > 1:
            raise ValueError(f"{where}: more than one G code of one modal group")
        self.units |= 21 in g_codes
        self.distance |= 90 in g_codes
        if "F" in seen:
            self.set_feed(seen["F"], where)
        if "S" in seen:
            self.speed = seen["S"]
        if "T" in seen:
            self.selected = int(seen["T"])
        if 6 in m_codes:
            if self.selected is None:
                raise ValueError(f"{where}: M6 without a tool selected by T")
            self.tool, self.spindle = self.selected, 0.0
            self.position = list(_UNKNOWN)
        if 5 in m_codes:
            self.spindle = 0.0
        if 3 in m_codes:
            if not self.speed:
                raise ValueError(f"{where}: M3 without a spindle speed S")
            self.spindle = self.speed
        if "H" in seen and offsets != [43]:
            raise ValueError(f"{where}: H without G43")
        if "P" in seen and 64 not in g_codes:
            raise ValueError(f"{where}: P (a path tolerance) belongs to G64 only")
        if offsets == [43]:
            self.length_offset = int(seen.get("H", self.tool if self.tool is not None else 0))
            self.position[2] = math.nan
        elif offsets == [49]:
            self.length_offset = None
            self.position[2] = math.nan
        if systems:
            if f"G{systems[0]}" != self.work_offset:
                self.position = list(_UNKNOWN)
            self.work_offset = f"G{systems[0]}"
        if motions:
            self.motion = motions[0]
        self.ended = 2 in m_codes or 30 in m_codes

    def set_feed(self, value: float, where: str):
        if not value > 0:
            raise ValueError(f"{where}: feed F{value:g}: expected a positive feed (mm/min)")
        self.feed = value

    def move(self, axes: list, number: int) -> Move:
        """The move to ``axes`` (x, y, z; None keeps one) from the current position."""
        where = f"line {number}"
        if self.motion is None:
            raise ValueError(f"{where}: coordinates without G0 or G1")
        if not (self.units and self.distance):
            raise ValueError(f"{where}: motion before G21 (mm) and G90 (absolute) are set")
        if self.motion == 1 and self.feed is None:
            raise ValueError(f"{where}: G1 without a feed rate F")
        start = self.position
        end = [start[a] if axes[a] is None else axes[a] for a in range(3)]
        self.position = end
        rapid = self.motion == 0
        return Move("rapid" if rapid else "feed", tuple(start), tuple(end), self.tool, self.length_offset,
                    None if rapid else self.feed, self.spindle, self.work_offset, number)


_AXES = {"X": 0, "Y": 1, "Z": 2}


def parse_program(text: str) -> list[Move]:
    """The moves of a program in the project's G-code subset (module docstring).

    Modal state (motion, feed, tool, length offset, spindle, work offset, G54
    until set) is carried from line to line. A tool change leaves the position
    unknown (the tool-change position), G43, G49 and a change of work offset
    leave Z or all axes unknown, until the program names them again; a G53 G0 Z is a
    rapid straight up to Z = +inf (the machine's Z, out of the work frame), after which Z is unknown. Raises
    ValueError naming the line for any word, code or construct outside the
    subset, a motion before G21 and G90, a feed move without a feed rate, or
    text after M2/M30.
    """
    moves: list[Move] = []
    state = _Modal()
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if stripped == "%":
            continue
        code = _strip_comments(stripped, f"line {number}") if any(c in stripped for c in "();") else stripped
        if not code.strip():
            continue
        where = f"line {number}"
        if _PROGRAM_NUMBER.fullmatch(code.strip()):
            if moves or state.tool is not None:
                raise ValueError(f"{where}: a program number after the program's start")
            continue
        if state.ended:
            raise ValueError(f"{where}: {code.strip()!r} after the end of the program (M2/M30)")
        axes: list = [None, None, None]
        seen: dict[str, float] = {}
        g_codes, m_codes = [], []
        for letter, value in _words(code, where):
            if letter in _AXES and axes[_AXES[letter]] is None:
                axes[_AXES[letter]] = value
            elif letter == "G":
                g_codes.append(_code("G", value, _G_CODES, where))
            elif letter == "M":
                m_codes.append(_code("M", value, _M_CODES, where))
            elif letter in seen or letter in _AXES:
                raise ValueError(f"{where}: {letter} given twice")
            elif letter not in _LETTERS:
                raise ValueError(f"{where}: unsupported word {letter}{value:g}; this reader knows "
                                 f"{''.join(sorted(_LETTERS))}")
            else:
                seen[letter] = value
        if g_codes or m_codes or len(seen) > ("F" in seen):
            state.apply(seen, g_codes, m_codes, where)
        elif seen:
            state.set_feed(seen["F"], where)
        if 53 in g_codes:
            if state.motion != 0 or axes[0] is not None or axes[1] is not None or axes[2] is None:
                raise ValueError(f"{where}: G53 only as a rapid in Z (G53 G0 Z...)")
            axes[2] = math.inf  # up, out of the work frame, to a machine position the reader does not know
        if axes != [None, None, None]:
            moves.append(state.move(axes, number))
        if 53 in g_codes:
            state.position[2] = math.nan
    return moves
