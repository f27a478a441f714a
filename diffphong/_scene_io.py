"""Reading and writing scene files (TOML, SPEC section 6) with strict validation.

Reading: ``load_scene(path)``, ``loads_scene(text)`` and ``scene_from_dict(data)`` check the
whole file against the schema below and build a :class:`~diffphong.Scene`. Every problem is
a :class:`SceneError` whose message names the source, the table, the key and the value::

    scene.toml: [materials.red] ka = 1.5: must be in [0, 1]
    scene.toml: [[lights]] #1 (spot) cutoff = 120: must be in (0, 90]
    scene.toml: [[spheres]] #0 material = "blue": no such material (defined: floor, red)
    scene.toml: [camera] missing (required keys: eye, target, up, fov_y, width, height)

Entries of an array of tables are numbered from 0 in file order (``[[lights]] #1`` is the
second light, the one that parameter names call ``lights.1``).

Schema (every key not listed is an error that lists the allowed keys):

``[camera]`` (required)
    ``eye``, ``target``, ``up`` (3-vectors; ``target != eye``; ``up`` not parallel to
    ``target - eye``), ``fov_y`` (degrees, in (0, 180)), ``width``, ``height`` (integers
    >= 1).
``[render]`` (optional; every key optional)
    ``model`` ("phong" | "blinn-phong", default "phong"), ``clamp`` (default true),
    ``shadows`` (default false), ``samples`` (integer >= 1, default 1), ``background`` and
    ``global_ambient`` (RGB >= 0, default 0), ``ambient_attenuation`` (default false).
``[materials.<name>]``
    ``ka``, ``kd``, ``ks`` (RGB in [0, 1], required), ``alpha`` (> 0, required), ``ke``
    (RGB >= 0, default 0). Names must not contain ".", ",", "[" or "]" nor start or end
    with white space (they appear in parameter names such as ``materials.red.kd[r]``,
    listed with commas). Materials are kept in file order, used or not.
``[[spheres]]``
    ``center`` (3-vector), ``radius`` (> 1e-6: every ray misses a smaller sphere, see
    ``diffphong._geometry.DISC_EPSILON``), ``material`` (a material name).
``[[planes]]``
    ``material`` and exactly one of: ``equation = [a, b, c, d]`` ((a, b, c) not all zero);
    ``points = [p0, p1, p2]`` (not collinear; stored as ``n = cross(p1 - p0, p2 - p0)``,
    ``d = -n . p0``); ``point`` and ``normal`` (normal non-zero; ``d = -normal . point``).
``[[lights]]``
    ``type`` ("ambient" | "point" | "directional" | "spot") and the keys that type uses:
    every type takes ``ambient``; all but "ambient" also take ``diffuse`` and ``specular``
    (RGB >= 0, omitted -> 0). "point": ``position`` (required), ``attenuation``
    ([a, b, c] >= 0, not all zero, default [0, 0, 1]). "directional": ``direction``
    (required, non-zero). "spot": ``position``, ``direction`` (non-zero), ``cutoff``
    (degrees, in (0, 90]) required; ``exponent`` (>= 0, default 0), ``smooth`` (degrees, in
    [0, cutoff], default 0), ``attenuation`` as for "point".

"RGB" means a number (broadcast to the three channels) or a list of three numbers. Integers
are accepted wherever a float is expected; booleans, NaN and infinities are not. Values are
checked as the working float type holds them (float32, or float64 with ``jax_enable_x64``):
within its range, and a value that must be > 0 (``alpha``, ``radius``, ``fov_y``,
``cutoff``, one ``attenuation`` coefficient) at least its smallest normal number (float32:
1.2e-38), which is 0 in its arithmetic otherwise. A UTF-8 byte-order mark is skipped.

Fields a light type does not use get the defaults of :class:`~diffphong.Lights` (zero
position and direction, attenuation [0, 0, 1], cutoff 90, exponent 0, smooth 0).

Writing: ``scene_to_dict``, ``dumps_scene`` and ``save_scene`` write every float with full
precision (Python's shortest round-trip ``repr``), so ``loads_scene(dumps_scene(s))`` has the
same leaves as ``s`` bit for bit (for float64 and float32 scenes alike) in every field a
light's type uses; the others are not written and reload as the defaults above (a point
light built in Python with ``cutoff = 30`` reloads with 90: the same render). The scene model
stores planes only as equations, so planes are always written in ``equation`` form, whatever
form the original file used. RGB values with three equal channels are written as a scalar,
each light is written with only the keys its type uses, and ``[render]`` is written in full.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime
import functools
import json
import math
import numbers
import os
import re
import sys
import tomllib
import types
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from ._files import write_atomic
from ._geometry import DISC_EPSILON
from ._safe import TINY
from ._scene import (
    LIGHT_KINDS,
    MATERIAL_NAME_RULE,
    MAX_SIZE,
    SHADING_MODELS,
    TOO_LARGE,
    Camera,
    Lights,
    Materials,
    Planes,
    Remembered,
    RenderOptions,
    Scene,
    Spheres,
    checked_scene,
    valid_material_name,
)

__all__ = [
    "SceneError",
    "dumps_scene",
    "load_scene",
    "loads_scene",
    "save_scene",
    "scene_from_dict",
    "scene_to_dict",
]


class SceneError(ValueError):
    """An invalid scene file or scene dictionary.

    The message names the source (file name, ``<string>`` or ``<dict>``), the table, the key
    and the offending value; ``source``, ``table`` and ``key`` are also attributes (``None``
    where they do not apply).
    """

    def __init__(self, message: str, *, source=None, table=None, key=None):
        super().__init__(message)
        self.source = source
        self.table = table
        self.key = key


# --------------------------------------------------------------------------------------
# Schema
# --------------------------------------------------------------------------------------

TOP_LEVEL_KEYS = ("camera", "render", "materials", "spheres", "planes", "lights")
CAMERA_KEYS = ("eye", "target", "up", "fov_y", "width", "height")
RENDER_KEYS = (
    "model",
    "clamp",
    "shadows",
    "samples",
    "background",
    "global_ambient",
    "ambient_attenuation",
)
MATERIAL_KEYS = ("ka", "kd", "ks", "alpha", "ke")
MATERIAL_REQUIRED = ("ka", "kd", "ks", "alpha")
SPHERE_KEYS = ("center", "radius", "material")
PLANE_KEYS = ("equation", "points", "point", "normal", "material")
LIGHT_KEYS: dict[str, tuple[str, ...]] = {
    "ambient": ("type", "ambient"),
    "point": ("type", "position", "ambient", "diffuse", "specular", "attenuation"),
    "directional": ("type", "direction", "ambient", "diffuse", "specular"),
    "spot": (
        "type",
        "position",
        "direction",
        "cutoff",
        "exponent",
        "smooth",
        "ambient",
        "diffuse",
        "specular",
        "attenuation",
    ),
}
LIGHT_REQUIRED: dict[str, tuple[str, ...]] = {
    "ambient": (),
    "point": ("position",),
    "directional": ("direction",),
    "spot": ("position", "direction", "cutoff"),
}
_ALL_LIGHT_KEYS = tuple(dict.fromkeys(k for keys in LIGHT_KEYS.values() for k in keys))

#: Two vectors whose cross product is below this many machine epsilons of the working
#: float type (:func:`_working`) times the product of their lengths (the sine of the angle
#: between them: float32 7.6e-6, float64 1.4e-14, but at least 2e-12) count as parallel:
#: closer, the renderer's cross product (the camera's right vector, a plane's normal) is
#: rounding noise.
PARALLEL_EPS = 64


_DEFAULT_ATTENUATION = (0.0, 0.0, 1.0)
#: Every ray misses a sphere of at most this radius (its discriminant is at most r^2).
SMALLEST_RADIUS = math.sqrt(DISC_EPSILON)
_DEFAULT_CUTOFF = 90.0
_ZERO3 = (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------------------
# The working float type: the limits of what a scene may hold
# --------------------------------------------------------------------------------------


def _working() -> np.dtype:
    """The float type scenes render in: float32, or float64 with ``jax_enable_x64``.

    Values are read as Python floats (float64) and checked against this type too: a value
    beyond its range would become inf in the render, and a direction (a plane's normal, a
    light's direction, the camera's ``target - eye`` and ``up``) must keep a component of
    at least its smallest normal number once rounded to it (float32: 1.2e-38), or it is
    the zero vector there. (The renderer normalises directions of any other length.)
    """
    given = _WORKING_AS.get()
    return given if given is not None else _working_type(bool(jax.config.jax_enable_x64))


#: A float type that :func:`_working` gives instead of JAX's (:func:`working_as`).
_WORKING_AS: contextvars.ContextVar[np.dtype | None] = contextvars.ContextVar(
    "working_as", default=None)


@contextlib.contextmanager
def working_as(dtype):
    """Check values as for scenes of ``dtype`` (a float32 scene under x64 renders in
    float32: its camera is checked in float32, not float64)."""
    token = _WORKING_AS.set(np.dtype(dtype))
    try:
        yield
    finally:
        _WORKING_AS.reset(token)


@functools.lru_cache(maxsize=2)
def _working_type(x64: bool) -> np.dtype:
    # (by the flag it is called under: JAX's type promotion had taken half of a check's
    # time, called for each value)
    return np.dtype(jnp.result_type(float))


def _rounded(a) -> tuple[float, ...]:
    """``a`` rounded to the working float type (:func:`_working`)."""
    with np.errstate(over="ignore"):
        return tuple(float(x) for x in np.asarray(a, dtype=_working()))


def _in_range(f: float) -> bool:
    return math.isfinite(_rounded([f])[0])


def _range_note() -> str:
    w = _working()
    return f"within {w.name}'s range (|x| <= {float(np.finfo(w).max):.4g})"


def _smallest() -> float:
    return float(np.finfo(_working()).tiny)


# --------------------------------------------------------------------------------------
# Value formatting (for messages)
# --------------------------------------------------------------------------------------

_MAX_VALUE_CHARS = 120
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _fmt(v: Any) -> str:
    """A value as it would appear in a TOML file (shortened if very long)."""
    s = _fmt_full(v)
    if len(s) > _MAX_VALUE_CHARS:
        s = s[: _MAX_VALUE_CHARS - 3] + "..."
    return s


def joined(left: str, parts, right: str, depth: int, limit: int = _MAX_VALUE_CHARS) -> str:
    """``left + ", ".join(parts) + right`` for a message that shows ``limit`` characters:
    parts are taken only until the text is longer (a million-element list), and none
    beyond a depth the message could show (a list nested 3000 deep had been a
    RecursionError)."""
    if depth >= limit:
        return left + "..." + right
    out, size = [], 0
    for part in parts:
        out.append(part)
        size += len(part) + 2
        if size > limit:
            out.append("...")
            break
    return left + ", ".join(out) + right


def _plain(v: Any) -> Any:
    """A NumPy or JAX array (not traced) as Python values: a 0-d one as its number (a
    0-d array, ``np.asarray(scene.camera.fov_y)``, had been "must be a number, not a
    list", and as an RGB a bare TypeError); anything else as it is."""
    if isinstance(v, np.ndarray | jax.Array) and not isinstance(v, jax.core.Tracer):
        return np.asarray(v).tolist()
    return v


def _fmt_full(v: Any, depth: int = 0) -> str:
    v = _plain(v)
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, list | tuple):
        return joined("[", (_fmt_full(x, depth + 1) for x in v), "]", depth)
    if isinstance(v, Mapping):
        items = (f"{_key(k)} = {_fmt_full(x, depth + 1)}" for k, x in v.items())
        return joined("{", items, "}", depth)
    if isinstance(v, datetime.date | datetime.time):  # (datetime is a date)
        return v.isoformat()
    return repr(v)


