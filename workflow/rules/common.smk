"""Helpers the rules share: the variants of the config, their checks, and the stage keys.

Variants. Without a ``sweep:`` the validated config is the only variant, named
``run.name``. With one, each ``sweep: {<variant>: <overrides>}`` entry is a
variant named ``<run.name>/<variant>``: its overrides are deep-merged onto the
config (without ``sweep``) exactly as a --configfile is merged onto
config/config.yaml, and the result is validated against the schema again.

Checks. Before any job runs, every variant is checked for what the schema
cannot express (layers that do not fit the volume, a layer count the materials
cannot fill, missing files, ...); all problems are reported at once, each
naming its key.

Stage keys. Every intermediate lives under ``results/<stage>/<key>/``. A
stage's record holds exactly what its result depends on:

    params    the config sections the stage reads (its rule's params, one entry per section)
    files     sha256 of each user file those sections name (a measurement EXR and its
              sidecar, the preset table)
    upstream  the keys of the stages whose outputs it reads

and its key is the first 12 hex digits of the sha256 of the record written as
canonical JSON (sorted keys, no spaces, null entries left out, integral floats
written as integers so that 1 and 1.0 agree, paths normalised). The params the
rules pass are the same canonical sections, so Snakemake's params trigger
agrees with the key. Variants whose records for a stage agree share its key,
hence one job; a changed setting changes the keys of the stages that read it
and of those downstream, and of no others. The rules take ``{key}`` as their
only wildcard and look up params and inputs in ``STAGES``.
"""

import copy
import csv
import hashlib
import json
import math
import os

from snakemake.exceptions import WorkflowError
from snakemake.utils import update_config, validate

CONFIG_SCHEMA = os.path.join(workflow.basedir, "workflow", "schemas", "config.schema.yaml")
KEY_LENGTH = 12


wildcard_constraints:
    key=f"[0-9a-f]{{{KEY_LENGTH}}}",


# ---------------------------------------------------------------- variants


def resolve_variants(config):
    """Variant name -> its full config (validated, with defaults, checked, without ``sweep``)."""
    base = {section: value for section, value in config.items() if section != "sweep"}
    name = config["run"]["name"]
    variants = {} if config["sweep"] else {name: base}
    for variant, overrides in config["sweep"].items():
        merged = copy.deepcopy(base)
        update_config(merged, copy.deepcopy(overrides))
        try:
            validate(merged, CONFIG_SCHEMA)
        except WorkflowError as error:
            raise WorkflowError(f"sweep.{variant}: its overrides make an invalid config.", error)
        del merged["sweep"]
        variants[f"{name}/{variant}"] = merged
    for variant, cfg in variants.items():
        check_variant(variant, cfg)
    return variants


# ---------------------------------------------------------------- checks


def check_variant(name, cfg):
    """Stop the run, naming every offending key, if ``cfg`` cannot be made."""
    problems = (
        list(non_finite_numbers(cfg))
        + list(material_problems(cfg["materials"]))
        + list(hardware_problems(cfg["hardware"], cfg["materials"]))
        + list(map_problems(cfg["gamut"]["map"]))
        + list(target_problems(cfg["target"]))
        + list(fabrication_problems(cfg["fabrication"], cfg["hardware"], cfg["materials"]))
    )
    if problems:
        listing = "\n".join(f"  - {problem}" for problem in problems)
        raise WorkflowError(f"Invalid config for run '{name}':\n{listing}")


def non_finite_numbers(value, key=""):
    if isinstance(value, float) and not math.isfinite(value):
        yield f"{key}: {value} is not a finite number"
    elif isinstance(value, dict):
        for child, item in value.items():
            yield from non_finite_numbers(item, f"{key}.{child}" if key else child)
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from non_finite_numbers(item, f"{key}[{index}]")


