"""Ray intersection with spheres and planes (SPEC section 2).

Following pbrt and Mitsuba, the hit test is cheap and returns only distances; the shading
frame (point, normal) is built once, for the nearest hit. Up to :data:`UNROLL_OBJECTS`
spheres (and, separately, planes) are visited in a loop unrolled at trace time, so every
operation is elementwise over the rays; more are visited by a ``lax.fori_loop`` and the
hit object's values are gathered (:func:`each_object`). Internally rays are :class:`V3`
triples of arrays; the public functions take and return the usual ``(..., 3)`` layout.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float, Int

from ._safe import (
    V3,
    dot,
    materialise,
    safe_div,
    safe_inv_norm,
    safe_sqrt,
    unit_direction,
    where3,
)
from ._scene import Planes, Spheres, require_part

#: Hits closer than this (scene units) are ignored ("t > epsilon" of SPEC section 2).
T_EPSILON = 1e-4
#: Grazing threshold: a discriminant below this counts as a miss (keeps gradients finite).
DISC_EPSILON = 1e-12


#: Up to this many spheres (and, separately, planes, materials, and lights of one kind)
#: the per-object steps are unrolled at trace time; more are visited by a loop
#: (:func:`each_object`). Unrolled, compilation grows with the number of objects (a
#: 50-sphere scene took 4.3 s to compile its render and 22 s its gradient, 2026-12-24)
#: and so, from a few dozen, does the time of every render.
UNROLL_OBJECTS = 8


def looped(n: int) -> bool:
    """Whether ``n`` objects of one kind are visited by a loop rather than unrolled."""
    return n > UNROLL_OBJECTS


def each_object(n: int, carry, body, loop: bool | None = None):
    """``carry = body(carry, i)`` for ``i = 0 .. n-1`` in order: unrolled (``i`` a Python
    int) up to :data:`UNROLL_OBJECTS`, a ``lax.fori_loop`` (``i`` traced) above (``loop``:
    that choice made by the caller)."""
    if not (looped(n) if loop is None else loop):
        for i in range(n):
            carry = body(carry, i)
        return carry
    return jax.lax.fori_loop(0, n, lambda i, c: body(c, i), carry)


def gathered(values, index, n: int):
    """Per-point rows ``values[index]`` (``index`` clipped into ``0 .. n-1``; a
    :class:`V3` for rows of 3 or 4 values, the first three), for looped objects."""
    rows = values[jnp.clip(index, 0, n - 1)]
    return V3.from_last(rows[..., :3]) if values.ndim == 2 else rows


def sphere_t(o: V3, d: V3, center, radius):
    """Distance to the nearest hit with ``t > T_EPSILON`` of one sphere, ``inf`` if none.

    ``d`` is a unit vector: solves ``t^2 + 2 b t + c = 0`` with the cancellation-free
    ``q = -(b + sign(b) sqrt(disc))``, ``t0 = q``, ``t1 = c / q``, and the discriminant
    written as ``r^2 - |oc - b d|^2`` (Ray Tracing Gems, ch. 7), which keeps float32
    renders within ~1e-6 of float64. (Every caller normalises; the general form, with
    ``a = |d|^2``, had served only non-unit directions given to :func:`intersect`, which
    now normalises them. A zero ``d`` is not a ray: :func:`live_distance` masks it.)
    """
    oc = o - V3.of(center)
    b = dot(d, oc)
    c = dot(oc, oc) - radius * radius
    perp = oc - d * b
    disc = radius * radius - dot(perp, perp)
    ok = disc > DISC_EPSILON
    root = jnp.sqrt(jnp.where(ok, disc, 1.0))
    q = -(b + jnp.where(b >= 0, 1.0, -1.0) * root)
    t0 = q
    t1 = safe_div(c, q)
    lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
    t = jnp.where(lo > T_EPSILON, lo, jnp.where(hi > T_EPSILON, hi, jnp.inf))
    return jnp.where(ok, t, jnp.inf)


def plane_t(o: V3, d: V3, equation):
    """Distance along the ray to the plane ``a x + b y + c z + d = 0``, ``inf`` if none."""
    n = V3.of(equation)
    denom = dot(d, n)
    num = -(dot(o, n) + equation[3])
    scale = safe_sqrt(dot(n, n))
    ok = jnp.abs(denom) > 1e-9 * scale
    t = num / jnp.where(ok, denom, 1.0)
    return jnp.where(ok & (t > T_EPSILON), t, jnp.inf)


def object_distances(o: V3, d: V3, spheres: Spheres, planes: Planes) -> list:
    """Per-object distance arrays, spheres first, then planes, in file order."""
    ts = [sphere_t(o, d, spheres.center[i], spheres.radius[i])
          for i in range(len(spheres))]
    ts += [plane_t(o, d, planes.equation[i]) for i in range(len(planes))]
    return ts


def vectors(x, name: str):
    """``x`` as an array of 3-vectors ``(..., 3)``; other shapes and non-numbers are errors
    naming ``name`` (JAX's indexing had clamped a 2-vector to ``(x, y, y)`` and dropped a
    fourth component, silently)."""
    try:
        a = jnp.asarray(x)
    except TypeError:
        raise TypeError(f"{name} = {str(x)[:60]!s}: must be an array of numbers (..., 3)")
    if not (jnp.issubdtype(a.dtype, jnp.number) or jnp.issubdtype(a.dtype, jnp.bool_)) \
            or jnp.ndim(a) < 1 or jnp.shape(a)[-1] != 3:
        raise ValueError(f"{name} has shape {jnp.shape(a)} and dtype {a.dtype}: must be an "
                         f"array of numbers whose last axis holds x, y, z (..., 3)")
    return a


def _split(origin, direction):
    d = V3.from_last(vectors(direction, "direction"))
    o = V3.from_last(vectors(origin, "origin"))
    return o, d


class Hit(eqx.Module):
    """The nearest hit of each ray: distance, object index, point and viewer-facing normal.

    ``object_id`` counts spheres first, then planes (``-1`` where nothing was hit); ``t``
    and ``normal`` hold 0 where ``hit`` is False, and ``point`` the ray's origin. ``t`` is
    the distance along the ray (every direction is a unit vector by then, also those
    given to :func:`intersect` and :func:`~diffphong.radiance`). ``point`` and ``normal`` are
    :class:`V3` inside the renderer and ``(..., 3)`` arrays from :func:`intersect`.
    """

    t: Float[Array, "..."]
    object_id: Int[Array, "..."]
    hit: Bool[Array, "..."]
    point: object
    normal: object


def nearest_distance(o: V3, d: V3, spheres: Spheres, planes: Planes, stored: bool = False):
    """``(t, object index)`` of the nearest hit (``inf``, ``-1`` where none).

    ``stored``: each object's distance goes through :func:`materialise` before the
    selection (up to :data:`UNROLL_OBJECTS` objects of each kind), as the distance and
    the index are two loops that XLA:CPU would each fill by re-evaluating every
    object's intersection (a sphere's ~40 operations per point); from the stored
    distances each is a few comparisons (the forward render without shadows 1.04-1.07x
    faster at 128^2 and 512^2, 2026-12-25, seventh session). Only the value is stored:
    a derivative's primal, which :func:`_nearest_distance_jvp` computes, re-evaluates
    them (stored there, value-and-grad had been 0.95-0.98x as fast).

    Differentiated implicitly: the hit point ``p = o + t d`` stays on the surface it hit,
    ``F(p) = 0``, so ``dt = -(dF/d(scene) + grad F . (do + t dd)) / (grad F . d)`` with
    ``F = |p - c|^2 - r^2`` for a sphere and ``F = n . p + e`` for a plane: the same
    derivative as that of the root the distance test selected (the interior derivative;
    silhouettes are Diracs, see the README), but a few operations per point instead of
    the backward pass through every object's quadratic and the nearest-hit selection
    (value-and-grad with respect to the geometry 1.24-1.29x faster, the camera
    1.34-1.43x, every value 1.07-1.15x, 2026-12-18).
    """
    return _nearest_distance(o, d, spheres, planes, stored)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _nearest_distance(o: V3, d: V3, spheres: Spheres, planes: Planes, stored: bool):
    return _nearest(o, d, spheres, planes, stored)


def _nearest(o: V3, d: V3, spheres: Spheres, planes: Planes, stored: bool = False):
    ns, n_pl = len(spheres), len(planes)
    if looped(ns) or looped(n_pl):
        return _nearest_looped(o, d, spheres, planes)
    shape = jnp.shape(d.x)
    ts = object_distances(o, d, spheres, planes)
    if stored and ts:
        ts = list(materialise(tuple(ts)))
    t_best = jnp.full(shape, jnp.inf, jnp.result_type(d.x))
    idx = jnp.full(shape, -1, jnp.int32)
    for i, t in enumerate(ts):
        closer = t < t_best
        t_best = jnp.where(closer, t, t_best)
        idx = jnp.where(closer, i, idx)
    return t_best, idx


def _nearest_looped(o: V3, d: V3, spheres: Spheres, planes: Planes):
    """:func:`_nearest` with the objects visited by :func:`each_object` (the same
    selection: spheres first, the first of equal distances kept)."""
    shape = jnp.broadcast_shapes(*map(jnp.shape, (*o, *d)))
    dtype = jnp.result_type(*o, *d, spheres.center, planes.equation)
    ns = len(spheres)

    def closer(carry, i, t):
        t_best, idx = carry
        nearer = t < t_best
        return jnp.where(nearer, t, t_best).astype(dtype), jnp.where(nearer, i, idx)

    carry = (jnp.full(shape, jnp.inf, dtype), jnp.full(shape, -1, jnp.int32))
    carry = each_object(ns, carry, lambda c, i: closer(
        c, i, sphere_t(o, d, spheres.center[i], spheres.radius[i])))
    return each_object(len(planes), carry, lambda c, i: closer(
        c, ns + i, plane_t(o, d, planes.equation[i])))


def _zero(x) -> bool:
    return isinstance(x, SymbolicZero)


def _tangent_v3(v) -> V3 | None:
    """A V3 of tangents with symbolic zeros as 0.0; ``None`` if all three are zero."""
    if all(map(_zero, v)):
        return None
    return V3(*(0.0 if _zero(c) else c for c in v))


def _nearest_distance_jvp(stored, primals, tangents):
    o, d, spheres, planes = primals
    do, dd, dsph, dpl = tangents  # a value not differentiated is a SymbolicZero
    t, idx = _nearest(o, d, spheres, planes)  # (not stored: see nearest_distance)
    ts = jnp.where(idx >= 0, t, 0.0)
    p = o + d * ts
    # do + t dd: the change of the point at distance t along the moved ray (None: 0)
    move, step = _tangent_v3(do), _tangent_v3(dd)
    if step is not None:
        move = step * ts if move is None else move + step * ts
    dt = jnp.zeros(jnp.shape(ts), ts.dtype)
    ns, n_pl = len(spheres), len(planes)
    if looped(ns):  # the hit sphere's values gathered per point
        pc = p - gathered(spheres.center, idx, ns)
        num = 0.0 if move is None else dot(pc, move)
        if not _zero(dsph.center):
            num = num - dot(pc, gathered(dsph.center, idx, ns))
        if not _zero(dsph.radius):
            num = num - gathered(spheres.radius, idx, ns) * gathered(dsph.radius, idx, ns)
        dt = jnp.where((idx >= 0) & (idx < ns), -safe_div(num, dot(pc, d)), dt)
    for i in range(0 if looped(ns) else ns):
        pc = p - V3.of(spheres.center[i])  # grad F / 2
        num = 0.0 if move is None else dot(pc, move)
        if not _zero(dsph.center):
            num = num - dot(pc, V3.of(dsph.center[i]))
        if not _zero(dsph.radius):
            num = num - spheres.radius[i] * dsph.radius[i]
        dt = jnp.where(idx == i, -safe_div(num, dot(pc, d)), dt)
    if looped(n_pl):
        n = gathered(planes.equation, idx - ns, n_pl)
        num = 0.0 if move is None else dot(n, move)
        if not _zero(dpl.equation):
            de = dpl.equation[jnp.clip(idx - ns, 0, n_pl - 1)]
            num = num + dot(V3.from_last(de), p) + de[..., 3]
        dt = jnp.where(idx >= ns, -safe_div(num, dot(n, d)), dt)
    for i in range(0 if looped(n_pl) else n_pl):
        n = V3.of(planes.equation[i])
        num = 0.0 if move is None else dot(n, move)
        if not _zero(dpl.equation):
            de = dpl.equation[i]
            num = num + dot(V3.of(de), p) + de[3]
        dt = jnp.where(idx == ns + i, -safe_div(num, dot(n, d)), dt)
    return (t, idx), (dt, np.zeros(jnp.shape(idx), jax.dtypes.float0))


_nearest_distance.defjvp(_nearest_distance_jvp, symbolic_zeros=True)


def nearest_hit(o: V3, d: V3, spheres: Spheres, planes: Planes, stored: bool = False,
                given=None) -> Hit:
    """Nearest hit of rays from ``o`` along unit directions ``d`` (see :func:`sphere_t`);
    ``stored``: the distance and object index go through :func:`materialise`, so that the
    loops that shade the hits read them instead of each re-evaluating the selection
    (512^2 forward render ~1.15x faster, value-and-grad ~1.1x, 2026-12-18); ``given``:
    that ``(t, object index)`` pair, computed by the caller for these rays."""
    if given is not None:
        t_best, idx = given
    else:
        t_best, idx = nearest_distance(o, d, spheres, planes, stored)
        if stored:
            t_best, idx = materialise((t_best, idx))
    hit = idx >= 0
    t = jnp.where(hit, t_best, 0.0)
    p = o + d * t

    ns, n_pl = len(spheres), len(planes)
    normal = V3(0.0, 0.0, 0.0)
    if looped(ns):  # the hit sphere's centre and radius gathered per point
        r = gathered(spheres.radius, idx, ns)
        normal = (p - gathered(spheres.center, idx, ns)) * (1.0 / jnp.where(r > 0, r, 1.0))
    for i in range(0 if looped(ns) else ns):
        r = spheres.radius[i]
        n_i = (p - V3.of(spheres.center[i])) * (1.0 / jnp.where(r > 0, r, 1.0))
        normal = n_i if i == 0 else where3(idx == i, n_i, normal)
    if looped(n_pl):
        n = gathered(planes.equation, idx - ns, n_pl)
        normal = where3(idx >= ns, n * safe_inv_norm(n), normal) if ns else n * safe_inv_norm(n)
    for i in range(0 if looped(n_pl) else n_pl):
        n = V3.of(planes.equation[i])
        n_i = n * safe_inv_norm(n)
        normal = n_i if ns + i == 0 else where3(idx == ns + i, n_i, normal)
    # Two-sided shading: the normal faces the viewer (n . v >= 0 with v = -direction).
    flip = jnp.where(dot(normal, d) <= 0, 1.0, -1.0)
    normal = normal * jnp.where(hit, flip, 0.0)
    return Hit(t=t, object_id=idx, hit=hit, point=p, normal=normal)


def _public(h: Hit) -> Hit:
    shape = jnp.shape(h.t)
    st = lambda v: jnp.broadcast_to(v.stack(), shape + (3,))  # noqa: E731
    return Hit(t=h.t, object_id=h.object_id, hit=h.hit, point=st(h.point), normal=st(h.normal))


def intersect(origin, direction, spheres: Spheres, planes: Planes) -> Hit:
    """The nearest surface along each ray ``(..., 3)``, with its exact, viewer-facing normal.

    The directions need not be unit vectors: they are normalised, as in
    :func:`~diffphong.radiance`, so that ``t`` is the distance along the ray (it had been
    in units of ``|direction|``, and the hit epsilon with it)."""
    require_part(spheres, Spheres, "spheres")
    require_part(planes, Planes, "planes")
    o, d = _split(origin, direction)
    d, planes = unit_direction(d), planes.rescaled()
    return _public(nearest_hit(o, d, spheres, planes,
                               given=live_distance(o, d, spheres, planes)))


def live_distance(o: V3, d: V3, spheres: Spheres, planes: Planes):
    """:func:`nearest_distance` of rays whose directions ``d`` are unit vectors or zero
    (arbitrary rays, normalised): a zero direction hits nothing (from inside a sphere it
    had hit at the radius, the unit-direction quadratic's root)."""
    t, idx = nearest_distance(o, d, spheres, planes)
    live = (d.x != 0) | (d.y != 0) | (d.z != 0)
    return jnp.where(live, t, jnp.inf), jnp.where(live, idx, -1)


def _sphere_blocks(o: V3, d: V3, t_max, center, radius):
    """Whether the sphere has a hit with ``T_EPSILON < t < t_max`` on ``o + t d``, ``d``
    unit (or zero: never blocked).

    The same hits as :func:`sphere_t`, tested without a division or a square root: with
    ``|d| = 1`` the roots are ``m -+ sqrt(disc)``, ``m = -b``, ``disc = r^2 - |oc - b
    d|^2``, the zeros of ``g(t) = (t - m)^2 - disc``. One root lies in the interval when
    ``g`` changes sign between its ends, both when ``g`` is positive at both ends and
    the vertex ``m`` lies between them. Shadow rays only need the yes/no answer, and
    XLA:CPU materialises the result of every division or square root that has several
    users and recomputes its inputs in each consumer: the division-free form was ~2x
    cheaper per shadow ray than the quadratic's roots, and without the square root the
    whole test is one loop (forward with shadows 1.19-1.26x faster, 2026-12-18).
    """
    oc = o - V3.of(center)
    m = -dot(d, oc)
    perp = oc + d * m
    disc = radius * radius - dot(perp, perp)
    ok = (disc > DISC_EPSILON) & (dot(d, d) > 0.25) & (t_max > T_EPSILON)
    near = jnp.square(T_EPSILON - m) > disc  # g(T_EPSILON) > 0: outside the roots
    far = jnp.square(t_max - m) > disc  # g(t_max) > 0 (inf for a directional light)
    between = (m > T_EPSILON) & (m < t_max)
    return ok & ((near != far) | (near & far & between))


def _plane_blocks(o: V3, d: V3, t_max, equation):
    """Whether ``t = num / denom`` of :func:`plane_t` lies in ``(T_EPSILON, t_max)``,
    tested as ``T_EPSILON |denom| < num sign(denom) < t_max |denom|``."""
    n = V3.of(equation)
    denom = dot(d, n)
    num = -(dot(o, n) + equation[3])
    ok = jnp.abs(denom) > 1e-9 * safe_sqrt(dot(n, n))
    s = jnp.where(denom >= 0, 1.0, -1.0)
    a = jnp.abs(denom)
    return ok & (num * s > T_EPSILON * a) & (num * s < t_max * a)


def occluded_v3(o: V3, d: V3, t_max, spheres: Spheres, planes: Planes):
    """Whether any surface lies on ``o + t d`` for ``T_EPSILON < t < t_max`` (V3 rays with
    unit directions ``d``, as shadow rays are)."""
    shape = jnp.shape(t_max)
    if looped(len(spheres)) or looped(len(planes)):
        # (a yes/no answer: no derivative enters the loops)
        o, d, t_max, spheres, planes = jax.lax.stop_gradient((o, d, t_max, spheres, planes))
        shape = jnp.broadcast_shapes(*map(jnp.shape, (*o, *d, t_max)))
    blocked = each_object(len(spheres), jnp.zeros(shape, bool), lambda b, i: b | (
        _sphere_blocks(o, d, t_max, spheres.center[i], spheres.radius[i])))
    return each_object(len(planes), blocked, lambda b, i: b | (
        _plane_blocks(o, d, t_max, planes.equation[i])))
