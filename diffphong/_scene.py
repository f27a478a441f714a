"""The scene as an immutable pytree.

Every float value of a scene is an array leaf (and so differentiable); everything that
changes the structure of the traced program (image size, light kinds, which material each
object uses, render switches) is a static field. Objects of one kind are stored together
(struct-of-arrays): all sphere centres in one ``(n, 3)`` array, all planes in one ``(n, 4)``
array of plane equations, so that one scene structure always traces to one program.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import weakref
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._safe import scale_free

LightKind = Literal["ambient", "point", "directional", "spot"]
LIGHT_KINDS: tuple[str, ...] = ("ambient", "point", "directional", "spot")
SHADING_MODELS: tuple[str, ...] = ("phong", "blinn-phong")


#: What a material name may not be (it appears in parameter names such as
#: ``materials.<name>.kd[r]``, which are listed with commas).
MATERIAL_NAME_RULE = ('must be non-empty, must not contain ".", ",", "[" or "]" and must '
                      'not start or end with white space (names appear in parameter names '
                      'such as materials.<name>.kd[r], listed with commas)')


def valid_material_name(name: str) -> bool:
    """Whether ``name`` can be a material's name (:data:`MATERIAL_NAME_RULE`)."""
    return bool(name) and not any(c in name for c in ".,[]") and name == name.strip()


def _f(x, shape=None, name: str = "value") -> Array:
    """A float array leaf in JAX's default float dtype (float32 unless x64 is on); a value
    that is not numbers, or does not broadcast to ``shape``, is a ``ValueError`` naming
    ``name`` (it had been JAX's "Incompatible shapes for broadcasting")."""
    try:
        a = jnp.asarray(x, dtype=jnp.result_type(float))
        if shape is not None:
            a = jnp.broadcast_to(a, shape)
    except (TypeError, ValueError):
        shown = repr(x)
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        what = f"numbers of shape {shape} (or broadcasting to it)" if shape is not None \
            else "numbers"
        raise ValueError(f"{name} = {shown}: must be {what}") from None
    return a


def _whole(name: str, v, least: int, what: str) -> int:
    """``v`` as an integer >= ``least`` (an integral number of any type, not a bool or a
    string), else a ``ValueError`` naming ``name``, the value and ``what`` it must be."""
    try:
        ok = not isinstance(v, bool | str) and float(v).is_integer() and int(v) >= least
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} = {shown(v)}: must be {what}")
    return int(v)


#: The largest image side and sample count: pixel and sample coordinates are computed in
#: the working float type, exact in float32 up to 2^24.
MAX_SIZE = 1 << 24
TOO_LARGE = f"must be at most {MAX_SIZE} (2^24: pixel coordinates are exact in float32 up to there)"


def _size(name: str, v) -> int:
    n = _whole(name, v, 1, "an integer >= 1")
    if n > MAX_SIZE:
        raise ValueError(f"{name} = {shown(v)}: {TOO_LARGE}")
    return n


def _switch(name: str, v) -> bool:
    """A render switch: True or False, or a 0-d bool array that is not traced
    (``bool("false")`` had silently been True)."""
    concrete_bool = (getattr(v, "dtype", None) == np.bool_ and np.ndim(v) == 0
                     and not isinstance(v, jax.core.Tracer))
    if not (isinstance(v, bool | np.bool_) or concrete_bool):
        raise ValueError(f"{name} = {shown(v)}: must be True or False (a static switch: it "
                         f"chooses the compiled program)")
    return bool(v)


def _sequence(name: str, v):
    """``v`` if it is a sequence (of indices, names or kinds) rather than one value: a
    bare number had been "object of type 'int' has no len()"."""
    if isinstance(v, str | bytes) or not hasattr(v, "__len__") or np.ndim(v) == 0:
        raise ValueError(f"{name} = {v!r:.60}: must be a sequence, one entry per object "
                         f"(one: [{v!r:.40}])")
    return v


def _indices(name: str, material) -> tuple[int, ...]:
    """Material indices; that they name a material is checked by :class:`Scene`, which
    knows the materials."""
    return tuple(_whole(f"{name}.material[{k}]", i, 0, "a material index (an integer >= 0)")
                 for k, i in enumerate(material))


