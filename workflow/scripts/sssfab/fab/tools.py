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
    """An end mill: ``kind`` "flat" (square end) or "ball" (ball nose)."""

    number: int
    kind: str
    diameter_mm: float
    flute_length_mm: float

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
        return cls(int(entry["number"]), entry["kind"], float(entry["diameter_mm"]), float(entry["flute_length_mm"]))


def tool_table(entries) -> dict[int, Tool]:
    """Tool number -> :class:`Tool`; raise ValueError on a repeated number."""
    table = {}
    for entry in entries:
        tool = Tool.from_config(entry)
        if tool.number in table:
            raise ValueError(f"fabrication.mill.tools: tool number {tool.number} appears twice")
        table[tool.number] = tool
    return table
