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
A = (1 + F_dr)/(1 - F_dr) for the air side and A = 1 for an index-matched
side). The image series of this problem is the multipole of Donner and Jensen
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

Thin layers. For a slab thinner than a few transport mean free paths the point
source at z_r = 1/sigma_t' would lie near or below the bottom face. We place
the source at the mean depth of the first interaction *within* the slab,
z_s = 1/sigma_t' - d e^{-sigma_t' d} / (1 - e^{-sigma_t' d}), with strength
s = alpha' (1 - e^{-sigma_t' d}), and add the unscattered (ballistic) part
e^{-sigma_t' d} to the transmission (a delta at r = 0, constant in k). Both
reduce to the dipole's values for a thick slab.

Unscattered light meeting the air face from inside is partly reflected back
(:func:`unscattered_internal_reflectance`, derived there).

Adding layers (paper Eq. 6, Donner and Jensen 2005, Kubelka-Munk in the
frequency domain). Going up from the backing,

    R_stack_j = R_j + T_j^down T_j^up R_stack_{j+1} / (1 - R_j^up R_stack_{j+1}),

where R_j^up and T_j^up are layer j's reflectance and transmittance for light
arriving *from below*, computed with its own boundary conditions (for the top
layer the source then sits near the index-matched face and the air face is on
the far side). The classical rule uses the from-above R_j and T_j for light
from below too; it is kept (``rule="classical"``) for comparison, since Monte
Carlo shows it over-predicts stacks whose top layer faces air.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
import scipy.interpolate

CHANNELS = 3


def diffuse_fresnel_reflectance(eta: float) -> float:
    """Average diffuse Fresnel reflectance F_dr inside a medium of relative index eta.

    Polynomial fit of Egan and Hilgeman as used by Jensen et al. (2001), Eq. 5.
    """
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta


def boundary_coefficient(eta: float) -> float:
    """A = (1 + F_dr) / (1 - F_dr) of the material/air boundary (paper's c, Eq. 8)."""
    f_dr = diffuse_fresnel_reflectance(eta)
    return (1.0 + f_dr) / (1.0 - f_dr)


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
    """Classical dipole R_d(r) of a semi-infinite medium, Jensen et al. (2001), Eq. 4.

    sigma_a, sigma_s_prime: [3] mm^-1; r: [n_r] mm. Returns [n_r, 3] in mm^-2 per
    unit power entering the medium.
    """
    sigma_t, albedo, diffusion, sigma_tr = _coefficients(sigma_a, sigma_s_prime)
    r = np.asarray(r, dtype=float)[:, None]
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


@dataclass(frozen=True)
class SlabSpectra:
    """Frequency-domain response of one slab, each [..., n_k, 3] (dimensionless).

    ``r_down``/``t_down``: reflectance and transmittance for light entering the
    top face; ``r_up``/``t_up``: the same for light entering the bottom face.
    """

    r_down: np.ndarray
    t_down: np.ndarray
    r_up: np.ndarray
    t_up: np.ndarray


def _source(sigma_t, albedo, thickness):
    """Depth (mm), strength and ballistic transmission of a slab's equivalent point source."""
    with np.errstate(over="ignore", invalid="ignore"):
        tau = sigma_t * thickness
        ballistic = np.exp(-tau)
        finite = np.isfinite(tau)
        # d e^{-tau} / (1 - e^{-tau}) = d / expm1(tau); -> 0 for a thick slab.
        shift = np.where(finite, thickness / np.expm1(np.where(finite, tau, 1.0)), 0.0)
    depth = 1.0 / sigma_t - shift
    strength = albedo * (1.0 - ballistic)
    return depth, strength, ballistic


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


def unscattered_internal_reflectance(a: float) -> float:
    """Reflectance of an air face for diffuse light that reaches it unscattered from inside a layer.

    Derivation: a vanishing film on top of a semi-infinite base must give the
    base's own reflectance with an air boundary. With the film's unscattered
    light reflected back with F and the rest leaving, adding gives
    R = (1 - F) R_b / (1 - F R_b), where R_b is the base under an index-matched
    face; for small absorption 1 - R ~ (1 - R_b) / (1 - F). The dipole's
    reflectance is 1 - R ~ x (1 + 2A/3) (x = sqrt(3 (1 - alpha'))), so
    (1 - R_air) / (1 - R_matched) = (3 + 2A) / 5 and F = 1 - 5 / (3 + 2A):
    0.542 at eta = 1.5 (A = 3.96), below F_dr = 0.597 because light leaving a diffusing
    medium is not Lambertian. For an index-matched face (A = 1) F = 0.
    """
    return 1.0 - 5.0 / (3.0 + 2.0 * a)


def slab_spectra(sigma_a, sigma_s_prime, thickness, k, a_top: float, a_bottom: float) -> SlabSpectra:
    """Frequency-domain R and T of slabs (module docstring gives the model).

    The unscattered light that crosses the slab and meets an air face is
    partly reflected back into it (:func:`unscattered_internal_reflectance`);
    that light is accounted for once, as light entering from that face.

    sigma_a, sigma_s_prime: [..., 3] mm^-1; thickness: [...] mm (may be inf);
    k: [n_k] spatial frequency in rad/mm; a_top, a_bottom: boundary coefficients
    A of the two faces (1 for an index-matched face). Returns arrays [..., n_k, 3].
    """
    sigma_t, albedo, diffusion, sigma_tr = _coefficients(sigma_a, sigma_s_prime)
    thickness = np.asarray(thickness, dtype=float)[..., None]
    depth, strength, ballistic = _source(sigma_t, albedo, thickness)
    expand = (Ellipsis, None, slice(None))
    beta = np.sqrt(sigma_tr[expand] ** 2 + np.asarray(k, dtype=float)[:, None] ** 2)
    d, s, b, th = depth[expand], strength[expand], ballistic[expand], thickness[expand]
    zb_top = 2.0 * a_top * diffusion[expand]
    zb_bottom = 2.0 * a_bottom * diffusion[expand]
    r_down, t_down = _one_sided(beta, d, s, th, zb_top, zb_bottom)
    r_up, t_up = _one_sided(beta, d, s, th, zb_bottom, zb_top)
    f_top, f_bottom = unscattered_internal_reflectance(a_top), unscattered_internal_reflectance(a_bottom)
    t_down_all = t_down + b * (1.0 - f_bottom) + f_bottom * b * r_up
    t_up_all = t_up + b * (1.0 - f_top) + f_top * b * r_down
    return SlabSpectra(
        r_down=r_down + f_bottom * b * (t_up + b),
        t_down=t_down_all,
        r_up=r_up + f_top * b * (t_down + b),
        t_up=t_up_all,
    )


def add_layer(top: SlabSpectra, below_r: np.ndarray, rule: str = "directional") -> np.ndarray:
    """Reflectance of ``top`` over a base of reflectance ``below_r`` (paper Eq. 6), per frequency."""
    if rule == "directional":
        return top.r_down + top.t_down * top.t_up * below_r / (1.0 - top.r_up * below_r)
    if rule == "classical":
        return top.r_down + top.t_down**2 * below_r / (1.0 - top.r_down * below_r)
    raise ValueError(f"unknown adding rule {rule!r}; expected 'directional' or 'classical'")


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


def layered_spectrum(sigma_a, sigma_s_prime, thickness, k, eta: float = 1.5, rule: str = "directional"):
    """Frequency-domain reflectance R^(k) of a layer stack: [n_k, 3].

    Arguments as :func:`layered_profile`; k in rad/mm.
    """
    sigma_a, sigma_s_prime, thickness = _validate_stack(sigma_a, sigma_s_prime, thickness)
    a_air = boundary_coefficient(eta)
    below = np.zeros((len(k), CHANNELS))
    for j in range(len(thickness) - 1, -1, -1):
        layer = slab_spectra(sigma_a[j], sigma_s_prime[j], thickness[j], k, a_air if j == 0 else 1.0, 1.0)
        below = add_layer(layer, below, rule)
    return below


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


def layered_profile(sigma_a, sigma_s_prime, thickness, r, eta: float = 1.5, rule: str = "directional"):
    """Diffuse reflectance profile R(r) of a stack of layers.

    sigma_a, sigma_s_prime: [n_layers, 3] in mm^-1, top layer first; thickness:
    [n_layers] in mm, the last may be ``inf`` (semi-infinite); r: [n_r] in mm.
    Returns R(r) as [n_r, 3] in mm^-2 per unit power entering the medium
    (Fresnel transmission at entry not included), with air above and a black,
    index-matched backing below the last finite layer.
    """
    sigma_a, sigma_s_prime, thickness = _validate_stack(sigma_a, sigma_s_prime, thickness)
    return spectrum_to_profile(
        lambda k: layered_spectrum(sigma_a, sigma_s_prime, thickness, k, eta, rule), r
    )


def layered_total_reflectance(sigma_a, sigma_s_prime, thickness, eta: float = 1.5, rule: str = "directional"):
    """Total diffuse reflectance [3] of a stack (the k = 0 value of its spectrum)."""
    return layered_spectrum(sigma_a, sigma_s_prime, thickness, np.zeros(1), eta, rule)[0]


def slab_totals(sigma_a, sigma_s_prime, thickness, eta: float = 1.5):
    """Total reflectance and transmittance [3] each of one slab with air above, black backing below."""
    spectra = slab_spectra(sigma_a, sigma_s_prime, thickness, np.zeros(1), boundary_coefficient(eta), 1.0)
    return spectra.r_down[0], spectra.t_down[0]
