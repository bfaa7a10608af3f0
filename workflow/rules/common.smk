"""Helpers the rules share: the variants of the config, their checks, and the rules' params, inputs and outputs.

The stages, their params, inputs, outputs and keys are declared in the stage
table (workflow/stages.py); everything here follows from it.

Variants. Without a ``sweep:`` the validated config is the only variant, named
``run.name``. With one, each ``sweep: {<variant>: <overrides>}`` entry is a
variant named ``<run.name>/<variant>``: its overrides are deep-merged onto the
config (without ``sweep``) exactly as a --configfile is merged onto
config/config.yaml, and the result is validated against the schema again.

Checks. Before any job runs, every variant is checked for what the schema
cannot express (:func:`sssfab.config.problems`: layers that do not fit the
volume, a layer count the materials cannot fill, missing files, ...) and every
user file it names is read by its validating reader
(:func:`sssfab.config.file_problems`: a NaN pixel, a missing attribute, a
truncated EXR); all problems are reported at once, each naming its key.

Keys. Every intermediate lives under ``results/<stage>/<key>/`` (the stage
table's records). Variants whose records for a stage agree share its key,
hence one job; a changed setting changes the keys of the stages that read it
and of those downstream, and of no others. The rules take ``{key}`` as their
only wildcard and look up params and inputs in ``RECORDS``.
"""

import copy
import hashlib
import importlib.util
import json
import os
import sys

from snakemake.exceptions import WorkflowError
from snakemake.utils import update_config
from snakemake_interface_executor_plugins.settings import ExecMode

from sssfab import config as sssfab_config


def load_stage_table():
    """The stage table module (workflow/stages.py), imported by path."""
    spec = importlib.util.spec_from_file_location("workflow_stages", os.path.join(workflow.basedir, "workflow", "stages.py"))
    table = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = table
    spec.loader.exec_module(table)
    return table


stages = load_stage_table()


wildcard_constraints:
    key=f"[0-9a-f]{{{stages.KEY_LENGTH}}}",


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
            merged = sssfab_config.validated(merged)
        except sssfab_config.ConfigError as error:
            listing = "\n".join(f"  - sweep.{variant}: {problem}" for problem in error.problems)
            raise WorkflowError(f"Invalid config: the overrides of sweep.{variant} make an invalid config:\n{listing}")
        del merged["sweep"]
        variants[f"{name}/{variant}"] = merged
    for variant, cfg in variants.items():
        problems = sssfab_config.problems(cfg)
        if not problems and workflow.exec_mode == ExecMode.DEFAULT:  # a job's process need not read them again
            problems = sssfab_config.file_problems(cfg)
        if problems:
            listing = "\n".join(f"  - {problem}" for problem in problems)
            raise WorkflowError(f"Invalid config or input file for run '{variant}':\n{listing}")
    return variants


def register_runs(variants):
    """Fill ``RECORDS`` (stage -> key -> record) and ``INPUTS`` (stage -> key -> the rule's named inputs: user
    files and upstream outputs); return run name -> {config, keys}."""
    runs = {}
    for name, cfg in variants.items():
        keys = {}
        for stage, (key, record) in stages.records(cfg).items():
            known = RECORDS[stage].setdefault(key, record)
            if known != record:
                raise WorkflowError(f"stage key collision for {stage} {key}: two different records hash alike")
            keys[stage] = key
            files = stages.stage_files(stages.STAGES[stage], cfg)
            INPUTS[stage][key] = {
                **{kind: paths[0] if len(paths) == 1 else sorted(paths) for kind, paths in files.items() if paths},
                **{kind: stages.output_paths(source, keys[source])[output]
                   for kind, (source, output) in stages.stage_inputs(stages.STAGES[stage], cfg).items()},
            }
        runs[name] = {"config": cfg, "keys": keys}
    return runs


# ---------------------------------------------------------------- rule helpers


def stage_record(stage, key):
    try:
        return RECORDS[stage][key]
    except KeyError:
        raise WorkflowError(
            f"results/{stage}/{key}/ belongs to no run of the current config; "
            "request it with the config that made it, or request the runs (rule all)"
        ) from None


