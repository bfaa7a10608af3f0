"""The machine's layout constraints and the layered volume that is fabricated.

A :class:`LayeredVolume` holds, per surface column (y, x), the basis material
of each layer and the continuous depths of the layer boundaries (mm, z
downward from the top surface, layers top first). Absent layers (a column with
fewer layers than the volume allows) have material -1 and zero thickness.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from . import config, io


@dataclass(frozen=True)
class Hardware:
    """The config's ``hardware`` section: the layout constraints of a machine (paper Sec. 4 and 5), lengths in mm."""

    name: str
    kind: str
    n_layers: int
    min_layer_mm: float
    voxel_mm: tuple[float, float, float]
    volume_mm: tuple[float, float, float]
    max_boundary_step_mm: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "voxel_mm", tuple(float(v) for v in self.voxel_mm))
        object.__setattr__(self, "volume_mm", tuple(float(v) for v in self.volume_mm))
        config.with_defaults("hardware", self.to_config())
        problems = []
        voxel, volume = self.voxel_mm, self.volume_mm
        steps = volume[2] / voxel[2]
        if abs(steps - round(steps)) > 1e-6:
            problems.append(f"hardware.volume_mm[2] = {volume[2]} mm is not a whole number of z steps "
                            f"hardware.voxel_mm[2] = {voxel[2]} mm")
        if self.n_layers * self.min_layer_mm > volume[2]:
            problems.append(f"hardware.n_layers * hardware.min_layer_mm = {self.n_layers} * {self.min_layer_mm} mm "
                            f"exceeds the volume thickness hardware.volume_mm[2] = {volume[2]} mm")
        if self.min_layer_mm < voxel[2] * (1.0 - 1e-9):
            problems.append(f"hardware.min_layer_mm = {self.min_layer_mm} mm is thinner than one voxel, "
                            f"hardware.voxel_mm[2] = {voxel[2]} mm")
        if self.max_boundary_step_mm is not None:
            multiple = self.max_boundary_step_mm / voxel[2]
            if abs(multiple - round(multiple)) > 1e-6:
                problems.append(f"hardware.max_boundary_step_mm = {self.max_boundary_step_mm} mm is not a whole number "
                                f"of z steps hardware.voxel_mm[2] = {voxel[2]} mm")
            if self.n_layers * (self.min_layer_mm + self.max_boundary_step_mm) > volume[2]:
                problems.append(f"hardware.n_layers * (hardware.min_layer_mm + hardware.max_boundary_step_mm) = "
                                f"{self.n_layers} * ({self.min_layer_mm} + {self.max_boundary_step_mm}) mm exceeds "
                                f"the volume thickness hardware.volume_mm[2] = {volume[2]} mm (a layer next to a "
                                "boundary step is kept that much thicker)")
        for axis, (step, size) in enumerate(zip(voxel, volume)):
            if step > size:
                problems.append(f"hardware.voxel_mm[{axis}] = {step} mm is larger than hardware.volume_mm[{axis}] = "
                                f"{size} mm")
        if problems:
            raise config.ConfigError(problems)

    @classmethod
    def from_config(cls, section: dict) -> "Hardware":
        """The hardware of a config's ``hardware`` section (absent keys take the schema's defaults)."""
        return cls(**config.with_defaults("hardware", section))

    def to_config(self) -> dict:
        return {"name": self.name, "kind": self.kind, "n_layers": self.n_layers, "min_layer_mm": self.min_layer_mm,
                "voxel_mm": list(self.voxel_mm), "volume_mm": list(self.volume_mm),
                "max_boundary_step_mm": self.max_boundary_step_mm}

    def material_problems(self, names) -> list[str]:
        """What keeps ``names``, the basis materials, from filling the layers (adjacent layers differ)."""
        if len(names) == 1 and self.n_layers > 1:
            return [f"hardware.n_layers = {self.n_layers} cannot be filled with the single material '{names[0]}' "
                    "(adjacent layers of one material are one layer); use n_layers: 1 or add materials"]
        return []

    @property
    def one_material_per_layer(self) -> bool:
        """Whether each layer is one material across the whole volume: a mill cuts a layer from one block; a
        printer places its materials voxel by voxel."""
        return self.kind == "mill"

    @property
    def z_step_mm(self) -> float:
        return self.voxel_mm[2]

    @property
    def total_steps(self) -> int:
        """Volume thickness in z steps."""
        return int(round(self.volume_mm[2] / self.voxel_mm[2]))

    @property
    def min_steps(self) -> int:
        """Minimal layer thickness in z steps (rounded up to the machine's step)."""
        return int(math.ceil(self.min_layer_mm / self.voxel_mm[2] - 1e-9))

    @property
    def columns(self) -> tuple[int, int]:
        """Surface resolution (Ny, Nx)."""
        return (int(round(self.volume_mm[1] / self.voxel_mm[1])), int(round(self.volume_mm[0] / self.voxel_mm[0])))


