"""Images and plots for people to look at.

Plots are drawn with matplotlib's Agg canvas directly (no pyplot, so no global
backend or figure state) and written as PNG through :func:`sssfab.io.atomic_path`.
One function per plot; the helpers below hold the shared styling.
"""

from __future__ import annotations

import math

import matplotlib.patches
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colorbar import Colorbar
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import ScalarFormatter

from .bssrdf import images
from .io import CHANNEL_NAMES, atomic_path

CHANNEL_COLOURS = ("tab:red", "tab:green", "tab:blue")
PANEL_SIZE_IN = (4.2, 3.2)
DPI = 120
#: The narrowest colour range of a map of lengths (mm): a flat field shows its value, not its rounding noise.
MIN_COLOUR_SPAN_MM = 0.1
#: Share of a profile's energy, the integral of 2 pi r R(r) dr, inside the range of the profiles' energy panel.
SHOWN_ENERGY = 0.98
GAMUT_COLOUR = "tab:orange"
TARGET_STYLE = {"color": "gold", "markeredgecolor": "black", "markersize": 14}


def _figure(n_panels: int, columns: int = 3) -> tuple[Figure, list]:
    """A figure with ``n_panels`` axes in a grid of at most ``columns`` columns."""
    columns = max(1, min(columns, n_panels))
    rows = math.ceil(n_panels / columns)
    figure = Figure(figsize=(PANEL_SIZE_IN[0] * columns, PANEL_SIZE_IN[1] * rows), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, columns, squeeze=False).ravel()
    for unused in axes[n_panels:]:
        unused.set_visible(False)
    return figure, list(axes[:n_panels])


def _message_figure(text: str) -> Figure:
    """A small figure that says ``text`` (for plots with nothing to show)."""
    figure = Figure(figsize=(4.0, 1.5), dpi=DPI)
    FigureCanvasAgg(figure)
    figure.text(0.5, 0.5, text, ha="center", va="center", wrap=True)
    return figure


def _save_png(figure: Figure, path) -> None:
    """Write ``figure`` as PNG, cropped to what it draws (nothing clipped at its edges)."""
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", bbox_inches="tight", pad_inches=0.1)


def colour_range(values, min_span: float) -> tuple[float, float]:
    """(low, high) of a colour scale for ``values``: their range, widened about its middle to ``min_span``."""
    low, high = float(np.min(values)), float(np.max(values))
    middle, half = 0.5 * (low + high), 0.5 * max(high - low, min_span)
    return middle - half, middle + half


def plain_colourbar(figure: Figure, mappable, ax, label: str, values) -> Colorbar:
    """A colourbar beside ``ax`` with plain tick labels (no offset, no powers of ten); if ``values`` (the mapped
    data) are all equal, its one tick is at their value."""
    bar = figure.colorbar(mappable, ax=ax, label=label)
    formatter = ScalarFormatter(useOffset=False)
    formatter.set_scientific(False)
    bar.formatter = formatter
    low, high = float(np.min(values)), float(np.max(values))
    if high - low <= 1e-9 * max(1.0, abs(high)):
        bar.set_ticks([0.5 * (low + high)])
    return bar


def _style_profile_axes(axes, title: str) -> None:
    axes.set_yscale("log")
    axes.set_xlabel("r (mm)")
    axes.set_ylabel("R(r) (mm$^{-2}$)")
    axes.set_title(title, fontsize="medium")
    axes.grid(True, which="major", alpha=0.3)


def _lowest_value_in_fit_range(result) -> float:
    """The smallest measured value inside any channel's fit range (the plot's floor, mm^-2)."""
    r = result.measured.r
    return min(
        result.measured.values[(r >= low) & (r <= high), c].min()
        for c, (low, high) in enumerate(result.fit_range_mm)
    )


