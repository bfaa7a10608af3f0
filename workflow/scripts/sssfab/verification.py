"""An independent Monte Carlo check of the volume as it will be made (paper Sec. 6's question: will it look right?).

The diffusion engine predicts the made volume's windows; here photon transport
(:func:`sssfab.montecarlo.simulate_pixel_light`, MCX) simulates the same volume for a light at each of
the evaluation's points, and the two are compared with each other and with the target.

The simulated block. The made volume (:class:`sssfab.volume.LayeredVolume`, columns
``voxel_mm[0]`` x ``voxel_mm[1]`` wide, layer boundaries in mm) is cut into cubic voxels of edge
``voxel_mm`` (default the volume's z step, so that boundaries on its z grid lie on voxel faces; a
boundary off the voxel faces goes to the nearest, and the largest such move is reported), each
voxel taking the material at its centre. Each basis material keeps its calibrated sigma_a,
sigma_s' (isotropic scattering) and index eta. The boundaries are those of the engine
(:class:`sssfab.diffusion.reference.Boundaries`): air above, Fresnel reflecting; black sides and
bottom. So that a large volume stays a few minutes of simulation, the block is the part of the
volume within ``extent_mm`` of the lit pixel sideways and ``depth_mm`` below the top; where it
is cut short of the volume's own faces, the cut faces are black too, and the power that leaves
through them (``cut_share``) bounds what the cut can take from the image (light that would have
come back up from beyond it).

Where the surface lies in the volume: a heterogeneous target's pixels are the volume's columns; a
homogeneous target's patch (:func:`sssfab.evaluation.patch_windows`) is centred on the volume's
top (``origin_mm`` of the evaluation's points file).

What is compared, per point and channel, over the window pixels on the surface and within the
block, the Monte Carlo window M, the diffusion prediction D and the target T (mm^-2; M seen
through the film as D is, T(x_i) T(x_o) M, the film being thin):

* ``to_prediction`` = sum (M - D)^2 / sum D^2, and ``to_target`` = sum (M - T)^2 / sum T^2 (the
  form of Eq. 5), beside ``prediction_to_target`` = sum (D - T)^2 / sum T^2;
* ``noise`` = sum s^2 / sum M^2, s the Monte Carlo standard error: what its own noise adds to
  ``to_prediction`` on average;
* the window totals sum(.) A (A the pixel area): the fraction of the light that leaves there.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from . import config, montecarlo
from .mapping import materials_of
from .volume import LayeredVolume

LOG = logging.getLogger(__name__)
SECTION = "verify"


@dataclass(frozen=True)
class VerifySettings:
    """The config's ``verify`` section (module docstring; schema for each key)."""

    enabled: bool
    photons: int
    extent_mm: float
    depth_mm: float
    voxel_mm: float | None

    @classmethod
    def from_config(cls, section: dict) -> "VerifySettings":
        return cls(**config.with_defaults(SECTION, section))


@dataclass(frozen=True)
class Block:
    """The simulated part of a volume: voxel labels [nx, ny, nz] (material index + 1), the voxel edge (mm), its
    corner (x, y) in the volume (mm), which of its faces (montecarlo.FACES order) are cuts inside the volume, and
    the largest distance (mm) a boundary within it moved to a voxel face."""

    labels: np.ndarray
    voxel_mm: float
    corner_mm: tuple[float, float]
    cut: tuple[bool, ...]
    boundary_shift_mm: float


