"""Make the sample ink calibration of the colour film: config/samples/film/ink_calibration.csv.

Run from the repository root (a second)::

    .venv/bin/python config/samples/film/make_ink_calibration.py

Options: ``--seed S`` (default 2010), ``--output PATH``.

It stands in for the paper's calibration (Sec. 5): a pattern of patches printed on the film,
photographed under uniform back light with a calibrated camera. The patches are every
combination of cyan, magenta and yellow coverages 0, 0.25, 0.5, 0.75 and 1 (125 patches).
Their transmission follows the Beer-Lambert model of :mod:`sssfab.fab.film` with the
illustrative (not measured) natural-log densities below, times a measurement noise: each
transmission is multiplied by exp(N(0, NOISE)) and capped at 1.

Densities per unit coverage (R, G, B): cyan 1.60, 0.35, 0.10; magenta 0.15, 1.40, 0.35;
yellow 0.03, 0.12, 1.30. Bare film (base): 0.04, 0.04, 0.05 (transmission about 0.96).
"""

import argparse
import itertools
from pathlib import Path

import numpy as np
from sssfab import io

DENSITY = np.array([[1.60, 0.35, 0.10], [0.15, 1.40, 0.35], [0.03, 0.12, 1.30]])
BASE = np.array([0.04, 0.04, 0.05])
COVERAGES = (0.0, 0.25, 0.5, 0.75, 1.0)
NOISE = 0.01


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=2010)
    parser.add_argument("--output", type=Path, default=Path(__file__).with_name("ink_calibration.csv"))
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    coverage = np.array(list(itertools.product(COVERAGES, repeat=3)))
    transmission = np.exp(-(BASE + coverage @ DENSITY)) * np.exp(rng.normal(0.0, NOISE, coverage.shape))
    transmission = np.minimum(transmission, 1.0)
    lines = [f"# Sample ink calibration made by {Path(__file__).name} (seed {args.seed}); illustrative, "
             "not measured.", "c,m,y,R,G,B"]
    lines += [",".join(f"{v:g}" for v in c) + "," + ",".join(f"{v:.5f}" for v in t)
              for c, t in zip(coverage, transmission)]
    with io.atomic_path(args.output) as temporary:
        temporary.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
