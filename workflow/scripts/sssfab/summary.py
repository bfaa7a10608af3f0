"""What the terminal says when a run ends: where its job archive is, what was made and how close, the warnings;
and, when a run fails, each failed stage's one-line message.

Both read only the stages' files (metrics JSON, logs), so the workflow's hooks
call them after the jobs have run.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .logs import FAILED

#: Each stage's metrics file that holds a ``warnings`` list.
WARNING_OUTPUTS = {"homogeneous": "metrics", "initialize": "metrics"}


def _read(path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def run_summary(name: str, outputs: dict[str, dict[str, str]], runs_dir: str = "results/runs") -> list[str]:
    """The lines that end a run: ``outputs`` maps each of its stages to {output name: path}."""
    lines = [f"run '{name}':"]
    if "package" in outputs:
        lines.append(f"  job archive: {os.path.join(runs_dir, name, 'package', 'job.zip')} "
                     f"(setup sheet: {os.path.join(runs_dir, name, 'package', 'setup.html')})")
    if "homogeneous" in outputs:
        metrics = _read(outputs["homogeneous"]["metrics"])
        layout = " / ".join(f"{layer['material']} {layer['thickness_mm']:g} mm" for layer in metrics.get("layout", []))
        lines.append(f"  layout (top first): {layout}; error (Eq. 5) {metrics.get('relative_error', float('nan')):.4g}")
    if "initialize" in outputs:
        sequence = _read(outputs["initialize"]["metrics"]).get("sequence")
        if sequence:
            lines.append(f"  material sequence (top first): {' / '.join(sequence)}")
    if "optimize" in outputs:
        metrics = _read(outputs["optimize"]["metrics"])
        lines.append(f"  error (Eq. 5): initial {metrics.get('relative_error_initial', float('nan')):.4g}, "
                     f"optimised on the z grid {metrics.get('relative_error_quantised', float('nan')):.4g}")
    if "texture" in outputs:
        metrics = _read(outputs["texture"]["metrics"])
        lines.append(f"  error (Eq. 5) with the film's texture: {metrics.get('relative_error_with_film', float('nan')):.4g}")
    warnings = [warning for stage, output in WARNING_OUTPUTS.items() if stage in outputs
                for warning in _read(outputs[stage][output]).get("warnings", [])]
    lines.extend(f"  warning: {warning}" for warning in warnings)
    return lines


def failure_messages(logs, since: float) -> list[str]:
    """'<log>: <message>' of each of the stage ``logs`` written since ``since`` (a time.time()) whose stage failed
    (its last line is the :data:`sssfab.logs.FAILED` line)."""
    messages = []
    for path in sorted(set(map(str, logs))):
        try:
            if os.path.getmtime(path) < since:
                continue
            lines = Path(path).read_text(errors="replace").splitlines()
        except OSError:
            continue
        failed = [line for line in lines[-3:] if line.startswith(FAILED)]
        if failed:
            messages.append(f"{path}: {failed[-1]}")
    return messages
