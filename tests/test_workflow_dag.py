"""The workflow's DAG, read from Snakemake dry runs of the real Snakefile.

Each test works in a temporary copy of the workflow (Snakefile, workflow/,
config/, profiles/, envs/), runs ``python -m snakemake`` in it as a user would,
and reads the jobs a dry run plans (rule and ``{key}`` of each). Where outputs
must exist, the workflow really runs on the tiny config (the real rules,
scripts, library and Snakemake bookkeeping in seconds), so a later dry run
plans exactly the jobs Snakemake would rerun under its default rerun triggers.
"""

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from io import BytesIO
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import yaml
from PIL import Image
from sssfab import config, io
from sssfab.gamut import Gamut
from sssfab.volume import LayeredVolume

pytestmark = pytest.mark.slow  # whole-workflow runs (dry and real) of the tiny configs

REPO = Path(__file__).resolve().parents[1]
TINY = "tests/configs/tiny.yaml"
MEASUREMENT_ATTRIBUTES = {"pitch_mm": 0.1, "power_r": 1.0, "power_g": 1.0, "power_b": 1.0, "eta": 1.5}


def stage_table(root: Path = REPO):
    """The stage table module of the workflow under ``root`` (workflow/stages.py)."""
    spec = importlib.util.spec_from_file_location(f"stages_{abs(hash(str(root)))}", root / "workflow" / "stages.py")
    table = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = table
    spec.loader.exec_module(table)
    return table


def stages_of(*configfiles: str, root: Path = REPO) -> tuple[str, ...]:
    """The stages the table runs for the config files (merged onto config/config.yaml as Snakemake does)."""
    return tuple(stage_table(root).stages_of(config.load([root / "config" / "config.yaml",
                                                           *(root / name for name in configfiles)])))


STAGES = stages_of(TINY)  # the tiny config is a printer
MILL_STAGES = stages_of("config/mill.yaml")
JOB = re.compile(r"^(?:local)?rule (\w+):\n((?:    .*\n?)*)", re.MULTILINE)
KEY = re.compile(r"^    wildcards: key=(\w+)$", re.MULTILINE)
NOTHING_TO_DO = "Nothing to be done"


def copy_workflow(destination: Path) -> Path:
    destination.mkdir(parents=True, exist_ok=True)
    shutil.copy2(REPO / "Snakefile", destination)
    ignore = shutil.ignore_patterns("__pycache__", "sssfab")  # the installed library is used
    for folder in ("workflow", "config", "profiles", "envs", "tests/configs"):
        shutil.copytree(REPO / folder, destination / folder, ignore=ignore)
    return destination


def copy_run(run: Path, destination: Path) -> Path:
    """A copy of the workflow directory ``run``, its results and Snakemake's records included (times kept, so
    that Snakemake sees the outputs as they were)."""
    shutil.copytree(run, destination, symlinks=True, dirs_exist_ok=True)
    return destination


def snakemake(workdir: Path, *configfiles: str, dry_run: bool = True) -> str:
    """Run Snakemake in ``workdir`` with the default workflow profile; return its output (stdout + stderr)."""
    command = [sys.executable, "-m", "snakemake", "--configfile", *configfiles]
    if dry_run:
        command.append("--dry-run")
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    done = subprocess.run(command, cwd=workdir, env=env, capture_output=True, text=True, timeout=300)
    output = done.stdout + done.stderr
    if done.returncode != 0:
        raise SnakemakeFailed(output)
    return output


class SnakemakeFailed(Exception):
    pass


def planned(output: str) -> dict[str, set[str]]:
    """Rule -> keys of the jobs a dry run lists (rule all has none)."""
    jobs = {}
    for rule, body in JOB.findall(output):
        jobs.setdefault(rule, set()).update(KEY.findall(body))
    return jobs


def overrides(workdir: Path, name: str, settings: dict) -> str:
    """Write a config file of ``settings`` (merged over the others on the command line)."""
    path = workdir / "overrides" / f"{name}.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(yaml.safe_dump(settings))
    return str(path.relative_to(workdir))


def run_index(workdir: Path, run: str) -> dict:
    return json.loads((workdir / "results" / "runs" / run / "index.json").read_text())


def keys_of(workdir: Path, run: str) -> dict[str, str]:
    return {stage: entry["key"] for stage, entry in run_index(workdir, run)["stages"].items()}


