"""The settings object of each config section: its defaults are the schema's, and every check the schema cannot
express fires once, with a message that names the full config key."""

import copy

import pytest
from sssfab import config
from sssfab.calibration import BasisMaterials, CalibrationSettings
from sssfab.diffusion import Engine
from sssfab.fab import machine_settings
from sssfab.fab.film import FilmSettings
from sssfab.fab.mill import MillSettings
from sssfab.fab.printer import PrinterParams
from sssfab.fab.split import SplitSettings
from sssfab.gamut import GamutSettings, HomogeneousSettings
from sssfab.settings import RunSettings
from sssfab.targets import TargetSpec
from sssfab.volume import Hardware

GIVEN = {"name": "white", "sigma_a": [0.01, 0.01, 0.02], "sigma_s_prime": [2.0, 2.0, 2.0]}
RED = {"name": "red", "sigma_a": [0.01, 0.3, 0.4], "sigma_s_prime": [1.0, 1.0, 1.0]}
HARDWARE = {"name": "tiny", "kind": "printer", "n_layers": 2, "min_layer_mm": 0.5, "voxel_mm": [0.5, 0.5, 0.5],
            "volume_mm": [4.0, 4.0, 4.0]}
TOOLS = [{"number": 1, "kind": "flat", "diameter_mm": 6.0, "flute_length_mm": 30.0},
         {"number": 2, "kind": "flat", "diameter_mm": 3.0, "flute_length_mm": 0.5},
         {"number": 3, "kind": "ball", "diameter_mm": 2.0, "flute_length_mm": 10.0}]

