"""Tool-feasible layer boundaries (sssfab.fab.boundaries) and the split of layers into pieces (sssfab.fab.split)."""

import re

import numpy as np
import pytest
import scipy.ndimage
from PIL import Image
from sssfab import render
from sssfab.fab import boundaries, split
from sssfab.fab.heightfield import Heightfield, Piece
from sssfab.fab.tools import Tool
from sssfab.io import InputError
from sssfab.volume import LayeredVolume

BALL = Tool(3, "ball", 2.0, 10.0)
FLAT = Tool(2, "flat", 2.0, 15.0)
NAMES = ("white", "translucent", "red")
VOXEL = (1.0, 1.0, 0.1)
NY, NX = 10, 12
THICKNESS = 14.0
TOLERANCE = 0.02
MAX_SHIFT = 2.0
MIN_LAYER = 1.0
MIN_PIECE = 1.0
TILED_MIN_PIECE = 0.8  # the overlapping layer's pieces; its top layer is 0.8 mm thick where it is thinnest


def layered(boundaries_mm) -> LayeredVolume:
    """A 3-layer volume, layer l of material l; boundaries_mm: the two inner boundaries [NY, NX] each."""
    depths = np.stack([np.zeros((NY, NX)), *boundaries_mm, np.full((NY, NX), THICKNESS)], axis=-1)
    layers = np.broadcast_to(np.arange(3, dtype=np.int16), (NY, NX, 3)).copy()
    return LayeredVolume(NAMES, layers, depths, VOXEL)


