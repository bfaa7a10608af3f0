"""Milling toolpaths, G-code and their verification: drop-cutter against brute force, the
material-removal simulation against dense sampling, programs checked by verify, broken
programs caught, the parser's subset, and LinuxCNC's rs274 reading the same moves."""

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from sssfab.fab import dropcutter, finishing, gcode, machining, toolpath
from sssfab.fab.heightfield import Heightfield, Piece
from sssfab.fab.machining import Stock
from sssfab.fab.mill import MillSettings
from sssfab.fab.tools import Tool, tool_table

LINUXCNC = Path(__file__).parent / "data" / "linuxcnc"
PITCH = 0.02  # simulation pitch of the verification (mm)
TOOL_TABLE = [
    {"number": 1, "kind": "flat", "diameter_mm": 6.0, "flute_length_mm": 30.0},
    {"number": 2, "kind": "flat", "diameter_mm": 3.0, "flute_length_mm": 15.0},
    {"number": 3, "kind": "ball", "diameter_mm": 2.0, "flute_length_mm": 10.0},
    {"number": 4, "kind": "ball", "diameter_mm": 1.0, "flute_length_mm": 5.0},
]
TOOLS = tool_table(TOOL_TABLE)
PARAMS = {
    "roughing_tool": 1, "rest_tools": [2], "finishing_tool": 3, "stepdown_mm": 1.0, "roughing_stepover": 0.4,
    "finish_allowance_mm": 0.2, "finishing_stepover_mm": 0.2, "safe_height_mm": 5.0, "work_offset": "G54",
    "cutting": {"default": {"surface_speed_m_min": 300, "chip_load_per_mm": 0.005, "plunge_fraction": 0.25}},
    "tools": TOOL_TABLE,
}


def mill(**changes) -> MillSettings:
    """The milling settings of ``PARAMS`` with ``changes``."""
    return MillSettings.from_config(dict(PARAMS, **changes))


MILL = mill()


def heterogeneous_piece(flat="bottom") -> Piece:
    """An 8 x 6 mm piece at 1 mm pitch, heights 1.1 to 2.9 mm: a smooth swell, a 0.8 mm step, some noise."""
    jj, ii = np.mgrid[0:7, 0:9].astype(float)
    heights = 1.6 + 0.5 * np.sin(ii / 1.5) * np.cos(jj / 2.0) + 0.8 * (ii >= 5)
    heights += np.random.default_rng(0).uniform(-0.1, 0.1, heights.shape)
    depth = 4.0
    surface = depth - heights if flat == "bottom" else depth + heights[::-1]
    return Piece("middle-a", 1, "marble", flat, depth, Heightfield(surface, (1.0, 1.0)))


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """The heterogeneous piece's program: (piece, stock, path, stats, moves, verify report)."""
    piece = heterogeneous_piece()
    stock = Stock.for_piece(piece, 1.0)
    path = tmp_path_factory.mktemp("gcode") / "middle-a.ngc"
    stats = gcode.write_program(path, piece, stock, MILL)
    moves = gcode.parse_program(path.read_text())
    report = machining.verify(piece, moves, stock, MILL, PITCH)
    return piece, stock, path, stats, moves, report


# --- Drop-cutter ---------------------------------------------------------------------------------