CASES = [
    # settings object, section, the words of its message
    (Hardware.from_config, dict(HARDWARE, volume_mm=[4, 4, 4.25]),
     ["hardware.volume_mm[2] = 4.25 mm is not a whole number of z steps hardware.voxel_mm[2] = 0.5 mm"]),
    (Hardware.from_config, dict(HARDWARE, n_layers=9), ["hardware.n_layers * hardware.min_layer_mm = 9 * 0.5 mm"]),
    (Hardware.from_config, dict(HARDWARE, min_layer_mm=0.25), ["hardware.min_layer_mm = 0.25 mm is thinner than one voxel"]),
    (Hardware.from_config, dict(HARDWARE, voxel_mm=[5.0, 0.5, 0.5]), ["hardware.voxel_mm[0] = 5.0 mm is larger than"]),
    (Hardware.from_config, dict(HARDWARE, kind="lathe"), ["hardware.kind must be one of ['mill', 'printer']"]),
    (Hardware.from_config, dict(HARDWARE, max_boundary_step_mm=0.3),
     ["hardware.max_boundary_step_mm = 0.3 mm is not a whole number of z steps"]),
    (Hardware.from_config, dict(HARDWARE, max_boundary_step_mm=2.0),
     ["hardware.n_layers * (hardware.min_layer_mm + hardware.max_boundary_step_mm) = 2 * (0.5 + 2.0) mm exceeds"]),
    (Hardware.from_config, dict(HARDWARE, n_layers="three"), ["hardware.n_layers must be of type integer"]),
    (BasisMaterials.from_config, [GIVEN, GIVEN], ["materials[1].name: duplicate name 'white'"]),
    (BasisMaterials.from_config, [dict(GIVEN, measurement="white.exr")], ["materials[0] ('white'): ['sigma_a', "
                                                                           "'sigma_s_prime'] given beside 'measurement'"]),
    (BasisMaterials.from_config, [{"name": "white"}], ["materials[0] ('white'): give a measurement, or both sigma_a"]),
    (BasisMaterials.from_config, [{"name": "white", "measurement": "nowhere/white.exr"}],
     ["materials[0].measurement: file 'nowhere/white.exr' does not exist"]),
    (BasisMaterials.from_config, [dict(GIVEN, sigma_a=[-0.1, 0.0, 0.0])], ["materials[0].sigma_a[0] must be >= 0"]),
    (BasisMaterials.from_config, [dict(GIVEN, sigma_s_prime=[0.0, 1.0, 1.0])], ["materials[0]: material 'white'",
                                                                               "sigma_s_prime", "> 0"]),
    (CalibrationSettings.from_config, {"r_min_mfp": -1.0}, ["calibration.r_min_mfp must be >= 0, got -1.0"]),
    (CalibrationSettings.from_config, {"r_max_mm": 0.0}, ["calibration.r_max_mm must be positive"]),
    (CalibrationSettings.from_config, {"noise": 3}, ["calibration: unknown key 'noise'"]),
    (GamutSettings.from_config, {"map": {"sigma_a": [1.0, 0.1]}}, ["gamut.map.sigma_a: the range [1.0, 0.1] must have "
                                                                  "min < max"]),
    (GamutSettings.from_config, {"n_k": 4}, ["gamut.n_k must be >= 8, got 4"]),
    (HomogeneousSettings.from_config, {"n_probe": 0}, ["homogeneous.n_probe must be >= 1, got 0"]),
    (TargetSpec.from_config, {"preset": "marbel"}, ["target.preset: 'marbel' is not in config/reference/jensen2001.csv"]),
    (TargetSpec.from_config, {"preset": "marble", "measurement": "x.exr"}, ["target: give exactly one of preset",
                                                                            "(found: preset, measurement)"]),
    (TargetSpec.from_config, {}, ["target: give exactly one of preset", "(found: none)"]),
    (TargetSpec.from_config, {"sigma_a": [0.1, 0.1, 0.1]}, ["target: sigma_a and sigma_s_prime must be given together"]),
    (TargetSpec.from_config, {"sigma_a": [0.1, 0.1, 0.1], "sigma_s_prime": [1, 1, 1]}, ["target.eta: required"]),
    (TargetSpec.from_config, {"measurement": "nowhere.exr"}, ["target.measurement: file 'nowhere.exr' does not exist"]),
    (TargetSpec.from_config, {"preset": "marble", "preset_table": "none.csv"},
     ["target.preset_table: file 'none.csv' does not exist"]),
    (Engine.from_config, {"device": "first"}, ["diffusion.device must be a match of"]),
    (Engine.from_config, {"tolerance": 0.5}, ["diffusion.tolerance must be <= 0.1, got 0.5"]),
    (MillSettings.from_config, {"tools": TOOLS, "finishing_tool": 9}, ["fabrication.mill.finishing_tool: tool 9 is not "
                                                                       "in fabrication.mill.tools (numbers [1, 2, 3])"]),
    (MillSettings.from_config, {"tools": TOOLS, "roughing_tool": 3}, ["fabrication.mill.roughing_tool: tool 3 is a ball"]),
    (MillSettings.from_config, {"tools": TOOLS, "rest_tools": [4]}, ["fabrication.mill.rest_tools[0]: tool 4 is not"]),
    (MillSettings.from_config, {"tools": TOOLS}, ["fabrication.mill.rest_tools[0]: tool 2's flutes (0.5 mm) are "
                                                  "shorter than fabrication.mill.stepdown_mm = 1.0"]),
    (MillSettings.from_config, {"tools": TOOLS + TOOLS[:1]}, ["fabrication.mill.tools: tool number 1 appears twice"]),
    (MillSettings.from_config, {"work_offset": "G92"}, ["fabrication.mill.work_offset must be one of"]),
    (MillSettings.from_config, {"chord_tolerance_mm": 0}, ["fabrication.mill.chord_tolerance_mm must be positive"]),
    (MillSettings.from_config, {"rapid_mm_min": -1}, ["fabrication.mill.rapid_mm_min must be positive"]),
    (MillSettings.from_config, {"coolant": "yes"}, ["fabrication.mill.coolant"]),
    (SplitSettings.from_config, {"finishing_tool": 7}, ["fabrication.mill.finishing_tool: tool 7 is not"]),
    (PrinterParams.from_config, {"slice_mm": 0}, ["fabrication.printer.slice_mm must be positive"]),
    (FilmSettings.from_config, {"texture": "missing.exr"}, ["fabrication.film.texture: file 'missing.exr' does not "
                                                            "exist"]),
]


@pytest.mark.parametrize("make, section, words", CASES, ids=[f"{case[0].__qualname__}-{i}" for i, case in
                                                             enumerate(CASES)])
def test_a_bad_section_is_refused_naming_the_full_key(make, section, words):
    with pytest.raises(config.ConfigError) as error:
        make(section)
    for word in words:
        assert word in str(error.value)


