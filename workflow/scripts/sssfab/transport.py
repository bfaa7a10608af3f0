"""Total reflectance of layered slabs from radiative transfer, by adding-doubling.

Diffusion (:mod:`sssfab.optics`) gives the radial shape of R(r), but its
total, the laterally integrated reflectance, is off by about one percent at
the albedos of scattering substrates, and calibration is about six times as
sensitive to that total as to anything else (:mod:`sssfab.calibration`). The
total is a one-dimensional problem, which radiative transfer solves exactly;
this module does so for plane-parallel layers with isotropic scattering
(sigma_s = sigma_s', the similarity relation), a refractive index eta under
air, normal incidence and a black, index-matched backing.

Method (van de Hulst 1980; Prahl 1995). Directions are bins of the cosine mu
in (0, 1), a Gauss-Legendre rule on each side of the critical cosine
mu_c = sqrt(1 - 1/eta^2), where the Fresnel reflectance has its kink, plus a
bin of zero weight at mu = 1 that carries the collimated beam. A layer is
four flux matrices: entry (i, j) is the fraction of the power incident in bin
j that leaves in bin i (reflected, or transmitted). A thin layer of optical
depth dtau (first order in dtau, which the doubling keeps to O(tau dtau)):
light in bin j meets a scatterer with probability dtau / mu_j and is scattered
with probability ``albedo``, isotropically, so bin i of either hemisphere
receives w_i / 2 of it (its share of the solid angle; sum of w_i = 1):

    R_ij = albedo dtau / mu_j * w_i / 2,   T_ij = delta_ij (1 - dtau / mu_j) + R_ij.

Doubling a symmetric layer: R2 = R + T (I - R R)^-1 R T, T2 = T (I - R R)^-1 T.
Adding layer A over B (light from above; d down, u up):

    R_AB = R_A + T_A (I - R_B R_A)^-1 R_B T_A,   T_AB = T_B (I - R_A R_B)^-1 T_A
    R_AB^u = R_B + T_B (I - R_A R_B)^-1 R_A T_B,  (homogeneous layers are symmetric)

The air face reflects upward light of bin i back down with the internal
Fresnel reflectance F(mu_i) (unpolarised, total beyond the critical angle);
with M the medium's reflection matrix, the light leaving through the face per
unit power entering in the collimated bin is (1 - F)^T (I - M F)^-1 M e_0.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

N_PER_SIDE = 16
DTAU_START = 1e-9  # optical depth of the thin layer that doubling starts from
MAX_DEPTH = 1e4  # optical depth standing for a semi-infinite layer where 20 diffusion lengths are more


def fresnel_internal(mu, eta: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance for light inside index eta meeting air at cosine mu."""
    mu = np.asarray(mu, dtype=float)
    sin_out = eta * np.sqrt(np.clip(1.0 - mu**2, 0.0, None))
    total = sin_out >= 1.0
    cos_out = np.sqrt(np.clip(1.0 - sin_out**2, 0.0, None))
    r_s = (eta * mu - cos_out) / (eta * mu + cos_out)
    r_p = (eta * cos_out - mu) / (eta * cos_out + mu)
    return np.where(total, 1.0, 0.5 * (r_s**2 + r_p**2))


@lru_cache(maxsize=8)
def quadrature(eta: float, n_per_side: int = N_PER_SIDE) -> tuple[np.ndarray, np.ndarray]:
    """Direction cosines [2 n + 1] and their weights (sum 1); the last bin is mu = 1 with weight 0."""
    nodes, weights = np.polynomial.legendre.leggauss(n_per_side)
    mu_c = math.sqrt(1.0 - 1.0 / eta**2) if eta > 1.0 else 0.5
    mu, w = [], []
    for low, high in ((0.0, mu_c), (mu_c, 1.0)):
        mu.append(low + (high - low) * (nodes + 1.0) / 2.0)
        w.append((high - low) * weights / 2.0)
    return np.concatenate(mu + [[1.0]]), np.concatenate(w + [[0.0]])


