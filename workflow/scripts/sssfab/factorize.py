"""SubEdit factorisation of a heterogeneous BSSRDF into per-pixel scattering profiles (paper Sec. 4.2, Song et al. 2009).

The factored form is R_d(x_i, x_o) ~ sqrt(P_{x_i}(r) P_{x_o}(r)) with
r = |x_o - x_i| (the scan prints it garbled, "sqrt(P_x(r)) P_{x_o}(r)"; the form
must be symmetric in the two points, each profile taken at their distance,
and reduce to R(r) for a homogeneous material, P_x = R for every x: the
geometric mean of the two points' profiles is the form that does). On square
pixels a profile is one value per class of window offsets
(:class:`sssfab.bssrdf.WindowClasses`, the offsets of equal |dy|, |dx| up to
the square's symmetries, over which a radially symmetric BSSRDF averaged
over pixels is constant): P_x[c] is the profile of pixel x at the offsets of
class c, and a homogeneous target's own pixel-averaged windows are its exact
factorisation.

Fit. In logarithms the form is linear, log R(i, o) = (p_i[c] + p_o[c]) / 2 with
p = log P and c the class of o - i. Class by class, nearest the centre first,
the profiles p [N pixels] of each channel minimise

    sum_{(i, o) in c} w_io ((p_i + p_o) / 2 - log R(i, o))^2  +  eps sum_x (p_x - q_x - mu)^2

over the window entries of the class with R > 0, with w_io = R(i, o)^2 (the
misfit of the logarithm times R is the linear misfit, Eq. 3, to first order),
q = p[c'] the profiles already found at the class c' of the nearest radius, mu
free, and eps = ``PULL`` times the class's mean data weight per pixel. The
second term is needed: the pairs of one class join pixels by fixed offsets,
and where they form a bipartite graph (every class but the centre: an offset
with |dy| + |dx| odd joins the two colours of a checkerboard, an even one
splits the lattice into parts that each are) adding t to one side and
subtracting it from the other leaves every p_i + p_o unchanged. Of those exact
fits the term picks the one whose profiles have, up to the constant mu, the
spatial pattern of the class before: a profile's shape varies smoothly with r
and over the surface, so the difference between neighbouring classes holds no
pattern that alternates from pixel to pixel (tests: targets made exactly in
factored form are recovered to 2e-3 relative L2, their windows to 1e-8). A
pixel without data for a class (at the surface's edge, far classes)
continues q; a class with no positive entry at all has P = 0.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from . import io
from .bssrdf import CHANNELS, LocalBSSRDF, PixelProfiles, WindowClasses

LOG = logging.getLogger(__name__)

PULL = 1e-4  # weight of the pull towards the previous class's pattern, relative to the mean data weight per pixel
CG_TOLERANCE = 1e-12  # residual of each class's solve, relative to its right-hand side
CG_MAX_ITERATIONS = 20000


def _class_pairs(shape: tuple[int, int], classes: WindowClasses):
    """Per class: (lights i, pixels o, window rows dy + W, window columns dx + W) of its offsets inside the surface."""
    ny, nx = shape
    window = classes.window
    y, x = np.divmod(np.arange(ny * nx), nx)
    pairs = []
    for c in range(len(classes.classes)):
        rows, cols = np.nonzero(classes.index == c)
        oy, ox = y[:, None] + rows[None, :] - window, x[:, None] + cols[None, :] - window
        inside = (oy >= 0) & (oy < ny) & (ox >= 0) & (ox < nx)
        lights = np.broadcast_to(np.arange(ny * nx)[:, None], inside.shape)[inside]
        pairs.append((lights, (oy * nx + ox)[inside], np.broadcast_to(rows, inside.shape)[inside],
                      np.broadcast_to(cols, inside.shape)[inside]))
    return pairs


def _normal_equations(n: int, i: np.ndarray, o: np.ndarray, r: np.ndarray):
    """Matrix N [n, n] and right-hand side b [n] of the normal equations of sum w ((p_i + p_o) / 2 - log R)^2 over
    one class and channel's pairs (i, o) of values r > 0 (at the centre o = i: (p_i - log R)^2; module docstring)."""
    weight, log_r = r**2, np.log(r)
    normal = scipy.sparse.coo_matrix((np.tile(weight / 4.0, 4), (np.r_[i, o, i, o], np.r_[i, o, o, i])),
                                     shape=(n, n)).tocsr()
    rhs = np.bincount(i, weight * log_r / 2.0, n) + np.bincount(o, weight * log_r / 2.0, n)
    return normal, rhs


def _solve_pulled(n: int, systems: list) -> list[np.ndarray]:
    """The log profiles p [n] of each (N, b, q) of ``systems`` (one class's channels; q the previous class's
    profiles), pulled towards q up to a constant mu (module docstring), all by one conjugate-gradient solve.

    The optimum in p and mu: A p = b + eps q + eps mu 1 with A = N + eps I, and 1^T p - n mu = sum q.
    With u = A^-1 (b + eps q) and v = A^-1 1, p = u + eps mu v, so mu = (sum q - 1^T u) / (eps 1^T v - n)
    (the denominator is below 0 wherever there are data: A > eps I on 1). A is as sparse as the pairs and
    positive definite, which the system bordered by mu is not.
    """
    blocks, rights, pulls = [], [], []
    for normal, rhs, previous in systems:
        eps = PULL * float(normal.diagonal().sum()) / n
        matrix = normal + eps * scipy.sparse.identity(n, format="csr")
        blocks += [matrix, matrix]
        rights += [rhs + eps * previous, np.ones(n)]
        pulls.append(eps)
    solutions = iter(_conjugate_gradients(blocks, rights))
    profiles = []
    for (_, _, previous), eps in zip(systems, pulls):
        u, v = next(solutions), next(solutions)
        mu = (previous.sum() - u.sum()) / (eps * v.sum() - n)
        profiles.append(u + eps * mu * v)
    return profiles