def _closest_on_triangles(p, a, b, c):
    """Closest points of triangles (a, b, c) to points p, all [n, 3] (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac = b - a, c - a
    d1, d2 = (ab * (p - a)).sum(-1), (ac * (p - a)).sum(-1)
    d3, d4 = (ab * (p - b)).sum(-1), (ac * (p - b)).sum(-1)
    d5, d6 = (ab * (p - c)).sum(-1), (ac * (p - c)).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    safe = lambda v: np.where(v != 0, v, 1.0)  # noqa: E731
    denominator = safe(va + vb + vc)
    out = a + ab * (vb / denominator)[:, None] + ac * (vc / denominator)[:, None]
    on = lambda mask, q0, q1, t: np.where(mask[:, None], q0 + (q1 - q0) * t[:, None], out)  # noqa: E731
    out = on((va <= 0) & (d4 >= d3) & (d5 >= d6), b, c, (d4 - d3) / safe((d4 - d3) + (d5 - d6)))
    out = on((vb <= 0) & (d2 >= 0) & (d6 <= 0), a, c, d2 / safe(d2 - d6))
    out = on((vc <= 0) & (d1 >= 0) & (d3 <= 0), a, b, d1 / safe(d1 - d3))
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    return np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)


def ball_brute_force(surface: Heightfield, radius: float, x, y) -> np.ndarray:
    """Lowest ball tip: for every triangle, the highest centre at distance < R from it (3D distance, bisection)."""
    vertices, faces = surface.triangles()
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    out = np.full(len(x), -np.inf)
    for n in range(len(x)):
        def distance(centre_z):
            p = np.column_stack([np.full(len(faces), x[n]), np.full(len(faces), y[n]), centre_z])
            return np.linalg.norm(p - _closest_on_triangles(p, a, b, c), axis=1)
        lo = np.minimum(np.minimum(a[:, 2], b[:, 2]), c[:, 2]) - radius
        hi = np.maximum(np.maximum(a[:, 2], b[:, 2]), c[:, 2]) + radius
        for _ in range(80):  # the distance along the vertical is convex: ternary search for its minimum
            m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
            lower = distance(m1) < distance(m2)
            lo, hi = np.where(lower, lo, m1), np.where(lower, m2, hi)
        touching = distance(lo) < radius
        top = np.maximum(np.maximum(a[:, 2], b[:, 2]), c[:, 2]) + radius
        for _ in range(80):  # then bisection for where it reaches R above the minimum
            mid = 0.5 * (lo + top)
            inside = distance(mid) < radius
            lo, top = np.where(inside, mid, lo), np.where(inside, top, mid)
        if touching.any():
            out[n] = lo[touching].max() - radius
    return out


def flat_brute_force(surface: Heightfield, radius: float, x, y, angles=20000) -> np.ndarray:
    """Highest surface point in the disk: vertices inside, edges crossing the circle, a dense circle per triangle."""
    vertices, faces = surface.triangles()
    triangles = vertices[faces]
    theta = np.linspace(0.0, 2 * np.pi, angles, endpoint=False)
    out = np.full(len(x), -np.inf)
    for n in range(len(x)):
        centre = np.array([x[n], y[n]])
        best = -np.inf
        distance = np.linalg.norm(triangles[:, :, :2] - centre, axis=2)
        if (distance <= radius).any():
            best = triangles[:, :, 2][distance <= radius].max()
        for k0, k1 in ((0, 1), (1, 2), (2, 0)):
            p0, p1 = triangles[:, k0], triangles[:, k1]
            u, w = p1[:, :2] - p0[:, :2], p0[:, :2] - centre
            qa, qb, qc = (u * u).sum(1), 2 * (u * w).sum(1), (w * w).sum(1) - radius**2
            disc = qb**2 - 4 * qa * qc
            for sign in (-1.0, 1.0):
                t = (-qb + sign * np.sqrt(np.clip(disc, 0, None))) / (2 * qa)
                hit = (disc >= 0) & (t >= 0) & (t <= 1)
                if hit.any():
                    best = max(best, (p0[:, 2] + t * (p1[:, 2] - p0[:, 2]))[hit].max())
        cx, cy = centre[0] + radius * np.cos(theta), centre[1] + radius * np.sin(theta)
        for (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) in triangles[distance.min(axis=1) <= radius + 2.0]:
            det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            l1 = ((cx - x0) * (y2 - y0) - (x2 - x0) * (cy - y0)) / det
            l2 = ((x1 - x0) * (cy - y0) - (cx - x0) * (y1 - y0)) / det
            inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
            if inside.any():
                best = max(best, (z0 + l1 * (z1 - z0) + l2 * (z2 - z0))[inside].max())
        out[n] = best
    return out


@pytest.mark.parametrize("kind, diameter", [("ball", 2.0), ("ball", 3.3), ("flat", 1.5), ("flat", 4.0)])
def test_drop_cutter_matches_brute_force(kind, diameter):
    rng = np.random.default_rng(7)
    surface = Heightfield(rng.uniform(1.0, 3.0, (6, 8)), (1.0, 0.8))  # 7 x 4 mm, steep random facets
    tool = Tool(1, kind, diameter, 10.0)
    x, y = rng.uniform(-1.5, 8.5, 60), rng.uniform(-1.5, 5.5, 60)  # beside the footprint too
    z = dropcutter.drop_cutter(surface, tool, x, y)
    reference = (ball_brute_force if kind == "ball" else flat_brute_force)(surface, tool.radius_mm, x, y)
    np.testing.assert_array_equal(np.isfinite(z), np.isfinite(reference))
    assert np.isfinite(z).sum() > 30
    seen = np.isfinite(z)
    np.testing.assert_allclose(z[seen], reference[seen], atol=1e-6, rtol=0)
    # A dense sampling of the surface under the tool: no sample enters the tool, the highest touches it.
    # (A maximum on an edge or on the tool's rim has a slope across it: those are sampled densely as well.)
    u, v = np.meshgrid(np.linspace(-1, 1, 301), np.linspace(-1, 1, 301))
    angle = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    u, v = np.append(u, (1 - 1e-12) * np.cos(angle)), np.append(v, (1 - 1e-12) * np.sin(angle))
    vertices, faces = surface.triangles()
    t = np.linspace(0.0, 1.0, 101)[:, None, None, None]
    edges = (vertices[faces] + t * (vertices[np.roll(faces, -1, axis=1)] - vertices[faces])).reshape(-1, 3)
    for n in np.flatnonzero(seen):
        px = np.concatenate([(x[n] + tool.radius_mm * u).ravel(), edges[:, 0]])
        py = np.concatenate([(y[n] + tool.radius_mm * v).ravel(), edges[:, 1]])
        r = np.hypot(px - x[n], py - y[n])
        under = (r <= tool.radius_mm) & (px >= 0) & (px <= 7.0) & (py >= 0) & (py <= 4.0)
        needed = surface.at(px[under], py[under]) - tool.profile(r[under])
        assert needed.max() <= z[n] + 1e-9
        assert needed.max() >= z[n] - 0.005


def test_drop_cutter_sees_nothing_beside_the_footprint():
    surface = Heightfield(np.full((3, 3), 2.0), (1.0, 1.0))
    z = dropcutter.drop_cutter(surface, TOOLS[3], np.array([-1.01, 1.0, 2.5, 3.5]), np.array([1.0, 1.0, 1.0, 2.9]))
    assert z[0] == -np.inf and z[3] == -np.inf
    assert z[1] == pytest.approx(2.0)
    assert z[2] == pytest.approx(2.0 + np.sqrt(1.0 - 0.5**2) - 1.0)  # the ball beside it, resting on its edge


# --- Material-removal simulation -----------------------------------------------------------------

class _Move:
    def __init__(self, start, end, tool, kind="feed"):
        self.start, self.end, self.tool, self.kind, self.line = start, end, tool, kind, 1


@pytest.mark.parametrize("tool", [1, 3])
@pytest.mark.parametrize("start, end", [((0.4, 0.9, 3.0), (3.1, 2.2, 1.2)), ((1.7, 1.5, 3.5), (1.7, 1.5, 0.8)),
                                        ((3.5, 0.5, 0.9), (0.2, 0.6, 2.4))])
def test_simulated_sweep_matches_dense_sampling(tool, start, end):
    """The swept envelope of one move equals the lowest tool surface over densely sampled tool positions."""
    stock = Stock((8.0, 6.0), 5.0)
    zmap = machining.simulate([_Move(start, end, tool)], TOOLS, stock, 0.1)
    xs, ys = zmap.coordinates()
    a, b = np.array(start), np.array(end)
    tip = a + np.linspace(0.0, 1.0, 4001)[:, None] * (b - a)
    r = np.hypot(xs[None, None, :] - tip[:, 0, None, None], ys[None, :, None] - tip[:, 1, None, None])
    sampled = np.minimum(stock.top_mm, (tip[:, 2, None, None] + TOOLS[tool].profile(r)).min(axis=0))
    # Away from the tool's rim, where its profile is steep for the ball, the two agree.
    radius = TOOLS[tool].radius_mm
    distance = r.min(axis=0)
    inner, outer = distance < radius - 0.05, distance > radius + 1e-3
    assert inner.sum() > 100 and outer.sum() > 100
    gap = sampled - zmap.heights
    assert gap[inner].min() >= -1e-9  # the exact envelope is never above a sampled position
    assert gap[inner].max() <= 2e-3
    assert np.all(zmap.heights[outer] == stock.top_mm)


# --- Programs and their verification ---------------------------------------------------------------

def test_program_verifies(job):
    piece, stock, path, stats, moves, report = job
    assert report["ok"], report["problems"]
    assert report["overcut_mm"] <= machining.OVERCUT_LIMIT_MM
    assert report["rapids"]["max_removed_mm"] <= machining.CHECK_TOLERANCE_MM
    assert report["rapids"]["passes"] >= 3
    for number in (1, 2):
        assert 0.0 < report["depth_of_cut_mm"][number] <= PARAMS["stepdown_mm"] + machining.CHECK_TOLERANCE_MM
    for number, reach in report["flute_engagement_mm"].items():
        assert reach <= TOOLS[number].flute_length_mm
    undercut = report["undercut_mm"]
    assert 0.0 <= undercut["mean"] <= undercut["p99"] <= undercut["max"]
    assert report["plunges"]["moves"] >= 5 and report["plunges"]["into_material"] == 0


def _plunges(moves):
    """Indices of the feed moves straight down (Z only)."""
    return [k for k, m in enumerate(moves) if m.kind == "feed" and np.all(np.isfinite(m.start))
            and m.start[:2] == m.end[:2] and m.end[2] < m.start[2]]


def test_no_tool_plunges_into_material(job):
    """Every Z-only feed move cuts nothing in the simulation (the stock before and after it are the same);
    the roughing tool goes down beside the stock, more than its radius away from it, the rest tool and the
    finisher's lines along y beside it or over what is already cut."""
    piece, stock, _, _, moves, report = job
    plunges = _plunges(moves)
    assert len(plunges) == report["plunges"]["moves"]
    assert {moves[k].tool for k in plunges} == {1, 2, 3}
    for k in plunges:
        before = machining.simulate(moves[:k], TOOLS, stock, 0.05).heights
        after = machining.simulate(moves[:k + 1], TOOLS, stock, 0.05).heights
        assert np.max(before - after) <= machining.CHECK_TOLERANCE_MM, f"line {moves[k].line}"
        x, y, _ = moves[k].end
        beside = np.hypot(max(-x, 0.0, x - stock.size_mm[0]), max(-y, 0.0, y - stock.size_mm[1]))
        if moves[k].tool == PARAMS["roughing_tool"]:
            assert beside > TOOLS[moves[k].tool].radius_mm
    # The rest tool enters inside the footprint too, where roughing left nothing under it, and so does the
    # finisher over its finished surface.
    for tool in (2, 3):
        assert any(0.0 < moves[k].end[0] < stock.size_mm[0] and 0.0 < moves[k].end[1] < stock.size_mm[1]
                   for k in plunges if moves[k].tool == tool)


