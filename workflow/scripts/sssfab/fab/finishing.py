"""Finishing a piece's shaped side on the finishing tool's drop-cutter surface (:func:`finish`).

Frame and tool positions as in :mod:`sssfab.fab.toolpath`. Every line runs
past the footprint's edges (:func:`_edge_overrun`) and is sampled at a
spacing proven to keep every straight move within the chord tolerance of the
drop-cutter surface (:func:`_finishing_spacing`). A ball runs one raster
along x, its lines spaced for the scallop tolerance (:func:`finishing_stepover`),
and lines along y only where a bound of what the first leaves
(:func:`_raster_left`) exceeds the tolerance and the second lowers it, in
zig-zag patches (:func:`_second_raster_cuts`) that enter from beside the
stock or ramp down over the finished surface (:func:`_ramp_in`). A flat end
mill runs full rasters along x and along y. The lines of one raster are
joined by feed moves along their ends that follow the same surface.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.ndimage

from .cuts import Cut, Operation, drop_collinear, lead_in, mask_runs
from .dropcutter import SurfaceFeatures, drop_cutter
from .tools import Tool

log = logging.getLogger(__name__)

#: Most finishing samples a program may need (a flat end mill follows slopes only at a tiny spacing).
MAX_FINISHING_SAMPLES = 1e7
#: A ball's finishing lines run R (sin(theta) + OVERRUN_MARGIN) past the footprint's edges, theta the
#: steepest slope angle there, as far as the sine of the contact angle beyond them stays within
#: MAX_CONTACT_SINE (:func:`_edge_overrun`).
OVERRUN_MARGIN = 0.1
MAX_CONTACT_SINE = 0.95
#: A ball's finishing lines are spaced for the scallop tolerance over slopes up to this across them.
SCALLOP_SLOPE = 0.4
#: Scallops are judged at points SCALLOP_STEP_MM apart along the lines (the tool positions of the bound,
#: too) and SCALLOP_SAMPLES per line spacing across them; a point whose bound exceeds SCALLOP_MARGIN times
#: the tolerance gets the second raster (between the points a scallop's crest is at most 1 / SCALLOP_SAMPLES^2
#: higher); the lines are spaced for SCALLOP_SHARE of it.
SCALLOP_STEP_MM = 0.1
SCALLOP_SAMPLES = 4
SCALLOP_MARGIN = 0.94
SCALLOP_SHARE = 0.9
#: A cut of the second raster that starts over finished surface starts this much (mm) above the most the
#: first leaves, and ramps down at RAMP_SLOPE (rise over run) onto the surface.
CLEARANCE_MARGIN_MM = 0.05
RAMP_SLOPE = 0.2
#: Runs of the second raster's lines closer than this (mm) are joined: cutting on is quicker than a retract.
BRIDGE_MM = 5.0


def _ball_spacing(sin_theta: np.ndarray, radius: float, tolerance: float) -> np.ndarray:
    """The largest h (at most R / 4) with h^2 / (8 R cos^3(theta')) <= ``tolerance``, sin(theta') = sin(theta)
    + h / R (:func:`_finishing_spacing`), for each ``sin_theta``."""
    cap = 0.25 * radius

    def rise(h):
        sin = sin_theta + h / radius
        cos2 = np.clip(1.0 - sin**2, 0.0, None)
        return np.where(sin < 1.0, h**2 / (8.0 * radius * np.maximum(cos2, 1e-200) ** 1.5), np.inf)

    lo, hi = np.zeros_like(sin_theta), np.full_like(sin_theta, cap)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        ok = rise(mid) <= tolerance
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return np.where(rise(np.full_like(sin_theta, cap)) <= tolerance, cap, lo)


def _neighbourhood_slope(features: SurfaceFeatures, tool: Tool) -> np.ndarray:
    """The steepest triangle slope within R + R / 4 of each grid square [ny, nx] (R the tool radius)."""
    reach = int(np.ceil(1.25 * tool.radius_mm / min(features.px, features.py)))
    return scipy.ndimage.maximum_filter(features.slope, size=2 * reach + 1, mode="nearest")


def _finishing_spacing(slope: np.ndarray, tool: Tool, tolerance: float) -> np.ndarray:
    """Sample spacing (mm) along finishing lines from each grid square [ny, nx], proven safe.

    ``slope``: :func:`_neighbourhood_slope`. Let s bound the slope of every triangle within R + h of the square (R the
    tool radius, h the spacing) and sin(theta) = s / sqrt(1 + s^2). Ball: at a
    tool position x0 the contact point p, the maximiser of p_z + sqrt(R^2 -
    |x0 - p|^2), satisfies |x0 - p| <= R sin(theta) (the contact normal lies in
    the cone of the adjacent facets' normals). Along a line, that function of the
    position is below the drop-cutter everywhere and equal to it at x0, and its
    second derivative is at most 1 / (R cos^3(theta')) in size within h of x0,
    sin(theta') = sin(theta) + h / R; so the drop-cutter rises above the chord
    between two samples h apart by at most h^2 / (8 R cos^3(theta')).
    Flat: the drop-cutter is s-Lipschitz there, so by at most s h / 2. The
    spacing is the largest h (at most R / 4) with that bound <= ``tolerance``.
    """
    if tool.kind == "flat":
        return np.minimum(0.25 * tool.radius_mm, 2.0 * tolerance / np.maximum(slope, 1e-12))
    return _ball_spacing(slope / np.sqrt(1.0 + slope**2), tool.radius_mm, tolerance)


def _edge_overrun(features: SurfaceFeatures, slope: np.ndarray, tool: Tool,
                  tolerance: float) -> tuple[float, float]:
    """How far (mm) finishing lines run past the footprint's edges, and their sample spacing (mm) there.

    A ball touches a surface whose slope angle is theta R sin(theta) from its
    axis (:func:`_finishing_spacing`), on the uphill side: where the surface
    rises from an edge into the piece, a line that ends on the edge touches it
    only that far inside and leaves a lip between. Running on d = R
    (sin(theta) + ``OVERRUN_MARGIN``) past the edge brings the contact to the
    edge. Beyond it the ball touches the surface near the edge or the edge
    itself, whose points lie d across and, along the edge, at most R
    sin(theta) from the axis: the spacing proof holds with the contact's sine
    sqrt((d / R)^2 + sin(theta)^2), and d is cut back so that it stays within
    ``MAX_CONTACT_SINE``. A flat end mill's disk reaches the edge from an
    axis on it: no overrun. ``slope``: :func:`_neighbourhood_slope`.
    """
    if tool.kind == "flat":
        return 0.0, float("inf")
    band = int(np.ceil(tool.radius_mm / min(features.px, features.py)))
    edges = np.ones(slope.shape, bool)
    edges[band:-band, band:-band] = False
    steepest = float(slope[edges].max())
    sin_edge = steepest / math.sqrt(1.0 + steepest**2)
    overrun = min(sin_edge + OVERRUN_MARGIN, math.sqrt(max(MAX_CONTACT_SINE**2 - sin_edge**2, 0.0)))
    contact = math.hypot(overrun, sin_edge)
    spacing = _ball_spacing(np.array([contact]), tool.radius_mm, tolerance)[0]
    return overrun * tool.radius_mm, float(spacing)


def _sample_leg(start: float, stop: float, spacing: np.ndarray, pitch: float, beyond: float) -> np.ndarray:
    """Positions from ``start`` to ``stop`` (both included) along one grid axis.

    ``spacing``: the largest sample spacing (mm) in each grid cell along the
    axis, ``beyond`` the one outside them; each part of the leg inside one
    cell (or outside all) is split evenly at its spacing.
    """
    lo, hi = min(start, stop), max(start, stop)
    inner = np.arange(np.ceil(lo / pitch), np.floor(hi / pitch) + 1) * pitch
    bounds = np.concatenate([[lo], inner[(inner > lo) & (inner < hi)], [hi]])
    cells = np.floor(0.5 * (bounds[:-1] + bounds[1:]) / pitch).astype(int)
    inside = (cells >= 0) & (cells < len(spacing))
    allowed = np.where(inside, spacing[np.clip(cells, 0, len(spacing) - 1)], beyond)
    lengths = np.diff(bounds)
    counts = np.maximum(1, np.ceil(lengths / allowed - 1e-9).astype(int))
    part = np.repeat(np.arange(len(counts)), counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    positions = np.append(bounds[part] + lengths[part] * within / counts[part], hi)
    return positions if start <= stop else positions[::-1]


def _link(cells: np.ndarray, end: float, start: float, stop: float, pitch: tuple[float, float],
          beyond: float) -> np.ndarray:
    """Positions across (mm) strictly between lines ``start`` and ``stop`` of a move along a line's end, at
    ``end`` along: sampled by :func:`_sample_leg` at the spacing of the cells there (``cells`` [across, along],
    ``pitch`` (along, across)), at most ``beyond`` (:func:`_edge_overrun`)."""
    edge = cells[:, min(max(int(np.floor(end / pitch[0])), 0), cells.shape[1] - 1)]
    return _sample_leg(start, stop, np.minimum(edge, beyond), pitch[1], beyond)[1:-1]


def _finishing_raster(size_mm, pitch, spacing: np.ndarray, lines: np.ndarray, along: int,
                      overrun: tuple[float, float]) -> np.ndarray:
    """Tool-axis positions [n, 2] of a zig-zag finishing raster along axis ``along`` (0: x, 1: y).

    ``lines``: their positions across, the footprint's two edges included;
    each runs ``overrun`` = (distance, spacing) mm past both ends of the
    footprint (:func:`_edge_overrun`) and is sampled by :func:`_sample_leg`;
    consecutive lines are joined along the other axis there.
    """
    across = 1 - along
    length = size_mm[along]
    distance, beyond = overrun
    # spacing is [ny, nx]: the cells along the line are a row (along x) or a column (along y).
    cells = spacing if along == 0 else spacing.T
    n_across = cells.shape[0]
    parts = []
    for k, line in enumerate(lines):
        row = cells[min(max(int(np.floor(line / pitch[across])), 0), n_across - 1)]
        ends = (-distance, length + distance)
        start, stop = ends if k % 2 == 0 else ends[::-1]
        samples = _sample_leg(start, stop, row, pitch[along], beyond)
        parts.append(np.column_stack([samples, np.full(len(samples), line)]))
        if k + 1 < len(lines):
            link = _link(cells, stop, line, lines[k + 1], (pitch[along], pitch[across]), beyond)
            parts.append(np.column_stack([np.full(len(link), stop), link]))
    positions = np.concatenate(parts)
    return positions if along == 0 else positions[:, ::-1]


def _raster_lines(size_mm, stepover: float) -> tuple[np.ndarray, np.ndarray]:
    """Finishing line positions across x (the lines along y) and across y (the lines along x), at most
    ``stepover`` apart, the footprint's edges included."""
    return tuple(np.linspace(0.0, size, int(np.ceil(size / stepover - 1e-9)) + 1) for size in size_mm)


@dataclass(frozen=True)
class _Raster:
    """One finishing raster: its lines' positions across (mm), ``along`` (0: x, 1: y), and on each line the
    tool tips (positions along, heights; mm) of the zig-zag that joins them."""

    along: int
    lines: np.ndarray
    tips: np.ndarray  # [n, 3] tool tips in program order (x, y, Z)

    @cached_property
    def line_paths(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per line, the positions along it (increasing) and the tip heights there (mm)."""
        on_line = np.isin(self.tips[:, 1 - self.along], self.lines)
        tips = self.tips[on_line]
        order = np.lexsort((tips[:, self.along], tips[:, 1 - self.along]))
        tips = tips[order]
        bounds = np.searchsorted(tips[:, 1 - self.along], self.lines, side="left").tolist() + [len(tips)]
        return [(tips[a:b, self.along], tips[a:b, 2]) for a, b in zip(bounds[:-1], bounds[1:])]


def _raster(features: SurfaceFeatures, tool, spacing, lines, along, overrun) -> _Raster:
    """The zig-zag raster of ``tool`` along axis ``along`` over ``lines``, its tips on the drop-cutter."""
    xy = _finishing_raster(features.surface.extent_mm, features.surface.pitch_mm, spacing, lines, along, overrun)
    return _Raster(along, lines, np.column_stack([xy, drop_cutter(features, tool, xy[:, 0], xy[:, 1])]))


def _scallop_grid(size_mm, lines, along: int) -> tuple[np.ndarray, np.ndarray]:
    """Where a raster's scallops are judged: positions along its lines (at most ``SCALLOP_STEP_MM``
    apart) and across them (``SCALLOP_SAMPLES`` per line spacing), both edges included (mm)."""
    across = 1 - along
    gap = float(np.diff(lines).max()) if len(lines) > 1 else size_mm[across]
    return (np.linspace(0.0, size_mm[along], int(np.ceil(size_mm[along] / SCALLOP_STEP_MM)) + 1),
            np.linspace(0.0, size_mm[across], int(np.ceil(size_mm[across] * SCALLOP_SAMPLES / gap)) + 1))


def _line_tips(raster: _Raster, positions: np.ndarray, pad: int) -> np.ndarray:
    """Tip heights [lines, len(positions) + 2 pad] of each line of ``raster`` at ``positions`` (evenly spaced,
    extended by ``pad`` steps on both sides), inf off the line (mm)."""
    step = float(positions[1] - positions[0])
    at = positions[0] + np.arange(-pad, len(positions) + pad) * step
    return np.array([np.where((at >= where[0]) & (at <= where[-1]), np.interp(at, where, height), np.inf)
                     for where, height in raster.line_paths])


def _raster_left(surface, tool, raster: _Raster, x: np.ndarray, y: np.ndarray, points=None) -> np.ndarray:
    """An upper bound of the material a ball's raster leaves above the surface: [len(y), len(x)] on the grid
    (x, y), or at its points ``points`` = (j, i) only (mm).

    The tool at any tip of its lines (the straight moves through each line's
    samples, taken at the grid's positions along the lines, within its radius
    along and across) removes all above its tip plus the ball's profile at the
    distance; the lowest of these bounds what is left. (On a slope the ball
    touches the surface uphill of its axis, so the tips at a point's own
    position along the nearest lines alone bound it loosely.) On the grid,
    for the points at one distance d across from a line, the lowest over
    the shifts s along it of tip(p + s) + profile(hypot(d, s)) is the line's
    tips eroded by the structure -profile (``scipy.ndimage.grey_erosion``),
    one erosion per distance.
    """
    along, lines = raster.along, raster.lines
    positions, across = (x, y) if along == 0 else (y, x)
    step = float(positions[1] - positions[0])
    pad = int(tool.radius_mm / step)
    shifts = np.arange(-pad, pad + 1) * step
    tips = _line_tips(raster, positions, pad)
    gap = float(np.diff(lines).min()) if len(lines) > 1 else np.inf
    width = int(np.ceil(tool.radius_mm / gap)) + 1
    if points is not None:
        j, i = points
        at_along, at_across = (i, y[j]) if along == 0 else (j, x[i])
        nearest = np.searchsorted(lines, at_across)
        left = np.full(len(j), np.inf)
        for offset in range(-width, width + 1):
            k = np.clip(nearest + offset, 0, len(lines) - 1)
            for t, shift in enumerate(shifts):
                profile = tool.profile(np.hypot(at_across - lines[k], shift))  # inf beyond the radius
                np.minimum(left, tips[k, at_along + t] + profile, out=left)
        return left - surface.at(x[i], y[j])
    nearest = np.searchsorted(lines, across)
    pairs = [(np.arange(len(across)), np.clip(nearest + offset, 0, len(lines) - 1)) for offset in range(-width, width + 1)]
    rows = np.concatenate([r for r, _ in pairs])
    k = np.concatenate([k for _, k in pairs])
    distance = np.abs(across[rows] - lines[k])
    keep = distance <= tool.radius_mm
    rows, k, distance = rows[keep], k[keep], distance[keep]
    reach = np.full((len(across), len(positions)), np.inf)
    groups, group = np.unique(np.round(distance, 9), return_inverse=True)
    for g in range(len(groups)):
        chosen = group == g
        profile = tool.profile(np.hypot(distance[chosen].max(), shifts))  # the farthest: a bound for all
        footprint = np.isfinite(profile)
        eroded = scipy.ndimage.grey_erosion(tips, footprint=footprint[None, :],
                                            structure=-np.where(footprint, profile, 0.0)[None, :],
                                            mode="constant", cval=np.inf)[:, pad:pad + len(positions)]
        np.minimum.at(reach, rows[chosen], eroded[k[chosen]])
    if along == 1:
        reach = reach.T
    xx, yy = np.meshgrid(x, y)
    return reach - surface.at(xx, yy)


def _patches(runs: list[list[tuple[float, float]]]) -> list[tuple[int, list[tuple[float, float]]]]:
    """Runs (start, stop) along consecutive lines, grouped into patches: a run joins the patch whose run on
    the line before overlaps it. Returns (first line, its runs line by line) per patch."""
    patches, open_ = [], []
    for k, line_runs in enumerate(runs):
        still_open = []
        for a, b in line_runs:
            for patch in open_:
                last_a, last_b = patch[1][-1]
                if patch[0] + len(patch[1]) == k and a <= last_b and b >= last_a:
                    patch[1].append((a, b))
                    open_.remove(patch)
                    still_open.append(patch)
                    break
            else:
                patch = (k, [(a, b)])
                patches.append(patch)
                still_open.append(patch)
        open_ = still_open
    return patches


def _line_runs(wanted: np.ndarray, positions: np.ndarray, radius: float, extent: tuple[float, float]):
    """(start, stop) along a line (mm) of the runs of ``wanted`` at ``positions``, widened by ``radius``,
    joined across gaps shorter than ``BRIDGE_MM``, running to an end of ``extent`` they come within the
    radius of."""
    runs = []
    for a, b in mask_runs(wanted):
        start, stop = positions[a] - radius, positions[b - 1] + radius
        start = extent[0] if start <= positions[0] else start
        stop = extent[1] if stop >= positions[-1] else stop
        if runs and start - runs[-1][1] < BRIDGE_MM:
            runs[-1] = (runs[-1][0], stop)
        else:
            runs.append((start, stop))
    return runs


def _second_raster_cuts(features: SurfaceFeatures, tool, first: _Raster, second: _Raster, spacing: np.ndarray,
                        tolerance: float, overrun: tuple[float, float]) -> tuple[list[Cut], dict]:
    """Cuts of ``second`` (the raster across ``first``) where it lowers what ``first`` leaves above
    ``tolerance`` (``SCALLOP_MARGIN`` of it, judged on :func:`_scallop_grid`).

    A line runs where such points lie between its two neighbours
    (:func:`_line_runs`); runs on consecutive lines that overlap make one
    zig-zag (:func:`_patches`), each line running on to where the next one
    starts and joined to it along the line's end, at the drop-cutter height.
    A patch from the footprint's edge is led in from beside the stock; one
    inside starts over finished surface (:func:`_ramp_in`).
    """
    surface, along = features.surface, second.along
    x, y = _scallop_grid(surface.extent_mm, first.lines, first.along)
    left_first = _raster_left(surface, tool, first, x, y)
    needed = left_first > SCALLOP_MARGIN * tolerance
    j, i = np.nonzero(needed)
    needed[j, i] = _raster_left(surface, tool, second, x, y, (j, i)) < left_first[j, i]
    # The most left within the tool's radius (and a grid step) of each grid point.
    reach = [2 * int(np.ceil(tool.radius_mm / (c[1] - c[0]))) + 3 for c in (y, x)]
    around = scipy.ndimage.maximum_filter(left_first, size=reach, mode="nearest")
    positions, columns = (y, x) if along == 1 else (x, y)  # along the second raster's lines, across them
    needed, around = (needed, around) if along == 1 else (needed.T, around.T)  # [positions, columns]
    distance, beyond = overrun
    extent = (-distance, surface.extent_mm[along] + distance)
    lines = second.lines
    runs = []
    for k in range(len(lines)):
        lo = lines[k - 1] if k > 0 else -np.inf
        hi = lines[k + 1] if k + 1 < len(lines) else np.inf
        runs.append(_line_runs(needed[:, (columns > lo) & (columns < hi)].any(axis=1), positions, tool.radius_mm,
                               extent))
    cells = spacing if along == 0 else spacing.T  # [across the lines, along them]
    pitch = (surface.pitch_mm[along], surface.pitch_mm[1 - along])
    paths = second.line_paths
    patches, links, covered = [], [], 0.0
    for first_line, patch in _patches(runs):
        # Zig-zag: line n runs forward (n even) or back; it turns onto line n + 1 at the farther end of the two.
        ranges = []
        for n, (a, b) in enumerate(patch):
            before = patch[n - 1] if n else (a, b)
            after = patch[n + 1] if n + 1 < len(patch) else (a, b)
            ranges.append((min(a, before[0]), max(b, after[1])) if n % 2 == 0 else
                          (min(a, after[0]), max(b, before[1])))
        column = int(np.abs(columns - lines[first_line]).argmin())
        entry = _ramp_in(ranges[0][0], around[:, column], positions)
        ranges[0] = (extent[0] if entry is None else entry[0], ranges[0][1])
        tips = []
        for n, (a, b) in enumerate(ranges):
            k = first_line + n
            where, height = paths[k]
            pos = np.concatenate([[a], where[(where > a) & (where < b)], [b]])
            z = np.interp(pos, where, height)
            if n == 0 and entry is not None:
                z += np.maximum(entry[1] - RAMP_SLOPE * (pos - pos[0]), 0.0)
            if n % 2:
                pos, z = pos[::-1], z[::-1]
            tips.append(np.column_stack([pos, np.full(len(pos), lines[k]), z]))
            covered += b - a
            if n + 1 < len(ranges):
                end = pos[-1]
                link = _link(cells, end, lines[k], lines[k + 1], pitch, beyond)
                tips.append(np.column_stack([np.full(len(link), end), link, np.full(len(link), np.nan)]))
                links.append(tips[-1])  # its heights below, all links at once
                covered += lines[k + 1] - lines[k]
        patches.append((tips, entry))
    if links:
        link_tips = np.concatenate(links)
        xy = link_tips[:, [1, 0]] if along == 1 else link_tips[:, :2]
        heights = np.split(drop_cutter(features, tool, xy[:, 0], xy[:, 1]), np.cumsum([len(t) for t in links])[:-1])
        for link, z in zip(links, heights):
            link[:, 2] = z
    cuts = []
    for tips, entry in patches:
        points = np.concatenate(tips)  # (along, across, Z)
        points = points[:, [1, 0, 2]] if along == 1 else points
        if entry is None:
            direction = (1.0, 0.0) if along == 0 else (0.0, 1.0)
            cuts.append(Cut(drop_collinear(lead_in(points, direction, tool.radius_mm)), float(points[:, 2].max())))
        else:
            cuts.append(Cut(drop_collinear(points), float(points[0, 2])))
    report = {"judged_points": int(needed.size), "needing_it": int(needed.sum()),
              "most_left_by_first_mm": float(left_first.max()), "cuts": len(cuts), "length_mm": covered}
    return cuts, report


def _ramp_in(start: float, around: np.ndarray, positions: np.ndarray) -> tuple[float, float] | None:
    """Where a run starting at ``start`` (mm along its line) begins its ramp, and how high above the tip path
    (mm); None where the ramp would begin before the footprint (the run is led in from beside the stock).

    The ramp starts h = (the most the first raster leaves within the tool's
    radius there, ``around`` at the line's ``positions``) + ``CLEARANCE_MARGIN_MM``
    above the tip path, h / ``RAMP_SLOPE`` before the run: the ball there lies
    h above the surface everywhere under it, so above all material, and it
    comes down onto the path at ``RAMP_SLOPE``.
    """
    if start <= positions[0]:
        return None
    longest = (float(around.max()) + CLEARANCE_MARGIN_MM) / RAMP_SLOPE
    window = (positions >= start - longest) & (positions <= start)
    height = float(around[window].max() if window.any() else around.max()) + CLEARANCE_MARGIN_MM
    begin = start - height / RAMP_SLOPE
    return None if begin <= positions[0] else (begin, height)


def finishing_stepover(tool: Tool, stepover: float, scallop: float) -> float:
    """The distance (mm) between finishing lines: ``stepover`` for a flat end mill; for a ball at most that,
    and spaced for ``SCALLOP_SHARE`` of ``scallop`` over slopes up to ``SCALLOP_SLOPE`` across the lines
    (:func:`finish`)."""
    if tool.kind == "flat":
        return stepover
    return min(stepover, math.sqrt(8.0 * tool.radius_mm * SCALLOP_SHARE * scallop / (1.0 + SCALLOP_SLOPE**2) ** 1.5))


def finish(surface, tool, material_at_start: float, stepover, tolerance, scallop) -> Operation:
    """Finishing at the drop-cutter height, sampled by :func:`_finishing_spacing`.

    A ball: a zig-zag raster along x, its lines spaced for a scallop of
    ``scallop`` mm over slopes up to ``SCALLOP_SLOPE`` across them (h = s^2 /
    (8 R) on a plane, (1 + g^2)^(3/2) times that across a slope g) and at
    most ``stepover`` apart, then lines along y only where they lower what
    the first leaves above the scallop (:func:`_second_raster_cuts`). A flat
    end mill: a zig-zag along x and one along y, lines ``stepover`` apart.
    """
    features = SurfaceFeatures(surface)
    slope = _neighbourhood_slope(features, tool)
    spacing = _finishing_spacing(slope, tool, tolerance)
    stepover = finishing_stepover(tool, stepover, scallop)
    px, py = surface.pitch_mm
    samples = 2.0 * float(np.sum(px * py / (stepover * spacing)))  # about, both rasters
    if samples > MAX_FINISHING_SAMPLES:
        raise ValueError(f"finishing with tool {tool.number} ({tool.kind}) within fabrication.mill.chord_tolerance_mm = "
                         f"{tolerance} needs about {samples:.3g} samples (at most {MAX_FINISHING_SAMPLES:.0e}); use a "
                         "ball end mill as fabrication.mill.finishing_tool or a larger tolerance")
    overrun = _edge_overrun(features, slope, tool, tolerance)
    across_x, across_y = _raster_lines(surface.extent_mm, stepover)
    first = _raster(features, tool, spacing, across_y, 0, overrun)
    second = _raster(features, tool, spacing, across_x, 1, overrun)
    cuts = [Cut(drop_collinear(lead_in(first.tips, (1.0, 0.0), tool.radius_mm)), material_at_start)]
    log.info("finishing with tool %d along x: %d lines %.3f mm apart, %d moves", tool.number, len(across_y),
             across_y[1] - across_y[0], len(cuts[0].points) - 1)
    if tool.kind == "flat":
        cuts.append(Cut(drop_collinear(lead_in(second.tips, (0.0, 1.0), tool.radius_mm)), material_at_start))
        return Operation("finishing", tool, cuts)
    more, report = _second_raster_cuts(features, tool, first, second, spacing, scallop, overrun)
    log.info("finishing with tool %d along y where the lines along x leave more than %.4f mm (%d of %d points; "
             "at most %.4f mm): %d cuts, %.0f mm", tool.number, scallop, report["needing_it"], report["judged_points"],
             report["most_left_by_first_mm"], report["cuts"], report["length_mm"])
    return Operation("finishing", tool, cuts + more)