FACE_TOLERANCE_MM = 1e-9  # a boundary this close to a cell face lies on it (boundary_gradient)

Layout = tuple[tuple[int, int], ...]
"""A column's layer layout: ((material index, thickness in z steps), ...) top first."""


def check_layout(layout: Layout, hardware: Hardware, n_materials: int) -> None:
    """Raise ValueError if a layout breaks the machine's constraints."""
    if not 1 <= len(layout) <= hardware.n_layers:
        raise ValueError(f"layout has {len(layout)} layers; the machine allows 1 to {hardware.n_layers}")
    for (mat, steps), below in zip(layout, layout[1:] + ((None, None),)):
        if not 0 <= mat < n_materials:
            raise ValueError(f"layout material index {mat} out of range 0..{n_materials - 1}")
        if steps < hardware.min_steps:
            raise ValueError(f"layer of {steps * hardware.z_step_mm:.3f} mm is thinner than the minimum")
        if mat == below[0]:
            raise ValueError("adjacent layers of one material must be merged into one layer")
    if sum(steps for _, steps in layout) != hardware.total_steps:
        raise ValueError("layout thickness differs from the volume thickness")


@dataclass(frozen=True)
class LayeredVolume:
    """Materials [Ny, Nx, N_l] (int, -1 where absent) and boundary depths [Ny, Nx, N_l + 1] in mm.

    ``boundaries[..., 0]`` is 0 (the top surface) and ``boundaries[..., -1]`` the
    volume thickness; layer l spans boundaries[..., l] to boundaries[..., l + 1].
    """

    material_names: tuple[str, ...]
    materials: np.ndarray
    boundaries: np.ndarray
    voxel_mm: tuple[float, float, float]

    def __post_init__(self):
        ny, nx, n_l = self.materials.shape
        if self.boundaries.shape != (ny, nx, n_l + 1):
            raise ValueError(f"boundaries {self.boundaries.shape} must be [{ny}, {nx}, {n_l + 1}]")
        if np.any(np.diff(self.boundaries, axis=-1) < -1e-12):
            raise ValueError("layer boundaries must not decrease with depth")
        if self.materials.max() >= len(self.material_names) or self.materials.min() < -1:
            raise ValueError("material indices out of range")

    @classmethod
    def homogeneous(cls, layout: Layout, hardware: Hardware, material_names) -> "LayeredVolume":
        """The same layout under every surface column."""
        ny, nx = hardware.columns
        n_l = hardware.n_layers
        materials = np.full(n_l, -1, dtype=np.int16)
        depths = np.full(n_l + 1, hardware.volume_mm[2])
        depths[0] = 0.0
        position = 0
        for index, (mat, steps) in enumerate(layout):
            materials[index] = mat
            position += steps
            depths[index + 1] = position * hardware.z_step_mm
        return cls(
            material_names=tuple(material_names),
            materials=np.broadcast_to(materials, (ny, nx, n_l)).copy(),
            boundaries=np.broadcast_to(depths, (ny, nx, n_l + 1)).copy(),
            voxel_mm=tuple(hardware.voxel_mm),
        )

    @property
    def thickness_mm(self) -> np.ndarray:
        """Layer thicknesses [Ny, Nx, N_l] in mm."""
        return np.diff(self.boundaries, axis=-1)

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        """The block the volume fills: x, y (its columns times their pitch) and its thickness (mm)."""
        ny, nx = self.materials.shape[:2]
        return (nx * self.voxel_mm[0], ny * self.voxel_mm[1], float(self.boundaries[..., -1].max()))

    def save(self, path) -> None:
        """Write the volume as NPZ (arrays plus a JSON header)."""
        header = json.dumps({"material_names": list(self.material_names), "voxel_mm": list(self.voxel_mm)})
        with io.atomic_path(path) as tmp:
            np.savez_compressed(tmp, header=np.array(header), materials=self.materials, boundaries=self.boundaries)

    @classmethod
    def load(cls, path) -> "LayeredVolume":
        try:
            with np.load(path) as data:
                header = json.loads(str(data["header"]))
                materials, boundaries = data["materials"], data["boundaries"]
        except (OSError, KeyError, ValueError) as error:
            raise io.InputError(f"{path}: not a layered-volume file ({error})") from error
        try:
            return cls(tuple(header["material_names"]), materials, boundaries, tuple(header["voxel_mm"]))
        except ValueError as error:
            raise io.InputError(f"{path}: {error}") from error


