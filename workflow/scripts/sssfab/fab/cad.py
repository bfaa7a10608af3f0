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
from concurrent.futures import ProcessPoolExecutor, as_completed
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


def _make_solid(piece: Piece, out_dir: Path):
    """The piece's solid, checked, written as STEP, and its STL; returns (solid, check)."""
    files = piece_files(piece.name)
    solid = solids.piece_solid(piece)
    check = solids.check_solid(solid, piece)
    solids.require_valid(check, piece.name)
    solids.write_step(out_dir / files["step"], solid, piece.name)
    solids.write_stl(out_dir / files["stl"], piece)
    return solid, check


def _program_setup(piece: Piece, mill: dict):
    tools = tool_table(mill["tools"])
    params = dict(mill, cutting=cutting_data(mill, piece.material))
    return tools, params, machining.Stock.for_piece(piece, mill["stock_allowance_mm"])


def _make_program(piece: Piece, mill: dict, out_dir: Path) -> dict:
    """Write the piece's G-code program; returns its statistics."""
    tools, params, stock = _program_setup(piece, mill)
    return gcode.write_program(out_dir / piece_files(piece.name)["gcode"], piece, stock, tools, params)


def _verify_program(piece: Piece, mill: dict, out_dir: Path) -> dict:
    """Read the written program back and check it by material removal; ValueError naming the piece if it fails."""
    tools, params, stock = _program_setup(piece, mill)
    name = piece_files(piece.name)["gcode"]
    verification = machining.verify(piece, gcode.parse_program((out_dir / name).read_text()), tools, stock, params,
                                    mill["verify_pitch_mm"])
    if not verification["ok"]:
        raise ValueError(f"piece {piece.name}: its program {name} fails verification: "
                         + "; ".join(verification["problems"][:5]))
    return verification


def mill_job(pieces: list[Piece], material_names, mill: dict, out_dir, workers: int = 1) -> dict:
    """Write every piece's files and the assembly STEP into ``out_dir``; return the stage report.

    ``material_names``: the volume's materials (they fix the colours, as in
    every file of the job); ``mill``: the ``fabrication.mill`` config section.
    Raises ValueError naming the piece when a solid or a program fails its check.
    The work is spread over ``workers`` processes: first the solids, then the
    assembly beside the programs, each program's check as soon as it is written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        made = {p.name: pool.submit(_make_solid, p, out_dir) for p in pieces}
        made = {name: future.result() for name, future in made.items()}
        log.info("%d solids made, checked and written in %.0f s", len(pieces), time.monotonic() - started)
        assembly = pool.submit(solids.write_assembly_step, out_dir / ASSEMBLY, pieces,
                               material_colours(material_names), {name: solid for name, (solid, _) in made.items()})
        programs = {pool.submit(_make_program, p, mill, out_dir): p for p in pieces}
        stats, checks = {}, {}
        for future in as_completed(programs):
            piece = programs[future]
            stats[piece.name] = future.result()
            checks[piece.name] = pool.submit(_verify_program, piece, mill, out_dir)
        verifications = {name: future.result() for name, future in checks.items()}
        assembly.result()
    log.info("assembly STEP and %d verified programs written in %.0f s", len(pieces), time.monotonic() - started)
    report = []
    for piece in pieces:
        program = stats[piece.name]
        stock = machining.Stock.for_piece(piece, mill["stock_allowance_mm"])
        report.append({
            "name": piece.name,
            "files": piece_files(piece.name),
            "stock_mm": [*stock.size_mm, stock.top_mm],
            "tools": sorted({operation["tool"] for operation in program["operations"]}),
            "solid": made[piece.name][1],
            "program": program,
            "verification": verifications[piece.name],
        })
    return {"kind": "mill", "assembly": ASSEMBLY, "pieces": report, "seconds": time.monotonic() - started}


def printer_job(volume: LayeredVolume, section: dict, out_dir) -> dict:
    """Write the printer's 3MF, meshes and slices into ``out_dir``; return the stage report.

    ``section``: the ``fabrication.printer`` config section; its ``resin``
    (null: the volume's first material) is the material the printer builds with.
    """
    resin = section["resin"] if section.get("resin") is not None else volume.material_names[0]
    report = printer.write_printer_job(volume, resin, printer.PrinterParams.from_config(section), out_dir)
    return {"kind": "printer", "resin": resin, "job": report}
