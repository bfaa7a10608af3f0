"""BSSRDF containers and the paper's distances between them.

A homogeneous diffuse BSSRDF is a radial profile R(r) per RGB channel
(:class:`RadialProfile`, r in mm, R in mm^-2). The distance between two
BSSRDFs is the paper's Eq. 3, the L2 norm over pairs of surface points; for
translation-invariant (homogeneous) responses it is, per unit area of x_i,

    E = int |R(r) - R'(r)|^2 2 pi r dr    (summed over channels, mm^-2),

and the relative error is Eq. 5, E / int |R(r)|^2 2 pi r dr. Sampling a
profile on an r grid and weighting each sample by sqrt(2 pi r dr) turns E into
a plain squared Euclidean distance between weighted vectors
(:meth:`RadialProfile.weighted`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.special

CHANNELS = 3


def area_weights(r: np.ndarray) -> np.ndarray:
    """Quadrature weights w_i (mm^2) with sum_i w_i f(r_i) ~ int f(r) 2 pi r dr (trapezoid in r)."""
    r = np.asarray(r, dtype=float)
    if r.ndim != 1 or r.size < 2 or np.any(np.diff(r) <= 0):
        raise ValueError("the r grid must be 1D, strictly increasing, with at least 2 samples (mm)")
    widths = np.zeros_like(r)
    widths[:-1] += 0.5 * np.diff(r)
    widths[1:] += 0.5 * np.diff(r)
    return 2.0 * np.pi * r * widths


@dataclass(frozen=True)
class RadialProfile:
    """R(r) of a homogeneous diffuse BSSRDF: ``r`` [n_r] in mm, ``values`` [n_r, 3] in mm^-2."""

    r: np.ndarray
    values: np.ndarray

    def __post_init__(self):
        r = np.asarray(self.r, dtype=float)
        values = np.asarray(self.values, dtype=float)
        if values.shape != (r.size, CHANNELS):
            raise ValueError(f"profile values must be [n_r={r.size}, 3], got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError("profile values must be finite")
        area_weights(r)
        object.__setattr__(self, "r", r)
        object.__setattr__(self, "values", values)

    def weighted(self) -> np.ndarray:
        """[n_r * 3] vector whose squared Euclidean distances are Eq. 3."""
        return (self.values * np.sqrt(area_weights(self.r))[:, None]).ravel()

    def spectrum(self, k: np.ndarray) -> np.ndarray:
        """2D Fourier transform R^(k) = 2 pi int R(r) J0(k r) r dr on ``k`` (rad/mm): [n_k, 3].

        Trapezoid quadrature over the sampled range; the profile is taken as zero beyond it.
        """
        kernel = scipy.special.j0(np.outer(np.asarray(k, dtype=float), self.r)) * area_weights(self.r)
        return kernel @ self.values

    def resampled(self, r: np.ndarray) -> "RadialProfile":
        """Linear interpolation onto another grid (zero outside the sampled range)."""
        r = np.asarray(r, dtype=float)
        values = np.stack([np.interp(r, self.r, self.values[:, c], right=0.0) for c in range(CHANNELS)], axis=1)
        return RadialProfile(r, values)


def squared_distance(a: RadialProfile, b: RadialProfile) -> float:
    """Eq. 3 between two profiles on the same r grid (mm^-2, summed over channels)."""
    if a.r.shape != b.r.shape or not np.allclose(a.r, b.r):
        raise ValueError("profiles must share one r grid; resample one of them first")
    return float(np.sum((a.weighted() - b.weighted()) ** 2))


def relative_error(target: RadialProfile, approximation: RadialProfile) -> float:
    """Eq. 5: squared distance over the target's squared norm (dimensionless)."""
    norm = float(np.sum(target.weighted() ** 2))
    if norm <= 0:
        raise ValueError("the target profile is zero everywhere")
    return squared_distance(target, approximation) / norm


def radial_average(image: np.ndarray, pitch_mm: float, centre_px, r_edges_mm: np.ndarray) -> RadialProfile:
    """Azimuthal average of an image [H, W, 3] around ``centre_px`` (x, y in pixels).

    Pixel centres are binned by their distance from the centre; each bin's mean
    value is reported at the mean radius of its pixels. Empty bins are dropped.
    """
    height, width = image.shape[:2]
    ys, xs = np.mgrid[0:height, 0:width]
    radius = np.hypot(xs - centre_px[0], ys - centre_px[1]).ravel() * pitch_mm
    which = np.digitize(radius, r_edges_mm) - 1
    inside = (which >= 0) & (which < len(r_edges_mm) - 1)
    counts = np.bincount(which[inside], minlength=len(r_edges_mm) - 1)
    sums = np.stack(
        [np.bincount(which[inside], image[..., c].ravel()[inside], len(r_edges_mm) - 1) for c in range(CHANNELS)],
        axis=1,
    )
    r_sum = np.bincount(which[inside], radius[inside], len(r_edges_mm) - 1)
    keep = counts > 0
    return RadialProfile(r_sum[keep] / counts[keep], sums[keep] / counts[keep][:, None])
