# sssfab: fabricate a layered volume of basis materials whose diffuse BSSRDF matches a target.
# The stages are declared in workflow/stages.py (the stage table), their shared helpers in
# workflow/rules/common.smk, and every config key in workflow/schemas/config.schema.yaml.

from snakemake.utils import min_version, validate

min_version("9.0")


configfile: "config/config.yaml"


validate(config, "workflow/schemas/config.schema.yaml")


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"


for rule_file in stage_rule_files():

    include: rule_file


include: "workflow/rules/runs.smk"


rule all:
    input:
        run_outputs,
    default_target: True
    localrule: True
