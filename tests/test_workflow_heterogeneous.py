"""The heterogeneous path through the real workflow: the tiny marble on a tiny mill from the sample to the job
archive, what it writes, and what a change of its settings reruns."""

import json
import zipfile

import numpy as np
import pytest
from headless_browser import browser, images_in_browser
from sssfab import io
from sssfab.volume import LayeredVolume
from test_workflow_dag import copy_workflow, keys_of, overrides, planned, snakemake, stage_table

pytestmark = pytest.mark.slow  # a whole heterogeneous run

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
    assert set(MAPPING) | {"calibrate", "gamut", "split", "cad", "film", "package", "evaluate", "verify"} == set(keys)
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
        "optimize", "texture", "split", "cad", "film", "package", "evaluate", "verify", "all"}


def test_a_texture_setting_reruns_the_texture_and_what_follows_only(made):
    change = overrides(made, "texture", {"texture": {"t_min": 0.3}})
    assert set(planned(snakemake(made, TINY_HETEROGENEOUS, change))) == {
        "texture", "split", "cad", "film", "package", "evaluate", "verify", "all"}


def test_the_evaluation_judges_the_volume_as_made_through_the_film(made):
    metrics = json.loads(result(made, "evaluate", "metrics.json").read_text())
    textured = json.loads(result(made, "texture", "metrics.json").read_text())
    errors = metrics["relative_error"]
    assert errors["textured"] == textured["relative_error_with_film"]
    assert errors["as_made"] == pytest.approx(errors["textured"], rel=0.2)  # the split moves boundaries a little
    assert 0.0 < metrics["line_scan"]["E_r"] < 1.0 and metrics["line_scan"]["columns"] == list(range(6))
    assert 0.0 <= metrics["out_of_gamut"]["share"] <= 1.0
    assert metrics["diffusion_evaluations"]["evaluate"] == {"objective": 1, "gradient": 0}
    assert set(metrics["run_time_s"]) == set(MAPPING) | {"calibrate", "gamut", "split"}
    assert all(seconds > 0 for seconds in metrics["run_time_s"].values())
    renders, header = io.read_exr(result(made, "evaluate", "renders.exr"))
    assert renders.shape == (6 * len(metrics["lights"]), 12, 3) and header["pitch_mm"] == 1.0
    for picture in ("renders.png", "errors.png", "profiles.png", "gamut.png"):
        assert result(made, "evaluate", picture).stat().st_size > 0


def test_monte_carlo_checks_the_volume_as_made_at_the_evaluation_points(made):
    report = json.loads(result(made, "verify", "verify.json").read_text())
    metrics = json.loads(result(made, "evaluate", "metrics.json").read_text())
    assert [point["point"] for point in report["points"]] == metrics["points"] and report["skipped_points"] == []
    for point in report["points"]:
        # Measured on 1000 photons a channel: 0.03 to 0.05 from the prediction (noise 0.03), the film applied
        # to both; the prediction's own distance from the target is that of the evaluation.
        assert point["to_prediction"] < 0.15 and point["noise"] < 0.06
        assert point["voxel_mm"] == 0.1 and point["cut_faces"] == []
    assert report["photons"] == 1000 and report["device"].startswith("pmcxcl")
    assert result(made, "verify", "verify.png").stat().st_size > 0


@pytest.mark.skipif(browser() is None, reason="no chromium (Debian's package, which .ci/run installs)")
def test_the_report_and_the_setup_sheet_show_every_picture_in_a_browser(made):
    snakemake(made, TINY_HETEROGENEOUS, "--report", "report.html", dry_run=False)
    table = stage_table()
    shown = sorted(output.file for stage in keys_of(made, "tiny-heterogeneous")
                   for output in table.STAGES[stage].outputs.values() if output.caption is not None)
    report = (made / "report.html").read_text()
    missing = [name for name in set(shown) if report.count(f"filename={name};base64,") < shown.count(name)]
    assert missing == []  # each stage's pictures, its metrics, the setup sheet
    images, console = images_in_browser(made / "report.html")
    loaded = sorted(name for name, width, height in images if width > 0 and height > 0 and name.endswith(".png"))
    assert loaded == [name for name in shown if name.endswith(".png")], "a picture does not load in the browser"
    assert not [line for line in console if "Uncaught" in line or "rror" in line]
    sheet, console = images_in_browser(result(made, "package", "setup.html"))
    assert sheet and all(width > 0 and height > 0 for _, width, height in sheet)
    assert not [line for line in console if "Uncaught" in line or "rror" in line]