@pytest.fixture(scope="module")
def made(tiny_run, tmp_path_factory) -> Path:
    """A copy of the workflow in which the tiny config has run (tests that add runs to it come last)."""
    return copy_run(tiny_run, tmp_path_factory.mktemp("made"))


def test_a_workflow_moved_with_its_results_reruns_nothing(made, tmp_path):
    # no job's params hold where the workflow lies (the package's provenance finds its git state by itself)
    assert NOTHING_TO_DO in snakemake(copy_run(made, tmp_path / "moved"), TINY)


def test_a_fresh_config_plans_each_stage_once_with_the_default_profile(tmp_path):
    output = snakemake(copy_workflow(tmp_path), TINY)
    assert "Using workflow specific profile profiles/default" in output
    jobs = planned(output)
    assert {rule: len(keys) for rule, keys in jobs.items() if rule != "all"} == dict.fromkeys(STAGES, 1)
    assert not (tmp_path / "results").exists() and not (tmp_path / "logs").exists()  # a dry run writes nothing


def test_a_run_writes_its_index_pointing_at_the_keyed_outputs(made):
    index = run_index(made, "tiny")
    for stage, entry in index["stages"].items():
        assert entry["dir"] == f"results/{stage}/{entry['key']}"
        assert all((made / path).exists() for path in entry["outputs"].values())  # files, and cad's folder
        link = made / "results" / "runs" / "tiny" / stage
        assert link.resolve() == (made / entry["dir"]).resolve()
    assert index["config"]["hardware"]["n_layers"] == 2


def test_the_printer_archive_describes_its_slices(made):
    keys = keys_of(made, "tiny")
    with zipfile.ZipFile(made / f"results/package/{keys['package']}/job.zip") as job:
        manifest = json.loads(job.read("manifest.json"))
        slicing = manifest["printer"]["slicing"]
        first = Image.open(BytesIO(job.read(manifest["printer"]["slices"][0])))
    assert first.size == (slicing["width_px"], slicing["height_px"])
    assert first.info["dpi"] == pytest.approx(tuple(slicing["dpi"]), abs=0.01)
    assert sorted(slicing["colours"]) == ["red", "white"] and slicing["empty_colour"] == "#000000"
    assert slicing["slice_mm"] == 0.1 and slicing["pixel_mm"] == [0.1, 0.1] and "tray" in slicing["build_frame"]


def test_the_stages_receive_their_config_sections_as_params(made):
    keys = keys_of(made, "tiny")
    calibrate = json.loads((made / f"results/calibrate/{keys['calibrate']}/materials.json").read_text())
    assert [m["name"] for m in calibrate["materials"]] == ["white", "red"]
    assert all(m["eta"] == 1.5 for m in calibrate["materials"])
    gamut = Gamut.load(made / f"results/gamut/{keys['gamut']}/gamut.npz")
    assert gamut.hardware.n_layers == 2 and gamut.settings["seed"] == 0 and gamut.settings["n_k"] == 16
    metrics = json.loads((made / f"results/homogeneous/{keys['homogeneous']}/metrics.json").read_text())
    assert metrics["target"] == "marble"
    volume = LayeredVolume.load(made / f"results/homogeneous/{keys['homogeneous']}/volume.npz")
    layout = [(entry["material"], entry["thickness_mm"]) for entry in metrics["layout"]]
    assert volume.materials.shape == (8, 8, 2) and sum(t for _, t in layout) == pytest.approx(4.0)


def test_a_made_config_plans_nothing(made):
    assert NOTHING_TO_DO in snakemake(made, TINY)


def test_changing_a_mapping_setting_reruns_the_mapping_and_what_follows_only(made):
    jobs = planned(snakemake(made, TINY, overrides(made, "more-probes", {"homogeneous": {"n_probe": 8}})))
    assert set(jobs) == {"homogeneous", "cad", "package", "evaluate", "all"}
    assert jobs["homogeneous"].isdisjoint({keys_of(made, "tiny")["homogeneous"]})


def test_changing_the_layer_count_reruns_the_gamut_and_what_follows_but_not_calibrate(made):
    jobs = planned(snakemake(made, TINY, overrides(made, "three-layers", {"hardware": {"n_layers": 3}})))
    assert set(jobs) == {"gamut", "homogeneous", "cad", "package", "evaluate", "all"}
    assert jobs["gamut"].isdisjoint({keys_of(made, "tiny")["gamut"]})


