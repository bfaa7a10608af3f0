"""The diffusion engine a config chooses: implementation, device, simulation grid and probing tolerance.

The config's ``diffusion`` section (schema: ``workflow/schemas/config.schema.yaml``)
becomes an :class:`Engine`. Its methods have the interface of
:func:`sssfab.diffusion.reference.responses` and :func:`sssfab.diffusion.reference.objective_and_gradient`:

* ``implementation: reference``: the float64 NumPy/SciPy solver of
  :mod:`sssfab.diffusion.reference`, lights probed in patterns (:mod:`sssfab.diffusion.probing`) at
  ``tolerance``, ``workers`` threads;
* ``implementation: opencl``: :mod:`sssfab.diffusion.opencl` on ``device`` (or the
  device its selection rule finds) in ``precision``, with the same probing
  patterns, conjugate gradients preconditioned by the same column multigrid,
  solved to the implementation's fixed tolerance (its responses equal the
  reference's to 1e-4 in every window entry).

``simulation_z_mm`` sets the depth of the simulation's cells (:meth:`Engine.voxelise`);
with ``simulation_z_growth`` above 1 it is the top cell's, and each cell below is
that much deeper than the one above, up to ``simulation_z_max_mm`` (a graded grid:
fine where the light enters, coarse where the field is smooth). The accuracy each
costs is stated in the schema.

:meth:`Engine.objective_and_depth_gradient` gives E of a layered volume and
its gradient with respect to the boundary depths, with the channels whose
coefficients are equal in every material tied (one adjoint solve per pattern
for all of them, :mod:`sssfab.diffusion.probing`, "Tied channels"); an
optimiser calls :class:`DepthObjective`, which fixes what must not change
between iterates. The window W(tolerance) of a volume, which sets the probing
spacing, is computed once per volume and kept for the next call on the same one.

With ``layered_totals`` (the default) each column's sources and detectors
carry the gain that makes its laterally uniform total the layered model's
(:mod:`sssfab.diffusion.normalisation`), those of the volume a
:class:`DepthObjective` starts from.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, fields

import numpy as np

from .. import config
from ..volume import LayeredVolume, boundary_gradient, cell_tops, free_boundaries, voxelise
from . import direct, normalisation, probing
from .reference import Boundaries, Grid

SECTION = "diffusion"
_DEFAULTS = config.defaults(SECTION)


@dataclass(frozen=True)
class Engine:
    """The settings of the config's ``diffusion`` section (module docstring); defaults and ranges are the
    schema's, which every construction checks (:func:`sssfab.config.with_defaults`)."""

    implementation: str = _DEFAULTS["implementation"]
    device: str | None = _DEFAULTS["device"]
    precision: str = _DEFAULTS["precision"]
    simulation_z_mm: float | None = _DEFAULTS["simulation_z_mm"]
    simulation_z_growth: float = _DEFAULTS["simulation_z_growth"]
    simulation_z_max_mm: float | None = _DEFAULTS["simulation_z_max_mm"]
    tolerance: float = _DEFAULTS["tolerance"]
    workers: int = _DEFAULTS["workers"]
    direct_max_columns: int = _DEFAULTS["direct_max_columns"]
    layered_totals: bool = _DEFAULTS["layered_totals"]
    _windows: dict = field(default_factory=dict, init=False, compare=False, repr=False)  # volume digest -> W

    def __post_init__(self):
        config.with_defaults(SECTION, self.to_config())

    @classmethod
    def from_config(cls, section: dict) -> "Engine":
        """The engine of a ``diffusion`` section; absent keys take the schema's defaults."""
        return cls(**config.with_defaults(SECTION, section))

    def to_config(self) -> dict:
        """The ``diffusion`` section of these settings."""
        return {spec.name: getattr(self, spec.name) for spec in fields(self) if spec.init}

    def voxelise(self, volume: LayeredVolume, materials) -> tuple[np.ndarray, np.ndarray, Grid]:
        """kappa, sigma_a [nz, Ny, Nx, 3] (mm, mm^-1) and the simulation grid of a volume: cells
        ``simulation_z_mm`` deep (the nearest whole number of them over the thickness), else the
        volume's own z voxel; graded by :meth:`z_cells` if ``simulation_z_growth`` > 1."""
        thickness = float(volume.boundaries[..., -1].max())
        z_mm = self.simulation_z_mm or volume.voxel_mm[2]
        ny, nx = volume.materials.shape[:2]
        hy, hx = volume.voxel_mm[1], volume.voxel_mm[0]
        if self.simulation_z_growth == 1.0:
            nz = max(1, int(round(thickness / z_mm)))
            kappa, sigma_a, hz = voxelise(volume, materials, nz)
            return kappa, sigma_a, Grid((nz, ny, nx), (hz, hy, hx))
        cells = self.z_cells(thickness, z_mm)
        kappa, sigma_a, _ = voxelise(volume, materials, len(cells), cells)
        return kappa, sigma_a, Grid.graded(cells, ny, nx, hy, hx)

    def z_cells(self, thickness: float, top_mm: float) -> np.ndarray:
        """The depths (mm, top first) of a graded grid over ``thickness`` mm: top_mm, then each cell
        ``simulation_z_growth`` times the one above, at most ``simulation_z_max_mm``, all scaled by the
        one factor (at most 1) that makes them sum to the thickness."""
        largest = self.simulation_z_max_mm or thickness
        cells, depth = [], top_mm
        while sum(cells) < thickness * (1.0 - 1e-12):
            cells.append(min(depth, largest))
            depth *= self.simulation_z_growth
        return np.array(cells) * (thickness / sum(cells))

    def window(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries = Boundaries()) -> int:
        """The window radius W (pixels) that holds all but ``tolerance`` of every light's energy."""
        digest = hashlib.blake2b(digest_size=16)
        for array in (kappa, sigma_a):
            digest.update(np.ascontiguousarray(array, dtype=float).tobytes())
        digest.update(repr((grid, boundaries)).encode())
        key = digest.hexdigest()
        if key not in self._windows:
            self._windows.clear()  # one volume at a time: an optimiser moves on
            self._windows[key] = probing.volume_window(kappa, sigma_a, grid, boundaries, self.tolerance)
        return self._windows[key]

    def _spacing(self, kappa, sigma_a, grid, window, boundaries) -> int:
        """The probing spacing for windows of radius ``window`` (:func:`sssfab.diffusion.probing.spacing_of`)."""
        return probing.spacing_of(window, self.window(kappa, sigma_a, grid, boundaries))

    def responses(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
                  boundaries: Boundaries = Boundaries()) -> np.ndarray:
        """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2), as :func:`sssfab.diffusion.reference.responses`."""
        spacing = self._spacing(kappa, sigma_a, grid, window, boundaries)
        if self.implementation == "opencl":
            from . import opencl as diffusion_cl

            return diffusion_cl.responses(kappa, sigma_a, grid, window, boundaries, spacing=spacing,
                                          **self._opencl_options())
        return probing.responses(kappa, sigma_a, grid, window, boundaries, spacing=spacing,
                                 tolerance=self.tolerance, workers=self.workers)

    def objective_and_gradient(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                               boundaries: Boundaries = Boundaries(), *, tied: bool = False):
        """E and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3], as :func:`sssfab.diffusion.reference.objective_and_gradient`;
        ``tied``: per group of equal channels instead, as :func:`sssfab.diffusion.probing.objective_and_gradient`."""
        window = (target.shape[2] - 1) // 2 if target.ndim == 5 else 0
        spacing = self._spacing(kappa, sigma_a, grid, window, boundaries)
        if self.implementation == "opencl":
            from . import opencl as diffusion_cl

            return diffusion_cl.objective_and_gradient(kappa, sigma_a, grid, target, boundaries, spacing=spacing,
                                                       tied=tied, **self._opencl_options())
        return probing.objective_and_gradient(kappa, sigma_a, grid, target, boundaries, spacing=spacing,
                                              tolerance=self.tolerance, workers=self.workers, tied=tied)

    def objective_and_depth_gradient(self, volume: LayeredVolume, materials, target: np.ndarray,
                                     boundaries: Boundaries = Boundaries()):
        """E (Eq. 3, probed) of a layered volume against ``target`` [Ny, Nx, 2W+1, 2W+1, 3] (mm^-2) and
        dE/d(boundary depth) [Ny, Nx, N_l + 1] (per mm, :func:`sssfab.volume.boundary_gradient`) on the
        simulation grid; ``materials`` as :meth:`voxelise`. Channels whose coefficients are equal in every
        material are tied (module docstring). The sources have no column gains: this is the gradient of E in the
        depths as it stands (:class:`DepthObjective` holds the gains of its start volume)."""
        kappa, sigma_a, grid = self.voxelise(volume, materials)
        coefficients = [np.array([getattr(m, name) for m in materials]) for name in ("sigma_t_prime", "sigma_a")]
        groups = probing.channel_groups(kappa, sigma_a)
        tied = probing.channel_groups(*coefficients) == groups
        value, d_kappa, d_sigma = self.objective_and_gradient(kappa, sigma_a, grid, target, boundaries, tied=tied)
        gradient = boundary_gradient(volume, materials, grid.hz, d_kappa, d_sigma, groups if tied else None)
        return value, gradient

    def uses_direct_solves(self, grid: Grid) -> bool:
        """Whether the reference implementation solves this grid's lights all at once (:mod:`.direct`)."""
        return self.implementation == "reference" and grid.shape[1] * grid.shape[2] <= self.direct_max_columns

    def depth_objective(self, volume: LayeredVolume, materials, target: np.ndarray,
                        boundaries: Boundaries = Boundaries()) -> "DepthObjective":
        """E of ``volume``'s boundary depths against ``target`` windows [Ny, Nx, 2W+1, 2W+1, 3] (mm^-2), for an
        optimiser: :class:`DepthObjective`."""
        return DepthObjective(self, volume, materials, target, boundaries)

    def _opencl_options(self) -> dict:
        return {"device": self.device, "precision": None if self.precision == "auto" else self.precision}


