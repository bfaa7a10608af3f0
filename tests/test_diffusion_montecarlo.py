"""Lateral transport across a step: diffusion responses against Monte Carlo (tests/data/mc_step*.npz).

The reference (made by tests/data/make_mc_step.py with pmcxcl, 1e6 photons per light) holds the
reflectance images, on 1 mm pixels around the lit one, of six lights on a block whose top layer
(sigma_s' 2, sigma_a 0.02 mm^-1) is 1 mm deep for x < 0 and 3 mm for x >= 0 over a translucent
base (sigma_s' 1, sigma_a 0.005 mm^-1) down to 10 mm, on a black backing with black sides far away.
Diffusion (1 mm pixels, hz 0.1 mm, black sides 16 mm from the step) must match each image with
Eq. 5 (area-weighted relative L2 over the 15 x 15 pixels) under 0.02 without the lit pixel
(measured 0.0075 to 0.0084) and under 0.07 with it (measured 0.043 to 0.049: diffusion's lit
pixel is 23 to 25 percent high), and reproduce how much more light emerges on the thin side.

``mc_step_absorbing.npz`` (``make_mc_step.py --absorbing``) is the same block with an absorbing top
layer (sigma_s' 1.9, sigma_a 0.12 mm^-1, reduced albedo 0.94): on 0.5 mm cells every light's total
within 1.5 percent of Monte Carlo, and the image's relative L2 error over the pixels more than 1 mm
from the lit one at most 0.2.
"""

from pathlib import Path

import numpy as np
import pytest
from sssfab.diffusion import normalisation
from sssfab.diffusion import reference as diffusion
from sssfab.material import Material
from sssfab.volume import LayeredVolume

pytestmark = pytest.mark.slow  # Monte Carlo photon transport

DATA = np.load(Path(__file__).parent / "data" / "mc_step.npz")
WINDOW = int(DATA["window"])
LIGHTS_X = DATA["lights_x_mm"]
PIXELS = 32  # lateral extent of the diffusion grid (1 mm pixels), the step in the middle
HZ = 0.1


def step_volume(data=DATA, pixels=PIXELS, pitch=1.0):
    """kappa, sigma_a [nz, n, n, 3] of a reference's block ``pixels`` mm wide on cells ``pitch`` mm wide (n =
    pixels / pitch; grey: the channels are equal)."""
    nz, n = int(round(float(data["thickness_mm"]) / HZ)), int(round(pixels / pitch))
    depth = (np.arange(nz) + 0.5) * HZ
    x = (np.arange(n) + 0.5) * pitch - pixels / 2
    top_depth = np.where(x < 0, float(data["thin_mm"]), float(data["thick_mm"]))
    in_top = np.broadcast_to(depth[:, None, None] < top_depth, (nz, n, n))
    (top_a, top_s), (base_a, base_s) = data["top"], data["base"]
    sigma_a = np.where(in_top, top_a, base_a)
    kappa = 1.0 / (3.0 * np.where(in_top, top_a + top_s, base_a + base_s))
    return np.repeat(kappa[..., None], 3, axis=-1), np.repeat(sigma_a[..., None], 3, axis=-1)


def step_gains(data, kappa, sigma_a, grid):
    """The column gains [n, n, 3] of the reference's block as :func:`step_volume` voxelises it on ``grid``."""
    n, pitch = grid.shape[1], grid.spacing[1]
    x = (np.arange(n) + 0.5) * pitch - n * pitch / 2
    boundaries = np.zeros((n, n, 3))
    boundaries[..., 1] = np.where(x < 0, float(data["thin_mm"]), float(data["thick_mm"]))
    boundaries[..., 2] = float(data["thickness_mm"])
    materials = [Material(name, [a] * 3, [s] * 3) for name, (a, s) in (("top", data["top"]), ("base", data["base"]))]
    volume = LayeredVolume(("top", "base"), np.broadcast_to(np.arange(2, dtype=np.int16), (n, n, 2)).copy(),
                           boundaries, (pitch, pitch, HZ))
    return normalisation.column_gains(volume, materials, kappa, sigma_a, grid, diffusion.Boundaries())


def diffusion_images(data, pixels=PIXELS, pitch=1.0):
    """Diffusion's image [n_lights, 2W+1, 2W+1] of each light on the reference's 1 mm pixels, and its whole-face
    total [n_lights], on a block ``pixels`` mm wide of cells ``pitch`` mm wide (a light spread over the fine pixels
    of its 1 mm pixel, detectors averaged over them; one channel, the block being grey), with the column gains
    the engine gives its sources (:mod:`sssfab.diffusion.normalisation`)."""
    kappa, sigma_a = step_volume(data, pixels, pitch)
    m, n = int(round(1.0 / pitch)), kappa.shape[1]
    grid = diffusion.Grid(kappa.shape[:3], (HZ, pitch, pitch))
    operator = diffusion.Operator(kappa[..., 0], sigma_a[..., 0], grid, diffusion.Boundaries())
    sources = diffusion.column_sources(kappa[..., 0], sigma_a[..., 0], grid, operator.boundaries,
                                       step_gains(data, kappa, sigma_a, grid)[..., 0])
    images, totals = [], []
    for light_x in LIGHTS_X:
        y, x = pixels // 2, int(np.floor(light_x + pixels / 2))
        lit = (np.arange(y * m, (y + 1) * m)[:, None] * n + np.arange(x * m, (x + 1) * m)).ravel()
        phi = operator.solve(diffusion.lights_rhs(sources, lit).mean(axis=1, keepdims=True))
        image = diffusion._emergent(sources, phi)[:, 0].reshape(pixels, m, pixels, m).mean(axis=(1, 3))
        images.append(image[y - WINDOW : y + WINDOW + 1, x - WINDOW : x + WINDOW + 1])
        totals.append(image.sum())
    return np.stack(images), np.array(totals)