def _key(name: Any) -> str:
    """A TOML key, quoted where it is not a bare key."""
    name = str(name)
    return name if _BARE_KEY.match(name) else json.dumps(name, ensure_ascii=False)


def _num(x: float) -> str:
    """A bound in a message: ``90`` rather than ``90.0``."""
    return str(int(x)) if float(x).is_integer() else repr(float(x))


# --------------------------------------------------------------------------------------
# Primitive parsers: return the value or raise _Bad(reason)
# --------------------------------------------------------------------------------------


class _Bad(Exception):
    """Internal: a value does not fit; ``args[0]`` says why."""


def _is_bool(v) -> bool:
    return isinstance(v, bool | np.bool_)


def _p_number(v) -> float:
    if _is_bool(v):
        raise _Bad("must be a number, not a boolean")
    if not isinstance(v, numbers.Real):
        raise _Bad(f"must be a number, not {_type_name(v)}")
    f = _to_float(v)
    if not math.isfinite(f):
        raise _Bad("must be a finite number")
    if not _in_range(f):
        raise _Bad(f"must lie {_range_note()}")
    return f


def float_or_inf(v) -> float:
    """``float(v)``, and +-inf for an integer beyond any float (TOML and JSON integers have
    no limit; ``float`` raises OverflowError for them)."""
    try:
        return float(v)
    except OverflowError:
        return math.inf if v > 0 else -math.inf


