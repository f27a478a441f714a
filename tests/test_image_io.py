"""Tests for diffphong._image_io.

Expected code values are computed here from the IEC 61966-2-1 formula, and raw
file contents are read back with OpenImageIO directly, independently of
``load_image``.
"""

from __future__ import annotations

import os
import re
import types

import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest

from diffphong import _image_io
from diffphong._image_io import (
    SUPPORTED_EXTENSIONS,
    ImageIOError,
    load_image,
    load_metadata,
    save_image,
)

SCENE_TOML = '''# a scene
[camera]
name = "main \\"cam\\""
fov = 45.0

[[lights]]
kind = 'point'
position = [1.0, 2.0, 3.0]
note = """multi
line"""
'''


def _srgb_encode_ref(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.abs(x) ** (1 / 2.4) - 0.055)


def _raw(path, fmt=oiio.UNKNOWN):
    """Read stored pixels and the spec with OIIO directly (native type by default)."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # no premultiplication on read
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pixels = inp.read_image(fmt)
    inp.close()
    return pixels, spec


def _write_raw(path, pixels, fmt):
    """Write pixels with OIIO directly, storing them unchanged (alpha unassociated)."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(pixels), out.geterror()
    assert out.close()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def hdr_image(rng):
    """Linear float32 image with negatives, values > 1 and tiny values."""
    img = rng.uniform(-0.5, 4.0, size=(12, 16, 3)).astype(np.float32)
    img[0, 0] = [0.0, 1e-30, -0.0]
    img[0, 1] = [1e4, 0.5, 1.0]
    return img


@pytest.fixture
def ldr_image(rng):
    """Linear image inside [0, 1], with the ends and the sRGB breakpoint included."""
    img = rng.random((16, 16, 3))
    img[0, 0] = [0.0, 1.0, 0.0031308]
    img[0, 1] = [0.5, 1e-5, 0.999]
    return img


# --------------------------------------------------------------------------------------
# Float formats
# --------------------------------------------------------------------------------------


def test_exr_float32_round_trip_bit_exact_with_metadata(tmp_path, hdr_image):
    path = tmp_path / "render.exr"
    meta = {"scene": SCENE_TOML, "diffphong:version": "0.1.0", "note": "é ü 日本"}
    returned = save_image(path, hdr_image, metadata=meta)
    assert returned == path
    loaded = load_image(path)
    assert loaded.dtype == np.float32 and loaded.shape == hdr_image.shape
    assert np.array_equal(loaded, hdr_image)
    assert load_metadata(path) == {"scene": SCENE_TOML, "version": "0.1.0", "note": "é ü 日本"}

    pixels, spec = _raw(path)
    assert pixels.dtype == np.float32
    assert spec.getattribute("diffphong:scene") == SCENE_TOML
    assert oiio.equivalent_colorspace(spec.getattribute("oiio:ColorSpace"), "lin_rec709")


def test_exr_accepts_float64_and_jax(tmp_path, hdr_image):
    save_image(tmp_path / "a.exr", hdr_image.astype(np.float64))
    assert np.array_equal(load_image(tmp_path / "a.exr"), hdr_image)
    save_image(tmp_path / "b.exr", jnp.asarray(hdr_image))
    assert np.array_equal(load_image(tmp_path / "b.exr"), hdr_image)


def test_exr_half_round_trip(tmp_path, hdr_image):
    path = tmp_path / "half.exr"
    save_image(path, hdr_image, half=True)
    pixels, spec = _raw(path)
    assert spec.format == oiio.TypeDesc("half")
    loaded = load_image(path)
    assert loaded.dtype == np.float32
    # Exactly the half-rounded values; and within half precision of the originals.
    assert np.array_equal(loaded, hdr_image.astype(np.float16).astype(np.float32))
    np.testing.assert_allclose(loaded, hdr_image, rtol=2**-11, atol=6e-8)