def _finishing_moves(moves, extent=(np.inf, np.inf), led_in_only=False):
    """The finishing tool's feed moves with a horizontal part, but for the first of each cut (a lead-in from
    beside the stock or the start of a ramp onto the finished surface); ``led_in_only``: only those of the
    cuts led in from beside the stock, the footprint ``extent`` (x, y mm)."""
    kept, led_in = [], True
    for before, m in zip(moves, moves[1:]):
        if m.tool != PARAMS["finishing_tool"] or m.kind != "feed" or not np.all(np.isfinite(m.start)):
            continue
        if (m.start[0], m.start[1]) == (m.end[0], m.end[1]):  # the approach of a cut
            x, y = m.end[:2]
            led_in = not (0.0 <= x <= extent[0] and 0.0 <= y <= extent[1])
            continue
        if before.kind == "feed" and (before.start[0], before.start[1]) != (before.end[0], before.end[1]) and \
                min(m.start[:2]) >= 0.0 and (led_in or not led_in_only):
            kept.append(m)
    return kept


def _path_above_drop_cutter(surface, moves, samples=12):
    """(lowest, highest) of (straight move - drop-cutter) over points inside each finishing move."""
    t = np.linspace(0.0, 1.0, samples + 2)[1:-1]
    a, b = np.array([m.start for m in moves]), np.array([m.end for m in moves])
    points = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    ball = TOOLS[PARAMS["finishing_tool"]]
    gap = points[..., 2] - dropcutter.drop_cutter(surface, ball, points[..., 0], points[..., 1])
    return gap.min(), gap.max()


