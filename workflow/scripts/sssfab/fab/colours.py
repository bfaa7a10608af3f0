"""One display colour per basis material (assembly STEP, 3MF, slices, pictures).

Colours are sRGB in [0, 1] and follow from the materials' names alone (not
from the order they are listed in), so a material keeps its colour across every
file of a job and every job of the same materials. A material named for a
colour ("white", "red", or a part of its name between ``_``, ``-`` or ``.``
such as "red_resin"; any CSS colour name) is drawn in that colour; one named
"translucent", "transparent" or "clear" in a pale glass blue; any other in
the next colour of a fixed palette that is unlike those already taken. A
named colour is pulled into [0.08, 0.92] per channel, so that none is black
(voxel printers read black as empty) or white (it would vanish on the page).
"""

import re

import numpy as np
from matplotlib.colors import CSS4_COLORS, to_rgb

PALETTE = (
    (0.12, 0.47, 0.71),
    (1.00, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.74, 0.74, 0.13),
)
GLASS = (0.70, 0.86, 0.93)
CLEAR_WORDS = ("translucent", "transparent", "clear")
#: Shortest RGB distance from a palette colour to a colour already taken.
MIN_DISTANCE = 0.3
CHANNEL_RANGE = (0.08, 0.92)


def named_colour(name: str) -> tuple[float, float, float] | None:
    """The colour a material's name calls for (module docstring), or None where it names none."""
    low, high = CHANNEL_RANGE
    for word in [name.lower()] + re.split(r"[_.-]", name.lower()):
        if word in CLEAR_WORDS or word in CSS4_COLORS:
            rgb = GLASS if word in CLEAR_WORDS else to_rgb(CSS4_COLORS[word])
            return tuple(low + (high - low) * c for c in rgb)
    return None


def material_colours(names) -> dict[str, tuple[float, float, float]]:
    """Material name -> sRGB in [0, 1] (module docstring); ValueError when the palette runs out."""
    names = list(names)
    colours = {}
    for name in sorted(names):
        colour = named_colour(name)
        if colour is not None and colour not in colours.values():
            colours[name] = colour
    free = [c for c in PALETTE if all(np.linalg.norm(np.subtract(c, taken)) >= MIN_DISTANCE for taken in colours.values())]
    unnamed = sorted(name for name in names if name not in colours)
    if len(unnamed) > len(free):
        raise ValueError(
            f"{len(unnamed)} materials without a colour name; the palette has {len(free)} colours unlike the named ones"
        )
    colours.update(zip(unnamed, free))
    return {name: colours[name] for name in names}