def test_exr_half_overflow_rejected(tmp_path):
    img = np.full((8, 8, 3), 1e5, dtype=np.float32)
    with pytest.raises(ImageIOError, match="half"):
        save_image(tmp_path / "big.exr", img, half=True)
    assert list(tmp_path.iterdir()) == []


def test_pfm_round_trip_exact_and_standard_orientation(tmp_path, hdr_image):
    path = tmp_path / "img.pfm"
    save_image(path, hdr_image, metadata={"scene": "ignored"})
    assert np.array_equal(load_image(path), hdr_image)
    assert load_metadata(path) == {}
    # PFM stores rows bottom-to-top: the last float triple in the file is the top-right
    # pixel (little-endian, since the scale in the header is negative).
    data = path.read_bytes()
    tail = np.frombuffer(data[-12:], dtype="<f4")
    assert np.array_equal(tail, hdr_image[0, -1])


def test_hdr_round_trip_rgbe_precision(tmp_path, rng):
    img = rng.uniform(0.05, 4.0, size=(8, 8, 3)).astype(np.float32)
    path = tmp_path / "img.hdr"
    save_image(path, img)
    loaded = load_image(path)
    # RGBE: 8-bit mantissas sharing the exponent of the largest channel.
    assert np.all(np.abs(loaded - img) <= img.max(axis=-1, keepdims=True) / 128)
    with pytest.raises(ImageIOError, match="negative"):
        save_image(tmp_path / "neg.hdr", img - 1.0)


@pytest.mark.parametrize(
    ("name", "kwargs", "match"),
    [
        ("a.pfm", {"half": True}, "half"),
        ("a.hdr", {"half": True}, "half"),
        ("a.exr", {"bits": 16}, "bits"),
        ("a.png", {"half": True}, "half"),
        ("a.jpg", {"bits": 16}, "8 bits"),
        ("a.jpeg", {"bits": 16}, "8 bits"),
        ("a.png", {"bits": 12}, "bits"),
        # (a string had been shown as bits=16: "must be 8 or 16")
        ("a.png", {"bits": "16"}, "bits='16': must be 8 or 16 for .png"),
        ("a.exr", {"half": "no"}, "half='no': must be True or False"),  # (wrote halves)
        ("a.png", {"bits": 16.0}, "bits=16.0: must be 8 or 16 for .png"),  # (a TypeError)
        ("a.png", {"bits": np.int64(12)}, "bits=12: must be 8 or 16 for .png"),  # (np.int64)
    ],
)
def test_invalid_options(tmp_path, ldr_image, name, kwargs, match):
    with pytest.raises(ImageIOError, match=match) as info:
        save_image(tmp_path / name, ldr_image, **kwargs)
    assert str(tmp_path / name) in str(info.value)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------
# Integer (sRGB-encoded) formats
# --------------------------------------------------------------------------------------


def test_png_8bit_round_trip_within_one_code(tmp_path, ldr_image):
    path = tmp_path / "img.png"
    save_image(path, ldr_image, metadata={"scene": SCENE_TOML})
    pixels, spec = _raw(path)
    assert pixels.dtype == np.uint8
    assert oiio.equivalent_colorspace(spec.getattribute("oiio:ColorSpace"), "sRGB")
    # Stored codes are the rounded IEC 61966-2-1 encoding.
    np.testing.assert_array_equal(pixels, np.rint(255 * _srgb_encode_ref(ldr_image)))

    loaded = load_image(path)
    assert loaded.dtype == np.float32 and loaded.shape == ldr_image.shape
    err = np.abs(_srgb_encode_ref(loaded) - _srgb_encode_ref(ldr_image))
    assert err.max() <= 0.5 / 255 + 1e-6  # rounding to nearest: at most half a code
    assert load_metadata(path) == {"scene": SCENE_TOML}


def test_png_16bit_round_trip(tmp_path, ldr_image):
    path = tmp_path / "img16.png"
    save_image(path, ldr_image, bits=16)
    pixels, _ = _raw(path)
    assert pixels.dtype == np.uint16
    np.testing.assert_array_equal(pixels, np.rint(65535 * _srgb_encode_ref(ldr_image)))
    err = np.abs(_srgb_encode_ref(load_image(path)) - _srgb_encode_ref(ldr_image))
    assert err.max() <= 1 / 65535


