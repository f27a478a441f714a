"""The synthesis configuration: a TOML file parsed into frozen dataclasses.

Every table and key is optional; what is left out takes the default below. A *range* is
``[lo, hi]`` (sampled uniformly, or log-uniformly where said) or a single number (fixed);
``lo > hi`` is an error. *RGB* is a number (grey) or three numbers. Unknown keys, empty
ranges, values out of their domain and negative noise parameters raise :class:`ConfigError`
naming the key and the value, e.g. ``spheres.radius = [0.8, 0.2]: empty range (lo > hi)``.

``[image]``
    ``width = 64``, ``height = 64``, ``samples = 1`` (s x s box filter), ``model = "phong"``
    (or ``"blinn-phong"``), ``shadows = false``, ``clamp = true``, ``background = 0``
    (RGB), ``global_ambient = 0.05`` (RGB).
``[camera]``
    ``eye = [0, 1.5, 5]``, ``target = [0, 0.5, 0]``, ``up = [0, 1, 0]``, ``fov_y = 45``;
    ``eye_jitter = [0.5, 0.3, 0.5]`` and ``target_jitter = 0``: each sample moves the eye
    (target) by ``uniform(-j, j)`` per axis.
``[spheres]``
    ``count = 3`` (the same in every sample, so that all samples share one structure and
    can be rendered and fitted as one batch), ``radius = [0.3, 0.7]``, centres with
    ``x = [-1.8, 1.8]``, ``z = [-1.5, 1.0]``; the lowest point of each sphere is
    ``lift = 0`` (a range >= 0) above the plane, so spheres rest on (or float over) the
    floor and never cut it; ``min_gap = 0.02``: the least distance between two spheres'
    surfaces. Positions are drawn by rejection sampling, one sphere after another, and the
    spheres are then put in a random order (so that no index is favoured; the radii of
    a dense configuration come out below uniform, as the larger spheres fit less often).
``[plane]``
    The floor ``y = height`` (``height = 0``) with a fixed material: ``ka = 0.1``,
    ``kd = 0.5``, ``ks = 0.05`` (RGB), ``alpha = 8``.
``[materials]``
    Priors of the sphere materials (material ``m<i>`` belongs to sphere ``i``):
    ``ka = [0, 0.15]`` and ``ks = [0.1, 0.8]`` (grey), ``alpha = [4, 128]``
    (log-uniform); ``kd`` is drawn in HSV, ``hue = [0, 1]`` (fraction of a turn),
    ``saturation = [0.3, 1]``, ``value = [0.4, 0.9]``, and converted to RGB with
    colour-science.
``[[lights]]``
    The list of lights (a file that gives any replaces the default list). Every light has
    ``kind`` (``"point"``, ``"directional"``, ``"spot"`` or ``"ambient"``) and a required
    ``intensity`` range: the diffuse and specular intensity (the ambient intensity of an
    ``"ambient"`` light), times ``colour = 1`` (RGB). All but ``"ambient"`` take
    ``ambient = 0`` (a range: the light's own ambient term). ``"point"`` and ``"spot"``:
    position uniform in the box ``position_min = [-3, 3, 1]`` .. ``position_max =
    [3, 6, 5]``, ``attenuation = [0, 0, 1]``. ``"directional"``: ``direction = [0, -1, 0]``
    (the way the light travels) jittered uniformly within a cone of half-angle ``cone = 0``
    degrees. ``"spot"``: aimed at ``aim`` (default: the camera target) jittered within
    ``cone``, ``cutoff = [25, 35]`` degrees, ``exponent = [0, 4]``, ``smooth = 0``
    (degrees, at most the lowest cutoff). Default: a point light with ``intensity = [15,
    40]`` and a directional light ``direction = [-1, -1, -0.5]``, ``cone = 25``,
    ``intensity = [0.1, 0.4]``.
``[noise]``
    The sensor model, see :class:`~data_synth.SensorModel`: ``exposure = 1``,
    ``photons = 1000`` (0: no shot noise), ``read_sigma = 0.002``, ``clip = true``,
    ``bits = 8`` (8/16: PNG; 0: float EXR).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import os
from typing import Any

import numpy as np
import tomli_w

from diffphong._scene import LIGHT_KINDS, MAX_SIZE, SHADING_MODELS
from diffphong._scene_io import SMALLEST_RADIUS, _parallel, float_or_inf, read_toml

from ._errors import LARGEST, ConfigError, show
from ._noise import SensorModel

Range = tuple[float, float]
Vec3 = tuple[float, float, float]


# --------------------------------------------------------------------------------------
# Validators (all raise ConfigError naming "<section>.<key> = <value>")
# --------------------------------------------------------------------------------------


def _fail(where: str, key: str, value: Any, reason: str) -> ConfigError:
    return ConfigError(f"{where}.{key} = {show(value)}: {reason}")


def _magnitude(where, key, v, xs) -> None:
    if max(abs(x) for x in xs) > LARGEST:
        raise _fail(where, key, v, f"must lie within +-{LARGEST:.3g} (datasets render in "
                                   f"float32, where squared distances overflow beyond)")


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _float(where, key, v, x) -> float:
    """``float(x)`` (an element of the value ``v``); a TOML integer beyond any float is an
    error naming the key, not an OverflowError."""
    f = float_or_inf(x)
    if math.isinf(f) and isinstance(x, numbers.Integral):
        raise _fail(where, key, v, f"must lie within +-{LARGEST:.3g} (datasets render in "
                                   f"float32)")
    return f


def _num(where, key, v, lo=None, hi=None, lo_open=False) -> float:
    if not _is_number(v):
        raise _fail(where, key, v, "must be a number")
    x = _float(where, key, v, v)
    if not math.isfinite(x):
        raise _fail(where, key, v, "must be finite")
    if lo is not None and (x <= lo if lo_open else x < lo):
        raise _fail(where, key, v, f"must be {'>' if lo_open else '>='} {show(float(lo))}")
    if hi is not None and x > hi:  # (before the magnitude: fov_y = 1e30 is above 179)
        raise _fail(where, key, v, f"must be <= {show(float(hi))}")
    _magnitude(where, key, v, [x])
    return x


def _int(where, key, v, lo=None, hi=None) -> int:
    if not isinstance(v, numbers.Integral) or isinstance(v, bool):
        # (a float as written, 16.0: shown as TOML's 16 it had read "width = 16: must be
        # an integer", a review)
        shown = repr(float(v)) if _is_number(v) else show(v)
        raise ConfigError(f"{where}.{key} = {shown}: must be an integer")
    if lo is not None and v < lo:
        raise _fail(where, key, v, f"must be >= {lo}")
    if hi is not None and v > hi:
        raise _fail(where, key, v, f"must be <= {hi}")
    return int(v)


def _bool(where, key, v) -> bool:
    if not isinstance(v, bool):
        raise _fail(where, key, v, "must be true or false")
    return v


def _choice(where, key, v, options) -> str:
    if v not in options:
        raise _fail(where, key, v, f"must be one of {', '.join(map(show, options))}")
    return v


def _vec3(where, key, v, lo=None, scalar_ok=False) -> Vec3:
    # (messages show the value as written: a scalar, not its expansion to three)
    xs = [v, v, v] if scalar_ok and _is_number(v) else v
    if not isinstance(xs, list | tuple) or len(xs) != 3 or not all(map(_is_number, xs)):
        what = "a number or a list of three numbers" if scalar_ok else "a list of three numbers"
        raise _fail(where, key, v, f"must be {what}")
    out = tuple(_float(where, key, v, x) for x in xs)
    if not all(map(math.isfinite, out)):
        raise _fail(where, key, v, "must be finite")
    _magnitude(where, key, v, out)
    if lo is not None and min(out) < lo:
        what = "must be" if _is_number(v) else "every component must be"
        raise _fail(where, key, v, f"{what} >= {show(float(lo))}")
    return out  # type: ignore[return-value]


def _rgb(where, key, v, lo=0.0, hi=None) -> Vec3:
    out = _vec3(where, key, v, lo=lo, scalar_ok=True)
    if hi is not None and max(out) > hi:
        what = "must be" if _is_number(v) else "every component must be"
        raise _fail(where, key, v, f"{what} <= {show(float(hi))}")
    return out


def _range(where, key, v, lo=None, hi=None, lo_open=False) -> Range:
    """A ``[lo, hi]`` pair, or a number meaning ``[x, x]``."""
    xs = [v, v] if _is_number(v) else v
    if not isinstance(xs, list | tuple) or len(xs) != 2 or not all(map(_is_number, xs)):
        raise _fail(where, key, v, "must be a range [lo, hi] or a number")
    a, b = _float(where, key, v, xs[0]), _float(where, key, v, xs[1])
    if not (math.isfinite(a) and math.isfinite(b)):
        raise _fail(where, key, v, "must be finite")
    _magnitude(where, key, v, (a, b))
    if a > b:
        raise _fail(where, key, v, "empty range (lo > hi)")
    if lo is not None and (a <= lo if lo_open else a < lo):
        raise _fail(where, key, v, f"must lie {'above' if lo_open else 'at or above'} {lo:g}")
    if hi is not None and b > hi:
        raise _fail(where, key, v, f"must lie at or below {hi:g}")
    return (a, b)


def _set(obj, name, value) -> None:
    object.__setattr__(obj, name, value)


def _check_keys(where: str, data: dict, valid) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{where} = {show(data)}: must be a table")
    for key in data:
        if key not in valid:
            raise ConfigError(
                f"{where}.{key} = {show(data[key])}: unknown key (valid: {', '.join(valid)})"
            )


def _listify(v):
    if isinstance(v, tuple | list):
        return [_listify(x) for x in v]
    return v


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ImageConfig:
    """``[image]``: size and render switches of every sample."""

    width: int = 64
    height: int = 64
    samples: int = 1
    model: str = "phong"
    shadows: bool = False
    clamp: bool = True
    background: Vec3 = (0.0, 0.0, 0.0)
    global_ambient: Vec3 = (0.05, 0.05, 0.05)

    def __post_init__(self):
        w = "image"
        _set(self, "width", _int(w, "width", self.width, lo=1, hi=MAX_SIZE))
        _set(self, "height", _int(w, "height", self.height, lo=1, hi=MAX_SIZE))
        _set(self, "samples", _int(w, "samples", self.samples, lo=1, hi=MAX_SIZE))
        _set(self, "model", _choice(w, "model", self.model, SHADING_MODELS))
        _set(self, "shadows", _bool(w, "shadows", self.shadows))
        _set(self, "clamp", _bool(w, "clamp", self.clamp))
        _set(self, "background", _rgb(w, "background", self.background))
        _set(self, "global_ambient", _rgb(w, "global_ambient", self.global_ambient))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: the base camera and its per-sample jitter."""

    eye: Vec3 = (0.0, 1.5, 5.0)
    target: Vec3 = (0.0, 0.5, 0.0)
    up: Vec3 = (0.0, 1.0, 0.0)
    fov_y: float = 45.0
    eye_jitter: Vec3 = (0.5, 0.3, 0.5)
    target_jitter: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self):
        w = "camera"
        _set(self, "eye", _vec3(w, "eye", self.eye))
        _set(self, "target", _vec3(w, "target", self.target))
        _set(self, "up", _vec3(w, "up", self.up))
        _set(self, "fov_y", _num(w, "fov_y", self.fov_y, lo=0.0, lo_open=True, hi=179.0))
        _set(self, "eye_jitter", _vec3(w, "eye_jitter", self.eye_jitter, 0.0, True))
        _set(self, "target_jitter", _vec3(w, "target_jitter", self.target_jitter, 0.0, True))
        if self.eye == self.target:
            raise _fail(w, "target", self.target, "must differ from camera.eye")
        forward = tuple(t - e for t, e in zip(self.target, self.eye))
        if _parallel(forward, self.up):
            raise _fail(w, "up", self.up, "must be non-zero and not parallel to "
                        "camera.target - camera.eye")