class DepthObjective:
    """E (Eq. 3) of a layered volume's boundary depths against a target, and its gradient, for an optimiser.

    What must not change between the iterates of one optimisation is fixed at
    construction from the start volume: the materials of every layer, the
    simulation grid (its z cells follow the volume's thickness, which is
    kept), the target's window, where lights are probed their spacing, and
    the columns' source gains (:attr:`gains`, with the engine's
    ``layered_totals``; else None), so that E is one continuous function of the depths. Volumes of up to
    ``direct_max_columns`` columns are solved directly (every light at once,
    exact, :mod:`.direct`), larger ones by probing (:mod:`.probing`).

    ``depths`` are the volume's boundaries [Ny, Nx, N_l + 1] (mm). Each call
    counts as one diffusion evaluation, an objective alone or with its gradient
    (:attr:`evaluations`).
    """

    def __init__(self, engine: Engine, volume: LayeredVolume, materials, target: np.ndarray,
                 boundaries: Boundaries = Boundaries()):
        self.engine, self.start, self.materials, self.boundaries = engine, volume, list(materials), boundaries
        self.target = np.asarray(target, dtype=float)
        ny, nx = volume.materials.shape[:2]
        if self.target.shape[:2] != (ny, nx) or self.target.ndim != 5:
            raise ValueError(f"target {self.target.shape}: expected the volume's {ny} x {nx} windows")
        self.window = (self.target.shape[2] - 1) // 2
        kappa, sigma_a, self.grid = engine.voxelise(volume, self.materials)
        self.direct = engine.uses_direct_solves(self.grid)
        self.spacing = None if self.direct else engine._spacing(kappa, sigma_a, self.grid, self.window, boundaries)
        self.gains = (normalisation.column_gains(volume, self.materials, kappa, sigma_a, self.grid, boundaries)
                      if engine.layered_totals else None)
        coefficients = [np.array([getattr(m, name) for m in self.materials]) for name in ("sigma_t_prime", "sigma_a")]
        self.groups = probing.channel_groups(*coefficients)
        self.norm = self.grid.pixel_area**2 * float(np.sum(self.target**2))
        self.evaluations = {"objective": 0, "gradient": 0}

    def volume(self, depths: np.ndarray) -> LayeredVolume:
        """The start volume with boundary depths ``depths`` (mm)."""
        return LayeredVolume(self.start.material_names, self.start.materials, np.asarray(depths, dtype=float),
                             self.start.voxel_mm)

    def _fields(self, depths):
        volume = self.volume(depths)
        kappa, sigma_a, grid = self.engine.voxelise(volume, self.materials)
        if grid != self.grid:
            raise ValueError("the simulation grid changed: the volume's thickness must stay fixed")
        return volume, kappa, sigma_a

    def responses(self, depths: np.ndarray) -> np.ndarray:
        """The volume's windows [Ny, Nx, 2W+1, 2W+1, 3] (mm^-2)."""
        _, kappa, sigma_a = self._fields(depths)
        self.evaluations["objective"] += 1
        if self.direct:
            return direct.responses(kappa, sigma_a, self.grid, self.window, self.boundaries, self.gains)
        return probing.responses(kappa, sigma_a, self.grid, self.window, self.boundaries, spacing=self.spacing,
                                 tolerance=self.engine.tolerance, workers=self.engine.workers, gains=self.gains)

    def value(self, depths: np.ndarray) -> float:
        """E at ``depths``."""
        return self.grid.pixel_area**2 * float(np.sum((self.responses(depths) - self.target) ** 2))

    def value_and_gradient(self, depths: np.ndarray) -> tuple[float, np.ndarray]:
        """E and dE/d(depth) [Ny, Nx, N_l + 1] (per mm; 0 for the outer faces and absent layers)."""
        volume, kappa, sigma_a = self._fields(depths)
        self.evaluations["gradient"] += 1
        if self.direct:
            # The cells the free boundaries cross, and those above (a boundary on a face takes both).
            cells = np.searchsorted(cell_tops(self.grid.hz), volume.boundaries[free_boundaries(volume.materials)],
                                    side="right") - 1
            layers = np.unique(np.concatenate([cells, cells - 1]))
            value, d_kappa, d_sigma, _ = direct.objective_and_gradient(kappa, sigma_a, self.grid, self.target,
                                                                       self.boundaries, layers=layers, gains=self.gains)
            gradient = boundary_gradient(volume, self.materials, self.grid.hz, d_kappa, d_sigma)
        else:
            groups = probing.channel_groups(kappa, sigma_a)
            tied = self.groups == groups
            value, d_kappa, d_sigma = probing.objective_and_gradient(
                kappa, sigma_a, self.grid, self.target, self.boundaries, spacing=self.spacing,
                tolerance=self.engine.tolerance, workers=self.engine.workers, tied=tied, gains=self.gains)
            gradient = boundary_gradient(volume, self.materials, self.grid.hz, d_kappa, d_sigma,
                                         groups if tied else None)
        return value, gradient