class Camera(eqx.Module):
    """Pinhole camera (SPEC section 1). ``width`` and ``height`` are static."""

    eye: Float[Array, "3"]
    target: Float[Array, "3"]
    up: Float[Array, "3"]
    fov_y: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(self, eye, target, up, fov_y, width, height):
        self.eye = _f(eye, (3,), "camera.eye")
        self.target = _f(target, (3,), "camera.target")
        self.up = _f(up, (3,), "camera.up")
        self.fov_y = _f(fov_y, (), "camera.fov_y")
        self.width = _size("camera.width", width)
        self.height = _size("camera.height", height)


class Materials(eqx.Module):
    """Named materials, one row each. ``names`` is static."""

    ka: Float[Array, "m 3"]
    kd: Float[Array, "m 3"]
    ks: Float[Array, "m 3"]
    alpha: Float[Array, " m"]
    ke: Float[Array, "m 3"]
    names: tuple[str, ...] = eqx.field(static=True)

    def __init__(self, ka, kd, ks, alpha, ke, names):
        if isinstance(names, str):  # (tuple("red") had made materials r, e and d)
            raise ValueError(f"materials.names = {names!r}: must be a sequence of names, not "
                             f"one string")
        m = len(names)
        self.ka = _f(ka, (m, 3), "materials.ka")
        self.kd = _f(kd, (m, 3), "materials.kd")
        self.ks = _f(ks, (m, 3), "materials.ks")
        self.alpha = _f(alpha, (m,), "materials.alpha")
        self.ke = _f(ke, (m, 3), "materials.ke")
        self.names = tuple(names)
        seen = set()
        for k, name in enumerate(self.names):
            if not isinstance(name, str):
                raise ValueError(f"materials.names[{k}] = {name!r}: must be a string")
            if not valid_material_name(name):
                raise ValueError(f"materials.names[{k}] = {name!r}: {MATERIAL_NAME_RULE}")
            if name in seen:
                raise ValueError(f"materials.names[{k}] = {name!r}: named twice")
            seen.add(name)

    def index(self, name: str) -> int:
        """The index of the material called ``name`` (a ``ValueError`` naming the
        materials if there is none)."""
        if name not in self.names:
            raise ValueError(f"no material named {name!r:.60} (the scene has "
                             f"{', '.join(map(repr, self.names)) or 'none'})")
        return self.names.index(name)


class Spheres(eqx.Module):
    """All spheres: centres ``(n, 3)``, radii ``(n,)``, static material indices."""

    center: Float[Array, "n 3"]
    radius: Float[Array, " n"]
    material: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, center, radius, material):
        n = len(_sequence("spheres.material", material))
        zero = jnp.result_type(float)
        self.center = _f(center, (n, 3), "spheres.center") if n else jnp.zeros((0, 3), zero)
        self.radius = _f(radius, (n,), "spheres.radius") if n else jnp.zeros((0,), zero)
        self.material = _indices("spheres", material)

    def __len__(self) -> int:
        return len(self.material)


class Planes(eqx.Module):
    """All (infinite) planes as equations ``a x + b y + c z + d = 0``, shape ``(n, 4)``.

    The three file forms (equation, three points, point + normal) are converted to an
    equation when the scene file is read, with the orientation each form implies; the
    normal is ``(a, b, c) / |(a, b, c)|``.
    """

    equation: Float[Array, "n 4"]
    material: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, equation, material):
        n = len(_sequence("planes.material", material))
        self.equation = (_f(equation, (n, 4), "planes.equation") if n
                         else jnp.zeros((0, 4), jnp.result_type(float)))
        self.material = _indices("planes", material)

    def __len__(self) -> int:
        return len(self.material)

    def rescaled(self) -> Planes:
        """The same planes, each equation divided by its largest ``|a|, |b|, |c|``.

        What the renderer intersects and shades: an equation and any multiple of it are
        one plane, but ``(a, b, c)``'s squared length, which the renderer's normalisation
        and its thresholds see, would under- or overflow for coefficients far from 1
        (float32: ``1e-15`` or ``1e20`` rendered the plane black or not at all). The
        derivative is exact: the render does not change along the equation's own
        direction, so the scale's derivative drops out of the chain rule.
        """
        e = self.equation
        s = jnp.maximum(jnp.maximum(jnp.abs(e[:, 0]), jnp.abs(e[:, 1])), jnp.abs(e[:, 2]))
        return eqx.tree_at(lambda p: p.equation, self, scale_free(e, s[:, None]))


