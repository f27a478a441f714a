"""Colour conversions for diffphong.

The working space of diffphong is *linear RGB* with sRGB / Rec. 709 primaries and
a D65 white point (IEC 61966-2-1).  This module provides two families of
conversions:

* NumPy functions backed by `colour-science <https://www.colour-science.org>`_,
  used outside the differentiable path (image files, reports, data synthesis):
  :func:`srgb_encode`, :func:`srgb_decode`, :func:`linear_to_xyz`,
  :func:`xyz_to_linear`, :func:`rgb_to_hsv`, :func:`hsv_to_rgb`,
  :func:`rgb_to_cmy`, :func:`cmy_to_rgb`, :func:`rgb_to_cmyk`,
  :func:`cmyk_to_rgb`.
* JAX functions for use inside differentiable losses:
  :func:`srgb_encode_jax` and :func:`srgb_decode_jax`.  They implement the exact
  piecewise IEC 61966-2-1 transfer curve and have finite gradients everywhere.

All colour-science calls run under the ``"reference"`` domain-range scale (set
with a context manager for the duration of the call only), so results do not
depend on a global scale chosen elsewhere.  Nothing is changed at import time.

Conventions of the NumPy functions:

* Inputs are array-likes (NumPy, JAX, nested lists).  Colour triplets live on
  the last axis, which must have length 3 (4 for CMYK); otherwise a
  :class:`ValueError` naming the shape is raised.  The sRGB transfer functions
  are element-wise and accept any shape, including scalars.
* The output has the input's floating dtype (float16/32/64); integer or boolean
  input gives float64.  Computation is done in float64.
* HSV hue is expressed as a fraction of a full turn in ``[0, 1)`` (colour-science
  "reference" scale), not in degrees; saturation and value are in ``[0, 1]``
  for in-gamut input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# colour-science sets numpy's legacy printing mode (1.13) on import, a configuration
# change for the whole program (repr(np.float64(1.0)) had become '1.0' after importing
# diffphong, a review): the options are put back as they were
_PRINT_OPTIONS = np.get_printoptions()
import colour  # noqa: E402
from colour.utilities import domain_range_scale  # noqa: E402

np.set_printoptions(**_PRINT_OPTIONS)
del _PRINT_OPTIONS

__all__ = [
    "SRGB_DECODE_BREAKPOINT",
    "SRGB_ENCODE_BREAKPOINT",
    "cmy_to_rgb",
    "cmyk_to_rgb",
    "hsv_to_rgb",
    "linear_to_xyz",
    "rgb_to_cmy",
    "rgb_to_cmyk",
    "rgb_to_hsv",
    "srgb_decode",
    "srgb_decode_jax",
    "srgb_encode",
    "srgb_encode_jax",
    "xyz_to_linear",
]

#: Linear value at which the sRGB encoding switches from the linear segment to the power law.
SRGB_ENCODE_BREAKPOINT = 0.0031308
#: Encoded value at which the sRGB decoding switches from the linear segment to the power law.
SRGB_DECODE_BREAKPOINT = 0.04045

# sRGB / Rec. 709 primaries and D65 white with the RGB<->XYZ matrices *derived* from the
# chromaticities, so that the two directions are exact inverses.  (colour-science's
# ``RGB_COLOURSPACE_sRGB`` uses the 4-decimal matrices printed in IEC 61966-2-1, which
# differ from these by < 5e-5 and are only inverse to ~4e-5.)  This is the
# ``lin_rec709_scene`` colour space of the Color Interop Forum / OpenImageIO.
_LINEAR_SRGB = colour.models.RGB_COLOURSPACE_LIN_REC709_SCENE


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def _as_float64(x, name: str) -> tuple[np.ndarray, np.dtype]:
    """Convert ``x`` to a float64 array; also return the dtype of the result."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    out_dtype = arr.dtype if arr.dtype.kind == "f" else np.dtype(np.float64)
    return arr.astype(np.float64, copy=False), out_dtype


def _as_channels(x, n: int, name: str) -> tuple[np.ndarray, np.dtype]:
    """Like :func:`_as_float64` but also require the last axis to have length ``n``."""
    arr, out_dtype = _as_float64(x, name)
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ValueError(
            f"{name}: expected an array whose last axis has length {n}, got shape {arr.shape}"
        )
    return arr, out_dtype