def test_finishing_moves_do_not_cut_through_walls(job):
    piece, _, _, _, moves, _ = job
    lowest, _ = _path_above_drop_cutter(piece.machining_heights(), _finishing_moves(moves))
    assert lowest >= -(MILL.chord_tolerance_mm + 2e-4)  # the proven chord bound, plus G-code rounding
    _, highest = _path_above_drop_cutter(piece.machining_heights(), _finishing_moves(moves, piece.extent_mm, led_in_only=True))
    assert highest < 0.05


def _raster_reach(surface, ball, xs, ys, lines, along):
    """What a full raster of ``ball`` along axis ``along`` over ``lines`` leaves at most at the nodes (xs, ys):
    the drop-cutter at the nearest line position plus the ball's profile at the distance across."""
    coords = ys if along == 0 else xs
    nearest = lines[np.abs(coords[:, None] - lines[None, :]).argmin(axis=1)]
    if along == 0:  # lines along x at y = nearest[j]
        px, py = np.meshgrid(xs, nearest)
        offset = np.abs(ys - nearest)[:, None]
    else:
        px, py = np.meshgrid(nearest, ys)
        offset = np.abs(xs - nearest)[None, :]
    return dropcutter.drop_cutter(surface, ball, px, py) + ball.profile(offset)


def test_undercut_within_the_scallop_tolerance_or_what_two_rasters_leave(job):
    """Left material is within the scallop tolerance wherever full rasters along x and along y would leave
    more (there the lines along y run), at most what they leave (from the nearest line position: the scallop
    and the unreachable), plus the most a finishing move runs above the drop-cutter."""
    piece, stock, _, _, moves, report = job
    surface = piece.machining_heights()
    zmap = machining.simulate(moves, TOOLS, stock, PITCH)  # the Z-map verify judged
    xs, ys = zmap.coordinates()
    ball = TOOLS[PARAMS["finishing_tool"]]
    stepover = finishing.finishing_stepover(ball, PARAMS["finishing_stepover_mm"], MILL.finishing_scallop_mm)
    lines_x, lines_y = finishing._raster_lines(stock.size_mm, stepover)
    both = np.minimum(_raster_reach(surface, ball, xs, ys, lines_y, 0), _raster_reach(surface, ball, xs, ys, lines_x, 1))
    xx, yy = np.meshgrid(xs, ys)
    left = zmap.heights - surface.at(xx, yy)
    _, above = _path_above_drop_cutter(surface, _finishing_moves(moves, piece.extent_mm, led_in_only=True), samples=40)
    bound = np.maximum(MILL.finishing_scallop_mm, both - surface.at(xx, yy) + above)
    assert np.all(left <= bound + 1e-4)
    assert report["undercut_mm"]["max"] == pytest.approx(left.max())
    assert report["undercut_mm"]["p99"] == pytest.approx(np.percentile(left, 99))


def test_the_bound_of_what_a_raster_leaves_is_the_same_at_single_points_as_on_the_grid():
    """The finisher's bound of what one raster leaves, by erosion on its judging grid and point by point (where
    the second raster is judged), at random points of a bumpy surface, for lines along x and along y."""
    jj, ii = np.mgrid[0:13, 0:11].astype(float)
    surface = Heightfield(2.0 + 0.4 * np.sin(ii / 1.5) * np.cos(jj / 2.0), (1.0, 1.0))
    ball = MILL.finishing_tool
    features = dropcutter.SurfaceFeatures(surface)
    slope = finishing._neighbourhood_slope(features, ball)
    spacing = finishing._finishing_spacing(slope, ball, MILL.chord_tolerance_mm)
    overrun = finishing._edge_overrun(features, slope, ball, MILL.chord_tolerance_mm)
    lines = finishing._raster_lines(surface.extent_mm, 0.3)
    x, y = finishing._scallop_grid(surface.extent_mm, lines[1], 0)  # the first raster's, along x
    rng = np.random.default_rng(3)
    for along in (0, 1):
        raster = finishing._raster(features, ball, spacing, lines[1 - along], along, overrun)
        grid = finishing._raster_left(surface, ball, raster, x, y)
        assert np.all(np.isfinite(grid)) and grid.max() > 0.0
        j, i = rng.integers(0, len(y), 400), rng.integers(0, len(x), 400)
        np.testing.assert_allclose(finishing._raster_left(surface, ball, raster, x, y, (j, i)), grid[j, i], atol=1e-9)