def plot_calibration(results, path) -> None:
    """Measured and fitted R(r) per channel of each calibrated material, one panel each.

    ``results``: a list of :class:`sssfab.calibration.CalibrationResult`. The
    fitted curve is solid over its channel's fit range and dotted outside it;
    the shading spans the fit ranges of all channels; the legend gives the
    fitted coefficients. With no results the figure says there are no measured
    materials.
    """
    if not results:
        _save_png(_message_figure("No measured materials: all basis materials come from the config."), path)
        return
    figure, panels = _figure(len(results))
    for axes, result in zip(panels, results):
        material = result.material
        measured, fitted = result.measured, result.fitted
        axes.axvspan(result.fit_range_mm[:, 0].min(), result.fit_range_mm[:, 1].max(), color="0.5", alpha=0.12,
                     linewidth=0)
        for c, (name, colour) in enumerate(zip(CHANNEL_NAMES, CHANNEL_COLOURS)):
            low, high = result.fit_range_mm[c]
            inside = (fitted.r >= low) & (fitted.r <= high)
            positive = measured.values[:, c] > 0
            axes.plot(measured.r[positive], measured.values[positive, c], ".", color=colour, markersize=3, alpha=0.6)
            axes.plot(fitted.r, fitted.values[:, c], ":", color=colour, linewidth=0.8)
            axes.plot(fitted.r[inside], fitted.values[inside, c], "-", color=colour, linewidth=1.2,
                      label=f"{name}: $\\sigma_s'$={material.sigma_s_prime[c]:.3g}, "
                            f"$\\sigma_a$={material.sigma_a[c]:.3g} mm$^{{-1}}$")
        _style_profile_axes(axes, f"{material.name} (from {result.source_path.name})")
        axes.legend(fontsize="x-small", loc="upper right", title_fontsize="x-small",
                    title="dots: measured; lines: fitted model,\nsolid over the channel's fit range (shaded)")
        axes.set_ylim(0.3 * _lowest_value_in_fit_range(result), 2.0 * measured.values.max())
    _save_png(figure, path)


def plot_profiles(target, predicted, path, title: str, layout) -> Figure:
    """Target and predicted R(r) per channel (log scale), and beside it where they carry their energy.

    ``target``: a :class:`sssfab.targets.HomogeneousTarget`; ``predicted``: a
    :class:`sssfab.bssrdf.RadialProfile` on the target's r grid; ``layout``:
    the layers (material name, thickness mm), top first, in the figure's title.
    The second panel is 2 pi r^2 R(r) over log r, the energy per unit ln r
    (its area is the energy, the integral of 2 pi r R(r) dr), over the radii
    that hold the middle :data:`SHOWN_ENERGY` of every channel's energy
    (:func:`energy_range`). Returns the figure.
    """
    figure, (log_axes, energy_axes) = _figure(2, columns=2)
    profile = target.profile
    shown = profile.r <= _profile_extent(profile)
    for c, (name, colour) in enumerate(zip(CHANNEL_NAMES, CHANNEL_COLOURS)):
        for curve, style, width, label in ((profile, "-", 1.4, "target"), (predicted, "--", 1.0, "layered volume")):
            log_axes.plot(curve.r[shown], curve.values[shown, c], style, color=colour, linewidth=width,
                          label=f"{name} {label}")
            energy_axes.plot(curve.r[1:], 2.0 * np.pi * curve.r[1:] ** 2 * curve.values[1:, c], style, color=colour,
                             linewidth=width)
    _style_profile_axes(log_axes, title)
    log_axes.legend(fontsize="x-small", ncols=2)
    ranges = np.array([energy_range(profile), energy_range(predicted)])
    energy_axes.set_xscale("log")
    energy_axes.set_xlim(ranges[:, 0].min(), ranges[:, 1].max())
    energy_axes.set_ylim(bottom=0.0)
    energy_axes.set_xlabel("r (mm)")
    energy_axes.set_ylabel("2$\\pi$ r$^2$ R(r) (energy per unit ln r)")
    energy_axes.set_title("where the light leaves: area = energy", fontsize="medium")
    energy_axes.grid(True, which="major", alpha=0.3)
    figure.suptitle("layout, top first: " + ", ".join(f"{material} {thickness:g} mm" for material, thickness in layout))
    _save_png(figure, path)
    return figure