@pytest.fixture(scope="module")
def images():
    return diffusion_images(DATA)[0]


def eq5(model, reference, skip_lit):
    keep = np.ones(reference.shape, bool)
    keep[WINDOW, WINDOW] = not skip_lit
    return float(np.sum((model - reference)[keep] ** 2) / np.sum(reference[keep] ** 2))


def test_the_reference_is_sharp_enough_to_judge_by():
    """A few percent noise at most in the pixels that carry the Eq. 5 weight (those with at least 1 percent of
    the largest squared value away from the lit pixel; measured at most 1.6 percent)."""
    for image, error in zip(DATA["images"], DATA["images_stderr"]):
        off = image.copy()
        off[WINDOW, WINDOW] = 0
        heavy = off**2 >= 0.01 * np.max(off**2)
        assert np.max(error[heavy] / image[heavy]) < 0.03


@pytest.mark.parametrize("light", range(len(LIGHTS_X)), ids=[f"x={x:+.1f}mm" for x in LIGHTS_X])
def test_diffusion_matches_monte_carlo_away_from_the_lit_pixel(images, light):
    reference = DATA["images"][light]
    assert eq5(images[light], reference, skip_lit=True) < 0.02
    assert eq5(images[light], reference, skip_lit=False) < 0.07
    assert images[light].sum() == pytest.approx(reference.sum(), rel=0.01)  # measured: +0.1 to +0.5 percent


def far_asymmetry(image):
    """(P_thin - P_thick) / (P_thin + P_thick): the power emerging 3 to W pixels from the lit column on the
    thin (x smaller) and the thick side."""
    columns = image.sum(axis=0)
    thin, thick = columns[: WINDOW - 2].sum(), columns[WINDOW + 3 :].sum()
    return (thin - thick) / (thin + thick)


def test_more_light_emerges_on_the_thin_side_as_in_monte_carlo(images):
    """Light reaching 3 mm and more from the lit pixel emerges more on the thin side, where the translucent
    base comes up to 1 mm. Monte Carlo: 0.095 to 0.145 for the four lights within 1.5 mm of the step
    (standard error 0.003), 0.010 and 0.016 for those 4.5 mm away; measured diffusion: 5 to 15 percent
    more near the step (0.100 to 0.167), 0.013 and 0.015 away from it."""
    reference = np.array([far_asymmetry(image) for image in DATA["images"]])
    model = np.array([far_asymmetry(image) for image in images])
    near = np.abs(LIGHTS_X) < 2
    assert np.all(reference[near] > 0.05) and np.all(model[near] > 0)
    np.testing.assert_array_less(np.abs(model[near] / reference[near] - 1), 0.2)
    np.testing.assert_array_less(np.abs(model[~near]), 0.03)
    for side in (LIGHTS_X < 0, LIGHTS_X > 0):  # on either side, the nearer the step the larger
        order = np.argsort(np.abs(LIGHTS_X[side]))
        assert np.all(np.diff(reference[side][order]) < 0) and np.all(np.diff(model[side][order]) < 0)


def test_with_an_absorbing_top_every_total_and_the_image_beyond_1mm_match_monte_carlo():
    """On a block as wide as the reference's (black sides as far), cells 0.5 mm wide. Measured: totals -0.7 to
    +0.9 percent (without the column gains -2.8, on the thin side, to +0.3), relative L2 over the pixels beyond
    1 mm 0.042 to 0.057 (without: 0.038 to 0.048). On 1 mm cells the L2 is
    0.22 to 0.23: the diagonal neighbours get 15 to 25 percent too little light where the top layer's diffusion
    length (1.2 mm) is near the cell width."""
    absorbing = np.load(Path(__file__).parent / "data" / "mc_step_absorbing.npz")
    model, totals = diffusion_images(absorbing, int(round(float(absorbing["lateral_mm"]))), pitch=0.5)
    dy, dx = np.mgrid[-WINDOW : WINDOW + 1, -WINDOW : WINDOW + 1]
    beyond = np.hypot(dy, dx) > 1.0
    np.testing.assert_allclose(totals, absorbing["totals"], rtol=0.015)
    for light, (image, expected) in enumerate(zip(model, absorbing["images"])):
        relative_l2 = np.sqrt(np.sum((image - expected)[beyond] ** 2) / np.sum(expected[beyond] ** 2))
        assert relative_l2 <= 0.2, (light, relative_l2)
