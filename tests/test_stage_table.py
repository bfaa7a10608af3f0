"""The stage table (workflow/stages.py) is the one declaration of the stages: a new stage needs only its row, its
rule file and its script, and the machine and the source of the final volume are each decided in one place."""

import json
import re
from pathlib import Path

import pytest
from sssfab import config
from test_workflow_dag import REPO, TINY, copy_run, keys_of, overrides, planned, snakemake, stage_table

ROW = '''
TABLE.append(Stage("summary", params={"run": "run"}, inputs={"volume": ("{made}", "volume"), "gamut": ("gamut", "gamut")},
                   outputs={"summary": Output("summary.json")}))
STAGES = {stage.name: stage for stage in TABLE}
'''
RULE = '''rule summary:
    """A summary of the volume as it will be made."""
    input:
        unpack(stage_rule_inputs("summary")),
    output:
        **stage_rule_outputs("summary"),
    params:
        **stage_rule_params("summary"),
    log:
        stage_log("summary"),
    benchmark:
        stage_benchmark("summary")
    script:
        "../scripts/summary.py"
'''
SCRIPT = '''"""Stage summary: the run's name and the volume's shape."""

from sssfab import io, logs
from sssfab.volume import LayeredVolume

logs.to_file(snakemake.log[0])
volume = LayeredVolume.load(snakemake.input.volume)
io.write_json(snakemake.output.summary, {"run": snakemake.params.run["name"], "shape": list(volume.materials.shape),
                                         "gamut": str(snakemake.input.gamut)})
'''


@pytest.mark.slow  # a whole-workflow run
def test_a_new_stage_is_a_row_a_rule_file_and_a_script(tiny_run, tmp_path):
    workdir = copy_run(tiny_run, tmp_path)  # the other stages have run
    with open(workdir / "workflow" / "stages.py", "a") as table:
        table.write(ROW)
    (workdir / "workflow" / "rules" / "summary.smk").write_text(RULE)
    (workdir / "workflow" / "scripts" / "summary.py").write_text(SCRIPT)
    assert "summary" in stage_table(workdir).stages_of(config.load([workdir / "config" / "config.yaml",
                                                                     workdir / TINY]))
    jobs = planned(snakemake(workdir, TINY))
    assert {rule: len(keys) for rule, keys in jobs.items()} == {"summary": 1, "all": 0}
    snakemake(workdir, TINY, dry_run=False)  # rule all asks for it
    keys = keys_of(workdir, "tiny")
    summary = json.loads((workdir / "results" / "summary" / keys["summary"] / "summary.json").read_text())
    # its inputs: the volume as it will be made (the printer's: the homogeneous mapping's) and the gamut
    assert summary == {"run": "tiny", "shape": [8, 8, 2], "gamut": f"results/gamut/{keys['gamut']}/gamut.npz"}
    # its key follows its params alone: a new run name reruns it and nothing else
    renamed = overrides(workdir, "renamed", {"run": {"name": "renamed"}})
    assert set(planned(snakemake(workdir, TINY, renamed))) == {"summary", "all"}


MACHINE_CHOICE = re.compile(r"""(==|!=)\s*["'](mill|printer)["']|["'](mill|printer)["']\s*(==|!=)|\[["']kind["']\]""")
VOLUME_SOURCE = re.compile(r"""["']homogeneous["']""")


def workflow_sources():
    root = REPO / "workflow"
    return sorted(p for p in [*root.glob("*.py"), *root.glob("rules/*.smk"), *root.glob("scripts/*.py")])


def test_the_machine_is_decided_in_one_place_of_the_workflow():
    found = [(path.relative_to(REPO), line) for path in workflow_sources()
             for line in path.read_text().splitlines() if MACHINE_CHOICE.search(line)]
    assert [str(path) for path, _ in found] == ["workflow/stages.py", "workflow/stages.py"], found
    assert any("def machine" in line or 'return cfg["hardware"]["kind"]' in line for _, line in found)


def test_the_source_of_the_final_volume_is_named_in_one_place():
    table = stage_table()
    # a stage reads a volume by name only along the heterogeneous chain; the others read {volume} or {made}
    named = {(stage.name, source) for stage in table.TABLE for source, output in stage.inputs.values()
             if output == "volume" and not source.startswith("{")}
    assert named == {("optimize", "initialize"), ("texture", "optimize")}
    defaults = config.load([REPO / "config" / "config.yaml"])
    homogeneous = {**defaults, "target": {**defaults["target"], "preset": "marble"}}
    sample = {**defaults, "target": {**defaults["target"], "preset": None, "sample": "marble"}}
    assert table.volume_stage(homogeneous) == "homogeneous"
    assert table.volume_stage(sample) == "texture"
    assert table.volume_stage({**sample, "texture": {**sample["texture"], "enabled": False}}) == "optimize"
    # and nothing outside the table names it, but the stage's own rule file and script
    others = [path for path in workflow_sources() if path.stem not in ("stages", "homogeneous")
              and VOLUME_SOURCE.search(path.read_text())]
    assert others == [], others


def test_every_stage_has_its_rule_file_and_script():
    for stage in stage_table().TABLE:
        assert (REPO / "workflow" / "rules" / f"{stage.name}.smk").is_file()
        assert (REPO / "workflow" / "scripts" / f"{stage.name}.py").is_file()
        assert Path(REPO / "workflow" / "rules" / f"{stage.name}.smk").read_text().startswith(f"rule {stage.name}:")
