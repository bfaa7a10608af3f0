"""The ``cad`` stage: the files a machine runs, each checked before it is kept.

For the mill, per piece: the exact B-rep solid as STEP (:mod:`.solids`,
checked by BRepCheck, volume and probed heights), an STL, and the G-code
program (:mod:`.gcode`) verified by material removal (:mod:`.machining`: no
overcut, rapids cut nothing, passes within the stepdown); then one assembly
STEP of the stack coloured by material, and the tools the programs use as
LinuxCNC's tool table (``tools.tbl``) and a JSON tool library (``tools.json``). Pieces are independent, so they are
made by ``workers`` processes; their solids come back to build the assembly.
For the printer: :func:`sssfab.fab.printer.write_printer_job`.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from functools import singledispatch
from pathlib import Path

from ..io import atomic_path, write_json
from ..logs import Progress
from ..volume import LayeredVolume
from . import gcode, machining, printer, solids, tools
from .colours import material_colours
from .heightfield import Piece
from .mill import MillSettings
from .printer import PrinterParams

log = logging.getLogger(__name__)

ASSEMBLY = "assembly.step"
TOOL_TABLE, TOOL_LIBRARY = "tools.tbl", "tools.json"


#: The program file's extension of each post-processor (``fabrication.mill.post``).
PROGRAM_EXTENSIONS = {"linuxcnc": "ngc", "fanuc": "nc"}


def piece_files(name: str, post: str = "linuxcnc") -> dict[str, str]:
    """File names of one piece's STEP, STL and program."""
    return {"step": f"{name}.step", "stl": f"{name}.stl", "gcode": f"{name}.{PROGRAM_EXTENSIONS[post]}"}


def _make_piece(piece: Piece, mill: MillSettings, out_dir: Path, number: int):
    """Solid, STEP, STL, program (program number ``number``) and its verification of one piece; returns (solid,
    report)."""
    started = time.monotonic()
    files = piece_files(piece.name, mill.post)
    solid = solids.piece_solid(piece)
    check = solids.check_solid(solid, piece)
    solids.require_valid(check, piece.name)
    solids.write_step(out_dir / files["step"], solid, piece.name)
    solids.write_stl(out_dir / files["stl"], piece)
    stock = mill.split.stock(piece)
    stats = gcode.write_program(out_dir / files["gcode"], piece, stock, mill, number)
    moves = gcode.parse_program((out_dir / files["gcode"]).read_text())
    verification = machining.verify(piece, moves, stock, mill, mill.verify_pitch_mm)
    if not verification["ok"]:
        problems = "; ".join(verification["problems"][:5])
        raise ValueError(f"piece {piece.name}: its program {files['gcode']} fails verification: {problems}")
    used = sorted({operation["tool"] for operation in stats["operations"]})
    report = {
        "name": piece.name,
        "files": files,
        "stock_mm": [*stock.size_mm, stock.top_mm],
        "stock_tolerance_mm": stock.tolerance_mm,
        "tools": used,
        "cutting": [{"tool": number, **asdict(mill.cutting(mill.tools[number], piece.material))} for number in used],
        "solid": check,
        "program": stats,
        "verification": verification,
        "seconds": time.monotonic() - started,
    }
    log.info("piece %s: solid, STEP, STL and program (%d lines, %.0f min at the feeds) verified in %.1f s",
             piece.name, stats["lines"], stats["minutes"], report["seconds"])
    return solid, report


@singledispatch
def make_job_files(machine, volume: LayeredVolume, pieces: list[Piece], out_dir, workers: int = 1) -> dict:
    """The ``cad`` stage: write the files ``machine`` runs into ``out_dir``; return the stage report.

    ``machine``: :class:`MillSettings` (``pieces`` from the split) or
    :class:`PrinterParams` (the printer makes ``volume`` whole).
    """
    raise TypeError(f"no machine of type {type(machine).__name__}")


@make_job_files.register
def mill_job(machine: MillSettings, volume: LayeredVolume, pieces: list[Piece], out_dir, workers: int = 1) -> dict:
    """Write every piece's files and the assembly STEP into ``out_dir``; return the stage report.

    The volume's materials fix the colours, as in every file of the job.
    Raises ValueError naming the piece when a solid or a program fails its check.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    made = {}
    progress = Progress("cad", len(pieces), "pieces (solid, STEP, STL, verified program)")
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = {pool.submit(_make_piece, piece, machine, out_dir, 1000 + number): piece.name
                   for number, piece in enumerate(pieces, start=1)}
        for future in as_completed(futures):
            made[futures[future]] = future.result()
            progress.advance()
    solids.write_assembly_step(out_dir / ASSEMBLY, pieces, material_colours(volume.material_names),
                               solids={name: solid for name, (solid, _) in made.items()})
    log.info("assembly STEP of %d pieces written", len(pieces))
    used = [machine.tools[number] for number in sorted({n for _, report in made.values() for n in report["tools"]})]
    with atomic_path(out_dir / TOOL_TABLE) as temporary:
        temporary.write_text(tools.linuxcnc_tool_table(used))
    write_json(out_dir / TOOL_LIBRARY, tools.tool_library(used))
    return {"kind": "mill", "assembly": ASSEMBLY, "tool_table": TOOL_TABLE, "tool_library": TOOL_LIBRARY,
            "pieces": [made[piece.name][1] for piece in pieces]}


@make_job_files.register
def printer_job(machine: PrinterParams, volume: LayeredVolume, pieces: list[Piece], out_dir, workers: int = 1) -> dict:
    """Write the printer's 3MF, meshes and slices into ``out_dir``; return the stage report.

    The printer builds with ``machine.resin`` (null: the volume's first material).
    """
    resin = machine.resin if machine.resin is not None else volume.material_names[0]
    report = printer.write_printer_job(volume, resin, machine, out_dir)
    return {"kind": "printer", "resin": resin, "job": report}
