"""The stages of the workflow, declared once: what each reads, what it writes, and when it runs.

A row of :data:`TABLE` (:class:`Stage`) gives, for one stage:

* ``params``: param name -> the dotted config path of the section it is
  given (the rule's params, one canonical section each); ``{machine}`` in a
  path is the variant's machine (``fabrication.{machine}``), and (path, keys)
  passes only those keys of the section (the split reads part of the mill's);
* ``inputs``: input name -> (upstream stage, its output name); the upstream
  ``{volume}`` is the stage that yields the final volume and ``{made}`` the one
  that yields it as it will be made (:func:`volume_stage`, :func:`made_stage`).
  An input whose upstream stage does not run in a variant is left out;
* ``outputs``: output name -> :class:`Output`, a file (or folder) under
  ``results/<stage>/<key>/``, and for pictures their report caption;
* ``runs``: when the stage runs in a variant (default: always).

The user files a stage reads are those its params' sections name (keys of
``format: file`` or ``measurement`` in the schema, :func:`sssfab.config.user_files`).
From the table follow each variant's stages, their records and keys
(:func:`records`), the rules' params, inputs and outputs, ``rule all`` and the
DAG tests. Adding a stage is a row here, a rule file ``rules/<stage>.smk`` and
a script ``scripts/<stage>.py`` (README, "Adding a stage").

Keys. A stage's record holds exactly what its result depends on: its params,
the sha256 of each user file they name, and the keys of its upstream stages;
its key is the first 12 hex digits of the sha256 of the record written as
canonical JSON (sorted keys, no spaces, null entries left out, integral floats
written as integers so that 1 and 1.0 agree, paths normalised).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Callable

from sssfab import config
from sssfab.targets import HETEROGENEOUS

KEY_LENGTH = 12


@dataclass(frozen=True)
class Output:
    """A stage's output file under ``results/<stage>/<key>/``: a folder, or a picture for the report."""

    file: str
    directory: bool = False
    caption: str | None = None  # workflow/report/<caption>.rst: the output is in the report, under its stage


@dataclass(frozen=True)
class Stage:
    """One row of the stage table (module docstring)."""

    name: str
    params: dict
    outputs: dict
    inputs: dict = field(default_factory=dict)
    runs: Callable[[dict], bool] = lambda cfg: True
    category: str | None = None  # the report's category of its outputs (their subcategory: the stage)


def machine(cfg: dict) -> str:
    """The variant's machine, "mill" or "printer": the one place the workflow asks."""
    return cfg["hardware"]["kind"]


def heterogeneous(cfg: dict) -> bool:
    """Whether the variant's target is heterogeneous (a sample, an atlas or profiles)."""
    return any(cfg["target"].get(source) is not None for source in HETEROGENEOUS)


def volume_stage(cfg: dict) -> str:
    """The stage that yields the variant's final volume: the one place the workflow asks."""
    if not heterogeneous(cfg):
        return "homogeneous"
    return "texture" if cfg["texture"]["enabled"] else "optimize"


def made_stage(cfg: dict) -> str:
    """The stage that yields the volume as it will be made: the split where it runs, else the final volume."""
    return "split" if STAGES["split"].runs(cfg) else volume_stage(cfg)


def has_film(cfg: dict) -> bool:
    """Whether the variant makes a film: of the user's texture, or of the texture stage's."""
    return cfg["fabrication"]["film"]["texture"] is not None or STAGES["texture"].runs(cfg)


