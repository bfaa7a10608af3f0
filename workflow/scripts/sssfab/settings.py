"""The settings of a whole run: one object per config section, and the checks that span sections.

Each section's object lives in the module that owns the concept and checks
what the schema cannot express (:mod:`sssfab.config`); :class:`RunSettings`
builds them all for one config, so that every problem of a config, in any
section, is found before any job runs.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import config
from .calibration import BasisMaterials, CalibrationSettings
from .diffusion import Engine
from .fab import MACHINES
from .fab.film import FilmSettings
from .gamut import GamutSettings, HomogeneousSettings
from .targets import TargetSpec
from .volume import Hardware


@dataclass(frozen=True)
class RunSettings:
    """Every section of one config as its settings object."""

    materials: BasisMaterials
    calibration: CalibrationSettings
    hardware: Hardware
    gamut: GamutSettings
    target: TargetSpec
    homogeneous: HomogeneousSettings
    diffusion: Engine
    machine: object  # the settings of fabrication.<hardware.kind> (:data:`sssfab.fab.MACHINES`)
    film: FilmSettings

    @classmethod
    def from_config(cls, cfg: dict) -> "RunSettings":
        """The settings of a (schema-validated) config; ConfigError lists every problem, each naming its key."""
        problems, built = [], {}

        def build(name, make, *args):
            try:
                built[name] = make(*args)
            except config.ConfigError as error:
                problems.extend(error.problems)

        build("materials", BasisMaterials.from_config, cfg["materials"])
        build("calibration", CalibrationSettings.from_config, cfg["calibration"])
        build("hardware", Hardware.from_config, cfg["hardware"])
        build("gamut", GamutSettings.from_config, cfg["gamut"])
        build("target", TargetSpec.from_config, cfg["target"])
        build("homogeneous", HomogeneousSettings.from_config, cfg["homogeneous"])
        build("diffusion", Engine.from_config, cfg["diffusion"])
        machines = {}
        for kind, settings in MACHINES.items():
            build(kind, settings.from_config, cfg["fabrication"][kind])
            machines[kind] = built.pop(kind, None)
        build("film", FilmSettings.from_config, cfg["fabrication"]["film"])
        if "hardware" in built:
            built["machine"] = machines[built["hardware"].kind]
            if "materials" in built:
                names = built["materials"].names
                problems.extend(built["hardware"].material_problems(names))
                if built["machine"] is not None:
                    problems.extend(built["machine"].material_problems(names))
        if problems:
            raise config.ConfigError(problems)
        return cls(**built)