def test_lines_along_y_only_where_those_along_x_leave_too_much():
    """On a gentle surface one raster along x finishes all; over a valley along x (which lines along x,
    0.24 mm apart, cross at a kink of the drop-cutter) lines along y run about the valley only, entering over
    the finished surface by a ramp or from beside the stock, and the program verifies."""
    jj, ii = np.mgrid[0:17, 0:13].astype(float)
    gentle = Piece("gentle", 1, "marble", "bottom", 4.0, Heightfield(2.0 + 0.3 * np.sin(ii / 2.0) * np.cos(jj / 3.0),
                                                                    (1.0, 1.0)))
    finishing = toolpath.plan(gentle, Stock.for_piece(gentle, 1.0), MILL)[-1]
    assert finishing.name == "finishing" and len(finishing.cuts) == 1
    valley = Piece("valley", 1, "marble", "bottom", 4.0,
                   Heightfield(1.5 + 0.6 * np.exp(-((jj - 8.0) / 1.2) ** 2) + 0.05 * ii, (1.0, 1.0)))
    stock = Stock.for_piece(valley, 1.0)
    first, *more = toolpath.plan(valley, stock, MILL)[-1].cuts
    assert more
    inside = [cut.points[:, :2] for cut in more]
    assert all(np.all(np.abs(points[:, 1] - 8.0) < 5.0) for points in inside)  # about the valley
    along_y = sum(np.linalg.norm(np.diff(points, axis=0), axis=1).sum() for points in inside)
    assert along_y < 0.6 * np.linalg.norm(np.diff(first.points[:, :2], axis=0), axis=1).sum()
    surface = valley.machining_heights()
    for cut in more:
        start = cut.points[0]
        if 0.0 <= start[0] <= 12.0 and 0.0 <= start[1] <= 16.0:  # over the finished surface, coming down
            assert start[2] > dropcutter.drop_cutter(surface, MILL.finishing_tool, start[0], start[1])
            assert cut.points[1, 2] <= start[2]
    moves = gcode.parse_program(gcode.program_text(valley, stock, MILL, toolpath.plan(valley, stock, MILL))[0])
    report = machining.verify(valley, moves, stock, MILL, 0.05)
    assert report["ok"], report["problems"]


def _edge_band_left(piece) -> tuple[float, dict]:
    """The most material left within 0.15 mm of the footprint's edges, and the program's verify report."""
    stock = Stock.for_piece(piece, 1.0)
    moves = gcode.parse_program(gcode.program_text(piece, stock, MILL, toolpath.plan(piece, stock, MILL))[0])
    report = machining.verify(piece, moves, stock, MILL, 0.05)
    zmap = machining.simulate(moves, TOOLS, stock, 0.05)
    xs, ys = zmap.coordinates()
    xx, yy = np.meshgrid(xs, ys)
    left = zmap.heights - piece.machining_heights().at(xx, yy)
    edge = np.minimum(np.minimum(xx, xs[-1] - xx), np.minimum(yy, ys[-1] - yy))
    return float(left[edge <= 0.15].max()), report


def test_finishing_runs_past_the_edges_and_leaves_no_lip(monkeypatch):
    """A surface rising steeply from its edges (slope 0.65): the finishing lines run on past the edges, so
    the whole face, edges included, is within the boundary tolerance (0.02 mm); lines ending on the edges
    would leave a lip of a quarter millimetre there."""
    jj, ii = np.mgrid[0:11, 0:13].astype(float)
    heights = 1.0 + 2.5 * np.sin(np.pi * ii / 12) * np.sin(np.pi * jj / 10)
    piece = Piece("dome", 1, "marble", "bottom", 5.0, Heightfield(5.0 - heights, (1.0, 1.0)))
    lip, report = _edge_band_left(piece)
    assert report["ok"], report["problems"]
    assert lip <= 0.02 and report["undercut_mm"]["max"] <= 0.02
    monkeypatch.setattr(finishing, "_edge_overrun", lambda *args: (0.0, math.inf))
    ending_on_edges, _ = _edge_band_left(piece)
    assert ending_on_edges > 0.2


def test_stats_agree_with_the_parsed_moves(job):
    _, _, path, stats, moves, _ = job
    known = [m for m in moves if np.all(np.isfinite(m.start)) and np.all(np.isfinite(m.end))]
    feed = [m for m in known if m.kind == "feed"]
    rapid = [m for m in known if m.kind == "rapid"]
    length = lambda ms: sum(math.dist(m.start, m.end) for m in ms)  # noqa: E731
    assert stats["moves"] == {"feed": len(feed), "rapid": sum(m.kind == "rapid" for m in moves)}
    assert stats["length_mm"]["feed"] == pytest.approx(length(feed), rel=1e-9)
    assert stats["length_mm"]["rapid"] == pytest.approx(length(rapid), rel=1e-9)
    minutes = sum(math.dist(m.start, m.end) / m.feed_mm_min for m in feed) + length(rapid) / 5000.0
    assert stats["minutes"] == pytest.approx(minutes, rel=1e-9)
    assert stats["lines"] == len(path.read_text().splitlines())
    assert sum(op["minutes"] for op in stats["operations"]) == pytest.approx(stats["minutes"])


def test_program_layout(job):
    _, stock, path, _, moves, _ = job
    lines = path.read_text().splitlines()
    code = [line for line in lines if not line.startswith("(")]
    # The safety line, the spindle, the offset and coolant off, up to the machine's top of travel, the end.
    assert code[0] == f"G21 G90 G17 G94 G40 G80 G64 P{MILL.chord_tolerance_mm:.4f}" and code[1] == "G54"
    assert code[-5:] == ["M5", "M9", "G49", "G53 G0 Z0.0000", "M30"]
    assert [line for line in code if "M6" in line] == ["T1 M6", "T2 M6", "T3 M6"]
    assert [line for line in code if line in ("M7", "M8")] == ["M7"] * 3  # the air blast after each change
    for number in (1, 2, 3):
        assert lines[lines.index(f"T{number} M6") + 1] == f"G43 H{number}"
    # Each tool at its own speed and feeds: 300 m/min on its circumference within 3000 to 24000 rpm, 0.005 mm
    # per tooth per mm of diameter on its 2 flutes, plunging at a quarter of that.
    speeds = {1: 15915, 2: 24000, 3: 24000}  # 6 mm, 3 mm, 2 mm ball
    feeds = {1: 954.9, 2: 720.0, 3: 480.0}
    for number in (1, 2, 3):
        assert lines[lines.index(f"T{number} M6") + 2] == f"S{speeds[number]} M3"
    assert {(m.tool, m.spindle_rpm) for m in moves if m.spindle_rpm > 0} == set(speeds.items())
    for number in (1, 2, 3):
        used = {m.feed_mm_min for m in moves if m.kind == "feed" and m.tool == number}
        assert used <= {feeds[number], round(feeds[number] / 4, 1)} and feeds[number] in used
    safe = stock.top_mm + PARAMS["safe_height_mm"]
    for previous, move in zip(moves, moves[1:]):  # every XY rapid happens at the safe height
        if move.kind == "rapid" and (move.start[0], move.start[1]) != (move.end[0], move.end[1]):
            assert move.start[2] == pytest.approx(safe, abs=1e-4) and move.end[2] == pytest.approx(safe, abs=1e-4)
    assert all(re.fullmatch(r"-?\d+\.\d{4}", word[1:]) for line in code for word in line.split() if word[0] in "XYZ")