class Lights(eqx.Module):
    """All lights, one row each, in file order; ``kind`` (static) says which fields matter.

    Fields a kind does not use hold their defaults: zeros (the position of a directional
    light, for example), except ``cutoff`` 90, ``attenuation`` ``[0, 0, 1]``. Attenuation
    ``[a, b, c]`` is ``1 / (a + b q + c q^2)``; ``cutoff`` and ``smooth`` are in degrees.
    """

    position: Float[Array, "l 3"]
    direction: Float[Array, "l 3"]
    ambient: Float[Array, "l 3"]
    diffuse: Float[Array, "l 3"]
    specular: Float[Array, "l 3"]
    attenuation: Float[Array, "l 3"]
    cutoff: Float[Array, " l"]
    exponent: Float[Array, " l"]
    smooth: Float[Array, " l"]
    kind: tuple[str, ...] = eqx.field(static=True)

    def __init__(
        self,
        kind,
        position=None,
        direction=None,
        ambient=None,
        diffuse=None,
        specular=None,
        attenuation=None,
        cutoff=None,
        exponent=None,
        smooth=None,
    ):
        if isinstance(kind, str):  # (tuple("point") had been five kinds, 'p' the first)
            raise ValueError(f"lights.kind = {kind!r}: must be a sequence of kinds, one per "
                             f"light, not a string (one light: [{kind!r}])")
        n = len(kind)

        def arr(x, shape, default, name):
            if x is None:
                return jnp.full(shape, default, jnp.result_type(float))
            if n == 0:
                return jnp.zeros(shape, jnp.result_type(float))
            return _f(x, shape, f"lights.{name}")

        self.kind = tuple(kind)
        for k, name in enumerate(self.kind):
            if name not in LIGHT_KINDS:
                raise ValueError(f"lights.kind[{k}] = {name!r}: must be one of "
                                 f"{', '.join(LIGHT_KINDS)}")
        self.position = arr(position, (n, 3), 0.0, "position")
        self.direction = arr(direction, (n, 3), 0.0, "direction")
        self.ambient = arr(ambient, (n, 3), 0.0, "ambient")
        self.diffuse = arr(diffuse, (n, 3), 0.0, "diffuse")
        self.specular = arr(specular, (n, 3), 0.0, "specular")
        if attenuation is None:
            attenuation = np.tile([0.0, 0.0, 1.0], (n, 1)) if n else None
        self.attenuation = arr(attenuation, (n, 3), 0.0, "attenuation")
        self.cutoff = arr(cutoff, (n,), 90.0, "cutoff")
        self.exponent = arr(exponent, (n,), 0.0, "exponent")
        self.smooth = arr(smooth, (n,), 0.0, "smooth")

    def __len__(self) -> int:
        return len(self.kind)


class RenderOptions(eqx.Module):
    """Render switches (static) and the two colour values of ``[render]`` (leaves)."""

    background: Float[Array, "3"]
    global_ambient: Float[Array, "3"]
    model: str = eqx.field(static=True, default="phong")
    clamp: bool = eqx.field(static=True, default=True)
    shadows: bool = eqx.field(static=True, default=False)
    samples: int = eqx.field(static=True, default=1)
    ambient_attenuation: bool = eqx.field(static=True, default=False)

    def __init__(
        self,
        background=(0.0, 0.0, 0.0),
        global_ambient=(0.0, 0.0, 0.0),
        model="phong",
        clamp=True,
        shadows=False,
        samples=1,
        ambient_attenuation=False,
    ):
        if model not in SHADING_MODELS:
            raise ValueError(f"render.model = {model!r}: must be one of {SHADING_MODELS}")
        self.background = _f(background, (3,), "render.background")
        self.global_ambient = _f(global_ambient, (3,), "render.global_ambient")
        self.model = model
        self.clamp = _switch("render.clamp", clamp)
        self.shadows = _switch("render.shadows", shadows)
        self.samples = _size("render.samples", samples)
        self.ambient_attenuation = _switch("render.ambient_attenuation", ambient_attenuation)


