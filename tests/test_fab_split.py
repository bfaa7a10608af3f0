"""Tool-feasible layer boundaries (sssfab.fab.boundaries) and the split of layers into pieces (sssfab.fab.split)."""

import numpy as np
import pytest
import scipy.ndimage

from sssfab.fab import boundaries, split
from sssfab.fab.heightfield import Heightfield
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
    *_, pieces = made
    allowance = 1.0
    for piece in pieces:
        x, y, z = split.stock_size_mm(piece, allowance)
        assert (x, y) == (NX * VOXEL[0], NY * VOXEL[1])
        depth_range = piece.thickness().nodes.max()
        assert z == pytest.approx(depth_range + allowance, abs=1e-12)
    split.check_envelope(pieces, allowance, (660.0, 460.0, 610.0))
    with pytest.raises(ValueError, match="piece layer2"):
        split.check_envelope(pieces[3:], allowance, (660.0, 460.0, 5.0))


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


def test_middle_layer_too_thin_for_two_pieces():
    volume = stepped_volume()
    thin = volume.boundaries.copy()
    thin[..., 2] = thin[..., 1] + 2.5
    surfaces, as_made, _ = boundaries.make_feasible(
        LayeredVolume(NAMES, volume.materials, thin, VOXEL), BALL, MAX_SHIFT, TOLERANCE, MIN_LAYER
    )
    with pytest.raises(ValueError, match=r"layer 1: both its sides are shaped.*need 2.0 mm.*it has"):
        split.split_layers(as_made, surfaces, MIN_PIECE)
    # A one-piece layer thinner than a piece may be: the top layer, at least 2 mm thick, against 3 mm.
    thinnest = surfaces[1].nodes.min()
    with pytest.raises(ValueError, match=rf"layer 0: piece layer0 needs min_piece_mm = 3.0 mm.*{thinnest:.4f} mm"):
        split.split_layers(as_made, surfaces, 3.0)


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
    with pytest.raises(InputError, match=r"wrong.npz: pieces\[0\] must be an object with the keys"):
        split.load_pieces(wrong)
    entry = '{"name": "a", "layer": 0, "material": "m", "flat": "sideways", "flat_depth_mm": 1.0, "pitch_mm": [1, 1]}'
    sideways = tmp_path / "sideways.npz"
    np.savez(sideways, header=np.array('{"pieces": [%s], "report": {}}' % entry), surface_0=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"sideways.npz: pieces\[0\]: .*flat must be"):
        split.load_pieces(sideways)
    short = tmp_path / "short.npz"
    np.savez(short, header=np.array('{"pieces": [%s], "report": {}}' % entry.replace("sideways", "top")))
    with pytest.raises(InputError, match="short.npz: arrays"):
        split.load_pieces(short)