def read_toml(text: str) -> dict:
    """``tomllib.loads(text)`` with a UTF-8 byte-order mark skipped (some editors write
    one); every failure a ``ValueError`` saying why in one line (callers add the source)."""
    if text.startswith("\ufeff"):
        text = text[1:]
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"TOML syntax error: {e}") from None
    except ValueError as e:  # an integer of more digits than Python converts (4300)
        digits = re.search(r"value has (\d+) digits", str(e))
        what = f"an integer of {digits[1]} digits" if digits else str(e)
        raise ValueError(f"TOML value not readable: {what} (Python converts integers of at "
                         f"most {sys.get_int_max_str_digits()} digits)") from None
    except RecursionError:
        raise ValueError("TOML arrays or tables nested too deeply to read") from None


def _to_float(v, reason: str | None = None) -> float:
    """``float(v)``; an integer beyond any float is out of range (``reason``)."""
    f = float_or_inf(v)
    if math.isinf(f) and isinstance(v, numbers.Integral):
        raise _Bad(reason or f"must lie {_range_note()}")
    return f


def _positive(x: float) -> bool:
    """``x > 0`` once rounded to the working float type, as at least its smallest normal
    number (float32: 1.2e-38; smaller values are 0 there, or flushed to 0 in arithmetic)."""
    return _rounded([x])[0] >= _smallest()


def _as_working(x: float) -> str:
    """`` (VALUE as a float32)`` where rounding to the working type changes ``x``."""
    r = _rounded([x])[0]
    return "" if r == x else f" ({r!r} as a {_working().name})"


def _positive_note(x: float) -> str:
    """Why ``x`` fails :func:`_positive`."""
    if x > 0:
        return (f"must be > 0 as a {_working().name} (at least {_smallest():.3g}; this value "
                f"is 0 there)")
    return "must be > 0"


def _p_int(v) -> int:
    if _is_bool(v):
        raise _Bad("must be an integer, not a boolean")
    if not isinstance(v, numbers.Integral):
        raise _Bad(f"must be an integer, not {_type_name(v)}")
    return int(v)


def _p_bool(v) -> bool:
    if not _is_bool(v):
        raise _Bad(f"must be true or false, not {_type_name(v)}")
    return bool(v)


def _p_str(v) -> str:
    if not isinstance(v, str):
        raise _Bad(f"must be a string, not {_type_name(v)}")
    return v


def _as_list(v):
    v = _plain(v)
    if isinstance(v, list | tuple):
        return list(v)
    return None


def _p_vec(n: int) -> Callable[[Any], tuple[float, ...]]:
    what = f"must be a list of {n} numbers"

    def parse(v) -> tuple[float, ...]:
        items = _as_list(v)
        if items is None:
            raise _Bad(f"{what}, not {_type_name(v)}")
        if len(items) != n:
            raise _Bad(f"{what}, not {len(items)}")
        out = []
        for x in map(_plain, items):
            if _is_bool(x) or not isinstance(x, numbers.Real):
                raise _Bad(f"{what} (found {_type_name(x)} {_fmt(x)})")
            f = _to_float(x, f"{what}, all {_range_note()}")
            if not math.isfinite(f):
                raise _Bad(f"{what}, all finite")
            if not _in_range(f):
                raise _Bad(f"{what}, all {_range_note()}")
            out.append(f)
        return tuple(out)

    return parse


_p_vec3 = _p_vec(3)
_p_vec4 = _p_vec(4)


def _p_rgb(v) -> tuple[float, float, float]:
    what = "must be a number or a list of 3 numbers (RGB)"
    if _as_list(v) is None:
        if _is_bool(v) or not isinstance(v, numbers.Real):
            raise _Bad(f"{what}, not {_type_name(v)}")
        f = _p_number(v)
        return (f, f, f)
    items = _as_list(v)
    if len(items) != 3:
        raise _Bad(f"{what}, not a list of {len(items)}")
    try:
        return _p_vec3(v)
    except _Bad as e:
        raise _Bad(f"{e.args[0]} (RGB)") from None


def _largest_coordinate() -> float:
    """The largest magnitude of a position or a radius: squared distances between two
    such points must stay finite in the working float type (float32: 4.6e18)."""
    return math.sqrt(float(np.finfo(_working()).max)) / 4


def _coordinates(parse):
    """``parse`` (of a number, a point or points) checked against
    :func:`_largest_coordinate`."""
    def check(v):
        out = parse(v)
        flat = np.ravel(out)
        if np.abs(flat).max(initial=0.0) > _largest_coordinate():
            raise _Bad(f"must lie within +-{_largest_coordinate():.3g} (squared distances "
                       f"overflow {_working().name} beyond)")
        return out
    return check


def _p_points3(v) -> tuple[tuple[float, ...], ...]:
    what = "must be a list of 3 points, each a list of 3 numbers"
    items = _as_list(v)
    if items is None or len(items) != 3:
        raise _Bad(what)
    out = []
    for i, p in enumerate(items):
        try:
            out.append(_p_vec3(p))
        except _Bad as e:
            raise _Bad(f"{what}; point {i} {e.args[0]}") from None
    return tuple(out)


