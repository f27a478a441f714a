"""Tests for diffphong._colour.

Expectations are derived independently of the code under test: from the
IEC 61966-2-1 formulas written out here, from colour-science directly, from the
sRGB chromaticities, or from hand-computed values.
"""

from __future__ import annotations

import colour
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffphong._colour import (
    cmy_to_rgb,
    cmyk_to_rgb,
    hsv_to_rgb,
    linear_to_xyz,
    rgb_to_cmy,
    rgb_to_cmyk,
    rgb_to_hsv,
    srgb_decode,
    srgb_decode_jax,
    srgb_encode,
    srgb_encode_jax,
    xyz_to_linear,
)

ENC_BP = 0.0031308
DEC_BP = 0.04045


def _grid() -> np.ndarray:
    """Dense grid over [-0.2, 4] with the special points included exactly."""
    special = [
        0.0, -0.0, -0.1, -0.2, ENC_BP, DEC_BP, 1.0, 1.5, 4.0,
        np.nextafter(ENC_BP, 1.0), np.nextafter(ENC_BP, 0.0),
        np.nextafter(DEC_BP, 1.0), np.nextafter(DEC_BP, 0.0),
    ]  # fmt: skip
    return np.unique(
        np.concatenate(
            [np.linspace(-0.2, 4.0, 2001), np.geomspace(1e-6, 1.0, 500), np.array(special)]
        )
    )


