"""Layered optics against the Monte Carlo references in tests/data.

``mc_layered_stacks.npz`` (made by tests/data/make_mc_layered.py with pmcxcl) holds the total
diffuse reflectance and the annulus-averaged profile of 2- and 3-layer stacks, a thick and a thin
slab; ``mc_random_stacks.npz`` (tests/data/make_mc_random_stacks.py) the same of stacks drawn at
random over the sample materials' and the machines' ranges, with absorbing, thin and translucent
layers. The model must give each stack's total within 1 percent, and its profile over r in
[0.5 mm, 3 / sigma_tr of the top layer] (Eq. 5, the area-weighted L2 error relative to the
reference) no worse than the classical adding rule's.
"""

from pathlib import Path

import numpy as np
import pytest
from sssfab import optics

pytestmark = pytest.mark.slow  # Monte Carlo photon transport

FOLDER = Path(__file__).parent / "data"
DATASETS = {name: np.load(FOLDER / f"{name}.npz") for name in ("mc_layered_stacks", "mc_random_stacks")}
CASES = [(dataset, str(name)) for dataset, data in DATASETS.items() for name in data["stacks"]]
IDS = [f"{dataset.removeprefix('mc_')}:{name}" for dataset, name in CASES]


def stack(case):
    dataset, name = case
    return tuple(DATASETS[dataset][f"{name}.{field}"] for field in ("sigma_a", "sigma_s_prime", "thickness"))


def reference(case, field):
    dataset, name = case
    return DATASETS[dataset][f"{name}.{field}"]


def annulus_means(case, rule):
    """The model's R(r) averaged over the reference's annuli, as the Monte Carlo tallies it."""
    sigma_a, sigma_s, thickness = stack(case)
    edges = reference(case, "r_edges")
    r = np.linspace(0.0, edges[-1], 20001)
    weighted = 2 * np.pi * r[:, None] * optics.layered_profile(sigma_a, sigma_s, thickness, r, rule=rule)
    cumulative = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * np.diff(r)[:, None] * (weighted[1:] + weighted[:-1]), 0)])
    power = np.stack([np.interp(edges, r, cumulative[:, c]) for c in range(3)], axis=1)
    return np.diff(power, axis=0) / (np.pi * np.diff(edges**2))[:, None]


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_total_reflectance_is_within_one_percent_of_monte_carlo(case):
    expected = reference(case, "R_total")
    assert np.all(reference(case, "R_total_stderr") < 0.002 * expected)  # the reference is sharp enough to judge by
    model = optics.layered_total_reflectance(*stack(case))
    np.testing.assert_array_less(np.abs(model / expected - 1), 0.01)


@pytest.mark.parametrize("case", [c for c in CASES if len(stack(c)[2]) > 1], ids=[i for c, i in zip(CASES, IDS)
                                                                                   if len(stack(c)[2]) > 1])
def test_the_directional_profile_is_no_worse_than_the_classical(case):
    sigma_a, sigma_s, _ = stack(case)
    edges, measured = reference(case, "r_edges"), reference(case, "R")
    centres, area = 0.5 * (edges[1:] + edges[:-1]), np.pi * np.diff(edges**2)
    sigma_tr = np.sqrt(3 * sigma_a[0] * (sigma_a[0] + sigma_s[0]))
    inside = (centres[:, None] >= 0.5) & (centres[:, None] <= 3 / sigma_tr[None, :])

    def error(rule):
        difference = (annulus_means(case, rule) - measured) ** 2 * area[:, None]
        return np.sum(difference * inside, axis=0) / np.sum(measured**2 * area[:, None] * inside, axis=0)

    directional, classical = error("directional"), error("classical")
    assert np.all(directional <= classical), (directional, classical)


def test_the_classical_rule_over_predicts_the_stacks():
    """The reason for the directional rule: the classical one is 7 to 27 percent high here."""
    cases = [c for c in CASES if c[0] == "mc_layered_stacks" and len(stack(c)[2]) > 1]
    excess = [optics.layered_total_reflectance(*stack(c), rule="classical") / reference(c, "R_total") - 1 for c in cases]
    assert np.all(np.array(excess) > 0.05)