def test_a_program_is_safe_for_any_block_within_the_stock_tolerance(tmp_path):
    """The stock is the thinnest purchasable block that holds the piece even at its thinnest; the program
    starts from the thickest, so both extremes verify (no rapid in material, every pass within the step
    down). A program planned for the nominal block alone is caught on the thickest."""
    piece = heterogeneous_piece()
    top = float(piece.machining_heights().nodes.max())
    stock = Stock.for_piece(piece, 1.0, heights_mm=(3, 4, 5, 6, 8, 10), tolerance_mm=0.5)
    assert top + 1.5 <= stock.top_mm and stock.top_mm in (3, 4, 5, 6, 8, 10)
    assert stock.top_mm - 1 < top + 1.5  # the thinnest that holds it
    path = tmp_path / "toleranced.ngc"
    gcode.write_program(path, piece, stock, MILL)
    text = path.read_text()
    assert f"safe for any block up to {stock.max_top_mm:.3f} mm" in text
    moves = gcode.parse_program(text)
    for block in (stock.max_top_mm, stock.top_mm, stock.min_top_mm):
        report = machining.verify(piece, moves, Stock(stock.size_mm, block), MILL, 0.05)
        assert report["ok"], (block, report["problems"])
        assert report["stock_top_mm"] == block and report["rapids"]["max_removed_mm"] == 0.0
        assert max(report["depth_of_cut_mm"][t.number] for t in MILL.roughing_tools) <= MILL.stepdown_mm + 5e-4
    nominal = gcode.parse_program(gcode.program_text(piece, Stock(stock.size_mm, stock.top_mm), MILL,
                                                     toolpath.plan(piece, Stock(stock.size_mm, stock.top_mm),
                                                                   MILL))[0])
    report = machining.verify(piece, nominal, stock, MILL, 0.05)  # judged on the thickest block
    assert not report["ok"] and report["stock_top_mm"] == stock.max_top_mm
    assert any("more than stepdown_mm" in problem for problem in report["problems"]), report["problems"]
    with pytest.raises(ValueError, match=r"needs stock at least .* fabrication.mill.stock_heights_mm is 4"):
        Stock.for_piece(piece, 1.0, heights_mm=(3, 4), tolerance_mm=0.5)
    with pytest.raises(ValueError, match="outside the stock"):
        stock.as_bought(stock.max_top_mm + 0.1)


def test_flat_top_piece_verifies(tmp_path):
    """A piece turned over for milling (flat side up in the stack) verifies too, with coolant and G55."""
    piece = heterogeneous_piece(flat="top")
    stock = Stock.for_piece(piece, 0.5)
    params = mill(work_offset="G55", coolant="flood", rest_tools=[])
    path = tmp_path / "turned.ngc"
    gcode.write_program(path, piece, stock, params)
    text = path.read_text()
    assert "G55" in text.splitlines() and "M8" in text and "M9" in text
    report = machining.verify(piece, gcode.parse_program(text), stock, params, 0.05)
    assert report["ok"], report["problems"]


def test_the_fanuc_post_wraps_the_same_moves_in_its_dialect(tmp_path):
    """The Fanuc post: "%" lines around the program, its O number, G64 without a tolerance; the moves are the
    LinuxCNC program's, and they verify."""
    piece = heterogeneous_piece()
    stock = Stock.for_piece(piece, 1.0)
    texts = {}
    for post in ("linuxcnc", "fanuc"):
        path = tmp_path / f"piece.{post}"
        gcode.write_program(path, piece, stock, mill(post=post), number=1002)
        texts[post] = path.read_text()
    lines = texts["fanuc"].splitlines()
    assert lines[0] == lines[-1] == "%" and lines[1] == "O1002 (middle-a)" and lines[-2] == "M30"
    assert "G21 G90 G17 G94 G40 G80 G64" in lines and not any(" P" in line for line in lines if "G64" in line)
    moves = {post: gcode.parse_program(text) for post, text in texts.items()}
    assert [m[:3] for m in moves["fanuc"]] == [m[:3] for m in moves["linuxcnc"]]
    report = machining.verify(piece, moves["fanuc"], stock, mill(post="fanuc"), 0.05)
    assert report["ok"], report["problems"]
    with pytest.raises(ValueError, match="O number is 1 to 9999"):
        gcode.write_program(tmp_path / "bad.nc", piece, stock, mill(post="fanuc"), number=10000)