def cell_tops(hz: np.ndarray) -> np.ndarray:
    """The depth of the top face of each layer of cells hz [nz] (mm), and of the bottom last: [nz + 1]."""
    return np.concatenate([[0.0], np.cumsum(hz)])


def voxelise(volume: LayeredVolume, materials, nz: int, z_cells=None):
    """kappa = 1 / (3 sigma_t') and sigma_a [nz, Ny, Nx, 3] on nz cells over the volume's thickness: equal
    ones, or ``z_cells`` [nz] deep (mm, top first, summing to the thickness: a graded grid).

    A cell that a boundary crosses blends the materials of the two layers by the
    fraction of the cell each holds (paper Eq. 12), so kappa and sigma_a are
    piecewise linear, and the error differentiable, in the boundary depths.
    ``materials``: the :class:`sssfab.material.Material` of each index of
    ``volume.materials``. Returns (kappa, sigma_a, the cells' mean depth in mm).
    """
    thickness = float(volume.boundaries[..., -1].max())
    if z_cells is None:
        hz = np.full(nz, thickness / nz)
    else:
        hz = np.asarray(z_cells, dtype=float)
        if hz.shape != (nz,) or not np.all(hz > 0) or not math.isclose(float(hz.sum()), thickness, rel_tol=1e-9):
            raise ValueError(f"z_cells must be {nz} positive depths summing to the thickness {thickness} mm")
    kappa_of = np.array([1.0 / (3.0 * m.sigma_t_prime) for m in materials])
    sigma_of = np.array([m.sigma_a for m in materials])
    top, depth = cell_tops(hz)[:-1, None, None, None], hz[:, None, None, None]
    upper, lower = volume.boundaries[None, ..., :-1], volume.boundaries[None, ..., 1:]
    fraction = np.clip(np.minimum(top + depth, lower) - np.maximum(top, upper), 0.0, depth) / depth  # [nz, Ny, Nx, N_l]
    present = volume.materials >= 0
    index = np.where(present, volume.materials, 0)
    kappa = np.einsum("zyxl,yxlc->zyxc", fraction * present, kappa_of[index])
    sigma_a = np.einsum("zyxl,yxlc->zyxc", fraction * present, sigma_of[index])
    return kappa, sigma_a, thickness / nz