def _encode_ref(x):
    """IEC 61966-2-1 encoding written out independently, float64."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= ENC_BP, 12.92 * x, 1.055 * np.abs(x) ** (1 / 2.4) - 0.055)


def _decode_ref(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= DEC_BP, x / 12.92, (np.abs(x + 0.055) / 1.055) ** 2.4)


def _encode_deriv(x, dtype=np.float64):
    """Analytic derivative; the branch is chosen in ``dtype`` like the code under test."""
    linear = np.asarray(x, dtype=dtype) <= np.asarray(ENC_BP, dtype=dtype)
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore"):  # x = 0 in the unused branch
        power = (1.055 / 2.4) * np.abs(x) ** (1 / 2.4 - 1)
    return np.where(linear, 12.92, power)


def _decode_deriv(x, dtype=np.float64):
    linear = np.asarray(x, dtype=dtype) <= np.asarray(DEC_BP, dtype=dtype)
    x = np.asarray(x, dtype=np.float64)
    return np.where(linear, 1 / 12.92, (2.4 / 1.055) * (np.abs(x + 0.055) / 1.055) ** 1.4)


# --------------------------------------------------------------------------------------
# sRGB transfer: NumPy (colour-science) wrappers
# --------------------------------------------------------------------------------------


# colour-science's sRGB decoding switches branch at encode(0.0031308) = 0.0404499359...
# rather than at the rounded 0.04045 of IEC 61966-2-1; in between, the two pieces differ
# by ~2.3e-9.  Decoding comparisons against colour-science allow for that.
DECODE_BRANCH_ATOL = 3e-9


def test_srgb_numpy_matches_formula():
    x = _grid()
    np.testing.assert_allclose(srgb_encode(x), _encode_ref(x), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(srgb_decode(x), _decode_ref(x), rtol=1e-12, atol=DECODE_BRANCH_ATOL)


def test_srgb_numpy_dtype_and_shape():
    x32 = np.linspace(0, 1, 24, dtype=np.float32).reshape(2, 3, 4)
    assert srgb_encode(x32).dtype == np.float32
    assert srgb_encode(x32).shape == (2, 3, 4)
    assert srgb_encode(np.array([0, 1])).dtype == np.float64  # (integer linear values)
    assert float(srgb_encode(0.5)) == pytest.approx(1.055 * 0.5 ** (1 / 2.4) - 0.055)


def test_srgb_numpy_rejects_non_numeric():
    with pytest.raises(ValueError, match="dtype"):
        srgb_encode(np.array(["a"]))


# --------------------------------------------------------------------------------------
# sRGB transfer: JAX versions
# --------------------------------------------------------------------------------------


def test_srgb_jax_float64_matches_colour_science():
    x = _grid()
    with jax.enable_x64(True):
        enc = srgb_encode_jax(jnp.asarray(x))
        dec = srgb_decode_jax(jnp.asarray(x))
        assert enc.dtype == jnp.float64 and dec.dtype == jnp.float64
        enc, dec = np.asarray(enc), np.asarray(dec)
    np.testing.assert_allclose(enc, colour.cctf_encoding(x, function="sRGB"), rtol=1e-12, atol=0)
    np.testing.assert_allclose(
        dec, colour.cctf_decoding(x, function="sRGB"), rtol=1e-12, atol=DECODE_BRANCH_ATOL
    )
    # Away from that sliver the agreement is to rounding.
    away = np.abs(x - DEC_BP) > 1e-6
    np.testing.assert_allclose(
        dec[away], colour.cctf_decoding(x[away], function="sRGB"), rtol=1e-12, atol=0
    )


def test_srgb_jax_float32_matches_colour_science():
    x = _grid().astype(np.float32)
    enc = srgb_encode_jax(jnp.asarray(x))
    dec = srgb_decode_jax(jnp.asarray(x))
    assert enc.dtype == jnp.float32 and dec.dtype == jnp.float32
    x64 = x.astype(np.float64)
    np.testing.assert_allclose(
        np.asarray(enc), colour.cctf_encoding(x64, function="sRGB"), rtol=2e-6, atol=1e-7
    )
    np.testing.assert_allclose(
        np.asarray(dec), colour.cctf_decoding(x64, function="sRGB"), rtol=2e-6, atol=1e-8
    )


def test_srgb_jax_hand_values():
    assert float(srgb_encode_jax(0.0)) == 0.0
    assert float(srgb_encode_jax(1.0)) == pytest.approx(1.0, abs=1e-6)
    assert float(srgb_decode_jax(1.0)) == pytest.approx(1.0, abs=1e-6)
    assert float(srgb_encode_jax(-0.1)) == pytest.approx(-1.292, rel=1e-6)
    assert float(srgb_decode_jax(-0.1)) == pytest.approx(-0.1 / 12.92, rel=1e-6)
    # Both pieces meet (to ~1e-7) at the breakpoints.
    assert float(srgb_encode_jax(ENC_BP)) == pytest.approx(0.04045, abs=1e-6)
    assert float(srgb_decode_jax(DEC_BP)) == pytest.approx(ENC_BP, abs=1e-6)


@pytest.mark.parametrize("x64", [False, True])
def test_srgb_jax_round_trip(x64):
    x = _grid()
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        xj = jnp.asarray(x, dtype=dtype)
        back = np.asarray(srgb_decode_jax(srgb_encode_jax(xj)))
        back2 = np.asarray(srgb_encode_jax(srgb_decode_jax(xj)))
    tol = 1e-12 if x64 else 2e-6
    # The two rounded breakpoints (0.0031308 and 0.04045) are not exactly consistent
    # (12.92 * 0.0031308 = 0.040449936 < 0.04045), so values right at a breakpoint may
    # come back through the other piece: off by ~2e-9 (linear) / ~3e-8 (encoded).
    np.testing.assert_allclose(back, np.asarray(xj), rtol=tol, atol=3e-9)
    np.testing.assert_allclose(back2, np.asarray(xj), rtol=tol, atol=4e-8)
    far = (np.abs(x - ENC_BP) > 1e-6) & (np.abs(x - DEC_BP) > 1e-6)
    np.testing.assert_allclose(back[far], np.asarray(xj)[far], rtol=tol, atol=tol * 1e-2)
    np.testing.assert_allclose(back2[far], np.asarray(xj)[far], rtol=tol, atol=tol * 1e-2)


@pytest.mark.parametrize("x64", [False, True])
def test_srgb_jax_gradients_finite_and_analytic(x64):
    x = np.concatenate([[0.0, -0.0, -0.1, -1.0, ENC_BP, DEC_BP, 1.0, 2.0], _grid()[::7]])
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        xj = jnp.asarray(x, dtype=dtype)
        g_enc = jax.vmap(jax.grad(srgb_encode_jax))(xj)
        g_dec = jax.vmap(jax.grad(srgb_decode_jax))(xj)
        assert g_enc.dtype == dtype and g_dec.dtype == dtype
        g_enc, g_dec = np.asarray(g_enc), np.asarray(g_dec)
        xs = np.asarray(xj).astype(np.float64)  # the values actually differentiated
    assert np.all(np.isfinite(g_enc)) and np.all(np.isfinite(g_dec))
    tol = 1e-10 if x64 else 1e-5
    np_dtype = np.float64 if x64 else np.float32
    np.testing.assert_allclose(g_enc, _encode_deriv(xs, np_dtype), rtol=tol)
    np.testing.assert_allclose(g_dec, _decode_deriv(xs, np_dtype), rtol=tol)
    # The breakpoints themselves belong to the linear segment.
    assert g_enc[4] == pytest.approx(12.92, rel=tol)
    assert g_dec[5] == pytest.approx(1 / 12.92, rel=tol)


def test_srgb_jax_gradient_of_reduction_under_jit():
    """A loss-like use: gradient of a sum over an image containing zeros and negatives."""
    img = jnp.asarray(np.linspace(-0.5, 1.5, 48, dtype=np.float32).reshape(4, 4, 3))
    img = img.at[0, 0].set(0.0)

    @jax.jit
    def loss(v):
        return jnp.sum(srgb_encode_jax(v) ** 2) + jnp.sum(srgb_decode_jax(v))

    g = jax.grad(loss)(img)
    assert g.shape == img.shape and bool(jnp.all(jnp.isfinite(g)))


def test_srgb_jax_integer_input_promoted():
    assert jnp.issubdtype(srgb_encode_jax(jnp.arange(2)).dtype, jnp.floating)


def test_srgb_encoding_refuses_integer_codes():
    # (codes of 128 had been encoded as linear values: 1.055 * 128^(1/2.4) - 0.055 = 7.9;
    # in JAX too, a review: srgb_encode_jax(jnp.array([5])) had been 2.0)
    for encode, name in ((srgb_encode, "srgb_encode"), (srgb_encode_jax, "srgb_encode_jax")):
        with pytest.raises(ValueError, match=rf"^{name}: integer input \(dtype uint8\): the "
                                             r"linear values are fractions in \[0, 1\]"):
            encode(np.array([0, 128, 255], np.uint8))
        # the integers 0 and 1 are linear fractions: black and white
        np.testing.assert_allclose(np.asarray(encode(np.array([0, 1]))), [0.0, 1.0],
                                   atol=1e-6)
    assert float(jax.jit(srgb_encode_jax)(jnp.int32(5))) > 1  # (traced: not looked at)


def test_srgb_decoding_refuses_integer_codes():
    # (an 8-bit code of 128 had decoded as the encoded value 128: ((128.055) / 1.055)^2.4)
    for decode in (srgb_decode, srgb_decode_jax):
        for codes in (np.uint8(128), np.array([0, 255], np.uint8), jnp.arange(3)):
            with pytest.raises(ValueError, match=r"integer input \(dtype (uint8|int32|int64)"
                                                 r"\): .* divide 8-bit codes by 255"):
                decode(codes)
    # integers 0 and 1 are fractions (the review: they had been refused), and a traced
    # integer is not looked at
    np.testing.assert_array_equal(srgb_decode(np.array([0, 1])), [0.0, 1.0])
    assert float(srgb_decode_jax(1)) == 1.0 == float(jax.jit(srgb_decode_jax)(jnp.int32(1)))
    # fractions decode, also traced: 128 / 255 by the standard formula
    expected = ((128 / 255 + 0.055) / 1.055) ** 2.4
    assert float(srgb_decode(np.uint8(128) / 255)) == pytest.approx(expected, rel=1e-12)
    assert float(jax.jit(srgb_decode_jax)(jnp.float32(128 / 255))) == pytest.approx(
        expected, rel=1e-6)


# --------------------------------------------------------------------------------------
# XYZ
# --------------------------------------------------------------------------------------


def _matrix_from_primaries() -> np.ndarray:
    """sRGB RGB->XYZ matrix derived from the IEC 61966-2-1 chromaticities."""
    xy = np.array([[0.64, 0.33], [0.30, 0.60], [0.15, 0.06]])
    white_xy = np.array([0.3127, 0.3290])

    def xyz(c):
        return np.array([c[0] / c[1], 1.0, (1 - c[0] - c[1]) / c[1]])

    prim = np.stack([xyz(c) for c in xy], axis=1)  # columns are primaries
    scale = np.linalg.solve(prim, xyz(white_xy))
    return prim * scale


def test_linear_to_xyz_white_is_d65():
    white = linear_to_xyz([1.0, 1.0, 1.0])
    # D65 white from the sRGB specification's chromaticity (0.3127, 0.3290).
    expected = np.array([0.3127 / 0.3290, 1.0, (1 - 0.3127 - 0.3290) / 0.3290])
    np.testing.assert_allclose(white, expected, atol=1e-9)
    # The often-quoted (0.95047, 1, 1.08883) is the CIE/ASTM tabulated D65, which differs
    # from the 4-digit sRGB chromaticity by ~2.3e-4 in Z.
    np.testing.assert_allclose(white, [0.95047, 1.0, 1.08883], atol=5e-4)
    assert white[1] == pytest.approx(1.0, abs=1e-9)


def test_linear_to_xyz_primaries():
    xyz = linear_to_xyz(np.eye(3))  # rows are R, G, B -> columns of the matrix
    np.testing.assert_allclose(xyz.T, _matrix_from_primaries(), atol=1e-9)
    # IEC 61966-2-1 published (4-decimal) matrix.
    iec = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    np.testing.assert_allclose(xyz.T, iec, atol=1e-4)
    assert xyz[0, 1] == pytest.approx(0.2126, abs=1e-4)


def test_xyz_round_trip_and_batching():
    rgb = np.random.default_rng(0).uniform(-0.2, 2.0, size=(5, 7, 3))
    xyz = linear_to_xyz(rgb)
    assert xyz.shape == rgb.shape
    np.testing.assert_allclose(xyz, rgb @ _matrix_from_primaries().T, atol=1e-9)
    np.testing.assert_allclose(xyz_to_linear(xyz), rgb, atol=1e-12)
    assert linear_to_xyz(rgb.astype(np.float32)).dtype == np.float32


# --------------------------------------------------------------------------------------
# HSV / CMY / CMYK
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("rgb", "hsv"),
    [
        ((1, 0, 0), (0, 1, 1)),
        ((0, 1, 0), (1 / 3, 1, 1)),
        ((0, 0, 1), (2 / 3, 1, 1)),
        ((1, 1, 0), (1 / 6, 1, 1)),
        ((0.25, 0.5, 0.5), (0.5, 0.5, 0.5)),
        ((0.5, 0.5, 0.5), (0, 0, 0.5)),
        ((0, 0, 0), (0, 0, 0)),
    ],
)
def test_hsv_hand_values(rgb, hsv):
    np.testing.assert_allclose(rgb_to_hsv(rgb), hsv, atol=1e-12)
    np.testing.assert_allclose(hsv_to_rgb(hsv), rgb, atol=1e-12)


def test_hsv_conversions_give_nan_for_a_nan_channel():
    """A NaN in any channel makes the whole converted colour NaN (it had reached some
    channels only), and leaves the other pixels alone."""
    for f in (rgb_to_hsv, hsv_to_rgb):
        for x in ([np.nan, 0.5, 0.2], [0.1, np.nan, 0.2], [0.1, 0.5, np.nan]):
            out = f(np.array([x, [0.25, 0.5, 0.75]]))
            assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


@pytest.mark.parametrize(("hue", "rgb"), [
    (1.5, (0, 1, 1)),  # cyan: had been magenta (1, 0, 1)
    (2.0, (1, 0, 0)),
    (-0.25, (0.5, 0, 1)),  # 0.75 of a turn: violet
    (1 + 1 / 3, (0, 1, 0)),
])
def test_hsv_hue_is_periodic(hue, rgb):
    """A hue is a fraction of a turn: hues outside [0, 1) are the same colours as their
    fractional part (by hand: the hexcone's sectors at 1/6 turns)."""
    np.testing.assert_allclose(hsv_to_rgb([hue, 1.0, 1.0]), rgb, atol=1e-12)


@pytest.mark.parametrize(
    ("rgb", "cmyk"),
    [
        ((1, 0, 0), (0, 1, 1, 0)),
        ((0, 0, 0), (0, 0, 0, 1)),
        ((1, 1, 1), (0, 0, 0, 0)),
        ((0.2, 0.4, 0.6), (2 / 3, 1 / 3, 0, 0.4)),
    ],
)
def test_cmyk_hand_values(rgb, cmyk):
    np.testing.assert_allclose(rgb_to_cmy(rgb), 1 - np.asarray(rgb, float), atol=1e-12)
    np.testing.assert_allclose(rgb_to_cmyk(rgb), cmyk, atol=1e-12)
    np.testing.assert_allclose(cmyk_to_rgb(cmyk), rgb, atol=1e-12)


def test_cmyk_black_emits_no_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = rgb_to_cmyk(np.zeros((2, 2, 3)))
    np.testing.assert_array_equal(out[..., 3], 1.0)
    np.testing.assert_array_equal(out[..., :3], 0.0)


def test_round_trips_random():
    rgb = np.random.default_rng(1).random((6, 5, 3))
    np.testing.assert_allclose(hsv_to_rgb(rgb_to_hsv(rgb)), rgb, atol=1e-12)
    np.testing.assert_allclose(cmy_to_rgb(rgb_to_cmy(rgb)), rgb, atol=1e-12)
    cmyk = rgb_to_cmyk(rgb)
    assert cmyk.shape == (6, 5, 4)
    assert np.all(cmyk >= -1e-12) and np.all(cmyk <= 1 + 1e-12)
    np.testing.assert_allclose(cmyk[..., 3], 1 - rgb.max(axis=-1), atol=1e-12)
    np.testing.assert_allclose(cmyk_to_rgb(cmyk), rgb, atol=1e-12)


def test_accepts_jax_arrays_and_preserves_float32():
    rgb = jnp.asarray([[1.0, 0.0, 0.0]], dtype=jnp.float32)
    out = rgb_to_hsv(rgb)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    np.testing.assert_allclose(out, [[0, 1, 1]])


@pytest.mark.parametrize(
    ("func", "shape"),
    [
        (linear_to_xyz, (2, 4)),
        (xyz_to_linear, (3, 2)),
        (rgb_to_hsv, (4,)),
        (hsv_to_rgb, ()),
        (rgb_to_cmy, (2, 2)),
        (cmy_to_rgb, (1, 4)),
        (rgb_to_cmyk, (5, 4)),
        (cmyk_to_rgb, (5, 3)),
    ],
)
def test_bad_shapes_raise(func, shape):
    with pytest.raises(ValueError, match=func.__name__) as info:
        func(np.zeros(shape))
    assert str(shape) in str(info.value)


@pytest.mark.parametrize("fn", [srgb_encode, srgb_decode])
def test_a_scalar_nan_stays_nan(fn):
    """colour-science's scalar path gives -0.055 (encode) and 0 (decode) for NaN."""
    assert np.isnan(fn(np.nan)) and np.isnan(fn(np.array(np.nan)))
    assert np.shape(fn(np.array(np.nan))) == ()
    assert fn(0.5) == pytest.approx(fn(np.array([0.5]))[0], rel=0, abs=0)


def test_importing_diffphong_leaves_numpy_printing_alone():
    """colour-science sets numpy's legacy (1.13) printing on import; diffphong, which
    imports it, puts the options back (a review: repr(np.float64(1.0)) had become '1.0'
    for the whole program). In a fresh interpreter, whose numpy prints in its own mode."""
    import subprocess
    import sys

    code = ("import numpy as np; before = np.get_printoptions(); print(repr(np.float64(0.5)));"
            " import diffphong, fitting, data_synth; print(repr(np.float64(0.5))); "
            "assert np.get_printoptions() == before, np.get_printoptions()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert len(out) == 2 and out[0] == out[1], out


@pytest.mark.parametrize("fn", ["srgb_encode_jax", "srgb_decode_jax"])
@pytest.mark.parametrize("bad", [np.array([0.5 + 1j]), "abc", None, np.array([0.5], object)])
def test_srgb_jax_rejects_non_real(fn, bad):
    import diffphong._colour as colour_module

    with pytest.raises(ValueError, match="real numeric array"):
        getattr(colour_module, fn)(bad)


def test_srgb_jax_keeps_bfloat16_and_tracers():
    x = jnp.asarray([0.5], jnp.bfloat16)
    assert srgb_encode_jax(x).dtype == jnp.bfloat16
    assert np.isfinite(float(jax.jit(jax.grad(lambda v: srgb_encode_jax(v)))(0.5)))
