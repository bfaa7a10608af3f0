# sssfab: fabricate a layered volume of basis materials whose diffuse BSSRDF matches a target.
# The stages are declared in workflow/stages.py (the stage table), their shared helpers in
# workflow/rules/common.smk, and every config key in workflow/schemas/config.schema.yaml.

import os

from snakemake.exceptions import WorkflowError
from snakemake.utils import min_version

from sssfab import config as sssfab_config
from sssfab import logs as sssfab_logs

min_version("9.0")


configfile: "config/config.yaml"


def config_files():
    """The config files in the order they were merged (config/config.yaml, then each --configfile), relative to
    the working directory where they lie in it."""
    given = [str(path) for path in workflow.config_settings.configfiles]
    files = [path for path in map(str, workflow.configfiles) if path not in given] + given
    return [os.path.relpath(path) if not os.path.relpath(path).startswith("..") else path for path in files]


try:
    checked = sssfab_config.validated(config, config_files())
except sssfab_config.ConfigError as error:
    raise WorkflowError("Invalid config:\n" + "\n".join(f"  - {problem}" for problem in error.problems)) from None
config.clear()
config.update(checked)
os.environ[sssfab_logs.WORKFLOW_PID_VARIABLE] = str(os.getpid())  # a stage ends itself when this process ends


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"


for rule_file in stage_rule_files():

    include: rule_file


include: "workflow/rules/compare.smk"


include: "workflow/rules/runs.smk"


rule all:
    input:
        run_outputs,
    default_target: True
    localrule: True
