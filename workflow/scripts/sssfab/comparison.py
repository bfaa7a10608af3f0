"""The variants of a sweep side by side: one table (CSV and Markdown; the plot is
:func:`sssfab.render.plot_comparison`).

Per variant, from its stages' files: the machine and materials (the job's
manifest), the target, Eq. 5 of the volume as made and E_r of the line-light
scan (the evaluate stage), the share of the target out of gamut, the run time
of the stages up to the evaluation (their benchmarks), and what the job costs
where it is known: the machining time of the mill's programs (min, at the
programmed feeds) and the volume of each material (mm^3).
"""

from __future__ import annotations

import csv
import io as text_io

from .io import atomic_path, read_json

#: Column -> its heading in the readable table.
COLUMNS = {
    "variant": "variant", "machine": "machine", "materials": "materials", "target": "target",
    "relative_error_as_made": "Eq. 5 as made", "line_scan_E_r": "E_r (line scan)",
    "out_of_gamut_share": "out of gamut", "run_time_s": "run time (s)", "machining_min": "machining (min)",
    "material_mm3": "material (mm^3)",
}


def variant_row(name: str, files: dict[str, str]) -> dict:
    """One variant's row from ``files`` (stage -> path: evaluate's metrics, cad's report, package's manifest)."""
    metrics = read_json(files["evaluate"])
    manifest = read_json(files["package"])
    cad = read_json(files["cad"])
    if manifest["kind"] == "mill":
        volumes: dict[str, float] = {}
        for piece in manifest["pieces"]:
            volumes[piece["material"]] = volumes.get(piece["material"], 0.0) + piece["volume_mm3"]
        machining = sum(piece["program"]["minutes"] for piece in cad["pieces"])
    else:
        volumes = {name: entry["volume_mm3"] for name, entry in cad["job"]["materials"].items()}
        machining = None
    return {
        "variant": name,
        "machine": f"{manifest['machine']['name']} ({manifest['kind']})",
        "materials": " / ".join(material["name"] for material in manifest["materials"]),
        "target": manifest.get("target", {}).get("name"),
        "relative_error_as_made": metrics["relative_error"]["as_made"],
        "line_scan_E_r": metrics["line_scan"]["E_r"],
        "out_of_gamut_share": metrics["out_of_gamut"]["share"],
        "run_time_s": sum(value for value in metrics["run_time_s"].values() if value is not None),
        "machining_min": machining,
        "material_mm3": "; ".join(f"{name} {volume:.0f}" for name, volume in sorted(volumes.items())),
    }


def comparison_rows(variants: dict[str, dict[str, str]]) -> list[dict]:
    """The rows of every variant (variant name -> its files, :func:`variant_row`), in name order."""
    return [variant_row(name, variants[name]) for name in sorted(variants)]


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_csv(path, rows: list[dict]) -> None:
    buffer = text_io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(COLUMNS), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: "" if value is None else value for key, value in row.items()})
    with atomic_path(path) as temporary:
        temporary.write_text(buffer.getvalue())


def markdown(rows: list[dict]) -> str:
    """The table in Markdown (values to 4 significant digits)."""
    lines = ["| " + " | ".join(COLUMNS.values()) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_cell(row[key]) for key in COLUMNS) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_markdown(path, rows: list[dict]) -> None:
    with atomic_path(path) as temporary:
        temporary.write_text(markdown(rows))

