"""SubEdit factorisation: exact factored targets are recovered, a homogeneous target is its own profile, and a
target simulated by diffusion in a heterogeneous volume reports how far it is from the factored form."""

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg
from sssfab import samples
from sssfab.bssrdf import PixelProfiles, WindowClasses
from sssfab.diffusion import Engine
from sssfab.factorize import _conjugate_gradients, factorize, target_profiles
from sssfab.material import Material
from sssfab.volume import LayeredVolume

TABLE = "config/reference/jensen2001.csv"


def relative_l2(found, truth):
    return float(np.sqrt(np.sum((found - truth) ** 2) / np.sum(truth**2)))


def test_the_class_solves_equal_direct_solves():
    """Systems like a class's (a signless Laplacian of random pairs, weights over six decades, plus a small
    multiple of the identity), solved together, each equal to its sparse LU solution; a zero right-hand side
    gives zero."""
    rng = np.random.default_rng(3)
    n, matrices, rights = 400, [], []
    for _ in range(3):
        i, o = rng.integers(0, n, 3000), rng.integers(0, n, 3000)
        weight = 10.0 ** rng.uniform(-6, 0, i.size)
        normal = scipy.sparse.coo_matrix((np.tile(weight, 4), (np.r_[i, o, i, o], np.r_[i, o, o, i])),
                                         shape=(n, n)).tocsr()
        matrices.append(normal + 1e-4 * normal.diagonal().mean() * scipy.sparse.identity(n, format="csr"))
        rights.append(rng.normal(size=n))
    rights[2] = np.zeros(n)
    for found, matrix, rhs in zip(_conjugate_gradients(matrices, rights), matrices, rights):
        exact = scipy.sparse.linalg.spsolve(matrix.tocsc(), rhs)
        assert np.linalg.norm(found - exact) <= 1e-8 * max(np.linalg.norm(exact), 1e-300)


def test_a_target_made_in_factored_form_is_recovered():
    """The built-in marble (veins of a second material over a smooth turbulence) at 20 x 24 pixels: the windows
    are reproduced exactly; the profiles up to the alternating part the windows do not determine (module
    docstring of sssfab.factorize), which the sharp veins hold a little of."""
    truth = samples.sample_target("marble", (20, 24), 1.0, 6, seed=3, table_path=TABLE, eta=1.5).profiles
    found = factorize(truth.windows())
    assert relative_l2(found.values, truth.values) < 2e-3
    near = WindowClasses.of(6).radius_px <= 2.0  # the classes that hold most of the light, per entry
    assert np.max(np.abs(found.values[:, :, near] / truth.values[:, :, near] - 1.0)) < 1e-2
    assert truth.windows().relative_error(found.windows()) < 1e-8


def test_random_smooth_profiles_are_recovered():
    rng = np.random.default_rng(0)
    classes = WindowClasses.of(5)
    shape = np.exp(-0.4 * classes.radius_px)[None, None, :, None] * np.array([1.0, 0.7, 0.4])
    field = np.stack([scipy.ndimage.gaussian_filter(rng.standard_normal((16, 18)), 4.0) for _ in range(3)], -1)
    truth = shape * np.exp(field[:, :, None, :] * (1.0 + 0.1 * classes.radius_px[None, None, :, None]))
    found = factorize(PixelProfiles(truth, 1.0, 5).windows())
    assert relative_l2(found.values, truth) < 1e-3


def test_a_homogeneous_target_is_its_own_profile_at_every_pixel():
    profile = samples.semi_infinite_profiles(np.array([0.0021, 0.0041, 0.0071]), np.array([2.19, 2.62, 3.00]), 1.5, 1.0, 4)
    truth = PixelProfiles(np.broadcast_to(profile, (6, 7) + profile.shape).copy(), 1.0, 4)
    found = factorize(truth.windows())
    np.testing.assert_allclose(found.values, truth.values, rtol=1e-6)


def test_a_diffusion_target_of_a_heterogeneous_volume_reports_its_factorisation_error(tmp_path):
    materials = [Material("a", [0.02, 0.03, 0.05], [2.0, 1.8, 1.6]), Material("b", [0.2, 0.3, 0.4], [1.0, 1.1, 1.2])]
    y, x = np.mgrid[0:8, 0:9]
    first = np.where(x < 4, 0.5, 1.5)  # a step in the top layer's thickness
    boundaries = np.stack([np.zeros((8, 9)), first, np.full((8, 9), 4.0)], axis=-1)
    volume = LayeredVolume(("a", "b"), np.broadcast_to(np.array([0, 1], np.int16), (8, 9, 2)).copy(), boundaries,
                           (1.0, 1.0, 0.1))
    windows = Engine().depth_objective(volume, materials, np.zeros((8, 9, 7, 7, 3))).responses(boundaries)
    from sssfab import io

    io.write_window_atlas(tmp_path / "target.exr", windows, 1.0, "windows")
    target, profiles, report = target_profiles(tmp_path / "target.exr")
    assert report["form"] == "windows" and report["pixels"] == [8, 9] and report["window"] == 3
    # the step makes the BSSRDF non-separable near it: a small error, reported, far from that of no factorisation
    assert 1e-6 < report["relative_error"] < 0.05
    assert report["relative_error"] == target.relative_error(profiles.windows())
