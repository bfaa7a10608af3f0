"""The diffusion engine a config chooses: implementation, device, simulation grid and probing tolerance.

The config's ``diffusion`` section (schema: ``workflow/schemas/config.schema.yaml``)
becomes an :class:`Engine`. Its methods have the interface of
:func:`sssfab.diffusion.responses` and :func:`sssfab.diffusion.objective_and_gradient`:

* ``implementation: reference``: the float64 NumPy/SciPy solver of
  :mod:`sssfab.diffusion`, lights probed in patterns (:mod:`sssfab.probing`) at
  ``tolerance``, ``workers`` threads;
* ``implementation: opencl``: :mod:`sssfab.diffusion_cl` on ``device`` (or the
  device its selection rule finds) in ``precision``, with the same probing
  patterns, solved to the implementation's fixed tolerance.

``simulation_z_mm`` sets the depth of the simulation's cells (:meth:`Engine.voxelise`);
the accuracy it costs is stated in the schema.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from . import diffusion, probing
from .diffusion import Boundaries, Grid
from .volume import LayeredVolume, voxelise


@dataclass(frozen=True)
class Engine:
    """The settings of the config's ``diffusion`` section (module docstring)."""

    implementation: str = "reference"
    device: str | None = None
    precision: str = "auto"
    simulation_z_mm: float | None = None
    tolerance: float = probing.TOLERANCE
    workers: int = 2

    def __post_init__(self):
        if self.implementation not in diffusion.IMPLEMENTATIONS:
            raise ValueError(f"diffusion.implementation must be one of {diffusion.IMPLEMENTATIONS}, "
                             f"got {self.implementation!r}")
        if self.device is not None and not re.fullmatch(r"[0-9]+:[0-9]+", str(self.device)):
            raise ValueError(f"diffusion.device must be 'platform:device' indices or null, got {self.device!r}")
        if self.precision not in ("auto", "double", "single"):
            raise ValueError(f"diffusion.precision must be auto, double or single, got {self.precision!r}")
        if self.simulation_z_mm is not None and not self.simulation_z_mm > 0:
            raise ValueError(f"diffusion.simulation_z_mm must be positive or null, got {self.simulation_z_mm}")
        if not 0 < self.tolerance <= 0.1:
            raise ValueError(f"diffusion.tolerance must be in (0, 0.1], got {self.tolerance}")
        if self.workers < 1:
            raise ValueError(f"diffusion.workers must be at least 1, got {self.workers}")

    @classmethod
    def from_config(cls, section: dict) -> "Engine":
        """The engine of a (schema-validated) ``diffusion`` section; absent keys take the defaults."""
        unknown = sorted(set(section) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"diffusion: unknown key(s) {unknown}")
        return cls(**section)

    def voxelise(self, volume: LayeredVolume, materials) -> tuple[np.ndarray, np.ndarray, Grid]:
        """kappa, sigma_a [nz, Ny, Nx, 3] (mm, mm^-1) and the simulation grid of a volume: cells
        ``simulation_z_mm`` deep (the nearest whole number of them over the thickness), else the
        volume's own z voxel."""
        thickness = float(volume.boundaries[..., -1].max())
        z_mm = self.simulation_z_mm or volume.voxel_mm[2]
        nz = max(1, int(round(thickness / z_mm)))
        kappa, sigma_a, hz = voxelise(volume, materials, nz)
        ny, nx = volume.materials.shape[:2]
        return kappa, sigma_a, Grid((nz, ny, nx), (hz, volume.voxel_mm[1], volume.voxel_mm[0]))

    def window(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries = Boundaries()) -> int:
        """The window radius W (pixels) that holds all but ``tolerance`` of every light's energy."""
        return probing.volume_window(kappa, sigma_a, grid, boundaries, self.tolerance)

    def _opencl_options(self, kappa, sigma_a, grid, window, boundaries) -> dict:
        spacing = probing.probing_spacing(kappa, sigma_a, grid, window, boundaries, self.tolerance)
        return {"device": self.device, "precision": None if self.precision == "auto" else self.precision,
                "spacing": spacing}

    def responses(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
                  boundaries: Boundaries = Boundaries()) -> np.ndarray:
        """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2), as :func:`sssfab.diffusion.responses`."""
        if self.implementation == "opencl":
            from . import diffusion_cl

            return diffusion_cl.responses(kappa, sigma_a, grid, window, boundaries,
                                          **self._opencl_options(kappa, sigma_a, grid, window, boundaries))
        return probing.responses(kappa, sigma_a, grid, window, boundaries, tolerance=self.tolerance,
                                 workers=self.workers)

    def objective_and_gradient(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                               boundaries: Boundaries = Boundaries()):
        """E and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3], as :func:`sssfab.diffusion.objective_and_gradient`."""
        if self.implementation == "opencl":
            from . import diffusion_cl

            window = (target.shape[2] - 1) // 2
            return diffusion_cl.objective_and_gradient(
                kappa, sigma_a, grid, target, boundaries, **self._opencl_options(kappa, sigma_a, grid, window, boundaries))
        return probing.objective_and_gradient(kappa, sigma_a, grid, target, boundaries, tolerance=self.tolerance,
                                              workers=self.workers)
