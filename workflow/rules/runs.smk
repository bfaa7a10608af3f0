"""The readable index of each run: results/runs/<run>/index.json and one symlink per stage.

The index names a run, not a stage key, so it is written by hooks, never by a
job (a job would rerun whenever the config switched between runs that share
their keyed results). It is written for every run whose outputs all exist:
after a successful run (onsuccess), and when the workflow is loaded, because
Snakemake skips onsuccess when there is nothing to be done, which is exactly
the case of switching back to a config whose results are already there.
"""

import json
import os

from snakemake_interface_executor_plugins.settings import ExecMode

RUNS_DIR = "results/runs"


def write_complete_run_indexes():
    for name, run in RUNS.items():
        outputs = {stage: stage_outputs(stage, key) for stage, key in run["keys"].items()}
        if all(os.path.exists(path) for files in outputs.values() for path in files.values()):
            write_run_index(name, run, outputs)


def write_run_index(name, run, outputs):
    folder = os.path.join(RUNS_DIR, name)
    os.makedirs(folder, exist_ok=True)
    stages = {}
    for stage, files in outputs.items():
        stage_dir = os.path.dirname(next(iter(files.values())))
        stages[stage] = {"key": run["keys"][stage], "dir": stage_dir, "outputs": files}
        link_atomically(os.path.join(folder, stage), stage_dir)
    index = {"run": name, "stages": stages, "config": run["config"]}
    path = os.path.join(folder, "index.json")
    with open(f"{path}.tmp", "w") as handle:
        json.dump(index, handle, indent=2)
        handle.write("\n")
    os.replace(f"{path}.tmp", path)


def link_atomically(link, target):
    """Make ``link`` a relative symlink to ``target``, replacing what was there."""
    temporary = f"{link}.tmp"
    if os.path.lexists(temporary):
        os.remove(temporary)
    os.symlink(os.path.relpath(target, os.path.dirname(link)), temporary)
    os.replace(temporary, link)


if workflow.exec_mode == ExecMode.DEFAULT:
    write_complete_run_indexes()


onsuccess:
    write_complete_run_indexes()
