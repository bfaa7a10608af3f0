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

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.special

from .io import atomic_path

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


def channel_errors(target: RadialProfile, approximation: RadialProfile) -> np.ndarray:
    """Eq. 5 of each channel alone [3] (profiles on the same r grid)."""
    squared_distance(target, approximation)  # checks the grids
    weights = area_weights(target.r)[:, None]
    return np.sum(weights * (approximation.values - target.values) ** 2, axis=0) / np.sum(
        weights * target.values**2, axis=0)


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


@dataclass(frozen=True)
class WindowClasses:
    """The offsets (dy, dx) of a window of radius W, grouped into classes (a, b) = sorted(|dy|, |dx|).

    A radially symmetric BSSRDF averaged over square pixels takes one value per
    class (the square's eight symmetries map the offsets of a class onto each
    other): ``classes`` [n, 2] (a <= b), ``index`` [2W+1, 2W+1] the class of each
    offset, ``count`` [n] the offsets of each class.
    """

    window: int
    classes: np.ndarray
    index: np.ndarray
    count: np.ndarray

    @classmethod
    def of(cls, window: int) -> "WindowClasses":
        if window < 0:
            raise ValueError(f"window radius must be >= 0, got {window}")
        pairs = np.array([(a, b) for b in range(window + 1) for a in range(b + 1)])
        lookup = {tuple(pair): c for c, pair in enumerate(pairs)}
        dy, dx = np.mgrid[-window : window + 1, -window : window + 1]
        low, high = np.minimum(np.abs(dy), np.abs(dx)), np.maximum(np.abs(dy), np.abs(dx))
        index = np.vectorize(lambda a, b: lookup[(a, b)])(low, high)
        return cls(window, pairs, index, np.bincount(index.ravel(), minlength=len(pairs)))

    @property
    def radius_px(self) -> np.ndarray:
        """The distance of each class's offsets from the centre (pixels)."""
        return np.hypot(self.classes[:, 0], self.classes[:, 1])

    def window_of(self, values: np.ndarray) -> np.ndarray:
        """Values per class [..., n, C] as windows [..., 2W+1, 2W+1, C]."""
        return values[..., self.index, :]

    def class_means(self, windows: np.ndarray) -> np.ndarray:
        """Windows [..., 2W+1, 2W+1, C] as the mean over each class's offsets [..., n, C]."""
        side = 2 * self.window + 1
        flat = windows.reshape(windows.shape[:-3] + (side * side, windows.shape[-1]))
        sums = np.zeros(windows.shape[:-3] + (len(self.classes), windows.shape[-1]))
        np.add.at(sums, (Ellipsis, self.index.ravel(), slice(None)), flat)
        return sums / self.count[:, None]