@pytest.mark.parametrize("make, path", [
    (Hardware.from_config, "hardware"), (CalibrationSettings.from_config, "calibration"),
    (GamutSettings.from_config, "gamut"), (HomogeneousSettings.from_config, "homogeneous"),
    (Engine.from_config, "diffusion"), (MillSettings.from_config, "fabrication.mill"),
    (PrinterParams.from_config, "fabrication.printer"), (FilmSettings.from_config, "fabrication.film"),
])
def test_absent_keys_take_the_schema_defaults(make, path):
    assert make({}) == make(config.defaults(path))


#: Tools for the 4 x 4 mm block of HARDWARE: roughing with the 3 mm flat end mill.
SMALL_TOOLS = {"mill": {"roughing_tool": 2}, "printer": {}, "film": {}}


def run_config(**sections):
    cfg = config.load(["config/config.yaml", "tests/configs/tiny.yaml"])
    for key, value in sections.items():
        cfg[key] = value
    return cfg


@pytest.mark.parametrize("sections, message", [
    ({"materials": [GIVEN], "hardware": dict(HARDWARE, kind="mill"), "fabrication": SMALL_TOOLS},
     "hardware.n_layers = 2 cannot be filled with the single material 'white'"),
    ({"materials": [GIVEN, RED, dict(GIVEN, name="blue")]}, "materials: the printer builds with a resin and a support, "
                                                            "two materials; 3 are given"),
    ({"hardware": dict(HARDWARE, kind="mill"), "target": {"preset": None, "sample": "marble", "size": [4, 4],
                                                          "pitch_mm": 1.0}, "fabrication": SMALL_TOOLS},
     "hardware.max_boundary_step_mm: a heterogeneous volume for a mill needs the step limit"),
    ({"hardware": dict(HARDWARE, kind="mill", max_boundary_step_mm=0.5),
      "target": {"preset": None, "sample": "marble", "size": [4, 4], "pitch_mm": 1.0},
      "mapping": {"method": "ccsaq"}, "fabrication": SMALL_TOOLS},
     "mapping.method = 'ccsaq' keeps only per-column constraints"),
    ({"hardware": dict(HARDWARE, kind="mill", max_boundary_step_mm=0.5),
      "target": {"preset": None, "sample": "marble", "size": [4, 4], "pitch_mm": 1.0}},
     "fabrication.mill.roughing_tool: tool 1 (flat, 6 mm) is wider than the block it cuts, 4 x 4 mm"),
    ({"hardware": dict(HARDWARE, kind="mill"),
      "fabrication": {"mill": {"tools": [{"number": 1, "kind": "flat", "diameter_mm": 3.0, "flute_length_mm": 9.0},
                                         {"number": 2, "kind": "ball", "diameter_mm": 200.0, "flute_length_mm": 9.0}],
                               "rest_tools": [], "finishing_tool": 2},
                      "printer": {}, "film": {}}},
     "fabrication.mill.finishing_tool: tool 2 (ball, 200 mm) is wider than the block it cuts, 4 x 4 mm"),
    ({"fabrication": {"mill": {}, "printer": {"cap_mm": 0.3}, "film": {}}},
     "fabrication.printer.cap_mm = 0.3 mm is not a whole number of z steps hardware.voxel_mm[2] = 0.5 mm"),
])
def test_checks_across_sections(sections, message):
    (problem,) = config.problems(run_config(**sections))
    assert problem.startswith(message)


def test_every_problem_of_a_config_is_reported_once():
    cfg = run_config(materials=[GIVEN, GIVEN])
    cfg["hardware"] = dict(HARDWARE, n_layers=9)
    cfg["fabrication"] = copy.deepcopy(cfg["fabrication"])
    cfg["fabrication"]["mill"]["finishing_tool"] = 9
    problems = config.problems(cfg)
    assert len(problems) == len(set(problems)) == 3
    assert [p.split(":")[0].split(" ")[0] for p in problems] == ["materials[1].name", "hardware.n_layers",
                                                                 "fabrication.mill.finishing_tool"]


def test_a_whole_config_builds_its_settings():
    settings = RunSettings.from_config(run_config())
    assert settings.hardware.kind == "printer" and isinstance(settings.machine, PrinterParams)
    assert settings.materials.names == ["white", "red"] and settings.target.name == "marble"
    assert isinstance(machine_settings("mill", {}), MillSettings)


def test_invalid_yaml_names_the_file_and_the_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("hardware:\n  n_layers: 3\n  volume_mm: [1, 2\n")
    with pytest.raises(config.InputError, match=r"broken.yaml, line \d+, column \d+: not valid YAML"):
        config.load([path])
