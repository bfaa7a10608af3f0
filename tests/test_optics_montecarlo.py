"""Layered optics against the Monte Carlo reference in tests/data/mc_layered_stacks.npz.

The reference (made by tests/data/make_mc_layered.py with pmcxcl) holds the total
diffuse reflectance and the annulus-averaged profile of 2- and 3-layer stacks, a
thick and a thin slab. The model must give each stack's total within 3 percent,
and its profile over r in [0.5 mm, 3 / sigma_tr of the top layer] (Eq. 5, the
area-weighted L2 error relative to the reference) no worse than the classical
adding rule's.
"""

from pathlib import Path

import numpy as np
import pytest
from sssfab import optics

pytestmark = pytest.mark.slow  # Monte Carlo photon transport

DATA = np.load(Path(__file__).parent / "data" / "mc_layered_stacks.npz")
STACKS = [str(name) for name in DATA["stacks"]]


def stack(name):
    return tuple(DATA[f"{name}.{field}"] for field in ("sigma_a", "sigma_s_prime", "thickness"))


def annulus_means(name, rule):
    """The model's R(r) averaged over the reference's annuli, as the Monte Carlo tallies it."""
    sigma_a, sigma_s, thickness = stack(name)
    edges = DATA[f"{name}.r_edges"]
    r = np.linspace(0.0, edges[-1], 20001)
    weighted = 2 * np.pi * r[:, None] * optics.layered_profile(sigma_a, sigma_s, thickness, r, rule=rule)
    cumulative = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * np.diff(r)[:, None] * (weighted[1:] + weighted[:-1]), 0)])
    power = np.stack([np.interp(edges, r, cumulative[:, c]) for c in range(3)], axis=1)
    return np.diff(power, axis=0) / (np.pi * np.diff(edges**2))[:, None]


@pytest.mark.parametrize("name", STACKS)
def test_total_reflectance_is_within_three_percent_of_monte_carlo(name):
    sigma_a, sigma_s, thickness = stack(name)
    reference = DATA[f"{name}.R_total"]
    assert np.all(DATA[f"{name}.R_total_stderr"] < 0.002 * reference)  # the reference is sharp enough to judge by
    model = optics.layered_total_reflectance(sigma_a, sigma_s, thickness)
    np.testing.assert_array_less(np.abs(model / reference - 1), 0.03)


@pytest.mark.parametrize("name", [n for n in STACKS if len(stack(n)[2]) > 1])
def test_the_directional_profile_is_no_worse_than_the_classical(name):
    sigma_a, sigma_s, _ = stack(name)
    edges, reference = DATA[f"{name}.r_edges"], DATA[f"{name}.R"]
    centres, area = 0.5 * (edges[1:] + edges[:-1]), np.pi * np.diff(edges**2)
    sigma_tr = np.sqrt(3 * sigma_a[0] * (sigma_a[0] + sigma_s[0]))
    inside = (centres[:, None] >= 0.5) & (centres[:, None] <= 3 / sigma_tr[None, :])

    def error(rule):
        difference = (annulus_means(name, rule) - reference) ** 2 * area[:, None]
        return np.sum(difference * inside, axis=0) / np.sum(reference**2 * area[:, None] * inside, axis=0)

    directional, classical = error("directional"), error("classical")
    assert np.all(directional <= classical), (directional, classical)


def test_the_classical_rule_over_predicts_the_stacks():
    """The reason for the directional rule: the classical one is 7 to 27 percent high here."""
    excess = [optics.layered_total_reflectance(*stack(n), rule="classical") / DATA[f"{n}.R_total"] - 1
              for n in STACKS if len(stack(n)[2]) > 1]
    assert np.all(np.array(excess) > 0.05)