def _layer(albedo: np.ndarray, tau: np.ndarray, mu: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reflection and transmission matrices [..., n, n] of homogeneous layers (albedo, optical depth tau)."""
    albedo, tau = np.broadcast_arrays(np.asarray(albedo, float), np.asarray(tau, float))
    doublings = np.maximum(np.ceil(np.log2(np.maximum(tau, DTAU_START) / DTAU_START)), 0).astype(int)
    dtau = tau / 2.0**doublings
    scatter = (albedo * dtau)[..., None, None] * (w[:, None] / 2.0) / mu[None, :]
    n = len(mu)
    reflect = scatter
    transmit = scatter + np.eye(n) * (1.0 - dtau[..., None, None] / mu[None, :])
    eye = np.eye(n)
    for step in range(int(doublings.max(initial=0))):
        active = (doublings > step)[..., None, None]
        bounce = np.linalg.solve(eye - reflect @ reflect, transmit)  # (I - R R)^-1 T
        new_reflect = reflect + transmit @ reflect @ bounce
        new_transmit = transmit @ bounce
        reflect = np.where(active, new_reflect, reflect)
        transmit = np.where(active, new_transmit, transmit)
    return reflect, transmit


def total_reflectance(sigma_a, sigma_s_prime, thickness, eta: float = 1.5) -> np.ndarray:
    """Total reflectance [..., 3] of a stack per unit power entering (Fresnel at entry not included).

    ``sigma_a``, ``sigma_s_prime``: [..., n_layers, 3] in mm^-1, top layer first;
    ``thickness``: [..., n_layers] in mm (``inf`` for a semi-infinite last layer).
    Leading axes are independent stacks.
    """
    sigma_a = np.asarray(sigma_a, dtype=float)
    sigma_s_prime = np.asarray(sigma_s_prime, dtype=float)
    thickness = np.asarray(thickness, dtype=float)
    if sigma_a.shape != sigma_s_prime.shape or sigma_a.shape[-1] != 3 or thickness.shape != sigma_a.shape[:-1]:
        raise ValueError(
            f"sigma_a {sigma_a.shape} and sigma_s_prime {sigma_s_prime.shape} must be [..., n_layers, 3] "
            f"and thickness {thickness.shape} [..., n_layers]"
        )
    if np.any(sigma_a < 0) or np.any(sigma_s_prime < 0) or np.any(sigma_a + sigma_s_prime <= 0):
        raise ValueError("sigma_a and sigma_s_prime must be non-negative with a positive sum (mm^-1)")
    if np.any(~(thickness > 0)):
        raise ValueError("layer thicknesses must be positive (mm)")
    mu, w = quadrature(float(eta))
    sigma_t = sigma_a + sigma_s_prime
    albedo = sigma_s_prime / sigma_t
    # A semi-infinite layer: 20 diffusion lengths 1 / sqrt(3 (1 - albedo)) deep (what comes back
    # from below is then below e^-40), at least 50 and at most MAX_DEPTH optical depths (a
    # conservative layer that deep still lets 1e-4 to 5e-4 through; above albedo 1 - 1e-6 the
    # cap is reached). The doubling's round-off grows with the depth, to about 1e-5 at 1e4.
    diffusion_length = 1.0 / np.sqrt(3.0 * np.maximum(1.0 - albedo, 1e-300))
    deep = np.clip(20.0 * diffusion_length, 50.0, MAX_DEPTH)
    tau = np.where(np.isinf(thickness)[..., None], deep, sigma_t * np.where(np.isinf(thickness), 1.0, thickness)[..., None])
    reflect, transmit = _layer(albedo, tau, mu, w)  # [..., n_layers, 3, n, n]
    n_layers = sigma_a.shape[-2]
    eye = np.eye(len(mu))
    stack = reflect[..., n_layers - 1, :, :, :]  # reflection of the stack below, seen from above
    for layer in range(n_layers - 2, -1, -1):
        r_a, t_a = reflect[..., layer, :, :, :], transmit[..., layer, :, :, :]
        stack = r_a + t_a @ np.linalg.solve(eye - stack @ r_a, stack @ t_a)
    face = fresnel_internal(mu, eta)
    entering = np.zeros(len(mu))
    entering[-1] = 1.0
    inside = np.linalg.solve(eye - stack * face[None, :], (stack @ entering)[..., None])[..., 0]  # upward, under the face
    return inside @ (1.0 - face)


_TABLE_ONE_MINUS_ALBEDO = np.logspace(-7.0, 0.0, 281)


@lru_cache(maxsize=8)
def _semi_infinite_table(eta: float):
    """Cubic spline of the semi-infinite total over u = log(1 - albedo), on ``_TABLE_ONE_MINUS_ALBEDO``."""
    from scipy.interpolate import CubicSpline

    albedo = 1.0 - _TABLE_ONE_MINUS_ALBEDO
    values = total_reflectance(
        np.repeat((1.0 - albedo)[:, None, None], 3, axis=2),
        np.repeat(albedo[:, None, None], 3, axis=2),
        np.full((len(albedo), 1), np.inf),
        eta,
    )[:, 0]
    return CubicSpline(np.log(_TABLE_ONE_MINUS_ALBEDO), values)


def semi_infinite_total(albedo, eta: float = 1.5) -> np.ndarray:
    """Total reflectance of a semi-infinite medium of reduced albedo ``albedo`` (any shape).

    Interpolated (cubic, in log(1 - albedo)) from :func:`total_reflectance` on
    281 albedos from 0 to 1 - 1e-7; between them it agrees with the direct
    solution to about 1e-6 up to albedo 0.999 and 3e-5 above (where the
    direct solution's own round-off is of that order). Above 1 - 1e-7 it
    follows the asymptote 1 - R ~ sqrt(1 - albedo) to R = 1 at albedo 1.
    """
    albedo = np.asarray(albedo, dtype=float)
    if np.any((albedo < 0) | (albedo > 1)):
        raise ValueError("albedo must lie in [0, 1]")
    spline = _semi_infinite_table(float(eta))
    smallest = _TABLE_ONE_MINUS_ALBEDO[0]
    one_minus = 1.0 - albedo
    inside = spline(np.log(np.clip(one_minus, smallest, 1.0)))
    end = float(spline(math.log(smallest)))
    return np.where(one_minus >= smallest, inside, 1.0 - (1.0 - end) * np.sqrt(np.clip(one_minus, 0.0, None) / smallest))