class Scene(eqx.Module):
    """A whole scene: camera, materials, spheres, planes, lights and render options."""

    camera: Camera
    materials: Materials
    spheres: Spheres
    planes: Planes
    lights: Lights
    options: RenderOptions

    def __check_init__(self):
        for field, kind in (("camera", Camera), ("materials", Materials), ("spheres", Spheres),
                            ("planes", Planes), ("lights", Lights), ("options", RenderOptions)):
            v = getattr(self, field)
            if not isinstance(v, kind):  # (None had been an AttributeError)
                raise ValueError(f"scene.{field} = {v!r:.60}: must be a diffphong."
                                 f"{kind.__name__}")
        names = self.materials.names
        for group in ("spheres", "planes"):
            for k, i in enumerate(getattr(self, group).material):
                if i >= len(names):
                    raise ValueError(
                        f"{group}.material[{k}] = {i}: no such material (the scene has "
                        f"{len(names)}: {', '.join(map(repr, names)) or 'none'})")

    def replace_options(self, **changes) -> Scene:
        """A copy of the scene with some render switches changed (``samples=4``...)."""
        o = self.options
        kw = dict(
            background=o.background,
            global_ambient=o.global_ambient,
            model=o.model,
            clamp=o.clamp,
            shadows=o.shadows,
            samples=o.samples,
            ambient_attenuation=o.ambient_attenuation,
        )
        kw.update(changes)
        new = RenderOptions(**kw)
        # in the scene's float type (the constructor's is JAX's default: a float32 scene
        # under jax_enable_x64 had got float64 colours, and renders, from a switch)
        new = eqx.tree_at(lambda r: (r.background, r.global_ambient), new,
                          (new.background.astype(o.background.dtype),
                           new.global_ambient.astype(o.global_ambient.dtype)))
        return eqx.tree_at(lambda s: s.options, self, new)

    def replace_camera(self, **changes) -> Scene:
        """A copy of the scene with some camera values changed (``width=32, height=32``,
        ``eye=[0, 2, 5]``: another view or size of the same scene; the width and height are
        static, so ``eqx.tree_at`` cannot set them). New values take the scene's float
        type."""
        c = self.camera
        kw = dict(eye=c.eye, target=c.target, up=c.up, fov_y=c.fov_y, width=c.width,
                  height=c.height)
        unknown = sorted(set(changes) - set(kw))
        if unknown:
            raise TypeError(f"replace_camera: unknown camera value(s) {', '.join(unknown)} "
                            f"(valid: {', '.join(kw)})")
        kw.update(changes)
        new = Camera(**kw)
        new = eqx.tree_at(lambda q: (q.eye, q.target, q.up, q.fov_y), new,
                          tuple(getattr(new, k).astype(getattr(c, k).dtype)
                                for k in ("eye", "target", "up", "fov_y")))
        return eqx.tree_at(lambda s: s.camera, self, new)

    def astype(self, dtype) -> Scene:
        """The same scene with every float leaf cast to ``dtype`` (float32 or float64)."""
        if _dtype_or_none(dtype) not in FLOAT_TYPES:
            # (float16 had rendered NaN pixels and an integer type a black image, silently)
            raise TypeError(f"Scene.astype({getattr(dtype, '__name__', dtype)!s}): scenes are "
                            f"float32 or float64 (float16's range does not hold squared "
                            f"distances, and integers are no colours)")
        return jax.tree_util.tree_map(
            lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, self
        )


def structure_difference(a: Scene, b: Scene) -> str | None:
    """The first static field (``eqx.field(static=True)``: image size, material names and
    assignments, light kinds, render switches) in which two scenes differ (``"options.model
    = 'phong' against 'blinn-phong'"``), or None: scenes that agree on all of them have one
    pytree structure and compile to one program."""
    for part in dataclasses.fields(Scene):
        pa, pb = getattr(a, part.name), getattr(b, part.name)
        for f in dataclasses.fields(pa):
            if f.metadata.get("static") and getattr(pa, f.name) != getattr(pb, f.name):
                return (f"{part.name}.{f.name} = {getattr(pa, f.name)!r} against "
                        f"{getattr(pb, f.name)!r}")
    return None


def stacked_size(scene: Scene) -> int | None:
    """The leading axis's length of a stacked batch of scenes (``data_synth.stack_scenes``,
    ``Dataset.load_batch``), whose ``camera.eye`` is ``(n, 3)``; ``None`` for one scene."""
    shape = np.shape(scene.camera.eye)
    return int(shape[0]) if len(shape) == 2 else None


#: What to do with a stacked batch where one scene is needed (:func:`require_scene`).
ONE_OF_STACKED = ("take one with data_synth.index_scene(scene, i), or map over them with "
                  "eqx.filter_vmap")


