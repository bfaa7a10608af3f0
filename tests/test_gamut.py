"""The gamut (Sec. 4.1): its distance space, its clustering, and its queries against brute force."""

import itertools

import numpy as np
import pytest
from sssfab import bssrdf, gamut, optics, targets
from sssfab.material import Material
from sssfab.volume import Hardware, LayeredVolume, check_layout

MATERIALS = [
    Material("white", [0.010, 0.012, 0.015], [3.0, 3.1, 3.2]),
    Material("translucent", [0.004, 0.006, 0.008], [0.9, 1.0, 1.1]),
    Material("red", [0.015, 0.20, 0.30], [1.8, 1.2, 1.0]),
]
SETTINGS = gamut.GamutSettings.from_config({"cluster_tolerance": 0.01, "max_clusters": 2000, "n_k": 64})
MAPPING = {"n_probe": 4, "n_starts": 3}
JENSEN = {  # Jensen et al. (2001): sigma_s', sigma_a (mm^-1), eta
    "marble": ([2.19, 2.62, 3.00], [0.0021, 0.0041, 0.0071], 1.5),
    "skimmilk": ([0.70, 1.22, 1.90], [0.0014, 0.0025, 0.0142], 1.3),
    "wholemilk": ([2.55, 3.21, 3.77], [0.0011, 0.0024, 0.014], 1.3),
    "apple": ([2.29, 2.39, 1.97], [0.0030, 0.0034, 0.046], 1.3),
    "skin1": ([0.74, 0.88, 1.01], [0.032, 0.17, 0.48], 1.3),
    "ketchup": ([0.18, 0.07, 0.03], [0.061, 0.97, 1.45], 1.3),
}


def hardware(thickness_mm, min_layer_mm, n_layers=3, z_mm=0.1):
    return {"name": "test", "kind": "mill", "n_layers": n_layers, "min_layer_mm": min_layer_mm,
            "voxel_mm": [1.0, 1.0, z_mm], "volume_mm": [4.0, 4.0, thickness_mm]}


def build(section) -> gamut.Gamut:
    return gamut.build_gamut(MATERIALS, Hardware.from_config(section), SETTINGS, seed=0)


@pytest.fixture(scope="module")
def small():
    """3 materials, 3 layers, 5 mm at 0.1 mm steps: small enough to enumerate every layout."""
    return build(hardware(5.0, 0.1))


def all_layouts(hw: Hardware, n_materials: int) -> np.ndarray:
    n, m = hw.total_steps, hw.min_steps
    layouts = []
    for n_layers in range(1, hw.n_layers + 1):
        for sequence in itertools.product(range(n_materials), repeat=n_layers):
            if any(a == b for a, b in zip(sequence, sequence[1:])):
                continue
            for cuts in itertools.combinations(range(m, n - m + 1), n_layers - 1):
                steps = np.diff([0, *cuts, n])
                if np.all(steps >= m):
                    layout = np.zeros((hw.n_layers, 2), dtype=np.int32)
                    layout[:, 0] = -1
                    layout[:n_layers] = np.stack([sequence, steps], axis=1)
                    layouts.append(layout)
    return np.array(layouts)


def test_the_embedding_distance_is_eq3_in_space():
    """Parseval: squared distances between embedded spectra equal Eq. 3 computed over r."""
    hw = Hardware.from_config(hardware(8.0, 1.0))
    space = gamut.SpectralSpace.for_materials(MATERIALS, hw, 64)
    r = np.linspace(0.0, 200.0, 40001)
    stacks = [([0, 1], [2.0, 6.0]), ([2, 0, 1], [1.0, 3.0, 4.0])]
    profiles, embedded = [], []
    for mats, thickness in stacks:
        sa = np.array([MATERIALS[m].sigma_a for m in mats])
        ss = np.array([MATERIALS[m].sigma_s_prime for m in mats])
        profiles.append(bssrdf.RadialProfile(r, optics.layered_profile(sa, ss, thickness, r)))
        embedded.append(space.embed(optics.layered_spectrum(sa, ss, thickness, space.k)))
    in_space = bssrdf.squared_distance(*profiles)
    in_frequency = float(np.sum((embedded[0] - embedded[1]) ** 2))
    assert in_frequency == pytest.approx(in_space, rel=0.01)
    norm_space = float(np.sum(profiles[0].weighted() ** 2))
    assert float(np.sum(embedded[0] ** 2)) == pytest.approx(norm_space, rel=0.01)