def test_png_hand_checked_code_value(tmp_path):
    expected = round(255 * (1.055 * 0.5 ** (1 / 2.4) - 0.055))
    assert expected == 188
    path = tmp_path / "half_grey.png"
    save_image(path, np.full((8, 8, 3), 0.5, dtype=np.float32))
    pixels, _ = _raw(path, "uint8")
    assert pixels.dtype == np.uint8
    assert np.all(pixels == 188)
    # 16-bit: 65535 * 0.7353569830524495 = 48191.6...
    save_image(tmp_path / "half_grey16.png", np.full((8, 8, 3), 0.5), bits=16)
    pixels16, _ = _raw(tmp_path / "half_grey16.png", "uint16")
    assert np.all(pixels16 == 48192)


def test_integer_formats_clip(tmp_path):
    img = np.zeros((8, 8, 3), dtype=np.float32)
    img[..., 0] = -0.5
    img[..., 1] = 7.0
    img[..., 2] = 1.0
    path = tmp_path / "clip.png"
    save_image(path, img)
    pixels, _ = _raw(path)
    assert np.all(pixels[..., 0] == 0) and np.all(pixels[..., 1:] == 255)
    loaded = load_image(path)
    assert np.all(loaded[..., 0] == 0.0)
    np.testing.assert_allclose(loaded[..., 1:], 1.0, atol=1e-6)


@pytest.mark.parametrize("ext", [".tif", ".tiff"])
@pytest.mark.parametrize("bits", [8, 16])
def test_tiff_round_trip(tmp_path, ldr_image, ext, bits):
    path = tmp_path / f"img{ext}"
    save_image(path, ldr_image, bits=bits, metadata={"scene": "x"})
    pixels, _ = _raw(path)
    assert pixels.dtype == (np.uint8 if bits == 8 else np.uint16)
    code = (1 << bits) - 1
    err = np.abs(_srgb_encode_ref(load_image(path)) - _srgb_encode_ref(ldr_image))
    assert err.max() <= 0.5 / code + 1e-6
    assert load_metadata(path) == {}  # TIFF cannot hold arbitrary attributes


@pytest.mark.parametrize("ext", [".jpg", ".jpeg", ".JPG"])
def test_jpeg_round_trip_smooth_image(tmp_path, ext):
    # JPEG is lossy; a smooth gradient should survive to within a few code values.
    yy, xx = np.mgrid[0:32, 0:32] / 31.0
    img = np.stack([xx, yy, 0.5 * (xx + yy)], axis=-1) * 0.8 + 0.1
    path = tmp_path / f"img{ext}"
    save_image(path, img)
    pixels, _ = _raw(path)
    assert pixels.dtype == np.uint8
    err = np.abs(_srgb_encode_ref(load_image(path)) - _srgb_encode_ref(img))
    assert err.max() <= 6 / 255


# --------------------------------------------------------------------------------------
# Overwrite, atomicity, errors
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".exr", ".png"])
def test_overwrite_refused_without_flag(tmp_path, ldr_image, ext):
    path = tmp_path / f"out{ext}"
    save_image(path, ldr_image)
    before = path.read_bytes()
    with pytest.raises(FileExistsError) as info:
        save_image(path, 1.0 - ldr_image)
    assert str(path) in str(info.value)
    assert "--force" in str(info.value)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]

    save_image(path, 1.0 - ldr_image, overwrite=True)
    assert path.read_bytes() != before
    np.testing.assert_allclose(load_image(path), 1.0 - ldr_image, atol=0.01)


def test_no_temp_files_left(tmp_path, ldr_image):
    names = [f"img{ext}" for ext in SUPPORTED_EXTENSIONS]
    for name in names:
        save_image(tmp_path / name, ldr_image)
    save_image(tmp_path / names[0], ldr_image, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)