def _type_name(v) -> str:
    if _is_bool(v):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, numbers.Integral):
        return "an integer"
    if isinstance(v, numbers.Real):
        return "a number"
    if isinstance(v, list | tuple | np.ndarray):
        return "a list"
    if isinstance(v, Mapping):
        return "a table"
    return f"a {type(v).__name__}"


# --------------------------------------------------------------------------------------
# Vector helpers (plain Python floats, so conversions are deterministic)
# --------------------------------------------------------------------------------------


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a, b):
    return (
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a):
    return math.sqrt(_dot(a, a))


def _too_short(a) -> bool:
    """True if ``a``, rounded to the working float type, has no component of normal size
    (see :func:`_working`): a zero direction there."""
    return max(abs(x) for x in _rounded(a)) < _smallest()


def _short_note() -> str:
    return (f"zero in {_working().name} (no component of at least {_smallest():.3g} in "
            "magnitude)")


def _unit_scaled(a):
    """``a`` divided by its largest ``|component|`` (not zero)."""
    m = max(abs(x) for x in a)
    return tuple(x / m for x in a)


def _parallel(a, b) -> bool:
    """True if ``a`` or ``b`` is zero (or too short to normalise) or they are
    (anti)parallel."""
    if _too_short(a) or _too_short(b):
        return True
    # (each divided by its largest component first, as the renderer does: the squared
    # lengths of a float64 scene's up = [0, 1e-200, 0] or [0, 1e200, 0] had under- or
    # overflowed, and such an up, or plane points 1e-100 apart, had read as parallel)
    a, b = _unit_scaled(a), _unit_scaled(b)
    na, nb = _norm(a), _norm(b)
    # (and the renderer's own floor: the camera's right vector normalises a cross product
    # of unit vectors, which counts as zero below TINY = 1e-12; in float64 an up 1e-13
    # rad off the view had passed and rendered one constant colour, a review)
    tolerance = max(PARALLEL_EPS * float(np.finfo(_working()).eps), 2.0 * TINY)
    return _norm(_cross(a, b)) <= tolerance * na * nb


def camera_problem(eye, target, up, fov_y) -> tuple[str, str] | None:
    """``(key, reason)`` for the first camera value :func:`load_scene` refuses (``target``
    at the eye, ``up`` zero or parallel to the view, ``fov_y`` outside (0, 180)), or
    ``None``; the values are sequences of Python floats."""
    if tuple(target) == tuple(eye):
        return "target", f"must differ from eye = {_fmt(eye)}"
    forward = _sub(_rounded(target), _rounded(eye))
    if _too_short(forward):
        return "target", (f"is too close to eye = {_fmt(eye)}: target - eye = {_fmt(forward)}"
                          f" is {_short_note()}")
    if _parallel(forward, up):
        return "up", f"must be non-zero and not parallel to target - eye = {_fmt(forward)}"
    if not 0.0 < fov_y < 180.0 or not _rounded([fov_y])[0] < 180.0:
        # (a float32 scene file's fov_y = 179.999999 is 180 there: tan(fov_y / 2) < 0)
        return "fov_y", f"must be in (0, 180){_as_working(fov_y)}"
    if not _positive(fov_y):
        return "fov_y", _positive_note(fov_y)
    return None


# --------------------------------------------------------------------------------------
# The reader
# --------------------------------------------------------------------------------------


