"""Readers and writers of the project's files, with validation.

Every reader checks what it reads (shapes, finiteness, signs, required keys)
and raises :class:`InputError` naming the file, the field, the value and what
was expected. Every writer writes to a temporary file in the destination's
folder and renames it onto the destination (:func:`atomic_path`), so an
interrupted or failed write never leaves a half-written file behind.

Spot measurements (the input of the calibrate stage, paper Sec. 5): an RGB
float OpenEXR image of the light leaving the top of a thick, homogeneous block
around a normally incident laser spot, background subtracted. Its metadata
are header attributes, or keys of a sidecar YAML next to it (``spot.exr.yaml``
or ``spot.yaml``) whose values take precedence over the header's:

* ``pitch_mm``: the size of a pixel on the sample (mm);
* ``power_r``, ``power_g``, ``power_b``: the laser power entering the sample
  in each channel, in the image's units times mm^2, so that image / power is
  R(r) in mm^-2 per unit power entering (the convention of :mod:`sssfab.optics`;
  for a measured incident power multiply it by the Fresnel transmittance at
  normal incidence, 1 - ((eta - 1)/(eta + 1))^2, 0.96 at eta = 1.5);
* ``eta``: the refractive index of the material;
* ``material`` (optional): its name (default: the file's stem).

EXR header floats are single precision; they are read back as the shortest
decimal that rounds to the stored value (0.1 stays 0.1). The sidecar keeps
full precision.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import OpenEXR
import scipy.ndimage
import yaml

from .material import Material, check_unique_names

CHANNELS = 3
CHANNEL_NAMES = ("R", "G", "B")

#: Largest finite float16: a half-float pipeline clips saturated pixels to it.
FLOAT16_MAX = float(np.finfo(np.float16).max)
#: More pixels than this equal to a channel's maximum mean the spot is clipped.
SATURATION_PLATEAU_PX = 4
#: Negative pixels below this fraction of the channel's maximum are rejected.
NEGATIVE_TOLERANCE = 1e-6
#: The spot's full-circle profile must reach this fraction of the image half-width.
MIN_PROFILE_FRACTION = 0.4
#: The peak region used for the spot centroid's start: pixels above this fraction of the peak.
PEAK_REGION_FRACTION = 0.25
#: Radius (px) of the smooth window of the spot centroid, and the move (px) at which its iteration stops.
CENTROID_WINDOW_PX = 10.0
CENTROID_STOP_PX = 1e-6
_CENTROID_ITERATIONS = 50
MIN_SPOT_IMAGE_PX = 16

_SPOT_KEYS = ("pitch_mm", "power_r", "power_g", "power_b", "eta", "material")
_EXR_STANDARD_ATTRIBUTES = frozenset(
    {"channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
     "screenWindowCenter", "screenWindowWidth", "type", "tiles"}
)


class InputError(ValueError):
    """Bad user input: the message names the file, the field, the value and what was expected."""


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    The temporary name keeps ``path``'s suffix (``np.savez`` appends ``.npz`` to
    names without it; matplotlib and OpenEXR choose the format from it). If the
    block raises, the temporary file is removed and ``path`` is left as it was.
    The block must create the file at the yielded path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{secrets.token_hex(6)}.tmp{path.suffix}")
    try:
        yield temporary
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _first_index(mask: np.ndarray) -> str:
    """'(x=.., y=.., channel ..)' of the first True element of an [H, W, 3] mask."""
    y, x, c = np.argwhere(mask)[0]
    return f"(x={x}, y={y}, channel {CHANNEL_NAMES[c]})"


def _check_finite(image: np.ndarray, where: str) -> None:
    bad = ~np.isfinite(image)
    if np.any(bad):
        raise InputError(
            f"{where}: {int(bad.sum())} pixels are NaN or infinite, the first at {_first_index(bad)}; "
            "expected finite values"
        )


def _check_rgb_image(image, where: str) -> np.ndarray:
    image = np.asarray(image, dtype=float)
    if image.ndim != 3 or image.shape[2] != CHANNELS or image.shape[0] == 0 or image.shape[1] == 0:
        raise InputError(f"{where}: image shape {image.shape}: expected [height, width, 3] (R, G, B)")
    _check_finite(image, where)
    return image


def read_exr(path) -> tuple[np.ndarray, dict]:
    """Read a single-part RGB OpenEXR image: (image float64 [H, W, 3], header dict).

    The channels must be exactly R, G and B (half or float); all pixels finite.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected an OpenEXR image")
    if not OpenEXR.isOpenExrFile(str(path)):
        raise InputError(f"{path}: not an OpenEXR file")
    try:
        exr = OpenEXR.File(str(path), separate_channels=True)
    except RuntimeError as error:
        raise InputError(f"{path}: unreadable OpenEXR file, truncated or damaged ({error})") from error
    if not exr.parts:  # the header was read, its pixel data were not
        raise InputError(f"{path}: the pixel data cannot be read: the file is truncated or damaged "
                         f"({path.stat().st_size} bytes)")
    if len(exr.parts) != 1:
        raise InputError(f"{path}: {len(exr.parts)} parts: expected a single-part image")
    channels = {name: channel.pixels for name, channel in exr.channels().items()}
    if set(channels) == {"RGB"}:
        pixels = channels["RGB"]
    elif set(channels) == set(CHANNEL_NAMES):
        pixels = np.stack([channels[name] for name in CHANNEL_NAMES], axis=-1)
    else:
        raise InputError(f"{path}: channels {sorted(channels)}: expected exactly R, G and B")
    if pixels.dtype.kind != "f":
        raise InputError(f"{path}: channels of type {pixels.dtype}: expected half or float")
    image = _check_rgb_image(pixels, f"{path}: pixels")
    return image, dict(exr.header())