def require_scene(value, what: str = "scene", stacked: str = ONE_OF_STACKED) -> None:
    """A ``TypeError`` naming ``what`` and the type given, unless ``value`` is a
    :class:`Scene` (a scene file's path, for one, is read by ``load_scene``); a
    ``ValueError`` for a stacked batch of scenes, with the advice ``stacked`` (NumPy's or
    JAX's broadcasting errors from inside the render had said nothing of the batch)."""
    if not isinstance(value, Scene):
        hint = (" (diffphong.load_scene reads a scene file)"
                if isinstance(value, str | bytes | os.PathLike) else "")
        raise TypeError(f"{what} must be a diffphong.Scene, not {type(value).__name__} "
                        f"{shown(value)}{hint}")
    n = stacked_size(value)
    if n is not None:
        raise ValueError(f"{what} is a stacked batch of {n} scenes (its camera.eye has shape "
                         f"{np.shape(value.camera.eye)}, not (3,)): {stacked}")


def require_part(value, cls, name: str, source: str | None = None) -> None:
    """A ``TypeError`` naming ``name`` unless ``value`` is a ``cls``; ``source``: where one
    comes from (default ``scene.<name>``)."""
    if not isinstance(value, cls):
        raise TypeError(f"{name} must be a diffphong.{cls.__name__} "
                        f"({source or f'scene.{name}'}), not {type(value).__name__}")


def shown(value) -> str:
    """``repr(value)``, cut at 60 characters; a numpy scalar as its Python value
    (``np.int64(0)`` reads ``0``, as it had while colour-science's legacy printing mode
    was left on)."""
    r = repr(value.item() if isinstance(value, np.generic) else value)
    return r if len(r) <= 60 else r[:57] + "..."


#: Each part of a scene (``camera``, ``materials``, ...) and its class.
_PARTS = {f.name: f.type if isinstance(f.type, type) else globals()[f.type]
          for f in dataclasses.fields(Scene)}

#: Every (part, field) of a scene that holds values, in the order of its leaves.
_FIELDS = tuple((part, f.name) for part, cls in _PARTS.items()
                for f in dataclasses.fields(cls) if not f.metadata.get("static"))


#: The float types a scene's values may have.
FLOAT_TYPES = (np.dtype(np.float32), np.dtype(np.float64))


def _dtype_or_none(dtype):
    try:
        return np.dtype(dtype)
    except TypeError:
        return None


@functools.cache
def _dims(cls, name: str) -> tuple[str, ...] | None:
    """Field ``name``'s dimensions from its annotation (``Float[Array, "m 3"]``), or None."""
    f = next((f for f in dataclasses.fields(cls) if f.name == name), None)
    match = re.fullmatch(r"""Float\[Array, ["']([^"']*)["']\]""", str(getattr(f, "type", "")))
    return None if match is None else tuple(match.group(1).split())


class Remembered:
    """The last ``size`` objects given to :meth:`remember`, by id, each with a tag (a weak
    reference tells an object from a later one at the same address): for checks of
    immutable scenes that need not be made twice."""

    def __init__(self, size: int):
        self.size, self.items = size, {}

    def tag(self, obj):
        """The tag ``obj`` was remembered with, or ``None``."""
        seen = self.items.get(id(obj))
        return seen[1] if seen is not None and seen[0]() is obj else None

    def remember(self, obj, tag) -> None:
        try:
            while len(self.items) >= self.size:
                self.items.pop(next(iter(self.items)), None)
        except (RuntimeError, StopIteration):  # (another thread's change: no matter)
            pass
        self.items[id(obj)] = (weakref.ref(obj), tag)


#: The scenes :func:`checked_scene` passed last, tagged with whether their camera was
#: checked, so that rendering one scene again costs no check.
_CHECKED = Remembered(16)


@functools.lru_cache(maxsize=64)
def _shapes(materials: int, spheres: int, planes: int, lights: int) -> tuple:
    """The shapes of a scene's leaves, in order, for these counts."""
    count = {"materials": materials, "spheres": spheres, "planes": planes, "lights": lights}
    return tuple(tuple(int(d) if d.isdigit() else count.get(p, 0)
                       for d in _dims(_PARTS[p], n) or ())
                 for p, n in _FIELDS)