#: At most this many spheres per scene: every ray, and every shadow ray, tests every sphere,
#: so a dataset's render time grows with the count (README, "Scene size"; until 2026-12-24
#: the renderer unrolled its loop over objects and compilation grew faster than the count).
MAX_SPHERES = 256


def _packing_bound(sc: "SpheresConfig") -> int:
    """How many spheres could at most be placed, by volume: centres lie in the box of
    ``x``, ``z`` and ``y = floor + radius + lift``, any two at least ``2 rho`` apart
    (``rho = radius_lo + min_gap / 2``), so the balls of radius ``rho`` about them are
    disjoint and lie in that box grown by ``rho`` on every side."""
    rho = sc.radius[0] + sc.min_gap / 2
    dy = (sc.radius[1] - sc.radius[0]) + (sc.lift[1] - sc.lift[0])
    box = math.prod(side + 2 * rho for side in (sc.x[1] - sc.x[0], dy, sc.z[1] - sc.z[0]))
    return math.floor(box / (4 / 3 * math.pi * rho**3))


@dataclasses.dataclass(frozen=True)
class SpheresConfig:
    """``[spheres]``: how many spheres, their sizes and where they may stand."""

    count: int = 3
    radius: Range = (0.3, 0.7)
    x: Range = (-1.8, 1.8)
    z: Range = (-1.5, 1.0)
    lift: Range = (0.0, 0.0)
    min_gap: float = 0.02

    def __post_init__(self):
        w = "spheres"
        _set(self, "count", _int(w, "count", self.count, lo=1))
        if self.count > MAX_SPHERES:
            raise _fail(w, "count", self.count,
                        f"must be <= {MAX_SPHERES}: every ray and shadow ray tests every "
                        f"sphere, so the render time grows with the count")
        _set(self, "radius", _range(w, "radius", self.radius, lo=0.0, lo_open=True))
        if float(np.float32(self.radius[0])) <= SMALLEST_RADIUS:  # as datasets store it
            raise _fail(w, "radius", list(self.radius),
                        f"must lie above {SMALLEST_RADIUS:g} (in float32): every ray misses a "
                        f"smaller sphere")
        _set(self, "x", _range(w, "x", self.x))
        _set(self, "z", _range(w, "z", self.z))
        _set(self, "lift", _range(w, "lift", self.lift, lo=0.0))
        _set(self, "min_gap", _num(w, "min_gap", self.min_gap, lo=0.0))
        if self.count > (most := _packing_bound(self)):
            raise _fail(w, "count", self.count,
                        f"no more than {most} spheres of radius >= {show(self.radius[0])} with "
                        f"min_gap {show(self.min_gap)} fit in x {show(list(self.x))}, z "
                        f"{show(list(self.z))} (by volume, with lift {show(list(self.lift))}); "
                        f"widen spheres.x / spheres.z / spheres.lift, shrink spheres.radius "
                        f"or lower spheres.count")