class _FailingOutput:
    """Stand-in for an OIIO ImageOutput whose pixel write fails."""

    opened: list[str] = []

    @classmethod
    def create(cls, filename):
        return cls()

    def open(self, filename, spec):
        type(self).opened.append(filename)
        assert os.path.exists(filename)  # the temp file was reserved beforehand
        return True

    def write_image(self, pixels):
        return False

    def geterror(self):
        return "disk on fire"

    def close(self):
        return True


def test_write_failure_reports_oiio_error_and_cleans_up(tmp_path, ldr_image, monkeypatch):
    fake = types.SimpleNamespace(
        ImageSpec=oiio.ImageSpec, ImageOutput=_FailingOutput, geterror=lambda: ""
    )
    monkeypatch.setattr(_image_io, "oiio", fake)
    _FailingOutput.opened = []
    path = tmp_path / "scene.exr"
    with pytest.raises(ImageIOError, match="disk on fire") as info:
        save_image(path, ldr_image)
    assert str(path) in str(info.value)
    (tmp_name,) = [os.path.basename(f) for f in _FailingOutput.opened]
    assert os.path.dirname(_FailingOutput.opened[0]) == str(tmp_path)
    assert tmp_name.startswith(".scene.tmp-") and tmp_name.endswith(".exr")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("shape", [(8, 8), (8, 8, 4), (8, 8, 1), (0, 8, 3), (2, 8, 8, 3)])
def test_bad_shape(tmp_path, shape):
    path = tmp_path / "bad.exr"
    with pytest.raises(ImageIOError, match="shape") as info:
        save_image(path, np.zeros(shape, dtype=np.float32))
    assert str(shape) in str(info.value)
    assert str(path) in str(info.value)
    assert not path.exists()


def test_non_float_dtype_rejected(tmp_path):
    with pytest.raises(ImageIOError, match="floating dtype"):
        save_image(tmp_path / "a.png", np.zeros((8, 8, 3), dtype=np.uint8))


def test_non_finite_rejected(tmp_path, ldr_image):
    img = ldr_image.copy()
    img[1, 2, 0] = np.nan
    img[1, 2, 1] = np.inf  # same pixel: counted once
    img[3, 4, 2] = -np.inf
    path = tmp_path / "nan.exr"
    with pytest.raises(ImageIOError, match="2 non-finite pixel") as info:
        save_image(path, img)
    assert str(path) in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_arguments_the_other_way_round(tmp_path, ldr_image):
    # (had been a TypeError from pathlib about an ndarray)
    with pytest.raises(TypeError, match=re.escape("save_image(path, image): the arguments "
                                                  "are the other way round")):
        save_image(ldr_image, tmp_path / "img.png")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["img.bmp", "img.foo", "noext"])
def test_unknown_extension(tmp_path, ldr_image, name):
    with pytest.raises(ImageIOError, match="unsupported image extension") as info:
        save_image(tmp_path / name, ldr_image)
    msg = str(info.value)
    assert str(tmp_path / name) in msg
    for ext in (".exr", ".png", ".jpg", ".tif"):
        assert ext in msg


def test_missing_directory(tmp_path, ldr_image):
    path = tmp_path / "nope" / "img.png"
    with pytest.raises(ImageIOError, match="does not exist") as info:
        save_image(path, ldr_image)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    "metadata", [{"": "x"}, {"has space": "x"}, {"k" * 80: "x"}, {"k": 3}, ["not", "a dict"]]
)
def test_bad_metadata(tmp_path, ldr_image, metadata):
    with pytest.raises(ImageIOError, match="metadata"):
        save_image(tmp_path / "m.exr", ldr_image, metadata=metadata)


