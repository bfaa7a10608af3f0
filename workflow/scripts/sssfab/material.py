"""A basis material: reduced scattering sigma_s' and absorption sigma_a per channel (mm^-1), refractive index eta.

Basis materials are homogeneous (paper Sec. 5); their coefficients come from
a config or from the calibration of a measured spot profile
(:mod:`sssfab.calibration`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CHANNELS = 3


def _channel_vector(value, material: str, field: str) -> np.ndarray:
    try:
        vector = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"material {material!r}: {field} = {value!r}: expected 3 numbers (R, G, B) in mm^-1")
    if vector.shape != (CHANNELS,) or not np.all(np.isfinite(vector)):
        raise ValueError(f"material {material!r}: {field} = {value!r}: expected 3 finite numbers (R, G, B) in mm^-1")
    vector.flags.writeable = False
    return vector


@dataclass(frozen=True)
class Material:
    """A homogeneous basis material: sigma_a, sigma_s_prime [3] in mm^-1, refractive index eta.

    ``source`` says where the values came from: ``"config"`` or ``"measured <file>"``.
    The arrays are read-only; materials compare and hash by value.
    """

    name: str
    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    eta: float = 1.5
    source: str = "config"

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"material name {self.name!r}: expected a non-empty string")
        sigma_a = _channel_vector(self.sigma_a, self.name, "sigma_a")
        sigma_s_prime = _channel_vector(self.sigma_s_prime, self.name, "sigma_s_prime")
        if np.any(sigma_a < 0):
            raise ValueError(f"material {self.name!r}: sigma_a = {sigma_a.tolist()}: expected values >= 0 (mm^-1)")
        if np.any(sigma_s_prime <= 0):
            raise ValueError(
                f"material {self.name!r}: sigma_s_prime = {sigma_s_prime.tolist()}: expected values > 0 (mm^-1)"
            )
        if isinstance(self.eta, bool) or not isinstance(self.eta, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(self.eta) and self.eta >= 1.0):
            raise ValueError(f"material {self.name!r}: eta = {self.eta!r}: expected a refractive index >= 1")
        if not isinstance(self.source, str):
            raise ValueError(f"material {self.name!r}: source = {self.source!r}: expected a string")
        object.__setattr__(self, "sigma_a", sigma_a)
        object.__setattr__(self, "sigma_s_prime", sigma_s_prime)
        object.__setattr__(self, "eta", float(self.eta))

    def _key(self):
        return (self.name, tuple(self.sigma_a), tuple(self.sigma_s_prime), self.eta, self.source)

    def __eq__(self, other):
        return isinstance(other, Material) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    @property
    def sigma_t_prime(self) -> np.ndarray:
        """Reduced extinction sigma_a + sigma_s' [3], mm^-1."""
        return self.sigma_a + self.sigma_s_prime

    @property
    def sigma_tr(self) -> np.ndarray:
        """Effective transport coefficient sqrt(3 sigma_a sigma_t') [3], mm^-1 (Jensen et al. 2001)."""
        return np.sqrt(3.0 * self.sigma_a * self.sigma_t_prime)

    @property
    def albedo(self) -> np.ndarray:
        """Reduced scattering albedo sigma_s' / sigma_t' [3]."""
        return self.sigma_s_prime / self.sigma_t_prime

    @property
    def mfp_mm(self) -> np.ndarray:
        """Transport mean free path 1 / sigma_t' [3], mm."""
        return 1.0 / self.sigma_t_prime

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "sigma_a": self.sigma_a.tolist(),
            "sigma_s_prime": self.sigma_s_prime.tolist(),
            "eta": self.eta,
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, entry: dict) -> "Material":
        """The inverse of :meth:`to_dict`; ``eta`` and ``source`` are optional."""
        if not isinstance(entry, dict):
            raise ValueError(f"{entry!r}: expected an object with name, sigma_a, sigma_s_prime, eta, source")
        required = {"name", "sigma_a", "sigma_s_prime"}
        missing = sorted(required - set(entry))
        if missing:
            raise ValueError(f"missing key(s) {missing}: expected name, sigma_a, sigma_s_prime (eta, source optional)")
        unknown = sorted(set(entry) - required - {"eta", "source"})
        if unknown:
            raise ValueError(f"unknown key(s) {unknown}: expected name, sigma_a, sigma_s_prime, eta, source")
        return cls(**entry)


def check_unique_names(materials, where: str) -> None:
    """Raise ValueError (naming ``where``) if two materials share a name."""
    names = [material.name for material in materials]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"{where}: duplicate name(s) {duplicates}: expected unique names")
