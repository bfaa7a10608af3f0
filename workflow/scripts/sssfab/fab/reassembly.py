"""Re-assembly of a mill job from its archive alone: do the pieces give the block back?

:func:`reassemble` re-builds the block from the archive alone: each piece's
STL placed by its transform must start at its recorded origin and the pieces
must tile the block (volumes add up to the block's, no two pieces overlap,
the union covers the block and its bounds are the block's), and a point
inside each piece must hold the piece's material in the archive's layered
volume. The check is as exact as the STL's coordinates:
ASCII STL as trimesh writes it keeps them in double precision; binary STL
rounds them to single precision (about 1e-7 relative), and then ``rel_tol``
must be raised to match.
"""

from __future__ import annotations

import io as bytes_io
import itertools
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import manifold3d
import numpy as np
import trimesh

from ..io import InputError
from ..volume import LayeredVolume
from .archive import _open_archive, _read_member, verify_package

LOG = logging.getLogger(__name__)

SAMPLE_COLUMNS = 32
"""At most this many volume columns per axis are probed for a point inside a piece."""
SAMPLE_OFFSET = (0.6180, 0.5772)
"""Where in a column (fractions of the voxel) the probe passes: off the mesh's grid lines and diagonals."""


@dataclass
class PieceCheck:
    """One piece as re-assembled: its STL's volume (mm^3), the recorded one, and the material at a point inside."""

    name: str
    material: str
    volume_mm3: float
    recorded_volume_mm3: float
    sample_point: list[float] | None
    material_at_sample: str | None


@dataclass
class ReassemblyReport:
    """The pieces of a mill job placed in the stack frame and compared with the block (mm, mm^3).

    overlap_mm3: the pieces' volumes less their union's, their total overlap
    (no pair shares more); overlapping_pairs_mm3: "a & b" -> the volume two
    pieces share, for the pairs that overlap (measured only when the total
    overlap is over tolerance); uncovered_volume_mm3: the block less the union.
    """

    package: str
    rel_tol: float
    block_mm: list[float]
    block_volume_mm3: float
    pieces_volume_mm3: float
    union_volume_mm3: float
    overlap_mm3: float
    overlapping_pairs_mm3: dict[str, float]
    uncovered_volume_mm3: float
    union_bounds: list[float]
    pieces: list[PieceCheck]
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict:
        return {"ok": self.ok, **asdict(self)}


