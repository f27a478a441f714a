"""Ray intersection with spheres and planes (SPEC section 2).

Following pbrt and Mitsuba, the hit test is cheap and returns only distances; the shading
frame (point, normal) is built once, for the nearest hit. All functions take rays as
origins ``(..., 3)`` and unit directions ``(..., 3)`` and broadcast over leading axes.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._safe import dot, safe_div, safe_normalize
from ._scene import Planes, Spheres

#: Hits closer than this (scene units) are ignored ("t > epsilon" of SPEC section 2).
T_EPSILON = 1e-4
#: Grazing threshold: a discriminant below this counts as a miss (keeps gradients finite).
DISC_EPSILON = 1e-12


def sphere_distances(origin, direction, center, radius) -> Float[Array, "... n"]:
    """Distance to the nearest hit with ``t > T_EPSILON`` for every sphere, ``inf`` if none.

    ``origin``/``direction``: ``(..., 3)``; ``center``: ``(n, 3)``; ``radius``: ``(n,)``.
    Solves ``a t^2 + 2 b t + c = 0`` with the cancellation-free form
    ``q = -(b + sign(b) sqrt(b^2 - a c))``, ``t0 = q / a``, ``t1 = c / q``.
    """
    o = origin[..., None, :]
    d = direction[..., None, :]
    oc = o - center
    a = dot(d, d)
    b = dot(d, oc)
    c = dot(oc, oc) - radius**2
    disc = b * b - a * c
    ok = disc > DISC_EPSILON
    root = jnp.sqrt(jnp.where(ok, disc, 1.0))
    q = -(b + jnp.where(b >= 0, 1.0, -1.0) * root)
    t0 = safe_div(q, a)
    t1 = safe_div(c, q)
    lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
    t = jnp.where(lo > T_EPSILON, lo, jnp.where(hi > T_EPSILON, hi, jnp.inf))
    return jnp.where(ok, t, jnp.inf)


def plane_distances(origin, direction, equation) -> Float[Array, "... n"]:
    """Distance to every plane ``a x + b y + c z + d = 0`` along the ray, ``inf`` if none."""
    n = equation[:, :3]
    o = origin[..., None, :]
    dr = direction[..., None, :]
    denom = dot(dr, n)
    num = -(dot(o, n) + equation[:, 3])
    scale = jnp.sqrt(dot(n, n))
    ok = jnp.abs(denom) > 1e-9 * scale
    t = safe_div(num, jnp.where(ok, denom, 1.0))
    return jnp.where(ok & (t > T_EPSILON), t, jnp.inf)


def all_distances(origin, direction, spheres: Spheres, planes: Planes):
    """Distances ``(..., n_spheres + n_planes)``: spheres first, then planes, in file order."""
    parts = []
    if len(spheres):
        parts.append(sphere_distances(origin, direction, spheres.center, spheres.radius))
    if len(planes):
        parts.append(plane_distances(origin, direction, planes.equation))
    if not parts:
        return jnp.full(direction.shape[:-1] + (0,), jnp.inf, direction.dtype)
    return jnp.concatenate(parts, axis=-1)


class Hit(eqx.Module):
    """The nearest hit of each ray: distance, object index, point and viewer-facing normal.

    ``object_id`` counts spheres first, then planes (``-1`` where nothing was hit); ``t``,
    ``point`` and ``normal`` hold 0 where ``hit`` is False.
    """

    t: Float[Array, "..."]
    object_id: Int[Array, "..."]
    hit: Bool[Array, "..."]
    point: Float[Array, "... 3"]
    normal: Float[Array, "... 3"]


def intersect(origin, direction, spheres: Spheres, planes: Planes) -> Hit:
    """The nearest surface along each ray, with its exact, viewer-facing normal."""
    ts = all_distances(origin, direction, spheres, planes)
    shape = direction.shape[:-1]
    if ts.shape[-1] == 0:
        zeros = jnp.zeros(shape + (3,), direction.dtype)
        return Hit(
            t=jnp.zeros(shape, direction.dtype),
            object_id=jnp.full(shape, -1, jnp.int32),
            hit=jnp.zeros(shape, bool),
            point=zeros,
            normal=zeros,
        )
    idx = jnp.argmin(ts, axis=-1)
    t_near = jnp.take_along_axis(ts, idx[..., None], axis=-1)[..., 0]
    hit = jnp.isfinite(t_near)
    t = jnp.where(hit, t_near, 0.0)
    p = origin + t[..., None] * direction

    ns = len(spheres)
    normal = jnp.zeros(shape + (3,), direction.dtype)
    if ns:
        k = jnp.clip(idx, 0, ns - 1)
        c = spheres.center[k]
        r = spheres.radius[k]
        n_sphere = (p - c) / jnp.where(r > 0, r, 1.0)[..., None]
        normal = n_sphere
    if len(planes):
        k = jnp.clip(idx - ns, 0, len(planes) - 1)
        n_plane = safe_normalize(planes.equation[k, :3])
        normal = n_plane if not ns else jnp.where((idx >= ns)[..., None], n_plane, normal)
    # Two-sided shading: the normal faces the viewer (n . v >= 0 with v = -direction).
    facing = dot(normal, direction) <= 0
    normal = jnp.where(facing[..., None], normal, -normal)
    normal = jnp.where(hit[..., None], normal, 0.0)
    object_id = jnp.where(hit, idx, -1).astype(jnp.int32)
    return Hit(t=t, object_id=object_id, hit=hit, point=p, normal=normal)


def occluded(origin, direction, t_max, spheres: Spheres, planes: Planes) -> Bool[Array, "..."]:
    """Whether any surface lies on the segment ``origin + t direction``, ``0 < t < t_max``."""
    ts = all_distances(origin, direction, spheres, planes)
    if ts.shape[-1] == 0:
        return jnp.zeros(direction.shape[:-1], bool)
    return jnp.any(ts < t_max[..., None], axis=-1)