@pytest.mark.parametrize(("ext", "value", "problem"), [
    # a lone surrogate (os.fsdecode of a file name's byte 0xff) had been a bare RuntimeError
    (".exr", "scene\udcff.toml", "is not valid Unicode text (character 5: a lone surrogate"),
    (".png", "scene\udcff.toml", "is not valid Unicode text"),
    (".exr", "ab\x00cd", "holds a NUL character"),  # (had been read back as 'ab')
    (".png", "x" * 8_000_001, "8000001 bytes: PNG readers (libpng) drop text of more than "
                              "8000000; use .exr"),  # (written, then lost on reading)
])
def test_metadata_text_that_headers_cannot_hold(tmp_path, ldr_image, ext, value, problem):
    path = tmp_path / f"m{ext}"
    with pytest.raises(ImageIOError) as info:
        save_image(path, ldr_image, metadata={"source": value})
    assert str(info.value).startswith(f"{path}: metadata 'source': {problem}")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("name", "kwargs"), [("a.exr", {}), ("a.exr", {"half": True}),
                                              ("a.pfm", {}), ("a.hdr", {})])
def test_float_formats_take_arrays_of_any_memory_layout(tmp_path, name, kwargs):
    """A channel-first array transposed to (H, W, 3) (its channels not contiguous) had
    been refused by OIIO for the float formats."""
    chw = np.random.default_rng(1).uniform(0.1, 2.0, (3, 4, 5)).astype(np.float32)
    image = chw.transpose(1, 2, 0)
    assert not image.flags.c_contiguous
    save_image(tmp_path / name, image, **kwargs)
    back = load_image(tmp_path / name)
    if name.endswith(".hdr"):  # RGBE: 8-bit mantissas sharing the largest channel's exponent
        assert np.all(np.abs(back - image) <= image.max(axis=-1, keepdims=True) / 128)
    else:
        exact = np.float16 if kwargs else np.float32
        np.testing.assert_array_equal(back, image.astype(exact).astype(np.float32))


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------


def test_load_greyscale_replicated(tmp_path, rng):
    grey = (rng.random((8, 10, 1)) * 255).astype(np.uint8)
    path = tmp_path / "grey.png"
    _write_raw(path, grey, "uint8")
    loaded = load_image(path)
    assert loaded.shape == (8, 10, 3) and loaded.dtype == np.float32
    for c in range(3):
        np.testing.assert_array_equal(loaded[..., c], loaded[..., 0])
    # Independent decode of the stored codes.
    v = grey[..., 0] / 255.0
    expected = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(loaded[..., 0], expected, rtol=1e-6, atol=1e-7)


def test_load_rgba_drops_alpha(tmp_path, rng):
    rgba = rng.random((8, 8, 4)).astype(np.float32)
    _write_raw(tmp_path / "rgba.exr", rgba, "float")
    loaded = load_image(tmp_path / "rgba.exr")
    assert loaded.shape == (8, 8, 3)
    assert np.array_equal(loaded, rgba[..., :3])

    rgba8 = (rng.random((8, 8, 4)) * 255).astype(np.uint8)
    _write_raw(tmp_path / "rgba.png", rgba8, "uint8")
    np.testing.assert_array_equal(_raw(tmp_path / "rgba.png")[0], rgba8)
    loaded8 = load_image(tmp_path / "rgba.png")
    assert loaded8.shape == (8, 8, 3)
    np.testing.assert_array_equal(
        np.rint(255 * _srgb_encode_ref(loaded8)).astype(np.uint8), rgba8[..., :3]
    )


def test_load_missing_file(tmp_path):
    path = tmp_path / "missing.exr"
    with pytest.raises(ImageIOError, match="does not exist") as info:
        load_image(path)
    assert str(path) in str(info.value)
    with pytest.raises(ImageIOError, match=str(path).replace("\\", "\\\\")):
        load_metadata(path)


@pytest.mark.parametrize("name", ["corrupt.png", "corrupt.exr", "empty.jpg"])
def test_load_unreadable_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"" if name.startswith("empty") else b"definitely not an image")
    with pytest.raises(ImageIOError) as info:
        load_image(path)
    assert str(path) in str(info.value)
    with pytest.raises(ImageIOError):
        load_metadata(path)


