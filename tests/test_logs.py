"""What a stage tells the person at the terminal (sssfab.logs) and what a run says when it ends (sssfab.summary)."""

import json
import logging
import signal
import subprocess
import sys
import textwrap

import pytest
from sssfab import logs, summary


def run_stage(tmp_path, body: str, env=None, wait=True):
    """Run ``body`` as a stage script that logs to tmp_path/stage.log; return the process, or, if ``wait``, its exit
    status and what it wrote to the terminal (stderr)."""
    script = textwrap.dedent(f"""
        import logging, sys, time
        from sssfab import io, logs
        logs.to_file({str(tmp_path / 'stage.log')!r})
        log = logging.getLogger("sssfab.test")
    """) + textwrap.dedent(body)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=env)
    if not wait:
        return process
    _, terminal = process.communicate(timeout=60)
    return process.returncode, terminal


def test_a_failed_stage_prints_its_one_line_message_and_the_log_keeps_the_traceback(tmp_path):
    status, terminal = run_stage(tmp_path, 'raise io.InputError("mydata/nan.exr: pixels: 5 pixels are NaN")')
    log = (tmp_path / "stage.log").read_text()
    assert status == 1
    assert terminal == f"stage failed: mydata/nan.exr: pixels: 5 pixels are NaN (traceback in {tmp_path / 'stage.log'})\n"
    assert "Traceback (most recent call last)" in log
    assert log.splitlines()[-1] == "stage failed: mydata/nan.exr: pixels: 5 pixels are NaN"
    assert summary.failure_messages([tmp_path / "stage.log"], since=0) == [
        f"{tmp_path / 'stage.log'}: stage failed: mydata/nan.exr: pixels: 5 pixels are NaN"]
    assert summary.failure_messages([tmp_path / "stage.log"], since=float("inf")) == []  # not written in this run


def test_a_programming_error_is_named_by_its_type(tmp_path):
    status, terminal = run_stage(tmp_path, "{}['missing']")
    assert status == 1 and terminal.startswith("stage failed: KeyError: 'missing' (traceback in")


def test_warnings_and_progress_reach_the_terminal_information_only_the_log(tmp_path):
    status, terminal = run_stage(tmp_path, """
        log.info("an information")
        log.warning("a warning")
        progress = logs.Progress("gamut", 2, "levels", interval_s=0.0)
        progress.advance()
        progress.advance()
    """)
    terminal = terminal.splitlines()
    assert status == 0
    assert terminal[0] == f"warning: a warning (log: {tmp_path / 'stage.log'})"
    assert terminal[1].startswith("gamut: 1/2 levels, 0 s, about 0 s left")
    assert terminal[2].startswith("gamut: 2/2 levels, 0 s") and "left" not in terminal[2]
    log = (tmp_path / "stage.log").read_text()
    assert "an information" in log and "a warning" in log and "gamut: 2/2 levels" in log


def test_progress_lines_are_spaced_and_estimate_the_time_left(caplog):
    times = iter([1.0, 2.0, 30.0, 40.0])
    progress = logs.Progress("cad", 4, "pieces", interval_s=5.0)
    progress.start = progress._last = 0.0
    logs.time.monotonic, real = (lambda: next(times)), logs.time.monotonic
    try:
        with caplog.at_level(logging.INFO):
            for _ in range(4):
                progress.advance()
    finally:
        logs.time.monotonic = real
    shown = [record.getMessage() for record in caplog.records if record.levelno > logging.INFO]
    # at 1 s and 2 s nothing (within 5 s of the start); at 30 s 3 of 4 done, 10 s left; the end always
    assert shown == ["cad: 3/4 pieces, 30 s, about 10 s left", "cad: 4/4 pieces, 40 s"]


def test_a_stage_ends_itself_when_the_workflow_process_is_killed(tmp_path):
    workflow = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    env = dict(__import__("os").environ, **{logs.WORKFLOW_PID_VARIABLE: str(workflow.pid)})
    stage = run_stage(tmp_path, "print('running', flush=True)\ntime.sleep(120)", env=env, wait=False)
    try:
        assert stage.stdout.readline() == "running\n"
        workflow.send_signal(signal.SIGKILL)
        workflow.wait(timeout=10)
        assert stage.wait(timeout=10) == 1
    finally:
        for process in (workflow, stage):
            process.kill()
            process.wait()
    assert f"the workflow's process {workflow.pid} has ended" in (tmp_path / "stage.log").read_text()


def test_the_summary_names_the_archive_the_result_and_the_warnings(tmp_path):
    def metrics(name, values):
        (tmp_path / name).write_text(json.dumps(values))
        return {"metrics": str(tmp_path / name)}

    outputs = {
        "package": {"archive": "results/package/abc/job.zip"},
        "initialize": metrics("initialize.json", {"sequence": ["red", "white"], "warnings": ["3% of the pixels ..."]}),
        "optimize": metrics("optimize.json", {"relative_error_initial": 0.214, "relative_error_quantised": 0.2096}),
        "texture": metrics("texture.json", {"relative_error_with_film": 0.2092}),
    }
    assert summary.run_summary("mill", outputs) == [
        "run 'mill':",
        "  job archive: results/runs/mill/package/job.zip (setup sheet: results/runs/mill/package/setup.html)",
        "  material sequence (top first): red / white",
        "  error (Eq. 5): initial 0.214, optimised on the z grid 0.2096",
        "  error (Eq. 5) with the film's texture: 0.2092",
        "  warning: 3% of the pixels ...",
    ]
    homogeneous = {"homogeneous": metrics("homogeneous.json", {
        "layout": [{"material": "red", "thickness_mm": 1.0}, {"material": "white", "thickness_mm": 129.0}],
        "relative_error": 0.0685, "warnings": []})}
    assert summary.run_summary("h", homogeneous)[1] == "  layout (top first): red 1 mm / white 129 mm; error (Eq. 5) 0.0685"


@pytest.mark.parametrize("seconds, text", [(5.4, "5 s"), (119.0, "119 s"), (600.0, "10.0 min")])
def test_durations_read_naturally(seconds, text):
    assert logs._duration(seconds) == text
