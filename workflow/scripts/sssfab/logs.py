"""The log of a stage: its stderr and the library's log messages go to one file.

A stage script calls :func:`to_file` with its log path first; the library
logs through :mod:`logging` (module loggers named ``sssfab.<module>``).
"""

from __future__ import annotations

import logging
import sys

FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def to_file(path) -> None:
    """Send stderr (line-buffered) and INFO-level logging to ``path``."""
    sys.stderr = open(path, "w", buffering=1)
    logging.basicConfig(stream=sys.stderr, level=logging.INFO, format=FORMAT, force=True)