def _check_fractions(x, name: str, what: str = "encoded") -> None:
    """A ValueError for input that is not real numbers (complex input had been cast to its
    real part by the JAX functions without a word, 0.5 + 1j encoded as 0.5, and strings
    or ``None`` had given JAX's own TypeError; a review), or for integer input above 1 to
    an sRGB decoding, which takes encoded fractions, or an encoding (``what =
    "linear"``), which takes linear ones (0 and 1 are fractions; a traced integer is not
    looked at)."""
    dtype = getattr(x, "dtype", None)  # (a tracer has one: not converted)
    dtype = np.asarray(x).dtype if dtype is None else dtype
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)
            or jnp.issubdtype(dtype, jnp.bool_)):  # (jnp's: bfloat16 is a float)
        raise ValueError(f"{name}: expected a real numeric array, got dtype {dtype}")
    if (np.dtype(dtype).kind in "iu" and not isinstance(x, jax.core.Tracer)
            and np.any(np.asarray(x) > 1)):
        raise ValueError(f"{name}: integer input (dtype {np.dtype(dtype)}): the {what} "
                         f"values are fractions in [0, 1]; divide 8-bit codes by 255 and "
                         f"16-bit codes by 65535 first")


def _finish(result, out_dtype: np.dtype) -> np.ndarray:
    return np.asarray(result, dtype=np.float64).astype(out_dtype, copy=False)


# --------------------------------------------------------------------------------------
# NumPy / colour-science conversions
# --------------------------------------------------------------------------------------


def srgb_encode(linear) -> np.ndarray:
    """Apply the sRGB encoding (inverse EOTF, IEC 61966-2-1) element-wise.

    ``12.92 * x`` for ``x <= 0.0031308``, else ``1.055 * x ** (1 / 2.4) - 0.055``.
    Negative values follow the linear segment; values above 1 follow the power law
    (no clipping is done here).

    Args:
        linear: Linear values, any shape.

    Returns:
        Encoded values, same shape, input's floating dtype (float64 for the integers 0
        and 1).

    Raises:
        ValueError: integer input above 1 (codes are not linear values).
    """
    # (codes of 128 had been encoded as linear values: 7.9)
    _check_fractions(linear, "srgb_encode", "linear")
    arr, out_dtype = _as_float64(linear, "srgb_encode")
    with domain_range_scale("reference"):
        # (at least 1-d: colour-science's scalar path turns NaN into a number)
        result = colour.cctf_encoding(np.atleast_1d(arr), function="sRGB")
    return _finish(np.reshape(result, arr.shape), out_dtype)


def srgb_decode(encoded) -> np.ndarray:
    """Apply the sRGB decoding (EOTF, IEC 61966-2-1) element-wise.

    ``x / 12.92`` for ``x <= 0.04045``, else ``((x + 0.055) / 1.055) ** 2.4``.

    Args:
        encoded: sRGB-encoded values, any shape.

    Returns:
        Linear values, same shape, input's floating dtype (float64 for the integers 0
        and 1).

    Raises:
        ValueError: integer input above 1 (codes of an 8- or 16-bit image must be divided
            by 255 or 65535 first: taken as encoded values, a code of 128 had decoded to
            1e5).
    """
    _check_fractions(encoded, "srgb_decode")
    arr, out_dtype = _as_float64(encoded, "srgb_decode")
    with domain_range_scale("reference"):
        # (at least 1-d: colour-science's scalar path turns NaN into a number)
        result = colour.cctf_decoding(np.atleast_1d(arr), function="sRGB")
    return _finish(np.reshape(result, arr.shape), out_dtype)


def linear_to_xyz(rgb) -> np.ndarray:
    """Convert linear sRGB (D65) to CIE XYZ (D65, ``Y = 1`` for white).

    No chromatic adaptation is performed; linear ``(1, 1, 1)`` maps to the D65
    white point of the sRGB specification, i.e. the chromaticity
    ``(0.3127, 0.3290)``: ``XYZ = (0.950456, 1, 1.089058)``.  (The often-quoted
    ``(0.95047, 1, 1.08883)`` is the CIE-tabulated D65, ~2e-4 away in Z.)  The
    matrix is derived from the sRGB primaries and agrees with the 4-decimal
    matrix printed in IEC 61966-2-1 to within 5e-5.

    Args:
        rgb: Array ``(..., 3)`` of linear RGB.

    Returns:
        Array ``(..., 3)`` of XYZ tristimulus values.
    """
    arr, out_dtype = _as_channels(rgb, 3, "linear_to_xyz")
    with domain_range_scale("reference"):
        result = colour.RGB_to_XYZ(arr, _LINEAR_SRGB, apply_cctf_decoding=False)
    return _finish(result, out_dtype)