def _profile_extent(profile) -> float:
    """Radius (mm) beyond which every channel is below 1e-6 of its peak: the interesting range."""
    significant = np.any(profile.values > 1e-6 * profile.values.max(axis=0), axis=1)
    return float(profile.r[significant].max())


def energy_range(profile) -> tuple[float, float]:
    """Radii (mm) between which every channel holds the middle :data:`SHOWN_ENERGY` of its energy, the
    integral of 2 pi r R(r) dr (trapezoids on the profile's r grid): (smallest low, largest high)."""
    density = 2.0 * np.pi * profile.r[:, None] * np.maximum(profile.values, 0.0)
    rings = 0.5 * (density[1:] + density[:-1]) * np.diff(profile.r)[:, None]
    cumulative = np.cumsum(rings, axis=0) / rings.sum(axis=0)
    outer = profile.r[1:]
    low = outer[np.argmax(cumulative >= 0.5 * (1.0 - SHOWN_ENERGY), axis=0)].min()
    high = outer[np.argmax(cumulative >= 0.5 * (1.0 + SHOWN_ENERGY), axis=0)].max()
    return float(low), float(high)


def plot_gamut_map(gamut_map, materials, path, target=None) -> Figure:
    """Gamut over (sigma_s', sigma_a) per channel like the paper's Fig. 4.

    Each cell is a grey semi-infinite material with those coefficients (mm^-1)
    in that channel. Colour: log10 of the Eq. 5 error of the best layout for
    it; orange outline: the gamut (error below the threshold); grey: materials
    scattering within 1 mm (90 percent radius), not the method's main targets;
    red points: the basis materials (``materials``); a star: ``target`` (a
    :class:`sssfab.targets.HomogeneousTarget`) where its coefficients are
    known. A legend below the panels says so. Returns the figure.
    """
    figure, panels = _figure(3)
    s, a = gamut_map.sigma_s_prime, gamut_map.sigma_a
    log_error = np.log10(np.maximum(gamut_map.errors, 1e-12))
    threshold = np.log10(gamut_map.max_relative_error)
    marked = target is not None and target.sigma_a is not None
    for c, axes in enumerate(panels):
        mesh = axes.pcolormesh(s, a, log_error[c].T, cmap="Blues_r", vmin=threshold - 1, vmax=threshold + 4,
                               shading="nearest")
        if gamut_map.inside[c].any():
            axes.contour(s, a, gamut_map.inside[c].T.astype(float), levels=[0.5], colors=GAMUT_COLOUR, linewidths=1.5)
        axes.contourf(s, a, (gamut_map.radius_mm < 1.0).T.astype(float), levels=[0.5, 1.5], colors="0.6", alpha=0.8)
        axes.plot(gamut_map.basis_sigma_s_prime[:, c], gamut_map.basis_sigma_a[:, c], "o", color="tab:red")
        for material in materials:
            axes.annotate(material.name, (material.sigma_s_prime[c], material.sigma_a[c]), fontsize="x-small",
                          xytext=(4, 4), textcoords="offset points")
        if marked:
            axes.plot(target.sigma_s_prime[c], target.sigma_a[c], "*", **TARGET_STYLE)
        axes.set_xscale("log")
        axes.set_yscale("log")
        axes.set_xlabel("$\\sigma_s'$ (mm$^{-1}$)")
        axes.set_ylabel("$\\sigma_a$ (mm$^{-1}$)")
        inside = int(gamut_map.inside[c].sum())
        axes.set_title(f"{CHANNEL_NAMES[c]} channel: {inside} of the {gamut_map.inside[c].size} grid materials "
                       f"reproduced\nto Eq. 5 < {gamut_map.max_relative_error:g} (best {gamut_map.errors[c].min():.2g}, "
                       f"median {np.median(gamut_map.errors[c]):.2g})", fontsize="medium")
        figure.colorbar(mesh, ax=axes, label="log$_{10}$ Eq. 5 error of the best layout")
    handles = [Line2D([], [], color=GAMUT_COLOUR, label=f"gamut: Eq. 5 < {gamut_map.max_relative_error:g}"),
               matplotlib.patches.Patch(facecolor="0.6", alpha=0.8,
                                        label="scatters within 1 mm (90 % radius): not a main target"),
               Line2D([], [], marker="o", linestyle="", color="tab:red", label="basis materials")]
    if marked:
        handles.append(Line2D([], [], marker="*", linestyle="", label=f"target {target.name}", **TARGET_STYLE))
    figure.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize="small")
    _save_png(figure, path)
    return figure


