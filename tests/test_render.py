"""The plots of sssfab.render, checked through the data they are drawn from (the figures' artists)."""

import numpy as np
import pytest
import scipy.optimize
from sssfab import render
from sssfab.bssrdf import RadialProfile
from sssfab.fab.heightfield import Heightfield, Piece
from sssfab.gamut import GamutMap
from sssfab.material import Material
from sssfab.targets import HomogeneousTarget
from sssfab.volume import LayeredVolume

MARBLE = HomogeneousTarget.from_coefficients("marble", [0.0021, 0.0041, 0.0071], [2.19, 2.62, 3.00], 1.5)


def flat_split(noise_mm=1e-12):
    """A 1 mm red layer on a 129 mm white one (10 x 8 columns of 1 mm), its pieces' faces off by rounding noise."""
    rng = np.random.default_rng(0)
    ny, nx = 8, 10
    top = Heightfield(1.0 + noise_mm * rng.standard_normal((ny + 1, nx + 1)), (1.0, 1.0))
    pieces = [
        Piece("layer0", 0, "red", "bottom", 1.0, Heightfield(np.zeros((ny + 1, nx + 1)), (1.0, 1.0))),
        Piece("layer1", 1, "white", "bottom", 130.0, top),
    ]
    boundaries = np.stack([np.zeros((ny, nx)), np.ones((ny, nx)), np.full((ny, nx), 130.0)], axis=-1)
    materials = np.broadcast_to(np.arange(2, dtype=np.int16), (ny, nx, 2)).copy()
    return LayeredVolume(("red", "white"), materials, boundaries, (1.0, 1.0, 0.1)), pieces


def test_split_plot_of_a_flat_layer_shows_its_one_thickness_y_up(tmp_path):
    volume, pieces = flat_split()
    figure = render.plot_split(volume, volume, pieces, tmp_path / "pieces.png")
    figure.canvas.draw()
    images = [image for ax in figure.axes for image in ax.get_images()]
    assert len(images) == 1 + len(pieces)  # the inner boundary's shift, one map per piece
    thickness = {}
    for image in images:
        ax = image.axes
        assert image.origin == "lower" and ax.get_ylim() == (0.0, 8.0) and ax.get_xlim() == (0.0, 10.0)
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (mm)", "y (mm)")
        bar = image.colorbar
        assert bar.ax.yaxis.get_offset_text().get_text() == "" and not bar.formatter.get_useOffset()
        low, high = image.get_clim()
        assert high - low >= render.MIN_COLOUR_SPAN_MM - 1e-12
        labels = [label.get_text() for label in bar.ax.get_yticklabels()]
        if image.get_cmap().name == "viridis":
            thickness[ax.get_title().split(" ")[0]] = labels
            assert low < float(labels[0]) < high
        else:
            assert labels == ["0"] and low == -high  # nothing moved: one tick at 0
    assert thickness == {"layer0": ["1"], "layer1": ["129"]}
    assert "129 mm thick" in " ".join(ax.get_title() for ax in figure.axes)


def test_split_plot_colours_span_a_varying_thickness():
    assert render.colour_range([2.0, 2.5, 3.0], render.MIN_COLOUR_SPAN_MM) == (2.0, 3.0)
    assert render.colour_range([129.0, 129.0 + 1e-12], 0.1) == pytest.approx((128.95, 129.05))


def test_energy_range_is_the_middle_of_the_profiles_energy():
    """R(r) = exp(-r / a): the energy density 2 pi r R(r) is a Gamma(2, a) law, F(r) = 1 - (1 + r/a) exp(-r/a)."""
    a = 1.5
    r = np.linspace(0.0, 60.0, 60001)
    profile = RadialProfile(r, np.exp(-r[:, None] / np.array([a, 0.5 * a, 0.25 * a])))
    tail = 0.5 * (1.0 - render.SHOWN_ENERGY)

    def quantile(share, scale):
        return scipy.optimize.brentq(lambda x: 1.0 - (1.0 + x / scale) * np.exp(-x / scale) - share, 1e-9, 100.0)

    low, high = render.energy_range(profile)
    assert low == pytest.approx(quantile(tail, 0.25 * a), abs=2e-3)  # the narrowest channel starts first
    assert high == pytest.approx(quantile(1.0 - tail, a), abs=2e-3)  # the widest one ends last