def test_spelling_the_same_settings_differently_keeps_every_key(made):
    tiny = yaml.safe_load((made / TINY).read_text())
    respelled = {section: tiny[section] for section in reversed(list(tiny))}
    respelled["hardware"] = {"volume_mm": [4, 4, 4], "voxel_mm": [0.5, 0.5, 0.5], "min_layer_mm": 0.5,
                             "n_layers": 2, "kind": "printer", "name": "tiny"}
    respelled["gamut"] = {"map": {"n": 4.0, "log_spacing": True}, "n_k": 16.0, "cluster_tolerance": 0.01}
    respelled["homogeneous"] = {"n_probe": 4}
    respelled["materials"][0]["measurement"] = None
    path = made / "overrides" / "respelled.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(yaml.safe_dump(respelled, sort_keys=False))
    assert NOTHING_TO_DO in snakemake(made, str(path.relative_to(made)))


def test_switching_back_to_an_earlier_config_reruns_nothing(made, tmp_path):
    # (that two runs of one config make the same numbers is shown by test_slurm against the shared run)
    workdir = copy_run(made, tmp_path / "switched")
    first = keys_of(workdir, "tiny")
    made_first = {path: path.stat().st_mtime_ns for stage in STAGES for path in (workdir / "results" / stage).glob("*/*")}
    more_probes = overrides(workdir, "more-probes", {"homogeneous": {"n_probe": 8}})
    snakemake(workdir, TINY, more_probes)  # a dry run changes nothing, the index included
    assert keys_of(workdir, "tiny") == first
    output = snakemake(workdir, TINY, more_probes, dry_run=False)
    assert keys_of(workdir, "tiny")["homogeneous"] != first["homogeneous"]
    # the run ends with its summary: where the archive is, what was made
    summary = output[output.index("run 'tiny':"):].splitlines()
    assert summary[1] == "  job archive: results/runs/tiny/package/job.zip (setup sheet: results/runs/tiny/package/setup.html)"
    assert summary[2].startswith("  layout (top first): ") and "error (Eq. 5) 0.0" in summary[2]
    assert (workdir / "results" / "runs" / "tiny" / "package" / "job.zip").is_file()

    assert NOTHING_TO_DO in snakemake(workdir, TINY)
    assert NOTHING_TO_DO in snakemake(workdir, TINY, dry_run=False)
    assert keys_of(workdir, "tiny") == first  # the index follows the config, though no job ran
    assert {path: path.stat().st_mtime_ns for path in made_first} == made_first


def test_a_sweep_shares_the_stages_its_variants_agree_on(made):
    sweep = overrides(made, "sweep", {
        "run": {"name": "tiny-sweep"},
        "sweep": {
            "two-marble": {},
            "two-skin": {"target": {"preset": "skin1"}},
            "three-marble": {"hardware": {"n_layers": 3}},
            "three-skin": {"hardware": {"n_layers": 3}, "target": {"preset": "skin1"}},
        },
    })
    jobs = planned(snakemake(made, TINY, sweep))
    # two-marble is the tiny config already made: only the other variants' new stages run,
    # and the two three-layer variants share one gamut
    assert {rule: len(keys) for rule, keys in jobs.items() if rule != "all"} == {
        "gamut": 1, "homogeneous": 3, "cad": 3, "package": 3, "evaluate": 3, "compare": 0}  # compare has no key
    assert {keys_of(made, "tiny")["gamut"]}.isdisjoint(jobs["gamut"])


def test_a_sweep_is_compared_and_a_change_to_one_variant_reruns_that_variant_only(made):
    # the marble variant is the tiny config already made: only the skin variant and the comparison run
    variants = {"marble": {}, "skin": {"target": {"preset": "skin2"}}}
    sweep = overrides(made, "compared", {"run": {"name": "tiny-compared"}, "sweep": variants})
    snakemake(made, TINY, sweep, dry_run=False)
    table = (made / "results" / "runs" / "tiny-compared" / "compare" / "comparison.csv").read_text().splitlines()
    rows = [dict(zip(table[0].split(","), line.split(","))) for line in table[1:]]
    assert [row["variant"] for row in rows] == ["tiny-compared/marble", "tiny-compared/skin"]
    assert [row["target"] for row in rows] == ["marble", "skin2"] and all(float(r["relative_error_as_made"]) > 0 for r in rows)
    assert (made / "results" / "runs" / "tiny-compared" / "compare" / "comparison.png").is_file()
    skin = keys_of(made, "tiny-compared/skin")

    changed = overrides(made, "compared-changed", {"run": {"name": "tiny-compared"}, "sweep": dict(
        variants, skin={"target": {"preset": "skin2"}, "homogeneous": {"n_probe": 8}})})
    jobs = planned(snakemake(made, TINY, changed))
    assert {rule: len(keys) for rule, keys in jobs.items() if rule != "all"} == {
        "homogeneous": 1, "cad": 1, "package": 1, "evaluate": 1, "compare": 0}
    assert jobs["homogeneous"].isdisjoint({skin["homogeneous"]})
    assert NOTHING_TO_DO in snakemake(made, TINY, sweep)  # changed back: nothing reruns