def xyz_to_linear(xyz) -> np.ndarray:
    """Convert CIE XYZ (D65, ``Y = 1`` for white) to linear sRGB (D65).

    Inverse of :func:`linear_to_xyz`; out-of-gamut colours give values outside
    ``[0, 1]`` (no clipping).

    Args:
        xyz: Array ``(..., 3)`` of XYZ tristimulus values.

    Returns:
        Array ``(..., 3)`` of linear RGB.
    """
    arr, out_dtype = _as_channels(xyz, 3, "xyz_to_linear")
    with domain_range_scale("reference"):
        result = colour.XYZ_to_RGB(arr, _LINEAR_SRGB, apply_cctf_encoding=False)
    return _finish(result, out_dtype)


def rgb_to_hsv(rgb) -> np.ndarray:
    """Convert RGB to HSV (hue as a fraction of a turn in ``[0, 1)``).

    The conversion is purely algebraic and works on whatever RGB encoding it is
    given (linear or sRGB-encoded).  Pure red ``(1, 0, 0)`` gives ``(0, 1, 1)``.

    Args:
        rgb: Array ``(..., 3)``.

    Returns:
        Array ``(..., 3)`` of ``(hue, saturation, value)``.
    """
    arr, out_dtype = _as_channels(rgb, 3, "rgb_to_hsv")
    with domain_range_scale("reference"):
        result = colour.RGB_to_HSV(arr)
    return _finish(_nan_where_given(result, arr), out_dtype)


def _nan_where_given(result, arr):
    """``result`` with every channel NaN where a channel of ``arr`` is (colour-science's
    HSV conversions had passed a NaN on to some channels only: (nan, 0.5, 0.2) gave hue
    and saturation 0, a review)."""
    bad = np.isnan(arr).any(axis=-1, keepdims=True)
    return np.where(bad, np.nan, result) if bad.any() else result


def hsv_to_rgb(hsv) -> np.ndarray:
    """Convert HSV (hue as a fraction of a turn) to RGB; inverse of :func:`rgb_to_hsv`.

    Args:
        hsv: Array ``(..., 3)`` of ``(hue, saturation, value)``; the hue is periodic
            (1.5 is 0.5, -0.25 is 0.75).

    Returns:
        Array ``(..., 3)`` of RGB.
    """
    arr, out_dtype = _as_channels(hsv, 3, "hsv_to_rgb")
    # (colour-science's sector index is only right for hues in [0, 1]: 1.5 had given
    # magenta instead of cyan, a review)
    arr = np.concatenate([np.mod(arr[..., :1], 1.0), arr[..., 1:]], axis=-1)
    with domain_range_scale("reference"), np.errstate(invalid="ignore"):  # (NaN's cast)
        result = colour.HSV_to_RGB(arr)
    return _finish(_nan_where_given(result, arr), out_dtype)


def rgb_to_cmy(rgb) -> np.ndarray:
    """Convert RGB to CMY (``1 - RGB``).

    Args:
        rgb: Array ``(..., 3)``.

    Returns:
        Array ``(..., 3)`` of ``(cyan, magenta, yellow)``.
    """
    arr, out_dtype = _as_channels(rgb, 3, "rgb_to_cmy")
    with domain_range_scale("reference"):
        result = colour.RGB_to_CMY(arr)
    return _finish(result, out_dtype)


def cmy_to_rgb(cmy) -> np.ndarray:
    """Convert CMY to RGB (``1 - CMY``); inverse of :func:`rgb_to_cmy`.

    Args:
        cmy: Array ``(..., 3)``.

    Returns:
        Array ``(..., 3)`` of RGB.
    """
    arr, out_dtype = _as_channels(cmy, 3, "cmy_to_rgb")
    with domain_range_scale("reference"):
        result = colour.CMY_to_RGB(arr)
    return _finish(result, out_dtype)