def test_profiles_plot_lists_the_layout_and_spans_the_energy(tmp_path):
    predicted = HomogeneousTarget.from_coefficients("volume", [0.01, 0.012, 0.015], [3.1, 3.2, 3.3], 1.5).profile
    predicted = predicted.resampled(MARBLE.profile.r)
    figure = render.plot_profiles(MARBLE, predicted, tmp_path / "profiles.png", "marble", layout=[("red", 1.0), ("white", 129.0)])
    assert figure.get_suptitle() == "layout, top first: red 1 mm, white 129 mm"
    log_axes, energy_axes = figure.axes[:2]
    assert energy_axes.get_xscale() == "log" and energy_axes.get_ylim()[0] == 0.0
    ranges = np.array([render.energy_range(MARBLE.profile), render.energy_range(predicted)])
    assert energy_axes.get_xlim() == pytest.approx((ranges[:, 0].min(), ranges[:, 1].max()))
    assert 5.0 < energy_axes.get_xlim()[1] < 30.0  # marble's red channel carries energy well past 5 mm
    curve = energy_axes.get_lines()[0]  # the red target: 2 pi r^2 R(r)
    r = MARBLE.profile.r[1:]
    assert np.allclose(curve.get_ydata(), 2.0 * np.pi * r**2 * MARBLE.profile.values[1:, 0])


def gamut_map(n=6):
    s, a = np.geomspace(0.1, 10.0, n), np.geomspace(1e-3, 1.0, n)
    errors = np.geomspace(1e-6, 1.0, 3 * n * n).reshape(3, n, n)
    radius = np.outer(1.0 / s, np.ones(n)) * 2.0  # below 1 mm where sigma_s' > 2
    basis = np.array([[3.0, 3.1, 3.2], [1.0, 1.1, 1.2]]), np.array([[0.01, 0.012, 0.015], [0.004, 0.006, 0.008]])
    return GamutMap(s, a, errors, 1e-4, radius, *basis)


def test_gamut_map_names_its_count_explains_the_grey_and_marks_the_target(tmp_path):
    built = gamut_map()
    materials = [
        Material(name, built.basis_sigma_a[m], built.basis_sigma_s_prime[m]) for m, name in enumerate(("white", "translucent"))
    ]
    figure = render.plot_gamut_map(built, materials, tmp_path / "gamut_map.png", target=MARBLE)
    panels = [ax for ax in figure.axes if ax.get_xscale() == "log"]
    assert len(panels) == 3
    for c, ax in enumerate(panels):
        inside = int(built.inside[c].sum())
        assert ax.get_title().startswith(f"{'RGB'[c]} channel: {inside} of the 36 grid materials reproduced\nto Eq. 5 < 0.0001")
        stars = [line for line in ax.get_lines() if line.get_marker() == "*"]
        assert len(stars) == 1
        assert (stars[0].get_xdata()[0], stars[0].get_ydata()[0]) == (MARBLE.sigma_s_prime[c], MARBLE.sigma_a[c])
    legend = [text.get_text() for text in figure.legends[0].get_texts()]
    assert legend == [
        "gamut: Eq. 5 < 0.0001",
        "scatters within 1 mm (90 % radius): not a main target",
        "basis materials",
        "target marble",
    ]
    unmarked = render.plot_gamut_map(built, materials, tmp_path / "plain.png")
    assert not [line for ax in unmarked.axes for line in ax.get_lines() if line.get_marker() == "*"]
    assert len(unmarked.legends[0].get_texts()) == 3
    measured = HomogeneousTarget("spot", MARBLE.profile)  # a measured profile has no coefficients to mark
    assert len(render.plot_gamut_map(built, materials, tmp_path / "m.png", measured).legends[0].get_texts()) == 3