def plot_split(volume, volume_as_made, pieces, path) -> Figure:
    """Maps of how far each inner boundary moved to be cuttable (mm), and of the pieces' thickness (mm).

    ``volume`` and ``volume_as_made``: :class:`sssfab.volume.LayeredVolume`
    before and after; ``pieces``: :class:`sssfab.fab.heightfield.Piece` list.
    Each piece is drawn at its place in the block, y up (as on the setup
    sheet); the pieces of one layer with the same flat side (the tiles of a
    tiled layer) share one panel, outlined. Colour ranges span at least
    :data:`MIN_COLOUR_SPAN_MM`. Returns the figure.
    """
    panels: dict[tuple[int, str], list] = {}
    for piece in pieces:
        panels.setdefault((piece.layer, piece.flat), []).append(piece)
    n_boundaries = volume.boundaries.shape[-1] - 2
    figure, axes = _figure(n_boundaries + len(panels), columns=3)
    width, height = volume.materials.shape[1] * volume.voxel_mm[0], volume.materials.shape[0] * volume.voxel_mm[1]
    for boundary, ax in zip(range(1, n_boundaries + 1), axes):
        shift = volume_as_made.boundaries[..., boundary] - volume.boundaries[..., boundary]
        limit = max(float(np.abs(shift).max()), 0.5 * MIN_COLOUR_SPAN_MM)
        image = ax.imshow(shift, cmap="RdBu_r", vmin=-limit, vmax=limit, origin="lower", extent=(0.0, width, 0.0, height))
        plain_colourbar(figure, image, ax, "shift (mm, + deeper)", shift)
        ax.set_title(f"boundary {boundary}: max |shift| {float(np.abs(shift).max()):.3f} mm", fontsize="medium")
    for ((layer, flat), group), ax in zip(panels.items(), axes[n_boundaries:]):
        thickness = [piece.thickness().nodes for piece in group]
        every = np.concatenate([t.ravel() for t in thickness])
        low, high = colour_range(every, MIN_COLOUR_SPAN_MM)
        for piece, nodes in zip(group, thickness):
            (ox, oy), (ex, ey) = piece.origin_mm, piece.extent_mm
            image = ax.imshow(nodes, cmap="viridis", vmin=low, vmax=high, origin="lower",
                              extent=(ox, ox + ex, oy, oy + ey))
            if len(group) > 1:
                ax.add_patch(matplotlib.patches.Rectangle((ox, oy), ex, ey, fill=False, edgecolor="white"))
        ax.set_xlim(0.0, width)
        ax.set_ylim(0.0, height)
        plain_colourbar(figure, image, ax, "thickness (mm)", every)
        name = group[0].name if len(group) == 1 else f"layer{layer}, {len(group)} tiles"
        ax.set_title(f"{name} ({group[0].material}), flat {flat}\n{thickness_text(every)} thick", fontsize="medium")
    for ax in axes:
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    _save_png(figure, path)
    return figure


def thickness_text(values) -> str:
    """A thickness (mm) as text: "129 mm", or "0.8 to 1.2 mm" where ``values`` differ by a micron or more."""
    low, high = float(np.min(values)), float(np.max(values))
    return f"{low:.4g} mm" if high - low < 1e-3 else f"{low:.4g} to {high:.4g} mm"


