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
from .evaluation import EvaluationSettings
from .fab import MACHINES
from .fab.film import FilmSettings
from .gamut import GamutSettings, HomogeneousSettings
from .mapping import MappingSettings
from .targets import TargetSpec
from .texture import TextureSettings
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
    mapping: MappingSettings
    texture: TextureSettings
    diffusion: Engine
    evaluate: EvaluationSettings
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
        build("mapping", MappingSettings.from_config, cfg["mapping"])
        build("texture", TextureSettings.from_config, cfg["texture"])
        build("diffusion", Engine.from_config, cfg["diffusion"])
        build("evaluate", EvaluationSettings.from_config, cfg["evaluate"])
        machines = {}
        for kind, settings in MACHINES.items():
            build(kind, settings.from_config, cfg["fabrication"][kind])
            machines[kind] = built.pop(kind, None)
        build("film", FilmSettings.from_config, cfg["fabrication"]["film"])
        if "hardware" in built:
            hardware = built["hardware"]
            built["machine"] = machines[hardware.kind]
            if "materials" in built:
                names = built["materials"].names
                problems.extend(hardware.material_problems(names))
                if built["machine"] is not None:
                    problems.extend(built["machine"].material_problems(names))
            if "target" in built:
                problems.extend(built["target"].hardware_problems(hardware))
                if built["machine"] is not None:
                    problems.extend(built["machine"].block_problems(built["target"].block_mm(hardware), hardware))
                if built["target"].heterogeneous:
                    if "mapping" in built:
                        problems.extend(built["mapping"].hardware_problems(hardware))
                    if hardware.one_material_per_layer and hardware.max_boundary_step_mm is None:
                        problems.append("hardware.max_boundary_step_mm: a heterogeneous volume for a mill needs the "
                                        "step limit its finishing tool can cut (null is for printers)")
        if "target" in built and built["target"].heterogeneous and "film" in built and built["film"].texture:
            problems.append("fabrication.film.texture: a heterogeneous target's texture is computed by the texture "
                            "stage; set it to null")
        if "target" in built and "evaluate" in built:
            problems.extend(built["evaluate"].target_problems(built["target"]))
        if problems:
            raise config.ConfigError(problems)
        return cls(**built)
