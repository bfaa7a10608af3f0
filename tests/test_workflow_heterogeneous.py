"""The heterogeneous path through the real workflow: the tiny marble on a tiny mill from the sample to the job
archive, what it writes, and what a change of its settings reruns."""

import json
import zipfile

import numpy as np
import pytest
from sssfab import io
from sssfab.volume import LayeredVolume
from test_workflow_dag import copy_workflow, keys_of, overrides, planned, snakemake

TINY_HETEROGENEOUS = "tests/configs/tiny_heterogeneous.yaml"
MAPPING = ("sample", "factorize", "initialize", "optimize", "texture")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    workdir = copy_workflow(tmp_path_factory.mktemp("heterogeneous"))
    snakemake(workdir, TINY_HETEROGENEOUS, dry_run=False)
    return workdir


def result(workdir, stage, name):
    return workdir / "results" / stage / keys_of(workdir, "tiny-heterogeneous")[stage] / name


def test_the_marble_goes_from_the_sample_to_a_job_archive_through_the_mapping(made):
    keys = keys_of(made, "tiny-heterogeneous")
    assert set(MAPPING) | {"calibrate", "gamut", "split", "cad", "film", "package"} == set(keys)
    assert "homogeneous" not in keys
    optimized = json.loads(result(made, "optimize", "metrics.json").read_text())
    assert optimized["relative_error_optimised"] <= optimized["relative_error_initial"]
    textured = json.loads(result(made, "texture", "metrics.json").read_text())
    assert textured["relative_error_with_film"] <= textured["relative_error_volume"] + 1e-12
    texture, _ = io.read_exr(result(made, "texture", "texture.exr"))
    assert texture.shape == (6, 6, 3) and texture.min() >= 0.2 - 1e-6 and texture.max() <= 1.0 + 1e-6
    volume = LayeredVolume.load(result(made, "texture", "volume.npz"))
    steps = volume.boundaries / 0.1
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-6)  # on the z grid
    assert np.all(np.abs(np.diff(volume.boundaries[..., 1], axis=0)) <= 0.3 + 1e-9)  # the step limit
    with zipfile.ZipFile(result(made, "package", "job.zip")) as archive:
        names = archive.namelist()
    assert "film.png" in names and "manifest.json" in names


def test_a_mapping_setting_reruns_the_optimisation_and_what_follows_only(made):
    change = overrides(made, "mapping", {"mapping": {"max_iterations": 2}})
    assert set(planned(snakemake(made, TINY_HETEROGENEOUS, change))) == {
        "optimize", "texture", "split", "cad", "film", "package", "all"}


def test_a_texture_setting_reruns_the_texture_and_what_follows_only(made):
    change = overrides(made, "texture", {"texture": {"t_min": 0.3}})
    assert set(planned(snakemake(made, TINY_HETEROGENEOUS, change))) == {
        "texture", "split", "cad", "film", "package", "all"}