def read_texture(path) -> np.ndarray:
    """A film texture [Ny, Nx, 3] from an RGB EXR: the transmission of each surface pixel, in (0, 1]."""
    image, _ = read_exr(path)
    bad = ~((image > 0) & (image <= 1))
    if np.any(bad):
        raise InputError(f"{path}: {int(bad.sum())} transmission values outside (0, 1], the first at "
                         f"{_first_index(bad)}")
    return image


def _exr_attribute(key: str, value):
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (int, float, str)):
        return value
    raise TypeError(f"EXR attribute {key!r} = {value!r}: expected a number or a string")


def write_exr(path, image, attributes: dict) -> None:
    """Write an image [H, W, 3] as float32 R, G, B channels with ZIP compression.

    ``attributes``: extra header attributes, numbers (stored as EXR int or
    single-precision float) or strings.
    """
    path = Path(path)
    image = _check_rgb_image(image, f"{path}: image to write")
    pixels = image.astype(np.float32)
    _check_finite(pixels, f"{path}: image to write, as float32")
    clashes = sorted(set(attributes) & _EXR_STANDARD_ATTRIBUTES)
    if clashes:
        raise ValueError(f"{path}: attributes {clashes} are standard EXR attributes set by the writer")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update({key: _exr_attribute(key, value) for key, value in attributes.items()})
    channels = {name: np.ascontiguousarray(pixels[..., c]) for c, name in enumerate(CHANNEL_NAMES)}
    with atomic_path(path) as temporary:
        OpenEXR.File(header, channels).write(str(temporary))