@pytest.mark.parametrize(
    "configfiles, counts",
    [
        (["config/config.yaml"], dict.fromkeys(stages_of(), 1)),
        (["config/mill.yaml"], dict.fromkeys(MILL_STAGES, 1)),
        (["config/printer.yaml"], dict.fromkeys(stages_of("config/printer.yaml"), 1)),
        (["config/mill.yaml", "config/sweeps/mill-layers-targets.yaml"],
         {"calibrate": 1, "gamut": 2, "homogeneous": 4, "split": 4, "cad": 4, "package": 4, "evaluate": 4, "verify": 4,
          "compare": 0}),
        (["config/mill.yaml", "config/sweeps/machines-materials-targets.yaml"],  # variants of one machine and
         {"calibrate": 3, "gamut": 6, "homogeneous": 12, "split": 6, "cad": 12, "package": 12,  # material set
          "evaluate": 12, "verify": 12, "compare": 0}),  # share a gamut, of one material set a calibration
    ],
)
def test_the_shipped_configs_plan_their_stages(tmp_path, configfiles, counts):
    workdir = copy_workflow(tmp_path)
    for name in ("white", "translucent", "red", "resin", "support"):  # stand-ins until the samples exist
        measurement = workdir / "config" / "samples" / "measurements" / f"{name}.exr"
        if not measurement.exists():
            measurement.parent.mkdir(parents=True, exist_ok=True)
            measurement.write_bytes(name.encode())
    jobs = planned(snakemake(workdir, *configfiles))
    assert {rule: len(keys) for rule, keys in jobs.items() if rule != "all"} == counts


def test_the_calibrate_key_follows_the_measurement_and_sidecar_content_not_timestamps(tmp_path):
    workdir = copy_workflow(tmp_path)
    measurement = workdir / "white.exr"
    spot = io.read_spot_measurement(REPO / "config/samples/measurements/white.exr")
    io.write_spot_measurement(measurement, spot.image, spot.pitch_mm, spot.power, spot.eta, "white")
    tiny = yaml.safe_load((workdir / TINY).read_text())
    tiny["materials"][0] = {"name": "white", "measurement": "white.exr"}
    measured = overrides(workdir, "measured", {"materials": tiny["materials"]})

    def calibrate_key():
        (key,) = planned(snakemake(workdir, TINY, measured))["calibrate"]
        return key

    first = calibrate_key()
    os.utime(measurement, ns=(0, 0))
    assert calibrate_key() == first
    io.write_spot_measurement(measurement, spot.image, spot.pitch_mm, 1.01 * spot.power, spot.eta, "white")
    second = calibrate_key()
    assert second != first
    (workdir / "white.exr.yaml").write_text("pitch_mm: 0.05\n")  # a sidecar overrides header values
    assert calibrate_key() not in {first, second}


