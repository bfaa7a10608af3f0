"""The job archive (zip): the manifest, the setup sheet, the job's files and their checksums.

An archive holds ``manifest.json`` (:mod:`sssfab.fab.manifest`),
``setup.html`` (:mod:`sssfab.fab.sheet`), the job's files under the relative
names the manifest gives, and ``SHA256SUMS`` (``sha256sum -c`` format) over
every other member. Members are written in a fixed order with fixed
permissions and the fixed date of :func:`source_date`, so the same job gives
the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import zipfile
from datetime import UTC, datetime
from pathlib import Path

from ..io import InputError, atomic_path
from .manifest import manifest_files, validate_manifest

MANIFEST = "manifest.json"
SETUP_SHEET = "setup.html"
CHECKSUMS = "SHA256SUMS"
RESERVED = (MANIFEST, SETUP_SHEET, CHECKSUMS)
#: The earliest date a zip member can carry: the date of the job's files unless SOURCE_DATE_EPOCH says otherwise.
EPOCH = datetime(1980, 1, 1, tzinfo=UTC)


def source_date() -> datetime:
    """The date (UTC) written into the job's files (zip members, STEP headers) in place of the time of writing.

    SOURCE_DATE_EPOCH (seconds since 1970-01-01 UTC, the reproducible-builds
    convention) where set, no earlier than :data:`EPOCH`; else :data:`EPOCH`.
    """
    value = os.environ.get("SOURCE_DATE_EPOCH")
    if value is None:
        return EPOCH
    if not (value.isascii() and value.isdigit()):
        raise ValueError(f"SOURCE_DATE_EPOCH = {value!r}: expected whole seconds since 1970-01-01 UTC")
    return max(EPOCH, datetime.fromtimestamp(int(value), UTC))


def zip_member(name: str) -> zipfile.ZipInfo:
    """A deflated zip member ``name`` dated :func:`source_date`, permissions 0644: the same bytes for the same
    content (the job archive's members, the 3MF's parts)."""
    info = zipfile.ZipInfo(name, date_time=source_date().timetuple()[:6])
    info.compress_type = zipfile.ZIP_DEFLATED
    info.create_system = 3  # Unix, on every platform: the permissions below are read as such
    info.external_attr = 0o644 << 16
    return info


def write_package(path, manifest: dict, files, setup_sheet) -> None:
    """Write the job archive (zip): manifest.json, setup.html, the files, SHA256SUMS.

    files: archive name -> local path, exactly the files the manifest names;
    setup_sheet: the path of the sheet written by :func:`write_setup_sheet`.
    """
    validate_manifest(manifest)
    files = {name: Path(local) for name, local in files.items()}
    named = manifest_files(manifest)
    if sorted(files) != sorted(named):
        extra, missing = sorted(set(files) - set(named)), sorted(set(named) - set(files))
        raise ValueError(f"files: not named in the manifest {extra}, named but not given {missing}")
    members = [(MANIFEST, (json.dumps(manifest, indent=2, allow_nan=False) + "\n").encode()),
               (SETUP_SHEET, Path(setup_sheet).read_bytes())]
    members += [(name, files[name].read_bytes()) for name in sorted(files)]
    sums = "".join(f"{hashlib.sha256(data).hexdigest()}  {name}\n" for name, data in members)
    with atomic_path(path) as temporary, zipfile.ZipFile(temporary, "w") as archive:
        for name, data in members + [(CHECKSUMS, sums.encode())]:
            archive.writestr(zip_member(name), data)


def _read_member(archive: zipfile.ZipFile, name: str, path) -> bytes:
    try:
        return archive.read(name)
    except KeyError as error:
        raise InputError(f"{path}: member {name}: missing from the archive") from error
    except (zipfile.BadZipFile, OSError) as error:
        raise InputError(f"{path}: member {name}: unreadable ({error})") from error


def _open_archive(path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as error:
        raise InputError(f"{path}: not a readable zip archive ({error})") from error


def verify_package(path) -> dict:
    """Check a job archive's checksums, manifest and members; return the manifest.

    Raises :class:`InputError` naming the member that fails: a checksum that
    differs, a member without a checksum or a checksum without a member, an
    invalid manifest, a file the manifest names that is missing, a member it
    does not name.
    """
    with _open_archive(path) as archive:
        names = archive.namelist()
        if len(set(names)) != len(names):
            raise InputError(f"{path}: a member name appears twice: {sorted(names)}")
        if CHECKSUMS not in names:
            raise InputError(f"{path}: member {CHECKSUMS}: missing; expected sha256 sums of every other member")
        listed = {}
        for number, line in enumerate(_read_member(archive, CHECKSUMS, path).decode().splitlines(), start=1):
            match = re.fullmatch(r"([0-9a-f]{64}) [ *](.+)", line)
            if not match:
                raise InputError(f"{path}: member {CHECKSUMS}: line {number} {line!r}: expected '<sha256>  <name>'")
            listed[match.group(2)] = match.group(1)
        for name in names:
            if name != CHECKSUMS and name not in listed:
                raise InputError(f"{path}: member {name}: no checksum in {CHECKSUMS}")
        for name, expected in listed.items():
            actual = hashlib.sha256(_read_member(archive, name, path)).hexdigest()
            if actual != expected:
                raise InputError(f"{path}: member {name}: sha256 {actual} differs from {CHECKSUMS} ({expected})")
        try:
            manifest = json.loads(_read_member(archive, MANIFEST, path))
            validate_manifest(manifest)
        except ValueError as error:  # JSON and schema errors alike
            raise InputError(f"{path}: member {MANIFEST}: {error}") from error
    named = set(manifest_files(manifest)) | set(RESERVED)
    missing, stray = sorted(named - set(names)), sorted(set(names) - named)
    if missing:
        raise InputError(f"{path}: member {missing[0]}: named in {MANIFEST} but missing from the archive")
    if stray:
        raise InputError(f"{path}: member {stray[0]}: not named in {MANIFEST}")
    return manifest