def test_a_slab_is_faced_with_the_flat_end_mill_instead_of_finished(tmp_path):
    """A flat shaped side: roughing, then one facing zig-zag of the flat roughing tool at the surface, no ball
    finishing; the simulated part has neither overcut nor undercut beyond the verification's tolerances."""
    piece = Piece("slab", 2, "marble", "bottom", 5.0, Heightfield(np.full((13, 17), 1.5), (1.0, 1.0)))
    stock = Stock.for_piece(piece, 0.5)
    operations = toolpath.plan(piece, stock, MILL)
    assert [op.name for op in operations] == ["roughing", "facing"]
    facing = operations[-1]
    assert facing.tool.number == PARAMS["roughing_tool"] and facing.tool.kind == "flat"
    points = facing.cuts[0].points
    assert np.all(points[:, 2] == 3.5)  # the surface's height above the flat side
    assert points[0, 0] < -facing.tool.radius_mm and points[1, 0] == 0.0  # led in from beside the stock
    rows = np.unique(points[:, 1])
    assert rows[0] == 0.0 and rows[-1] == 12.0
    assert np.max(np.diff(rows)) <= PARAMS["roughing_stepover"] * facing.tool.diameter_mm + 1e-12
    path = tmp_path / "slab.ngc"
    gcode.write_program(path, piece, stock, MILL)
    report = machining.verify(piece, gcode.parse_program(path.read_text()), stock, MILL, 0.05)
    assert report["ok"], report["problems"]
    assert report["undercut_mm"]["max"] < 1e-6


# --- Broken programs -------------------------------------------------------------------------------

def _first_line(lines, start, pattern):
    return next(k for k in range(start, len(lines)) if re.match(pattern, lines[k]))


def _gouge(lines):
    finishing = lines.index("T3 M6")
    k = _first_line(lines, finishing + 200, r"X\S+ Z\S+$")
    z = float(lines[k].split("Z")[1])
    lines[k] = lines[k].split("Z")[0] + f"Z{z - 0.5:.4f}"
    return "overcut"


def _rapid_cut(lines):
    plunge = _first_line(lines, lines.index("T1 M6"), r"G1 Z")
    lines[plunge + 1] = lines[plunge + 1].replace("F1200.0", "").strip()
    lines[plunge + 1] = "G0 " + lines[plunge + 1]
    lines[plunge + 2] = "G1 " + lines[plunge + 2] + " F1200.0"
    return "rapid moves remove"


def _wrong_offset(lines):
    lines[lines.index("G43 H3")] = "G43 H2"
    return "tool length offset H2"


def _spindle_stopped(lines):
    lines.insert(lines.index("T3 M6") + 3, "M5")
    return "spindle stopped"


def _plunge_without_lead_in(lines):
    """The first roughing level goes down on the stock's corner instead of beside it."""
    start = _first_line(lines, lines.index("T1 M6"), r"X-\S+ Y0.0000$")
    lines[start] = "X0.0000 Y0.0000"
    return "tool 1 plunges straight down"


@pytest.mark.parametrize("breakage", [_gouge, _rapid_cut, _wrong_offset, _spindle_stopped, _plunge_without_lead_in])
def test_broken_program_is_caught(job, breakage):
    piece, stock, path, _, _, _ = job
    lines = path.read_text().splitlines()
    expected = breakage(lines)
    report = machining.verify(piece, gcode.parse_program("\n".join(lines)), stock, MILL, 0.05)
    assert not report["ok"]
    assert any(expected in problem for problem in report["problems"]), report["problems"]


def test_too_deep_pass_is_caught(job):
    piece, stock, _, _, moves, report = job
    shallow = mill(stepdown_mm=0.3)
    assert report["depth_of_cut_mm"][1] > 0.3
    result = machining.verify(piece, moves, stock, shallow, 0.05)
    assert any("more than stepdown_mm = 0.3" in problem for problem in result["problems"])


# --- Parser ----------------------------------------------------------------------------------------

def test_parser_follows_modal_state():
    text = "\n".join([
        "%", "(a test)", "G21 G90 G17 G94", "G54", "T2 M6", "G43 H2 ; offset", "S8000 M3", "G0 Z5", "X1 Y2",
        "G1 Z-0.5 F200", "X3", "Y4 Z0.25 F900.0", "G0 Z5", "M5", "M30", "%",
    ])
    moves = gcode.parse_program(text)
    assert [m.kind for m in moves] == ["rapid", "rapid", "feed", "feed", "feed", "rapid"]
    assert [m.line for m in moves] == [8, 9, 10, 11, 12, 13]
    assert np.isnan(moves[0].start).all() and moves[0].end[2] == 5.0 and np.isnan(moves[0].end[:2]).all()
    assert moves[1].end == (1.0, 2.0, 5.0)
    assert moves[3].start == (1.0, 2.0, -0.5) and moves[3].end == (3.0, 2.0, -0.5)
    assert moves[4].end == (3.0, 4.0, 0.25) and moves[4].feed_mm_min == 900.0 and moves[3].feed_mm_min == 200.0
    assert {(m.tool, m.length_offset, m.spindle_rpm, m.work_offset) for m in moves} == {(2, 2, 8000.0, "G54")}


def test_parser_reads_the_safety_line_and_the_raise_to_the_machine_top():
    text = "\n".join(["G21 G90 G17 G94 G40 G80 G64 P0.002", "G54", "T1 M6", "G43 H1", "S9000 M3", "M7",
                      "G0 X1 Y2 Z5", "M5", "M9", "G49", "G53 G0 Z0", "M30"])
    moves = gcode.parse_program(text)
    assert [m.line for m in moves] == [7, 11]
    assert moves[1].kind == "rapid" and moves[1].start[:2] == (1.0, 2.0) and moves[1].end == (1.0, 2.0, math.inf)
    assert math.isnan(moves[1].start[2])  # G49 left Z unknown: the controlled point moved by the tool's length