def spot_centre(image: np.ndarray) -> tuple[float, float]:
    """Sub-pixel centre (x, y) in pixels of a laser spot in an image [H, W, 3].

    Each channel is normalised by its maximum and the channels are summed. The
    start is the centroid, weighted by the value above ``PEAK_REGION_FRACTION``
    of the peak, of the connected region above that level around the peak.
    That region is a few pixels of a steep profile (diffusion's goes as 1 / r
    at the spot), whose centroid is pulled towards the middle of the pixel
    holding the spot, by up to 0.08 px on the calibration model's spots. So
    the centre is then the centroid under the smooth window (1 - d^2 / w^2)^2
    about the last estimate (d its distance from a pixel; w ``CENTROID_WINDOW_PX``,
    or less where the image's edge is nearer), repeated until it moves less
    than ``CENTROID_STOP_PX``: a symmetric spot is its own centroid under any
    symmetric window centred on it, and the smooth window leaves no pixel
    half in, half out (within 0.02 px there, tests/test_calibration.py).
    """
    peaks = image.reshape(-1, CHANNELS).max(axis=0)
    total = np.sum(image[..., peaks > 0] / peaks[peaks > 0], axis=-1)
    level = PEAK_REGION_FRACTION * total.max()
    labels, _ = scipy.ndimage.label(total > level)
    peak = np.unravel_index(np.argmax(total), total.shape)
    weights = np.where(labels == labels[peak], total - level, 0.0)
    ys, xs = np.indices(total.shape)
    x, y = float(np.sum(weights * xs) / weights.sum()), float(np.sum(weights * ys) / weights.sum())
    height, width = total.shape
    for _ in range(_CENTROID_ITERATIONS):
        radius = max(1.0, min(CENTROID_WINDOW_PX, x + 0.5, y + 0.5, width - 0.5 - x, height - 0.5 - y))
        window = np.clip(1.0 - ((xs - x) ** 2 + (ys - y) ** 2) / radius**2, 0.0, None) ** 2
        weights = total * window
        moved = float(np.sum(weights * xs) / weights.sum()), float(np.sum(weights * ys) / weights.sum())
        done = math.hypot(moved[0] - x, moved[1] - y) < CENTROID_STOP_PX
        x, y = moved
        if done:
            break
    return x, y


def full_circle_radius_px(shape, centre_px) -> float:
    """Distance (pixels) from ``centre_px`` (x, y) to the nearest edge of an image of ``shape``."""
    height, width = shape[:2]
    x, y = centre_px
    return float(min(x + 0.5, width - 0.5 - x, y + 0.5, height - 0.5 - y))


@dataclass(frozen=True, eq=False)
class SpotMeasurement:
    """A measured (or synthetic) scattering profile around a laser spot, validated at construction.

    path: the file it belongs to (named in errors); image: [H, W, 3] exitance
    (float64, background subtracted); pitch_mm: pixel size on the sample (mm);
    power: [3] power entering the sample per channel (image units x mm^2); eta:
    refractive index; name: the material's name.

    Rules (each broken one raises :class:`InputError`):

    * finite pixels, none below -1e-6 x the channel's maximum (noise around a
      subtracted background may dip slightly below zero), signal in every channel;
    * not saturated: at most ``SATURATION_PLATEAU_PX`` pixels of a channel equal
      (to float32 precision) its maximum, and no pixel at 65504, the float16
      clip value; a clipped spot shows such a plateau at its peak;
    * centred: the full circle around the spot centre (:func:`spot_centre`)
      must reach at least ``MIN_PROFILE_FRACTION`` of the image's half-width
      (min(H, W) / 2), so the profile is sampled over whole annuli.

    Measurements compare by identity (they hold images).
    """

    path: Path
    image: np.ndarray
    pitch_mm: float
    power: np.ndarray
    eta: float
    name: str

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "image", _check_rgb_image(self.image, f"{self.path}: pixels"))
        object.__setattr__(self, "pitch_mm", _positive(self.pitch_mm, f"{self.path}: pitch_mm", "mm per pixel"))
        power = np.asarray(self.power, dtype=float)
        if power.shape != (CHANNELS,):
            raise InputError(f"{self.path}: power {power.tolist()}: expected 3 values (R, G, B)")
        for c, name in enumerate(CHANNEL_NAMES):
            _positive(power[c], f"{self.path}: power_{name.lower()}", "image units x mm^2")
        object.__setattr__(self, "power", power)
        object.__setattr__(self, "eta", _refractive_index(self.eta, f"{self.path}: eta"))
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"{self.path}: material = {self.name!r}: expected a non-empty name")
        self._check_pixels()

    def _check_pixels(self):
        image, where = self.image, f"{self.path}: pixels"
        height, width = image.shape[:2]
        if min(height, width) < MIN_SPOT_IMAGE_PX:
            raise InputError(f"{where}: image of {width} x {height} pixels: expected at least "
                             f"{MIN_SPOT_IMAGE_PX} x {MIN_SPOT_IMAGE_PX}")
        peaks = image.reshape(-1, CHANNELS).max(axis=0)
        for c, name in enumerate(CHANNEL_NAMES):
            if peaks[c] <= 0:
                raise InputError(f"{where}: channel {name} has no positive value: expected a lit spot")
        negative = image < -NEGATIVE_TOLERANCE * peaks
        if np.any(negative):
            y, x, c = np.unravel_index(np.argmin(np.where(negative, image / peaks, 0.0)), image.shape)
            raise InputError(
                f"{where}: {int(negative.sum())} pixels below -{NEGATIVE_TOLERANCE:g} x the channel maximum, "
                f"the lowest {image[y, x, c]:.6g} at (x={x}, y={y}, channel {CHANNEL_NAMES[c]}); "
                "expected non-negative values (subtract the background, then clip noise at zero)"
            )
        clipped = image >= FLOAT16_MAX
        if np.any(clipped):
            raise InputError(f"{where}: {int(clipped.sum())} pixels at the float16 maximum {FLOAT16_MAX:g}, "
                             f"the first at {_first_index(clipped)}: the spot is saturated")
        for c, name in enumerate(CHANNEL_NAMES):
            plateau = int(np.sum(image[..., c] >= peaks[c] * (1.0 - 1e-6)))
            if plateau > SATURATION_PLATEAU_PX:
                raise InputError(
                    f"{where}: channel {name}: {plateau} pixels equal its maximum {peaks[c]:.6g} "
                    f"(more than {SATURATION_PLATEAU_PX}): the spot is saturated; use a shorter exposure"
                )
        centre = spot_centre(image)
        reach = full_circle_radius_px(image.shape, centre)
        half_width = 0.5 * min(height, width)
        if reach < MIN_PROFILE_FRACTION * half_width:
            raise InputError(
                f"{where}: spot centre at (x={centre[0]:.1f}, y={centre[1]:.1f}) is off-centre: the profile "
                f"reaches {reach:.1f} px in every direction, expected at least {MIN_PROFILE_FRACTION:g} of the "
                f"half-width ({MIN_PROFILE_FRACTION * half_width:.1f} px); crop the image around the spot"
            )

    def spot_centre(self) -> tuple[float, float]:
        """Sub-pixel spot centre (x, y) in pixels, :func:`spot_centre`."""
        return spot_centre(self.image)