@dataclasses.dataclass(frozen=True)
class PlaneConfig:
    """``[plane]``: the floor ``y = height`` and its (fixed) material."""

    height: float = 0.0
    ka: Vec3 = (0.1, 0.1, 0.1)
    kd: Vec3 = (0.5, 0.5, 0.5)
    ks: Vec3 = (0.05, 0.05, 0.05)
    alpha: float = 8.0

    def __post_init__(self):
        w = "plane"
        _set(self, "height", _num(w, "height", self.height))
        for key in ("ka", "kd", "ks"):
            _set(self, key, _rgb(w, key, getattr(self, key), lo=0.0, hi=1.0))
        _set(self, "alpha", _num(w, "alpha", self.alpha, lo=0.0, lo_open=True))


@dataclasses.dataclass(frozen=True)
class MaterialPrior:
    """``[materials]``: priors of the sphere materials (``kd`` drawn in HSV)."""

    ka: Range = (0.0, 0.15)
    ks: Range = (0.1, 0.8)
    alpha: Range = (4.0, 128.0)
    hue: Range = (0.0, 1.0)
    saturation: Range = (0.3, 1.0)
    value: Range = (0.4, 0.9)

    def __post_init__(self):
        w = "materials"
        for key in ("ka", "ks", "hue", "saturation", "value"):
            _set(self, key, _range(w, key, getattr(self, key), lo=0.0, hi=1.0))
        _set(self, "alpha", _range(w, "alpha", self.alpha, lo=0.0, lo_open=True))