@pytest.mark.parametrize("bad, words", [
    ("G2 X1 Y1 I1 J0", ["line 4", "G2"]),
    ("G1 X1 Q2", ["line 4", "Q2"]),
    ("G20", ["line 4", "G20"]),
    ("G91", ["line 4", "G91"]),
    ("G1 X1 % Y2", ["line 4", "%"]),
    ("G1 X1 (unclosed", ["line 4", "not closed"]),
    ("G0 G1 X1", ["line 4", "modal group"]),
    ("G1 X1 X2", ["line 4", "X given twice"]),
    ("M4", ["line 4", "M4"]),
    ("O1234", ["line 4", "a program number after the program's start"]),
    ("G0 X1 P0.01", ["line 4", "belongs to G64 only"]),
    ("G53 G0 X0 Z0", ["line 4", "G53 only as a rapid in Z"]),
    ("G53 G1 Z0 F100", ["line 4", "G53 only as a rapid in Z"]),
])
def test_parser_rejects_what_it_does_not_know(bad, words):
    text = "\n".join(["G21 G90", "T1 M6", "G43 H1", bad, "M30"])
    with pytest.raises(ValueError) as error:
        gcode.parse_program(text)
    for word in words:
        assert word in str(error.value)


@pytest.mark.parametrize("text, words", [
    ("G0 X1\nG21 G90", ["line 1", "G21"]),
    ("G21 G90\nG1 X1", ["line 2", "feed rate"]),
    ("G21 G90\nX1", ["line 2", "G0 or G1"]),
    ("G21 G90\nM30\nG0 X1", ["line 3", "after the end"]),
])
def test_parser_rejects_bad_order(text, words):
    with pytest.raises(ValueError) as error:
        gcode.parse_program(text)
    for word in words:
        assert word in str(error.value)


def test_params_are_checked():
    piece = heterogeneous_piece()
    stock = Stock.for_piece(piece, 1.0)
    for change, words in [({"stepdown_mm": -1}, ["stepdown_mm"]), ({"rest_tools": [9]}, ["rest_tools[0]", "9"]),
                          ({"roughing_tool": 3}, ["roughing_tool", "flat"]), ({"work_offset": "G92"}, ["work_offset"]),
                          ({"cutting": {"default": {"surface_speed_m_min": 1}}}, ["cutting.default", "chip_load"]),
                          ({"spindle_rpm": [24000, 3000]}, ["spindle_rpm", "min < max"])]:
        with pytest.raises(ValueError) as error:
            toolpath.plan(piece, stock, mill(**change))
        for word in words:
            assert word in str(error.value)
    with pytest.raises(ValueError, match="ball end mill"):  # a flat finisher follows the slopes only in tiny steps
        toolpath.plan(piece, stock, mill(finishing_tool=2, chord_tolerance_mm=1e-6))
    with pytest.raises(ValueError, match="unknown"):  # a key the schema does not have (absent ones take its defaults)
        toolpath.plan(piece, stock, mill(safe_height=5.0))
    with pytest.raises(ValueError, match="footprint"):
        toolpath.plan(piece, Stock((9.0, 6.0), 4.0), MILL)


# --- LinuxCNC ----------------------------------------------------------------------------------------

RS274 = shutil.which("rs274")
CANONICAL_MOVE = re.compile(r"STRAIGHT_(TRAVERSE|FEED)\(([^,]+), ([^,]+), ([^,]+),")


@pytest.mark.skipif(RS274 is None, reason="LinuxCNC's standalone interpreter rs274 is not installed; install it with "
                                          "'apt-get install -y linuxcnc-uspace libboost-python1.74.0' (Debian 12)")
@pytest.mark.parametrize("offset", ["G54", "G55"])
def test_rs274_reads_the_same_moves(tmp_path, offset):
    """LinuxCNC accepts the program (with the project's tools and nonzero work offsets), and its canonical
    moves, in program coordinates (the work offset and the tool length offsets are applied by the motion
    layer, which rs274 reports beside them), are the parser's to 1e-6 mm."""
    piece = heterogeneous_piece()
    stock = Stock.for_piece(piece, 1.0)
    params = mill(work_offset=offset)
    program = tmp_path / "piece.ngc"
    gcode.write_program(program, piece, stock, params)
    output = tmp_path / "canon.txt"
    offsets = shutil.copy(LINUXCNC / "offsets.var", tmp_path)  # rs274 writes its parameters back on exit
    run = subprocess.run([RS274, "-g", "-t", str(LINUXCNC / "tools.tbl"), "-v", str(offsets), str(program),
                          str(output)], capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=120)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    canon = output.read_text()
    system = {"G54": 1, "G55": 2}[offset]
    reported = re.findall(rf"SET_G5X_OFFSET\({system}, ([^,]+), ([^,]+), ([^,]+),", canon)
    assert reported and np.any(np.abs(np.array(reported[-1], float)) > 1.0)  # the offsets are really nonzero
    lengths = re.findall(r"USE_TOOL_LENGTH_OFFSET\(0.0000 0.0000 ([\d.]+),", canon)
    assert lengths[1:4] == ["50.8000", "50.8000", "63.5000"]  # tools.tbl's Z (inches), tools 1, 2, 3
    theirs = np.array([[float(v) for v in match[1:]] for match in CANONICAL_MOVE.findall(canon)])
    kinds = [match[0] for match in CANONICAL_MOVE.findall(canon)]
    ours = gcode.parse_program(program.read_text())
    assert len(ours) == len(theirs)
    assert kinds == ["TRAVERSE" if m.kind == "rapid" else "FEED" for m in ours]
    mine = np.array([m.end for m in ours])
    known = np.isfinite(mine)
    assert known.mean() > 0.99
    assert np.abs(mine[known] - theirs[known]).max() <= 1e-6
