"""The milling machine's settings: the config's ``fabrication.mill`` section as one checked object.

:class:`MillSettings` holds the tool table and the tools each operation uses,
the cutting data per material (each tool's speed and feeds follow, :meth:`MillSettings.cutting`),
the controller dialect, how the programs cut and how they are checked;
its :attr:`~MillSettings.split` part (:class:`sssfab.fab.split.SplitSettings`)
is what the split stage reads, so that a change of the feeds does not split
the layers again. Every check the schema cannot express is made once, here,
with messages naming the full config key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .. import config
from .split import SplitSettings
from .tools import Tool

SECTION = "fabrication.mill"
WORK_OFFSETS = ("G54", "G55", "G56", "G57", "G58", "G59")


@dataclass(frozen=True)
class MaterialCutting:
    """How one material is cut (the schema's ``cutting_data``): surface speed (m/min), chip load per tooth per mm
    of tool diameter (mm/mm), plunge feed as a fraction of the cutting feed."""

    surface_speed_m_min: float
    chip_load_per_mm: float
    plunge_fraction: float


@dataclass(frozen=True)
class CuttingData:
    """Spindle speed (rpm) and feeds (mm/min) of one tool in one material."""

    spindle_rpm: float
    feed_mm_min: float
    plunge_mm_min: float

    @classmethod
    def of(cls, tool: Tool, material: MaterialCutting, spindle_rpm: tuple[float, float],
           max_feed_mm_min: float) -> "CuttingData":
        """The spindle speed at the material's surface speed on the tool's circumference, n = 1000 v / (pi D),
        held within the spindle's range; the feed n z f_z of its z flutes at the chip load f_z = c D per tooth,
        at most the machine's; the plunge feed its fraction of that. Whole rpm, feeds to 0.1 mm/min."""
        rpm = min(max(1000.0 * material.surface_speed_m_min / (math.pi * tool.diameter_mm), spindle_rpm[0]),
                  spindle_rpm[1])
        rpm = float(round(rpm))
        feed = round(min(rpm * tool.flutes * material.chip_load_per_mm * tool.diameter_mm, max_feed_mm_min), 1)
        return cls(rpm, feed, round(material.plunge_fraction * feed, 1))


@dataclass(frozen=True)
class MillSettings:
    """The ``fabrication.mill`` section (module docstring); lengths in mm, feeds in mm/min."""

    tools: dict[int, Tool]
    roughing_tool: Tool
    rest_tools: tuple[Tool, ...]  # largest first
    finishing_tool: Tool
    stepdown_mm: float
    roughing_stepover: float
    finish_allowance_mm: float
    finishing_stepover_mm: float
    finishing_scallop_mm: float
    safe_height_mm: float
    post: str  # linuxcnc or fanuc
    work_offset: str
    chord_tolerance_mm: float
    rapid_mm_min: float
    coolant: str  # dry, flood, mist or air
    verify_pitch_mm: float
    spindle_rpm: tuple[float, float]
    max_feed_mm_min: float
    cutting_default: MaterialCutting
    cutting_materials: dict[str, MaterialCutting]
    split: SplitSettings

    @classmethod
    def from_config(cls, section: dict) -> "MillSettings":
        """The settings of a ``fabrication.mill`` section; ConfigError names every problem."""
        values = config.with_defaults(SECTION, section)
        split = SplitSettings.from_config({key: values[key] for key in SplitSettings.KEYS})
        tools = split.tools
        problems = []
        chosen = {}
        for key, number in [("roughing_tool", values["roughing_tool"])] + [
                (f"rest_tools[{k}]", n) for k, n in enumerate(values["rest_tools"])]:
            if number not in tools:
                problems.append(f"{SECTION}.{key}: tool {number} is not in {SECTION}.tools (numbers {sorted(tools)})")
                continue
            chosen[key] = tools[number]
            if tools[number].flute_length_mm < values["stepdown_mm"]:
                problems.append(f"{SECTION}.{key}: tool {number}'s flutes ({tools[number].flute_length_mm} mm) are "
                                f"shorter than {SECTION}.stepdown_mm = {values['stepdown_mm']}")
        if values["spindle_rpm"][0] >= values["spindle_rpm"][1]:
            problems.append(f"{SECTION}.spindle_rpm: the range {values['spindle_rpm']} must have min < max")
        roughing = chosen.get("roughing_tool")
        if roughing is not None and roughing.kind != "flat":
            problems.append(f"{SECTION}.roughing_tool: tool {roughing.number} is a ball end mill; roughing needs a "
                            "flat one")
        if problems:
            raise config.ConfigError(problems)
        rest = sorted((chosen[f"rest_tools[{k}]"] for k in range(len(values["rest_tools"]))),
                      key=lambda tool: -tool.diameter_mm)
        cutting = values["cutting"]
        return cls(
            tools=tools, roughing_tool=roughing, rest_tools=tuple(rest), finishing_tool=split.finishing_tool,
            stepdown_mm=values["stepdown_mm"], roughing_stepover=values["roughing_stepover"],
            finish_allowance_mm=values["finish_allowance_mm"], finishing_stepover_mm=values["finishing_stepover_mm"],
            finishing_scallop_mm=values["finishing_scallop_mm"],
            safe_height_mm=values["safe_height_mm"], post=values["post"], work_offset=values["work_offset"],
            chord_tolerance_mm=values["chord_tolerance_mm"], rapid_mm_min=values["rapid_mm_min"],
            coolant=values["coolant"], verify_pitch_mm=values["verify_pitch_mm"],
            spindle_rpm=tuple(values["spindle_rpm"]), max_feed_mm_min=values["max_feed_mm_min"],
            cutting_default=MaterialCutting(**cutting["default"]),
            cutting_materials={name: MaterialCutting(**data) for name, data in cutting["materials"].items()},
            split=split,
        )

    def material_problems(self, names) -> list[str]:
        """What keeps ``names``, the basis materials, from this machine: nothing (each layer is milled from a block)."""
        return []

    def block_problems(self, block_mm: tuple[float, float], hardware) -> list[str]:
        """What keeps the chosen tools from a block of ``block_mm`` (x, y) in mm: no tool may be wider than the
        block's smaller side (it would cut only air beside the piece, its height maps outgrow memory)."""
        side = min(block_mm)
        chosen = [("roughing_tool", self.roughing_tool), ("finishing_tool", self.finishing_tool)]
        chosen += [(f"rest_tools[{k}]", tool) for k, tool in enumerate(self.rest_tools)]
        return [f"{SECTION}.{key}: tool {tool.number} ({tool.kind}, {tool.diameter_mm:g} mm) is wider than the "
                f"block it cuts, {block_mm[0]:g} x {block_mm[1]:g} mm; choose one of at most {side:g} mm"
                for key, tool in chosen if tool.diameter_mm > side]

    def cutting(self, tool: Tool, material: str) -> CuttingData:
        """The spindle speed and feeds of ``tool`` in ``material`` (``cutting.materials``, else the default)."""
        return CuttingData.of(tool, self.cutting_materials.get(material, self.cutting_default), self.spindle_rpm,
                              self.max_feed_mm_min)

    @property
    def roughing_tools(self) -> tuple[Tool, ...]:
        """The tools that cut in levels within the stepdown: the roughing tool and the rest tools."""
        return (self.roughing_tool,) + self.rest_tools