#: The keys each kind of light takes (besides ``kind``).
LIGHT_KEYS: dict[str, tuple[str, ...]] = {
    "ambient": ("intensity", "colour"),
    "point": ("intensity", "ambient", "colour", "position_min", "position_max", "attenuation"),
    "directional": ("intensity", "ambient", "colour", "direction", "cone"),
    "spot": (
        "intensity",
        "ambient",
        "colour",
        "position_min",
        "position_max",
        "attenuation",
        "aim",
        "cone",
        "cutoff",
        "exponent",
        "smooth",
    ),
}


@dataclasses.dataclass(frozen=True)
class LightPrior:
    """One entry of ``[[lights]]``; only the fields of its ``kind`` matter."""

    kind: str
    intensity: Range
    ambient: Range = (0.0, 0.0)
    colour: Vec3 = (1.0, 1.0, 1.0)
    position_min: Vec3 = (-3.0, 3.0, 1.0)
    position_max: Vec3 = (3.0, 6.0, 5.0)
    attenuation: Vec3 = (0.0, 0.0, 1.0)
    direction: Vec3 = (0.0, -1.0, 0.0)
    cone: float = 0.0
    aim: Vec3 | None = None
    cutoff: Range = (25.0, 35.0)
    exponent: Range = (0.0, 4.0)
    smooth: float = 0.0

    def __post_init__(self):
        w = "lights"
        _set(self, "kind", _choice(w, "kind", self.kind, LIGHT_KINDS))
        _set(self, "intensity", _range(w, "intensity", self.intensity, lo=0.0))
        _set(self, "ambient", _range(w, "ambient", self.ambient, lo=0.0))
        _set(self, "colour", _rgb(w, "colour", self.colour))
        _set(self, "position_min", _vec3(w, "position_min", self.position_min))
        _set(self, "position_max", _vec3(w, "position_max", self.position_max))
        for axis, a, b in zip("xyz", self.position_min, self.position_max):
            if a > b:
                raise ConfigError(
                    f"lights.position_min = {show(self.position_min)}, position_max = "
                    f"{show(self.position_max)}: empty range in {axis} (lo > hi)"
                )
        att = _vec3(w, "attenuation", self.attenuation, lo=0.0)
        if not any(att):
            raise _fail(w, "attenuation", self.attenuation, "must not be all zero")
        _set(self, "attenuation", att)
        direction = _vec3(w, "direction", self.direction)
        if not any(direction):
            raise _fail(w, "direction", self.direction, "must be non-zero")
        _set(self, "direction", direction)
        _set(self, "cone", _num(w, "cone", self.cone, lo=0.0, hi=180.0))
        if self.aim is not None:
            _set(self, "aim", _vec3(w, "aim", self.aim))
        _set(self, "cutoff", _range(w, "cutoff", self.cutoff, lo=0.0, lo_open=True, hi=90.0))
        _set(self, "exponent", _range(w, "exponent", self.exponent, lo=0.0))
        _set(self, "smooth", _num(w, "smooth", self.smooth, lo=0.0, hi=self.cutoff[0]))

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"kind": self.kind}
        for key in LIGHT_KEYS[self.kind]:
            value = getattr(self, key)
            if value is not None:
                out[key] = _listify(value)
        return out

    @classmethod
    def from_dict(cls, data: dict, where: str = "lights") -> LightPrior:
        if not isinstance(data, dict):
            raise ConfigError(f"{where} = {show(data)}: must be a table")
        if "kind" not in data:
            raise ConfigError(f"{where}.kind: missing (one of {', '.join(LIGHT_KINDS)})")
        kind = _choice(where, "kind", data["kind"], LIGHT_KINDS)
        _check_keys(where, data, ("kind",) + LIGHT_KEYS[kind])
        if "intensity" not in data:
            raise ConfigError(f"{where}.intensity: missing (a range [lo, hi] or a number)")
        try:
            return cls(**data)
        except ConfigError as exc:
            msg = str(exc)
            raise ConfigError(where + msg[len("lights") :] if msg.startswith("lights") else msg)