def material_problems(materials):
    seen = set()
    for index, material in enumerate(materials):
        key = f"materials[{index}]"
        if material["name"] in seen:
            yield f"{key}.name: '{material['name']}' is used twice; names must be unique"
        seen.add(material["name"])
        has_sigma = material["sigma_a"] is not None or material["sigma_s_prime"] is not None
        if material["measurement"] is not None and has_sigma:
            yield f"{key} ('{material['name']}'): give either measurement or sigma_a and sigma_s_prime, not both"
        elif material["measurement"] is not None:
            yield from missing_file(f"{key}.measurement", material["measurement"])
        elif material["sigma_a"] is None or material["sigma_s_prime"] is None:
            yield (
                f"{key} ('{material['name']}'): give a measurement, or both sigma_a and sigma_s_prime "
                "(three values each, mm^-1)"
            )


def hardware_problems(hardware, materials):
    n_layers, min_layer = hardware["n_layers"], hardware["min_layer_mm"]
    voxel, volume = hardware["voxel_mm"], hardware["volume_mm"]
    steps = volume[2] / voxel[2]
    if abs(steps - round(steps)) > 1e-6:
        yield (
            f"hardware.volume_mm[2] = {volume[2]} mm is not a whole number of z steps "
            f"hardware.voxel_mm[2] = {voxel[2]} mm"
        )
    if n_layers * min_layer > volume[2]:
        yield (
            f"hardware.n_layers * hardware.min_layer_mm = {n_layers} * {min_layer} mm exceeds the volume "
            f"thickness hardware.volume_mm[2] = {volume[2]} mm"
        )
    if min_layer < voxel[2]:
        yield f"hardware.min_layer_mm = {min_layer} mm is thinner than one voxel, hardware.voxel_mm[2] = {voxel[2]} mm"
    for axis, (step, size) in enumerate(zip(voxel, volume)):
        if step > size:
            yield f"hardware.voxel_mm[{axis}] = {step} mm is larger than hardware.volume_mm[{axis}] = {size} mm"
    if len(materials) == 1 and n_layers > 1:
        yield (
            f"hardware.n_layers = {n_layers} cannot be filled with the single material "
            f"'{materials[0]['name']}' (adjacent layers of one material are one layer); "
            "use n_layers: 1 or add materials"
        )


def map_problems(gamut_map):
    for axis in ("sigma_s_prime", "sigma_a"):
        low, high = gamut_map[axis]
        if low >= high:
            yield f"gamut.map.{axis}: the range [{low}, {high}] must have min < max"


def target_problems(target):
    given = [
        source
        for source, present in (
            ("preset", target["preset"] is not None),
            ("sigma_a/sigma_s_prime", target["sigma_a"] is not None or target["sigma_s_prime"] is not None),
            ("measurement", target["measurement"] is not None),
        )
        if present
    ]
    if len(given) != 1:
        found = ", ".join(given) if given else "none"
        yield (
            "target: give exactly one of preset, sigma_a with sigma_s_prime, or measurement "
            f"(found: {found}); config files are merged onto config/config.yaml, so set the others to null"
        )
    elif target["preset"] is not None:
        table = target["preset_table"]
        if not os.path.isfile(table):
            yield from missing_file("target.preset_table", table)
        elif target["preset"] not in preset_names(table):
            known = ", ".join(preset_names(table))
            yield f"target.preset: '{target['preset']}' is not in {table} (known: {known})"
    elif target["measurement"] is not None:
        yield from missing_file("target.measurement", target["measurement"])
    elif target["sigma_a"] is None or target["sigma_s_prime"] is None:
        yield "target: sigma_a and sigma_s_prime must be given together (three values each, mm^-1)"
    elif target["eta"] is None:
        yield "target.eta: required with sigma_a and sigma_s_prime (the paper's materials have 1.5)"


