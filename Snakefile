# sssfab: fabricate a layered volume of basis materials whose diffuse BSSRDF matches a target.
# The stages, their keys and the config are described in workflow/rules/common.smk and
# workflow/schemas/config.schema.yaml (the reference of every config key).

from snakemake.utils import min_version, validate

min_version("9.0")


configfile: "config/config.yaml"


validate(config, "workflow/schemas/config.schema.yaml")


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/calibrate.smk"
include: "workflow/rules/gamut.smk"
include: "workflow/rules/homogeneous.smk"
include: "workflow/rules/split.smk"
include: "workflow/rules/cad.smk"
include: "workflow/rules/film.smk"
include: "workflow/rules/package.smk"
include: "workflow/rules/runs.smk"


rule all:
    input:
        run_outputs,
    default_target: True
    localrule: True
