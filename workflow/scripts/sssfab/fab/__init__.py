"""Fabrication: the volume made into pieces and job files a machine can run (paper Sec. 5).

Modules: ``heightfield`` (the piecewise-linear surfaces every piece is cut to),
``boundaries`` (layer boundaries made cuttable by the finishing tool),
``split`` (the split stage: layers into pieces with one flat side), ``solids``
(STEP and STL), ``mill`` (the milling machine's settings),
``dropcutter``/``cuts``/``toolpath``/``finishing`` (the milling toolpaths:
tool heights over a surface, cuts and their entries, roughing and rest
machining, finishing), ``gcode``/``machining`` (programs and their check),
``printer`` (3MF, meshes and slices for the multi-material printer), ``cad``
(the cad stage: the files a machine runs), ``film`` (the film stage: the
colour texture as an ink image), ``manifest``, ``sheet``, ``archive`` and
``reassembly`` (what a job archive holds and its checks), ``package`` (the
package stage).
"""

from .mill import MillSettings
from .printer import PrinterParams

MACHINES = {"mill": MillSettings, "printer": PrinterParams}
"""The settings class of each ``hardware.kind``: the one place the library maps a kind to its machine."""


def machine_settings(kind: str, section: dict) -> MillSettings | PrinterParams:
    """The settings of a ``fabrication.<kind>`` section for a machine of ``hardware.kind`` = ``kind``."""
    return MACHINES[kind].from_config(section)