class _Reader:
    def __init__(self, source: str, build: bool = True):
        self.source = source
        self.build = build

    def make(self, cls, *args, **kw):
        """``cls(*args, **kw)``; when only checking (``build`` false: no arrays made, ~4x
        faster), just the material names the object tables refer to."""
        return cls(*args, **kw) if self.build else types.SimpleNamespace(names=kw.get("names"))

    # -- errors ------------------------------------------------------------------------

    def error(self, table: str | None, message: str, key: str | None = None) -> SceneError:
        where = f"{self.source}: {table}" if table else f"{self.source}:"
        return SceneError(f"{where} {message}", source=self.source, table=table, key=key)

    def bad(self, table: str, key: str, value, reason: str) -> SceneError:
        return self.error(table, f"{_key(key)} = {_fmt(value)}: {reason}", key=key)

    # -- table checks ------------------------------------------------------------------

    def check_keys(
        self,
        table: str,
        data: Mapping,
        allowed: tuple[str, ...],
        required: tuple[str, ...] = (),
        what: str = "unknown key",
    ) -> None:
        for k, v in data.items():
            if k not in allowed:
                raise self.bad(table, k, v, f"{what} (allowed: {', '.join(allowed)})")
        for k in required:
            if k not in data:
                raise self.error(
                    table, f"{k} missing (required keys: {', '.join(required)})", key=k
                )

    def get(self, table: str, data: Mapping, key: str, parse, default=None):
        if key not in data:
            return default
        value = _plain(data[key])
        try:
            return parse(value)
        except _Bad as e:
            raise self.bad(table, key, value, e.args[0]) from None

    def check(self, table, data, key, ok: bool, reason: str) -> None:
        if not ok:
            raise self.bad(table, key, data[key], reason)

    def table(self, data: Mapping, name: str) -> Mapping | None:
        if name not in data:
            return None
        value = data[name]
        if not isinstance(value, Mapping):
            raise self.bad_top(name, value, f"must be a table ([{name}])")
        return value

    def array_of_tables(self, data: Mapping, name: str) -> list[Mapping]:
        if name not in data:
            return []
        value = data[name]
        items = _as_list(value)
        if items is None or not all(isinstance(x, Mapping) for x in items):
            raise self.bad_top(name, value, f"must be an array of tables ([[{name}]])")
        return items

    def bad_top(self, name, value, reason) -> SceneError:
        return self.error(None, f"{_key(name)} = {_fmt(value)}: {reason}", key=name)

    # -- range checks --------------------------------------------------------------------

    def in_unit(self, table, data, key, rgb):
        self.check(table, data, key, all(0.0 <= x <= 1.0 for x in rgb), "must be in [0, 1]")

    def nonneg(self, table, data, key, values):
        self.check(table, data, key, all(x >= 0.0 for x in values), "must be >= 0")

    # -- sections ------------------------------------------------------------------------

    def scene(self, data) -> Scene:
        if not isinstance(data, Mapping):
            raise self.error(None, f"a scene must be a table (a dict), not {_type_name(data)}")
        for k, v in data.items():
            if k not in TOP_LEVEL_KEYS:
                if isinstance(v, Mapping):
                    label = f"[{_key(k)}]: unknown table"
                elif _as_list(v) is not None and v and all(isinstance(x, Mapping) for x in v):
                    label = f"[[{_key(k)}]]: unknown table"
                else:
                    label = f"{_key(k)} = {_fmt(v)}: unknown top-level key"
                raise self.error(None, f"{label} (allowed: {', '.join(TOP_LEVEL_KEYS)})", key=k)
        camera = self.camera(data)
        options = self.render(data)
        materials = self.materials(data)
        spheres = self.spheres(data, materials.names)
        planes = self.planes(data, materials.names)
        lights = self.lights(data)
        return self.make(Scene, camera, materials, spheres, planes, lights, options)

    def camera(self, data) -> Camera:
        t = "[camera]"
        c = self.table(data, "camera")
        if c is None:
            raise self.error(t, f"missing (required keys: {', '.join(CAMERA_KEYS)})")
        self.check_keys(t, c, CAMERA_KEYS, CAMERA_KEYS)
        eye = self.get(t, c, "eye", _coordinates(_p_vec3))
        target = self.get(t, c, "target", _coordinates(_p_vec3))
        up = self.get(t, c, "up", _p_vec3)
        fov_y = self.get(t, c, "fov_y", _p_number)
        width = self.get(t, c, "width", _p_int)
        height = self.get(t, c, "height", _p_int)
        problem = camera_problem(eye, target, up, fov_y)
        if problem is not None:
            raise self.bad(t, problem[0], c[problem[0]], problem[1])
        for key, n in (("width", width), ("height", height)):
            self.check(t, c, key, n >= 1, "must be a positive integer")
            self.check(t, c, key, n <= MAX_SIZE, TOO_LARGE)
        return self.make(Camera, eye, target, up, fov_y, width, height)

    def render(self, data) -> RenderOptions:
        t = "[render]"
        r = self.table(data, "render")
        if r is None:
            return self.make(RenderOptions)
        self.check_keys(t, r, RENDER_KEYS)
        model = self.get(t, r, "model", _p_str, "phong")
        if "model" in r:
            self.check(
                t,
                r,
                "model",
                model in SHADING_MODELS,
                "must be one of " + ", ".join(json.dumps(m) for m in SHADING_MODELS),
            )
        samples = self.get(t, r, "samples", _p_int, 1)
        if "samples" in r:
            self.check(t, r, "samples", samples >= 1, "must be an integer >= 1")
            self.check(t, r, "samples", samples <= MAX_SIZE, TOO_LARGE)
        background = self.get(t, r, "background", _p_rgb, _ZERO3)
        global_ambient = self.get(t, r, "global_ambient", _p_rgb, _ZERO3)
        for key, rgb in (("background", background), ("global_ambient", global_ambient)):
            if key in r:
                self.nonneg(t, r, key, rgb)
        return self.make(
            RenderOptions,
            background=background,
            global_ambient=global_ambient,
            model=model,
            clamp=self.get(t, r, "clamp", _p_bool, True),
            shadows=self.get(t, r, "shadows", _p_bool, False),
            samples=samples,
            ambient_attenuation=self.get(t, r, "ambient_attenuation", _p_bool, False),
        )

    def materials(self, data) -> Materials:
        ms = self.table(data, "materials")
        names: list[str] = []
        rows: dict[str, list] = {k: [] for k in MATERIAL_KEYS}
        for name, m in (ms or {}).items():
            if not isinstance(name, str):  # (a dict's key; had been a bare TypeError)
                raise self.error("[materials]", f"{_fmt(name)}: a material name must be a "
                                 f"string, not {_type_name(name)}", key=name)
            if not isinstance(m, Mapping):
                raise self.error(
                    "[materials]",
                    f"{_key(name)} = {_fmt(m)}: must be a table ([materials.{_key(name)}])",
                    key=name,
                )
            if not valid_material_name(name):
                raise self.error(f"[materials.{_key(name)}]",
                                 f"invalid material name: it {MATERIAL_NAME_RULE}")
            t = f"[materials.{_key(name)}]"
            self.check_keys(t, m, MATERIAL_KEYS, MATERIAL_REQUIRED)
            for key in ("ka", "kd", "ks"):
                rgb = self.get(t, m, key, _p_rgb)
                self.in_unit(t, m, key, rgb)
                rows[key].append(rgb)
            alpha = self.get(t, m, "alpha", _p_number)
            self.check(t, m, "alpha", _positive(alpha), _positive_note(alpha))
            rows["alpha"].append(alpha)
            ke = self.get(t, m, "ke", _p_rgb, _ZERO3)
            if "ke" in m:
                self.nonneg(t, m, "ke", ke)
            rows["ke"].append(ke)
            names.append(name)
        n = len(names)
        return self.make(
            Materials,
            ka=np.array(rows["ka"], dtype=np.float64).reshape(n, 3),
            kd=np.array(rows["kd"], dtype=np.float64).reshape(n, 3),
            ks=np.array(rows["ks"], dtype=np.float64).reshape(n, 3),
            alpha=np.array(rows["alpha"], dtype=np.float64).reshape(n),
            ke=np.array(rows["ke"], dtype=np.float64).reshape(n, 3),
            names=tuple(names),
        )

    def material_ref(self, t: str, d: Mapping, names: tuple[str, ...]) -> int:
        name = self.get(t, d, "material", _p_str)
        if name not in names:
            defined = ", ".join(sorted(names)) if names else "none"
            raise self.bad(t, "material", name, f"no such material (defined: {defined})")
        return names.index(name)

    def spheres(self, data, names) -> Spheres:
        centers, radii, mats = [], [], []
        for i, s in enumerate(self.array_of_tables(data, "spheres")):
            t = f"[[spheres]] #{i}"
            self.check_keys(t, s, SPHERE_KEYS, SPHERE_KEYS)
            centers.append(self.get(t, s, "center", _coordinates(_p_vec3)))
            radius = self.get(t, s, "radius", _coordinates(_p_number))
            self.check(t, s, "radius", radius > 0.0, "must be > 0")
            # (as the working float type holds it: 1.00000001e-6 is 1e-6 in float32)
            self.check(t, s, "radius", _rounded([radius])[0] > SMALLEST_RADIUS,
                       f"must be > {SMALLEST_RADIUS:g}{_as_working(radius)}: every ray misses "
                       f"a smaller sphere (a discriminant r^2 below {DISC_EPSILON:g} counts "
                       f"as grazing); scale the scene up")
            radii.append(radius)
            mats.append(self.material_ref(t, s, names))
        n = len(mats)
        return self.make(
            Spheres,
            np.array(centers, dtype=np.float64).reshape(n, 3),
            np.array(radii, dtype=np.float64).reshape(n),
            mats,
        )

    def planes(self, data, names) -> Planes:
        eqs, mats = [], []
        for i, p in enumerate(self.array_of_tables(data, "planes")):
            t = f"[[planes]] #{i}"
            self.check_keys(t, p, PLANE_KEYS, ("material",))
            eqs.append(self.plane_equation(t, p))
            mats.append(self.material_ref(t, p, names))
        n = len(mats)
        return self.make(Planes, np.array(eqs, dtype=np.float64).reshape(n, 4), mats)

    def plane_equation(self, t: str, p: Mapping) -> tuple[float, float, float, float]:
        forms = [k for k in ("equation", "points", "point", "normal") if k in p]
        one_of = "give exactly one of equation, points, or point + normal"
        if not forms:
            raise self.error(t, f"no plane given: {one_of}")
        if forms == ["point"] or forms == ["normal"]:
            k = forms[0]
            other = "normal" if k == "point" else "point"
            raise self.bad(t, k, p[k], f"needs {other} as well ({one_of})")
        if len(forms) > 1 and forms != ["point", "normal"]:
            raise self.error(t, f"{one_of} (got {', '.join(forms)})")
        if forms == ["equation"]:
            eq = self.get(t, p, "equation", _p_vec4)
            self.check(t, p, "equation", any(x != 0.0 for x in eq[:3]),
                       "(a, b, c) must not be all zero")
            self.check(t, p, "equation", not _too_short(eq[:3]), f"(a, b, c) is {_short_note()}")
            # the renderer divides the equation by its largest |a|, |b|, |c| (Planes.rescaled):
            # d beyond the float type there had loaded, and the plane rendered as none
            # (equation = [0, 1e-30, 0, 1e10] in float32: a black image)
            r = _rounded(eq)
            s = max(abs(x) for x in r[:3])
            self.check(t, p, "equation", _in_range(r[3] / s),
                       f"d / max(|a|, |b|, |c|) = {r[3] / s:.3g} must lie {_range_note()} "
                       f"(the renderer divides the equation by the largest of |a|, |b|, |c|)")
            return eq
        if forms == ["points"]:
            p0, p1, p2 = self.get(t, p, "points", _coordinates(_p_points3))
            e1, e2 = _sub(p1, p0), _sub(p2, p0)
            self.check(
                t,
                p,
                "points",
                not _parallel(e1, e2),
                "the three points are collinear (they span no plane)",
            )
            n = _cross(e1, e2)
            self.check(t, p, "points", not _too_short(n),
                       f"the three points are too close together: cross(p1 - p0, p2 - p0) = "
                       f"{_fmt(n)} is {_short_note()}")
        else:
            point = self.get(t, p, "point", _coordinates(_p_vec3))
            n = self.get(t, p, "normal", _p_vec3)
            self.check(t, p, "normal", any(x != 0.0 for x in n), "must not be zero")
            self.check(t, p, "normal", not _too_short(n), f"is {_short_note()}")
            p0 = point
        eq = (n[0], n[1], n[2], -_dot(n, p0))
        if not all(_in_range(x) for x in eq):
            # (the derived d = -n . p0 had become inf in float32: the file loaded, and the
            # plane rendered as no such plane)
            key = "points" if forms == ["points"] else "normal"
            s = max(abs(x) for x in n)
            unit = [x / s for x in n]  # (d from it: -n . p0 itself may overflow float64)
            raise self.bad(t, key, p[key],
                           f"the plane's equation [a, b, c, d] = {_fmt(eq)} does not lie "
                           f"{_range_note()}; give the plane as equation = "
                           f"{_fmt(unit + [-_dot(unit, p0)])} (the same plane)")
        return eq

    def lights(self, data) -> Lights:
        kinds: list[str] = []
        cols: dict[str, list] = {
            k: []
            for k in (
                "position",
                "direction",
                "ambient",
                "diffuse",
                "specular",
                "attenuation",
                "cutoff",
                "exponent",
                "smooth",
            )
        }
        for i, d in enumerate(self.array_of_tables(data, "lights")):
            t0 = f"[[lights]] #{i}"
            if "type" not in d:
                raise self.error(
                    t0,
                    f"type missing (required keys: type; one of {', '.join(LIGHT_KINDS)})",
                    key="type",
                )
            kind = self.get(t0, d, "type", _p_str)
            self.check(
                t0,
                d,
                "type",
                kind in LIGHT_KINDS,
                "must be one of " + ", ".join(json.dumps(k) for k in LIGHT_KINDS),
            )
            t = f"{t0} ({kind})"
            allowed = LIGHT_KEYS[kind]
            for k, v in d.items():
                if k not in allowed:
                    a_kind = f"{'an' if kind[0] in 'aeiou' else 'a'} {kind} light"
                    what = f"not used by {a_kind}" if k in _ALL_LIGHT_KEYS else "unknown key"
                    raise self.bad(t, k, v, f"{what} (allowed for {a_kind}: {', '.join(allowed)})")
            self.check_keys(t, d, allowed, LIGHT_REQUIRED[kind])

            for key in ("ambient", "diffuse", "specular"):
                rgb = self.get(t, d, key, _p_rgb, _ZERO3)
                if key in d:
                    self.nonneg(t, d, key, rgb)
                cols[key].append(rgb)
            cols["position"].append(self.get(t, d, "position", _coordinates(_p_vec3), _ZERO3))
            direction = self.get(t, d, "direction", _p_vec3, _ZERO3)
            if "direction" in d:
                self.check(t, d, "direction", any(x != 0.0 for x in direction), "must not be zero")
                self.check(t, d, "direction", not _too_short(direction), f"is {_short_note()}")
            cols["direction"].append(direction)
            att = self.get(t, d, "attenuation", _p_vec3, _DEFAULT_ATTENUATION)
            if "attenuation" in d:
                self.nonneg(t, d, "attenuation", att)
                self.check(t, d, "attenuation", any(x != 0.0 for x in att), "must not be all zero")
                self.check(t, d, "attenuation", any(_positive(x) for x in att),
                           f"must not be all zero as {_working().name} (one at least "
                           f"{_smallest():.3g})")
            cols["attenuation"].append(att)
            cutoff = self.get(t, d, "cutoff", _p_number, _DEFAULT_CUTOFF)
            if "cutoff" in d:
                self.check(t, d, "cutoff", 0.0 < cutoff <= 90.0, "must be in (0, 90]")
                self.check(t, d, "cutoff", _positive(cutoff), _positive_note(cutoff))
            cols["cutoff"].append(cutoff)
            exponent = self.get(t, d, "exponent", _p_number, 0.0)
            if "exponent" in d:
                self.check(t, d, "exponent", exponent >= 0.0, "must be >= 0")
            cols["exponent"].append(exponent)
            smooth = self.get(t, d, "smooth", _p_number, 0.0)
            if "smooth" in d:
                self.check(
                    t,
                    d,
                    "smooth",
                    0.0 <= smooth <= cutoff,
                    f"must be in [0, cutoff] = [0, {_num(cutoff)}]",
                )
            cols["smooth"].append(smooth)
            kinds.append(kind)
        n = len(kinds)
        shapes = {"cutoff": (n,), "exponent": (n,), "smooth": (n,)}
        arrays = {
            k: np.array(v, dtype=np.float64).reshape(shapes.get(k, (n, 3))) for k, v in cols.items()
        }
        return self.make(Lights, tuple(kinds), **arrays)