@pytest.mark.parametrize("ext", [".jpg", ".png", ".exr", ".tif"])
def test_load_truncated_file_is_an_error(tmp_path, rng, ext):
    """A file cut in half: a JPEG had loaded with its missing part grey (OIIO reports the
    error but returns pixels), and a fit to it "succeeded"."""
    full = tmp_path / f"full{ext}"
    save_image(full, rng.random((64, 64, 3)).astype(np.float32))
    data = full.read_bytes()
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageIOError) as info:
        load_image(cut)
    assert str(info.value).startswith(f"{cut}: ")
    assert "\n" not in str(info.value)
    load_image(full)


def test_load_directory_rejected(tmp_path):
    with pytest.raises(ImageIOError, match="not a regular file"):
        load_image(tmp_path)


def test_image_io_error_is_value_error():
    assert issubclass(ImageIOError, ValueError)


def _write_named(path, pixels, names, **window):
    """A float EXR with the channel ``names`` (and optionally a data window)."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, "float")
    spec.channelnames = tuple(names)
    for key, value in window.items():
        setattr(spec, key, value)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.ascontiguousarray(pixels, np.float32))
    out.close()


@pytest.mark.parametrize(("names", "values", "expected"), [
    (["B", "G", "R"], [0.3, 0.2, 0.1], [0.1, 0.2, 0.3]),  # by name, not by position
    (["r", "g", "b", "Z"], [0.1, 0.2, 0.3, 9.0], [0.1, 0.2, 0.3]),
    (["Y", "A"], [0.4, 0.5], [0.4, 0.4, 0.4]),
    (["diffuse.R", "diffuse.G", "diffuse.B", "specular.R", "specular.G", "specular.B"],
     [0.1, 0.2, 0.3, 0.7, 0.8, 0.9], [0.1, 0.2, 0.3]),  # the first layer
])
def test_load_chooses_colour_channels_by_name(tmp_path, names, values, expected):
    path = tmp_path / "named.exr"
    _write_named(path, np.array([[values]], np.float32), names)
    np.testing.assert_array_equal(load_image(path)[0, 0], np.float32(expected))


@pytest.mark.parametrize("names", [["R", "G"], ["X", "Y", "Z"], ["Z"], ["u", "v", "depth"]])
def test_load_refuses_channels_that_are_neither_colour_nor_grey(tmp_path, names):
    """Two channels had been read as grey and alpha (G lost), depth as red, XYZ as RGB."""
    path = tmp_path / "odd.exr"
    _write_named(path, np.full((1, 1, len(names)), 0.5, np.float32), names)
    with pytest.raises(ImageIOError, match=f"{path}: channels .*: neither colour"):
        load_image(path)


def test_load_refuses_a_data_window_other_than_the_display_window(tmp_path):
    path = tmp_path / "crop.exr"
    _write_named(path, np.ones((2, 2, 3), np.float32), "RGB", x=1, y=1, full_x=0, full_y=0,
                 full_width=4, full_height=4)
    with pytest.raises(ImageIOError, match=r"pixels \(2x2 at 1, 1\) are not its display "
                                           r"window \(4x4 at 0, 0\)"):
        load_image(path)
    # overscan, pixels beyond the display window: the same (it had said "do not cover")
    path = tmp_path / "overscan.exr"
    _write_named(path, np.ones((4, 4, 3), np.float32), "RGB", x=-1, y=-1, full_x=0,
                 full_y=0, full_width=2, full_height=2)
    with pytest.raises(ImageIOError, match=r"pixels \(4x4 at -1, -1\) are not its display "
                                           r"window \(2x2 at 0, 0\): crop"):
        load_image(path)


def test_integer_files_declared_linear_are_not_srgb_decoded(tmp_path):
    path = tmp_path / "linear.png"
    spec = oiio.ImageSpec(2, 2, 3, "uint8")
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")  # written as gAMA 1.0
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.full((2, 2, 3), 128, np.uint8))
    out.close()
    np.testing.assert_allclose(load_image(path), 128 / 255, rtol=1e-7)


def test_oiio_errors_are_one_line(tmp_path, ldr_image):
    good = tmp_path / "good.png"
    save_image(good, ldr_image)
    cut = tmp_path / "cut.png"
    cut.write_bytes(good.read_bytes()[:120])
    with pytest.raises(ImageIOError) as info:
        load_image(cut)
    assert str(cut) in str(info.value) and "\n" not in str(info.value)


def test_float64_beyond_float32_is_an_error_without_a_numpy_warning(tmp_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ImageIOError, match="1 pixel\\(s\\) overflow float32"):
            save_image(tmp_path / "big.exr", np.full((1, 1, 3), 1e300))


def test_save_accepts_bfloat16(tmp_path):
    # a floating type NumPy calls kind "V": it had been "must have a floating dtype, got
    # bfloat16"
    img = jnp.full((2, 3, 3), 0.5, jnp.bfloat16)
    save_image(tmp_path / "a.exr", img)
    assert np.array_equal(load_image(tmp_path / "a.exr"), np.full((2, 3, 3), 0.5, np.float32))
    with pytest.raises(ImageIOError, match="must have a floating dtype, got int32"):
        save_image(tmp_path / "b.exr", np.ones((2, 3, 3), np.int32))


# A review (2027): file names that are not UTF-8, the EXIF/TIFF Orientation, and two
# metadata keys naming one attribute.
def test_non_utf8_file_names_are_a_clear_error(tmp_path):
    name = os.fsdecode(os.fsencode(str(tmp_path)) + b"/\xff\xfe.png")
    with pytest.raises(ImageIOError, match="not valid UTF-8"):
        save_image(name, np.zeros((1, 1, 3), np.float32))
    assert os.listdir(tmp_path) == []  # no temporary file left
    open(os.fsencode(name), "wb").write(b"\x89PNG")
    for read in (load_image, load_metadata):
        with pytest.raises(ImageIOError, match="not valid UTF-8"):
            read(name)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_is_applied_on_loading(tmp_path, orientation):
    # stored 2 x 3: one white pixel at stored row 0, column 0, one of code 128 at row 0,
    # column 2; EXIF says where stored row 0 and column 0 are displayed
    stored = np.zeros((2, 3, 3), np.uint8)
    stored[0, 0] = 255
    stored[0, 2] = 128
    path = str(tmp_path / "o.tif")
    spec = oiio.ImageSpec(3, 2, 3, "uint8")
    spec.attribute("Orientation", orientation)
    out = oiio.ImageOutput.create(path)
    assert out.open(path, spec) and out.write_image(stored) and out.close()
    # (displayed shape, displayed position of the white pixel, of the grey one) by the
    # EXIF table: row 0 top/bottom/left/right side, column 0 left/right/top/bottom
    expected = {1: ((2, 3), (0, 0), (0, 2)), 2: ((2, 3), (0, 2), (0, 0)),
                3: ((2, 3), (1, 2), (1, 0)), 4: ((2, 3), (1, 0), (1, 2)),
                5: ((3, 2), (0, 0), (2, 0)), 6: ((3, 2), (0, 1), (2, 1)),
                7: ((3, 2), (2, 1), (0, 1)), 8: ((3, 2), (2, 0), (0, 0))}[orientation]
    image = load_image(path)
    assert image.shape[:2] == expected[0]
    grey = ((128 / 255 + 0.055) / 1.055) ** 2.4  # IEC 61966-2-1 by hand
    want = np.zeros(expected[0] + (3,))
    want[expected[1]] = 1.0
    want[expected[2]] = grey
    np.testing.assert_allclose(image, want, atol=1e-6)


def test_metadata_keys_naming_one_attribute_are_refused(tmp_path):
    path = tmp_path / "m.exr"
    with pytest.raises(ImageIOError, match="'scene' and 'diffphong:scene'"):
        save_image(path, np.zeros((1, 1, 3), np.float32),
                   metadata={"scene": "a = 1", "diffphong:scene": "a = 2"})
    assert not path.exists()