def _conjugate_gradients(matrices: list, rights: list) -> list[np.ndarray]:
    """The solutions of the symmetric positive definite systems matrices[k] x = rights[k] [n], each to a residual
    of ``CG_TOLERANCE`` relative to its right-hand side, by conjugate gradients preconditioned by the diagonal.

    A sparse factorisation fills: a class joins pixels by offsets up to the window's radius, so its graph
    has no small separators (64 x 64 pixels: up to 1.5 million factor entries and 0.9 s for one class and
    channel, against 10 to 45 ms for conjugate gradients; the two agree to 1e-9 of the largest profile).
    The systems iterate together, each with its own step lengths (the iterates of separate solves), so that
    one product with their block-diagonal matrix and a few array operations serve all of them.
    """
    k = len(rights)
    matrix = scipy.sparse.block_diag(matrices, format="csr")
    rhs = np.stack(rights)
    inverse_diagonal = 1.0 / matrix.diagonal().reshape(rhs.shape)
    goal = CG_TOLERANCE * np.linalg.norm(rhs, axis=1)
    x, residual = np.zeros_like(rhs), rhs.copy()
    direction = inverse_diagonal * residual
    rz = np.einsum("kn,kn->k", residual, direction)
    for _ in range(CG_MAX_ITERATIONS):
        active = np.linalg.norm(residual, axis=1) > goal
        if not active.any():
            return list(x)
        product = (matrix @ direction.ravel()).reshape(rhs.shape)
        curvature = np.einsum("kn,kn->k", direction, product)
        step = np.divide(rz, curvature, out=np.zeros(k), where=active)
        x += step[:, None] * direction
        residual -= step[:, None] * product
        z = inverse_diagonal * residual
        rz_next = np.einsum("kn,kn->k", residual, z)
        direction = z + np.divide(rz_next, rz, out=np.zeros(k), where=active)[:, None] * direction
        rz = rz_next
    worst = float(np.max(np.linalg.norm(residual, axis=1) / np.linalg.norm(rhs, axis=1)))
    raise RuntimeError(f"the profiles of a class did not converge in {CG_MAX_ITERATIONS} conjugate-gradient "
                       f"iterations (relative residual {worst:.3g})")


def factorize(target: LocalBSSRDF) -> PixelProfiles:
    """The per-pixel profiles of ``target`` (module docstring)."""
    ny, nx = target.shape
    n = ny * nx
    classes = WindowClasses.of(target.window)
    flat = target.windows.reshape(n, *target.windows.shape[2:])
    values = np.zeros((n, len(classes.classes), CHANNELS))
    pairs = _class_pairs((ny, nx), classes)
    found: dict[int, list] = {channel: [] for channel in range(CHANNELS)}  # (radius, log profiles) solved so far
    for c in np.argsort(classes.radius_px, kind="stable"):
        lights, pixels, rows, cols = pairs[c]
        radius = classes.radius_px[c]
        solved, pulled = {}, {}  # channel -> log profiles; channel -> (N, b, q) of those pulled towards a class before
        for channel in range(CHANNELS):
            entry = flat[lights, rows, cols, channel].astype(float)
            positive = entry > 0
            if not positive.any():
                continue
            normal, rhs = _normal_equations(n, lights[positive], pixels[positive], entry[positive])
            if found[channel]:
                nearest = min(found[channel], key=lambda item: abs(item[0] - radius))[1]
                pulled[channel] = (normal, rhs, nearest)
            else:  # the channel's first class: nothing to pull towards (the centre's N is diagonal)
                solved[channel] = scipy.sparse.linalg.spsolve(normal.tocsc(), rhs)
        if pulled:
            solved.update(zip(pulled, _solve_pulled(n, list(pulled.values()))))
        for channel, log_p in solved.items():
            found[channel].append((radius, log_p))
            values[:, c, channel] = np.exp(log_p)
    profiles = PixelProfiles(values.reshape(ny, nx, len(classes.classes), CHANNELS), target.pitch_mm, target.window)
    LOG.info("factorised %d x %d pixels, %d profile classes: Eq. 5 of the factored form %.3g", ny, nx,
             len(classes.classes), target.relative_error(profiles.windows()))
    return profiles


def target_profiles(path) -> tuple[LocalBSSRDF, PixelProfiles, dict]:
    """The target of an atlas (:func:`sssfab.io.read_window_atlas`) as windows and as profiles, and a report:
    a "windows" atlas is factorised, a "profiles" atlas (SubEdit form) is its own factorisation."""
    windows, pitch, form = io.read_window_atlas(path)
    if form == "profiles":
        profiles = PixelProfiles.from_windows(windows, pitch)
        target = profiles.windows()
    else:
        target = LocalBSSRDF(windows, pitch)
        profiles = factorize(target)
    error = target.relative_error(profiles.windows())
    ny, nx = target.shape
    return target, profiles, {"form": form, "pixels": [ny, nx], "pitch_mm": pitch, "window": target.window,
                              "classes": len(profiles.classes.classes), "relative_error": error}


def sample_pixels(shape: tuple[int, int]) -> list[tuple[int, int]]:
    """Three pixels to show profiles of: a quarter, half and three quarters along the diagonal."""
    ny, nx = shape
    return [(int(f * (ny - 1)), int(f * (nx - 1))) for f in (0.25, 0.5, 0.75)]