def rgb_to_cmyk(rgb) -> np.ndarray:
    """Convert RGB to CMYK via CMY (``K = min(C, M, Y)``).

    Black ``(0, 0, 0)`` gives ``(0, 0, 0, 1)``.

    Args:
        rgb: Array ``(..., 3)``.

    Returns:
        Array ``(..., 4)`` of ``(cyan, magenta, yellow, key)``.
    """
    arr, out_dtype = _as_channels(rgb, 3, "rgb_to_cmyk")
    with domain_range_scale("reference"):
        cmy = colour.RGB_to_CMY(arr)
        # colour-science divides by (1 - K) and then overwrites the K == 1 entries;
        # silence the (harmless) divide-by-zero warning for black pixels locally.
        with np.errstate(divide="ignore", invalid="ignore"):
            result = colour.CMY_to_CMYK(cmy)
    return _finish(result, out_dtype)


def cmyk_to_rgb(cmyk) -> np.ndarray:
    """Convert CMYK to RGB; inverse of :func:`rgb_to_cmyk`.

    Args:
        cmyk: Array ``(..., 4)`` of ``(cyan, magenta, yellow, key)``.

    Returns:
        Array ``(..., 3)`` of RGB.
    """
    arr, out_dtype = _as_channels(cmyk, 4, "cmyk_to_rgb")
    with domain_range_scale("reference"):
        result = colour.CMY_to_RGB(colour.CMYK_to_CMY(arr))
    return _finish(result, out_dtype)


# --------------------------------------------------------------------------------------
# JAX versions (differentiable)
# --------------------------------------------------------------------------------------


def _as_jax_float(x) -> jnp.ndarray:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def srgb_encode_jax(x) -> jnp.ndarray:
    """Differentiable sRGB encoding (IEC 61966-2-1), element-wise, in JAX.

    ``12.92 * x`` for ``x <= 0.0031308``, else ``1.055 * x ** (1 / 2.4) - 0.055``.
    Negative inputs use the linear segment extended (``12.92 * x``), matching
    colour-science.  No clipping is done.

    The power law is evaluated on a substituted safe value (``1``) wherever the
    linear branch is selected (the "double ``where``" trick), so neither the
    forward nor the backward pass ever produces NaN/inf: the gradient is finite
    everywhere, equal to ``12.92`` for ``x <= 0.0031308`` (including 0, negative
    values and the breakpoint itself) and ``(1.055 / 2.4) * x ** (1 / 2.4 - 1)``
    above it.

    The input's floating dtype (float32 or float64) is preserved; integer input
    is promoted to JAX's default float dtype, and a ``ValueError`` above 1 where it is not
    traced (see :func:`srgb_encode`).  Works under ``jit``/``vmap``/``grad``.
    """
    _check_fractions(x, "srgb_encode_jax", "linear")
    x = _as_jax_float(x)
    linear = x <= SRGB_ENCODE_BREAKPOINT
    safe = jnp.where(linear, jnp.ones_like(x), x)
    power = 1.055 * safe ** (1.0 / 2.4) - 0.055
    return jnp.where(linear, 12.92 * x, power)


def srgb_decode_jax(x) -> jnp.ndarray:
    """Differentiable sRGB decoding (IEC 61966-2-1), element-wise, in JAX.

    ``x / 12.92`` for ``x <= 0.04045``, else ``((x + 0.055) / 1.055) ** 2.4``.
    Negative inputs use the linear segment extended (``x / 12.92``), matching
    colour-science.  No clipping is done.

    Uses the same safe-substitution trick as :func:`srgb_encode_jax`, so the
    gradient is finite everywhere: ``1 / 12.92`` for ``x <= 0.04045`` and
    ``(2.4 / 1.055) * ((x + 0.055) / 1.055) ** 1.4`` above it.

    The input's floating dtype (float32 or float64) is preserved; integer input is
    promoted to JAX's default float dtype, and a ``ValueError`` above 1 where it is not
    traced (see :func:`srgb_decode`).  Works under ``jit``/``vmap``/``grad``.
    """
    _check_fractions(x, "srgb_decode_jax")
    x = _as_jax_float(x)
    linear = x <= SRGB_DECODE_BREAKPOINT
    safe = jnp.where(linear, jnp.ones_like(x), x)
    power = ((safe + 0.055) / 1.055) ** 2.4
    return jnp.where(linear, x / 12.92, power)
