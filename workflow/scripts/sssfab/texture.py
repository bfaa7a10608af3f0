"""The colour texture on the top film, and its iteration with the volume (paper Sec. 3, "Surface Texture").

The film transmits T(x) per channel (1 clear, 0 opaque) on the way in and on
the way out, so a volume of BSSRDF R'_d appears as T(x_i) T(x_o) R'_d(x_i, x_o).
The texture that best matches a target R_d minimises Eq. 3,

    E(T) = sum_i sum_{o in W(i)} (R_d(i, o) - T_i T_o R'_d(i, o))^2.

Eq. 4 (garbled in the scan) is its least-squares update: with the texture of
every other pixel held, dE/dT_x = 0. Pixel x appears as the point of entry and
as the point of exit of its window's pairs, and once as both (o = x, where the
model is T_x^2 R'(x, x)); with, per channel,

    S1 = sum_{o != x} [R_d(x, o) T_o R'_d(x, o) + R_d(o, x) T_o R'_d(o, x)],
    S2 = sum_{o != x} [(T_o R'_d(x, o))^2 + (T_o R'_d(o, x))^2],
    a = R'_d(x, x)^2,  c = R_d(x, x) R'_d(x, x),

dE/dT_x = 0 is the cubic 2 a T^3 + (S2 - 2 c) T - S1 = 0. Its left side is
-S1 <= 0 at T = 0 and convex for T > 0, so it has one positive root, which
Newton's method reaches monotonically from any point to its right (from
T = 1, the film's clear end, after clipping). Without the pair o = x this is
the scan's quotient T_x = S1 / S2; holding T_x in T_x^2 R'(x, x) at its current
value instead (the quotient with that term added) makes the update of a
uniform texture T <- T*^2 / T, which only oscillates. The update runs over all
pixels at once (``UPDATES`` sweeps or until no value changes by more than
``UPDATE_TOLERANCE``), clipped to [t_min, 1]: the film only absorbs, and
t_min is its darkest ink. For a target that is exactly T* T* R'_d the exact
texture T* is the fixed point (tests).

Iteration (:func:`iterate`): each round updates the texture from the volume's
R'_d and, unless the texture changed by less than ``tolerance`` (largest
change of a pixel and channel) or it was the ``max_rounds``-th round,
re-optimises the depths from the current volume for ``iterations`` iterations
(:func:`sssfab.mapping.optimize`) against the target modulated by the film,
R_d / (T(x_i) T(x_o)). The texture written is thus the best for the volume
written.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from . import config
from .bssrdf import window_gather
from .logs import Progress

LOG = logging.getLogger(__name__)

UPDATES = 200  # most sweeps of the texture update per round
UPDATE_TOLERANCE = 1e-7  # a sweep that changes no texture value by more than this ends the update
NEWTON_STEPS = 30  # Newton steps on each pixel's cubic


@dataclass(frozen=True)
class TextureSettings:
    """The config's ``texture`` section (module docstring)."""

    enabled: bool
    t_min: float
    tolerance: float
    max_rounds: int
    iterations: int

    @classmethod
    def from_config(cls, section: dict) -> "TextureSettings":
        return cls(**config.with_defaults("texture", section))


