"""Targets: what a user asks the machine to reproduce.

A homogeneous target is a semi-infinite material given by its coefficients
(a preset of a table such as Jensen et al. 2001, or sigma values) or a
measured spot profile (the EXR format of :func:`sssfab.io.read_spot_measurement`).
Coefficient targets have an exact spectrum (the dipole); measured ones are
transformed numerically from their sampled profile. A heterogeneous target
is a local BSSRDF (:class:`sssfab.bssrdf.LocalBSSRDF`): a window atlas or the
SubEdit form of one (:func:`sssfab.io.read_window_atlas`), or a built-in
sample (:mod:`sssfab.samples`).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import config, io, optics
from .bssrdf import RadialProfile
from .calibration import measured_profile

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
        """The profile of a semi-infinite block of the material (:func:`sssfab.optics.layered_profile`)."""
        sigma_a, sigma_s_prime = np.asarray(sigma_a, float), np.asarray(sigma_s_prime, float)
        sigma_tr = np.sqrt(3.0 * sigma_a * (sigma_a + sigma_s_prime))
        # Out to 6 diffusion lengths of the slowest channel (at most 200 mm), 0.05 mm or finer near 0.
        r_max = float(min(200.0, 6.0 / max(sigma_tr.min(), 1e-9)))
        r = np.linspace(0.0, r_max, PROFILE_SAMPLES)
        profile = RadialProfile(r, optics.layered_profile(sigma_a[None], sigma_s_prime[None], [np.inf], r, eta))
        return cls(name, profile, sigma_a, sigma_s_prime, eta)

    def spectrum(self, k: np.ndarray) -> np.ndarray:
        """R^(k) [n_k, 3] on ``k`` (rad/mm): exact for coefficient targets, numerical for measured ones."""
        if self.sigma_a is None:
            return self.profile.spectrum(k)
        return optics.layered_spectrum(self.sigma_a[None], self.sigma_s_prime[None], [np.inf], k, self.eta)


def read_preset(table_path, name: str):
    """(sigma_a [3], sigma_s_prime [3], eta) of a named row of a preset table (CSV, mm^-1)."""
    rows = read_preset_table(table_path)
    if name not in rows:
        raise io.InputError(f"target.preset: {name!r} is not in {table_path} (known: {', '.join(sorted(rows))})")
    return rows[name]


def read_preset_table(table_path) -> dict:
    """Material name -> (sigma_a [3], sigma_s_prime [3], eta) of every row of a preset table (CSV, mm^-1;
    '#' lines are comments)."""
    try:
        with open(table_path, newline="") as handle:
            rows = list(csv.DictReader(line for line in handle if not line.startswith("#")))
    except OSError as error:
        raise io.InputError(f"{table_path}: cannot read the preset table ({error.strerror})") from error
    table = {}
    for row in rows:
        try:
            sigma_s = np.array([float(row[f"sigma_s_prime_{c}"]) for c in "rgb"])
            sigma_a = np.array([float(row[f"sigma_a_{c}"]) for c in "rgb"])
            table[row["material"]] = (sigma_a, sigma_s, float(row["eta"]))
        except (KeyError, TypeError, ValueError) as error:
            raise io.InputError(f"{table_path}: row {row.get('material')!r}: expected numeric sigma_s_prime_r..b, "
                                "sigma_a_r..b, eta") from error
    return table



HOMOGENEOUS = ("preset", "sigma_a/sigma_s_prime", "measurement")
HETEROGENEOUS = ("sample", "atlas", "profiles")


@dataclass(frozen=True)
class TargetSpec:
    """The config's ``target`` section: what to reproduce, read and checked (the preset's row looked up once).

    ``source`` is one of :data:`HOMOGENEOUS` ("preset", "sigma_a/sigma_s_prime",
    "measurement") or :data:`HETEROGENEOUS` ("sample", "atlas", "profiles"). A
    preset or given coefficients fill ``sigma_a``, ``sigma_s_prime`` and ``eta``;
    a file source names its ``path``; a sample has its ``size`` (pixels y, x),
    ``pitch_mm``, ``window`` (pixels) and its materials' ``preset_table``.
    """

    source: str
    name: str
    sigma_a: tuple | None = None
    sigma_s_prime: tuple | None = None
    eta: float | None = None
    path: str | None = None
    size: tuple[int, int] | None = None
    pitch_mm: float | None = None
    window: int | None = None
    preset_table: str | None = None

    @classmethod
    def from_config(cls, section: dict) -> "TargetSpec":
        values = config.with_defaults("target", section)
        present = {"preset": values["preset"], "sigma_a/sigma_s_prime": values["sigma_a"] or values["sigma_s_prime"],
                   "measurement": values["measurement"], "sample": values["sample"], "atlas": values["atlas"],
                   "profiles": values["profiles"]}
        given = [source for source, value in present.items() if value is not None]
        if len(given) != 1:
            raise config.ConfigError([
                f"target: give exactly one of preset, sigma_a with sigma_s_prime, measurement, sample, atlas or "
                f"profiles (found: {', '.join(given) if given else 'none'}); config files are merged onto "
                "config/config.yaml, so set the others to null"])
        source = given[0]
        table = {"preset_table": values["preset_table"]}
        files = {"preset": table, "sample": table, "measurement": {"measurement": values["measurement"]},
                 "atlas": {"atlas": values["atlas"]}, "profiles": {"profiles": values["profiles"]}}
        problems = config.missing_files(files.get(source, {}), "target")
        if problems:
            raise config.ConfigError(problems)
        if source in ("measurement", "atlas", "profiles"):
            return cls(source, Path(values[source]).stem, path=values[source])
        if source == "sample":
            return cls(source, values["sample"], eta=values["eta"], size=tuple(values["size"]),
                       pitch_mm=values["pitch_mm"], window=values["window"], preset_table=values["preset_table"])
        if source == "preset":
            try:
                sigma_a, sigma_s, eta = read_preset(values["preset_table"], values["preset"])
            except io.InputError as error:
                raise config.ConfigError([str(error)]) from error
            return cls(source, values["preset"], tuple(sigma_a.tolist()), tuple(sigma_s.tolist()), values["eta"] or eta)
        if values["sigma_a"] is None or values["sigma_s_prime"] is None:
            raise config.ConfigError(["target: sigma_a and sigma_s_prime must be given together (three values each, "
                                      "mm^-1)"])
        if values["eta"] is None:
            raise config.ConfigError(["target.eta: required with sigma_a and sigma_s_prime (the paper's materials "
                                      "have 1.5)"])
        return cls(source, "target", tuple(values["sigma_a"]), tuple(values["sigma_s_prime"]), values["eta"])

    @property
    def heterogeneous(self) -> bool:
        return self.source in HETEROGENEOUS

    def hardware_problems(self, hardware) -> list[str]:
        """What keeps a sample target from the machine: its surface must fit the volume's, its pixels be whole
        numbers of the machine's columns."""
        if self.source != "sample":
            return []
        problems = []
        columns = self.pitch_mm / hardware.voxel_mm[0]
        if abs(columns - round(columns)) > 1e-6 or abs(self.pitch_mm / hardware.voxel_mm[1] - columns) > 1e-6:
            problems.append(f"target.pitch_mm = {self.pitch_mm} mm is not a whole number of the machine's columns "
                            f"hardware.voxel_mm[0:2] = {list(hardware.voxel_mm[:2])} mm")
        for axis, (pixels, size) in enumerate(zip(self.size, (hardware.volume_mm[1], hardware.volume_mm[0]))):
            if pixels * self.pitch_mm > size + 1e-9:
                problems.append(f"target.size[{axis}] = {pixels} pixels of {self.pitch_mm} mm is larger than the "
                                f"machine's volume, {size} mm")
        return problems

    def block_mm(self, hardware) -> tuple[float, float]:
        """The (x, y) extent of the volume made for this target (mm): a sample's surface, else the machine's
        volume (an atlas's surface is known once it is read; it is at most that)."""
        if self.source == "sample":
            return (self.size[1] * self.pitch_mm, self.size[0] * self.pitch_mm)
        return (hardware.volume_mm[0], hardware.volume_mm[1])

    def load(self) -> HomogeneousTarget:
        """A homogeneous target's profile (a measurement is read and averaged here)."""
        if self.heterogeneous:
            raise ValueError(f"target.{self.source}: a heterogeneous target has no single profile")
        if self.source == "measurement":
            return HomogeneousTarget(self.name, measured_profile(io.read_spot_measurement(self.path)))
        return HomogeneousTarget.from_coefficients(self.name, self.sigma_a, self.sigma_s_prime, self.eta)
