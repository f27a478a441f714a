"""Named free parameters (SPEC section 8) as a view onto the scene pytree.

A parameter name is a dotted path into the scene file (``materials.red.kd``,
``lights.0.position``). Many names select one row of a struct-of-arrays leaf (the ``kd``
of material ``red`` is row 0 of ``Materials.kd``), so the free set is held as a list of
:class:`ParamSpec` — leaf selector, row index, bounds — rather than a per-leaf mask; the
scene itself is never mutated: :meth:`ParamView.inject` returns a new scene with the free
values written in (``eqx.tree_at``), and everything else stays fixed.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from diffphong import Scene
from diffphong._scene_io import SMALLEST_RADIUS


class FitError(ValueError):
    """Bad input to a fit: names, targets, bounds. The message says what to change."""


RGB = ("r", "g", "b")
XYZ = ("x", "y", "z")


def _rounding(edge: float) -> float:
    """Two float32 spacings at ``edge`` (0 at an infinite one, or one beyond float32's
    range, whose spacing is NaN: such a box had refused every start, a review)."""
    if not (math.isfinite(edge) and abs(edge) <= float(np.finfo(np.float32).max)):
        return 0.0
    return 2.0 * float(np.spacing(np.float32(abs(edge))))


@dataclasses.dataclass(frozen=True)
class Bound:
    """``kind`` is one of ``unit`` ([0, 1]), ``scaled`` ((0, hi]), ``positive`` (> 0),
    ``nonneg`` (>= 0), ``box`` ([lo, hi]) or ``free`` (unbounded)."""

    kind: str
    lo: float = -math.inf
    hi: float = math.inf
    #: a ``scaled`` bound open at ``hi`` too: ``(0, hi)`` (a camera's fov_y of 180 is no
    #: camera, and render refuses it)
    open_hi: bool = False

    @property
    def closed(self) -> tuple[bool, bool]:
        """Whether each end is a value of the range (a fit or a profile may reach it)."""
        return (self.kind in ("unit", "nonneg", "box"),
                self.kind in ("unit", "box") or (self.kind == "scaled" and not self.open_hi))

    def contains(self, x: np.ndarray) -> bool:
        """Whether ``x`` is within the bound, a closed edge's float32 rounding included: a
        box edge such as 0.7 is not a float32 number, and a scene's (or a fitted) value on
        it had been refused as outside (0.699999988 < 0.7), so that a start on the edge,
        and a profile or refit of a fit ended there, failed (a review). Such values start
        ``NUDGE`` inside, as values on the edge do."""
        if self.kind == "free":
            return bool(np.all(np.isfinite(x)))
        x = np.asarray(x, np.float64)
        lo, hi = self.lo - _rounding(self.lo), self.hi + _rounding(self.hi)
        lo_ok = x >= lo if self.closed[0] else x > self.lo
        hi_ok = x < self.hi if self.open_hi else x <= hi
        return bool(np.all(lo_ok & hi_ok))

    def describe(self) -> str:
        return {
            "unit": "[0, 1]",
            "scaled": f"(0, {self.hi:g}{')' if self.open_hi else ']'}",
            "positive": f"({self.lo:g}, inf)",
            "nonneg": "[0, inf)",
            "box": f"[{self.lo:g}, {self.hi:g}]",
            "free": "(-inf, inf)",
        }[self.kind]


UNIT = Bound("unit", 0.0, 1.0)
NONNEG = Bound("nonneg", 0.0)
POSITIVE = Bound("positive", 0.0)
#: A sphere's radius: above the one every ray misses (scene files refuse it, so that a
#: fitted scene always loads; ``diffphong._scene_io.SMALLEST_RADIUS``).
RADIUS = Bound("positive", SMALLEST_RADIUS)
FREE = Bound("free")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One named free parameter: ``size`` scalars at ``leaf(scene)[index]``."""

    name: str
    leaf: Callable[[Scene], jnp.ndarray] = dataclasses.field(compare=False, repr=False)
    index: tuple
    labels: tuple[str, ...]
    bound: Bound
    per_channel: bool = False  # component "r"/"g"/"b" reaches only that colour channel
    #: the images depend on the value only up to a positive scale (a light's direction, a
    #: plane equation): its length is a gauge, held in the uncertainty analysis
    scale_free: bool = False

    @property
    def size(self) -> int:
        return len(self.labels)

    def channels(self) -> tuple[int, ...] | None:
        """The colour channel (0, 1, 2) each component reaches alone, or ``None`` when
        every component may reach every channel (positions, exponents, ...)."""
        return tuple(RGB.index(lab) for lab in self.labels) if self.per_channel else None

    def component_names(self) -> list[str]:
        if self.size == 1:
            return [self.name]
        return [f"{self.name}[{lab}]" for lab in self.labels]

    def get(self, scene: Scene) -> jnp.ndarray:
        return jnp.reshape(self.leaf(scene)[self.index], (self.size,))

    def set(self, scene: Scene, value) -> Scene:
        leaf = self.leaf(scene)
        v = jnp.reshape(value, leaf[self.index].shape).astype(leaf.dtype)
        return eqx.tree_at(self.leaf, scene, leaf.at[self.index].set(v))


