"""The evaluation's pictures (:mod:`sssfab.evaluation`): renders, error maps, profiles, the gamut placement.

Drawn with :mod:`sssfab.render`'s helpers and styling; one function per picture, each returning its figure.
"""

from __future__ import annotations

import numpy as np
from matplotlib.lines import Line2D

from .evaluation import Evaluation, pixel_errors, point_profile, scan_error, window_profile
from .io import CHANNEL_NAMES
from .render import CHANNEL_COLOURS, _figure, _image_panel, _save_png, _style_profile_axes, plot_gamut_map, tone_map

OUT_OF_GAMUT_STYLE = {"marker": "x", "color": "crimson", "markersize": 4, "linestyle": ""}
IN_GAMUT_STYLE = {"marker": ".", "color": "black", "markersize": 3, "linestyle": ""}


def plot_renders(evaluation: Evaluation, path):
    """The target and the volume as made side by side under each light (tone-mapped with the target's white),
    the volume's panel titled with E_r of that image."""
    pitch = evaluation.target.pitch_mm
    figure, axes = _figure(2 * len(evaluation.lights), columns=4)
    for k, light in enumerate(evaluation.lights):
        target, predicted = evaluation.target_images[k], evaluation.predicted_images[k]
        white = float(np.percentile(target, 99))
        error, _ = scan_error(target, predicted)
        _image_panel(axes[2 * k], tone_map(target, white), pitch, f"target, {light.name}")
        _image_panel(axes[2 * k + 1], tone_map(predicted, white), pitch, f"volume as made, E_r {error:.3g}")
    _save_png(figure, path)
    return figure


def plot_errors(evaluation: Evaluation, path):
    """Per pixel: the relative error (I' - I) / I of each channel under uniform light, Eq. 5 of its window, and
    whether it is in the gamut."""
    pitch = evaluation.target.pitch_mm
    ny, nx = evaluation.target.shape
    extent = (0.0, nx * pitch, ny * pitch, 0.0)
    figure, axes = _figure(5, columns=3)
    target, predicted = evaluation.target_images[0], evaluation.predicted_images[0]
    relative = (predicted - target) / np.where(target > 0, target, np.inf)
    limit = max(float(np.abs(relative).max()), 1e-6)
    for c, ax in enumerate(axes[:3]):
        shown = ax.imshow(relative[..., c], cmap="RdBu_r", vmin=-limit, vmax=limit, extent=extent,
                          interpolation="nearest")
        figure.colorbar(shown, ax=ax, label="(I' - I) / I")
        ax.set_title(f"uniform light, {CHANNEL_NAMES[c]}: RMS {np.sqrt(np.mean(relative[..., c] ** 2)):.3g}",
                     fontsize="medium")
    per_pixel = pixel_errors(evaluation.target.windows, evaluation.predicted)
    shown = axes[3].imshow(np.log10(np.maximum(per_pixel, 1e-12)), cmap="magma", extent=extent,
                           interpolation="nearest")
    figure.colorbar(shown, ax=axes[3], label="log$_{10}$ Eq. 5 of the window")
    axes[3].set_title(f"Eq. 5 per pixel: median {np.median(per_pixel):.3g}, max {per_pixel.max():.3g}",
                      fontsize="medium")
    inside = evaluation.inside.sum(axis=-1)
    shown = axes[4].imshow(inside, cmap="RdYlGn", vmin=0, vmax=3, extent=extent, interpolation="nearest")
    figure.colorbar(shown, ax=axes[4], label="channels in the gamut", ticks=[0, 1, 2, 3])
    axes[4].set_title(f"gamut: {np.mean(inside < 3):.0%} of the pixels out in some channel", fontsize="medium")
    for ax in axes:
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    _save_png(figure, path)
    return figure