def test_clusters_meet_the_tolerance_unless_capped():
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.normal(c, 0.05, (200, 6)) for c in rng.uniform(5, 10, (7, 6))])
    labels = gamut.cluster_by_tolerance(points, 0.02, seed=0)
    for label in np.unique(labels):
        members = points[labels == label]
        centre = members.mean(axis=0)
        assert np.max(np.linalg.norm(members - centre, axis=1)) <= 0.02 * np.linalg.norm(centre)
    capped = gamut.cluster_by_tolerance(points, 1e-6, seed=0, max_clusters=50)
    assert np.unique(capped).size <= 50


@pytest.mark.slow
def test_queries_are_within_ten_percent_of_brute_force(small):
    hw = small.hardware
    layouts = all_layouts(hw, len(MATERIALS))
    exact = small.embed_layouts(layouts)
    rng = np.random.default_rng(11)
    # Random in-gamut targets: random stacks with thicknesses off the machine's 0.1 mm grid.
    picks = []
    while len(picks) < 200 - len(JENSEN):
        n_layers = rng.integers(1, 4)
        sequence = [rng.integers(3)]
        while len(sequence) < n_layers:
            sequence.append((sequence[-1] + rng.integers(1, 3)) % 3)
        cuts = np.sort(rng.uniform(0.1, 4.9, n_layers - 1))
        thickness = np.diff([0.0, *cuts, 5.0])
        if np.all(thickness >= 0.1):
            sa = np.array([MATERIALS[m].sigma_a for m in sequence])
            ss = np.array([MATERIALS[m].sigma_s_prime for m in sequence])
            picks.append(small.space.embed(optics.layered_spectrum(sa, ss, thickness, small.space.k, small.eta)))
    for sigma_s, sigma_a, eta in JENSEN.values():
        picks.append(small.space.embed(optics.layered_spectrum([sigma_a], [sigma_s], [np.inf], small.space.k, eta)))
    wanted = np.array(picks)
    found_layouts, found = small.query(wanted, **MAPPING)
    best = np.array([gamut.relative_errors(target, exact).min() for target in wanted])
    for layout in found_layouts:
        check_layout(tuple((int(m), int(s)) for m, s in layout if m >= 0), hw, len(MATERIALS))
    assert np.mean(found <= 1.10 * best + 1e-6) >= 0.99
    assert np.all(found >= best * (1 - 1e-9))  # no layout better than every layout: errors are honest
    np.testing.assert_array_equal(found, gamut.relative_errors(wanted, small.embed_layouts(found_layouts)))  # ... exact
    computed = small.counts["slab_spectra"] + small.counts["group_spectra"] + small.counts["final_spectra"]
    assert computed > 0 and len(layouts) == 14409


def test_a_homogeneous_target_maps_to_a_valid_volume(tmp_path):
    g = build(hardware(20.0, 1.0))
    target = targets.HomogeneousTarget.from_coefficients("marble", *np.array(JENSEN["marble"][1::-1]), 1.5)
    result = gamut.map_homogeneous(g, target, gamut.HomogeneousSettings(**MAPPING, warn_relative_error=0.25))
    check_layout(result.layout, g.hardware, len(MATERIALS))
    # Eq. 5 over r agrees with the frequency-domain search's value (Parseval).
    assert result.relative_error == pytest.approx(result.spectral_relative_error, rel=0.02)
    result.volume.save(tmp_path / "volume.npz")
    volume = LayeredVolume.load(tmp_path / "volume.npz")
    assert volume.materials.shape == (4, 4, 3)
    thickness = volume.thickness_mm[0, 0]
    np.testing.assert_allclose(thickness[: len(result.layout)], [s * 0.1 for _, s in result.layout])
    assert volume.boundaries[0, 0, -1] == pytest.approx(20.0)
    summary = result.to_dict()
    assert sum(layer["thickness_mm"] for layer in summary["layout"]) == pytest.approx(20.0)


