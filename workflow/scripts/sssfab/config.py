"""The workflow's config: its schema, the defaults it gives, and the check of a whole config.

The schema (``workflow/schemas/config.schema.yaml``) is the one place that
holds every key, its type, its range and its default. What it cannot express
(a layer count the volume cannot hold, a tool that is not in the table, a
preset that is not in the table, ...) is checked by the settings object of the
section, in the module that owns the concept; each has ``from_config(section)``,
which fills absent keys with the schema's defaults (:func:`with_defaults`) and
raises :class:`ConfigError` naming the full key of every problem it finds.
:func:`problems` builds all of them for one config, adds the checks that span
sections, and returns every problem at once: the workflow calls it before any
job runs.

Keys whose schema gives a ``format`` of :data:`FILE_READERS` name a user file
of that kind (``measurement``: a spot measurement EXR with an optional sidecar,
:func:`sssfab.io.spot_sidecar_paths`): :func:`normalised_paths`,
:func:`user_files` and :func:`file_problems` (which reads each file with its
validating reader, so that a bad file is reported before any job runs) find
them through the schema, so a new file key needs nothing but its ``format``.

:func:`validated` checks a config that Snakemake merged from config files
against the schema and names, with each problem, the config file that set the
key.
"""

from __future__ import annotations

import copy
import math
import os
from functools import lru_cache
from pathlib import Path

import jsonschema
import yaml

from .io import InputError

SCHEMA_PATH = Path(__file__).resolve().parents[2] / "schemas" / "config.schema.yaml"
#: A user file's ``format`` in the schema -> (module, function) of its validating reader.
FILE_READERS = {
    "measurement": ("sssfab.io", "read_spot_measurement"),
    "table": ("sssfab.targets", "read_preset_table"),
    "atlas": ("sssfab.io", "read_window_atlas"),
    "texture": ("sssfab.io", "read_texture"),
    "ink-calibration": ("sssfab.fab.film", "read_ink_calibration"),
}
FILE_FORMATS = tuple(FILE_READERS)


class ConfigError(InputError):
    """Settings that cannot be made: ``problems`` lists each, naming its full config key."""

    def __init__(self, problems):
        self.problems = list(problems)
        super().__init__("; ".join(self.problems))


@lru_cache(maxsize=1)
def schema() -> dict:
    """The config's JSON Schema (draft 2020-12)."""
    return yaml.safe_load(SCHEMA_PATH.read_text())


def _resolve(node: dict) -> dict:
    """``node`` with a top-level ``$ref`` (to ``#/$defs/...``) replaced by its target, merged with the rest."""
    if "$ref" not in node:
        return node
    target = schema()
    for part in node["$ref"].removeprefix("#/").split("/"):
        target = target[part]
    return {**_resolve(target), **{key: value for key, value in node.items() if key != "$ref"}}


def section_schema(path: str) -> dict:
    """The schema of the section at the dotted ``path`` ("fabrication.mill"; "" the whole config)."""
    node = schema()
    for part in filter(None, path.split(".")):
        node = _resolve(node)["properties"][part]
    return _resolve(node)


def _filled(node: dict, value):
    """``value`` with the defaults of ``node`` filled in where keys are absent (recursively)."""
    node = _resolve(node)
    if value is None and "default" in node:
        value = copy.deepcopy(node["default"])
    if isinstance(value, dict) and "properties" in node:
        value = dict(value)
        for key, child in node["properties"].items():
            if key not in value and "default" in _resolve(child):
                value[key] = copy.deepcopy(_resolve(child)["default"])
            if key in value:
                value[key] = _filled(child, value[key])
        extra = node.get("additionalProperties")
        if isinstance(extra, dict):
            for key in set(value) - set(node["properties"]):
                value[key] = _filled(extra, value[key])
    elif isinstance(value, list) and isinstance(node.get("items"), dict):
        value = [_filled(node["items"], item) for item in value]
    return value


def with_defaults(path: str, section: dict | None) -> dict:
    """The section at ``path`` with the schema's defaults filled in, validated against its schema.

    Raises :class:`ConfigError` naming the full key of each value the schema rejects.
    """
    node = section_schema(path)
    value = _filled(node, {} if section is None else section)
    validator = jsonschema.Draft202012Validator({**node, "$defs": schema()["$defs"]})
    errors = sorted(validator.iter_errors(value), key=lambda error: [str(part) for part in error.absolute_path])
    if errors:
        raise ConfigError(schema_message(path, error) for error in errors)
    return value


