"""The cuts a toolpath is made of, and how a cut enters the stock from beside it.

Tool positions are tool-tip points (x, y, Z) in mm in the piece's machine frame
(:mod:`sssfab.fab.toolpath`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tools import Tool

#: Rapid approach ends this far (mm) above the material known under the tool, then the plunge feed takes over;
#: a lead-in starts this far (mm) beyond the tool's radius outside the footprint.
CLEARANCE_MM = 1.0
#: Points dropped from a cut may lie at most this far (mm) from the straight move that replaces them.
COLLINEAR_MM = 1e-6


@dataclass(frozen=True)
class Cut:
    """One continuous cut at feed through tip points [n, 3] (mm).

    ``material_top_mm``: an upper bound of the material near the first point,
    where the rapid approach from the safe height ends (``CLEARANCE_MM``
    above it) and the plunge feed takes the tool down to the first point,
    beside the stock or where no material is left (:mod:`sssfab.fab.toolpath`).
    """

    points: np.ndarray
    material_top_mm: float


@dataclass(frozen=True)
class Operation:
    """The cuts of one tool: ``name`` is "roughing", "rest", "finishing" or "facing"."""

    name: str
    tool: Tool
    cuts: list[Cut]


def mask_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a 1D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def lead_in(points: np.ndarray, direction, radius_mm: float) -> np.ndarray:
    """The cut ``points`` [n, 3] (mm) preceded by a start ``radius_mm`` + CLEARANCE_MM outside the footprint.

    The first point must lie on the footprint's edge or beyond it, and
    ``direction`` (a unit vector along x or y) point into the footprint
    across that edge. The start
    lies back along ``direction`` at the first point's height: the tool goes
    down clear of the stock, then feeds in sideways. Moving out along the
    edge's normal, a tool sees a part of what it sees on the edge, so the
    drop-cutter there is no higher and the lead-in does not enter the piece.
    """
    start = points[0] - (radius_mm + CLEARANCE_MM) * np.array([direction[0], direction[1], 0.0])
    return np.vstack([start, points])


def drop_collinear(points: np.ndarray) -> np.ndarray:
    """The points of a cut without those inside straight runs.

    A run of points each in line with its neighbours is replaced by the move
    from the point before it to the point after it, if every dropped point lies
    within ``COLLINEAR_MM`` (vertically) of that move.
    """
    if len(points) < 3:
        return points
    d1, d2 = points[1:-1] - points[:-2], points[2:] - points[1:-1]
    n1, n2 = np.linalg.norm(d1, axis=1), np.linalg.norm(d2, axis=1)
    straight = (np.linalg.norm(np.cross(d1, d2), axis=1) <= 1e-9 * n1 * n2) & ((d1 * d2).sum(axis=1) > 0)
    keep = np.ones(len(points), bool)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1))])
    for start, stop in mask_runs(straight):
        a, b = start, stop + 1  # the run is points[start + 1 : stop + 1], between points a and b
        inner = np.arange(a + 1, b)
        if s[b] <= s[a]:
            continue
        chord = points[a, 2] + (points[b, 2] - points[a, 2]) * (s[inner] - s[a]) / (s[b] - s[a])
        if np.abs(points[inner, 2] - chord).max() <= COLLINEAR_MM:
            keep[inner] = False
    return points[keep]