def _positive_root(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The positive root of 2 a T^3 + b T - c (a, c >= 0), or 1 where it lies above 1 (module docstring)."""
    t = np.ones_like(c)
    for _ in range(NEWTON_STEPS):
        value = 2.0 * a * t**3 + b * t - c
        slope = 6.0 * a * t**2 + b
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where((value > 0) & (slope > 0), value / slope, 0.0)
        t = t - step
    return t


def update(target: np.ndarray, predicted: np.ndarray, texture: np.ndarray, t_min: float,
           sweeps: int = UPDATES) -> np.ndarray:
    """Eq. 4 (module docstring): the texture [Ny, Nx, 3] that best modulates ``predicted`` towards ``target``
    (windows [Ny, Nx, 2W+1, 2W+1, 3], mm^-2), from ``texture``, clipped to [t_min, 1]."""
    ny, nx = texture.shape[:2]
    window = (target.shape[2] - 1) // 2
    pixels, inside = window_gather((ny, nx), window)
    n = ny * nx
    r = target.reshape(n, -1, 3)
    p = predicted.reshape(n, -1, 3)
    centre = window * (2 * window + 1) + window
    mask = inside.reshape(n, -1).copy()
    mask[:, centre] = False  # the pair o = x is the cubic's own term
    flat_pixels = pixels.reshape(n, -1)
    exits = flat_pixels[mask]
    a = p[:, centre] ** 2
    c = r[:, centre] * p[:, centre]
    t = texture.reshape(n, 3).copy()
    for _ in range(sweeps):
        t_o = np.where(mask[..., None], t[flat_pixels], 0.0)  # T of each window pixel [n, w, 3]
        # x as the point of entry: sums over its own window; as the point of exit: each light i adds
        # R(i, x) T_i R'(i, x) and (T_i R'(i, x))^2 at x = o
        entry = np.broadcast_to(t[:, None, :], r.shape)[mask]
        s1 = np.sum(r * t_o * p, axis=1)
        s2 = np.sum((t_o * p) ** 2, axis=1)
        for channel in range(3):
            s1[:, channel] += np.bincount(exits, (r[mask] * entry * p[mask])[:, channel], n)
            s2[:, channel] += np.bincount(exits, ((entry * p[mask]) ** 2)[:, channel], n)
        new = np.clip(_positive_root(a, s2 - 2.0 * c, s1), t_min, 1.0)
        change = float(np.max(np.abs(new - t)))
        t = new
        if change < UPDATE_TOLERANCE:
            break
    return t.reshape(ny, nx, 3)


def modulated(target: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """R_d(x_i, x_o) / (T(x_i) T(x_o)) over the target's windows: what the volume must reproduce under the film."""
    ny, nx = texture.shape[:2]
    window = (target.shape[2] - 1) // 2
    pixels, inside = window_gather((ny, nx), window)
    flat = texture.reshape(ny * nx, 3)
    product = flat[:, None, None, :] * np.where(inside[..., None], flat[pixels], 1.0)
    return target / product.reshape(target.shape)


def apply(predicted: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """T(x_i) T(x_o) R'_d(x_i, x_o): the volume's windows as seen through the film."""
    return predicted / modulated(np.ones_like(predicted), texture)


@dataclass
class TextureResult:
    """The texture [Ny, Nx, 3], the depths it goes with, the volume's responses there (windows), and each round's
    record."""

    texture: np.ndarray
    depths: np.ndarray
    predicted: np.ndarray
    rounds: list = field(default_factory=list)


def iterate(problem_for, depths: np.ndarray, target: np.ndarray, settings: TextureSettings, optimise) -> TextureResult:
    """The texture and the volume in turn (module docstring).

    ``problem_for(target)``: the depth objective against a (modulated) target;
    ``optimise(problem, depths)``: its optimisation from ``depths``, returning
    the new depths. The first round starts from the volume as optimised for the
    bare target.
    """
    ny, nx = target.shape[:2]
    texture = np.ones((ny, nx, 3))
    rounds = []
    problem = problem_for(target)
    predicted = problem.responses(depths)
    progress = Progress("texture", settings.max_rounds, "rounds at most", interval_s=0.0)
    for round_index in range(settings.max_rounds):
        new = update(target, predicted, texture, settings.t_min)
        change = float(np.max(np.abs(new - texture)))
        texture = new
        seen = apply(predicted, texture)
        error = float(np.sum((seen - target) ** 2) / np.sum(target**2))
        rounds.append({"round": round_index, "texture_change": change, "relative_error": error,
                       "texture_range": [float(texture.min()), float(texture.max())]})
        LOG.info("texture round %d: largest change %.4g, Eq. 5 through the film %.5g", round_index, change, error)
        if change < settings.tolerance or round_index == settings.max_rounds - 1:
            progress.finish()
            break
        progress.advance(note=f"Eq. 5 through the film {error:.5g}")
        problem = problem_for(modulated(target, texture))
        depths = optimise(problem, depths)
        predicted = problem.responses(depths)
    return TextureResult(texture, depths, predicted, rounds)


@dataclass(frozen=True)
class Textured:
    """The texture stage's result: the texture, the final volume, the responses of the volume alone and through
    the film (windows, mm^-2), and the record."""

    texture: np.ndarray
    volume: object
    predicted: np.ndarray
    seen: np.ndarray
    record: dict


def texture_volume(engine, volume, materials, target, hardware, settings: TextureSettings, mapping) -> Textured:
    """The texture stage: the texture and the volume iterated (module docstring) from the optimised ``volume``
    against ``target`` (a LocalBSSRDF); every volume it writes is on the z grid and checked."""
    from .diffusion.reference import Boundaries
    from .mapping import check_constraints, materials_of, optimize, quantize

    materials = materials_of(volume, materials)
    boundaries = Boundaries(eta=materials[0].eta)
    problems = []

    def problem_for(windows):
        problems.append(engine.depth_objective(volume, materials, windows, boundaries))
        return problems[-1]

    def optimise(problem, depths):
        result = optimize(problem, depths, hardware, mapping, max_iterations=settings.iterations)
        return quantize(result.depths, volume.materials, hardware)

    result = iterate(problem_for, volume.boundaries, target.windows, settings, optimise)
    final = problems[-1].volume(result.depths)
    check_constraints(final, hardware)
    predicted = result.predicted
    seen = apply(predicted, result.texture)
    record = {
        "rounds": result.rounds,
        "relative_error_volume": target.relative_error(predicted),
        "relative_error_with_film": target.relative_error(seen),
        "texture_range": [float(result.texture.min()), float(result.texture.max())],
        "evaluations": {kind: sum(problem.evaluations[kind] for problem in problems)
                        for kind in ("objective", "gradient")},
    }
    LOG.info("texture: Eq. 5 of the volume %.5g, through the film %.5g", record["relative_error_volume"],
             record["relative_error_with_film"])
    return Textured(result.texture, final, predicted, seen, record)
