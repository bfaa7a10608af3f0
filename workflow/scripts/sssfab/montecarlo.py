"""Monte Carlo reference of the project: photon transport in layered slabs with pmcxcl.

What is simulated. A normally incident pencil beam enters, at the centre of the
top face, a laterally infinite stack of homogeneous layers (top first). Every
layer has its own absorption sigma_a and scattering sigma_s, an isotropic phase
function (g = 0, so sigma_s = sigma_s', the reduced scattering coefficient of
the diffusion models in :mod:`sssfab.optics`) and the same refractive index
eta. Above the stack is air (n = 1): light reaching the top face from inside is
Fresnel reflected (unpolarised Fresnel equations, total internal reflection
beyond the critical angle) or leaves the medium and is scored. Below the last
layer is a black index-matched backing: light leaving the bottom face is
absorbed without any reflection and never returns. Inner interfaces are index
matched (same eta), so they neither reflect nor refract.

A labelled volume (:func:`simulate_pixel_light`, what :mod:`sssfab.verification` checks a made
volume with): any grid of cubic voxels, each labelled with its material, unit power entering one
rectangle of the top face uniformly at normal incidence; air above as here, the other five faces
black; the light leaving the top is tallied on a grid of pixels and the power leaving through
each face is reported.

How. Monte Carlo eXtreme (MCX, through its OpenCL build ``pmcxcl``) on a voxel
grid of cubic voxels of edge ``voxel_mm`` (the layer thicknesses must be whole
numbers of voxels). The lateral faces of the grid are cyclic (a photon leaving
one side re-enters from the opposite side), which makes the stack laterally
infinite: no power is lost sideways and total reflectance and transmittance
are exact for the infinite stack. The price is that exit positions are known
modulo the grid's lateral period ``lateral_mm``: reflectance at a distance r
is mixed with that of the periodic images at distances >= lateral_mm - r, so
choose ``lateral_mm`` several diffusion lengths larger than twice the largest
radius of interest (the defaults do). Every photon leaving the top or the
bottom face is recorded with its exit position and partial path lengths; its
weight is exp(-sum_l sigma_a,l L_l) (MCX attenuates continuously along the
path, and the Fresnel decision at the top face is random, all or nothing, so
each launched photon leaves at most once). Photons whose weight has fallen
below ``WEIGHT_CUTOFF`` (1e-6) are ended (bias below 1e-6 of the entering
power, see there). One MCX run (or a few, for more than
``MAX_PHOTONS_PER_RUN`` photons) per RGB channel.

Conventions (those of the whole package): lengths in mm, coefficients in
mm^-1, z grows downward from the top face, layers top first, RGB last. The
photons start just inside the top face with unit weight, so the specular
Fresnel loss at entry is never part of the result: every reflectance here is
per unit power ENTERING the medium, R(r) in mm^-2 (power leaving the top face
per unit area at distance r from the beam, per unit entering power) and the
totals dimensionless (fraction of entering power). To compare with a measured
incident power P, use P (1 - ((eta - 1)/(eta + 1))^2).

Statistics. Launched photons are independent and each contributes at most one
exit, so the standard error of every tally is the sample standard deviation of
the per-photon contribution (zero for photons that do not score) over
sqrt(n_photons); ``return_details=True`` reports it.

Determinism. The MCX seed of each channel (and run) is derived from ``seed``,
the channel and the run index, and the recorded photons are put in a canonical
order before tallying, so the same inputs on the same OpenCL device give the
same numbers bit for bit. MCX treats seeds <= 0 as "seed from the clock"; this
module never passes one. Another device or a different OpenCL thread count
gives a different (statistically equivalent) sample.

OpenCL: pmcxcl is loaded through :func:`sssfab.opencl_runtime.load_pmcxcl`, which sets up
its OpenCL drivers first.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import opencl_runtime

CHANNELS = 3
#: At most this many photons go into one MCX run; more are split into runs of this size.
MAX_PHOTONS_PER_RUN = 1_000_000
#: Largest voxel grid (voxels) a simulation may build.
MAX_VOXELS = 300_000_000
#: Voxel edges (mm) tried, largest first, when ``voxel_mm`` is not given.
VOXEL_CANDIDATES_MM = (1.0, 0.5, 0.25, 0.2, 0.1, 0.05, 0.025, 0.02, 0.01)
#: Photons whose weight falls below this are ended: MCX's Russian roulette (survival 1 in 10,
#: weight x 10) starts there, and the MCX time gate ends any photon after a path of
#: ln(1 / WEIGHT_CUTOFF) / min(sigma_a) mm, by which its weight is surely below it. Without them
#: MCX follows each absorbed photon until its float32 weight underflows (~100 / sigma_a mm).
#: The weights recomputed from the recorded path lengths do not include the roulette's factor
#: 10, so what a photon carries out after its weight fell below the cutoff is undercounted:
#: the bias is between -WEIGHT_CUTOFF and 0 per launched photon (1e-6, far below the errors).
WEIGHT_CUTOFF = 1e-6
#: The longest path (mm) a photon is followed when no layer absorbs.
_MAX_PATH_MM = 2e6
_SPEED_OF_LIGHT_MM_S = 299_792_458e3
#: Default block of simulate_spot_image (mm): lateral extent and depth (the paper's 100 x 100 x 64 mm block).
SPOT_BLOCK_LATERAL_MM = 100.0
SPOT_BLOCK_DEPTH_MM = 64.0

# --------------------------------------------------------------------------- inputs


def _stack(sigma_a, sigma_s_prime, thickness):
    """Validated float arrays: sigma_a, sigma_s [n_layers, 3] (mm^-1), thickness [n_layers] (mm)."""
    sigma_a = np.asarray(sigma_a, dtype=float)
    sigma_s = np.asarray(sigma_s_prime, dtype=float)
    if sigma_a.ndim == 1:
        sigma_a = sigma_a[None, :]
    if sigma_s.ndim == 1:
        sigma_s = sigma_s[None, :]
    thickness = np.atleast_1d(np.asarray(thickness, dtype=float))
    n_layers = thickness.shape[0]
    for name, value in (("sigma_a", sigma_a), ("sigma_s_prime", sigma_s)):
        if value.shape != (n_layers, CHANNELS):
            raise ValueError(f"{name}: shape {value.shape}: expected [{n_layers}, 3] (one row per layer "
                             "of thickness, top first; R, G, B) in mm^-1")
        if not np.all(np.isfinite(value)) or np.any(value < 0):
            raise ValueError(f"{name} = {value.tolist()}: expected finite non-negative values (mm^-1)")
    if thickness.ndim != 1 or n_layers == 0 or not np.all(np.isfinite(thickness)) or np.any(thickness <= 0):
        raise ValueError(f"thickness = {thickness.tolist()}: expected a non-empty list of positive thicknesses (mm)")
    if n_layers > 254:
        raise ValueError(f"{n_layers} layers: at most 254")
    return sigma_a, sigma_s, thickness


def _check_eta(eta) -> float:
    eta = float(eta)
    if not (math.isfinite(eta) and eta >= 1.0):
        raise ValueError(f"eta = {eta!r}: expected a refractive index >= 1")
    return eta


def _check_photons(n_photons, seed) -> tuple[int, int]:
    if isinstance(n_photons, float) and n_photons.is_integer():
        n_photons = int(n_photons)
    if not isinstance(n_photons, (int, np.integer)) or n_photons < 2:
        raise ValueError(f"n_photons = {n_photons!r}: expected an integer >= 2")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed = {seed!r}: expected a non-negative integer")
    return int(n_photons), int(seed)


def _voxels_per(length_mm: float, voxel_mm: float) -> int | None:
    count = round(length_mm / voxel_mm)
    if count >= 1 and abs(count * voxel_mm - length_mm) <= 1e-6 * max(1.0, length_mm):
        return count
    return None


def _choose_voxel(thickness, lateral_mm, voxel_mm) -> float:
    candidates = VOXEL_CANDIDATES_MM if voxel_mm is None else (float(voxel_mm),)
    total = float(np.sum(thickness))
    for voxel in candidates:
        if not (math.isfinite(voxel) and voxel > 0):
            raise ValueError(f"voxel_mm = {voxel!r}: expected a positive voxel edge (mm)")
        # MCX treats a grid one voxel deep as 2D, so the stack must be at least 2 voxels deep.
        if all(_voxels_per(t, voxel) for t in thickness) and round(total / voxel) >= 2:
            n_lateral = max(2, round(lateral_mm / voxel))
            voxels = n_lateral**2 * round(total / voxel)
            if voxels > MAX_VOXELS:
                raise ValueError(f"voxel edge {voxel} mm and lateral extent {lateral_mm} mm give {voxels:.3g} voxels "
                                 f"(more than {MAX_VOXELS:.3g}); use a smaller lateral_mm or thicknesses that are "
                                 "multiples of a larger voxel")
            return voxel
    if voxel_mm is not None:
        raise ValueError(f"thickness = {thickness.tolist()} mm: not whole multiples of voxel_mm = {voxel_mm} mm "
                         "(or the stack is less than 2 voxels deep)")
    raise ValueError(f"thickness = {thickness.tolist()} mm: not whole multiples of any voxel edge in "
                     f"{VOXEL_CANDIDATES_MM} mm; pass voxel_mm")


# --------------------------------------------------------------------------- the simulation


def _mcx_seed(seed: int, channel: int, run: int) -> int:
    """A positive 31-bit MCX seed derived from (seed, channel, run); MCX takes <= 0 as 'use the clock'."""
    state = np.random.SeedSequence([seed, channel, run]).generate_state(1, dtype=np.uint32)[0]
    return int(state % np.uint32(2**31 - 2)) + 1


def _time_gate(sigma_a, eta: float) -> float:
    """MCX's time gate (s): the time light takes along a path by which every weight is below WEIGHT_CUTOFF in
    the least absorbing material, at most _MAX_PATH_MM (see WEIGHT_CUTOFF)."""
    min_sigma_a = float(np.min(sigma_a))
    max_path_mm = min(_MAX_PATH_MM, math.log(1.0 / WEIGHT_CUTOFF) / min_sigma_a) if min_sigma_a > 0 else _MAX_PATH_MM
    return max_path_mm * eta / _SPEED_OF_LIGHT_MM_S


def _mcx_config(sigma_a, sigma_s, thickness, eta, voxel_mm, lateral_mm, n_photons, mcx_seed, energy_check) -> dict:
    """The MCX configuration of one channel: layers sigma_a, sigma_s [n_layers] (mm^-1), thickness (mm).

    Grid [n_lateral, n_lateral, n_z] of cubic voxels (edge voxel_mm) labelled 1..n_layers by depth;
    label 0 (outside) is air, n = 1. Pencil beam at the centre of the top face (z = 0) pointing
    down (+z); faces -x, -y, +x, +y cyclic, -z (top) Fresnel against air, +z (bottom) absorbing
    (the black index-matched backing); the top and bottom faces record the photons that leave.
    Photons end by roulette below WEIGHT_CUTOFF or at the time gate (see WEIGHT_CUTOFF).
    """
    n_lateral = max(2, round(lateral_mm / voxel_mm))
    layer_voxels = [_voxels_per(t, voxel_mm) for t in thickness]
    labels = np.repeat(np.arange(1, len(thickness) + 1, dtype=np.uint8), layer_voxels)
    vol = np.ascontiguousarray(np.broadcast_to(labels, (n_lateral, n_lateral, labels.size)))
    prop = np.zeros((len(thickness) + 1, 4), dtype=np.float32)
    prop[0] = (0.0, 0.0, 1.0, 1.0)
    prop[1:, 0] = sigma_a
    prop[1:, 1] = sigma_s
    prop[1:, 2] = 0.0  # isotropic phase function
    prop[1:, 3] = eta
    time_gate = _time_gate(sigma_a, eta)
    return {
        "nphoton": int(n_photons),
        "vol": vol,
        "prop": prop,
        "unitinmm": float(voxel_mm),
        "srctype": "pencil",
        "srcpos": [n_lateral / 2.0, n_lateral / 2.0, 0.0],
        "srcdir": [0.0, 0.0, 1.0],
        "issrcfrom0": 1,
        "isspecular": 0,
        "isreflect": 1,
        # -x -y -z +x +y +z: cyclic, cyclic, Fresnel (air), cyclic, cyclic, absorbing; then detector faces.
        "bc": "ccrcca001001",
        "issavedet": 1,
        "issaveexit": 1,
        "savedetflag": "px",
        "maxdetphoton": int(n_photons),
        "issave2pt": int(bool(energy_check)),
        "outputtype": "energy",
        "tstart": 0.0,
        "tend": time_gate,
        "tstep": time_gate,
        "minenergy": WEIGHT_CUTOFF,
        "seed": int(mcx_seed),
        "autopilot": 1,
        "gpuid": 1,
    }


@dataclass
class _Totals:
    """Per-channel sums over launched photons: top and bottom exits, absorbed energy."""

    n_photons: int = 0
    top_w: float = 0.0
    top_w2: float = 0.0
    bottom_w: float = 0.0
    bottom_w2: float = 0.0
    absorbed: float = 0.0
    runtime_s: float = 0.0


def _run_mcx(cfg: dict, n_paths: int) -> tuple[np.ndarray, float, dict]:
    """One MCX run: its detected photons [n_paths partial paths + 3 exit position + 3 exit direction, n] in a
    canonical order (the same sums whatever the thread timing), the run's time (s) and MCX's whole result."""
    pmcxcl = opencl_runtime.load_pmcxcl()
    start = time.perf_counter()
    with opencl_runtime.captured_output() as log:
        try:
            result = pmcxcl.run(cfg)
        except Exception as error:  # pmcxcl raises plain exceptions with MCX's message
            failure = error
        else:
            failure = None
    runtime = time.perf_counter() - start
    if failure is not None:
        raise RuntimeError(f"sssfab.montecarlo: MCX failed ({failure}). Output:\n{log.text[-3000:]}") from failure
    detp = np.asarray(result.get("detp", np.zeros((n_paths + 6, 0))), dtype=np.float32)
    if detp.ndim != 2 or detp.shape[0] != n_paths + 6:
        raise RuntimeError(f"sssfab.montecarlo: MCX detected-photon data of shape {detp.shape}: expected "
                           f"[{n_paths} partial paths + 3 exit position + 3 exit direction, n]")
    return detp[:, np.lexsort(detp)], runtime, result


def _simulate_channel(sigma_a, sigma_s, thickness, eta, voxel_mm, lateral_mm, n_photons, seed, channel,
                      energy_check, tally: Callable[[np.ndarray, np.ndarray, np.ndarray], None]) -> _Totals:
    """Run MCX for one channel; call ``tally(x_mm, y_mm, weight)`` with the photons leaving the top.

    x_mm, y_mm: exit position relative to the beam (mm, within +-lateral_mm/2 by the cyclic wrap);
    weight: power each carries out (fraction of one launched photon). Returns the channel's totals.
    """
    totals = _Totals()
    n_layers = len(thickness)
    mua = np.asarray(sigma_a, dtype=float)
    done, run = 0, 0
    while done < n_photons:
        batch = min(MAX_PHOTONS_PER_RUN, n_photons - done)
        cfg = _mcx_config(sigma_a, sigma_s, thickness, eta, voxel_mm, lateral_mm, batch,
                          _mcx_seed(seed, channel, run), energy_check)
        n_lateral, _, n_z = cfg["vol"].shape
        detp, runtime, result = _run_mcx(cfg, n_layers)
        totals.runtime_s += runtime
        path_mm = detp[:n_layers].astype(float) * voxel_mm
        weight = np.exp(-(mua[:, None] * path_mm).sum(axis=0))
        x, y, z = (detp[n_layers + i].astype(float) for i in range(3))
        top = z < 0.5
        bottom = z > n_z - 0.5
        if not np.all(top | bottom):
            raise RuntimeError(f"sssfab.montecarlo: {int(np.sum(~(top | bottom)))} photons left through a cyclic "
                               "side face; expected exits through the top and bottom faces only")
        w_top, w_bottom = weight[top], weight[bottom]
        tally((x[top] - n_lateral / 2.0) * voxel_mm, (y[top] - n_lateral / 2.0) * voxel_mm, w_top)
        totals.n_photons += batch
        totals.top_w += float(w_top.sum())
        totals.top_w2 += float(np.square(w_top).sum())
        totals.bottom_w += float(w_bottom.sum())
        totals.bottom_w2 += float(np.square(w_bottom).sum())
        if energy_check:
            totals.absorbed += float(np.asarray(result["flux"], dtype=float).sum()) * batch
        done += batch
        run += 1
    return totals


def _mean_and_stderr(sum_w, sum_w2, n):
    """Mean per photon and its standard error from the sums of the contributions and their squares."""
    mean = np.asarray(sum_w, dtype=float) / n
    variance = np.maximum(np.asarray(sum_w2, dtype=float) / n - mean**2, 0.0) * n / (n - 1)
    return mean, np.sqrt(variance / n)


def simulate_layered_reflectance(sigma_a, sigma_s_prime, thickness, r_edges, eta=1.5, n_photons=200_000, seed=0,
                                 voxel_mm=None, lateral_mm=None, *, energy_check=False, return_details=False):
    """Monte Carlo R(r) and total diffuse reflectance of a laterally infinite layered slab on a black backing.

    Parameters
    ----------
    sigma_a, sigma_s_prime : array [n_layers, 3], mm^-1
        Absorption and (reduced = plain, g = 0) scattering coefficient of each layer, top first; a
        [3] array is one layer.
    thickness : array [n_layers], mm
        Layer thicknesses, top first; each a whole number of voxels.
    r_edges : array [n_bins + 1], mm
        Edges of the radial bins, increasing, >= 0.
    eta : float
        Refractive index of every layer (air above, n = 1; index-matched black backing below).
    n_photons : int
        Photons launched per channel.
    seed : int >= 0
        Seed; the same inputs and seed give the same result on the same device.
    voxel_mm : float, optional
        Voxel edge (mm); default: the largest of ``VOXEL_CANDIDATES_MM`` that divides every thickness.
    lateral_mm : float, optional
        Lateral period of the cyclic grid (mm); default max(100, 5 r_edges[-1]), rounded to whole voxels.
    energy_check : bool
        Also tally the energy absorbed in the volume (MCX's deposited-energy field), for the balance
        R + T + A = 1 (``details['absorbed']``, ``details['lost']``); a little slower.
    return_details : bool
        Also return a dict of standard errors and totals (below).

    Returns
    -------
    R : array [n_bins, 3], mm^-2
        Power leaving the top face per unit area, averaged over each annulus, per unit power entering.
    R_total : array [3]
        Fraction of the entering power leaving through the top face (all radii).
    details : dict, only with ``return_details``
        ``R_stderr`` [n_bins, 3] mm^-2 and ``R_total_stderr`` [3]: standard errors; ``T_total``,
        ``T_total_stderr`` [3]: fraction leaving through the bottom into the backing; ``R_outside``
        [3]: fraction leaving the top outside [r_edges[0], r_edges[-1]) (by the wrapped radius);
        ``absorbed`` [3] (NaN without ``energy_check``); ``lost`` [3] = 1 - R_total - T_total -
        absorbed (photons dropped by MCX; ~0); ``n_photons``, ``seed``, ``voxel_mm``, ``lateral_mm``,
        ``runtime_s`` [3] (s of MCX per channel).
    """
    sigma_a, sigma_s, thickness = _stack(sigma_a, sigma_s_prime, thickness)
    eta = _check_eta(eta)
    n_photons, seed = _check_photons(n_photons, seed)
    r_edges = np.asarray(r_edges, dtype=float)
    if r_edges.ndim != 1 or r_edges.size < 2 or r_edges[0] < 0 or np.any(np.diff(r_edges) <= 0) \
            or not np.all(np.isfinite(r_edges)):
        raise ValueError(f"r_edges = {r_edges.tolist()}: expected at least 2 increasing finite radii >= 0 (mm)")
    if lateral_mm is None:
        lateral_mm = max(100.0, 5.0 * r_edges[-1])
    lateral_mm = float(lateral_mm)
    if not (math.isfinite(lateral_mm) and lateral_mm >= 2.0 * r_edges[-1]):
        raise ValueError(f"lateral_mm = {lateral_mm!r}: expected at least 2 x r_edges[-1] = {2 * r_edges[-1]} mm")
    voxel = _choose_voxel(thickness, lateral_mm, voxel_mm)
    n_bins = r_edges.size - 1
    area = np.pi * (r_edges[1:] ** 2 - r_edges[:-1] ** 2)
    sums = np.zeros((2, n_bins + 1, CHANNELS))  # sum of w and w^2 per bin; last bin: outside the edges
    totals = []
    for c in range(CHANNELS):
        def tally(x, y, w, c=c):
            index = np.digitize(np.hypot(x, y), r_edges) - 1
            index = np.where((index < 0) | (index >= n_bins), n_bins, index)
            sums[0, :, c] += np.bincount(index, weights=w, minlength=n_bins + 1)
            sums[1, :, c] += np.bincount(index, weights=w * w, minlength=n_bins + 1)

        totals.append(_simulate_channel(sigma_a[:, c], sigma_s[:, c], thickness, eta, voxel, lateral_mm,
                                        n_photons, seed, c, energy_check, tally))
    mean, stderr = _mean_and_stderr(sums[0], sums[1], n_photons)
    profile = mean[:n_bins] / area[:, None]
    r_total, r_total_err = _mean_and_stderr([t.top_w for t in totals], [t.top_w2 for t in totals], n_photons)
    if not return_details:
        return profile, r_total
    t_total, t_total_err = _mean_and_stderr([t.bottom_w for t in totals], [t.bottom_w2 for t in totals], n_photons)
    absorbed = np.array([t.absorbed / n_photons if energy_check else np.nan for t in totals])
    details = {
        "R_stderr": stderr[:n_bins] / area[:, None],
        "R_total_stderr": r_total_err,
        "T_total": t_total,
        "T_total_stderr": t_total_err,
        "R_outside": mean[n_bins],
        "absorbed": absorbed,
        "lost": 1.0 - r_total - t_total - absorbed,
        "n_photons": n_photons,
        "seed": seed,
        "voxel_mm": voxel,
        "lateral_mm": round(lateral_mm / voxel) * voxel,
        "runtime_s": np.array([t.runtime_s for t in totals]),
    }
    return profile, r_total, details


def simulate_spot_image(sigma_a, sigma_s_prime, eta, pitch_mm, size_px, n_photons, seed, *,
                        lateral_mm=SPOT_BLOCK_LATERAL_MM, depth_mm=SPOT_BLOCK_DEPTH_MM, voxel_mm=1.0):
    """Monte Carlo image of the light leaving a thick homogeneous block around a normal laser spot.

    Parameters
    ----------
    sigma_a, sigma_s_prime : array [3], mm^-1
        The material (isotropic scattering, so sigma_s = sigma_s').
    eta : float
        Its refractive index (air above).
    pitch_mm : float
        Pixel size on the sample (mm).
    size_px : int
        The image is size_px x size_px pixels.
    n_photons : int
        Photons launched per channel.
    seed : int >= 0
        Seed (deterministic on one device).
    lateral_mm, depth_mm : float
        The block: lateral period (mm; raised to 1.5 x the field of view if smaller) and depth
        (mm) above a black backing; the default 100 x 100 x 64 mm is the paper's block, semi-infinite
        in effect for materials with 1/sigma_tr well below the depth.
    voxel_mm : float
        Voxel edge (mm); depth_mm must be a whole number of voxels.

    Returns
    -------
    image : array [size_px, size_px, 3], mm^-2
        Power leaving the top face in each pixel divided by the pixel area, per unit power entering
        the block (so its sum times pitch_mm^2 is the reflectance captured by the field of view).
        Row i, column j covers y in [(i - size_px/2) pitch, (i + 1 - size_px/2) pitch) and likewise x
        with j: the spot is at the geometric centre of the image, that is at pixel coordinates
        x = y = (size_px - 1) / 2 when pixel (i, j) is centred on (x = j, y = i), the convention of
        :func:`sssfab.io.spot_centre` (for even size_px, the corner shared by the four central
        pixels; for odd, the centre of the middle pixel).
    """
    sigma_a, sigma_s, thickness = _stack(sigma_a, sigma_s_prime, [depth_mm])
    eta = _check_eta(eta)
    n_photons, seed = _check_photons(n_photons, seed)
    pitch_mm = float(pitch_mm)
    if not (math.isfinite(pitch_mm) and pitch_mm > 0):
        raise ValueError(f"pitch_mm = {pitch_mm!r}: expected a positive pixel size (mm)")
    if not isinstance(size_px, (int, np.integer)) or size_px < 1:
        raise ValueError(f"size_px = {size_px!r}: expected a positive integer")
    field_mm = size_px * pitch_mm
    lateral_mm = max(float(lateral_mm), 1.5 * field_mm)
    voxel = _choose_voxel(thickness, lateral_mm, voxel_mm)
    edges = (np.arange(size_px + 1) - size_px / 2.0) * pitch_mm
    image = np.zeros((size_px, size_px, CHANNELS))
    for c in range(CHANNELS):
        def tally(x, y, w, c=c):
            counts, _, _ = np.histogram2d(y, x, bins=(edges, edges), weights=w)
            image[:, :, c] += counts

        _simulate_channel(sigma_a[:, c], sigma_s[:, c], thickness, eta, voxel, lateral_mm, n_photons, seed, c,
                          False, tally)
    return image / (n_photons * pitch_mm**2)


def device_name() -> str:
    """pmcxcl's version and the OpenCL device MCX runs on (the first it lists, ``gpuid`` 1)."""
    pmcxcl = opencl_runtime.load_pmcxcl()
    with opencl_runtime.captured_output():
        version, devices = pmcxcl.version(), pmcxcl.gpuinfo()
    return f"pmcxcl {version} on {devices[0]['name'].strip()}"


#: The faces of a voxel grid in MCX's order (the ``bc`` string's): -x, -y, -z (the top), +x, +y, +z (the bottom).
FACES = ("-x", "-y", "top", "+x", "+y", "bottom")


def _exit_faces(x, y, z, shape) -> np.ndarray:
    """The face (index into FACES) each photon left through, from its exit position (voxel units)."""
    nx, ny, nz = shape
    face = np.full(x.shape, -1)
    for index, leaving in ((0, x < 0.5), (1, y < 0.5), (3, x > nx - 0.5), (4, y > ny - 0.5), (5, z > nz - 0.5),
                           (2, z < 0.5)):
        face = np.where(leaving, index, face)
    if np.any(face < 0):
        raise RuntimeError(f"sssfab.montecarlo: {int(np.sum(face < 0))} photons recorded inside the grid")
    return face


def simulate_pixel_light(labels, sigma_a, sigma_s_prime, eta, voxel_mm, pixel, edges_x, edges_y, n_photons, seed):
    """Monte Carlo image of unit power entering one rectangle of the top face of a labelled voxel volume.

    Parameters
    ----------
    labels : uint8 array [nx, ny, nz]
        The material of each cubic voxel of edge ``voxel_mm``: label l (1 to n) has row l - 1 of the
        coefficients. x, y (mm) run from the grid's corner, z down from the top face.
    sigma_a, sigma_s_prime : array [n, 3], mm^-1
        Absorption and reduced scattering coefficients of the labels (isotropic scattering, sigma_s = sigma_s').
    eta : float
        Refractive index of every material; air (n = 1) above the top face, which Fresnel reflects. The
        other five faces are black and index matched: light reaching them leaves and never returns.
    pixel : (x0, y0, x1, y1), mm
        The lit rectangle: unit power enters it uniformly at normal incidence (the entry Fresnel loss excluded).
    edges_x, edges_y : arrays, mm
        Edges of the image's pixels (increasing).
    n_photons, seed : int
        Photons per channel, and the seed (the MCX seed of each channel and run derives from it).

    Returns
    -------
    dict: ``image``, ``image_stderr`` [len(edges_y) - 1, len(edges_x) - 1, 3] (mm^-2: power leaving the top
    through each pixel per unit area, per unit entering power, and its standard error); ``faces`` [6, 3]
    (fraction of the entering power leaving through each of :data:`FACES`); ``runtime_s`` [3].
    """
    labels = np.ascontiguousarray(labels, dtype=np.uint8)
    sigma_a, sigma_s, _ = _stack(sigma_a, sigma_s_prime, np.ones(len(np.atleast_2d(sigma_a))))
    eta = _check_eta(eta)
    n_photons, seed = _check_photons(n_photons, seed)
    if labels.ndim != 3 or min(labels.shape) < 2 or labels.min() < 1 or labels.max() > len(sigma_a):
        raise ValueError(f"labels: shape {labels.shape}, values {labels.min()} to {labels.max()}: expected a grid at "
                         f"least 2 voxels on each side labelled 1 to {len(sigma_a)}")
    if labels.size > MAX_VOXELS:
        raise ValueError(f"labels: {labels.size:.3g} voxels, more than {MAX_VOXELS:.3g}")
    x0, y0, x1, y1 = (float(value) / voxel_mm for value in pixel)
    edges_x, edges_y = np.asarray(edges_x, dtype=float), np.asarray(edges_y, dtype=float)
    shape = (len(edges_y) - 1, len(edges_x) - 1, CHANNELS)
    sums, squares, faces = np.zeros(shape), np.zeros(shape), np.zeros((len(FACES), CHANNELS))
    runtime = np.zeros(CHANNELS)
    for c in range(CHANNELS):
        prop = np.zeros((len(sigma_a) + 1, 4), dtype=np.float32)
        prop[0] = (0.0, 0.0, 1.0, 1.0)
        prop[1:] = np.stack([sigma_a[:, c], sigma_s[:, c], np.zeros(len(sigma_a)), np.full(len(sigma_a), eta)], 1)
        time_gate = _time_gate(sigma_a[:, c], eta)
        done, run = 0, 0
        while done < n_photons:
            batch = min(MAX_PHOTONS_PER_RUN, n_photons - done)
            cfg = {"nphoton": batch, "vol": labels, "prop": prop, "unitinmm": float(voxel_mm),
                   "srctype": "planar", "srcpos": [x0, y0, 0.0], "srcdir": [0.0, 0.0, 1.0],
                   "srcparam1": [x1 - x0, 0.0, 0.0, 0.0], "srcparam2": [0.0, y1 - y0, 0.0, 0.0],
                   "issrcfrom0": 1, "isspecular": 0, "isreflect": 1,
                   "bc": "aaraaa111111",  # black faces but the top (Fresnel); every face records its photons
                   "issavedet": 1, "issaveexit": 1, "savedetflag": "px", "maxdetphoton": batch, "issave2pt": 0,
                   "outputtype": "energy", "tstart": 0.0, "tend": time_gate, "tstep": time_gate,
                   "minenergy": WEIGHT_CUTOFF, "seed": _mcx_seed(seed, c, run), "autopilot": 1, "gpuid": 1}
            detp, seconds, _ = _run_mcx(cfg, len(sigma_a))
            runtime[c] += seconds
            weight = np.exp(-(sigma_a[:, c, None] * detp[: len(sigma_a)].astype(float) * voxel_mm).sum(axis=0))
            x, y, z = (detp[len(sigma_a) + i].astype(float) for i in range(3))
            face = _exit_faces(x, y, z, labels.shape)
            faces[:, c] += np.bincount(face, weights=weight, minlength=len(FACES))
            top = face == 2
            for target, values in ((sums, weight[top]), (squares, weight[top] ** 2)):
                counts, _, _ = np.histogram2d(y[top] * voxel_mm, x[top] * voxel_mm, bins=(edges_y, edges_x),
                                              weights=values)
                target[..., c] += counts
            done += batch
            run += 1
    area = np.diff(edges_y)[:, None, None] * np.diff(edges_x)[None, :, None]
    mean, stderr = _mean_and_stderr(sums, squares, n_photons)
    return {"image": mean / area, "image_stderr": stderr / area, "faces": faces / n_photons, "runtime_s": runtime}


__all__ = ["simulate_layered_reflectance", "simulate_spot_image", "simulate_pixel_light", "device_name",
           "FACES", "MAX_PHOTONS_PER_RUN", "VOXEL_CANDIDATES_MM"]