def _tent_rule(points: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes t in (-1, 1) and weights of int_{-1}^{1} f(t) (1 - |t|) dt: Gauss-Legendre on each half."""
    nodes, weights = np.polynomial.legendre.leggauss(points)
    half = 0.5 * (nodes + 1.0)
    w = 0.5 * weights * (1.0 - half)
    return np.concatenate([-half[::-1], half]), np.concatenate([w[::-1], w])


NEAR_CLASS_PX = 2  # classes with both offsets up to this many pixels get the fine quadrature
NEAR_POINTS, FAR_POINTS = 12, 3  # Gauss points per half pixel, near and far from the centre


def pixel_quadrature(classes: WindowClasses, pitch_mm: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per class, the distances (mm) at which a radial profile is sampled and the weights that average it over
    the pair of pixels (:func:`pixel_windows`)."""
    radii, weights = [], []
    for a, b in classes.classes:
        t, w = _tent_rule(NEAR_POINTS if b <= NEAR_CLASS_PX else FAR_POINTS)
        uy, ux = np.meshgrid(t, t, indexing="ij")
        radii.append(pitch_mm * np.hypot(a + uy, b + ux).ravel())
        weights.append(np.outer(w, w).ravel())
    return radii, weights


RADIAL_NODES = 600  # nodes of the radial grid on which pixel_windows samples a profile
RADIAL_SCALE_MM = 0.01  # r = c sinh(k h): spacing c h near the centre, relative spacing h far from it


@functools.lru_cache(maxsize=16)
def _radial_kernel(window: int, pitch_mm: float, near: int, far: int) -> tuple[np.ndarray, np.ndarray]:
    """The radial nodes (mm) and the weights [n_classes, nodes] that average a profile over pairs of pixels.

    Each quadrature point of :func:`pixel_quadrature` hands its weight to the
    two nodes around its distance, linearly: the kernel integrates exactly the
    profile's piecewise-linear interpolant on the nodes (within 1e-4 relative
    L2 of the quadrature itself for dipoles over the calibration's bounds,
    pitch 0.25-1 mm). ``near``/``far`` key the cache on the quadrature's orders.
    """
    radii, weights = pixel_quadrature(WindowClasses.of(window), pitch_mm)
    step = np.arcsinh(max(r.max() for r in radii) / RADIAL_SCALE_MM) / (RADIAL_NODES - 1)
    nodes = RADIAL_SCALE_MM * np.sinh(step * np.arange(RADIAL_NODES))
    kernel = np.zeros((len(radii), RADIAL_NODES))
    for c, (r, w) in enumerate(zip(radii, weights)):
        left = np.minimum((np.arcsinh(r / RADIAL_SCALE_MM) / step).astype(int), RADIAL_NODES - 2)
        right = (r - nodes[left]) / (nodes[left + 1] - nodes[left])
        kernel[c] = (np.bincount(left, w * (1.0 - right), RADIAL_NODES)
                     + np.bincount(left + 1, w * right, RADIAL_NODES))
    return nodes, kernel


def pixel_windows(profile, classes: WindowClasses, pitch_mm: float) -> np.ndarray:
    """A radially symmetric R(r) averaged over pairs of square pixels: per class [..., n, 3] (mm^-2).

    The response between a uniform light on pixel i and the mean over pixel o
    of a profile R(|x_o - x_i|) is int R(|D + u|) L(u_x / h) L(u_y / h) du / h^2,
    D the offset of o from i, L the tent 1 - |t| (the density of the difference
    of two uniform points of a pixel, per axis), h the pitch (mm). ``profile``
    maps distances (mm, [n_r]) to R [n_r, ..., 3]; the leading axes of its
    values are kept. R is sampled on the radial nodes of :func:`_radial_kernel`.
    """
    nodes, kernel = _radial_kernel(classes.window, float(pitch_mm), NEAR_POINTS, FAR_POINTS)
    values = profile(nodes)  # [nodes, ..., 3]
    return np.moveaxis(np.tensordot(kernel, values, axes=(1, 0)), 0, -2)


@dataclass(frozen=True)
class LocalBSSRDF:
    """A heterogeneous diffuse BSSRDF as the response of every surface pixel over a window around it.

    ``windows`` [Ny, Nx, 2W+1, 2W+1, 3] (mm^-2): windows[y, x, W + dy, W + dx]
    is R_d(x_i, x_o) for x_i the pixel (y, x) and x_o the pixel (y + dy, x + dx),
    both square pixels of ``pitch_mm``: a uniform unit light entering x_i, the
    light leaving averaged over x_o (the engine's responses, :mod:`sssfab.diffusion`).
    Offsets off the surface hold 0. Eq. 3 is A^2 sum (R - R')^2 over the
    windows (A = pitch^2), Eq. 5 that over A^2 sum R^2.
    """

    windows: np.ndarray
    pitch_mm: float

    def __post_init__(self):
        windows = np.asarray(self.windows)
        if (windows.ndim != 5 or windows.shape[2] != windows.shape[3] or windows.shape[2] % 2 != 1
                or windows.shape[-1] != CHANNELS):
            raise ValueError(f"windows {windows.shape}: expected [Ny, Nx, 2W+1, 2W+1, 3]")
        if not np.all(np.isfinite(windows)):
            raise ValueError("windows must be finite")
        if not self.pitch_mm > 0:
            raise ValueError(f"pitch_mm must be positive, got {self.pitch_mm}")
        object.__setattr__(self, "windows", windows)
        object.__setattr__(self, "pitch_mm", float(self.pitch_mm))

    @property
    def shape(self) -> tuple[int, int]:
        return self.windows.shape[:2]

    @property
    def window(self) -> int:
        return (self.windows.shape[2] - 1) // 2

    @property
    def area_mm2(self) -> float:
        return self.pitch_mm**2

    def squared_norm(self) -> float:
        """Eq. 3 of the BSSRDF against zero (mm^-2 squared times mm^4: dimensionless per pair of pixels)."""
        return self.area_mm2**2 * float(np.sum(np.square(self.windows, dtype=float)))

    def relative_error(self, other: "LocalBSSRDF | np.ndarray") -> float:
        """Eq. 5 of ``other`` (a LocalBSSRDF or windows of this shape) against this one."""
        windows = other.windows if isinstance(other, LocalBSSRDF) else np.asarray(other)
        if windows.shape != self.windows.shape:
            raise ValueError(f"windows {windows.shape} differ from {self.windows.shape}")
        return float(np.sum((windows - self.windows) ** 2) / np.sum(np.square(self.windows, dtype=float)))

    def total_reflectance(self) -> np.ndarray:
        """Per pixel the light its window holds [Ny, Nx, 3]: sum over the window of R times the pixel area."""
        return self.windows.sum(axis=(2, 3)) * self.area_mm2

    def save(self, path) -> None:
        """Write as NPZ (windows in float32, the pitch)."""
        with atomic_path(path) as temporary:
            np.savez_compressed(temporary, windows=self.windows.astype(np.float32), pitch_mm=self.pitch_mm)

    @classmethod
    def load(cls, path) -> "LocalBSSRDF":
        with np.load(path) as data:
            return cls(data["windows"].astype(float), float(data["pitch_mm"]))


def window_gather(shape: tuple[int, int], window: int, lights=None) -> tuple[np.ndarray, np.ndarray]:
    """For each light pixel (flat y nx + x; default all) the flat pixels of its window and whether each lies on
    the surface, both [n_lights, 2W+1, 2W+1] (outside ones point at pixel 0)."""
    ny, nx = shape
    dy, dx = np.mgrid[-window : window + 1, -window : window + 1]
    y, x = np.divmod(np.arange(ny * nx) if lights is None else np.asarray(lights), nx)
    wy, wx = y[:, None, None] + dy, x[:, None, None] + dx
    inside = (wy >= 0) & (wy < ny) & (wx >= 0) & (wx < nx)
    return np.where(inside, wy * nx + wx, 0), inside


def images(windows: np.ndarray, irradiance: np.ndarray, pitch_mm: float) -> np.ndarray:
    """I_k(x_o) = sum_i L_k(x_i) R_d(x_i, x_o) A [k, Ny, Nx, 3] of windows (mm^-2) under irradiances L_k
    [k, Ny, Nx] (mm^-2): all lights at once through the sparse matrix R_d(x_i, x_o) of each channel."""
    ny, nx, side = windows.shape[:3]
    n = ny * nx
    pixels, inside = window_gather((ny, nx), (side - 1) // 2)
    lit = np.broadcast_to(np.arange(n)[:, None, None], inside.shape)[inside]
    values = windows.reshape(n, side, side, 3)[inside]
    flat = irradiance.reshape(-1, n).T * pitch_mm**2  # [n, k]
    channels = [scipy.sparse.csr_matrix((values[:, c], (pixels[inside], lit)), shape=(n, n)) @ flat for c in range(3)]
    return np.stack(channels, axis=-1).transpose(1, 0, 2).reshape(-1, ny, nx, 3)



@dataclass(frozen=True)
class PixelProfiles:
    """Per-pixel scattering profiles, the SubEdit form of a heterogeneous BSSRDF (:mod:`sssfab.factorize`).

    ``values`` [Ny, Nx, n_classes, 3] (mm^-2): P_x at the offsets of each class of
    :class:`WindowClasses` of radius ``window``, on square pixels of ``pitch_mm``.
    """

    values: np.ndarray
    pitch_mm: float
    window: int

    def __post_init__(self):
        values = np.asarray(self.values, dtype=float)
        expected = len(WindowClasses.of(self.window).classes)
        if values.ndim != 4 or values.shape[2:] != (expected, CHANNELS):
            raise ValueError(f"profiles {values.shape}: expected [Ny, Nx, {expected}, 3] for windows of radius "
                             f"{self.window}")
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise ValueError("profiles must be finite and non-negative")
        object.__setattr__(self, "values", values)

    @property
    def classes(self) -> WindowClasses:
        return WindowClasses.of(self.window)

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape[:2]

    def save(self, path) -> None:
        """Write as NPZ (the profiles, pitch and window)."""
        with atomic_path(path) as temporary:
            np.savez_compressed(temporary, values=self.values, pitch_mm=self.pitch_mm, window=self.window)

    @classmethod
    def load(cls, path) -> "PixelProfiles":
        with np.load(path) as data:
            return cls(data["values"], float(data["pitch_mm"]), int(data["window"]))

    def as_windows(self) -> np.ndarray:
        """The profiles laid out as windows [Ny, Nx, 2W+1, 2W+1, 3]: P_x at each offset (the SubEdit atlas)."""
        return self.values[:, :, self.classes.index]

    @classmethod
    def from_windows(cls, windows: np.ndarray, pitch_mm: float) -> "PixelProfiles":
        """The profiles of a SubEdit atlas's windows (symmetric: each class's mean)."""
        window = (windows.shape[2] - 1) // 2
        return cls(WindowClasses.of(window).class_means(windows), pitch_mm, window)

    def windows(self) -> LocalBSSRDF:
        """The factored BSSRDF: R_d(x_i, x_o) = sqrt(P_i[c] P_o[c]), c the class of x_o - x_i."""
        ny, nx = self.shape
        index = self.classes.index
        flat = self.values.reshape(ny * nx, -1, CHANNELS)
        pixels, inside = window_gather((ny, nx), self.window)
        own = flat[:, index]  # [n, side, side, 3]
        other = flat[pixels, index[None]]  # the window pixel's profile at the same class
        windows = np.where(inside[..., None], np.sqrt(own * other), 0.0)
        return LocalBSSRDF(windows.reshape(ny, nx, *index.shape, CHANNELS), self.pitch_mm)
