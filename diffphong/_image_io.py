"""Reading and writing images with OpenImageIO.

In memory, diffphong images are ``(H, W, 3)`` arrays of *linear* RGB (sRGB /
Rec. 709 primaries, D65).  On disk the representation depends on the extension:

=====================  ===========================  =================================
extension              stored values                pixel type
=====================  ===========================  =================================
``.exr``               linear                       float32 (default) or half
``.pfm``               linear                       float32
``.hdr``               linear (Radiance RGBE)       shared-exponent, ~1% precision,
                                                    no negative values
``.png``               sRGB-encoded                 uint8 (default) or uint16
``.tif``, ``.tiff``    sRGB-encoded                 uint8 (default) or uint16
``.jpg``, ``.jpeg``    sRGB-encoded (lossy)         uint8 only
=====================  ===========================  =================================

Integer files are written by clipping the linear values to ``[0, 1]``, applying
the sRGB encoding (colour-science) and rounding to the nearest code value;
reading decodes back to linear.  Metadata (``diffphong:*`` string attributes)
round-trips through EXR and PNG (as text chunks); the other formats cannot hold
arbitrary attributes and the metadata is silently skipped for them.

OpenImageIO quirks handled here (OIIO 3.2):

* OIIO's PFM writer stores rows bottom-to-top (the PFM convention) but its reader
  does not flip them back by default; both directions are forced with the
  ``pnm:pfmflip = 1`` hint so files are standard PFM and round trips are exact.
* The Radiance HDR (RGBE) writer silently stores ``|x|`` for negative values;
  :func:`save_image` refuses negative values for ``.hdr`` instead.
* OpenEXR drops attributes whose value is the empty string, and PNG truncates
  text-chunk keywords to 79 characters; metadata keys are therefore limited to
  79 characters and empty values are skipped for every format.
* The JPEG writer silently downgrades 16-bit data to 8 bits; ``bits=16`` is an
  error for JPEG here.
* When reading a PNG (or other unassociated-alpha file) with alpha, OIIO by
  default premultiplies the colour by alpha; :func:`load_image` disables that with
  the ``oiio:UnassociatedAlpha`` hint so the stored colour is returned.
* OIIO 3.x names colour spaces with Color Interop Forum IDs; files are tagged
  ``oiio:ColorSpace = "lin_rec709_scene"`` (float) or ``"srgb_rec709_scene"``
  (integer), which is also what OIIO reports when reading them back.
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path

import jax
import numpy as np
import OpenImageIO as oiio

from ._colour import srgb_decode, srgb_encode
from ._files import NameTooLongError, check_output
from ._scene import shown

__all__ = [
    "FLOAT_EXTENSIONS",
    "INTEGER_EXTENSIONS",
    "METADATA_PREFIX",
    "SUPPORTED_EXTENSIONS",
    "ImageIOError",
    "load_image",
    "load_metadata",
    "save_image",
]

#: Prefix of the header attributes written from the ``metadata`` argument.
METADATA_PREFIX = "diffphong:"

#: Extensions holding linear float values.
FLOAT_EXTENSIONS = (".exr", ".pfm", ".hdr")
#: Extensions holding sRGB-encoded integer values.
INTEGER_EXTENSIONS = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
#: All extensions :func:`save_image` can write.
SUPPORTED_EXTENSIONS = FLOAT_EXTENSIONS + INTEGER_EXTENSIONS

_JPEG_EXTENSIONS = (".jpg", ".jpeg")
_HALF_EXTENSIONS = (".exr",)
_METADATA_EXTENSIONS = (".exr", ".png")
_SIXTEEN_BIT_EXTENSIONS = (".png", ".tif", ".tiff")

_LINEAR_COLORSPACE = "lin_rec709_scene"
_SRGB_COLORSPACE = "srgb_rec709_scene"
# PNG text-chunk keywords are limited to 79 (Latin-1) characters.
_MAX_ATTRIBUTE_NAME = 79
_HALF_MAX = float(np.finfo(np.float16).max)


class ImageIOError(ValueError):
    """Raised when an image cannot be written or read; the message names the file."""


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def _extension(path: Path) -> str:
    return path.suffix.lower()


def _oiio_error(obj=None) -> str:
    """Collect pending OIIO error text from ``obj`` (if given) and the global state."""
    texts = []
    if obj is not None:
        try:
            texts.append(obj.geterror())
        except Exception:  # pragma: no cover - defensive
            pass
    texts.append(oiio.geterror())
    # OIIO's messages may run over several lines, repeated: one line, each part once
    parts = [ln.strip() for t in texts if t for ln in t.splitlines() if ln.strip()]
    parts = list(dict.fromkeys(parts))
    return "; ".join(parts) if parts else "no error message from OpenImageIO"


def _validate_image(path: Path, image) -> np.ndarray:
    try:
        arr = np.asarray(image)
    except Exception as exc:
        raise ImageIOError(f"{path}: cannot convert image to an array: {exc}") from exc
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ImageIOError(
            f"{path}: image must have shape (H, W, 3) with H, W > 0, got shape {arr.shape}"
        )
    if arr.dtype.kind != "f":
        if not jax.dtypes.issubdtype(arr.dtype, np.floating):
            raise ImageIOError(f"{path}: image must have a floating dtype, got {arr.dtype}")
        # (bfloat16 and the other ml_dtypes floats, which NumPy's kind calls "V": they had
        # been refused as "must have a floating dtype, got bfloat16")
        arr = arr.astype(np.float32)
    bad = ~np.isfinite(arr).all(axis=-1)
    n_bad = int(bad.sum())
    if n_bad:
        raise ImageIOError(
            f"{path}: image has {n_bad} non-finite pixel(s) (NaN or inf) out of "
            f"{bad.size}; refusing to save"
        )
    return arr


def _validate_metadata(path: Path, metadata) -> dict[str, str]:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise ImageIOError(f"{path}: metadata must be a dict[str, str], got {type(metadata)}")
    out = {}
    names: dict[str, str] = {}
    for key, value in metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ImageIOError(
                f"{path}: metadata keys and values must be str, got {key!r}: {type(value)}"
            )
        name = key if key.startswith(METADATA_PREFIX) else METADATA_PREFIX + key
        if (
            name == METADATA_PREFIX
            or len(name) > _MAX_ATTRIBUTE_NAME
            or not all(c.isascii() and c.isprintable() and not c.isspace() for c in name)
        ):
            raise ImageIOError(
                f"{path}: invalid metadata key {key!r}: keys must be non-empty printable "
                f"ASCII without spaces, at most {_MAX_ATTRIBUTE_NAME} characters "
                f"including the {METADATA_PREFIX!r} prefix"
            )
        problem = _text_problem(value, _extension(path))
        if problem:
            raise ImageIOError(f"{path}: metadata {key!r}: {problem}")
        if name in names:  # ("scene" and "diffphong:scene": one had been dropped silently)
            raise ImageIOError(f"{path}: metadata keys {names[name]!r} and {key!r} are both "
                               f"the attribute {name!r}")
        names[name] = key
        if value:  # OpenEXR drops empty strings; skip them everywhere for consistency
            out[name] = value
    return out


#: libpng reads text chunks of at most 8,000,000 bytes (a longer one is dropped on reading)
_PNG_TEXT_BYTES = 8_000_000


def _text_problem(value: str, ext: str) -> str | None:
    """Why ``value`` cannot be stored as header text, or ``None`` (a review: a lone
    surrogate, as a file name's undecodable byte gives, had been a bare RuntimeError from
    OIIO; a NUL cut the value short; PNG text above libpng's limit was lost on reading)."""
    if "\x00" in value:
        return "holds a NUL character, which header text cannot"
    try:
        size = len(value.encode("utf-8"))
    except UnicodeEncodeError as exc:
        return (f"is not valid Unicode text (character {exc.start}: a lone surrogate, as "
                f"from a file name that is not UTF-8)")
    if ext == ".png" and size > _PNG_TEXT_BYTES:
        return (f"{size} bytes: PNG readers (libpng) drop text of more than "
                f"{_PNG_TEXT_BYTES}; use .exr")
    return None


def format_problem(ext: str, bits, half: bool, *, bits_name: str = "bits=",
                   half_name: str = "half=True") -> str | None:
    """What is wrong with writing ``ext`` with ``bits`` and ``half``, or ``None``; the
    options are named ``bits_name``/``half_name`` (the command line passes its flags)."""
    if not isinstance(half, bool | np.bool_):  # ("no" had written half floats)
        return f"half={shown(half)}: must be True or False"
    if ext in FLOAT_EXTENSIONS:
        if bits not in (None, 32):
            return (f"{bits_name}{shown(bits)} is not valid for {ext} (a float format); use "
                    f"{half_name} for 16-bit half floats in EXR")
        if half and ext not in _HALF_EXTENSIONS:
            return f"{half_name} is only valid for .exr files, not {ext}"
        return None
    if half:
        return f"{half_name} is only valid for .exr files, not {ext}"
    # (16.0 had passed `in (None, 8, 16)` and failed later in a shift: a bare TypeError)
    if bits is not None and (isinstance(bits, bool) or not isinstance(bits, int | np.integer)
                             or bits not in (8, 16)):
        return f"{bits_name}{shown(bits)}: must be 8 or 16 for {ext}"
    if bits == 16 and ext not in _SIXTEEN_BIT_EXTENSIONS:
        return f"{ext} supports only 8 bits per channel, got {bits_name}16"
    return None


def path_problem(path) -> str | None:
    """Why OpenImageIO cannot open ``path``, or ``None``: its Python binding takes UTF-8
    text only, so a name with bytes that are not UTF-8 (held by Python as lone
    surrogates) had given pybind11's bare TypeError, a traceback after the render."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        return ("the path is not valid UTF-8 (a byte that is not UTF-8 in a name), which "
                "OpenImageIO cannot open; rename it")
    return None


def printable_path(path) -> str:
    """``path`` with its bytes that are not UTF-8 shown as ``\\xff`` (printable by any
    stream: a lone surrogate is not)."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def _oiio_name(path: Path) -> str:
    """``path`` as the text OpenImageIO takes, or an :class:`ImageIOError` naming it."""
    problem = path_problem(path)
    if problem:
        raise ImageIOError(f"{printable_path(path)}: {problem}")
    return str(path)


def half_overflow(arr) -> str | None:
    """Why ``arr`` cannot be stored as half floats, or ``None``: its values beyond the
    half range."""
    over = int(np.sum(np.abs(np.asarray(arr)) > _HALF_MAX))
    return (f"{over} value(s) exceed the half-float range (|x| > {_HALF_MAX})" if over
            else None)


def _pixels_for(path: Path, arr: np.ndarray, ext: str, bits, half: bool):
    """Return ``(pixels, oiio_format, colorspace)`` ready to hand to OIIO."""
    problem = format_problem(ext, bits, half)
    if problem:
        raise ImageIOError(f"{path}: {problem}")
    if ext in FLOAT_EXTENSIONS:
        if ext == ".hdr" and np.any(arr < 0):
            raise ImageIOError(
                f"{path}: Radiance .hdr cannot store negative values "
                f"({int(np.sum(arr < 0))} negative channel value(s)); use .exr"
            )
        if half:
            over = half_overflow(arr)
            if over:
                raise ImageIOError(f"{path}: {over}; save as float32 (half=False)")
            # (C order: OIIO refuses channels that are not contiguous, as a transposed
            # channel-first array's are, a review)
            return np.ascontiguousarray(arr, np.float16), "half", _LINEAR_COLORSPACE
        with np.errstate(over="ignore"):  # counted just below
            pixels = np.ascontiguousarray(arr, np.float32)
        n_bad = int((~np.isfinite(pixels).all(axis=-1)).sum())
        if n_bad:
            raise ImageIOError(f"{path}: {n_bad} pixel(s) overflow float32")
        return pixels, "float", _LINEAR_COLORSPACE

    # Integer, sRGB-encoded formats.
    if bits is None:
        bits = 8
    clipped = np.clip(arr.astype(np.float64), 0.0, 1.0)
    encoded = srgb_encode(clipped)
    maxval = (1 << bits) - 1
    codes = np.rint(np.clip(encoded, 0.0, 1.0) * maxval)
    dtype, fmt = (np.uint8, "uint8") if bits == 8 else (np.uint16, "uint16")
    return codes.astype(dtype), fmt, _SRGB_COLORSPACE


def _temp_path(path: Path) -> Path:
    """Create (exclusively) and return an empty temporary file next to ``path``.

    The name keeps the extension so OIIO picks the right writer:
    ``.<name>.tmp-<hex><ext>``.  The file is created with mode 0o666 & ~umask.
    """
    directory = path.parent
    for _ in range(100):
        tmp = directory / f".{path.stem}.tmp-{secrets.token_hex(4)}{path.suffix}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        except OSError as exc:
            raise ImageIOError(
                f"{path}: cannot create a temporary file in {directory}: {exc}"
            ) from exc
        os.close(fd)
        return tmp
    raise ImageIOError(f"{path}: could not find a free temporary file name")  # pragma: no cover


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------


def save_image(
    path: str | os.PathLike,
    image,
    *,
    bits: int | None = None,
    half: bool = False,
    metadata: dict[str, str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Save a linear-RGB image, choosing the encoding from the file extension.

    Args:
        path: Destination file.  Its (case-insensitive) extension selects the format:
            ``.exr``, ``.pfm``, ``.hdr`` store linear floats; ``.png``, ``.tif``,
            ``.tiff``, ``.jpg``, ``.jpeg`` store sRGB-encoded integers.
        image: Array ``(H, W, 3)`` of linear RGB, any floating dtype (NumPy or JAX).
            All values must be finite.
        bits: Integer formats: 8 (default) or 16 (PNG and TIFF only; JPEG is
            8-bit only).  Float formats: ``None`` or 32.
        half: Store half floats instead of float32 (EXR only).  Values beyond
            the half range (65504) are an error.
        metadata: Optional ``dict[str, str]`` written as string header attributes
            named ``diffphong:<key>`` (a key already starting with ``diffphong:``
            is used as is).  Stored in EXR headers and PNG text chunks; silently
            skipped for PFM, HDR, TIFF and JPEG, which cannot hold arbitrary
            attributes.  Keys must be printable ASCII without spaces, at most 79
            characters including the prefix (the PNG keyword limit); values may be
            any (Unicode, multi-line) text.  Empty values are not stored (OpenEXR
            drops empty strings, so they are skipped for every format).  Read back
            with :func:`load_metadata`.
        overwrite: Replace an existing file.  Without it an existing ``path``
            raises :class:`FileExistsError`.

    Integer formats: values are clipped to ``[0, 1]``, sRGB-encoded and rounded to
    the nearest code value.  Float formats store the values unchanged (float32,
    or half), except ``.hdr`` (RGBE: ~1% of a pixel's largest channel, whose exponent
    the three share; no negatives).
    The file is tagged with ``oiio:ColorSpace`` (``lin_rec709_scene`` or
    ``srgb_rec709_scene``).

    The file is written atomically: first to a temporary file
    ``.<name>.tmp-XXXXXXXX<ext>`` in the same directory, then moved into place
    with :func:`os.replace`.  No temporary file is left behind on error.

    Returns:
        The destination path as a :class:`pathlib.Path`.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        ImageIOError: Unsupported extension or options, bad image shape/dtype,
            non-finite values, missing directory, or an OpenImageIO failure.
    """
    if not isinstance(path, str | os.PathLike) and isinstance(image, str | os.PathLike):
        raise TypeError("save_image(path, image): the arguments are the other way round "
                        "(the path first)")
    path = Path(path)
    ext = _extension(path)
    if ext not in SUPPORTED_EXTENSIONS:
        raise ImageIOError(
            f"{path}: unsupported image extension {ext or '(none)'!r}; "
            f"supported: {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    _oiio_name(path)
    try:
        check_output(path, overwrite)
    except (IsADirectoryError, FileNotFoundError, NotADirectoryError, NameTooLongError,
            PermissionError) as exc:
        raise ImageIOError(str(exc)) from None

    arr = _validate_image(path, image)
    attrs = _validate_metadata(path, metadata)
    pixels, fmt, colorspace = _pixels_for(path, arr, ext, bits, half)
    height, width, nchannels = pixels.shape

    spec = oiio.ImageSpec(width, height, nchannels, fmt)
    spec.attribute("oiio:ColorSpace", colorspace)
    if ext == ".pfm":
        spec.attribute("pnm:pfmflip", 1)
    if ext in _JPEG_EXTENSIONS:
        spec.attribute("Compression", "jpeg:95")
        spec.attribute("jpeg:subsampling", "4:4:4")
    if ext in _METADATA_EXTENSIONS:
        for name, value in attrs.items():
            spec.attribute(name, value)

    tmp = _temp_path(path)
    try:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise ImageIOError(f"{path}: OpenImageIO has no writer: {_oiio_error()}")
        if not out.open(str(tmp), spec):
            raise ImageIOError(f"{path}: cannot open for writing: {_oiio_error(out)}")
        ok = out.write_image(pixels)
        err = "" if ok else _oiio_error(out)
        closed = out.close()
        if not ok:
            raise ImageIOError(f"{path}: writing pixels failed: {err}")
        if not closed:
            raise ImageIOError(f"{path}: closing the file failed: {_oiio_error(out)}")
        if path.exists() and not overwrite:  # appeared while we were writing
            raise FileExistsError(
                f"{path} already exists; pass --force (overwrite=True) to replace it"
            )
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    return path


def _open_input(path: Path, config: oiio.ImageSpec | None = None):
    if not path.exists():
        raise ImageIOError(f"{path}: file does not exist")
    if not path.is_file():
        raise ImageIOError(f"{path}: not a regular file")
    name = _oiio_name(path)
    if config is None:
        config = oiio.ImageSpec()
    # Return colour channels exactly as stored: without this hint OIIO premultiplies the
    # colour of formats with unassociated alpha (PNG, some TIFFs) by alpha on reading.
    config.attribute("oiio:UnassociatedAlpha", 1)
    if _extension(path) == ".pfm":
        config.attribute("pnm:pfmflip", 1)
    inp = oiio.ImageInput.open(name, config)
    if inp is None:
        raise ImageIOError(f"{path}: cannot read image: {_oiio_error()}")
    return inp


_FLOAT_BASETYPES = {oiio.HALF, oiio.FLOAT, oiio.DOUBLE}
#: the colour-space tags OpenImageIO gives files that declare linear values (a PNG with
#: gAMA 1.0: ``lin_rec709_scene``); integer files so tagged are not sRGB-decoded
_LINEAR_TAG = re.compile(r"(?i)^(lin|linear)([_ ]|$)")


def _colour_channels(path: Path, names: list[str]) -> tuple[int, ...]:
    """The indices of the R, G, B channels among ``names`` (OpenImageIO's channel names:
    case aside, bare or of the first layer that has all three, ``diffuse.R``), or three
    times the grey channel ``Y`` (with at most an alpha ``A`` beside it: ``X, Y, Z`` is not
    grey); any other layout is an error naming the channels, since guessing (two channels
    as grey and alpha, depth as red) gives wrong colours."""
    layers: dict[str, dict[str, int]] = {}
    for i, n in enumerate(names):
        layer, _, channel = n.rpartition(".")
        layers.setdefault(layer, {}).setdefault(channel.lower(), i)
    order = sorted(layers, key=lambda layer: layer != "")  # bare channels first
    for layer in order:
        found = layers[layer]
        if all(c in found for c in "rgb"):
            return found["r"], found["g"], found["b"]
    for layer in order:
        if "y" in layers[layer] and set(layers[layer]) <= {"y", "a"}:
            return (layers[layer]["y"],) * 3
    raise ImageIOError(f"{path}: channels {', '.join(names)}: neither colour (R, G, B) nor "
                       f"grey (Y, with at most an alpha A)")


def _display_orientation(rgb: np.ndarray, orientation: int) -> np.ndarray:
    """The stored pixels ``rgb`` as displayed, by the file's EXIF/TIFF ``Orientation``
    (1-8: where the stored row 0 and column 0 go; a phone photo with Orientation 3 had
    loaded upside down, 6 and 8 on their side, and row 0 was not the top of the image)."""
    if orientation == 2:  # row 0 at the top, column 0 on the right
        return rgb[:, ::-1]
    if orientation == 3:  # row 0 at the bottom, column 0 on the right
        return rgb[::-1, ::-1]
    if orientation == 4:  # row 0 at the bottom, column 0 on the left
        return rgb[::-1]
    if orientation == 5:  # row 0 on the left, column 0 at the top
        return rgb.transpose(1, 0, 2)
    if orientation == 6:  # row 0 on the right, column 0 at the top
        return rgb.transpose(1, 0, 2)[:, ::-1]
    if orientation == 7:  # row 0 on the right, column 0 at the bottom
        return rgb.transpose(1, 0, 2)[::-1, ::-1]
    if orientation == 8:  # row 0 on the left, column 0 at the bottom
        return rgb.transpose(1, 0, 2)[::-1]
    return rgb


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Load an image as a float32 ``(H, W, 3)`` array of linear RGB.

    Float pixel formats (EXR, PFM, HDR, float TIFF...) are returned as stored.
    Integer pixel formats (PNG, JPEG, TIFF...) are taken to be sRGB-encoded and
    decoded to linear with colour-science (computed in float64), unless the file
    declares linear values (OpenImageIO's ``oiio:ColorSpace`` tag ``lin_...``, as
    for a PNG with gAMA 1.0): then they are only scaled to [0, 1].  The channels
    are chosen by name: R, G, B (bare, or of the first layer that has all three),
    or grey Y, replicated to three channels; alpha and any other channels are
    dropped, leaving the colour channels exactly as stored in the file (OIIO's
    automatic premultiplication of unassociated-alpha formats such as PNG is
    disabled).  Only the first subimage is read.  A file's ``Orientation`` (EXIF/TIFF,
    as phone photos carry) is applied, so that row 0 is the top of the image as displayed.

    Raises:
        ImageIOError: The file is missing or unreadable, has neither R, G, B nor Y
            channels, or its pixels do not cover its display window (EXR crops and
            overscan).
    """
    path = Path(path)
    inp = _open_input(path)
    try:
        spec = inp.spec()
        basetype = spec.format.basetype
        is_float = basetype in _FLOAT_BASETYPES
        if is_float:
            read_as = "float"
        elif basetype == oiio.UINT8:
            read_as = "uint8"
        elif basetype == oiio.UINT16:
            read_as = "uint16"
        else:  # other integer types: let OIIO normalise to [0, 1]
            read_as = "float"
        window = (spec.x, spec.y, spec.width, spec.height)
        full = (spec.full_x, spec.full_y, spec.full_width, spec.full_height)
        if window != full:
            raise ImageIOError(
                f"{path}: its pixels ({spec.width}x{spec.height} at {spec.x}, {spec.y}) are "
                f"not its display window ({spec.full_width}x{spec.full_height} at "
                f"{spec.full_x}, {spec.full_y}): crop or pad it to the display window first")
        colorspace = spec.get_string_attribute("oiio:ColorSpace")
        orientation = spec.get_int_attribute("Orientation", 1)
        inp.geterror()  # (clears what opening left; has_error below is the read's own)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, read_as)
        # A truncated JPEG reads as pixels (the missing part grey) with the error pending:
        # it had loaded silently, and fitted "successfully"
        if pixels is None or inp.has_error:
            raise ImageIOError(f"{path}: reading pixels failed: {_oiio_error(inp)}")
    finally:
        inp.close()

    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.shape[-1] == 0:
        raise ImageIOError(f"{path}: image has no channels")
    rgb = _display_orientation(pixels[..., list(_colour_channels(path, list(spec.channelnames)))],
                               orientation)

    if is_float:
        return np.ascontiguousarray(rgb, dtype=np.float32)
    if rgb.dtype == np.uint8:
        encoded = rgb.astype(np.float64) / 255.0
    elif rgb.dtype == np.uint16:
        encoded = rgb.astype(np.float64) / 65535.0
    else:
        encoded = rgb.astype(np.float64)
    if _LINEAR_TAG.match(colorspace):
        return np.ascontiguousarray(encoded, dtype=np.float32)
    return np.ascontiguousarray(srgb_decode(encoded), dtype=np.float32)


def stores_integers(path: str | os.PathLike) -> bool:
    """Whether an image file's pixels are integers (so clipped to [0, 1] by the file), read
    from its pixel format, not its extension: a TIFF may hold floats.

    Raises:
        ImageIOError: The file is missing or unreadable.
    """
    inp = _open_input(Path(path))
    try:
        return inp.spec().format.basetype not in _FLOAT_BASETYPES
    finally:
        inp.close()


def load_metadata(path: str | os.PathLike) -> dict[str, str]:
    """Return the ``diffphong:*`` string attributes of an image file.

    Keys are returned without the ``diffphong:`` prefix.  Files written in a
    format that cannot hold metadata (see :func:`save_image`) give ``{}``.

    Raises:
        ImageIOError: The file is missing or unreadable.
    """
    path = Path(path)
    inp = _open_input(path)
    try:
        spec = inp.spec()
        result = {}
        for param in spec.extra_attribs:
            name = param.name
            if name.startswith(METADATA_PREFIX) and isinstance(param.value, str):
                result[name[len(METADATA_PREFIX) :]] = param.value
        return result
    finally:
        inp.close()