INVALID = [
    ("wrong type", {"hardware": {"n_layers": "three"}},
     ["hardware.n_layers must be of type integer, got 'three' (set in overrides/invalid.yaml)"]),
    ("unknown key", {"hardware": {"n_layer": 3}},
     ["hardware: unknown key 'n_layer'; expected one of name, kind, n_layers", "(set in overrides/invalid.yaml)"]),
    ("negative thickness", {"hardware": {"min_layer_mm": -1}},
     ["hardware.min_layer_mm must be positive, got -1 (set in overrides/invalid.yaml)"]),
    ("zero volume", {"hardware": {"volume_mm": [4, 4, 0]}},
     ["hardware.volume_mm[2] must be positive, got 0 (set in overrides/invalid.yaml)"]),
    ("thickness not a whole number of voxels", {"hardware": {"volume_mm": [4, 4, 4.25]}},
     ["hardware.volume_mm[2] = 4.25 mm is not a whole number of z steps hardware.voxel_mm[2] = 0.5 mm"]),
    ("layers thicker than the volume", {"hardware": {"n_layers": 9}},
     ["hardware.n_layers * hardware.min_layer_mm = 9 * 0.5 mm exceeds the volume thickness hardware.volume_mm[2] = 4.0 mm"]),
    ("one material, two layers",
     {"materials": [{"name": "white", "sigma_a": [0.01, 0.01, 0.02], "sigma_s_prime": [2, 2, 2]}]},
     ["hardware.n_layers = 2 cannot be filled with the single material 'white'"]),
    ("material without values",
     {"materials": [{"name": "white"}, {"name": "red", "sigma_a": [0, 0, 0], "sigma_s_prime": [1, 1, 1]}]},
     ["materials[0] ('white'): give a measurement, or both sigma_a and sigma_s_prime"]),
    ("missing measurement",
     {"materials": [{"name": "white", "measurement": "nowhere/white.exr"},
                    {"name": "red", "sigma_a": [0, 0, 0], "sigma_s_prime": [1, 1, 1]}]},
     ["materials[0].measurement: file 'nowhere/white.exr' does not exist"]),
    ("unknown preset", {"target": {"preset": "marbel"}}, ["target.preset: 'marbel' is not in config/reference/jensen2001.csv"]),
    ("two targets", {"target": {"sigma_a": [0.1, 0.1, 0.1], "sigma_s_prime": [1, 1, 1], "eta": 1.5}},
     ["target: give exactly one of preset, sigma_a with sigma_s_prime, measurement, sample, atlas or profiles "
      "(found: preset, sigma_a/sigma_s_prime)"]),
    ("invalid sweep variant", {"sweep": {"bad": {"hardware": {"n_layers": 0}}}},
     ["the overrides of sweep.bad make an invalid config", "sweep.bad: hardware.n_layers must be >= 1, got 0"]),
    ("impossible sweep variant", {"sweep": {"deep": {"hardware": {"n_layers": 9}}}},
     ["Invalid config or input file for run 'tiny/deep'", "hardware.n_layers * hardware.min_layer_mm"]),
    ("NaN pixels in a measurement",
     {"materials": [{"name": "white", "measurement": "overrides/nan.exr"},
                    {"name": "red", "sigma_a": [0, 0, 0], "sigma_s_prime": [1, 1, 1]}]},
     ["materials[0].measurement: overrides/nan.exr: pixels: 3 pixels are NaN or infinite, the first at (x=1, y=2"]),
    ("truncated texture", {"fabrication": {"film": {"texture": "overrides/truncated.exr"}}},
     ["fabrication.film.texture: overrides/truncated.exr: the pixel data cannot be read: the file is truncated"]),
]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return copy_workflow(tmp_path_factory.mktemp("pristine"))


@pytest.mark.parametrize("settings, messages", [case[1:] for case in INVALID], ids=[case[0] for case in INVALID])
def test_an_invalid_config_stops_before_any_job_naming_the_key(pristine, settings, messages):
    (pristine / "overrides").mkdir(exist_ok=True)
    spot = np.stack([np.outer(*2 * [np.hanning(34)[1:-1]])] * 3, axis=-1)
    spot[2, 1:4, 0] = np.nan
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **MEASUREMENT_ATTRIBUTES}
    channels = {name: np.ascontiguousarray(spot[..., c], dtype=np.float32) for c, name in enumerate("RGB")}
    OpenEXR.File(header, channels).write(str(pristine / "overrides" / "nan.exr"))  # unchecked, unlike io.write_exr
    io.write_exr(pristine / "overrides" / "full.exr", np.random.default_rng(0).random((64, 64, 3)), {})
    data = (pristine / "overrides" / "full.exr").read_bytes()
    (pristine / "overrides" / "truncated.exr").write_bytes(data[: len(data) // 2])
    with pytest.raises(SnakemakeFailed) as failure:
        snakemake(pristine, TINY, overrides(pristine, "invalid", settings))
    output = str(failure.value)
    for message in messages:
        assert message in output
    assert not planned(output) and "Job stats" not in output
    assert not (pristine / "results").exists() and not (pristine / "logs").exists()
