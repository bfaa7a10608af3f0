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

Slab totals (:func:`slab_totals`, :func:`slab_totals_series`). The layered
diffusion model (:mod:`sssfab.optics`) adds slabs by their responses to a
collimated beam and to diffuse (Lambertian) light; this module gives those
responses at k = 0, per unit power entering: a Lambertian flux has the share
lambda_i = 2 mu_i w_i in bin i (sum 1), the beam is e_0. For an inner slab
(index-matched both sides) the responses are column sums of R e_0, T e_0,
R lambda, T lambda. For the top slab under the air face F, the light bouncing
between the slab and the face is summed: for the beam, the down-going light
under the face is x = (I - F R)^-1 e_0, giving R_beam = (1 - F)^T R x and
T x below; for diffuse light from below, the up-going light under the face is
u = (I - R F)^-1 T lambda, giving T_up = (1 - F)^T u and R_up = 1^T (R lambda
+ T F u). The never-scattered part of each (e^-tau of the beam; for diffuse
light sum_i lambda_i e^(-tau/mu_i), times (1 - F_i) out of the air face or
F_i e^(-tau/mu_i) back down) is returned apart, since the diffusion model
carries it as a delta at r = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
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
    reflect = scatter
    transmit = scatter + np.eye(len(mu)) * (1.0 - dtau[..., None, None] / mu[None, :])
    for step in range(int(doublings.max(initial=0))):
        active = (doublings > step)[..., None, None]
        new_reflect, new_transmit = _double(reflect, transmit)
        reflect = np.where(active, new_reflect, reflect)
        transmit = np.where(active, new_transmit, transmit)
    return reflect, transmit