def boundary_gradient(volume: LayeredVolume, materials, hz, d_kappa: np.ndarray, d_sigma_a: np.ndarray,
                      channels: list[list[int]] | None = None):
    """dE/d(depth of each inner boundary) [Ny, Nx, N_l + 1] from dE/dkappa and dE/dsigma_a per cell.

    Moving the boundary between layers l-1 and l down by dh changes only the cell
    that holds it, by dkappa = (kappa_{l-1} - kappa_l) dh / hz (and likewise
    sigma_a): the derivative of the blend of :func:`voxelise` (Eq. 11 and 12).
    The outer faces and boundaries next to an absent layer get 0. A boundary on a
    face between two cells (within ``FACE_TOLERANCE_MM``) gets the mean of the
    slopes of the cells above and below: E is piecewise linear in the depth
    there, with a kink, and this is its central derivative. ``hz``: the cells'
    depth (mm), or each layer's [nz] on a graded grid.

    ``channels``: what the gradients' last axis holds, entry g the sum over the channels of group g
    (tied channels, whose coefficients are equal in every material); default one entry per channel.
    """
    kappa_of = np.array([1.0 / (3.0 * m.sigma_t_prime) for m in materials])
    sigma_of = np.array([m.sigma_a for m in materials])
    channels = [[c] for c in range(kappa_of.shape[1])] if channels is None else channels
    if d_kappa.shape[-1] != len(channels) or d_sigma_a.shape != d_kappa.shape:
        raise ValueError(f"dE/dkappa {d_kappa.shape} and dE/dsigma_a {d_sigma_a.shape} must have one entry per "
                         f"channel group {channels} last")
    for group in channels:
        for values in (kappa_of, sigma_of):
            if not np.all(values[:, group] == values[:, group[:1]]):
                raise ValueError(f"channels {group} are tied but the materials' coefficients differ in them")
    first = [group[0] for group in channels]
    kappa_of, sigma_of = kappa_of[:, first], sigma_of[:, first]
    nz = d_kappa.shape[0]
    hz = np.broadcast_to(np.asarray(hz, dtype=float), (nz,))
    tops = cell_tops(hz)
    gradient = np.zeros(volume.boundaries.shape)
    ny, nx, n_layers = volume.materials.shape
    y, x = np.mgrid[0:ny, 0:nx]
    inner = free_boundaries(volume.materials)

    def slope(cell, a, b):
        return np.sum(d_kappa[cell, y, x] * (kappa_of[a] - kappa_of[b])
                      + d_sigma_a[cell, y, x] * (sigma_of[a] - sigma_of[b]), axis=-1) / hz[cell]

    for l in range(1, n_layers):
        above, below = volume.materials[..., l - 1], volume.materials[..., l]
        depth = volume.boundaries[..., l]
        cell = np.clip(np.searchsorted(tops, depth, side="right") - 1, 0, nz - 1)
        a, b = np.where(above >= 0, above, 0), np.where(below >= 0, below, 0)
        change = slope(cell, a, b)
        # On a face between two cells E has a kink: take the mean of the slopes on its two sides.
        face = np.clip(np.rint(np.interp(depth, tops, np.arange(nz + 1))).astype(int), 1, nz - 1)
        on_face = (np.abs(depth - tops[face]) <= FACE_TOLERANCE_MM) & (nz > 1)
        change = np.where(on_face, 0.5 * (slope(face - 1, a, b) + slope(face, a, b)), change)
        gradient[..., l] = np.where(inner[..., l], change, 0.0)
    return gradient


def free_boundaries(materials: np.ndarray) -> np.ndarray:
    """[Ny, Nx, N_l + 1] True for the inner boundaries between two present layers (the depths that may move)."""
    present = materials >= 0
    free = np.zeros(materials.shape[:-1] + (materials.shape[-1] + 1,), dtype=bool)
    free[..., 1:-1] = present[..., :-1] & present[..., 1:]
    return free
