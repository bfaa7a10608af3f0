"""Where a result came from: the workflow's commit, the machine, and the settings of every stage that made it.

:func:`record` is what the job archive's manifest holds as ``provenance``:
the git commit of the workflow when the archive was made (and whether tracked
files differed from it), the machine and Python that made it, the package
versions, and for each stage that led to it its key, its config sections and
the sha256 of the user files it read (the stage table's records,
``workflow/stages.py``). It is written where the archive is written and read
by no stage, so a new commit reruns nothing.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

#: The packages whose versions a result records.
PACKAGES = ("sssfab", "numpy", "scipy", "scikit-learn", "nlopt", "OpenEXR", "pyopencl", "cadquery", "cadquery-ocp",
            "trimesh", "manifold3d", "snakemake")


def installed_versions(packages=PACKAGES) -> dict[str, str]:
    """Package name -> installed version; ValueError if one is missing."""
    versions = {}
    for name in packages:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError as error:
            raise ValueError(f"versions: package {name!r} is not installed") from error
    return versions


def git_state(root) -> dict:
    """{"commit": the HEAD commit of the repository holding ``root``, "modified": whether tracked files differ
    from it}; both None outside a git work tree or without git."""
    def git(*args) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True,
                              timeout=30).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        modified = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}
    return {"commit": commit, "modified": modified}


def machine() -> dict:
    """The machine and the Python that run this process."""
    return {"host": platform.node(), "system": platform.system(), "release": platform.release(),
            "processor": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()}


def record(root, stages: dict) -> dict:
    """The provenance of a result made by ``stages`` (stage -> {"key", "params", "files"}) with the workflow at
    ``root``."""
    return {**git_state(Path(root)), "machine": machine(), "versions": installed_versions(), "stages": stages}