def diffuse_image(windows: np.ndarray, pitch_mm: float) -> np.ndarray:
    """The light [Ny, Nx, 3] leaving each pixel of a local BSSRDF under uniform unit light entering every pixel
    (what the paper's diffuse renders show; :func:`sssfab.bssrdf.images` with L = 1)."""
    return images(windows, np.ones((1,) + windows.shape[:2]), pitch_mm)[0]


def tone_map(image: np.ndarray, white: float | None = None) -> np.ndarray:
    """Linear RGB to display RGB in [0, 1]: scaled so that ``white`` (default the 99th percentile) is 1, then
    the sRGB transfer curve."""
    white = float(np.percentile(image, 99)) if white is None else white
    x = np.clip(image / max(white, 1e-300), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _image_panel(ax, image, pitch_mm: float, title: str) -> None:
    ny, nx = image.shape[:2]
    ax.imshow(image, extent=(0.0, nx * pitch_mm, ny * pitch_mm, 0.0), interpolation="nearest")
    ax.set_title(title, fontsize="medium")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


def plot_sample(sample, windows: np.ndarray, path) -> None:
    """A built-in target (:class:`sssfab.samples.SampleTarget`): under diffuse light, and its materials' maps."""
    pitch = sample.profiles.pitch_mm
    figure, axes = _figure(3)
    _image_panel(axes[0], tone_map(diffuse_image(windows, pitch)), pitch, f"{sample.name} under diffuse light")
    for ax, values, label in ((axes[1], sample.sigma_s_prime, "sigma_s' (mm$^{-1}$), red channel"),
                              (axes[2], sample.sigma_a, "sigma_a (mm$^{-1}$), red channel")):
        ny, nx = values.shape[:2]
        image = ax.imshow(values[..., 0], extent=(0.0, nx * pitch, ny * pitch, 0.0), cmap="magma")
        figure.colorbar(image, ax=ax)
        ax.set_title(label, fontsize="medium")
    _save_png(figure, path)


def plot_factorization(target, profiles, pixels, path) -> None:
    """The target and its factored form under diffuse light, and the profiles P_x(r) of ``pixels`` [(y, x)]."""
    factored = profiles.windows()
    pitch = target.pitch_mm
    error = target.relative_error(factored)
    figure, axes = _figure(3)
    white = float(np.percentile(diffuse_image(target.windows, pitch), 99))
    _image_panel(axes[0], tone_map(diffuse_image(target.windows, pitch), white), pitch, "target, diffuse light")
    _image_panel(axes[1], tone_map(diffuse_image(factored.windows, pitch), white), pitch,
                 f"factored, Eq. 5 {error:.2g}")
    radius = profiles.classes.radius_px * pitch
    order = np.argsort(radius)
    for (y, x), style in zip(pixels, ("-", "--", ":")):
        for c, colour in enumerate(CHANNEL_COLOURS):
            axes[2].plot(radius[order], profiles.values[y, x, order, c], style, color=colour, linewidth=1.0,
                         label=f"(y={y}, x={x})" if c == 0 else None)
    _style_profile_axes(axes[2], "profiles $P_x(r)$ at three pixels (R, G, B)")
    axes[2].legend(fontsize="small")
    _save_png(figure, path)


def plot_layers(volume, path, title: str) -> None:
    """Each layer of a layered volume: its material and the depth of its top (mm)."""
    n_layers = volume.materials.shape[-1]
    figure, axes = _figure(2 * n_layers, columns=2)
    ny, nx = volume.materials.shape[:2]
    extent = (0.0, nx * volume.voxel_mm[0], ny * volume.voxel_mm[1], 0.0)
    names = list(volume.material_names)
    for layer in range(n_layers):
        material_ax, depth_ax = axes[2 * layer], axes[2 * layer + 1]
        image = material_ax.imshow(volume.materials[..., layer], cmap="tab10", vmin=-1, vmax=9, extent=extent,
                                   interpolation="nearest")
        present = sorted(set(np.unique(volume.materials[..., layer]).tolist()))
        material_ax.set_title(f"layer {layer}: " + ", ".join(names[m] if m >= 0 else "absent" for m in present),
                              fontsize="medium")
        thickness = volume.thickness_mm[..., layer]
        image = depth_ax.imshow(thickness, cmap="viridis", extent=extent)
        figure.colorbar(image, ax=depth_ax, label="thickness (mm)")
        depth_ax.set_title(f"layer {layer}: {thickness.min():.2f} to {thickness.max():.2f} mm thick",
                           fontsize="medium")
    figure.suptitle(title)
    _save_png(figure, path)


def plot_convergence(history: list, path, title: str) -> None:
    """Eq. 5 and the largest boundary move of each iteration of an optimisation, over diffusion evaluations."""
    figure, axes = _figure(2, columns=2)
    evaluations = [entry["evaluations"] for entry in history]
    axes[0].semilogy(evaluations, [entry["relative_error"] for entry in history], "o-")
    axes[0].set_xlabel("diffusion evaluations")
    axes[0].set_ylabel("relative error (Eq. 5)")
    axes[0].grid(True, which="both", alpha=0.3)
    axes[1].plot([entry["iteration"] for entry in history], [entry["step_mm"] for entry in history], "o-")
    axes[1].set_xlabel("iteration")
    axes[1].set_ylabel("largest boundary move (mm)")
    axes[1].grid(True, alpha=0.3)
    figure.suptitle(title)
    _save_png(figure, path)


def plot_texture(texture: np.ndarray, target, predicted: np.ndarray, seen: np.ndarray, path) -> None:
    """The texture (transmission), and the target, the bare volume and the volume under the film in diffuse light."""
    pitch = target.pitch_mm
    figure, axes = _figure(4, columns=2)
    _image_panel(axes[0], np.clip(texture, 0.0, 1.0), pitch, "texture (transmission)")
    white = float(np.percentile(diffuse_image(target.windows, pitch), 99))
    for ax, windows, title in ((axes[1], target.windows, "target"), (axes[2], predicted, "volume"),
                               (axes[3], seen, "volume under the film")):
        error = target.relative_error(windows)
        _image_panel(ax, tone_map(diffuse_image(windows, pitch), white), pitch,
                     title if windows is target.windows else f"{title}, Eq. 5 {error:.3g}")
    _save_png(figure, path)


def plot_comparison(rows: list[dict], path) -> Figure:
    """A sweep's variants (rows of :func:`sssfab.comparison.comparison_rows`) as bars: Eq. 5 as made, E_r of the
    line scan, the share out of gamut, the run time and, where known, the machining time."""
    panels = [("relative_error_as_made", "Eq. 5 as made"), ("line_scan_E_r", "E_r of the line scan"),
              ("out_of_gamut_share", "share of the target out of gamut"), ("run_time_s", "run time to evaluation (s)"),
              ("machining_min", "machining time (min, mill)")]
    figure, axes = _figure(len(panels), columns=len(panels))
    names = [row["variant"] for row in rows]
    for ax, (key, title) in zip(axes, panels):
        values = np.array([np.nan if row[key] is None else row[key] for row in rows], dtype=float)
        ax.barh(np.arange(len(rows)), np.nan_to_num(values), color="tab:blue")
        ax.set_yticks(np.arange(len(rows)), names if ax is axes[0] else [""] * len(rows))
        ax.invert_yaxis()
        ax.set_title(title, fontsize=9)
        for y, value in enumerate(values):
            ax.text(0, y, " n/a" if np.isnan(value) else f" {value:.3g}", va="center", fontsize=7)
        if np.isnan(values).all():
            ax.set_xticks([])
    figure.set_size_inches(3.2 * len(panels), 0.9 + 0.35 * len(rows))
    _save_png(figure, path)
    return figure