def stage_rule_params(stage):
    """params: the canonical config section of each of the stage's params (the stage table's)."""
    return {name: (lambda wildcards, name=name: stage_record(stage, wildcards.key)["params"][name])
            for name in stages.STAGES[stage].params}


def stage_rule_inputs(stage):
    """input (with unpack): the user files and the upstream outputs the stage's record reads."""

    def inputs(wildcards):
        stage_record(stage, wildcards.key)  # a key of no run: say so
        return INPUTS[stage][wildcards.key]

    return inputs


def stage_rule_outputs(stage):
    """output: the stage's outputs under results/<stage>/{key}/, its pictures marked for the report."""
    spec = stages.STAGES[stage]
    outputs = {}
    for name, output in spec.outputs.items():
        path = f"results/{stage}/{{key}}/{output.file}"
        if output.directory:
            path = directory(path)
        elif output.caption is not None:
            path = report(path, caption=f"../report/{output.caption}.rst", category=spec.category,
                          subcategory=stage)
        outputs[name] = path
    return outputs


def upstream_chain(stage, key):
    """Stage -> key of the job ``key`` of ``stage`` and of every job upstream of it, in the table's order."""
    found, pending = {}, [(stage, key)]
    while pending:
        name, name_key = pending.pop()
        if name not in found:
            found[name] = name_key
            pending.extend(stage_record(name, name_key)["upstream"].items())
    return {name: found[name] for name in stages.STAGES if name in found}


def stage_provenance(stage):
    """params: stage -> {key, params, files} of the job and of every job upstream of it (what
    :func:`sssfab.provenance.record` holds of them)."""
    def chain(wildcards):
        return {name: {"key": key, **{part: RECORDS[name][key][part] for part in ("params", "files")}}
                for name, key in upstream_chain(stage, wildcards.key).items()}

    return chain


def upstream_benchmarks(stage):
    """params: stage -> benchmark file of every job upstream of the job (their run times, read by path: a
    benchmark is no stage's output, so it cannot be an input)."""
    def benchmarks(wildcards):
        return {name: stage_benchmark(name).format(key=key)
                for name, key in upstream_chain(stage, wildcards.key).items() if name != stage}

    return benchmarks


def stage_log(stage):
    return f"logs/{stage}/{{key}}.log"


def stage_benchmark(stage):
    return f"benchmarks/{stage}/{{key}}.tsv"


def stage_outputs(stage, key):
    return stages.output_paths(stage, key)


def run_outputs(wildcards):
    """Every output of every stage of every run, and the sweep's comparison."""
    paths = {path for run in RUNS.values() for stage, key in run["keys"].items()
             for path in stage_outputs(stage, key).values()}
    return sorted(paths | set(COMPARISON["outputs"].values() if COMPARISON else ()))


COMPARED = {"evaluate": "metrics", "cad": "report", "package": "manifest"}  # stage -> output a comparison reads


def sweep_comparison(runs):
    """A sweep's comparison of its variants: {"inputs": variant -> {stage: path} (:data:`COMPARED`), "outputs",
    "key"} (the key hashes the inputs, so it changes with any variant's); None without a sweep."""
    if not config["sweep"]:
        return None
    inputs = {name: {stage: stage_outputs(stage, run["keys"][stage])[output] for stage, output in COMPARED.items()}
              for name, run in runs.items()}
    key = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[: stages.KEY_LENGTH]
    folder = f"results/compare/{key}"
    outputs = {"table": f"{folder}/comparison.csv", "markdown": f"{folder}/comparison.md",
               "plot": f"{folder}/comparison.png"}
    return {"inputs": inputs, "outputs": outputs, "key": key}


def stage_rule_files():
    """The rule file of each stage of the table."""
    return [f"workflow/rules/{stage.name}.smk" for stage in stages.TABLE]


RECORDS = {stage.name: {} for stage in stages.TABLE}
INPUTS = {stage.name: {} for stage in stages.TABLE}
RUNS = register_runs(resolve_variants(config))
COMPARISON = sweep_comparison(RUNS)