def _piece_solid(data: bytes, file_type: str, transform: np.ndarray, where: str) -> manifold3d.Manifold:
    try:
        mesh = trimesh.load_mesh(bytes_io.BytesIO(data), file_type=file_type)
    except Exception as error:  # trimesh raises many kinds on a broken file
        raise InputError(f"{where}: not a readable {file_type} mesh ({error})") from error
    vertices = mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    solid = manifold3d.Manifold(manifold3d.Mesh64(np.ascontiguousarray(vertices, dtype=np.float64),
                                                  np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        raise InputError(f"{where}: not a closed, oriented mesh ({solid.status()})")
    return solid


def _sampled(low_mm: float, high_mm: float, voxel_mm: float, offset: float, count: int) -> np.ndarray:
    """At most SAMPLE_COLUMNS indices of the columns in [0, count) whose probe line lies in [low, high] (mm)."""
    first = max(0, int(np.ceil(low_mm / voxel_mm - offset)))
    last = min(count - 1, int(np.floor(high_mm / voxel_mm - offset)))
    if last < first:
        return np.zeros(0, int)
    return np.unique(np.linspace(first, last, min(last - first + 1, SAMPLE_COLUMNS)).round().astype(int))


def _inside_point(solid: manifold3d.Manifold, volume: LayeredVolume, thickness: float):
    """(point, (row, column)) in the middle of the solid's thickest vertical run, or None.

    Probed in at most SAMPLE_COLUMNS x SAMPLE_COLUMNS volume columns within the solid's footprint.
    """
    ny, nx, _ = volume.materials.shape
    vx, vy, _ = volume.voxel_mm
    x_min, y_min, _, x_max, y_max, _ = solid.bounding_box()
    rows = _sampled(y_min, y_max, vy, SAMPLE_OFFSET[1], ny)
    columns = _sampled(x_min, x_max, vx, SAMPLE_OFFSET[0], nx)
    best, best_run = None, 0.0
    for j, i in itertools.product(rows, columns):
        x, y = (i + SAMPLE_OFFSET[0]) * vx, (j + SAMPLE_OFFSET[1]) * vy
        hits = solid.ray_cast((x, y, thickness), (x, y, -2.0 * thickness))
        if len(hits) >= 2 and hits[0].position[2] - hits[1].position[2] > best_run:
            best_run = hits[0].position[2] - hits[1].position[2]
            best = ([x, y, 0.5 * (hits[0].position[2] + hits[1].position[2])], (int(j), int(i)))
    return best


def _boxes_meet(a: manifold3d.Manifold, b: manifold3d.Manifold) -> bool:
    """Whether the bounding boxes share interior (else the solids' intersection is empty)."""
    box_a, box_b = np.reshape(a.bounding_box(), (2, 3)), np.reshape(b.bounding_box(), (2, 3))
    return bool(np.all(np.maximum(box_a[0], box_b[0]) < np.minimum(box_a[1], box_b[1])))


def _material_at(volume: LayeredVolume, column, depth: float) -> str | None:
    j, i = column
    layer = int(np.clip(np.searchsorted(volume.boundaries[j, i], depth, side="right") - 1,
                        0, volume.materials.shape[2] - 1))
    index = int(volume.materials[j, i, layer])
    return volume.material_names[index] if index >= 0 else None


def reassemble(package_path, rel_tol: float = 1e-9) -> ReassemblyReport:
    """Re-assemble a mill job's pieces from its archive alone and compare them with the block.

    Volumes are compared within ``rel_tol`` x the block's volume, bounds
    within ``rel_tol`` x its largest size. Failures are listed in the
    report (``ok`` is False); a damaged archive raises :class:`InputError`.
    """
    manifest = verify_package(package_path)
    if manifest["kind"] != "mill":
        raise ValueError(f"{package_path}: a {manifest['kind']} job has no pieces to re-assemble")
    size = np.array(manifest["block"]["size_mm"], float)
    block_volume = float(np.prod(size))
    volume_tol, length_tol = rel_tol * block_volume, rel_tol * float(size.max())
    failures, checks, solids = [], [], {}
    with _open_archive(package_path) as archive:
        where = f"{package_path}: member {manifest['volume']}"
        try:
            volume = LayeredVolume.load(bytes_io.BytesIO(_read_member(archive, manifest["volume"], package_path)))
        except InputError as error:
            raise InputError(f"{where}: {error}") from error
        ny, nx, _ = volume.materials.shape
        extent = np.array([nx * volume.voxel_mm[0], ny * volume.voxel_mm[1], volume.boundaries[..., -1].max()])
        if not np.allclose(extent, size, rtol=rel_tol, atol=0):
            failures.append(f"the layered volume spans {extent.tolist()} mm, the block {size.tolist()} mm")
        for piece in manifest["pieces"]:
            stl = piece["files"]["stl"]
            LOG.info("placing piece %s (%s)", piece["name"], stl)
            solid = _piece_solid(_read_member(archive, stl, package_path), Path(stl).suffix.lstrip("."),
                                 np.array(piece["to_stack"], float), f"{package_path}: member {stl}")
            solids[piece["name"]] = solid
            corner = list(solid.bounding_box()[:2])
            if not np.allclose(corner, piece["origin_mm"], rtol=0, atol=length_tol):
                failures.append(f"piece {piece['name']}: its STL placed by to_stack starts at {corner} mm, "
                                f"the manifest's origin_mm is {piece['origin_mm']} mm")
            sample = _inside_point(solid, volume, float(size[2]))
            found = _material_at(volume, sample[1], -sample[0][2]) if sample else None
            checks.append(PieceCheck(piece["name"], piece["material"], solid.volume(), piece["volume_mm3"],
                                     sample[0] if sample else None, found))
            if abs(solid.volume() - piece["volume_mm3"]) > rel_tol * piece["volume_mm3"]:
                failures.append(f"piece {piece['name']}: its STL holds {solid.volume():.9g} mm^3, the manifest "
                                f"records {piece['volume_mm3']:.9g} mm^3")
            if found != piece["material"]:
                failures.append(f"piece {piece['name']}: the volume holds {found!r} at {checks[-1].sample_point}, "
                                f"the piece is {piece['material']!r}")
    pieces_volume = float(sum(check.volume_mm3 for check in checks))
    if abs(pieces_volume - block_volume) > volume_tol:
        failures.append(f"the pieces hold {pieces_volume:.9g} mm^3, the block {block_volume:.9g} mm^3")
    LOG.info("union of %d pieces", len(solids))
    union = manifold3d.Manifold.batch_boolean(list(solids.values()), manifold3d.OpType.Add)
    # The volumes' sum less the union's is the pieces' total overlap, at least any one pair's:
    # when it is within tolerance no pair overlaps, else each pair is measured to name the culprits.
    overlap = pieces_volume - union.volume()
    overlapping = {}
    if overlap > volume_tol:
        for (a, solid_a), (b, solid_b) in itertools.combinations(solids.items(), 2):
            pair = (solid_a ^ solid_b).volume() if _boxes_meet(solid_a, solid_b) else 0.0
            if pair > volume_tol:
                overlapping[f"{a} & {b}"] = pair
                failures.append(f"pieces {a} and {b} overlap by {pair:.6g} mm^3")
    block = manifold3d.Manifold.cube(tuple(size)).translate((0.0, 0.0, -float(size[2])))
    uncovered = (block - union).volume()
    if uncovered > volume_tol:
        failures.append(f"the pieces leave {uncovered:.6g} mm^3 of the block uncovered")
    bounds = list(union.bounding_box())
    block_bounds = [0.0, 0.0, -float(size[2]), float(size[0]), float(size[1]), 0.0]
    if not np.allclose(bounds, block_bounds, rtol=0, atol=length_tol):
        failures.append(f"the pieces' bounds {bounds} differ from the block's {block_bounds}")
    return ReassemblyReport(str(package_path), rel_tol, size.tolist(), block_volume, pieces_volume,
                            union.volume(), overlap, overlapping, uncovered, bounds, checks, failures)
