"""The OpenCL drivers of pmcxcl, the Monte Carlo reference (:mod:`sssfab.montecarlo`).

pmcxcl's wheel bundles its own OpenCL ICD loader, which finds a
device only through vendor files. On first use this module (1) preloads the
system ``libstdc++.so.6`` with RTLD_GLOBAL (without it PoCL's kernel compiler
fails with "'stdint.h' file not found"), and (2) unless ``OCL_ICD_VENDORS`` is
already set, writes a vendor folder under the user cache (``$XDG_CACHE_HOME``
or ``~/.cache``, else the temporary folder) holding a ``.icd`` file that names
the PoCL CPU driver shipped in the pyopencl wheel (``pyopencl/.libs``), plus
copies of any system vendor files in /etc/OpenCL/vendors (so a real GPU stays
visible and comes first), and points ``OCL_ICD_VENDORS`` at it, all before
pmcxcl is imported. MCX's console output is captured; set
``SSSFAB_MCX_VERBOSE=1`` to let it through.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import glob
import importlib.util
import io
import os
import sys
import tempfile
import threading
from pathlib import Path

from .io import atomic_path

_lock = threading.Lock()
_pmcxcl = None


def _cache_folder() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    for root in (Path(base) / "sssfab", Path(tempfile.gettempdir()) / f"sssfab-{os.getuid()}"):
        try:
            root.mkdir(parents=True, exist_ok=True)
            probe = root / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
            return root
        except OSError:
            continue
    raise RuntimeError("sssfab.opencl_runtime: no writable cache folder for the OpenCL vendor file "
                       "(tried $XDG_CACHE_HOME/sssfab, ~/.cache/sssfab and the temporary folder)")


def _pocl_library() -> str:
    """Absolute path of the PoCL driver shipped in the pyopencl wheel."""
    spec = importlib.util.find_spec("pyopencl")
    folders = list(spec.submodule_search_locations or []) if spec is not None else []
    for folder in folders:
        found = sorted(glob.glob(os.path.join(folder, ".libs", "libpocl*.so*")))
        if found:
            return os.path.realpath(found[0])
    raise RuntimeError("sssfab.opencl_runtime: no PoCL OpenCL driver found (expected pyopencl/.libs/libpocl*.so "
                       "from the pyopencl and pocl-binary-distribution wheels); install them, or set "
                       "OCL_ICD_VENDORS to a folder of OpenCL vendor (.icd) files")


def _write_if_changed(path: Path, text: str) -> None:
    if path.is_file() and path.read_text() == text:
        return
    with atomic_path(path) as temporary:
        temporary.write_text(text)


def _opencl_vendor_folder() -> Path:
    """A folder of OpenCL vendor files: the system's ones first, then PoCL from the pyopencl wheel."""
    folder = _cache_folder() / "opencl-vendors"
    folder.mkdir(exist_ok=True)
    wanted = {"zz-sssfab-pocl.icd": _pocl_library() + "\n"}
    for system_file in sorted(glob.glob("/etc/OpenCL/vendors/*.icd")):
        with contextlib.suppress(OSError):
            wanted["sys-" + os.path.basename(system_file)] = Path(system_file).read_text()
    for stale in folder.glob("*.icd"):
        if stale.name not in wanted:
            with contextlib.suppress(OSError):
                stale.unlink()
    for name, text in wanted.items():
        _write_if_changed(folder / name, text)
    return folder


class _Captured:
    text = ""


@contextlib.contextmanager
def captured_output():
    """Capture what is printed to stdout/stderr, from Python and from C, inside the block."""
    captured = _Captured()
    if os.environ.get("SSSFAB_MCX_VERBOSE"):
        yield captured
        return
    libc = ctypes.CDLL(None)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:
        yield captured
        return
    python_text = io.StringIO()
    with tempfile.TemporaryFile() as sink:
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            with contextlib.redirect_stdout(python_text), contextlib.redirect_stderr(python_text):
                yield captured
        finally:
            libc.fflush(None)
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            captured.text = python_text.getvalue() + sink.read().decode(errors="replace")


def load_pmcxcl():
    """pmcxcl, imported after the set-up of the module docstring; RuntimeError if it finds no device."""
    global _pmcxcl
    with _lock:
        if _pmcxcl is not None:
            return _pmcxcl
        ctypes.CDLL(ctypes.util.find_library("stdc++") or "libstdc++.so.6", mode=ctypes.RTLD_GLOBAL)
        if not os.environ.get("OCL_ICD_VENDORS"):
            os.environ["OCL_ICD_VENDORS"] = str(_opencl_vendor_folder())
        with captured_output() as log:
            import pmcxcl

            try:
                devices = pmcxcl.gpuinfo()
            except RuntimeError as error:
                devices, failure = [], error
            else:
                failure = None
        if not devices:
            raise RuntimeError(
                f"sssfab.opencl_runtime: pmcxcl finds no OpenCL device ({failure}); OCL_ICD_VENDORS="
                f"{os.environ.get('OCL_ICD_VENDORS')!r}. Output:\n{log.text[-2000:]}")
        _pmcxcl = pmcxcl
        return pmcxcl
