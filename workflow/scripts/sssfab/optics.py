"""Diffusion optics of homogeneous and layered slabs.

Conventions (used by the whole package):

* lengths in mm, coefficients in mm^-1, reflectance profiles R(r) in mm^-2
  (flux leaving the top surface at distance r from a normally incident pencil
  beam, per unit power *entering* the medium: the Fresnel loss at entry is not
  included);
* depth z grows downward from the top (viewed) surface, layers are listed top
  first, RGB is always the last axis;
* all layers share one refractive index ``eta`` (the paper, Sec. 5: the basis
  materials have eta of about 1.5 and the mismatch between layers is ignored),
  so inner interfaces and the black backing below the last finite layer are
  index matched, and only the top surface (material/air) reflects internally.

Model. Each layer is a slab with a single isotropic point source in the
diffusion approximation, the boundaries treated by extrapolated boundary
conditions (phi = 0 at a distance z_b = 2 A D outside each face, with
A = (1 + 3 C_2)/(1 - 2 C_1) for the air side and A = 1 for an index-matched
side; :func:`boundary_coefficient`). The image series of this problem is the multipole of Donner and Jensen
(2005); in the 2D Fourier (Hankel) domain of the lateral offset its sum is the
closed-form Green's function of a 1D two-point problem, which is what this
module evaluates (no truncation of the image series):

    -D phi'' + D beta^2 phi = s delta(z - z_s),   beta^2 = sigma_tr^2 + k^2,
    phi(-z_b0) = 0,   phi(d + z_b1) = 0.

With u = z + z_b0, L = d + z_b0 + z_b1 and u_s = z_s + z_b0 the reflected flux
D dphi/dz at z = 0 and the transmitted flux -D dphi/dz at z = d are

    R^(k) = s cosh(beta z_b0) sinh(beta (L - u_s)) / sinh(beta L)
    T^(k) = s cosh(beta z_b1) sinh(beta u_s)       / sinh(beta L).

For d -> inf, R^ = (s/2)(exp(-beta z_s) + exp(-beta (z_s + 2 z_b0))), whose
inverse transform is exactly the dipole of Jensen et al. (2001) when
z_s = 1/sigma_t' and s = alpha' (using FT_2D[z (1 + sigma d) e^{-sigma d} / d^3]
= 2 pi sign(z) e^{-|z| beta}).

Sources. The light entering a slab is replaced by a point source at the mean
depth of its first interaction *within* the slab, of strength alpha' times the
fraction that interacts there; the fraction crossing unscattered is carried on
as such (a delta at r = 0, constant in k). Two kinds of light enter a slab:

* the collimated, normally incident beam (from the air into the top layer,
  and its unscattered remainder into the layers below): first interactions
  at density sigma_t' e^{-sigma_t' z}, so with tau = sigma_t' d
  z_s = 1/sigma_t' - d e^{-tau} / (1 - e^{-tau}), s = alpha' (1 - e^{-tau}),
  unscattered e^{-tau}; for a thick slab the dipole's z_r = 1/sigma_t';
* diffuse light (what crosses an inner face, up or down): for a Lambertian
  flux the first interactions lie at density 2 sigma_t' E_2(sigma_t' z)
  (E_n the exponential integrals), so
  z_s = (2/sigma_t') (1/3 - E_4(tau) - tau E_3(tau)) / (1 - 2 E_3(tau)),
  s = alpha' (1 - 2 E_3(tau)), unscattered 2 E_3(tau); for a thick slab
  z_s = 2 / (3 sigma_t').

Diffuse light that crosses the top layer unscattered from below meets the air
face and is reflected back with F = (A - 1)/(A + 1). That this is the right value follows
from a vanishing top film over a semi-infinite base, which must give the base's
own reflectance with an air face. With the film's unscattered light reflected
with F and the rest leaving, adding gives R = (1 - F) R_c / (1 - F R_d), where
R_c and R_d are the base's beam and diffuse reflectances under an
index-matched face. With x = sqrt(3 (1 - alpha')) and, to first order in x,
1 - R = x sigma_t' (z_s + z_b) for a source at z_s under an extrapolation
distance z_b: 1 - R_c = 5x/3, 1 - R_d = 4x/3, and the base with an air face has
1 - R = x (3 + 2A)/3. Then 1 - R = x (5/3 + (4/3) F / (1 - F)) requires
F / (1 - F) = (A - 1)/2, i.e. F = (A - 1)/(A + 1) (the classical
A = (1 + F_dr)/(1 - F_dr) makes this F_dr, the mean Fresnel reflectance of Lambertian light).

Adding layers (paper Eq. 6, Donner and Jensen 2005, Kubelka-Munk in the
frequency domain). A base (the layers below an inner face) is described by
two reflectances, R_c for the collimated beam and R_d for diffuse light.
Going up from the black backing (R_c = R_d = 0),

    M   = T_j^up / (1 - R_j^up R_d'),
    R_c = R_j^beam + (T_j^beam R_d' + U_j R_c') M,
    R_d = R_j^down + T_j^down R_d' M,

where R_j^beam, T_j^beam are layer j's scattered reflectance and
transmittance of the beam and U_j its unscattered transmission, R_j^down,
T_j^down those of diffuse light from above and R_j^up, T_j^up of diffuse
light from below, each computed with the layer's own boundary conditions (for
the top layer lit from below the source lies near the index-matched face and
the air face is on the far side). The stack's reflectance is the top layer's
R_c.

Totals from radiative transfer. Diffusion's slab responses are poor where a
layer is thin or absorbing (at reduced albedo 0.9 to 0.999 and 0.3 to 4 mm its
totals are 10 to 25 percent off adding-doubling, which agrees with Monte
Carlo). Eq. 6 at k = 0 only combines the slabs' k = 0 responses, so each
response is taken from radiative transfer there (:func:`sssfab.transport.slab_totals`):
a response X(k) = X_u + X_s(k) is split into its never-scattered part X_u
(e^-tau of the beam, a delta at r = 0 and so constant in k) and the scattered
part X_s, and X_s keeps diffusion's shape, scaled by (X^RT - X_u^RT) / X_s(0),
with X_u from radiative transfer too. Then every slab term of Eq. 6 is exact
at k = 0 and the k > 0 shapes are diffusion's. What remains at k = 0 is the
closure of the adding: Eq. 6 treats the light crossing an inner face as
Lambertian, where radiative transfer carries its angular distribution. On
random stacks (2 to 6 layers of 0.3 to 4 mm, reduced albedo 0.9 to 0.999,
sigma_s' 0.9 to 3.7 mm^-1) the stack's total is then within about 1 percent
of adding-doubling (:func:`sssfab.transport.total_reflectance`), most of it
at the air face, whose total internal reflection depends on that angular
distribution (with an index-matched top it is within 0.5 percent); stacks of
several layers of 0.1 to 0.2 mm reach 1.2 percent. That is what the gamut
adds (its search needs no more). A stack's own spectrum
(:func:`layered_spectrum`, ``exact_total``) is then scaled by the ratio of the
stack's total of radiative transfer to the adding's k = 0 value, a factor
within those percent of 1, so that its total is exact and its shape is the
adding's.

The classical rule (``rule="classical"``) uses the beam's R and T for all
light, from above and from below; it is kept for comparison, since Monte Carlo
shows that it over-predicts stacks whose top layer faces air.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft
import scipy.integrate
import scipy.interpolate
import scipy.special

from . import transport

CHANNELS = 3


def diffuse_fresnel_reflectance(eta: float) -> float:
    """Average diffuse Fresnel reflectance F_dr inside a medium of relative index eta.

    Polynomial fit of Egan and Hilgeman as used by Jensen et al. (2001), Eq. 5.
    """
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta


def lambertian_boundary_coefficient(eta: float) -> float:
    """A = (1 + F_dr) / (1 - F_dr): the boundary of Jensen et al. (2001), whose returning current is F_dr times
    the outgoing one (the reflection weighted by a Lambertian radiance; :func:`boundary_coefficient`)."""
    f_dr = diffuse_fresnel_reflectance(eta)
    return (1.0 + f_dr) / (1.0 - f_dr)


@lru_cache(maxsize=8)
def fresnel_moments(eta: float) -> tuple[float, float]:
    """(C_1, C_2), C_n = int_0^1 F(mu) mu^n dmu: the angular moments of the internal Fresnel reflectance F
    (:func:`sssfab.transport.fresnel_internal`) of a medium of relative index eta."""
    mu_c = math.sqrt(1.0 - 1.0 / eta**2) if eta > 1.0 else 0.0

    def moment(n):
        return scipy.integrate.quad(lambda mu: float(transport.fresnel_internal(mu, eta)) * mu**n, 0.0, 1.0,
                                    points=[mu_c] if eta > 1.0 else None, limit=200, epsabs=1e-13)[0]

    return moment(1), moment(2)


def boundary_coefficient(eta: float) -> float:
    """A of the material/air boundary (paper's c, Eq. 8): z_b = 2 A D, A = (1 + 3 C_2) / (1 - 2 C_1).

    C_n are the angular moments of the internal Fresnel reflectance
    (:func:`fresnel_moments`). With
    the diffusion (P1) radiance L = (phi + 3 E . w) / (4 pi) at the face (E
    the flux, E_n its outward component) the currents towards and away from
    the face are J+ = phi/4 + E_n/2 and J- = phi/4 - E_n/2, and the light
    coming back is the reflection of the outgoing radiance,
    J- = 2 pi int F(mu) L(mu) mu dmu = phi C_1 / 2 + 3 E_n C_2 / 2; so
    phi (1 - 2 C_1) = 2 E_n (1 + 3 C_2) = -2 D (1 + 3 C_2) dphi/dn, which
    is phi = -2 A D dphi/dn (Aronson 1995; d'Eon and Irving 2011). Weighting
    the reflection by a Lambertian outgoing radiance instead (J- = F_dr J+)
    gives the A of Jensen et al. (2001), :func:`lambertian_boundary_coefficient`:
    3.96 at eta = 1.5 against 3.63 here. With this A the layered profiles over
    [0.5 mm, 3 / sigma_tr] are nearer Monte Carlo on every reference stack
    (tests/test_optics_montecarlo.py); with that one the rule of this module
    was behind the classical rule on 4 of 20.
    """
    c_1, c_2 = fresnel_moments(eta)
    return (1.0 + 3.0 * c_2) / (1.0 - 2.0 * c_1)


def _coefficients(sigma_a, sigma_s_prime):
    sigma_a = np.asarray(sigma_a, dtype=float)
    sigma_s_prime = np.asarray(sigma_s_prime, dtype=float)
    if np.any(sigma_a < 0) or np.any(sigma_s_prime < 0):
        raise ValueError("sigma_a and sigma_s_prime must be non-negative (mm^-1)")
    sigma_t = sigma_a + sigma_s_prime
    if np.any(sigma_t <= 0):
        raise ValueError("sigma_a + sigma_s_prime must be positive (mm^-1)")
    albedo = sigma_s_prime / sigma_t
    diffusion = 1.0 / (3.0 * sigma_t)
    sigma_tr = np.sqrt(3.0 * sigma_a * sigma_t)
    return sigma_t, albedo, diffusion, sigma_tr


def dipole_profile(sigma_a, sigma_s_prime, r, eta: float = 1.5) -> np.ndarray:
    """Dipole R_d(r) of a semi-infinite medium, Jensen et al. (2001), Eq. 4, with the A of :func:`boundary_coefficient`.

    sigma_a, sigma_s_prime: [..., 3] mm^-1 (any shape: elementwise); r: [n_r] mm. Returns
    [n_r, ..., 3] in mm^-2 per unit power entering the medium.
    """
    sigma_t, albedo, diffusion, sigma_tr = _coefficients(sigma_a, sigma_s_prime)
    r = np.asarray(r, dtype=float)
    r = r.reshape(r.shape + (1,) * sigma_t.ndim)
    z_r = 1.0 / sigma_t
    z_v = z_r + 4.0 * boundary_coefficient(eta) * diffusion
    d_r = np.sqrt(r**2 + z_r**2)
    d_v = np.sqrt(r**2 + z_v**2)
    return albedo / (4.0 * np.pi) * (
        z_r * (1.0 + sigma_tr * d_r) * np.exp(-sigma_tr * d_r) / d_r**3
        + z_v * (1.0 + sigma_tr * d_v) * np.exp(-sigma_tr * d_v) / d_v**3
    )


def dipole_total_reflectance(sigma_a, sigma_s_prime, eta: float = 1.5) -> np.ndarray:
    """Integral of the dipole over the plane, Jensen et al. (2001): [3], dimensionless."""
    sigma_t, albedo, _, _ = _coefficients(sigma_a, sigma_s_prime)
    root = np.sqrt(3.0 * (1.0 - albedo))
    return 0.5 * albedo * (1.0 + np.exp(-4.0 / 3.0 * boundary_coefficient(eta) * root)) * np.exp(-root)


def semi_infinite_profile(sigma_a, sigma_s_prime, r, eta: float = 1.5) -> np.ndarray:
    """R(r) [n_r, ..., 3] (mm^-2 per unit power entering) of a semi-infinite block, in closed form.

    The dipole (:func:`dipole_profile`) times the ratio of the semi-infinite
    total of radiative transfer (:func:`sssfab.transport.semi_infinite_total`)
    to the dipole's own total: the dipole's shape with the exact total, which
    is :func:`layered_profile` of one semi-infinite layer (module docstring).
    sigma_a, sigma_s_prime: [..., 3] mm^-1 (elementwise); r: [n_r] mm.
    """
    sigma_a, sigma_s_prime = np.asarray(sigma_a, float), np.asarray(sigma_s_prime, float)
    albedo = sigma_s_prime / (sigma_a + sigma_s_prime)
    level = transport.semi_infinite_total(albedo, eta) / dipole_total_reflectance(sigma_a, sigma_s_prime, eta)
    return dipole_profile(sigma_a, sigma_s_prime, r, eta) * level


@dataclass(frozen=True)
class SlabSpectra:
    """Frequency-domain response of one slab, each [..., n_k, 3] (dimensionless).

    ``r_beam``/``t_beam``: scattered light reflected and transmitted of a
    normally incident collimated beam entering the top face, ``unscattered``
    the part of the beam crossing it unscattered; ``r_down``/``t_down``: the
    same (unscattered part included) for diffuse light entering the top face;
    ``r_up``/``t_up``: for diffuse light entering the bottom face.
    """

    r_beam: np.ndarray
    t_beam: np.ndarray
    unscattered: np.ndarray
    r_down: np.ndarray
    t_down: np.ndarray
    r_up: np.ndarray
    t_up: np.ndarray


def _beam_source(sigma_t, albedo, thickness):
    """Depth (mm), strength and unscattered transmission of a collimated beam's point source."""
    with np.errstate(over="ignore", invalid="ignore"):
        tau = sigma_t * thickness
        unscattered = np.exp(-tau)
        finite = np.isfinite(tau)
        # d e^{-tau} / (1 - e^{-tau}) = d / expm1(tau); -> 0 for a thick slab.
        shift = np.where(finite, thickness / np.expm1(np.where(finite, tau, 1.0)), 0.0)
    depth = 1.0 / sigma_t - shift
    strength = albedo * (1.0 - unscattered)
    return depth, strength, unscattered


def _diffuse_source(sigma_t, albedo, thickness):
    """Depth (mm), strength and unscattered transmission of diffuse (Lambertian) light's point source."""
    tau = sigma_t * thickness
    finite = np.isfinite(tau)
    tau_f = np.where(finite, tau, 0.0)
    e3 = np.where(finite, scipy.special.expn(3, tau_f), 0.0)
    e4 = np.where(finite, scipy.special.expn(4, tau_f), 0.0)
    unscattered = 2.0 * e3
    depth = 2.0 * (1.0 / 3.0 - e4 - tau_f * e3) / (1.0 - unscattered) / sigma_t
    return depth, albedo * (1.0 - unscattered), unscattered


def _ratio(beta, numerator_length, total_length):
    """(1 - e^{-2 beta a}) / (1 - e^{-2 beta L}), stable for large beta L and for beta -> 0."""
    beta = np.maximum(beta, 1e-300)
    with np.errstate(invalid="ignore"):
        ratio = np.expm1(-2.0 * beta * numerator_length) / np.expm1(-2.0 * beta * total_length)
    return np.where(np.isfinite(total_length), ratio, 1.0)


def _one_sided(beta, depth, strength, thickness, zb_near, zb_far):
    """R^ and T^ of a slab lit from the side with extrapolation distance zb_near."""
    total = thickness + zb_near + zb_far
    near = depth + zb_near  # source distance from the near extrapolated boundary
    with np.errstate(over="ignore", invalid="ignore"):
        reflect = 0.5 * strength * (np.exp(-beta * depth) + np.exp(-beta * (depth + 2.0 * zb_near)))
        reflect = reflect * _ratio(beta, total - near, total)
        far = thickness - depth
        transmit = 0.5 * strength * (np.exp(-beta * far) + np.exp(-beta * (far + 2.0 * zb_far)))
        transmit = np.where(np.isfinite(total), transmit * _ratio(beta, near, total), 0.0)
    return reflect, transmit


def _scaled(scattered, direct, total):
    """direct + scattered(k) rescaled so that its k = 0 value (index 0 of axis -2) makes ``total`` [..., 3]."""
    at_zero = scattered[..., :1, :]
    target = np.maximum(total - direct, 0.0)[..., None, :]
    ratio = np.where(at_zero > 1e-12, target / np.maximum(at_zero, 1e-300), 1.0)
    return direct[..., None, :] + scattered[..., 1:, :] * ratio


def slab_spectra(sigma_a, sigma_s_prime, thickness, k, a_top: float, totals=None) -> SlabSpectra:
    """Frequency-domain responses of slabs whose bottom face is index-matched (module docstring).

    Diffuse light from below that crosses unscattered to an air face (a_top > 1)
    is reflected back with F = (A - 1)/(A + 1) and then responds as diffuse light entering
    the top face; that light is accounted for once.

    sigma_a, sigma_s_prime: [..., 3] mm^-1; thickness: [...] mm (may be inf);
    k: [n_k] spatial frequency in rad/mm; a_top: boundary coefficient A of the
    top face (1 where it is index-matched). ``totals``: the slabs' k = 0
    responses from radiative transfer (:class:`sssfab.transport.SlabTotals`,
    for the same top face); each response is then its never-scattered part
    from there plus diffusion's scattered part, scaled to make that total.
    None keeps diffusion's own totals. Returns arrays [..., n_k, 3].
    """
    sigma_t, albedo, diffusion, sigma_tr = _coefficients(sigma_a, sigma_s_prime)
    thickness = np.asarray(thickness, dtype=float)[..., None]
    expand = (Ellipsis, None, slice(None))
    k = np.concatenate([[0.0], np.asarray(k, dtype=float)])  # k = 0 first: what ``totals`` rescales
    beta = np.sqrt(sigma_tr[expand] ** 2 + k[:, None] ** 2)
    th = thickness[expand]
    zb_top, zb_bottom = 2.0 * a_top * diffusion[expand], 2.0 * diffusion[expand]
    depth, strength, unscattered = (x[expand] for x in _beam_source(sigma_t, albedo, thickness))
    r_beam, t_beam = _one_sided(beta, depth, strength, th, zb_top, zb_bottom)
    depth, strength, through = (x[expand] for x in _diffuse_source(sigma_t, albedo, thickness))
    r_down, t_down = _one_sided(beta, depth, strength, th, zb_top, zb_bottom)
    r_up, t_up = _one_sided(beta, depth, strength, th, zb_bottom, zb_top)
    face = (a_top - 1.0) / (a_top + 1.0)  # the face's F (module docstring)
    scattered = dict(r_beam=r_beam, t_beam=t_beam, r_down=r_down, t_down=t_down,
                     r_up=r_up + face * through * t_down, t_up=t_up + face * through * r_down)
    direct = dict(r_beam=0.0, t_beam=0.0, r_down=0.0, t_down=through,
                  r_up=face * through**2, t_up=(1.0 - face) * through)
    shape = beta.shape[:-2] + (len(k) - 1, CHANNELS)
    if totals is None:
        spectra = {name: np.broadcast_to(scattered[name][..., 1:, :] + direct[name], shape) for name in scattered}
        unscattered = np.broadcast_to(unscattered, shape)
    else:
        own_direct = dict(r_beam=0.0, t_beam=0.0, r_down=0.0, t_down=totals.t_down_direct,
                          r_up=totals.r_up_direct, t_up=totals.t_up_direct)
        spectra = {name: _scaled(scattered[name], np.broadcast_to(own_direct[name], totals.r_beam.shape),
                                 getattr(totals, name)) for name in scattered}
        unscattered = np.broadcast_to(totals.unscattered[..., None, :], shape)
    return SlabSpectra(unscattered=unscattered, **spectra)


def slab_responses(sigma_a, sigma_s_prime, thickness, k, eta: float = 1.5, air_facing: bool = False) -> SlabSpectra:
    """:func:`slab_spectra` with the k = 0 totals of radiative transfer (:func:`sssfab.transport.slab_totals`)."""
    totals = transport.slab_totals(sigma_a, sigma_s_prime, thickness, eta, air_facing)
    return slab_spectra(sigma_a, sigma_s_prime, thickness, k, boundary_coefficient(eta) if air_facing else 1.0,
                        totals)


ADDING_TERMS = ("r_beam", "beam_through", "unscattered_through", "r_up", "r_down", "diffuse_through")
"""Axis -3 of :func:`adding_terms`; an air-facing layer needs only the first four."""


def adding_terms(layer: SlabSpectra) -> np.ndarray:
    """What Eq. 6 needs of a layer, packed [..., 6, n_k, 3] in the order of :data:`ADDING_TERMS`.

    The transmissions enter the adding only as products with T^up (module
    docstring): R^beam, T^beam T^up, U T^up, R^up, R^down, T^down T^up.
    """
    return np.stack([
        layer.r_beam, layer.t_beam * layer.t_up, layer.unscattered * layer.t_up,
        layer.r_up, layer.r_down, layer.t_down * layer.t_up,
    ], axis=-3)


def add_layer(terms: np.ndarray, below: np.ndarray | None = None, air_facing: bool = False) -> np.ndarray:
    """Eq. 6: a layer (its :func:`adding_terms`) over a base of reflectances ``below`` [..., 2, n_k, 3].

    ``below`` holds the base's (beam, diffuse) reflectances, None the black
    backing. Returns the same pair for the new base, or, with ``air_facing``,
    the stack's reflectance of the beam [..., n_k, 3]. Evaluated in place: the
    gamut calls this for millions of layouts.
    """
    if below is None:
        return terms[..., 0, :, :] if air_facing else terms[..., [0, 4], :, :]
    beam, diffuse = below[..., 0, :, :], below[..., 1, :, :]
    echo = np.multiply(terms[..., 3, :, :], diffuse)  # 1 / (1 - R^up R_d'): light bouncing between layer and base
    np.subtract(1.0, echo, out=echo)
    np.reciprocal(echo, out=echo)
    shape = np.broadcast_shapes(echo.shape, beam.shape, terms.shape[:-3] + terms.shape[-2:])
    result = np.empty(shape if air_facing else shape[:-2] + (2,) + shape[-2:])
    r_beam = result if air_facing else result[..., 0, :, :]
    np.multiply(terms[..., 1, :, :], diffuse, out=r_beam)
    r_beam += terms[..., 2, :, :] * beam
    r_beam *= echo
    r_beam += terms[..., 0, :, :]
    if not air_facing:
        r_diffuse = result[..., 1, :, :]
        np.multiply(terms[..., 5, :, :], diffuse, out=r_diffuse)
        r_diffuse *= echo
        r_diffuse += terms[..., 4, :, :]
    return result


def _classical_over(layer: SlabSpectra, below: np.ndarray) -> np.ndarray:
    """The classical adding rule: the beam's R and T for light from both sides."""
    transmit = layer.t_beam + layer.unscattered
    return layer.r_beam + transmit**2 * below / (1.0 - layer.r_beam * below)


def _validate_stack(sigma_a, sigma_s_prime, thickness):
    sigma_a = np.atleast_2d(np.asarray(sigma_a, dtype=float))
    sigma_s_prime = np.atleast_2d(np.asarray(sigma_s_prime, dtype=float))
    thickness = np.atleast_1d(np.asarray(thickness, dtype=float))
    n_layers = thickness.shape[0]
    if sigma_a.shape != (n_layers, CHANNELS) or sigma_s_prime.shape != (n_layers, CHANNELS):
        raise ValueError(
            f"sigma_a {sigma_a.shape} and sigma_s_prime {sigma_s_prime.shape} must be "
            f"[n_layers={n_layers}, 3] to match thickness {thickness.shape}"
        )
    if np.any(~(thickness > 0)) or np.any(np.isinf(thickness[:-1])):
        raise ValueError(f"thickness must be positive and finite except the last (mm), got {thickness}")
    return sigma_a, sigma_s_prime, thickness


def layered_spectrum(sigma_a, sigma_s_prime, thickness, k, eta: float = 1.5, rule: str = "directional",
                     exact_total: bool = True):
    """Frequency-domain reflectance R^(k) of a layer stack: [n_k, 3].

    Arguments as :func:`layered_profile`; k in rad/mm. With the directional rule
    and ``exact_total``, the adding's spectrum is scaled to the stack's total of
    radiative transfer (module docstring); without, it is what the gamut adds.
    """
    sigma_a, sigma_s_prime, thickness = _validate_stack(sigma_a, sigma_s_prime, thickness)
    if rule not in ("directional", "classical"):
        raise ValueError(f"unknown adding rule {rule!r}; expected 'directional' or 'classical'")
    k = np.asarray(k, dtype=float)
    if rule == "classical":
        a_air = boundary_coefficient(eta)
        below = np.zeros((len(k), CHANNELS))
        for j in range(len(thickness) - 1, -1, -1):
            layer = slab_spectra(sigma_a[j], sigma_s_prime[j], thickness[j], k, a_air if j == 0 else 1.0)
            below = _classical_over(layer, below)
        return below
    totals, stack_total = transport.stack_totals(sigma_a, sigma_s_prime, thickness, eta)
    k_all = np.concatenate([[0.0], k])  # k = 0 first, for the scaling to the stack's total
    below = None
    for j in range(len(thickness) - 1, -1, -1):
        a_top = boundary_coefficient(eta) if j == 0 else 1.0
        layer = slab_spectra(sigma_a[j], sigma_s_prime[j], thickness[j], k_all, a_top, totals[j])
        below = add_layer(adding_terms(layer), below, air_facing=j == 0)
    return below[1:] * (stack_total / below[0] if exact_total else 1.0)


@dataclass(frozen=True)
class HankelGrid:
    """Log-spaced grids for the 2D radial Fourier transform by FFTLog (scipy.fft.fht).

    The transform pair is F(k) = 2 pi int f(r) J0(k r) r dr and
    f(r) = 1/(2 pi) int F(k) J0(k r) k dk.
    """

    k: np.ndarray
    r: np.ndarray
    dln: float
    offset: float

    @classmethod
    def create(cls, r_min: float = 1e-4, r_max: float = 1e9, n: int = 8192) -> "HankelGrid":
        dln = np.log(r_max / r_min) / (n - 1)
        r = r_min * np.exp(dln * np.arange(n))
        r_centre = np.sqrt(r_min * r_max)
        # k_c r_c = exp(offset): start from k_c = 1 / r_c, nudged to FFTLog's low-ringing value.
        offset = scipy.fft.fhtoffset(dln, mu=0.0, initial=0.0)
        k_centre = np.exp(offset) / r_centre
        k = k_centre * np.exp(dln * (np.arange(n) - (n - 1) / 2))
        return cls(k=k, r=r, dln=dln, offset=offset)

    def to_space(self, spectrum: np.ndarray) -> np.ndarray:
        """f(r) on ``self.r`` from F(k) on ``self.k`` ([n, ...] arrays)."""
        # f(r) = 1/(2 pi r) int [F(k) k] J0(k r) r dk, and fht computes int a(k) J0(k r) r dk.
        moved = np.moveaxis(spectrum * self.k.reshape((-1,) + (1,) * (spectrum.ndim - 1)), 0, -1)
        out = scipy.fft.ifht(moved, self.dln, mu=0.0, offset=self.offset)
        return np.moveaxis(out, -1, 0) / (2.0 * np.pi) / self.r.reshape((-1,) + (1,) * (spectrum.ndim - 1))


_HANKEL = HankelGrid.create()


def spectrum_to_profile(spectrum_fn, r, grid: HankelGrid = _HANKEL) -> np.ndarray:
    """Profile [n_r, 3] on ``r`` (mm) of a spectrum given as a function of k (rad/mm)."""
    r = np.asarray(r, dtype=float)
    if np.any(r < 0) or np.any(~np.isfinite(r)):
        raise ValueError("radii must be finite and non-negative (mm)")
    profile = grid.to_space(spectrum_fn(grid.k))
    inside = (grid.r >= 1e-3) & (grid.r <= 1e3)
    # Interpolate log|R| over log r; below 1e-3 mm the profile is flat at the scale of any pixel.
    spline = scipy.interpolate.CubicSpline(np.log(grid.r[inside]), profile[inside], axis=0)
    return spline(np.log(np.clip(r, 1e-3, 1e3)))


def layered_profile(sigma_a, sigma_s_prime, thickness, r, eta: float = 1.5, rule: str = "directional",
                    exact_total: bool = True):
    """Diffuse reflectance profile R(r) of a stack of layers.

    sigma_a, sigma_s_prime: [n_layers, 3] in mm^-1, top layer first; thickness:
    [n_layers] in mm, the last may be ``inf`` (semi-infinite); r: [n_r] in mm.
    Returns R(r) as [n_r, 3] in mm^-2 per unit power entering the medium
    (Fresnel transmission at entry not included), with air above and a black,
    index-matched backing below the last finite layer. ``rule`` and
    ``exact_total``: as :func:`layered_spectrum`.
    """
    sigma_a, sigma_s_prime, thickness = _validate_stack(sigma_a, sigma_s_prime, thickness)
    return spectrum_to_profile(
        lambda k: layered_spectrum(sigma_a, sigma_s_prime, thickness, k, eta, rule, exact_total), r
    )


def layered_total_reflectance(sigma_a, sigma_s_prime, thickness, eta: float = 1.5, rule: str = "directional",
                              exact_total: bool = True):
    """Total diffuse reflectance [3] of a stack (the k = 0 value of its spectrum, :func:`layered_spectrum`)."""
    return layered_spectrum(sigma_a, sigma_s_prime, thickness, np.zeros(1), eta, rule, exact_total)[0]