def test_a_target_outside_the_gamut_is_reported_with_its_error_and_channels(caplog):
    g = build(hardware(20.0, 1.0))
    inside = gamut.map_homogeneous(g, targets.HomogeneousTarget.from_coefficients(
        "marble", *np.array(JENSEN["marble"][1::-1]), 1.5), gamut.HomogeneousSettings(**MAPPING, warn_relative_error=0.25))
    assert inside.warnings == () and inside.to_dict()["warnings"] == []
    dark = targets.HomogeneousTarget.from_coefficients("dark", [3.0, 3.0, 0.002], [0.05, 0.05, 2.0], 1.5)
    with caplog.at_level("WARNING"):
        outside = gamut.map_homogeneous(g, dark, gamut.HomogeneousSettings(**MAPPING, warn_relative_error=0.25))
    assert outside.relative_error > 0.25
    (warning,) = outside.warnings
    assert f"error (Eq. 5) is {outside.relative_error:.3g}" in warning and "warn_relative_error = 0.25" in warning
    per_channel = bssrdf.channel_errors(dark.profile, outside.predicted)
    assert per_channel[:2].min() > 0.25  # the black channels cannot be made of these materials
    named = [name for name, value in zip("RGB", per_channel) if value > 0.25]
    assert f"out of gamut in {len(named)} of 3 channels ({', '.join(named)})" in warning
    assert warning in caplog.text


def test_a_saved_gamut_answers_queries_as_the_built_one(small, tmp_path):
    small.save(tmp_path / "gamut.npz")
    loaded = gamut.Gamut.load(tmp_path / "gamut.npz")
    target = small.space.embed(optics.layered_spectrum([[0.005, 0.01, 0.02]], [[1.5, 2.0, 2.5]], [np.inf], small.space.k))
    before, after = small.query(target[None], **MAPPING), loaded.query(target[None], **MAPPING)
    np.testing.assert_array_equal(before[0], after[0])
    assert before[1] == pytest.approx(after[1])


def test_the_gamut_map_contains_the_basis_materials():
    """A grey material equal to a basis material's channel is reproduced by a thick slab of it."""
    g = build(hardware(40.0, 1.0))
    white = MATERIALS[0]
    grid = {"sigma_s_prime": [white.sigma_s_prime[0], 10.0], "sigma_a": [white.sigma_a[0], 1.0], "n": 2,
            "log_spacing": True, "max_relative_error": 1e-4}
    result = gamut.gamut_map(g, gamut.GamutMapSettings(**grid))
    assert result.inside[0, 0, 0]  # red channel of white: sigma_s' 3.0, sigma_a 0.010
    assert result.errors.shape == (3, 2, 2) and np.all(result.errors >= 0)
    assert result.radius_mm[1, 1] < 1.0 < result.radius_mm[0, 0]


@pytest.mark.parametrize(
    "section, message",
    [
        (hardware(5.0, 6.0), "min_layer_mm"),
        (hardware(5.05, 1.0), "whole number of z steps"),
        (dict(hardware(5.0, 1.0), n_layers=0), "n_layers"),
        (dict(hardware(5.0, 1.0), kind="lathe"), "kind"),
    ],
)
def test_impossible_hardware_is_rejected_naming_the_field(section, message):
    with pytest.raises(ValueError, match=message):
        Hardware.from_config(section)


def test_layouts_of_different_layer_counts_in_one_batch(small):
    """A batch mixing 1-, 2- and 3-layer layouts gives each the spectrum it has alone and by the optics."""
    layouts = np.array([[[0, 50], [-1, 0], [-1, 0]], [[1, 20], [2, 30], [-1, 0]], [[2, 10], [0, 15], [1, 25]]])
    together = small.layout_spectra(layouts)
    for layout, spectrum in zip(layouts, together):
        np.testing.assert_allclose(small.layout_spectra(layout[None])[0], spectrum)
        present = layout[layout[:, 0] >= 0]
        sa = np.array([MATERIALS[m].sigma_a for m in present[:, 0]])
        ss = np.array([MATERIALS[m].sigma_s_prime for m in present[:, 0]])
        expected = optics.layered_spectrum(sa, ss, present[:, 1] * 0.1, small.space.k, small.eta, exact_total=False)
        # The gamut adds its slabs' radiative-transfer totals up step by step, the optics doubles each slab:
        # the two agree to the doubling's round-off.
        np.testing.assert_allclose(spectrum, expected, rtol=1e-6)