TABLE = [
    Stage("calibrate", params={"materials": "materials", "calibration": "calibration", "eta": "eta"},
          outputs={"materials": Output("materials.json", caption="metrics"),
                   "plot": Output("calibration.png", caption="calibration")},
          category="Calibration"),
    Stage("gamut", params={"hardware": "hardware", "gamut": "gamut", "seed": "seed"},
          inputs={"materials": ("calibrate", "materials")},
          outputs={"gamut": Output("gamut.npz"), "map_data": Output("gamut_map.npz"),
                   "map_plot": Output("gamut_map.png", caption="gamut_map")},
          category="Gamut"),
    Stage("homogeneous", params={"target": "target", "homogeneous": "homogeneous"},
          inputs={"gamut": ("gamut", "gamut")},
          outputs={"volume": Output("volume.npz"), "metrics": Output("metrics.json", caption="metrics"),
                   "plot": Output("profiles.png", caption="homogeneous")},
          runs=lambda cfg: not heterogeneous(cfg), category="Homogeneous mapping"),
    Stage("sample", params={"target": "target", "seed": "seed", "eta": "eta"},
          outputs={"atlas": Output("target.exr"), "profiles": Output("profiles.exr"),
                   "plot": Output("sample.png", caption="sample")},
          runs=lambda cfg: cfg["target"]["sample"] is not None, category="Target"),
    Stage("factorize", params={"target": "target"}, inputs={"atlas": ("sample", "atlas")},
          outputs={"target": Output("target.npz"), "profiles": Output("profiles.npz"),
                   "report": Output("factorize.json", caption="metrics"), "plot": Output("factorize.png", caption="factorize")},
          runs=heterogeneous, category="Heterogeneous mapping"),
    Stage("initialize", params={"homogeneous": "homogeneous"},
          inputs={"profiles": ("factorize", "profiles"), "gamut": ("gamut", "gamut")},
          outputs={"volume": Output("volume.npz"), "metrics": Output("metrics.json", caption="metrics"),
                   "plot": Output("layers.png", caption="initialize")},
          runs=heterogeneous, category="Heterogeneous mapping"),
    Stage("optimize", params={"mapping": "mapping", "diffusion": "diffusion", "hardware": "hardware"},
          inputs={"volume": ("initialize", "volume"), "target": ("factorize", "target"),
                  "materials": ("calibrate", "materials")},
          outputs={"volume": Output("volume.npz"), "metrics": Output("metrics.json", caption="metrics"),
                   "plot": Output("convergence.png", caption="optimize"),
                   "layers": Output("layers.png", caption="optimized")},
          runs=heterogeneous, category="Heterogeneous mapping"),
    Stage("texture", params={"texture": "texture", "mapping": "mapping", "diffusion": "diffusion",
                             "hardware": "hardware"},
          inputs={"volume": ("optimize", "volume"), "target": ("factorize", "target"),
                  "materials": ("calibrate", "materials")},
          outputs={"texture": Output("texture.exr"), "volume": Output("volume.npz"),
                   "metrics": Output("metrics.json", caption="metrics"),
                   "plot": Output("texture.png", caption="texture")},
          runs=lambda cfg: heterogeneous(cfg) and cfg["texture"]["enabled"], category="Heterogeneous mapping"),
    Stage("split", params={"hardware": "hardware", "mill": ("fabrication.mill", (
              "envelope_mm", "min_piece_mm", "max_boundary_shift_mm", "boundary_tolerance_mm", "stock_allowance_mm",
              "stock_heights_mm", "stock_tolerance_mm", "tools", "finishing_tool"))},
          inputs={"volume": ("{volume}", "volume")},
          outputs={"pieces": Output("pieces.npz"), "volume": Output("volume.npz"),
                   "report": Output("split.json", caption="metrics"),
                   "plot": Output("pieces.png", caption="split")},
          runs=lambda cfg: machine(cfg) == "mill", category="Fabrication"),
    Stage("cad", params={"hardware": "hardware", "machine": "fabrication.{machine}"},
          inputs={"pieces": ("split", "pieces"), "volume": ("{made}", "volume")},
          outputs={"files": Output("files", directory=True), "report": Output("cad.json", caption="metrics")},
          category="Fabrication"),
    Stage("film", params={"film": "fabrication.film"},
          inputs={"texture": ("texture", "texture"), "volume": ("{volume}", "volume")},
          outputs={"image": Output("film.png"), "report": Output("film.json", caption="metrics")},
          runs=has_film, category="Fabrication"),
    Stage("package", params={"hardware": "hardware", "machine": "fabrication.{machine}", "target": "target"},
          inputs={"cad_files": ("cad", "files"), "cad_report": ("cad", "report"),
                  "materials": ("calibrate", "materials"), "pieces": ("split", "pieces"),
                  "volume": ("{made}", "volume"), "film": ("film", "image"), "metrics": ("{volume}", "metrics")},
          outputs={"archive": Output("job.zip"), "manifest": Output("manifest.json", caption="metrics"),
                   "setup": Output("setup.html", caption="package")},
          category="Fabrication"),
    Stage("evaluate", params={"evaluate": "evaluate", "target": "target", "diffusion": "diffusion",
                              "film": ("fabrication.film", ("texture",))},
          inputs={"volume": ("{made}", "volume"), "materials": ("calibrate", "materials"),
                  "gamut_map": ("gamut", "map_data"), "mapped": ("homogeneous", "metrics"),
                  "target": ("factorize", "target"), "profiles": ("factorize", "profiles"),
                  "initialized": ("initialize", "metrics"), "optimized": ("optimize", "metrics"),
                  "texture": ("texture", "texture"),
                  "textured": ("texture", "metrics")},
          outputs={"metrics": Output("metrics.json", caption="metrics"),
                   "renders": Output("renders.png", caption="evaluate_renders"),
                   "renders_exr": Output("renders.exr"), "errors": Output("errors.png", caption="evaluate_errors"),
                   "profiles": Output("profiles.png", caption="evaluate_profiles"),
                   "gamut": Output("gamut.png", caption="evaluate_gamut"), "points": Output("points.npz")},
          category="Evaluation"),
    Stage("verify", params={"verify": "verify", "seed": "seed"},
          inputs={"volume": ("{made}", "volume"), "materials": ("calibrate", "materials"),
                  "points": ("evaluate", "points")},
          outputs={"report": Output("verify.json", caption="metrics"), "plot": Output("verify.png", caption="verify")},
          runs=lambda cfg: cfg["verify"]["enabled"], category="Evaluation"),
]
STAGES = {stage.name: stage for stage in TABLE}


