"""Homogeneous targets: what a user asks the machine to reproduce.

A target is a semi-infinite homogeneous material given by its coefficients
(a preset of a table such as Jensen et al. 2001, or sigma values) or a
measured spot profile (the EXR format of :func:`sssfab.io.read_spot_measurement`).
Coefficient targets have an exact spectrum (the dipole); measured ones are
transformed numerically from their sampled profile.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import io, optics
from .bssrdf import RadialProfile
from .materials import measured_profile

PROFILE_SAMPLES = 4001


@dataclass(frozen=True)
class HomogeneousTarget:
    """A target's name, profile R(r) and, when known, its coefficients (mm^-1, [3] each)."""

    name: str
    profile: RadialProfile
    sigma_a: np.ndarray | None = None
    sigma_s_prime: np.ndarray | None = None
    eta: float | None = None

    @classmethod
    def from_coefficients(cls, name, sigma_a, sigma_s_prime, eta: float) -> "HomogeneousTarget":
        sigma_a, sigma_s_prime = np.asarray(sigma_a, float), np.asarray(sigma_s_prime, float)
        sigma_tr = np.sqrt(3.0 * sigma_a * (sigma_a + sigma_s_prime))
        # Out to 6 diffusion lengths of the slowest channel (at most 200 mm), 0.05 mm or finer near 0.
        r_max = float(min(200.0, 6.0 / max(sigma_tr.min(), 1e-9)))
        r = np.linspace(0.0, r_max, PROFILE_SAMPLES)
        profile = RadialProfile(r, optics.dipole_profile(sigma_a, sigma_s_prime, r, eta))
        return cls(name, profile, sigma_a, sigma_s_prime, eta)

    def spectrum(self, k: np.ndarray) -> np.ndarray:
        """R^(k) [n_k, 3] on ``k`` (rad/mm): exact for coefficient targets, numerical for measured ones."""
        if self.sigma_a is None:
            return self.profile.spectrum(k)
        return optics.layered_spectrum(self.sigma_a[None], self.sigma_s_prime[None], [np.inf], k, self.eta)


def read_preset(table_path, name: str):
    """(sigma_a [3], sigma_s_prime [3], eta) of a named row of a preset table (CSV, mm^-1)."""
    try:
        with open(table_path, newline="") as handle:
            rows = {row["material"]: row for row in csv.DictReader(line for line in handle if not line.startswith("#"))}
    except OSError as error:
        raise io.InputError(f"{table_path}: cannot read the preset table ({error.strerror})") from error
    if name not in rows:
        raise io.InputError(f"{table_path}: target.preset = {name!r}: not in the table; choose one of {sorted(rows)}")
    row = rows[name]
    try:
        sigma_s = np.array([float(row[f"sigma_s_prime_{c}"]) for c in "rgb"])
        sigma_a = np.array([float(row[f"sigma_a_{c}"]) for c in "rgb"])
        eta = float(row["eta"])
    except (KeyError, TypeError, ValueError) as error:
        raise io.InputError(f"{table_path}: row {name!r}: expected numeric sigma_s_prime_r..b, sigma_a_r..b, eta") from error
    return sigma_a, sigma_s, eta


def load_target(section: dict) -> HomogeneousTarget:
    """The target of a config's ``target`` section (exactly one of preset, sigma values, measurement)."""
    if section.get("measurement"):
        measurement = io.read_spot_measurement(section["measurement"])
        return HomogeneousTarget(Path(section["measurement"]).stem, measured_profile(measurement))
    if section.get("preset"):
        sigma_a, sigma_s, eta = read_preset(section["preset_table"], section["preset"])
        return HomogeneousTarget.from_coefficients(section["preset"], sigma_a, sigma_s, section.get("eta") or eta)
    if section.get("sigma_a") is not None and section.get("sigma_s_prime") is not None:
        if section.get("eta") is None:
            raise io.InputError("target.eta: required with target.sigma_a and target.sigma_s_prime")
        return HomogeneousTarget.from_coefficients("target", section["sigma_a"], section["sigma_s_prime"], section["eta"])
    raise io.InputError("target: give one of preset, sigma_a with sigma_s_prime, or measurement")
