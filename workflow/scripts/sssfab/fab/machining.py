"""Material removal of a milling program on a Z-map, and the program's verification.

Frame: the piece's machine frame (:mod:`sssfab.fab.heightfield`), lengths in mm.
The stock is a block over the piece's footprint [0, X] x [0, Y] from Z = 0 to
its top. For a 3-axis job the remaining stock is a height field seen from
above (a Z-map): heights at the nodes x = i px, y = j py of a fine grid.

A straight move of the tool tip from P1 to P2 sweeps the tool; its lower
envelope at a node q is, over the parameters t in [0, 1] at which the node is
within the tool radius R of the axis (an interval [ta, tb], from a quadratic),
the lowest point of the tool's cutting surface:

* flat end: min z(t) over [ta, tb], at one end of the interval (z is linear);
* ball: min over t of c(t) - sqrt(R^2 - d(t)^2), c = z + R the centre and d
  the node's distance from the axis. With u the move's horizontal part, dz
  its rise, t0 the parameter of closest approach and e the node's distance
  from the move's line, d(t)^2 = e^2 + |u|^2 (t - t0)^2, so the function is
  convex in t (linear minus the root of a concave quadratic); its stationary
  point is t0 + tau, tau = -dz sqrt((R^2 - e^2) / (|u|^2 (|u|^2 + dz^2))), and
  clipped to [ta, tb] = t0 -+ sqrt(R^2 - e^2) / |u| (within [0, 1]) it is the
  minimiser.

A node at exactly the tool radius (common on regular grids) counts as reached
(``REACH_SLACK``), so rounding cannot put it inside one move and outside the
next.

The moves are swept pass by pass (a pass: consecutive moves of one kind,
rapid or feed, and one tool; a cut between two retracts, or the rapids
between two cuts; a plunge, a feed move straight down, is a pass of its
own), in program order; what a pass removes (its depth of cut, how far up
the flutes the stock it met reached) is known exactly at the nodes. Moves
from an unknown position (the first after a tool change, whose machine
position is the tool-change position above the stock) are not swept;
:func:`verify` checks that they travel above the stock.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .heightfield import Piece
from .tools import Tool

if TYPE_CHECKING:
    from .gcode import Move
    from .mill import MillSettings

log = logging.getLogger(__name__)

#: Most material (mm) a program may remove below the piece's surface.
OVERCUT_LIMIT_MM = 0.005
#: Slack (mm) of the depth-of-cut, rapid and flute checks: G-code rounding (0.0001 mm) and floating point.
CHECK_TOLERANCE_MM = 5e-4
#: Seconds between progress lines of a long simulation.
PROGRESS_SECONDS = 5.0
#: A node within the tool radius times sqrt(REACH_SLACK) counts as reached (a node at exactly the radius,
#: common on regular grids, would otherwise be in or out by rounding, differently for each move).
REACH_SLACK = 1.0 + 1e-9
#: (Move, node) pairs evaluated together by the simulation (bounds its temporary arrays).
PAIRS_PER_CHUNK = 1 << 16


@dataclass(frozen=True)
class Stock:
    """The raw block: the footprint [0, X] x [0, Y] (``size_mm``) from Z = 0 to ``top_mm`` (mm).

    ``top_mm`` is the nominal thickness; a block as bought may be up to
    ``tolerance_mm`` thinner or thicker. Programs are planned for the thickest
    (:attr:`max_top_mm`): their first level, approach and safe height start
    from it, so that every cut stays within the step down and every rapid
    clears the block for any thickness within the tolerance.
    """

    size_mm: tuple[float, float]
    top_mm: float
    tolerance_mm: float = 0.0

    def __post_init__(self):
        if len(self.size_mm) != 2 or not all(np.isfinite(self.size_mm)) or min(self.size_mm) <= 0:
            raise ValueError(f"stock size_mm = {self.size_mm}: expected two positive lengths (x, y)")
        if not (np.isfinite(self.top_mm) and self.top_mm > 0):
            raise ValueError(f"stock top_mm = {self.top_mm}: expected a positive height")
        if not 0 <= self.tolerance_mm < self.top_mm:
            raise ValueError(f"stock tolerance_mm = {self.tolerance_mm}: expected a length >= 0 below the "
                             f"thickness {self.top_mm}")

    @property
    def max_top_mm(self) -> float:
        """The thickest block within the tolerance (mm)."""
        return self.top_mm + self.tolerance_mm

    @property
    def min_top_mm(self) -> float:
        """The thinnest block within the tolerance (mm)."""
        return self.top_mm - self.tolerance_mm

    def as_bought(self, top_mm: float) -> "Stock":
        """The block as it is on the table, ``top_mm`` thick (within the tolerance)."""
        if not self.min_top_mm - 1e-9 <= top_mm <= self.max_top_mm + 1e-9:
            raise ValueError(f"a block of {top_mm} mm is outside the stock's {self.top_mm} +- {self.tolerance_mm} mm")
        return Stock(self.size_mm, float(top_mm))

    @classmethod
    def for_piece(cls, piece: Piece, allowance_mm: float, heights_mm=(), tolerance_mm: float = 0.0) -> "Stock":
        """The block ``piece`` is milled from: even the thinnest within ``tolerance_mm`` leaves ``allowance_mm``
        above the piece's highest point. Its thickness is the thinnest of ``heights_mm`` (the thicknesses one
        can buy) that does; with none given, exactly that much."""
        if not allowance_mm >= 0:
            raise ValueError(f"stock allowance_mm = {allowance_mm}: expected a length >= 0")
        if not tolerance_mm >= 0:
            raise ValueError(f"stock tolerance_mm = {tolerance_mm}: expected a length >= 0")
        needed = float(piece.machining_heights().nodes.max()) + allowance_mm + tolerance_mm
        top = needed
        if len(heights_mm):
            fitting = [float(h) for h in heights_mm if h >= needed - 1e-9]
            if not fitting:
                raise ValueError(f"piece {piece.name}: needs stock at least {needed:.3f} mm thick (its highest point, "
                                 f"the allowance {allowance_mm} mm and the tolerance {tolerance_mm} mm); the thickest "
                                 f"of fabrication.mill.stock_heights_mm is {max(heights_mm)} mm")
            top = min(fitting)
        return cls(tuple(float(v) for v in piece.extent_mm), top, float(tolerance_mm))


@dataclass(frozen=True)
class ZMap:
    """Stock heights [ny, nx] (mm) at the nodes x = i * pitch_mm[0], y = j * pitch_mm[1]."""

    heights: np.ndarray
    pitch_mm: tuple[float, float]

    @classmethod
    def of_stock(cls, stock: Stock, pitch_mm: float) -> "ZMap":
        """The uncut stock on a grid at most ``pitch_mm`` apart that ends on the footprint's edges."""
        if not pitch_mm > 0:
            raise ValueError(f"Z-map pitch_mm = {pitch_mm}: expected a positive length")
        nx, ny = (int(np.ceil(extent / pitch_mm - 1e-9)) + 1 for extent in stock.size_mm)
        pitch = (stock.size_mm[0] / (nx - 1), stock.size_mm[1] / (ny - 1))
        return cls(np.full((ny, nx), float(stock.top_mm)), pitch)

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Node coordinates x [nx] and y [ny] (mm)."""
        ny, nx = self.heights.shape
        return np.arange(nx) * self.pitch_mm[0], np.arange(ny) * self.pitch_mm[1]


def _envelope(tool: Tool, vertical: bool, x1, y1, z1, ux, uy, dz, x, y):
    """Lower envelope of ``tool`` swept from tip (x1, y1, z1) by (ux, uy, dz), at nodes (x, y) (broadcast arrays).

    ``vertical``: the moves have no horizontal part (then ux, uy are ignored).
    Returns (envelope, whether the tool passes over the node, lowest tip height
    while it does); the envelope is meaningless where it does not pass.
    """
    radius2 = tool.radius_mm**2
    reach2 = radius2 * REACH_SLACK
    wx, wy = x - x1, y - y1
    w2 = wx**2 + wy**2
    if vertical:
        bottom = np.minimum(z1, z1 + dz)
        if tool.kind == "flat":
            return bottom + 0.0 * w2, w2 <= reach2, bottom
        return bottom + tool.radius_mm - np.sqrt(np.maximum(radius2 - w2, 0.0)), w2 <= reach2, bottom
    uu = ux**2 + uy**2
    t0 = (wx * (ux / uu) + wy * (uy / uu))  # parameter of closest approach
    e2 = w2 - t0 * t0 * uu  # squared distance from the move's line
    half = np.sqrt(np.maximum(reach2 - e2, 0.0) / uu)
    ta, tb = np.maximum(t0 - half, 0.0), np.minimum(t0 + half, 1.0)
    passes = (e2 <= reach2) & (ta <= tb)
    across = np.sqrt(np.maximum(radius2 - e2, 0.0))
    lowest_tip = z1 + dz * np.where(dz >= 0.0, ta, tb)
    if tool.kind == "flat":
        return lowest_tip, passes, lowest_tip
    t = np.minimum(np.maximum(t0 + across * (-dz / np.sqrt(uu * (uu + dz**2))), ta), tb)
    off = t - t0
    d2 = e2 + uu * off * off
    envelope = (z1 + tool.radius_mm) + dz * t - np.sqrt(np.maximum(radius2 - d2, 0.0))
    return envelope, passes, lowest_tip


@dataclass(frozen=True)
class Pass:
    """Consecutive moves [first, stop) of one kind and one tool, and what they removed (mm).

    kind: "rapid", "feed" or "plunge" (one feed move straight down); depth_mm:
    the most the pass lowered the stock anywhere; engagement_mm: how far above
    the tool's lowest tip the stock it cut stood when the pass began (an upper
    bound of the flute length in use).
    """

    first: int
    stop: int
    kind: str
    tool: int
    depth_mm: float
    engagement_mm: float


def _pass_kind(move: "Move") -> str:
    """The pass kind of a move: "plunge" for a feed move straight down, else its own kind."""
    if move.kind == "feed" and move.start[:2] == move.end[:2] and move.end[2] < move.start[2]:
        return "plunge"
    return move.kind


def _passes(moves: "list[Move]", swept: np.ndarray) -> list[tuple[int, int, str]]:
    """[first, stop) and kind of each run of swept moves of one pass kind and one tool; a plunge runs alone."""
    bounds = []
    for k, move in enumerate(moves):
        if not swept[k]:
            continue
        kind = _pass_kind(move)
        if (bounds and bounds[-1][1] == k and kind != "plunge" and bounds[-1][2] == kind
                and moves[k - 1].tool == move.tool):
            bounds[-1][1] = k + 1
        else:
            bounds.append([k, k + 1, kind])
    return [tuple(b) for b in bounds]


def _sweep(tool: Tool, a: np.ndarray, b: np.ndarray, zmap: ZMap) -> tuple[float, float]:
    """Lower ``zmap`` (in place) by the tool moving from tips a [n, 3] to b [n, 3]: one pass.

    Returns the pass's depth of cut and flute engagement (mm, see :class:`Pass`).
    """
    heights = zmap.heights
    xs, ys = zmap.coordinates()
    (px, py), (ny, nx) = zmap.pitch_mm, heights.shape
    radius = tool.radius_mm
    i0 = np.maximum(np.ceil((np.minimum(a[:, 0], b[:, 0]) - radius) / px).astype(np.int64), 0)
    i1 = np.minimum(np.floor((np.maximum(a[:, 0], b[:, 0]) + radius) / px).astype(np.int64), nx - 1)
    j0 = np.maximum(np.ceil((np.minimum(a[:, 1], b[:, 1]) - radius) / py).astype(np.int64), 0)
    j1 = np.minimum(np.floor((np.maximum(a[:, 1], b[:, 1]) + radius) / py).astype(np.int64), ny - 1)
    width, rows = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    # A move whose tip stays above all the stock removes nothing.
    touching = np.flatnonzero((np.minimum(a[:, 2], b[:, 2]) < heights.max()) & (width > 0) & (rows > 0))
    if not len(touching):
        return 0.0, 0.0
    box = (slice(int(j0[touching].min()), int(j1[touching].max()) + 1),
           slice(int(i0[touching].min()), int(i1[touching].max()) + 1))
    before = heights[box].copy()
    # Moves sorted by box size (vertical ones apart), swept in chunks on padded boxes [moves, rows, columns].
    vertical = (a[:, 0] == b[:, 0]) & (a[:, 1] == b[:, 1])
    order = touching[np.lexsort((width[touching], rows[touching], vertical[touching]))]
    sizes = np.cumsum(width[order] * rows[order])
    splits = np.flatnonzero((np.diff(sizes // PAIRS_PER_CHUNK) > 0) | (np.diff(vertical[order]) != 0)) + 1
    engagement = 0.0
    for chunk in np.split(order, splits):
        ii, jj = i0[chunk, None] + np.arange(width[chunk].max()), j0[chunk, None] + np.arange(rows[chunk].max())
        inside = (ii <= i1[chunk, None])[:, None, :] & (jj <= j1[chunk, None])[:, :, None]
        ii, jj = np.minimum(ii, box[1].stop - 1), np.minimum(jj, box[0].stop - 1)
        start, delta = a[chunk, :, None, None], (b - a)[chunk, :, None, None]
        envelope, reached, lowest_tip = _envelope(tool, bool(vertical[chunk[0]]), start[:, 0], start[:, 1],
                                                  start[:, 2], delta[:, 0], delta[:, 1], delta[:, 2],
                                                  xs[ii][:, None, :], ys[jj][:, :, None])
        stood = before[(jj - box[0].start)[:, :, None], (ii - box[1].start)[:, None, :]]
        cuts = inside & reached & (envelope < stood)
        if cuts.any():
            engagement = max(engagement, float((stood - lowest_tip)[cuts].max()))
            np.minimum.at(heights.ravel(), (jj[:, :, None] * nx + ii[:, None, :])[cuts], envelope[cuts])
    return float((before - heights[box]).max()), engagement


def _remove(moves: "list[Move]", tools: dict[int, Tool], stock: Stock,
            pitch_mm: float) -> tuple[ZMap, list[Pass], np.ndarray]:
    """Sweep the moves over the stock, pass by pass: (Z-map, passes, swept mask [len(moves)])."""
    zmap = ZMap.of_stock(stock, pitch_mm)
    starts = np.array([move.start for move in moves], float).reshape(-1, 3)
    ends = np.array([move.end for move in moves], float).reshape(-1, 3)
    swept = np.all(np.isfinite(starts), axis=1) & np.all(np.isfinite(ends), axis=1)
    for k in np.flatnonzero(swept):
        if moves[k].tool not in tools:
            raise ValueError(f"line {moves[k].line}: tool {moves[k].tool} in the spindle is not in the tool table "
                             f"{sorted(tools)}")
    passes = []
    clock = time.monotonic()
    for first, stop, kind in _passes(moves, swept):
        depth, engagement = _sweep(tools[moves[first].tool], starts[first:stop], ends[first:stop], zmap)
        passes.append(Pass(first, stop, kind, moves[first].tool, depth, engagement))
        if time.monotonic() - clock > PROGRESS_SECONDS:
            log.info("simulated %d of %d moves", stop, len(moves))
            clock = time.monotonic()
    return zmap, passes, swept


def simulate(moves: "list[Move]", tools: dict[int, Tool], stock: Stock, pitch_mm: float) -> ZMap:
    """The stock left by ``moves`` (program order, :class:`sssfab.fab.gcode.Move`) on a Z-map of ``pitch_mm``."""
    return _remove(moves, tools, stock, pitch_mm)[0]


def _lines(moves, first: int, stop: int) -> str:
    return f"lines {moves[first].line}-{moves[stop - 1].line}" if stop - first > 1 else f"line {moves[first].line}"


def verify(piece: Piece, moves: "list[Move]", stock: Stock, mill: "MillSettings", pitch_mm: float) -> dict:
    """Check a program's moves against the piece by material removal on a Z-map of ``pitch_mm``.

    ``mill``: the milling settings (its tools; the roughing and rest tools must cut
    within its stepdown). The report: "ok" and "problems" (each names lines of the
    program); "overcut_mm" (most removed below the surface, the exact surface
    :meth:`Heightfield.at` at each node; at most ``OVERCUT_LIMIT_MM``);
    "undercut_mm" (left above the surface: max, mean, p99); "rapids" (passes
    of rapid moves and the most they removed: nothing); "plunges" (feed moves
    straight down, how many removed material and the most one removed: none
    may, since the tool table does not say which tools cut at their centre);
    "depth_of_cut_mm" (per tool, the deepest pass; for the roughing and rest
    tools at most stepdown_mm); "flute_engagement_mm" (per tool; at most its
    flute length); "positioning_moves" (moves from an unknown position, which
    must be rapids above the stock); "stock_top_mm", the block simulated: the
    thickest within the stock's tolerance (the deepest first cuts, the highest
    material under the rapids; the surface left is the same for any);
    "pitch_mm", "moves", "passes".
    """
    tools = mill.tools
    stock = stock.as_bought(stock.max_top_mm)
    zmap, passes, swept = _remove(moves, tools, stock, pitch_mm)
    xs, ys = zmap.coordinates()
    xx, yy = np.meshgrid(xs, ys)
    left = zmap.heights - piece.machining_heights().at(xx, yy)
    problems = []
    overcut = float(max(0.0, -left.min()))
    if overcut > OVERCUT_LIMIT_MM:
        j, i = np.unravel_index(np.argmin(left), left.shape)
        problems.append(f"overcut {overcut:.4f} mm below the surface at x = {xs[i]:.3f}, y = {ys[j]:.3f} mm "
                        f"(limit {OVERCUT_LIMIT_MM} mm)")
    for k in np.flatnonzero(~swept):
        move = moves[k]
        if move.kind != "rapid" or not move.end[2] >= stock.top_mm or move.start[2] < stock.top_mm:
            problems.append(f"line {move.line}: a move from an unknown position (after a tool change) must be a "
                            f"rapid above the stock top {stock.top_mm:.4f} mm")
    roughing_tools = {tool.number for tool in mill.roughing_tools}
    depth, flutes = {}, {}
    rapid_removed = 0.0
    plunged = [p.depth_mm for p in passes if p.kind == "plunge"]
    for p in passes:
        where = _lines(moves, p.first, p.stop)
        if p.kind == "rapid":
            rapid_removed = max(rapid_removed, p.depth_mm)
            if p.depth_mm > CHECK_TOLERANCE_MM:
                problems.append(f"{where}: rapid moves remove {p.depth_mm:.4f} mm of material")
            continue
        if p.kind == "plunge" and p.depth_mm > CHECK_TOLERANCE_MM:
            problems.append(f"{where}: tool {p.tool} plunges straight down {p.depth_mm:.4f} mm into material; a cut "
                            "must enter from beside the stock, sideways, or where the material is cleared")
        depth[p.tool] = max(depth.get(p.tool, 0.0), p.depth_mm)
        flutes[p.tool] = max(flutes.get(p.tool, 0.0), p.engagement_mm)
        if p.tool in roughing_tools and p.depth_mm > mill.stepdown_mm + CHECK_TOLERANCE_MM:
            problems.append(f"{where}: a pass of tool {p.tool} cuts {p.depth_mm:.4f} mm deep, more than "
                            f"stepdown_mm = {mill.stepdown_mm}")
        if p.engagement_mm > tools[p.tool].flute_length_mm + CHECK_TOLERANCE_MM:
            problems.append(f"{where}: tool {p.tool} cuts material {p.engagement_mm:.4f} mm above its tip, "
                            f"beyond its flutes ({tools[p.tool].flute_length_mm} mm)")
        if p.depth_mm > 0.0:
            for move in moves[p.first:p.stop]:
                if not move.spindle_rpm > 0:
                    problems.append(f"line {move.line}: feed move with the spindle stopped")
                    break
                if move.length_offset != move.tool:
                    problems.append(f"line {move.line}: tool {move.tool} cuts with tool length offset "
                                    f"H{move.length_offset}")
                    break
    return {
        "ok": not problems,
        "problems": problems,
        "stock_top_mm": stock.top_mm,
        "pitch_mm": list(zmap.pitch_mm),
        "overcut_mm": overcut,
        "overcut_limit_mm": OVERCUT_LIMIT_MM,
        "undercut_mm": {"max": float(left.max()), "mean": float(np.clip(left, 0.0, None).mean()),
                        "p99": float(np.percentile(left, 99))},
        "rapids": {"passes": sum(p.kind == "rapid" for p in passes), "max_removed_mm": rapid_removed},
        "plunges": {"moves": len(plunged), "into_material": sum(d > CHECK_TOLERANCE_MM for d in plunged),
                    "max_removed_mm": max(plunged, default=0.0)},
        "depth_of_cut_mm": depth,
        "flute_engagement_mm": flutes,
        "positioning_moves": int((~swept).sum()),
        "moves": len(moves),
        "passes": len(passes),
    }