def checked_scene(value, what: str = "scene", stacked: str = ONE_OF_STACKED,
                  camera: bool = False) -> Scene:
    """``value`` after :func:`require_scene`, its values checked: each an array of float32
    or float64 of the shape its field has (``materials.kd``: one row of three per
    material). A value set as a Python number or list (``eqx.tree_at(..., 45.0)``) or an
    integer array is converted to the scene's float type; float16 and other types, and
    wrong shapes, are errors naming the field (they had failed deep inside the render, or
    rendered NaN or black). ``camera``: the camera's values too, as :func:`load_scene`
    checks them, where they are not traced (a target at the eye had rendered black, an
    ``up`` parallel to the view or a ``fov_y`` of 0 or 200 an image of no such camera):
    a ``ValueError`` naming the value."""
    seen = _CHECKED.tag(value)
    if seen is True or (seen is False and not camera):
        return value  # (checked before: scenes are immutable)
    require_scene(value, what, stacked)
    leaves = jax.tree_util.tree_leaves(value)
    shapes = _shapes(len(value.materials.names), len(value.spheres.material),
                     len(value.planes.material), len(value.lights.kind))
    as_given = len(leaves) == len(shapes) and all(
        isinstance(x, jax.Array | np.ndarray) and x.dtype in FLOAT_TYPES and x.shape == want
        for x, want in zip(leaves, shapes))
    if not as_given:
        value = _converted(value, leaves, shapes, what)
    # (also under a gradient or jit of other values only: the camera is concrete there)
    if camera and not any(isinstance(x, jax.core.Tracer)
                          for x in jax.tree_util.tree_leaves(value.camera)):
        _check_camera(value.camera, what)
    if as_given and not any(isinstance(x, jax.core.Tracer) for x in leaves):
        _CHECKED.remember(value, camera)
    return value


def _converted(value: Scene, leaves, shapes, what: str) -> Scene:
    """``value`` with Python numbers, lists and integer arrays converted to its float type
    (see :func:`checked_scene`); other types and wrong shapes are errors naming the field."""
    types = [x.dtype for x in leaves
             if isinstance(x, jax.Array | np.ndarray) and x.dtype in FLOAT_TYPES]
    dtype = np.result_type(*types) if types else np.dtype(jnp.zeros(()).dtype)
    changes = {}
    for (p, n), want in zip(_FIELDS, shapes):
        v = getattr(getattr(value, p), n)
        field = f"{what}'s {p}.{n}" if " " in what else f"{what}.{p}.{n}"
        if isinstance(v, jax.Array | np.ndarray) and v.dtype in FLOAT_TYPES:
            x = v
        elif isinstance(v, jax.Array | np.ndarray) and (
                np.issubdtype(v.dtype, np.inexact) or not np.issubdtype(v.dtype, np.number)):
            raise TypeError(f"{field} has dtype {v.dtype}: a scene's values are float32 or "
                            f"float64 (Scene.astype(jnp.float32))")
        else:
            try:
                x = np.asarray(v, dtype)
            except (TypeError, ValueError):
                raise TypeError(f"{field} = {shown(v)}: must be an array of numbers")
            changes[(p, n)] = x
        if np.shape(x) != want:
            raise ValueError(f"{field} has shape {np.shape(x)}, not {want}")
    for (p, n), x in changes.items():
        value = eqx.tree_at(lambda s, p=p, n=n: getattr(getattr(s, p), n), value,
                            jnp.asarray(x))
    return value


def _check_camera(c: Camera, what: str) -> None:
    """A ``ValueError`` naming the first of the camera's values that :func:`load_scene`
    refuses (see :func:`checked_scene`)."""
    from ._scene_io import _fmt, camera_problem, working_as  # (that module imports this one)

    values = {k: np.asarray(getattr(c, k), np.float64).tolist()
              for k in ("eye", "target", "up", "fov_y")}
    # in the float type it renders in (a float32 camera under x64: float32's limits)
    dtype = np.result_type(*(np.asarray(getattr(c, k)).dtype
                             for k in ("eye", "target", "up", "fov_y")))
    with working_as(jax.dtypes.canonicalize_dtype(dtype)):
        problem = camera_problem(**values)
    if problem is not None:
        key, reason = problem
        field = f"{what}'s camera.{key}" if " " in what else f"{what}.camera.{key}"
        raise ValueError(f"{field} = {_fmt(values[key])}: {reason}")