def _positive(value, where: str, unit: str) -> float:
    number = _number(value, where)
    if not (math.isfinite(number) and number > 0):
        raise InputError(f"{where} = {value!r}: expected a positive number ({unit})")
    return number


def _refractive_index(value, where: str) -> float:
    number = _number(value, where)
    if not (math.isfinite(number) and number >= 1.0):
        raise InputError(f"{where} = {value!r}: expected a refractive index >= 1")
    return number


def _number(value, where: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{where} = {value!r}: expected a number")
    return float(value)


def _from_float32(value):
    """The shortest decimal that rounds to an EXR (single-precision) float attribute."""
    if isinstance(value, float):
        return float(str(np.float32(value)))
    return value


def spot_sidecar_paths(path) -> list[Path]:
    """The sidecar files of a spot measurement that exist: ``<file>.yaml`` and ``<stem>.yaml`` (at most one may)."""
    path = Path(path)
    return [p for p in (path.with_name(path.name + ".yaml"), path.with_suffix(".yaml")) if p.is_file()]


def _spot_sidecar(path: Path) -> Path | None:
    candidates = spot_sidecar_paths(path)
    if len(candidates) > 1:
        raise InputError(f"{path}: two sidecar files {[str(p) for p in candidates]}: expected at most one")
    return candidates[0] if candidates else None


def _read_spot_sidecar(sidecar: Path) -> dict:
    try:
        values = yaml.safe_load(sidecar.read_text())
    except yaml.YAMLError as error:
        raise InputError(f"{sidecar}: not valid YAML ({error})") from error
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise InputError(f"{sidecar}: expected a mapping of {', '.join(_SPOT_KEYS)}")
    unknown = sorted(set(values) - set(_SPOT_KEYS))
    if unknown:
        raise InputError(f"{sidecar}: unknown key(s) {unknown}: expected {', '.join(_SPOT_KEYS)}")
    return values


def read_spot_measurement(path) -> SpotMeasurement:
    """Read and validate a spot measurement (format in the module docstring)."""
    path = Path(path)
    image, header = read_exr(path)
    values = {key: _from_float32(header[key]) for key in _SPOT_KEYS if key in header}
    origin = {key: path for key in values}
    sidecar = _spot_sidecar(path)
    if sidecar is not None:
        extra = _read_spot_sidecar(sidecar)
        values.update(extra)
        origin.update({key: sidecar for key in extra})
    missing = [key for key in ("pitch_mm", "power_r", "power_g", "power_b", "eta") if key not in values]
    if missing:
        raise InputError(f"{path}: missing {', '.join(missing)}: expected each as an EXR header attribute or in a "
                         f"sidecar {path.name}.yaml")
    name = values.get("material", path.stem)
    if not isinstance(name, str) or not name:
        raise InputError(f"{origin['material']}: material = {name!r}: expected a non-empty string")
    # Checked here to name the file each value came from; SpotMeasurement checks the pixels.
    pitch = _positive(values["pitch_mm"], f"{origin['pitch_mm']}: pitch_mm", "mm per pixel")
    power = [_positive(values[f"power_{c}"], f"{origin[f'power_{c}']}: power_{c}", "image units x mm^2")
             for c in "rgb"]
    eta = _refractive_index(values["eta"], f"{origin['eta']}: eta")
    return SpotMeasurement(path=path, image=image, pitch_mm=pitch, power=np.array(power), eta=eta, name=name)


def write_spot_measurement(path, image, pitch_mm, power, eta, name) -> None:
    """Write a spot measurement in the format :func:`read_spot_measurement` reads.

    The arguments are validated as a :class:`SpotMeasurement` first, so a file
    that the reader would reject is never written.
    """
    spot = SpotMeasurement(path=Path(path), image=image, pitch_mm=pitch_mm, power=power, eta=eta, name=name)
    attributes = {"pitch_mm": spot.pitch_mm, "eta": spot.eta, "material": spot.name}
    attributes.update({f"power_{c}": spot.power[i] for i, c in enumerate("rgb")})
    write_exr(spot.path, spot.image, attributes)


def _to_json(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def write_json(path, obj: Any) -> None:
    """Write ``obj`` as JSON (indent 2; NumPy arrays and scalars, Paths allowed; NaN/Inf rejected)."""
    text = json.dumps(obj, indent=2, default=_to_json, allow_nan=False) + "\n"
    with atomic_path(path) as temporary:
        temporary.write_text(text)


def read_json(path) -> Any:
    """Read a JSON file; a missing or malformed file raises :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected a JSON file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{path}: not valid JSON: {error}") from error


def write_materials(path, materials: list[Material]) -> None:
    """Write basis materials as {"materials": [Material.to_dict(), ...]}."""
    write_json(path, {"materials": [material.to_dict() for material in materials]})


def read_materials(path) -> list[Material]:
    """Read and validate a materials file written by :func:`write_materials`."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict) or set(data) != {"materials"} or not isinstance(data["materials"], list):
        raise InputError(f"{path}: expected an object with one key, 'materials', holding a list")
    materials = []
    for i, entry in enumerate(data["materials"]):
        try:
            materials.append(Material.from_dict(entry))
        except ValueError as error:
            raise InputError(f"{path}: materials[{i}]: {error}") from error
    try:
        check_unique_names(materials, f"{path}: materials")
    except ValueError as error:
        raise InputError(str(error)) from error
    return materials


ATLAS_FORMS = ("windows", "profiles")
_ATLAS_KEYS = ("pitch_mm", "window", "form")


def write_window_atlas(path, windows: np.ndarray, pitch_mm: float, form: str) -> None:
    """Write windows [Ny, Nx, 2W+1, 2W+1, 3] as an EXR atlas: tile (y, x) of (2W+1) x (2W+1) pixels holds the
    window of surface pixel (y, x); header attributes ``pitch_mm``, ``window`` and ``form`` ("windows": the
    BSSRDF R_d(x_i, x_o) at x_o = x_i + (dy, dx); "profiles": the SubEdit form, P_x at the offset (dy, dx))."""
    windows = np.asarray(windows, dtype=float)
    if windows.ndim != 5 or windows.shape[2] != windows.shape[3] or windows.shape[2] % 2 != 1:
        raise ValueError(f"windows {windows.shape}: expected [Ny, Nx, 2W+1, 2W+1, 3]")
    if form not in ATLAS_FORMS:
        raise ValueError(f"form {form!r}: expected one of {ATLAS_FORMS}")
    ny, nx, side = windows.shape[:3]
    image = windows.transpose(0, 2, 1, 3, 4).reshape(ny * side, nx * side, CHANNELS)
    write_exr(path, image, {"pitch_mm": float(pitch_mm), "window": int((side - 1) // 2), "form": form})


def read_window_atlas(path) -> tuple[np.ndarray, float, str]:
    """Read and validate an atlas written by :func:`write_window_atlas`: (windows [Ny, Nx, 2W+1, 2W+1, 3] in
    mm^-2, pitch_mm, form). Offsets off the surface read 0; a "profiles" atlas must be symmetric under the
    square's eight symmetries in every tile."""
    path = Path(path)
    image, header = read_exr(path)
    missing = [key for key in _ATLAS_KEYS if key not in header]
    if missing:
        raise InputError(f"{path}: missing header attribute(s) {', '.join(missing)}: expected pitch_mm (mm), "
                         f"window (pixels) and form ({' or '.join(ATLAS_FORMS)})")
    pitch = _positive(_from_float32(header["pitch_mm"]), f"{path}: pitch_mm", "mm per pixel")
    window, form = header["window"], header["form"]
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0:
        raise InputError(f"{path}: window = {window!r}: expected a whole number of pixels >= 0")
    if form not in ATLAS_FORMS:
        raise InputError(f"{path}: form = {form!r}: expected one of {', '.join(ATLAS_FORMS)}")
    side = 2 * int(window) + 1
    height, width = image.shape[:2]
    if height % side or width % side:
        raise InputError(f"{path}: pixels: {width} x {height}: expected whole tiles of {side} x {side} "
                         f"(window = {window})")
    ny, nx = height // side, width // side
    windows = image.reshape(ny, side, nx, side, CHANNELS).transpose(0, 2, 1, 3, 4)
    peak = float(np.max(windows)) if windows.size else 0.0
    if not peak > 0:
        raise InputError(f"{path}: pixels: no positive value; expected a BSSRDF (mm^-2)")
    negative = windows < -NEGATIVE_TOLERANCE * peak
    if np.any(negative):
        y, x, dy, dx, c = np.argwhere(negative)[0]
        raise InputError(f"{path}: pixels: {int(negative.sum())} values below -{NEGATIVE_TOLERANCE:g} x the "
                         f"maximum, the first in tile (y={y}, x={x}) at offset (dy={dy - window}, dx={dx - window}), "
                         f"channel {CHANNEL_NAMES[c]}; expected non-negative values")
    windows = np.clip(windows, 0.0, None)
    if form == "profiles":
        for name, mirrored in (("dy -> -dy", windows[:, :, ::-1]), ("dx -> -dx", windows[:, :, :, ::-1]),
                               ("dy <-> dx", windows.transpose(0, 1, 3, 2, 4))):
            if not np.allclose(mirrored, windows, rtol=1e-5, atol=1e-7 * peak):
                raise InputError(f"{path}: form = profiles: the tiles are not symmetric under {name}; a profile "
                                 "P_x(r) depends on the distance of the offset only")
    else:
        dy, dx = np.mgrid[-window : window + 1, -window : window + 1]
        y, x = np.mgrid[0:ny, 0:nx]
        outside = ((y[..., None, None] + dy < 0) | (y[..., None, None] + dy >= ny)
                   | (x[..., None, None] + dx < 0) | (x[..., None, None] + dx >= nx))
        windows = np.where(outside[..., None], 0.0, windows)
    return windows, pitch, form