def available_params(scene: Scene) -> list[ParamSpec]:
    """Every fittable parameter of ``scene``, in SPEC section 8 naming and file order."""
    specs: list[ParamSpec] = []
    add = specs.append
    for k, name in enumerate(scene.materials.names):
        p = f"materials.{name}"
        add(ParamSpec(f"{p}.ka", lambda s: s.materials.ka, (k,), RGB, UNIT, True))
        add(ParamSpec(f"{p}.kd", lambda s: s.materials.kd, (k,), RGB, UNIT, True))
        add(ParamSpec(f"{p}.ks", lambda s: s.materials.ks, (k,), RGB, UNIT, True))
        add(ParamSpec(f"{p}.alpha", lambda s: s.materials.alpha, (k,), ("",),
                      Bound("scaled", 0.0, 1000.0)))
        add(ParamSpec(f"{p}.ke", lambda s: s.materials.ke, (k,), RGB, NONNEG, True))
    L = scene.lights
    for i, kind in enumerate(L.kind):
        p = f"lights.{i}"
        if kind in ("point", "spot"):
            add(ParamSpec(f"{p}.position", lambda s: s.lights.position, (i,), XYZ, FREE))
        if kind in ("directional", "spot"):
            add(ParamSpec(f"{p}.direction", lambda s: s.lights.direction, (i,), XYZ, FREE,
                          scale_free=True))
        add(ParamSpec(f"{p}.ambient", lambda s: s.lights.ambient, (i,), RGB, NONNEG, True))
        if kind != "ambient":
            add(ParamSpec(f"{p}.diffuse", lambda s: s.lights.diffuse, (i,), RGB, NONNEG,
                          True))
            add(ParamSpec(f"{p}.specular", lambda s: s.lights.specular, (i,), RGB, NONNEG,
                          True))
        if kind in ("point", "spot"):
            add(ParamSpec(f"{p}.attenuation", lambda s: s.lights.attenuation, (i,),
                          ("a", "b", "c"), NONNEG))
        if kind == "spot":
            # (0, 90], and at least the spot's smooth band, which is not a parameter: a
            # fit had ended with cutoff 12.2 below smooth 20, a scene files refuse, whose
            # result could not be saved or fitted again; a review)
            smooth = float(np.asarray(L.smooth[i]))
            add(ParamSpec(f"{p}.cutoff", lambda s: s.lights.cutoff, (i,), ("",),
                          Bound("box", smooth, 90.0) if smooth > 0
                          else Bound("scaled", 0.0, 90.0)))
            add(ParamSpec(f"{p}.exponent", lambda s: s.lights.exponent, (i,), ("",), NONNEG))
    for i in range(len(scene.spheres)):
        add(ParamSpec(f"spheres.{i}.center", lambda s: s.spheres.center, (i,), XYZ, FREE))
        add(ParamSpec(f"spheres.{i}.radius", lambda s: s.spheres.radius, (i,), ("",), RADIUS))
    for i in range(len(scene.planes)):
        add(ParamSpec(f"planes.{i}.equation", lambda s: s.planes.equation, (i,),
                      ("a", "b", "c", "d"), FREE, scale_free=True))
    add(ParamSpec("camera.eye", lambda s: s.camera.eye, (), XYZ, FREE))
    add(ParamSpec("camera.target", lambda s: s.camera.target, (), XYZ, FREE))
    add(ParamSpec("camera.fov_y", lambda s: s.camera.fov_y, (), ("",),
                  Bound("scaled", 0.0, 180.0, open_hi=True)))
    add(ParamSpec("render.global_ambient", lambda s: s.options.global_ambient, (), RGB, NONNEG,
                  True))
    return specs


def split_component(name: str) -> tuple[str, str | None]:
    """``("materials.red.kd", "r")`` for ``materials.red.kd[r]``; ``(name, None)`` for a
    name without a component label."""
    if name.endswith("]") and "[" in name:
        base, _, label = name[:-1].rpartition("[")
        return base, label
    return name, None


def component(spec: ParamSpec, label: str) -> ParamSpec:
    """One component of a vector parameter as a parameter of its own (``kd[r]``: the
    other components stay as the scene has them)."""
    i = spec.labels.index(label)
    return dataclasses.replace(spec, name=f"{spec.name}[{label}]", index=spec.index + (i,),
                               labels=(label,), scale_free=False)


