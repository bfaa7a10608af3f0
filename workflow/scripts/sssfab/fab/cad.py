"""The ``cad`` stage: the files a machine runs, each checked before it is kept.

For the mill, per piece: the exact B-rep solid as STEP (:mod:`.solids`,
checked by BRepCheck, volume and probed heights), an STL, and the G-code
program (:mod:`.gcode`) verified by material removal (:mod:`.machining`: no
overcut, rapids cut nothing, passes within the stepdown); then one assembly
STEP of the stack coloured by material. Pieces are independent, so they are
made by ``workers`` processes; their solids come back to build the assembly.
For the printer: :func:`sssfab.fab.printer.write_printer_job`.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ..volume import LayeredVolume
from . import gcode, machining, printer, solids
from .colours import material_colours
from .heightfield import Piece
from .tools import tool_table

log = logging.getLogger(__name__)

ASSEMBLY = "assembly.step"


def piece_files(name: str) -> dict[str, str]:
    """File names of one piece's STEP, STL and program."""
    return {"step": f"{name}.step", "stl": f"{name}.stl", "gcode": f"{name}.ngc"}


def cutting_data(mill: dict, material: str) -> dict:
    """Spindle speed and feeds of ``material`` (``fabrication.mill.cutting``)."""
    return mill["cutting"]["materials"].get(material, mill["cutting"]["default"])


def _make_piece(piece: Piece, mill: dict, out_dir: Path):
    """Solid, STEP, STL, program and its verification of one piece; returns (solid, report)."""
    started = time.monotonic()
    files = piece_files(piece.name)
    solid = solids.piece_solid(piece)
    check = solids.check_solid(solid, piece)
    solids.require_valid(check, piece.name)
    solids.write_step(out_dir / files["step"], solid, piece.name)
    solids.write_stl(out_dir / files["stl"], piece)
    tools = tool_table(mill["tools"])
    params = dict(mill, cutting=cutting_data(mill, piece.material))
    stock = machining.Stock.for_piece(piece, mill["stock_allowance_mm"])
    stats = gcode.write_program(out_dir / files["gcode"], piece, stock, tools, params)
    moves = gcode.parse_program((out_dir / files["gcode"]).read_text())
    verification = machining.verify(piece, moves, tools, stock, params, mill["verify_pitch_mm"])
    if not verification["ok"]:
        problems = "; ".join(verification["problems"][:5])
        raise ValueError(f"piece {piece.name}: its program {files['gcode']} fails verification: {problems}")
    used = sorted({operation["tool"] for operation in stats["operations"]})
    report = {
        "name": piece.name,
        "files": files,
        "stock_mm": [*stock.size_mm, stock.top_mm],
        "tools": used,
        "solid": check,
        "program": stats,
        "verification": verification,
        "seconds": time.monotonic() - started,
    }
    log.info("piece %s: solid, STEP, STL and program (%d lines, %.0f min at the feeds) verified in %.1f s",
             piece.name, stats["lines"], stats["minutes"], report["seconds"])
    return solid, report


def mill_job(pieces: list[Piece], material_names, mill: dict, out_dir, workers: int = 1) -> dict:
    """Write every piece's files and the assembly STEP into ``out_dir``; return the stage report.

    ``material_names``: the volume's materials (they fix the colours, as in
    every file of the job); ``mill``: the ``fabrication.mill`` config section.
    Raises ValueError naming the piece when a solid or a program fails its check.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    made = {}
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = {piece.name: pool.submit(_make_piece, piece, mill, out_dir) for piece in pieces}
        for name, future in futures.items():
            made[name] = future.result()
    solids.write_assembly_step(out_dir / ASSEMBLY, pieces, material_colours(material_names),
                               solids={name: solid for name, (solid, _) in made.items()})
    log.info("assembly STEP of %d pieces written", len(pieces))
    return {"kind": "mill", "assembly": ASSEMBLY, "pieces": [made[piece.name][1] for piece in pieces]}


def printer_job(volume: LayeredVolume, section: dict, out_dir) -> dict:
    """Write the printer's 3MF, meshes and slices into ``out_dir``; return the stage report.

    ``section``: the ``fabrication.printer`` config section; its ``resin``
    (null: the volume's first material) is the material the printer builds with.
    """
    resin = section["resin"] if section.get("resin") is not None else volume.material_names[0]
    report = printer.write_printer_job(volume, resin, printer.PrinterParams.from_config(section), out_dir)
    return {"kind": "printer", "resin": resin, "job": report}
