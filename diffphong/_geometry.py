"""Ray intersection with spheres and planes (SPEC section 2).

Following pbrt and Mitsuba, the hit test is cheap and returns only distances; the shading
frame (point, normal) is built once, for the nearest hit. Objects are visited in a loop
unrolled at trace time (scenes hold a handful of analytic shapes), so every operation is
elementwise over the rays. Internally rays are channel-first ``(3, ...)``; the public
functions take and return the usual ``(..., 3)`` layout.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._safe import col, dot, safe_div, safe_normalize
from ._scene import Planes, Spheres

#: Hits closer than this (scene units) are ignored ("t > epsilon" of SPEC section 2).
T_EPSILON = 1e-4
#: Grazing threshold: a discriminant below this counts as a miss (keeps gradients finite).
DISC_EPSILON = 1e-12


def _as_cf(origin, nd):
    o = jnp.asarray(origin)
    return col(o, nd) if o.ndim == 1 else o


def sphere_t(o, d, center, radius):
    """Distance to the nearest hit with ``t > T_EPSILON`` of one sphere, ``inf`` if none.

    ``o``, ``d``: channel-first ``(3, ...)``. Solves ``a t^2 + 2 b t + c = 0`` with the
    cancellation-free ``q = -(b + sign(b) sqrt(b^2 - a c))``, ``t0 = q / a``, ``t1 = c / q``.
    """
    oc = o - col(center, d.ndim - 1)
    a = dot(d, d)
    b = dot(d, oc)
    c = dot(oc, oc) - radius * radius
    # b^2 - a c, written as a (r^2 - |oc - (b/a) d|^2) to avoid the cancellation between
    # b^2 and a c (Ray Tracing Gems, ch. 7): float32 renders then match float64 to ~1e-6
    perp = oc - safe_div(b, a) * d
    disc = a * (radius * radius - dot(perp, perp))
    ok = disc > DISC_EPSILON
    root = jnp.sqrt(jnp.where(ok, disc, 1.0))
    q = -(b + jnp.where(b >= 0, 1.0, -1.0) * root)
    t0 = safe_div(q, a)
    t1 = safe_div(c, q)
    lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
    t = jnp.where(lo > T_EPSILON, lo, jnp.where(hi > T_EPSILON, hi, jnp.inf))
    return jnp.where(ok, t, jnp.inf)


def plane_t(o, d, equation):
    """Distance along the ray to the plane ``a x + b y + c z + d = 0``, ``inf`` if none."""
    n = col(equation[:3], d.ndim - 1)
    denom = dot(d, n)
    num = -(dot(o, n) + equation[3])
    scale = jnp.sqrt(jnp.sum(equation[:3] ** 2))
    ok = jnp.abs(denom) > 1e-9 * scale
    t = num / jnp.where(ok, denom, 1.0)
    return jnp.where(ok & (t > T_EPSILON), t, jnp.inf)


def object_distances(o, d, spheres: Spheres, planes: Planes) -> list:
    """Per-object distance arrays (spheres first, then planes), channel-first rays."""
    ts = [sphere_t(o, d, spheres.center[i], spheres.radius[i]) for i in range(len(spheres))]
    ts += [plane_t(o, d, planes.equation[i]) for i in range(len(planes))]
    return ts


def all_distances(origin, direction, spheres: Spheres, planes: Planes):
    """Distances ``(..., n_spheres + n_planes)`` for rays in ``(..., 3)`` layout."""
    d = jnp.moveaxis(direction, -1, 0)
    o = _as_cf(jnp.moveaxis(jnp.asarray(origin), -1, 0), d.ndim - 1)
    ts = object_distances(o, d, spheres, planes)
    if not ts:
        return jnp.full(direction.shape[:-1] + (0,), jnp.inf, direction.dtype)
    return jnp.stack(ts, axis=-1)


class Hit(eqx.Module):
    """The nearest hit of each ray: distance, object index, point and viewer-facing normal.

    ``object_id`` counts spheres first, then planes (``-1`` where nothing was hit); ``t``,
    ``point`` and ``normal`` hold 0 where ``hit`` is False. ``point`` and ``normal`` are
    channel-first ``(3, ...)`` inside the renderer and ``(..., 3)`` from :func:`intersect`.
    """

    t: Float[Array, ...]
    object_id: Int[Array, ...]
    hit: Bool[Array, ...]
    point: Float[Array, ...]
    normal: Float[Array, ...]


def nearest_hit(o, d, spheres: Spheres, planes: Planes) -> Hit:
    """Nearest hit for channel-first rays ``o`` ``(3, ...)`` or ``(3,)``, ``d`` ``(3, ...)``."""
    o = _as_cf(o, d.ndim - 1)
    shape = d.shape[1:]
    ts = object_distances(o, d, spheres, planes)
    t_best = jnp.full(shape, jnp.inf, d.dtype)
    idx = jnp.full(shape, -1, jnp.int32)
    for i, t in enumerate(ts):
        closer = t < t_best
        t_best = jnp.where(closer, t, t_best)
        idx = jnp.where(closer, i, idx)
    hit = idx >= 0
    t = jnp.where(hit, t_best, 0.0)
    p = o + t * d

    ns = len(spheres)
    normal = jnp.zeros_like(d)
    for i in range(ns):
        r = spheres.radius[i]
        n_i = (p - col(spheres.center[i], d.ndim - 1)) / jnp.where(r > 0, r, 1.0)
        normal = jnp.where(idx == i, n_i, normal)
    for i in range(len(planes)):
        n_i = col(safe_normalize(planes.equation[i, :3]), d.ndim - 1)
        normal = jnp.where(idx == ns + i, n_i, normal)
    # Two-sided shading: the normal faces the viewer (n . v >= 0 with v = -direction).
    normal = jnp.where(dot(normal, d) <= 0, normal, -normal)
    return Hit(t=t, object_id=idx, hit=hit, point=p, normal=normal)


def intersect(origin, direction, spheres: Spheres, planes: Planes) -> Hit:
    """The nearest surface along each ray ``(..., 3)``, with its exact, viewer-facing normal."""
    d = jnp.moveaxis(direction, -1, 0)
    o = jnp.moveaxis(jnp.asarray(origin), -1, 0)
    h = nearest_hit(o, d, spheres, planes)
    return Hit(t=h.t, object_id=h.object_id, hit=h.hit, point=jnp.moveaxis(h.point, 0, -1),
               normal=jnp.moveaxis(h.normal, 0, -1))


def occluded_cf(o, d, t_max, spheres: Spheres, planes: Planes):
    """Channel-first :func:`occluded`."""
    blocked = jnp.zeros(d.shape[1:], bool)
    for t in object_distances(o, d, spheres, planes):
        blocked = blocked | (t < t_max)
    return blocked


def occluded(origin, direction, t_max, spheres: Spheres, planes: Planes) -> Bool[Array, ...]:
    """Whether any surface lies on the segment ``origin + t direction``, ``0 < t < t_max``."""
    d = jnp.moveaxis(direction, -1, 0)
    o = _as_cf(jnp.moveaxis(jnp.asarray(origin), -1, 0), d.ndim - 1)
    return occluded_cf(o, d, t_max, spheres, planes)