def _double(reflect: np.ndarray, transmit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The matrices [..., n, n] of two copies of a symmetric layer, one over the other (module docstring)."""
    bounce = np.linalg.solve(np.eye(reflect.shape[-1]) - reflect @ reflect, transmit)  # (I - R R)^-1 T
    return reflect + transmit @ reflect @ bounce, transmit @ bounce


def _check_coefficients(sigma_a, sigma_s_prime, thickness):
    if np.any(sigma_a < 0) or np.any(sigma_s_prime < 0) or np.any(sigma_a + sigma_s_prime <= 0):
        raise ValueError("sigma_a and sigma_s_prime must be non-negative with a positive sum (mm^-1)")
    if np.any(~(thickness > 0)):
        raise ValueError("layer thicknesses must be positive (mm)")


def _optical_depth(sigma_t, albedo, thickness):
    """sigma_t d of layers [..., 3] of thickness [...] (mm); ``inf`` stands for a semi-infinite layer.

    A semi-infinite layer: 20 diffusion lengths 1 / sqrt(3 (1 - albedo)) deep (what comes back
    from below is then below e^-40), at least 50 and at most MAX_DEPTH optical depths (a
    conservative layer that deep still lets 1e-4 to 5e-4 through; above albedo 1 - 1e-6 the
    cap is reached). The doubling's round-off grows with the depth, to about 1e-5 at 1e4.
    """
    diffusion_length = 1.0 / np.sqrt(3.0 * np.maximum(1.0 - albedo, 1e-300))
    deep = np.clip(20.0 * diffusion_length, 50.0, MAX_DEPTH)
    finite = np.where(np.isinf(thickness), 1.0, thickness)[..., None]
    return np.where(np.isinf(thickness)[..., None], deep, sigma_t * finite)


def _layer_matrices(sigma_a, sigma_s_prime, thickness, eta: float):
    """Checked stacks and the reflection and transmission matrices [..., n_layers, 3, n, n] of their layers."""
    sigma_a = np.asarray(sigma_a, dtype=float)
    sigma_s_prime = np.asarray(sigma_s_prime, dtype=float)
    thickness = np.asarray(thickness, dtype=float)
    if sigma_a.shape != sigma_s_prime.shape or sigma_a.shape[-1] != 3 or thickness.shape != sigma_a.shape[:-1]:
        raise ValueError(
            f"sigma_a {sigma_a.shape} and sigma_s_prime {sigma_s_prime.shape} must be [..., n_layers, 3] "
            f"and thickness {thickness.shape} [..., n_layers]"
        )
    _check_coefficients(sigma_a, sigma_s_prime, thickness)
    mu, w = quadrature(float(eta))
    sigma_t = sigma_a + sigma_s_prime
    albedo = sigma_s_prime / sigma_t
    tau = _optical_depth(sigma_t, albedo, thickness)
    return tau, _layer(albedo, tau, mu, w)


def stack_total(reflect, transmit, eta: float) -> np.ndarray:
    """Total reflectance [..., 3] by the adding of the module docstring over layer matrices [..., n_layers, 3, n, n]
    (top first; as :func:`slab_matrices` gives them), then the air face."""
    mu, _ = quadrature(float(eta))
    n_layers = reflect.shape[-4]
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


SLAB_TABLE_CHAINS = 4
SLAB_TABLE_MM = 1e-4 * 2.0 ** (np.arange(SLAB_TABLE_CHAINS * 24) / SLAB_TABLE_CHAINS)
"""Thicknesses (mm; 1e-4 to 1.4e3, each 2^(1/4) times the one before) at which :func:`slab_matrices`
tabulates a material's layer matrices: four chains, each one doubling after another."""


@lru_cache(maxsize=64)
def _slab_table(sigma_a: tuple, sigma_s_prime: tuple, eta: float):
    """A cubic spline over log(thickness) of one material's layer matrices (R, T) [2, 3, n, n]."""
    from scipy.interpolate import CubicSpline

    _, matrices = _layer_matrices(np.broadcast_to(sigma_a, (SLAB_TABLE_CHAINS, 3)),
                                  np.broadcast_to(sigma_s_prime, (SLAB_TABLE_CHAINS, 3)),
                                  SLAB_TABLE_MM[:SLAB_TABLE_CHAINS], eta)  # the chains' first layers
    table = []
    for _ in range(len(SLAB_TABLE_MM) // SLAB_TABLE_CHAINS):
        table.append(np.stack(matrices, axis=1))  # [chains, 2, 3, n, n]
        matrices = _double(*matrices)
    return CubicSpline(np.log(SLAB_TABLE_MM), np.concatenate(table))


def slab_matrices(sigma_a, sigma_s_prime, thickness, eta: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Reflection and transmission matrices [..., 3, n, n] of layers of one material (sigma_a, sigma_s_prime [3],
    mm^-1) ``thickness`` [...] mm thick, interpolated (cubic in log thickness) from the doubling at
    :data:`SLAB_TABLE_MM`, which is made once per material; a layer thinner than the table's first is none
    (R = 0, T = I), one thicker than its last is an error."""
    thickness = np.asarray(thickness, dtype=float)
    if np.any(~(thickness <= SLAB_TABLE_MM[-1])) or np.any(thickness < 0):
        raise ValueError(f"layer thickness must lie in [0, {SLAB_TABLE_MM[-1]}] mm")
    sigma_a, sigma_s_prime = np.asarray(sigma_a, dtype=float), np.asarray(sigma_s_prime, dtype=float)
    _check_coefficients(sigma_a, sigma_s_prime, np.ones(1))
    spline = _slab_table(tuple(sigma_a.tolist()), tuple(sigma_s_prime.tolist()), float(eta))
    present = thickness >= SLAB_TABLE_MM[0]
    values = spline(np.log(np.where(present, thickness, SLAB_TABLE_MM[0])))
    none = np.stack([np.zeros(values.shape[-2:]), np.eye(values.shape[-1])])[:, None]  # R = 0, T = I
    values = np.where(present[..., None, None, None, None], values, none)
    return values[..., 0, :, :, :], values[..., 1, :, :, :]


def total_reflectance(sigma_a, sigma_s_prime, thickness, eta: float = 1.5) -> np.ndarray:
    """Total reflectance [..., 3] of a stack per unit power entering (Fresnel at entry not included).

    ``sigma_a``, ``sigma_s_prime``: [..., n_layers, 3] in mm^-1, top layer first;
    ``thickness``: [..., n_layers] in mm (``inf`` for a semi-infinite last layer).
    Leading axes are independent stacks.
    """
    _, (reflect, transmit) = _layer_matrices(sigma_a, sigma_s_prime, thickness, eta)
    return stack_total(reflect, transmit, eta)


def stack_totals(sigma_a, sigma_s_prime, thickness, eta: float = 1.5) -> tuple[list, np.ndarray]:
    """Each layer's k = 0 responses (the top one air-facing, :class:`SlabTotals` [3] each) and the stack's total
    reflectance [3], from one doubling per layer. Arguments as :func:`total_reflectance`, one stack. A lone
    semi-infinite layer is :func:`slab_totals`' table, as for the many pixels that are fitted by one."""
    if np.shape(thickness) == (1,) and np.isinf(thickness[0]):
        top = slab_totals(np.asarray(sigma_a, dtype=float)[0], np.asarray(sigma_s_prime, dtype=float)[0], np.inf,
                          eta, air_facing=True)
        return [top], top.r_beam
    tau, (reflect, transmit) = _layer_matrices(sigma_a, sigma_s_prime, thickness, eta)
    if tau.ndim != 2:
        raise ValueError(f"one stack [n_layers, 3] expected, got sigma_a of shape {np.shape(sigma_a)}")
    layers = [_responses(reflect[j], transmit[j], tau[j], eta, air_facing=j == 0) for j in range(len(tau))]
    return layers, stack_total(reflect, transmit, eta)


@dataclass(frozen=True)
class SlabTotals:
    """Responses at k = 0 of slabs, each [..., 3], per unit power entering (module docstring).

    Fields as :class:`sssfab.optics.SlabSpectra`: ``r_beam``, ``t_beam`` the
    scattered light of a normally incident beam, ``unscattered`` its part
    crossing unscattered; ``r_down``, ``t_down`` of diffuse light entering the
    top face, ``r_up``, ``t_up`` entering the bottom face (unscattered light
    included). ``t_down_direct``, ``r_up_direct``, ``t_up_direct``: the
    never-scattered parts of those.
    """

    r_beam: np.ndarray
    t_beam: np.ndarray
    unscattered: np.ndarray
    r_down: np.ndarray
    t_down: np.ndarray
    r_up: np.ndarray
    t_up: np.ndarray
    t_down_direct: np.ndarray
    r_up_direct: np.ndarray
    t_up_direct: np.ndarray


def _responses(reflect, transmit, tau, eta: float, air_facing: bool) -> SlabTotals:
    """Slab totals from reflection and transmission matrices [..., n, n] of optical depth tau [...]."""
    mu, w = quadrature(float(eta))
    lambertian = 2.0 * mu * w
    passing = np.exp(-tau[..., None] / mu)  # never-scattered transmission per bin
    beam = transmit[..., -1, -1]  # the beam bin receives no scattered light (weight 0): e^-tau
    diffuse_r, diffuse_t = reflect @ lambertian, transmit @ lambertian
    t_down_direct = passing @ lambertian
    fields = dict(unscattered=beam, r_down=diffuse_r.sum(-1), t_down=diffuse_t.sum(-1), t_down_direct=t_down_direct)
    if not air_facing:
        return SlabTotals(r_beam=reflect[..., :, -1].sum(-1), t_beam=transmit[..., :, -1].sum(-1) - beam,
                          r_up=fields["r_down"], t_up=fields["t_down"], r_up_direct=np.zeros_like(beam),
                          t_up_direct=t_down_direct, **fields)
    face = fresnel_internal(mu, eta)
    eye = np.eye(len(mu))
    down = np.linalg.solve(eye - face[:, None] * reflect, np.broadcast_to(eye[:, -1:], reflect.shape[:-1] + (1,)))
    up = np.linalg.solve(eye - reflect * face[None, :], diffuse_t[..., None])  # under the face
    return SlabTotals(
        r_beam=((1.0 - face) * (reflect @ down)[..., 0]).sum(-1), t_beam=(transmit @ down)[..., 0].sum(-1) - beam,
        r_up=(diffuse_r + (transmit @ (face[:, None] * up))[..., 0]).sum(-1), t_up=((1.0 - face) * up[..., 0]).sum(-1),
        r_up_direct=(passing**2 * face) @ lambertian, t_up_direct=(passing * (1.0 - face)) @ lambertian, **fields)


def slab_totals(sigma_a, sigma_s_prime, thickness, eta: float = 1.5, air_facing: bool = False,
                tabulated: bool = True) -> SlabTotals:
    """k = 0 responses of slabs: sigma_a, sigma_s_prime [..., 3] mm^-1, thickness [...] mm (``inf``: semi-infinite).

    The bottom face is index-matched; the top faces the air (``air_facing``) or is index-matched.
    Where every slab is semi-infinite (and ``tabulated``), the reflectances are interpolated from
    a table over the albedo (:func:`semi_infinite_total`), which is what mapping many pixels needs.
    """
    sigma_a, sigma_s_prime = np.asarray(sigma_a, dtype=float), np.asarray(sigma_s_prime, dtype=float)
    thickness = np.asarray(thickness, dtype=float)
    _check_coefficients(sigma_a, sigma_s_prime, thickness)
    mu, w = quadrature(float(eta))
    sigma_t = sigma_a + sigma_s_prime
    albedo = sigma_s_prime / sigma_t
    if tabulated and np.all(np.isinf(thickness)):
        table = _semi_infinite(albedo, eta)
        zero, diffuse = np.zeros_like(albedo), table[..., 2]
        return SlabTotals(r_beam=table[..., 0 if air_facing else 1], t_beam=zero, unscattered=zero, r_down=diffuse,
                          t_down=zero, r_up=diffuse, t_up=zero, t_down_direct=zero, r_up_direct=zero, t_up_direct=zero)
    tau = _optical_depth(sigma_t, albedo, np.broadcast_to(thickness, sigma_t.shape[:-1]))
    return _responses(*_layer(albedo, tau, mu, w), tau, eta, air_facing)


def slab_totals_series(sigma_a, sigma_s_prime, step_mm: float, n_steps: int, eta: float = 1.5):
    """k = 0 responses of slabs 1 .. n_steps steps of ``step_mm`` thick: (air-facing, inner), each [..., n_steps, 3].

    One step is made by doubling and each further step added to it (the adding
    of the module docstring), so the whole series costs about what one slab's
    doubling does. sigma_a, sigma_s_prime: [..., 3] mm^-1.
    """
    sigma_a, sigma_s_prime = np.asarray(sigma_a, dtype=float), np.asarray(sigma_s_prime, dtype=float)
    _check_coefficients(sigma_a, sigma_s_prime, np.asarray(step_mm, dtype=float))
    mu, w = quadrature(float(eta))
    sigma_t = sigma_a + sigma_s_prime
    albedo = sigma_s_prime / sigma_t
    step_r, step_t = _layer(albedo, sigma_t * step_mm, mu, w)
    eye = np.eye(len(mu))
    reflect, transmit = step_r, step_t
    series = []
    for steps in range(1, n_steps + 1):
        if steps > 1:  # the slab so far over one more step (both symmetric)
            reflect, transmit = (reflect + transmit @ np.linalg.solve(eye - step_r @ reflect, step_r @ transmit),
                                 step_t @ np.linalg.solve(eye - reflect @ step_r, transmit))
        tau = sigma_t * steps * step_mm
        series.append((_responses(reflect, transmit, tau, eta, True), _responses(reflect, transmit, tau, eta, False)))
    stacked = [SlabTotals(**{name: np.stack([getattr(entry[side], name) for entry in series], axis=-2)
                             for name in SlabTotals.__dataclass_fields__}) for side in (0, 1)]
    return stacked[0], stacked[1]


_TABLE_ONE_MINUS_ALBEDO = np.logspace(-7.0, 0.0, 281)


SEMI_INFINITE_KINDS = ("air_beam", "matched_beam", "matched_diffuse")
"""Tabulated semi-infinite reflectances: of the beam under the air face, of the beam and of diffuse
light under an index-matched face."""


@lru_cache(maxsize=8)
def _semi_infinite_table(eta: float):
    """Cubic splines of the semi-infinite reflectances (:data:`SEMI_INFINITE_KINDS`) over log(1 - albedo)."""
    from scipy.interpolate import CubicSpline

    albedo = 1.0 - _TABLE_ONE_MINUS_ALBEDO
    thickness = np.full(len(albedo), np.inf)
    air = slab_totals(1.0 - albedo[:, None], albedo[:, None], thickness, eta, air_facing=True, tabulated=False)
    matched = slab_totals(1.0 - albedo[:, None], albedo[:, None], thickness, eta, tabulated=False)
    values = np.stack([air.r_beam[:, 0], matched.r_beam[:, 0], matched.r_down[:, 0]], axis=-1)
    return CubicSpline(np.log(_TABLE_ONE_MINUS_ALBEDO), values)


def _semi_infinite(albedo, eta: float) -> np.ndarray:
    """The semi-infinite reflectances [..., 3 kinds] of reduced albedos (any shape), interpolated."""
    albedo = np.asarray(albedo, dtype=float)
    if np.any((albedo < 0) | (albedo > 1)):
        raise ValueError("albedo must lie in [0, 1]")
    spline = _semi_infinite_table(float(eta))
    smallest = _TABLE_ONE_MINUS_ALBEDO[0]
    one_minus = (1.0 - albedo)[..., None]
    inside = spline(np.log(np.clip(one_minus[..., 0], smallest, 1.0)))
    end = spline(math.log(smallest))
    return np.where(one_minus >= smallest, inside, 1.0 - (1.0 - end) * np.sqrt(np.clip(one_minus, 0.0, None) / smallest))


def semi_infinite_total(albedo, eta: float = 1.5) -> np.ndarray:
    """Total reflectance of a semi-infinite medium of reduced albedo ``albedo`` (any shape) under the air face.

    Interpolated (cubic, in log(1 - albedo)) from :func:`slab_totals` on
    281 albedos from 0 to 1 - 1e-7; between them it agrees with the direct
    solution to about 1e-6 up to albedo 0.999 and 3e-5 above (where the
    direct solution's own round-off is of that order). Above 1 - 1e-7 it
    follows the asymptote 1 - R ~ sqrt(1 - albedo) to R = 1 at albedo 1.
    """
    return _semi_infinite(albedo, eta)[..., 0]


def semi_infinite_slope(albedo, eta: float = 1.5) -> np.ndarray:
    """d/d albedo of :func:`semi_infinite_total` (any shape; infinite at albedo 1, like the asymptote's)."""
    albedo = np.asarray(albedo, dtype=float)
    if np.any((albedo < 0) | (albedo > 1)):
        raise ValueError("albedo must lie in [0, 1]")
    spline = _semi_infinite_table(float(eta))
    smallest = _TABLE_ONE_MINUS_ALBEDO[0]
    one_minus = 1.0 - albedo
    with np.errstate(divide="ignore"):
        inside = -spline(np.log(np.clip(one_minus, smallest, 1.0)), 1)[..., 0] / np.maximum(one_minus, smallest)
        end = float(spline(math.log(smallest))[0])
        asymptote = (1.0 - end) / (2.0 * np.sqrt(np.clip(one_minus, 0.0, None) * smallest))
    return np.where(one_minus >= smallest, inside, asymptote)