def stepped_volume(seed=0) -> LayeredVolume:
    """Boundary 1: a ramp with 2 x 2 patches stepped by 0, 1 or 2 mm; boundary 2: a column by column 0, 1 or 2 mm."""
    rng = np.random.default_rng(seed)
    x = np.arange(NX)[None, :]
    patches = rng.integers(0, 3, size=(NY // 2, NX // 2)).repeat(2, axis=0).repeat(2, axis=1)
    upper = np.round((2.0 + 0.1 * x + patches) * 10) / 10
    lower = 8.0 + rng.integers(0, 3, size=(NY, NX))
    return layered([upper, lower])


def volume_of(surfaces) -> LayeredVolume:
    """The 3-layer volume whose boundaries are the square means of the 4 boundary surfaces."""
    depths = np.stack([surface.cell_means() for surface in surfaces], axis=-1)
    layers = np.broadcast_to(np.arange(3, dtype=np.int16), (NY, NX, 3)).copy()
    return LayeredVolume(NAMES, layers, depths, VOXEL)


def bump(centre, radius) -> np.ndarray:
    """At the nodes: 1 at node centre (x, y), falling as cos^2 to 0 at ``radius`` squares, 0 beyond."""
    j, i = np.mgrid[0 : NY + 1, 0 : NX + 1]
    distance = np.hypot(i - centre[0], j - centre[1]) / radius
    return np.cos(0.5 * np.pi * np.minimum(distance, 1.0)) ** 2


def boundary_surfaces(top, bottom) -> list[Heightfield]:
    """The 4 boundaries of a 3-layer stack: the flat face, the middle layer's top and bottom, the flat back."""
    flat = np.zeros((NY + 1, NX + 1))
    return [Heightfield(nodes, VOXEL[:2]) for nodes in (flat, top, bottom, flat + THICKNESS)]


def overlapping_surfaces() -> list[Heightfield]:
    """A middle layer whose top dips to 3.5 mm on one side and whose bottom rises to 3 mm on the other."""
    top = 0.8 + 2.7 * np.maximum(bump((2, 3), 3.5), bump((9, 2), 3.0))
    bottom = 7.5 - 4.5 * bump((9, 7), 4.0)
    return boundary_surfaces(top, bottom)


@pytest.fixture(scope="module")
def tiled():
    """(surfaces, pieces) of the stack whose middle layer's sides overlap in depth."""
    surfaces = overlapping_surfaces()
    return surfaces, split.split_layers(volume_of(surfaces), surfaces, TILED_MIN_PIECE)


def squares_of(piece) -> tuple[slice, slice]:
    """The rows and columns of grid squares under a piece's footprint, from its origin and extent."""
    (ox, oy), (ex, ey) = piece.origin_mm, piece.extent_mm
    return (slice(round(oy / VOXEL[1]), round((oy + ey) / VOXEL[1])),
            slice(round(ox / VOXEL[0]), round((ox + ex) / VOXEL[0])))


@pytest.fixture(scope="module", params=[BALL, FLAT], ids=["ball", "flat"])
def made(request):
    """(tool, volume, surfaces, volume as made, report, pieces) of the stepped volume."""
    tool, volume = request.param, stepped_volume()
    surfaces, as_made, report = boundaries.make_feasible(volume, tool, MAX_SHIFT, TOLERANCE, MIN_LAYER)
    return tool, volume, surfaces, as_made, report, split.split_layers(as_made, surfaces, MIN_PIECE)


def in_machine_frame(piece, points):
    """Points (x, y, depth) in the stack -> (x, y, Z) in the piece's machine frame."""
    stack = np.column_stack([points[:, 0], points[:, 1], -points[:, 2], np.ones(len(points))])
    return (np.linalg.inv(piece.to_stack()) @ stack.T).T[:, :3]


def contains(piece, points) -> np.ndarray:
    """Whether each stack point lies in the piece: 0 <= Z <= the machining height at its (x, y)."""
    machine = in_machine_frame(piece, points)
    return (machine[:, 2] >= 0.0) & (machine[:, 2] <= piece.machining_heights().at(machine[:, 0], machine[:, 1]))


def test_flat_volume_is_unchanged_and_splits_into_slabs():
    volume = layered([np.full((NY, NX), 2.3), np.full((NY, NX), 7.1)])
    surfaces, as_made, report = boundaries.make_feasible(volume, BALL, 0.1, TOLERANCE, MIN_LAYER)
    assert np.array_equal(as_made.boundaries, volume.boundaries)
    assert np.array_equal(as_made.materials, volume.materials)
    for depth, surface in zip((0.0, 2.3, 7.1, THICKNESS), surfaces):
        assert np.all(surface.nodes == depth)
    assert all(entry["max_shift_mm"] == 0.0 and entry["interference_mm"] == 0.0 for entry in report["boundaries"])
    pieces = split.split_layers(as_made, surfaces, MIN_PIECE)
    assert [p.name for p in pieces] == ["layer0", "layer1", "layer2"]
    assert all(p.flat == "bottom" and np.ptp(p.surface.nodes) == 0.0 for p in pieces)
    assert [p.material for p in pieces] == list(NAMES)
    block = NX * VOXEL[0] * NY * VOXEL[1] * THICKNESS
    assert sum(p.volume_mm3() for p in pieces) == pytest.approx(block, rel=1e-12)
    assert [p.volume_mm3() for p in pieces] == pytest.approx([NX * NY * t for t in (2.3, 4.8, 6.9)], rel=1e-12)


def test_interference_of_known_shapes():
    """A plane has none; a tent of slopes +-a leaves a R a / 2 (flat) or R (1 / cos(atan a) - 1) (ball) ridge."""
    j, i = np.mgrid[0 : NY + 1, 0 : NX + 1]
    plane = Heightfield(3.0 + 0.3 * i - 0.2 * j, (1.0, 1.0))
    assert boundaries.interference_mm(plane, BALL, 0.125) == pytest.approx(0.0, abs=1e-12)
    assert boundaries.interference_mm(plane, FLAT, 0.125) == pytest.approx(0.0, abs=1e-12)
    a = 0.2
    tent = Heightfield(3.0 + a * np.abs(i - 6.0), (1.0, 1.0))
    assert boundaries.interference_mm(tent, FLAT, 0.125) == pytest.approx(FLAT.radius_mm * a, rel=1e-9)
    ridge = BALL.radius_mm * (1.0 / np.cos(np.arctan(a)) - 1.0)
    assert boundaries.interference_mm(tent, BALL, 0.05) == pytest.approx(ridge, rel=0.05)


def test_tiled_recomputation_matches_the_whole_grid():
    """After a local change only the tiles within the tool's reach of it are recomputed, and the
    per-square interference equals that of the whole grid computed afresh."""
    rng = np.random.default_rng(3)
    shape, per_square = (36, 34), (8, 8)
    nodes = rng.random((shape[0] + 1, shape[1] + 1)) * 0.3

    def whole(z):
        samples = boundaries._sample_surface(Heightfield(z, (1.0, 1.0)), per_square)
        return boundaries._square_excess(boundaries._interference_map(samples, BALL, (0.125, 0.125)), per_square, shape)

    before = whole(nodes)
    squares = boundaries._SquareInterference(BALL, (1.0, 1.0), per_square, shape, float(np.median(before)))
    assert np.array_equal(squares.update(nodes), before)
    windows = []
    recompute = squares._window

    def recording(z, rows, columns):
        windows.append((rows.start, columns.start))
        return recompute(z, rows, columns)

    squares._window = recording
    changed = nodes.copy()
    changed[30:33, 2:5] += 0.004
    assert np.array_equal(squares.update(changed), whole(changed))
    # The changed nodes move the squares 29 to 32 (rows), 1 to 4 (columns); the tool reaches 2 squares further.
    tile = boundaries.TILE_SQUARES
    reached = [
        (j, i)
        for j in range(0, shape[0], tile)
        for i in range(0, shape[1], tile)
        if j <= 34 and j + tile > 27 and i <= 6
    ]
    assert windows == reached


def test_raw_stair_interferes_by_about_the_step(made):
    """At most the depth range within the tool's reach; at least, on the column-by-column boundary, the
    relief of a lone pit or bump that the tool cannot enter."""
    tool, volume, _, _, report, _ = made
    reach = 2 * int(np.ceil(2 * tool.radius_mm)) + 1
    for entry in report["boundaries"]:
        depths = volume.boundaries[..., entry["boundary"]]
        upper = (scipy.ndimage.maximum_filter(depths, reach) - scipy.ndimage.minimum_filter(depths, reach)).max()
        assert entry["raw_interference_mm"] <= upper + 1e-9
    depths = volume.boundaries[..., 2]
    ring = np.ones((3, 3), bool)
    ring[1, 1] = False
    pit = depths - scipy.ndimage.maximum_filter(depths, footprint=ring, mode="nearest")
    bump = scipy.ndimage.minimum_filter(depths, footprint=ring, mode="nearest") - depths
    # A ball over a 1 mm square pit rests on its edges and sinks R - sqrt(R^2 - 0.25) into it.
    sag = tool.radius_mm - np.sqrt(tool.radius_mm**2 - 0.25) if tool.kind == "ball" else 0.0
    lower = max(pit.max(), bump.max()) - sag
    assert lower >= 1.0 - sag - 1e-9  # a lone pit or bump of at least one 1 mm step
    assert report["boundaries"][1]["raw_interference_mm"] >= lower - 1e-9


def test_feasible_boundaries_within_tolerance_and_shift(made):
    tool, volume, surfaces, as_made, report, _ = made
    assert [entry["boundary"] for entry in report["boundaries"]] == [1, 2]
    for entry in report["boundaries"]:
        b = entry["boundary"]
        surface = surfaces[b]
        assert surface.nodes.shape == (NY + 1, NX + 1)
        interference = boundaries.interference_mm(surface, tool, boundaries.default_sample_mm(VOXEL[:2], tool))
        assert interference <= TOLERANCE
        assert entry["interference_mm"] == pytest.approx(interference, abs=1e-12)
        assert entry["raw_interference_mm"] > 50 * TOLERANCE
        shift = surface.cell_means() - volume.boundaries[..., b]
        assert entry["max_shift_mm"] == pytest.approx(np.abs(shift).max(), abs=1e-12)
        assert entry["rms_shift_mm"] == pytest.approx(np.sqrt(np.mean(shift**2)), abs=1e-12)
        assert entry["max_shift_mm"] <= MAX_SHIFT
        # The surface follows the columns: better than the best plane through them.
        rows, columns = np.mgrid[0:NY, 0:NX]
        design = np.column_stack([np.ones(NY * NX), rows.ravel(), columns.ravel()])
        depths = volume.boundaries[..., b].ravel()
        plane = design @ np.linalg.lstsq(design, depths, rcond=None)[0]
        assert entry["rms_shift_mm"] < np.sqrt(np.mean((plane - depths) ** 2))
        assert np.array_equal(as_made.boundaries[..., b], surface.cell_means())
    assert np.all(surfaces[0].nodes == 0.0) and np.all(surfaces[3].nodes == THICKNESS)
    assert np.array_equal(as_made.materials, volume.materials)


def test_pieces_partition_the_block(made):
    _, _, surfaces, as_made, _, pieces = made
    assert [p.name for p in pieces] == ["layer0", "layer1-upper", "layer1-lower", "layer2"]
    rng = np.random.default_rng(7)
    n = 20000
    points = rng.uniform(0.0, 1.0, size=(n, 3)) * [NX * VOXEL[0], NY * VOXEL[1], THICKNESS]
    inside = np.array([contains(p, points) for p in pieces])
    assert np.all(inside.sum(axis=0) == 1)
    # The layer each point lies in, from the surfaces, and the material the as-made volume has there.
    level = np.array([s.at(points[:, 0], points[:, 1]) for s in surfaces])
    layer = np.sum(points[:, 2][None, :] >= level[1:-1], axis=0)
    column = (points[:, 1] // VOXEL[1]).astype(int), (points[:, 0] // VOXEL[0]).astype(int)
    expected = np.array(NAMES)[as_made.materials[column[0], column[1], layer]]
    owner = np.argmax(inside, axis=0)
    assert np.array_equal(np.array([pieces[k].material for k in owner]), expected)
    assert np.array_equal(np.array([pieces[k].layer for k in owner]), layer)
    block = NX * VOXEL[0] * NY * VOXEL[1] * THICKNESS
    assert sum(p.volume_mm3() for p in pieces) == pytest.approx(block, rel=1e-9)
    # Mating pieces hold the very same surface values.
    assert np.array_equal(pieces[0].surface.nodes, pieces[1].surface.nodes)
    assert pieces[1].flat_depth_mm == pieces[2].flat_depth_mm
    assert np.array_equal(pieces[2].surface.nodes, pieces[3].surface.nodes)


def test_pieces_have_one_flat_side_and_the_minimal_thickness(made):
    _, _, surfaces, _, _, pieces = made
    for piece in pieces:
        heights = piece.machining_heights().nodes
        assert heights.min() >= MIN_PIECE - 1e-9
        assert piece.thickness().nodes.min() >= MIN_PIECE - 1e-9
    top, upper, lower, bottom = pieces
    assert top.flat == "top" and top.flat_depth_mm == 0.0
    assert bottom.flat == "bottom" and bottom.flat_depth_mm == THICKNESS
    assert upper.flat == "bottom" and lower.flat == "top"
    # The cut makes both halves of the middle layer equally thick at their thinnest, the most possible.
    gap = surfaces[2].nodes.min() - surfaces[1].nodes.max()
    assert upper.thickness().nodes.min() == pytest.approx(0.5 * gap, abs=1e-12)
    assert lower.thickness().nodes.min() == pytest.approx(0.5 * gap, abs=1e-12)


def test_stock_and_envelope(made):
    """Each piece's stock: its footprint, the thinnest listed thickness that holds it with the allowance at
    the thinnest within the tolerance; the thickest block must fit the machine's travel."""
    *_, pieces = made
    heights = (2.0, 3.0, 4.0, 6.0, 9.0)
    settings = split.SplitSettings.from_config({"stock_allowance_mm": 1.0, "stock_heights_mm": list(heights),
                                                "stock_tolerance_mm": 0.25})
    for piece in pieces:
        stock = settings.stock(piece)
        assert stock.size_mm == (NX * VOXEL[0], NY * VOXEL[1])
        needed = piece.thickness().nodes.max() + 1.25
        assert stock.top_mm == min(h for h in heights if h >= needed)
        assert stock.max_top_mm == stock.top_mm + 0.25
    split.check_envelope(pieces, settings)
    tight = split.SplitSettings.from_config({"stock_heights_mm": list(heights), "stock_tolerance_mm": 0.25,
                                             "envelope_mm": [660.0, 460.0, 5.0]})
    with pytest.raises(ValueError, match="piece layer2"):
        split.check_envelope(pieces[3:], tight)


def test_pieces_file_round_trip(made, tmp_path):
    *_, report, pieces = made
    path = tmp_path / "pieces.npz"
    split.save_pieces(path, pieces, report)
    loaded, loaded_report = split.load_pieces(path)
    assert loaded_report == report
    assert [(p.name, p.layer, p.material, p.flat, p.flat_depth_mm) for p in loaded] == [
        (p.name, p.layer, p.material, p.flat, p.flat_depth_mm) for p in pieces
    ]
    for a, b in zip(loaded, pieces):
        assert np.array_equal(a.surface.nodes, b.surface.nodes) and a.surface.pitch_mm == b.surface.pitch_mm
    assert [p.name for p in tmp_path.iterdir()] == ["pieces.npz"]


def test_overlapping_sides_are_tiled_with_a_plane_per_tile(tiled):
    surfaces, pieces = tiled
    top, bottom = surfaces[1].nodes, surfaces[2].nodes
    assert top.max() == pytest.approx(3.5) and bottom.min() == pytest.approx(3.0)  # no one plane fits
    assert (bottom - top).min() >= 2 * TILED_MIN_PIECE
    first, *middle, last = pieces
    assert (first.name, last.name) == ("layer0", "layer2")
    n_tiles = len(middle) // 2
    assert n_tiles >= 2
    assert [p.name for p in middle] == [f"layer1-t{k}-{side}" for k in range(n_tiles) for side in ("upper", "lower")]
    covered = np.zeros((NY, NX), int)
    for upper, lower in zip(middle[::2], middle[1::2]):
        assert upper.origin_mm == lower.origin_mm and upper.extent_mm == lower.extent_mm
        assert (upper.flat, lower.flat) == ("bottom", "top") and upper.flat_depth_mm == lower.flat_depth_mm
        rows, columns = squares_of(upper)
        nodes = slice(rows.start, rows.stop + 1), slice(columns.start, columns.stop + 1)
        # The pieces hold the layer's own surfaces over the tile, and the tile's plane fits between them.
        assert np.array_equal(upper.surface.nodes, top[nodes]) and np.array_equal(lower.surface.nodes, bottom[nodes])
        cut = upper.flat_depth_mm
        assert top[nodes].max() + TILED_MIN_PIECE <= cut + 1e-12
        assert cut <= bottom[nodes].min() - TILED_MIN_PIECE + 1e-12
        covered[rows, columns] += 1
    assert np.all(covered == 1)
    origins = [p.origin_mm for p in middle[::2]]
    assert origins == sorted(origins, key=lambda origin: (origin[1], origin[0]))
    for piece in pieces:
        assert piece.thickness().nodes.min() >= TILED_MIN_PIECE - 1e-9


def test_tiled_pieces_partition_the_block(tiled):
    surfaces, pieces = tiled
    rng = np.random.default_rng(11)
    points = rng.uniform(0.0, 1.0, size=(20000, 3)) * [NX * VOXEL[0], NY * VOXEL[1], THICKNESS]
    x, y, depth = points.T
    inside = []
    for piece in pieces:
        (ox, oy), (ex, ey) = piece.origin_mm, piece.extent_mm
        over = (ox <= x) & (x <= ox + ex) & (oy <= y) & (y <= oy + ey)
        shaped = piece.surface.at(np.clip(x - ox, 0, ex), np.clip(y - oy, 0, ey))
        low, high = np.minimum(shaped, piece.flat_depth_mm), np.maximum(shaped, piece.flat_depth_mm)
        inside.append(over & (low <= depth) & (depth <= high))
    inside = np.array(inside)
    assert np.all(inside.sum(axis=0) == 1)
    level = np.array([s.at(x, y) for s in surfaces])
    layer = np.sum(depth[None, :] >= level[1:-1], axis=0)
    assert np.array_equal(np.array([pieces[k].layer for k in np.argmax(inside, axis=0)]), layer)
    block = NX * VOXEL[0] * NY * VOXEL[1] * THICKNESS
    assert sum(p.volume_mm3() for p in pieces) == pytest.approx(block, rel=1e-9)


def test_to_stack_places_an_offset_turned_over_piece_on_its_surface(tiled):
    _, pieces = tiled
    rng = np.random.default_rng(5)
    for flat in ("top", "bottom"):
        piece = max((p for p in pieces if p.flat == flat and "-t" in p.name), key=lambda p: sum(p.origin_mm))
        (ox, oy), (ex, ey) = piece.origin_mm, piece.extent_mm
        assert ox > 0 and oy > 0
        vertices, _ = piece.mesh()
        stack = vertices @ piece.to_stack()[:3, :3].T + piece.to_stack()[:3, 3]
        assert np.all((stack[:, 0] >= ox - 1e-12) & (stack[:, 0] <= ox + ex + 1e-12))
        assert np.all((stack[:, 1] >= oy - 1e-12) & (stack[:, 1] <= oy + ey + 1e-12))
        on_table = vertices[:, 2] == 0.0  # the flat side; the shaped side is at least a piece's thickness up
        shaped = stack[~on_table]
        np.testing.assert_allclose(-shaped[:, 2], piece.surface.at(shaped[:, 0] - ox, shaped[:, 1] - oy), atol=1e-12)
        np.testing.assert_allclose(-stack[on_table, 2], piece.flat_depth_mm, atol=1e-12)
        # Points of the shaped side between the nodes, milled (machine frame) and placed.
        machine_xy = rng.uniform(0.0, 1.0, size=(500, 2)) * [ex, ey]
        heights = piece.machining_heights().at(machine_xy[:, 0], machine_xy[:, 1])
        milled = np.column_stack([machine_xy, heights, np.ones(500)])
        placed = (piece.to_stack() @ milled.T).T
        np.testing.assert_allclose(-placed[:, 2], piece.surface.at(placed[:, 0] - ox, placed[:, 1] - oy), atol=1e-12)


def test_piece_origin_must_be_two_finite_numbers():
    surface = Heightfield(np.full((3, 3), 1.0), (1.0, 1.0))
    assert Piece("p", 0, "m", "bottom", 2.0, surface).origin_mm == (0.0, 0.0)
    assert Piece("p", 0, "m", "bottom", 2.0, surface, [1, 2.5]).origin_mm == (1.0, 2.5)
    for origin in ((np.nan, 0.0), (1.0,), "12", (1.0, "2"), None):
        with pytest.raises(ValueError, match="piece p: origin_mm must be two finite numbers"):
            Piece("p", 0, "m", "bottom", 2.0, surface, origin)


def test_tiled_pieces_file_round_trip(tiled, tmp_path):
    _, pieces = tiled
    path = tmp_path / "tiled.npz"
    split.save_pieces(path, pieces, {})
    loaded, _ = split.load_pieces(path)
    assert [(p.name, p.origin_mm, p.flat_depth_mm) for p in loaded] == [
        (p.name, p.origin_mm, p.flat_depth_mm) for p in pieces
    ]
    assert all(np.array_equal(a.surface.nodes, b.surface.nodes) for a, b in zip(loaded, pieces))
    assert any(p.origin_mm != (0.0, 0.0) for p in loaded)


def test_too_large_shift_names_the_boundary():
    with pytest.raises(ValueError, match=r"boundary 1 .*column \(y=\d+, x=\d+\).*max_shift_mm = 0.05"):
        boundaries.make_feasible(stepped_volume(), BALL, 0.05, TOLERANCE, MIN_LAYER)


def test_too_thin_layer_is_refused():
    """A layer at the minimal thickness under a 2 mm step of its top: the smoothed step dips into it."""
    step = np.where(np.arange(NX)[None, :] < NX // 2, 3.0, 5.0) + np.zeros((NY, 1))
    volume = layered([step, np.full((NY, NX), 6.5)])
    with pytest.raises(ValueError, match=r"layer 1: at column .*less than min_layer_mm = 1.5 mm; it was 1.5000 mm"):
        boundaries.make_feasible(volume, BALL, MAX_SHIFT, TOLERANCE, 1.5)
    boundaries.make_feasible(volume, BALL, MAX_SHIFT, TOLERANCE, 1.0)


SQUARE_REFUSED = (r"layer 1: both its sides are shaped, and no plane cuts it into two pieces of at least "
                  r"min_piece_mm = 1.0 mm even square by square: its square at column \(y=(\d+), x=(\d+)\) has "
                  r"(-?\d+\.\d+) mm .* \(thinnest at a node: (-?\d+\.\d+) mm\), two pieces need 2.0 mm")


def refused_square(surfaces, min_piece_mm):
    """(y, x) of the square named by the refusal, checked against the square's own nodes."""
    with pytest.raises(ValueError, match=SQUARE_REFUSED) as refusal:
        split.split_layers(volume_of(surfaces), surfaces, min_piece_mm)
    y, x, gap, thinnest = re.search(SQUARE_REFUSED, str(refusal.value)).groups()
    y, x = int(y), int(x)
    top, bottom = surfaces[1].nodes[y : y + 2, x : x + 2], surfaces[2].nodes[y : y + 2, x : x + 2]
    assert float(gap) == pytest.approx(bottom.min() - top.max(), abs=1e-4) and float(gap) < 2 * min_piece_mm
    assert float(thinnest) == pytest.approx((bottom - top).min(), abs=1e-4)
    return y, x


def test_square_too_thin_for_two_pieces_is_refused():
    """A layer shaped on both sides, 3 mm thick but for one node of 1.5 mm: a square of that node is named."""
    j, i = np.mgrid[0 : NY + 1, 0 : NX + 1]
    top = 1.5 + 0.3 * np.sin(0.9 * i) * np.cos(0.7 * j)
    bottom = top + 3.0
    bottom[4, 5] = top[4, 5] + 1.5
    assert refused_square(boundary_surfaces(top, bottom), MIN_PIECE) in [(3, 4), (3, 5), (4, 4), (4, 5)]


def test_layer_whose_sides_slope_together_is_refused():
    """2.5 mm thick everywhere, but its sides slope together: some square has under 2 mm between them."""
    volume = stepped_volume()
    thin = volume.boundaries.copy()
    thin[..., 2] = thin[..., 1] + 2.5
    surfaces, _, _ = boundaries.make_feasible(
        LayeredVolume(NAMES, volume.materials, thin, VOXEL), BALL, MAX_SHIFT, TOLERANCE, MIN_LAYER
    )
    assert (surfaces[2].nodes - surfaces[1].nodes).min() >= 2 * MIN_PIECE
    refused_square(surfaces, MIN_PIECE)
    # A one-piece layer thinner than a piece may be: the top layer, at least 2 mm thick, against 3 mm.
    thinnest = surfaces[1].nodes.min()
    with pytest.raises(ValueError, match=rf"layer 0: piece layer0 needs min_piece_mm = 3.0 mm.*{thinnest:.4f} mm"):
        split.split_layers(volume_of(surfaces), surfaces, 3.0)


def test_partly_absent_or_mixed_layer_is_refused():
    volume = layered([np.full((NY, NX), 3.0), np.full((NY, NX), 8.0)])
    surfaces, _, _ = boundaries.make_feasible(volume, BALL, MAX_SHIFT, TOLERANCE, MIN_LAYER)
    materials = volume.materials.copy()
    materials[2, 3, 1] = -1
    with pytest.raises(ValueError, match="layer 1 is absent in 1 of 120 columns"):
        split.split_layers(LayeredVolume(NAMES, materials, volume.boundaries, VOXEL), surfaces, MIN_PIECE)
    materials[2, 3, 1] = 0
    with pytest.raises(ValueError, match="layer 1 holds the materials"):
        split.split_layers(LayeredVolume(NAMES, materials, volume.boundaries, VOXEL), surfaces, MIN_PIECE)
    # A layer absent everywhere is skipped.
    materials[..., 1] = -1
    pieces = split.split_layers(LayeredVolume(NAMES, materials, volume.boundaries, VOXEL), surfaces, MIN_PIECE)
    assert [p.name for p in pieces] == ["layer0", "layer2"]


def test_bad_pieces_file(tmp_path):
    missing = tmp_path / "missing.npz"
    with pytest.raises(InputError, match="missing.npz"):
        split.load_pieces(missing)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(InputError, match="garbage.npz: not a pieces file"):
        split.load_pieces(garbage)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, header=np.array('{"pieces": [{"name": "a"}], "report": {}}'), surface_0=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"wrong.npz: pieces\[0\]: missing key\(s\) \['layer', .*'origin_mm'\]"):
        split.load_pieces(wrong)
    entry = ('{"name": "a", "layer": 0, "material": "m", "flat": "sideways", "flat_depth_mm": 1.0, '
             '"pitch_mm": [1, 1], "origin_mm": [0, 0]}')
    without_origin = tmp_path / "without-origin.npz"
    header = '{"pieces": [%s], "report": {}}' % entry.replace("sideways", "top").replace(', "origin_mm": [0, 0]', "")
    np.savez(without_origin, header=np.array(header), surface_0=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"without-origin.npz: pieces\[0\]: missing key\(s\) \['origin_mm'\]"):
        split.load_pieces(without_origin)
    bad_origin = tmp_path / "bad-origin.npz"
    np.savez(bad_origin, header=np.array(header.replace("}]", ', "origin_mm": [0]}]')), surface_0=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"bad-origin.npz: pieces\[0\]: .*origin_mm must be two finite numbers"):
        split.load_pieces(bad_origin)
    sideways = tmp_path / "sideways.npz"
    np.savez(sideways, header=np.array('{"pieces": [%s], "report": {}}' % entry), surface_0=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"sideways.npz: pieces\[0\]: .*flat must be"):
        split.load_pieces(sideways)
    short = tmp_path / "short.npz"
    np.savez(short, header=np.array('{"pieces": [%s], "report": {}}' % entry.replace("sideways", "top")))
    with pytest.raises(InputError, match="short.npz: arrays"):
        split.load_pieces(short)


def test_split_plot_of_tiled_pieces(tiled, tmp_path):
    surfaces, pieces = tiled
    volume = volume_of(surfaces)
    path = tmp_path / "pieces.png"
    render.plot_split(volume, volume, pieces, path)
    image = np.asarray(Image.open(path).convert("RGB"))
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 100  # maps drawn, not an empty figure