def plot_profiles(evaluation: Evaluation, path):
    """The scattering profiles of target (solid) and volume as made (dashed) at each point (Figure 6)."""
    pitch = evaluation.target.pitch_mm
    figure, axes = _figure(len(evaluation.points), columns=3)
    for ax, point in zip(axes, evaluation.points):
        for windows, style, label in ((evaluation.target.windows, "-", "target"),
                                      (evaluation.predicted, "--", "volume as made")):
            radius, values = point_profile(windows, point, pitch)
            for c, (name, colour) in enumerate(zip(CHANNEL_NAMES, CHANNEL_COLOURS)):
                positive = values[:, c] > 0
                ax.plot(radius[positive], values[positive, c], style, color=colour, marker=".",
                        markersize=3, linewidth=1.0, label=f"{name} {label}")
        _style_profile_axes(ax, f"profile at (y={point[0]}, x={point[1]})")
        ax.legend(fontsize="x-small", ncols=2)
    _save_png(figure, path)
    return figure


def plot_gamut(evaluation: Evaluation, gamut_map, materials, path):
    """The gamut map (:func:`sssfab.render.plot_gamut_map`) with the target's pixels placed on it by their
    homogeneous fit, per channel: dots in the gamut, crosses out of it (or off the map)."""
    figure = plot_gamut_map(gamut_map, materials, path)
    fit, inside = evaluation.fit, evaluation.inside
    for c, ax in enumerate(figure.axes[:3]):
        s, a, ok = fit.sigma_s_prime[..., c].ravel(), fit.sigma_a[..., c].ravel(), inside[..., c].ravel()
        ax.plot(s[ok], a[ok], **IN_GAMUT_STYLE)
        ax.plot(s[~ok], a[~ok], **OUT_OF_GAMUT_STYLE)
    figure.axes[0].legend(handles=[Line2D([], [], label="target pixel in the gamut", **IN_GAMUT_STYLE),
                                   Line2D([], [], label="out of the gamut or off the map", **OUT_OF_GAMUT_STYLE)],
                          fontsize="x-small", loc="upper left")
    gamut = evaluation.metrics["out_of_gamut"]
    figure.suptitle(f"the target's {inside.shape[0] * inside.shape[1]} pixels by their homogeneous fit: "
                    f"{np.mean(~inside.all(axis=-1)):.0%} on cells out of the map's gamut in some channel; "
                    f"{gamut['share']:.0%} with no layout within Eq. 5 {gamut['threshold']:g}")
    _save_png(figure, path)
    return figure


def plot_verification(checks, pitch_mm: float, path):
    """Per point of the Monte Carlo check (:mod:`sssfab.verification`): the profiles of the Monte Carlo (dots with
    their standard error, clipped above zero on the log axis), the diffusion prediction (dashed) and the target
    (solid), a colour per channel."""
    figure, axes = _figure(len(checks), columns=3)
    for ax, check in zip(axes, checks):
        radius, mc = window_profile(check.monte_carlo, check.compared, pitch_mm)
        _, variance = window_profile(check.stderr**2, check.compared, pitch_mm, total=True)
        _, counts = window_profile(np.ones_like(check.stderr[..., :1]), check.compared, pitch_mm, total=True)
        error = np.sqrt(variance) / counts  # the standard error of each class's mean
        for c, colour in enumerate(CHANNEL_COLOURS):
            for window, style in ((check.target, "-"), (check.predicted, "--")):
                _, values = window_profile(window, check.compared, pitch_mm)
                positive = values[:, c] > 0
                ax.plot(radius[positive], values[positive, c], style, color=colour, linewidth=1.0)
            positive = mc[:, c] > 0
            below = np.minimum(error[positive, c], 0.9 * mc[positive, c])
            ax.errorbar(radius[positive], mc[positive, c], yerr=(below, error[positive, c]), color=colour,
                        marker="o", markersize=2.5, linestyle="", elinewidth=0.8)
        metrics = check.metrics
        _style_profile_axes(ax, f"(y={check.point[0]}, x={check.point[1]}): MC vs prediction "
                                f"{metrics['to_prediction']:.2g}, vs target {metrics['to_target']:.2g}")
        handles = [Line2D([], [], color="black", linestyle="-", label="target"),
                   Line2D([], [], color="black", linestyle="--", label="diffusion prediction"),
                   Line2D([], [], color="black", marker="o", markersize=2.5, linestyle="", label="Monte Carlo")]
        handles += [Line2D([], [], color=colour, label=name) for name, colour in zip(CHANNEL_NAMES, CHANNEL_COLOURS)]
        ax.legend(handles=handles, fontsize="x-small", ncols=2)
    _save_png(figure, path)
    return figure