# --------------------------------------------------------------------------------------
# Public reading API
# --------------------------------------------------------------------------------------


def scene_from_dict(data: Mapping, source: str = "<dict>") -> Scene:
    """Validate a scene dictionary (the parsed TOML document) and build the ``Scene``.

    Vectors may be lists, tuples or NumPy arrays. Raises :class:`SceneError` (naming
    ``source``, the table, the key and the value) on any problem; see the module docstring
    for the schema.
    """
    return _vouched(_Reader(source).scene(data))


#: The scenes the reader returned or :func:`check_loadable` passed last, tagged with the
#: float type they were checked for (x64 switched off, a float64 scene's 1e39 is beyond
#: float32's range).
_LOADABLE = Remembered(64)


def _vouched(scene: Scene) -> Scene:
    _LOADABLE.remember(scene, _working())
    return scene


def check_loadable(scene: Scene, source: str = "the scene", text: str | None = None) -> None:
    """The :class:`SceneError` that :func:`load_scene` raises reading the file of ``scene``
    (:func:`scene_to_dict`, or ``text``), if any: the values the constructors do not check (a
    radius <= 0, alpha <= 0, ka > 1, attenuation all zero, ...). ~1 ms, once per scene:
    scenes read by the loader and scenes that passed are remembered."""
    checked_for = _LOADABLE.tag(scene)  # (not None: np.dtype(None) is float64)
    if text is None and checked_for is not None and checked_for == _working():
        return  # (a text is always read: a scene the loader returned need not load again,
        # its float32 fov_y 179.999999 is 180.0 in the file written)
    data = scene_to_dict(scene) if text is None else read_toml(text)
    _Reader(source, build=False).scene(data)
    _vouched(scene)