def block_of(volume: LayeredVolume, centre_mm: tuple[float, float], settings: VerifySettings) -> Block:
    """The block around ``centre_mm`` (x, y, mm from the volume's corner) of ``volume`` (module docstring)."""
    voxel = settings.voxel_mm or volume.voxel_mm[2]
    ny, nx = volume.materials.shape[:2]
    width = (nx * volume.voxel_mm[0], ny * volume.voxel_mm[1])
    low, high, cut = [], [], [False] * 6
    for axis in range(2):
        start = max(0.0, np.floor((centre_mm[axis] - settings.extent_mm) / voxel + 1e-9) * voxel)
        stop = min(width[axis], np.ceil((centre_mm[axis] + settings.extent_mm) / voxel - 1e-9) * voxel)
        cut[axis], cut[axis + 3] = start > 1e-9, stop < width[axis] - 1e-9
        low.append(start)
        high.append(stop)
    thickness = float(volume.boundaries[..., -1].max())
    depth = min(thickness, settings.depth_mm)
    cut[5] = depth < thickness - 1e-9
    counts = [max(2, int(round((high[a] - low[a]) / voxel))) for a in range(2)] + [max(2, int(round(depth / voxel)))]
    if np.prod(counts) > montecarlo.MAX_VOXELS:
        raise ValueError(f"verify: a block of {counts[0]} x {counts[1]} x {counts[2]} voxels of {voxel} mm is more than "
                         f"{montecarlo.MAX_VOXELS:.3g}; lower verify.extent_mm or verify.depth_mm, or raise voxel_mm")
    centres = [low[a] + (np.arange(counts[a]) + 0.5) * voxel for a in range(2)]
    column_x = np.minimum((centres[0] / volume.voxel_mm[0]).astype(int), nx - 1)
    column_y = np.minimum((centres[1] / volume.voxel_mm[1]).astype(int), ny - 1)
    z = (np.arange(counts[2]) + 0.5) * voxel
    boundaries = volume.boundaries[column_y][:, column_x]  # [ny_b, nx_b, N_l + 1]
    materials = volume.materials[column_y][:, column_x]
    layer = np.sum(z[None, None, :, None] >= boundaries[:, :, None, 1:-1], axis=-1)  # [ny_b, nx_b, nz]
    labels = np.take_along_axis(materials, layer, axis=-1) + 1
    if labels.min() < 1:
        raise ValueError("verify: the volume has an absent layer between two present ones")
    inner = boundaries[..., 1:-1]
    inner = inner[inner < depth]
    shift = float(np.max(np.abs(inner - np.round(inner / voxel) * voxel))) if inner.size else 0.0
    return Block(np.ascontiguousarray(labels.transpose(1, 0, 2), dtype=np.uint8), voxel, (low[0], low[1]),
                 tuple(cut), shift)


def relative(a: np.ndarray, b: np.ndarray, compared: np.ndarray) -> tuple[float, list[float]]:
    """sum (a - b)^2 / sum b^2 of windows [2W+1, 2W+1, 3] over the ``compared`` pixels [2W+1, 2W+1], over all
    channels and per channel."""
    squared, reference = ((a - b) ** 2)[compared], (b**2)[compared]
    return float(squared.sum() / reference.sum()), (squared.sum(axis=0) / reference.sum(axis=0)).tolist()


@dataclass(frozen=True)
class PointCheck:
    """One point's windows [2W+1, 2W+1, 3] (mm^-2: Monte Carlo, its standard error, prediction, target), the
    compared pixels [2W+1, 2W+1] and its metrics (module docstring)."""

    point: tuple[int, int]
    monte_carlo: np.ndarray
    stderr: np.ndarray
    predicted: np.ndarray
    target: np.ndarray
    compared: np.ndarray
    metrics: dict


def lit_corner(windows: dict, k: int) -> tuple[float, float]:
    """The corner (x, y; mm on the volume's top) of the lit pixel of point ``k`` of an evaluation's points file."""
    y, x = windows["points"][k]
    pitch = float(windows["pitch_mm"])
    return float(windows["origin_mm"][0] + x * pitch), float(windows["origin_mm"][1] + y * pitch)


def on_volume(volume: LayeredVolume, corner: tuple[float, float], pitch_mm: float) -> bool:
    """Whether a pixel of ``pitch_mm`` with this corner (x, y, mm) lies on the volume's top."""
    ny, nx = volume.materials.shape[:2]
    width = (nx * volume.voxel_mm[0], ny * volume.voxel_mm[1])
    return all(-1e-9 <= corner[a] and corner[a] + pitch_mm <= width[a] + 1e-9 for a in range(2))


