"""One display colour per basis material (assembly STEP, 3MF, slices, pictures).

Colours are RGB in [0, 1], taken from a fixed palette by the material's index
in the volume, so a material keeps its colour across every file of a job; none
is black or white (voxel printers read black as empty).
"""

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


def material_colours(names) -> dict[str, tuple[float, float, float]]:
    """Material name -> RGB in [0, 1], by position in ``names``."""
    names = list(names)
    if len(names) > len(PALETTE):
        raise ValueError(f"{len(names)} materials; the palette has colours for {len(PALETTE)}")
    return {name: PALETTE[index] for index, name in enumerate(names)}
