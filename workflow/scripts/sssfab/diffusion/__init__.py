"""Diffusion in a voxelised layered volume (paper Sec. 4.2): the one entry the stages use is :class:`Engine`.

Modules: ``reference`` (the finite-volume operator with the Robin boundary of
Eq. 7 to 10, sources and detectors, responses and the adjoint gradient of Eq.
11 to 16, in float64 NumPy/SciPy), ``multigrid`` (its column-relaxing
multigrid), ``probing`` (many lights per solve, the window a tolerance
needs), ``direct`` (every light at once on small volumes), ``opencl`` (the
same on an OpenCL device), ``normalisation`` (the columns' source gains that
give laterally uniform totals of radiative transfer), ``engine`` (the
config's choice of them).
"""

from .engine import Engine

__all__ = ["Engine"]