def stages_of(cfg: dict) -> list[str]:
    """The stages that run in a variant, upstream first."""
    return [stage.name for stage in TABLE if stage.runs(cfg)]


def upstream_stage(name: str, cfg: dict) -> str:
    """The stage an input's upstream ``name`` stands for in a variant."""
    return {"{volume}": volume_stage, "{made}": made_stage}.get(name, lambda _: name)(cfg)


def stage_params(stage: Stage, cfg: dict) -> dict:
    """Param name -> the (canonical, paths normalised) config section of ``stage`` in a variant."""
    cfg = canonical(config.normalised_paths(cfg))
    params = {}
    for name, spec in stage.params.items():
        path, keys = (spec, None) if isinstance(spec, str) else spec
        value = cfg
        for part in path.format(machine=machine(cfg)).split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if keys is not None:
            value = {key: value[key] for key in keys if key in value}
        params[name] = value
    return params


def stage_paths(stage: Stage, cfg: dict) -> list[str]:
    """The config paths of ``stage``'s params in a variant (``{machine}`` resolved)."""
    return [(spec if isinstance(spec, str) else spec[0]).format(machine=machine(cfg)) for spec in stage.params.values()]


def stage_files(stage: Stage, cfg: dict) -> dict[str, list[str]]:
    """The user files ``stage`` reads in a variant, by key name (:func:`sssfab.config.user_files`)."""
    cfg = config.normalised_paths(cfg)
    files: dict[str, list[str]] = {}
    for path in stage_paths(stage, cfg):
        section = cfg
        for part in path.split("."):
            section = section[part]
        for name, paths in config.user_files(section, path).items():
            files.setdefault(name, []).extend(paths)
    return files


def stage_inputs(stage: Stage, cfg: dict) -> dict[str, tuple[str, str]]:
    """Input name -> (upstream stage, output name) of ``stage`` in a variant: those whose upstream runs."""
    running = set(stages_of(cfg))
    resolved = {name: (upstream_stage(source, cfg), output) for name, (source, output) in stage.inputs.items()}
    return {name: source for name, source in resolved.items() if source[0] in running}


def canonical(value):
    """``value`` with dict keys sorted, null entries left out (null means not given) and integral
    floats as ints: equal settings compare, print and hash equal."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, dict):
        return {key: canonical(value[key]) for key in sorted(value) if value[key] is not None}
    if isinstance(value, (list, tuple)):
        return [canonical(item) for item in value]
    return value


_sha256_of_path: dict[str, str] = {}


def file_sha256(path: str) -> str:
    if path not in _sha256_of_path:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        _sha256_of_path[path] = digest.hexdigest()
    return _sha256_of_path[path]


def stage_key(stage: str, record: dict) -> str:
    text = json.dumps({"stage": stage, **record}, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


def records(cfg: dict) -> dict[str, tuple[str, dict]]:
    """Stage -> (key, record) of every stage of a variant, upstream first (module docstring, "Keys")."""
    keyed = {}
    for name in stages_of(cfg):
        stage = STAGES[name]
        inputs = stage_inputs(stage, cfg)
        record = {
            "params": stage_params(stage, cfg),
            "files": {path: file_sha256(path) for paths in stage_files(stage, cfg).values() for path in paths},
            "upstream": {source: keyed[source][0] for source, _ in inputs.values()},
        }
        keyed[name] = (stage_key(name, record), record)
    return keyed


def output_paths(name: str, key: str) -> dict[str, str]:
    """Output name -> its path of stage ``name`` under ``key``."""
    return {output: f"results/{name}/{key}/{spec.file}" for output, spec in STAGES[name].outputs.items()}