def schema_message(path: str, error: jsonschema.ValidationError) -> str:
    """A schema error as '<full key> must be ..., got <value>' (or what is unknown or missing)."""
    if error.validator == "oneOf" and error.context:  # e.g. three numbers or null: say what the numbers lack
        specific = [e for e in error.context if not (e.validator == "type" and e.validator_value == "null")]
        error = jsonschema.exceptions.best_match(specific or error.context)
    key = key_of(path, error.absolute_path)
    value, rule = error.instance, error.validator_value
    if error.validator == "additionalProperties":
        unknown = sorted(set(value) - set(error.schema.get("properties", {})))
        known = ", ".join(error.schema.get("properties", {}))
        return f"{key}: unknown key {', '.join(map(repr, unknown))}" + (f"; expected one of {known}" if known else "")
    if error.validator == "required":
        missing = [name for name in rule if name not in value]
        return f"{key}: missing key {', '.join(map(repr, missing))}"
    expected = {
        "minimum": f">= {rule}", "exclusiveMinimum": "positive" if rule == 0 else f"> {rule}",
        "maximum": f"<= {rule}", "exclusiveMaximum": f"< {rule}", "enum": f"one of {rule}",
        "pattern": f"a match of {rule!r}", "minItems": f"a list of at least {rule} items",
        "maxItems": f"a list of at most {rule} items",
        "type": f"of type {rule}", "minLength": f"a text of at least {rule} characters",
    }.get(error.validator)
    if expected is None:
        return f"{key}: {error.message}"
    return f"{key} must be {expected}, got {value!r}"


def merged(base: dict, overrides: dict) -> dict:
    """``overrides`` deep-merged onto a copy of ``base``: mappings key by key, lists and scalars replace (the
    rule of Snakemake's --configfile)."""
    result = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(result.get(key), dict):
            result[key] = merged(result[key], value)
        else:
            result[key] = copy.deepcopy(value)
    return result


def read_yaml(path) -> dict:
    """A config file's mapping; InputError naming the file (and the line) when it is not one."""
    path = Path(path)
    try:
        value = yaml.safe_load(path.read_text())
    except OSError as error:
        raise InputError(f"{path}: cannot read the config file ({error.strerror})") from error
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise InputError(f"{path}{where}: not valid YAML ({getattr(error, 'problem', None) or error})") from error
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"{path}: expected a mapping of config sections, got {type(value).__name__}")
    return value


def load(paths) -> dict:
    """The config of the config files ``paths`` merged in order (as --configfile does), with the schema's defaults."""
    cfg: dict = {}
    for path in paths:
        cfg = merged(cfg, read_yaml(path))
    return with_defaults("", cfg)


def defaults(path: str) -> dict:
    """The schema's defaults of the section at ``path``."""
    return with_defaults(path, {})


def key_of(path: str, parts) -> str:
    """The dotted key of ``parts`` below ``path`` ("materials", [0, "name"] -> "materials[0].name")."""
    key = path
    for part in parts:
        key += f"[{part}]" if isinstance(part, int) else (f".{part}" if key else str(part))
    return key


def _walk(node: dict, value, key: str):
    """(key, schema node, value) of ``value`` and everything below it."""
    node = _resolve(node)
    yield key, node, value
    if isinstance(value, dict):
        properties = node.get("properties", {})
        extra = node.get("additionalProperties")
        for child, item in value.items():
            child_node = properties.get(child, extra if isinstance(extra, dict) else None)
            if child_node is not None:
                yield from _walk(child_node, item, key_of(key, [child]))
    elif isinstance(value, list) and isinstance(node.get("items"), dict):
        for index, item in enumerate(value):
            yield from _walk(node["items"], item, key_of(key, [index]))


def file_keys(cfg, path: str = "") -> list[tuple[str, str, str]]:
    """(key, format, path) of every user file that ``cfg`` (the section at ``path``; "" the whole config) names."""
    node = section_schema(path) if path else schema()
    return [(key, child.get("format"), value) for key, child, value in _walk(node, cfg, path)
            if child.get("format") in FILE_FORMATS and isinstance(value, str)]


def normalised_paths(cfg: dict, path: str = "") -> dict:
    """A copy of ``cfg`` with the file paths it names normalised (``./a/../b.exr`` -> ``b.exr``)."""
    cfg = copy.deepcopy(cfg)
    for key, _, value in file_keys(cfg, path):
        _set(cfg, key.removeprefix(path).lstrip("."), os.path.normpath(value))
    return cfg