def check_point(volume: LayeredVolume, materials, windows: dict, k: int, settings: VerifySettings,
                seed: int) -> PointCheck:
    """The Monte Carlo check of point ``k`` of an evaluation's points file (``windows``: its arrays), whose lit
    pixel lies on the volume's top."""
    point = tuple(int(v) for v in windows["points"][k])
    pitch, side = float(windows["pitch_mm"]), windows["target"].shape[1]
    half = (side - 1) // 2
    lit = lit_corner(windows, k)
    block = block_of(volume, (lit[0] + 0.5 * pitch, lit[1] + 0.5 * pitch), settings)
    offsets = (np.arange(-half, half + 2) * pitch)
    edges_x, edges_y = lit[0] - block.corner_mm[0] + offsets, lit[1] - block.corner_mm[1] + offsets
    extent = np.array(block.labels.shape[:2]) * block.voxel_mm
    inside = ((edges_y[:-1, None] >= -1e-9) & (edges_y[1:, None] <= extent[1] + 1e-9)
              & (edges_x[None, :-1] >= -1e-9) & (edges_x[None, 1:] <= extent[0] + 1e-9))
    compared = windows["on_surface"][k] & inside
    materials = materials_of(volume, materials)
    pixel = (lit[0] - block.corner_mm[0], lit[1] - block.corner_mm[1],
             lit[0] - block.corner_mm[0] + pitch, lit[1] - block.corner_mm[1] + pitch)
    seed_k = int(np.random.SeedSequence([seed, k]).generate_state(1)[0] >> 1)
    result = montecarlo.simulate_pixel_light(
        block.labels, np.array([m.sigma_a for m in materials]), np.array([m.sigma_s_prime for m in materials]),
        materials[0].eta, block.voxel_mm, pixel, edges_x, edges_y, settings.photons, seed_k)
    film = windows["film"][k]
    mc, stderr = result["image"] * film, result["image_stderr"] * film
    predicted, target = windows["predicted"][k], windows["target"][k]
    area = pitch**2
    to_prediction, to_prediction_c = relative(mc, predicted, compared)
    to_target, to_target_c = relative(mc, target, compared)
    prediction_to_target, prediction_to_target_c = relative(predicted, target, compared)
    cut = np.array(block.cut)
    metrics = {
        "point": list(point),
        "to_prediction": to_prediction, "to_prediction_channels": to_prediction_c,
        "to_target": to_target, "to_target_channels": to_target_c,
        "prediction_to_target": prediction_to_target, "prediction_to_target_channels": prediction_to_target_c,
        "noise": float(np.sum(stderr[compared] ** 2) / np.sum(mc[compared] ** 2)),
        "window_total": {name: (window[compared].sum(axis=0) * area).tolist()
                         for name, window in (("monte_carlo", mc), ("predicted", predicted), ("target", target))},
        "cut_share": result["faces"][cut].sum(axis=0).tolist(),
        "faces": {face: result["faces"][i].tolist() for i, face in enumerate(montecarlo.FACES)},
        "block_voxels": list(block.labels.shape), "voxel_mm": block.voxel_mm,
        "boundary_shift_mm": block.boundary_shift_mm, "cut_faces": [f for f, c in zip(montecarlo.FACES, cut) if c],
        "monte_carlo_s": float(result["runtime_s"].sum()),
    }
    LOG.info("point (y=%d, x=%d): Monte Carlo vs prediction %.3g (noise %.2g), vs target %.3g; prediction vs "
             "target %.3g; %.1f s", *point, to_prediction, metrics["noise"], to_target, prediction_to_target,
             metrics["monte_carlo_s"])
    return PointCheck(point, mc, stderr, predicted, target, compared, metrics)


def verify(volume: LayeredVolume, materials, windows: dict, settings: VerifySettings,
           seed: int) -> tuple[list[PointCheck], list[list[int]]]:
    """The check of every point of an evaluation's points file (module docstring), and the points left out
    because their lit pixel lies off the volume's top (a homogeneous target's patch wider than the volume)."""
    checks, skipped = [], []
    for k, point in enumerate(windows["points"].tolist()):
        if on_volume(volume, lit_corner(windows, k), float(windows["pitch_mm"])):
            checks.append(check_point(volume, materials, windows, k, settings, seed))
        else:
            LOG.warning("point (y=%d, x=%d) is left out: its pixel lies off the volume's top", *point)
            skipped.append(point)
    if not checks:
        raise ValueError("verify: every point of evaluate.points lies off the volume's top; choose points on it")
    return checks, skipped


def summary(checks: list[PointCheck], skipped: list, settings: VerifySettings, device: str) -> dict:
    """The stage's metrics: per point, the worst point, the points left out, the settings and the OpenCL device."""
    worst = {name: max(check.metrics[name] for check in checks)
             for name in ("to_prediction", "to_target", "prediction_to_target", "noise")}
    return {"points": [check.metrics for check in checks], "worst": worst, "skipped_points": skipped,
            "photons": settings.photons, "extent_mm": settings.extent_mm, "depth_mm": settings.depth_mm,
            "device": device}