def fabrication_problems(fabrication, hardware, materials):
    mill, printer, film = fabrication["mill"], fabrication["printer"], fabrication["film"]
    numbers = [tool["number"] for tool in mill["tools"]]
    for number in sorted({n for n in numbers if numbers.count(n) > 1}):
        yield f"fabrication.mill.tools: tool number {number} appears twice"
    for key in ("roughing_tool", "finishing_tool"):
        if mill[key] not in numbers:
            yield f"fabrication.mill.{key}: tool {mill[key]} is not in fabrication.mill.tools (numbers {numbers})"
    for index, number in enumerate(mill["rest_tools"]):
        if number not in numbers:
            yield f"fabrication.mill.rest_tools[{index}]: tool {number} is not in fabrication.mill.tools"
    kinds = {tool["number"]: tool["kind"] for tool in mill["tools"]}
    if kinds.get(mill["roughing_tool"]) == "ball":
        yield f"fabrication.mill.roughing_tool: tool {mill['roughing_tool']} is a ball end mill; roughing needs a flat one"
    if hardware["kind"] == "printer":
        names = [material["name"] for material in materials]
        if len(names) != 2:
            yield f"materials: the printer builds with a resin and a support, two materials; {len(names)} are given"
        elif printer["resin"] is not None and printer["resin"] not in names:
            yield f"fabrication.printer.resin: '{printer['resin']}' is not one of the materials {names}"
    if film["texture"] is not None:
        yield from missing_file("fabrication.film.texture", film["texture"])
        yield from missing_file("fabrication.film.ink_calibration", film["ink_calibration"])


def missing_file(key, path):
    if not os.path.isfile(path):
        yield f"{key}: file '{path}' does not exist (relative paths are relative to {os.getcwd()})"


def preset_names(table):
    """The material names of a preset CSV (first column; '#' lines are comments)."""
    with open(table, newline="") as handle:
        rows = csv.DictReader(line for line in handle if not line.startswith("#"))
        return [row["material"] for row in rows]


# ---------------------------------------------------------------- stage keys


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


def normalised_paths(cfg):
    """A copy of ``cfg`` with the file paths it names normalised (``./a/../b.exr`` -> ``b.exr``)."""
    cfg = copy.deepcopy(cfg)
    for material in cfg["materials"]:
        if material["measurement"] is not None:
            material["measurement"] = os.path.normpath(material["measurement"])
    for key in ("measurement", "preset_table"):
        if cfg["target"][key] is not None:
            cfg["target"][key] = os.path.normpath(cfg["target"][key])
    film = cfg["fabrication"]["film"]
    for key in ("texture", "ink_calibration"):
        if film[key] is not None:
            film[key] = os.path.normpath(film[key])
    return cfg


def measurement_files(path):
    """A spot measurement EXR and its optional sidecar (``<file>.yaml`` or ``<stem>.yaml``, whose values
    override the header's; the rule of sssfab.io.read_spot_measurement)."""
    root, _ = os.path.splitext(path)
    return [path] + [sidecar for sidecar in (f"{path}.yaml", f"{root}.yaml") if os.path.isfile(sidecar)]


_sha256_of_path = {}


def file_sha256(path):
    if path not in _sha256_of_path:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        _sha256_of_path[path] = digest.hexdigest()
    return _sha256_of_path[path]