def _set(cfg, key: str, value) -> None:
    parts = [int(p) if p.isdigit() else p for p in key.replace("[", ".").replace("]", "").split(".") if p]
    target = cfg
    for part in parts[:-1]:
        target = target[part]
    target[parts[-1]] = value


def user_files(cfg: dict, path: str = "") -> dict[str, list[str]]:
    """The user files the section at ``path`` names, by key name: a measurement with its sidecar, if any."""
    from .io import spot_sidecar_paths

    files: dict[str, list[str]] = {}
    for key, kind, value in file_keys(cfg, path):
        name = key.rsplit(".", 1)[-1].split("[", 1)[0]
        files.setdefault(name, []).append(value)
        if kind == "measurement":
            files.setdefault(f"{name}_sidecar", []).extend(str(p) for p in spot_sidecar_paths(value))
    return files


def missing_files(cfg, path: str = "") -> list[str]:
    """A problem for each user file that ``cfg`` (the section at ``path``) names and that does not exist."""
    return [f"{key}: file '{value}' does not exist (no such file; relative paths are relative to {os.getcwd()})"
            for key, _, value in file_keys(cfg, path) if not os.path.isfile(value)]


_READ_FILES: dict = {}  # (format, path, mtime, size) -> the reader's problem or None: each file is read once


def file_problems(cfg, path: str = "") -> list[str]:
    """A problem for each user file that ``cfg`` (the section at ``path``) names, exists and that its reader
    (:data:`FILE_READERS`) rejects: '<key>: <the reader's message, naming the file and the field>'."""
    import importlib

    from .io import InputError

    found = []
    for key, kind, value in file_keys(cfg, path):
        if not os.path.isfile(value):
            continue  # missing_files reports it
        stat = os.stat(value)
        cache = (kind, os.path.abspath(value), stat.st_mtime_ns, stat.st_size)
        if cache not in _READ_FILES:
            module, function = FILE_READERS[kind]
            try:
                getattr(importlib.import_module(module), function)(value)
                _READ_FILES[cache] = None
            except InputError as error:
                _READ_FILES[cache] = str(error)
        if _READ_FILES[cache] is not None:
            found.append(f"{key}: {_READ_FILES[cache]}")
    return found


def origin(key: str, files) -> str | None:
    """The last of the config ``files`` that sets ``key`` (dotted, as :func:`key_of` writes it), or None.

    A list is set by the file that sets it as a whole (config files replace lists)."""
    parts = [int(p) if p.isdigit() else p for p in key.replace("[", ".").replace("]", "").split(".") if p]
    for path in reversed(list(files)):
        try:
            node = read_yaml(path)
        except InputError:
            continue
        for part in parts:
            if isinstance(node, list):
                return str(path)
            if not isinstance(node, dict) or part not in node:
                break
            node = node[part]
        else:
            return str(path)
    return None


def validated(cfg: dict, files=()) -> dict:
    """``cfg`` (merged from the config ``files``, in order) with the schema's defaults, checked by the schema.

    Raises :class:`ConfigError` whose problems each name the key, the bad value, what is expected and the config
    file that set the key (where one of ``files`` did)."""
    try:
        return with_defaults("", cfg)
    except ConfigError as error:
        raise ConfigError(_with_origin(problem, files) for problem in error.problems) from None


def _with_origin(problem: str, files) -> str:
    key = problem.split(" ", 1)[0].rstrip(":")
    if ": unknown key '" in problem:  # the file that has the unknown key, not the last one that sets its section
        key = key_of(key, [problem.split(": unknown key '", 1)[1].split("'", 1)[0]])
    source = origin(key, files) if key else None
    return f"{problem} (set in {source})" if source else problem


def non_finite_numbers(value, key: str = ""):
    """A problem for each NaN or infinite number in ``value``."""
    if isinstance(value, float) and not math.isfinite(value):
        yield f"{key}: {value} is not a finite number"
    elif isinstance(value, dict):
        for child, item in value.items():
            yield from non_finite_numbers(item, key_of(key, [child]))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from non_finite_numbers(item, key_of(key, [index]))


def problems(cfg: dict) -> list[str]:
    """Every problem of a whole (schema-validated) config that the schema cannot express, each naming its key.

    Builds the settings object of every section (:mod:`sssfab.settings`) and
    the checks that span sections; an empty list means the config can be made.
    """
    from .settings import RunSettings

    found = list(non_finite_numbers(cfg))
    if found:
        return found
    try:
        RunSettings.from_config(cfg)
    except ConfigError as error:
        return error.problems
    return []