def _default_lights() -> tuple[LightPrior, ...]:
    return (
        LightPrior(kind="point", intensity=(15.0, 40.0)),
        LightPrior(kind="directional", intensity=(0.1, 0.4), direction=(-1, -1, -0.5), cone=25),
    )


SECTIONS = ("image", "camera", "spheres", "plane", "materials", "lights", "noise")
_SECTION_TYPES = {
    "image": ImageConfig,
    "camera": CameraConfig,
    "spheres": SpheresConfig,
    "plane": PlaneConfig,
    "materials": MaterialPrior,
    "noise": SensorModel,
}


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """A whole synthesis configuration; ``SynthConfig()`` is the documented default.

    ``to_dict()`` / ``from_dict()`` convert to and from the TOML layout (``dumps()`` writes
    it); ``sha256`` identifies the configuration (of the canonical JSON of ``to_dict()``).
    """

    image: ImageConfig = dataclasses.field(default_factory=ImageConfig)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    spheres: SpheresConfig = dataclasses.field(default_factory=SpheresConfig)
    plane: PlaneConfig = dataclasses.field(default_factory=PlaneConfig)
    materials: MaterialPrior = dataclasses.field(default_factory=MaterialPrior)
    lights: tuple[LightPrior, ...] = dataclasses.field(default_factory=_default_lights)
    noise: SensorModel = dataclasses.field(default_factory=SensorModel)

    def __post_init__(self):
        for name, cls in _SECTION_TYPES.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name}: expected a {cls.__name__}")
        lights = tuple(self.lights)
        if not all(isinstance(light, LightPrior) for light in lights):
            raise ConfigError("lights: expected a sequence of LightPrior")
        if not lights:
            raise ConfigError("lights = []: give at least one light (or leave lights out for "
                              "the default ones); unlit scenes are black")
        _set(self, "lights", lights)

    def replace(self, **sections) -> SynthConfig:
        """A copy with some sections replaced, e.g. ``replace(image=ImageConfig(16, 16))``."""
        return dataclasses.replace(self, **sections)

    def to_dict(self) -> dict:
        out: dict[str, Any] = {}
        for name in SECTIONS:
            if name == "lights":
                out[name] = [light.to_dict() for light in self.lights]
            else:
                section = getattr(self, name)
                out[name] = {
                    f.name: _listify(getattr(section, f.name)) for f in dataclasses.fields(section)
                }
        return out

    @classmethod
    def from_dict(cls, data: dict) -> SynthConfig:
        if not isinstance(data, dict):
            raise ConfigError(f"configuration must be a table, got {show(data)}")
        for key in data:
            if key not in SECTIONS:
                raise ConfigError(
                    f"{key} = {show(data[key])}: unknown table (valid: {', '.join(SECTIONS)})"
                )
        kwargs: dict[str, Any] = {}
        for name, section_cls in _SECTION_TYPES.items():
            if name in data:
                table = data[name]
                valid = tuple(f.name for f in dataclasses.fields(section_cls))
                _check_keys(name, table, valid)
                kwargs[name] = section_cls(**table)
        if "lights" in data:
            lights = data["lights"]
            if not isinstance(lights, list):
                raise ConfigError(f"lights = {show(lights)}: must be an array of tables")
            kwargs["lights"] = tuple(
                LightPrior.from_dict(d, f"lights[{i}]") for i, d in enumerate(lights)
            )
        return cls(**kwargs)

    def dumps(self) -> str:
        """The configuration as TOML (every key, defaults included)."""
        return tomli_w.dumps(self.to_dict())

    @property
    def sha256(self) -> str:
        return config_digest(self.to_dict())


def config_digest(config: dict) -> str:
    """SHA-256 of a configuration's dict (:meth:`SynthConfig.to_dict`, or a manifest's
    ``config`` as written): the manifest's ``config_sha256``."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def loads_config(text: str, source: str = "<string>") -> SynthConfig:
    """Parse TOML text; errors are :class:`ConfigError` prefixed with ``source``."""
    try:
        data = read_toml(text)
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    try:
        return SynthConfig.from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_config(path: str | os.PathLike | None = None) -> SynthConfig:
    """Read a configuration file; ``None`` gives the defaults (``SynthConfig()``)."""
    if path is None:
        return SynthConfig()
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise ConfigError(f"{os.fspath(path)}: cannot read configuration: {exc.strerror}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{os.fspath(path)}: not UTF-8 text ({exc})") from None
    return loads_config(text, source=os.fspath(path))