def loads_scene(text: str, source: str = "<string>") -> Scene:
    """Parse a scene from TOML text; ``source`` names it in error messages."""
    if not isinstance(text, str):
        raise TypeError(f"loads_scene takes TOML text (a str), not {type(text).__name__} "
                        f"(load_scene reads a file)")
    try:
        data = read_toml(text)
    except ValueError as e:
        raise SceneError(f"{source}: {e}", source=source) from None
    return scene_from_dict(data, source=source)


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a scene file (TOML). Errors name the file as given in ``path``."""
    source = os.fspath(path)
    try:
        raw = Path(source).read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{source}: no such file", source=source) from None
    except IsADirectoryError:
        raise SceneError(f"{source}: is a directory, not a scene file", source=source) from None
    except OSError as e:
        raise SceneError(f"{source}: cannot read: {e.strerror or e}", source=source) from e
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"{source}: not UTF-8 text ({e})", source=source) from None
    return loads_scene(text, source=source)


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def shortest_floats(a) -> np.ndarray:
    """``a`` as float64 with, for a narrower float type (float32), each value's shortest
    decimal form in that type: 0.1 in float32 is written 0.1, not its float64 widening
    0.10000000149011612 (the same float32 value when read back in float32)."""
    arr = np.asarray(a)
    if np.issubdtype(arr.dtype, np.floating) and arr.dtype.itemsize < 8:
        # (format_float_scientific: str() follows np.set_printoptions)
        return np.array([float(np.format_float_scientific(x, unique=True))
                         for x in arr.reshape(-1)]).reshape(arr.shape)
    return np.asarray(arr, dtype=np.float64)


def _floats(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def _scalar(a) -> float:
    return float(np.asarray(a, dtype=np.float64))


def _rgb_out(a) -> float | list[float]:
    v = _floats(a)
    # repr comparison keeps -0.0 and 0.0 apart, so the round trip stays bit-exact.
    return v[0] if repr(v[0]) == repr(v[1]) == repr(v[2]) else v


def _all_zero(a) -> bool:
    return all(repr(x) == "0.0" for x in _floats(a))


def scene_to_dict(scene: Scene, short_floats: bool = False) -> dict:
    """The scene as a TOML-ready dictionary of plain Python values (the inverse of
    :func:`scene_from_dict`).

    Floats are Python floats, exact copies of the leaves (float32 ones widened to float64:
    0.1 in float32 is 0.10000000149011612, the value a float64 program reads back); with
    ``short_floats``, float32 leaves become their shortest decimal forms
    (:func:`shortest_floats`: 0.1, the same float32 value when read in float32), as fitted
    scenes are written. Planes are
    written as ``equation`` (the model keeps only equations); RGB values with three equal
    channels become a scalar; each light gets only the keys its type uses; ``[render]`` is
    complete; ``ke`` is omitted where it is zero; empty object lists are omitted.
    """
    scene = checked_scene(scene)
    # (host arrays: indexing JAX arrays, one dispatch each, had taken 2.3 ms a scene)
    scene = jax.tree_util.tree_map(
        lambda x: (shortest_floats(x) if short_floats else np.asarray(x))
        if eqx.is_inexact_array(x) else x, scene)
    cam = scene.camera
    opts = scene.options
    out: dict[str, Any] = {
        "camera": {
            "eye": _floats(cam.eye),
            "target": _floats(cam.target),
            "up": _floats(cam.up),
            "fov_y": _scalar(cam.fov_y),
            "width": int(cam.width),
            "height": int(cam.height),
        },
        "render": {
            "model": opts.model,
            "clamp": bool(opts.clamp),
            "shadows": bool(opts.shadows),
            "samples": int(opts.samples),
            "background": _rgb_out(opts.background),
            "global_ambient": _rgb_out(opts.global_ambient),
            "ambient_attenuation": bool(opts.ambient_attenuation),
        },
    }
    m = scene.materials
    names = m.names
    if names:
        mats: dict[str, Any] = {}
        for i, name in enumerate(names):
            entry: dict[str, Any] = {
                "ka": _rgb_out(m.ka[i]),
                "kd": _rgb_out(m.kd[i]),
                "ks": _rgb_out(m.ks[i]),
                "alpha": _scalar(m.alpha[i]),
            }
            if not _all_zero(m.ke[i]):
                entry["ke"] = _rgb_out(m.ke[i])
            mats[name] = entry
        out["materials"] = mats
    sp = scene.spheres
    if len(sp):
        out["spheres"] = [
            {
                "center": _floats(sp.center[i]),
                "radius": _scalar(sp.radius[i]),
                "material": names[mi],
            }
            for i, mi in enumerate(sp.material)
        ]
    pl = scene.planes
    if len(pl):
        out["planes"] = [
            {"equation": _floats(pl.equation[i]), "material": names[mi]}
            for i, mi in enumerate(pl.material)
        ]
    L = scene.lights
    if len(L):
        lights = []
        for i, kind in enumerate(L.kind):
            if kind not in LIGHT_KEYS:
                raise ValueError(f"lights.{i}: unknown light kind {kind!r}")
            values = {
                "type": kind,
                "position": _floats(L.position[i]),
                "direction": _floats(L.direction[i]),
                "cutoff": _scalar(L.cutoff[i]),
                "exponent": _scalar(L.exponent[i]),
                "smooth": _scalar(L.smooth[i]),
                "ambient": _rgb_out(L.ambient[i]),
                "diffuse": _rgb_out(L.diffuse[i]),
                "specular": _rgb_out(L.specular[i]),
                "attenuation": _floats(L.attenuation[i]),
            }
            lights.append({k: values[k] for k in LIGHT_KEYS[kind]})
        out["lights"] = lights
    return out


_HEADER = "# diffphong scene (planes are stored and written as equations a x + b y + c z + d = 0)\n"

# tomli_w writes every array one item per line; numeric arrays are joined onto one line.
_NUMERIC_ARRAY = re.compile(r"\[\n((?:[ ]*[-+0-9.eEinfa]+,\n)+)[ ]*\]")


def _join_array(match: re.Match) -> str:
    items = [line.strip().rstrip(",") for line in match.group(1).splitlines()]
    return "[" + ", ".join(items) + "]"


def dumps_scene(scene: Scene, short_floats: bool = False) -> str:
    """The scene as TOML text; ``loads_scene(dumps_scene(s))`` reproduces every leaf exactly
    (with ``short_floats``, float32 leaves in their shortest decimal forms: exactly when
    read in float32, see :func:`scene_to_dict`).

    Planes are written in ``equation`` form (see :func:`scene_to_dict`). The values are not
    re-validated: a scene holding, say, ``ka = 1.2`` is written, and reading it back fails.
    """
    text = tomli_w.dumps(scene_to_dict(scene, short_floats))
    return _HEADER + _NUMERIC_ARRAY.sub(_join_array, text)


def save_scene(scene: Scene, path: str | os.PathLike, overwrite: bool = False,
               short_floats: bool = False) -> None:
    """Write the scene to ``path`` as TOML (see :func:`dumps_scene`, and its
    ``short_floats``).

    An existing file is refused (``FileExistsError``) unless ``overwrite`` is true, and so
    are a directory (``IsADirectoryError``) and a missing parent directory
    (``FileNotFoundError``; see :func:`diffphong._files.check_output`). The file is
    written atomically: to a temporary
    file in the same directory, then renamed over ``path``, so a reader never sees a
    partial file and a failure leaves none behind. A scene that :func:`load_scene` would
    refuse (a radius <= 0, alpha <= 0, a NaN: values the constructors do not check) is a
    :class:`SceneError` naming the table, the key and the value, and nothing is written
    (such files had been written, and could not be read back).
    """
    if isinstance(scene, str | os.PathLike) and isinstance(path, Scene):
        raise TypeError("save_scene(scene, path): the arguments are the other way round "
                        "(the scene first)")
    text = dumps_scene(scene, short_floats)
    try:
        check_loadable(scene, text=text)
    except SceneError as e:
        raise SceneError(f"{path}: not written: {e} (load_scene would refuse the file)",
                         source=os.fspath(path), table=e.table, key=e.key) from None
    write_atomic(path, text.encode("utf-8"), overwrite)
