"""Milling tools (end mills) of the machine's tool changer, in mm.

The tool table comes from the config (``fabrication.mill.tools``); the paper's
machine holds 16 bits from 6 mm to 0.5 mm (Sec. 5). A tool's cutting surface
is described by its profile: the height of the cutting surface above the tool
tip at a radial distance r from the axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("flat", "ball")


@dataclass(frozen=True)
class Tool:
    """An end mill: ``kind`` "flat" (square end) or "ball" (ball nose), its flutes and its stick-out from the
    holder (mm; None where not known)."""

    number: int
    kind: str
    diameter_mm: float
    flute_length_mm: float
    flutes: int = 2
    stick_out_mm: float | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"tool {self.number}: kind must be one of {KINDS}, got {self.kind!r}")
        if not (self.diameter_mm > 0 and self.flute_length_mm > 0):
            raise ValueError(f"tool {self.number}: diameter_mm and flute_length_mm must be positive")

    @property
    def radius_mm(self) -> float:
        return 0.5 * self.diameter_mm

    def profile(self, r) -> np.ndarray:
        """Height (mm) of the cutting surface above the tip at radial distance r (mm); inf beyond the radius."""
        r = np.asarray(r, float)
        radius = self.radius_mm
        inside = r <= radius
        if self.kind == "flat":
            return np.where(inside, 0.0, np.inf)
        return np.where(inside, radius - np.sqrt(np.clip(radius**2 - r**2, 0.0, None)), np.inf)

    @classmethod
    def from_config(cls, entry: dict) -> "Tool":
        stick_out = entry.get("stick_out_mm")
        return cls(int(entry["number"]), entry["kind"], float(entry["diameter_mm"]), float(entry["flute_length_mm"]),
                   int(entry.get("flutes", 2)), None if stick_out is None else float(stick_out))

    def describe(self) -> str:
        """The tool in words: kind, diameter, flutes, flute length and stick-out."""
        stick_out = "stick-out not given" if self.stick_out_mm is None else f"stick-out {self.stick_out_mm:g} mm"
        return (f"{self.kind} end mill {self.diameter_mm:g} mm, {self.flutes} flutes {self.flute_length_mm:g} mm "
                f"long, {stick_out}")


def tool_table(entries) -> dict[int, Tool]:
    """Tool number -> :class:`Tool`; raise ValueError on a repeated number."""
    table = {}
    for entry in entries:
        tool = Tool.from_config(entry)
        if tool.number in table:
            raise ValueError(f"fabrication.mill.tools: tool number {tool.number} appears twice")
        table[tool.number] = tool
    return table


#: What the tool files say of centre cutting: the programs never plunge into material.
CENTRE_CUTTING_NOTE = ("No tool needs to be centre-cutting: every plunge of the programs goes down beside the stock "
                       "or where no material is left, and tools enter the material sideways or, the finisher over "
                       "its finished surface, down a shallow ramp (the material-removal simulation of each program "
                       "checks that no plunge removes material).")


def linuxcnc_tool_table(tools) -> str:
    """LinuxCNC's tool table (``.tbl``, mm) of ``tools``: each in the pocket of its number, diameter D, length
    offset Z 0 (to be measured at the machine: the programs apply it with G43 H<number>)."""
    lines = [f"T{tool.number} P{tool.number} D{tool.diameter_mm:.4f} Z+0.0000 ;{tool.describe()}; measure Z"
             for tool in sorted(tools, key=lambda tool: tool.number)]
    return "\n".join(lines) + "\n"


def tool_library(tools) -> dict:
    """The tools as a JSON library: number (= pocket), kind, diameter, flute length, flutes, stick-out (mm)."""
    return {
        "units": "mm",
        "centre_cutting": CENTRE_CUTTING_NOTE,
        "tools": [{"number": tool.number, "pocket": tool.number, "kind": tool.kind, "diameter_mm": tool.diameter_mm,
                   "flute_length_mm": tool.flute_length_mm, "flutes": tool.flutes, "stick_out_mm": tool.stick_out_mm,
                   "centre_cutting_required": False}
                  for tool in sorted(tools, key=lambda tool: tool.number)],
    }