def stage_key(stage, record):
    text = json.dumps({"stage": stage, **record}, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


def stage_records(cfg):
    """Stage -> (key, record) of one variant, upstream stages first."""
    cfg = canonical(normalised_paths(cfg))
    target = cfg["target"]
    target_files = measurement_files(target["measurement"]) if "measurement" in target else []
    if "preset" in target:
        target_files.append(target["preset_table"])
    records = {
        "calibrate": {
            "params": {"materials": cfg["materials"], "calibration": cfg["calibration"], "eta": cfg["eta"]},
            "files": [
                path for m in cfg["materials"] if "measurement" in m for path in measurement_files(m["measurement"])
            ],
            "upstream": [],
        },
        "gamut": {
            "params": {"hardware": cfg["hardware"], "gamut": cfg["gamut"], "seed": cfg["seed"]},
            "files": [],
            "upstream": ["calibrate"],
        },
        "homogeneous": {
            "params": {"target": target, "mapping": cfg["mapping"]},
            "files": target_files,
            "upstream": ["gamut"],
        },
    }
    records.update(fabrication_records(cfg))
    keyed = {}
    for stage, spec in records.items():
        record = {
            "params": spec["params"],
            "files": {path: file_sha256(path) for path in spec["files"]},
            "upstream": {name: keyed[name][0] for name in spec["upstream"]},
        }
        keyed[stage] = (stage_key(stage, record), record)
    return keyed


SPLIT_SETTINGS = (
    "envelope_mm",
    "min_piece_mm",
    "max_boundary_shift_mm",
    "boundary_tolerance_mm",
    "stock_allowance_mm",
    "tools",
    "finishing_tool",
)


def fabrication_records(cfg):
    """The records of the fabrication stages: the mill splits its layers into pieces before
    ``cad``; the printer's ``cad`` reads the volume itself. ``film`` runs where a texture is given."""
    fabrication, hardware = cfg["fabrication"], cfg["hardware"]
    records = {}
    if hardware["kind"] == "mill":
        mill = fabrication["mill"]
        records["split"] = {
            "params": {"hardware": hardware, "mill": {key: mill[key] for key in SPLIT_SETTINGS}},
            "files": [],
            "upstream": ["homogeneous"],
        }
        records["cad"] = {"params": {"hardware": hardware, "machine": mill}, "files": [], "upstream": ["split"]}
    else:
        records["cad"] = {
            "params": {"hardware": hardware, "machine": fabrication["printer"]},
            "files": [],
            "upstream": ["homogeneous"],
        }
    film = fabrication["film"]
    upstream = ["calibrate", "homogeneous"] + list(records)
    if "texture" in film:
        records["film"] = {
            "params": {"film": film, "hardware": hardware},
            "files": [film["texture"], film["ink_calibration"]],
            "upstream": [],
        }
        upstream.append("film")
    machine = fabrication["mill"] if hardware["kind"] == "mill" else fabrication["printer"]
    records["package"] = {"params": {"hardware": hardware, "machine": machine}, "files": [], "upstream": upstream}
    return records


def register_runs(variants):
    """Fill ``STAGES`` (stage -> key -> record) and return run name -> {config, keys}."""
    runs = {}
    for name, cfg in variants.items():
        keys = {}
        for stage, (key, record) in stage_records(cfg).items():
            known = STAGES[stage].setdefault(key, record)
            if known != record:
                raise WorkflowError(f"stage key collision for {stage} {key}: two different records hash alike")
            keys[stage] = key
        runs[name] = {"config": cfg, "keys": keys}
    return runs


# ---------------------------------------------------------------- rule helpers


def stage_record(stage, key):
    try:
        return STAGES[stage][key]
    except KeyError:
        raise WorkflowError(
            f"results/{stage}/{key}/ belongs to no run of the current config; "
            "request it with the config that made it, or request the runs (rule all)"
        ) from None


def stage_params(stage, name):
    """params: function giving the canonical config section ``name`` of the stage's record."""
    return lambda wildcards: stage_record(stage, wildcards.key)["params"][name]


def stage_files(stage):
    """input: function giving the user files (measurements, preset table) the stage reads."""
    return lambda wildcards: sorted(stage_record(stage, wildcards.key)["files"])


def stage_outputs(stage, key):
    return {name: pattern.format(key=key) for name, pattern in getattr(rules, stage).output.items()}


def upstream_output(stage, upstream, name):
    """input: function giving output ``name`` of the ``upstream`` stage this stage's record reads."""
    return lambda wildcards: stage_outputs(upstream, stage_record(stage, wildcards.key)["upstream"][upstream])[name]


def run_outputs(wildcards):
    """Every output of every stage of every run."""
    return sorted(
        {
            path
            for run in RUNS.values()
            for stage, key in run["keys"].items()
            for path in stage_outputs(stage, key).values()
        }
    )


STAGES = {stage: {} for stage in ("calibrate", "gamut", "homogeneous", "split", "cad", "film", "package")}
RUNS = register_runs(resolve_variants(config))