def _component_hits(n: str, avail: list[ParamSpec]) -> list[ParamSpec]:
    """``[component spec]`` for a name ``param[label]`` of an available vector
    parameter, ``[]`` when ``n`` is not of that form; a :class:`FitError` for a label the
    parameter does not have."""
    base, label = split_component(n)
    whole = [s for s in avail if s.name == base] if label is not None else []
    if not whole:
        return []
    spec = whole[0]
    if spec.size == 1 or label not in spec.labels:
        what = ("has one value: name it without a component" if spec.size == 1 else
                f"has the components {', '.join(spec.labels)} ({base}[{spec.labels[0]}], "
                f"...)")
        raise FitError(f"unknown component {n!r}: {base} {what}")
    return [component(spec, label)]


def resolve(scene: Scene, names: Sequence[str] | str,
            boxes: dict[str, tuple[float, float]] | None = None,
            available: list[ParamSpec] | None = None) -> list[ParamSpec]:
    """The specs named by ``names`` (exact names, prefixes, or one component of a vector
    parameter such as ``materials.red.kd[r]``), in file order, no duplicates.

    ``boxes`` maps parameter names to a ``(lo, hi)`` box within their bounds, which
    replaces them (extra starts are drawn uniformly in it).
    ``available``: ``available_params(scene)``, if the caller has it already.
    """
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(names)
    if not names:
        raise FitError("the free set is empty: name at least one parameter (e.g. --free "
                       "materials.<name>.kd)")
    avail = available_params(scene) if available is None else available
    chosen: list[ParamSpec] = []
    for n in names:
        hits = [s for s in avail if s.name == n or s.name.startswith(n + ".")]
        hits = hits or _component_hits(n, avail)
        if not hits:
            valid = [s.name for s in avail]
            close = difflib.get_close_matches(n, valid, n=3)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise FitError(f"unknown parameter name {n!r}.{hint} Valid names: "
                           + ", ".join(valid))
        for h in hits:
            if h not in chosen:
                chosen.append(h)
    whole = {s.name for s in chosen}
    for s in chosen:
        base, label = split_component(s.name)
        if label is not None and base in whole:
            raise FitError(f"{s.name} is a component of {base}, which is free already: "
                           f"name one or the other")
    order = {s.name: (i, 0) for i, s in enumerate(avail)}
    order.update({f"{s.name}[{lab}]": (i, j) for i, s in enumerate(avail)
                  for j, lab in enumerate(s.labels)})
    chosen.sort(key=lambda s: order[s.name])
    boxes = boxes or {}
    out = []
    for s in chosen:
        key = s.name if s.name in boxes else split_component(s.name)[0]  # kd[r]: kd's box
        if key in boxes:
            box = boxes[key]
            try:
                lo, hi = (float(x) for x in box)
            except (TypeError, ValueError):
                raise FitError(f"box for {s.name} = {box!r}: must be a pair (lo, hi) of "
                               f"numbers") from None
            if not lo < hi:
                raise FitError(f"box for {s.name}: lo = {lo} must be < hi = {hi}")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise FitError(f"box for {s.name} = ({lo}, {hi}): must be finite")
            b = s.bound
            if not b.lo <= lo < hi <= b.hi:
                raise FitError(f"box for {s.name} = ({lo:g}, {hi:g}): must lie within its "
                               f"bounds {b.describe()}")
            s = dataclasses.replace(s, bound=Bound("box", lo, hi))
        out.append(s)
    unknown_boxes = set(boxes) - {n for s in out for n in (s.name, split_component(s.name)[0])}
    if unknown_boxes:
        raise FitError(f"box given for parameters that are not free: {sorted(unknown_boxes)}")
    return out


class ParamView:
    """The free parameters of one or more scenes as one flat vector in natural units."""

    def __init__(self, specs: list[ParamSpec]):
        self.specs = list(specs)
        sizes = [s.size for s in self.specs]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.size = int(self.offsets[-1])

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.specs]

    def component_names(self) -> list[str]:
        return [c for s in self.specs for c in s.component_names()]

    def slices(self):
        for s, a, b in zip(self.specs, self.offsets[:-1], self.offsets[1:]):
            yield s, slice(int(a), int(b))

    def extract(self, scene: Scene) -> jnp.ndarray:
        return jnp.concatenate([s.get(scene) for s in self.specs])

    def inject(self, scene: Scene, theta) -> Scene:
        for s, sl in self.slices():
            scene = s.set(scene, theta[sl])
        return scene

    def split(self, theta) -> dict[str, np.ndarray]:
        theta = np.asarray(theta)
        return {s.name: theta[..., sl] for s, sl in self.slices()}
