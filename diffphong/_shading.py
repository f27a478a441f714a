"""The Phong / Blinn-Phong reflection equation of SPEC section 4, term by term.

    I = ke + ka G_a + sum_i [ ka La_i + f_i spot_i (kd Ld_i max(l.n, 0) + ks Ls_i S_i) ]

Each light is shaded by its own code path, chosen by its static ``kind``; the loop over
lights is unrolled at trace time, except over the lights of a kind with more than
:data:`~diffphong._geometry.UNROLL_OBJECTS` of them (a ``lax.fori_loop``). Vectors and
colours are :class:`V3` triples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import (
    T_EPSILON,
    Hit,
    each_object,
    gathered,
    looped,
    occluded_v3,
    vectors,
)
from ._safe import (
    V3,
    dot,
    materialise,
    safe_normalize,
    safe_pow,
    unit_and_length,
    unit_direction,
    where3,
)
from ._scene import Scene, checked_scene, require_part

#: Shadow rays start this far off the surface, along the viewer-facing normal.
SHADOW_OFFSET = 1e-3
#: The attenuation denominator a + b q + c q^2 is floored here (a point exactly at the light).
ATTENUATION_FLOOR = 1e-8


@jax.custom_jvp
def attenuation_denominator(coeffs, q):
    """``a + b q + c q^2``, floored at ``ATTENUATION_FLOOR``: the attenuation is
    ``1 / attenuation_denominator``.

    Where the sum overflows (float32 ``c = 1e38`` at ``q > 3.4``, valid in a scene file),
    or its square does (the attenuation below ~5e-20 in float32), the derivative is 0
    (the attenuation 0 or negligible): a custom derivative with a double
    ``where``, as the overflowed ``b + 2 c q`` had made ``0 * inf`` in the gradients of
    the light's position and the geometry, and NaN forward-mode tangents (a review). The
    value is computed as before, bit for bit.
    """
    return jnp.maximum(coeffs[0] + coeffs[1] * q + coeffs[2] * q * q, ATTENUATION_FLOOR)


@attenuation_denominator.defjvp
def _attenuation_denominator_jvp(primals, tangents):
    (coeffs, q), (dc, dq) = primals, tangents
    raw = coeffs[0] + coeffs[1] * q + coeffs[2] * q * q
    # 0 also where the sum is finite but its square is not (float32: above ~1.8e19): there
    # b + 2 c q can overflow while the sum does not (c = 2e38, q = 1.25: c q^2 = 3.1e38,
    # 2 c q = 5e38), and a tangent near 1e38 overflows in the division's derivative
    # -g x / den^2 (b = 1e38: NaN tangents); the attenuation's true slope there,
    # (b + 2 c q) / den^2 <= 2 / (q den), is below 1e-19 / q
    ok = jnp.isfinite(raw * raw) & (raw > ATTENUATION_FLOOR)  # (at the floor: constant)
    qs = jnp.where(ok, q, 0.0)
    # (c qs + c qs, not 2 c qs: 2 c overflows for c > 1.7e38, inf * 0 where not ok; XLA
    # moved the 2 of c (2 qs) onto c)
    cq = coeffs[2] * qs
    dden = (dc[0] + dc[1] * qs + dc[2] * qs * qs) + (coeffs[1] + cq + cq) * dq
    return jnp.maximum(raw, ATTENUATION_FLOOR), jnp.where(ok, dden, 0.0)


def smoothstep(e0, e1, x):
    """Hermite smoothstep from 0 at ``e0`` to 1 at ``e1`` (GLSL's), finite when e0 == e1."""
    # (a double where on e1 > e0, not safe_div's |den| > 1e-12: a band narrower than
    # that, float64 smooth <= ~6e-11 degrees, had made t = 0 everywhere and the spot dark)
    wide = e1 > e0
    t = jnp.clip((x - e0) / jnp.where(wide, e1 - e0, 1.0), 0.0, 1.0)
    t = jnp.where(wide, t, jnp.where(x >= e0, 1.0, 0.0))
    return t * t * (3.0 - 2.0 * t)


def spot_factor(l: V3, axis, cutoff_deg, exponent, smooth_deg):
    """``max(-l.s, 0)^exponent`` inside the cone ``-l.s >= cos(cutoff)``, 0 outside.

    ``l``: unit vectors to the light; ``axis``: the spot direction ``(3,)``. With
    ``smooth > 0`` the edge fades by a smoothstep in cosine from ``cos(cutoff)`` (0) to
    ``cos(cutoff - smooth)`` (1), as in GLSL spotlights, so that gradients reach the cone.
    """
    s = unit_direction(V3.of(axis))
    cos_t = -dot(l, s)
    cos_cut = jnp.cos(jnp.deg2rad(cutoff_deg))
    cos_in = jnp.cos(jnp.deg2rad(cutoff_deg - smooth_deg))
    falloff = safe_pow(_cosine_cap(cos_t), exponent)  # (rounding: see specular_lobe)
    edge = smoothstep(cos_cut, cos_in, cos_t)
    hard = jnp.where(cos_t >= cos_cut, 1.0, 0.0)
    return falloff * jnp.where(smooth_deg > 0, edge, hard)


def specular_lobe(model: str, l: V3, n: V3, v: V3, ln, alpha):
    """``S``: Phong ``max(r.v, 0)^alpha`` or Blinn-Phong ``max(n.h, 0)^alpha``; 0 if l.n <= 0."""
    if model == "phong":
        c = 2.0 * ln * dot(n, v) - dot(l, v)  # r.v with r = 2 (l.n) n - l
    else:
        c = dot(n, safe_normalize(l + v))
    # A cosine of unit vectors is at most 1, but its rounding is not: at a mirror-aligned
    # pixel r.v reached 1 + 1e-7 in float32, which alpha = 1e8 raised to 1e10 (and 1e12
    # to inf, with NaN derivatives). Capped at 1, S <= 1 for every alpha.
    return safe_pow(jnp.where(ln > 0, _cosine_cap(c), 0.0), alpha)


def _cosine_cap(c):
    """``min(c, 1)`` for a cosine of unit vectors, with a zero derivative where ``c >= 1``.

    A cosine is at most 1, so where it rounds to 1 (or above) it is at its maximum and its
    derivative is 0; what autodiff computes there is rounding noise (``jnp.minimum`` also
    passes half of it at ``c == 1``). A power ``c^alpha`` multiplies that noise by
    ``alpha``: at a mirror-aligned pixel the gradient was ``~1e-16 alpha`` in float64
    (``1e84`` at alpha = 1e100), and NaN where ``alpha`` times the cotangent overflowed
    (float32 alpha = 3e37; the reverse pass multiplies by ``alpha`` before the zero).
    """
    return jnp.where(c < 1.0, c, 1.0)


def _lit(o: V3, d: V3, t_max, spheres, planes):
    """1 where the shadow rays ``o + t d`` reach their light (``t < t_max``), 0 where a
    surface blocks them; no derivative (a shadow's edge is a Dirac, see the README)."""
    blocked = occluded_v3(o, d, t_max, spheres, planes)
    return jnp.where(jax.lax.stop_gradient(blocked), 0.0, 1.0)


@jax.custom_jvp
def _lit_stored(o: V3, d: V3, t_max, spheres, planes):
    """:func:`_lit`, stored once (:func:`materialise`) in a differentiated program.

    When derivatives reach the shadow rays (light position, geometry, camera), XLA:CPU
    fused the shadow test (~40 operations per point and object) into each of the many
    loops of the derivative program that read the mask, and computed it in every one
    of them. Stored, it is computed once: value-and-grad of every value with shadows
    1.10-1.25x faster from 128^2 to 1024^2, 1.24-1.31x with the geometry differentiated
    (2026-12-18). The plain render keeps the test fused into its one loop (JAX calls
    this rule only where a tangent reaches it).
    """
    return _lit(o, d, t_max, spheres, planes)


@_lit_stored.defjvp
def _lit_stored_jvp(primals, tangents):
    lit = materialise((_lit(*primals),))[0]
    return lit, jnp.zeros_like(lit)


def _select(values, index, n_rows):
    """Per-point rows of ``values`` ``(m, 3)`` (as V3) or ``(m,)`` chosen by ``index``
    (gathered above :data:`~diffphong._geometry.UNROLL_OBJECTS` rows)."""
    if looped(n_rows):  # an index out of range gives row 0, as the chain below does
        valid = (index >= 0) & (index < n_rows)
        return gathered(values, jnp.where(valid, index, 0), n_rows)
    if values.ndim == 2:
        out = V3.of(values[0])
        for k in range(1, n_rows):
            out = where3(index == k, V3.of(values[k]), out)
        return out
    out = values[0]
    for k in range(1, n_rows):
        out = jnp.where(index == k, values[k], out)
    return out


def shade_v3(scene: Scene, hit: Hit, d: V3, material_index, stored: bool = False) -> V3:
    """Radiance at the hits of rays with unit directions ``d``.

    ``stored``: store each light's shadow mask in differentiated programs
    (:func:`_lit_stored`). Like ``stored`` of :func:`diffphong._geometry.nearest_hit`,
    for programs that are neither several JVPs nor vmapped (the fitting residual and
    batched renders leave it off).
    """
    m = scene.materials
    opts = scene.options
    nm = len(m.names)
    ka = _select(m.ka, material_index, nm)
    kd = _select(m.kd, material_index, nm)
    ks = _select(m.ks, material_index, nm)
    ke = _select(m.ke, material_index, nm)
    alpha = _select(m.alpha, material_index, nm)
    p, n = hit.point, hit.normal
    v = -d

    out = ke + ka * V3.of(opts.global_ambient)
    L = scene.lights

    def add(out: V3, i, kind: str) -> V3:
        """``out`` plus light ``i``'s terms (``i`` a Python int, or traced in a loop)."""
        ambient_term = ka * V3.of(L.ambient[i])
        if kind == "ambient":
            return out + ambient_term
        if kind == "directional":
            l = -unit_direction(V3.of(L.direction[i]))
            spot, den = 1.0, None
            dist = jnp.inf
        else:
            to_light = V3.of(L.position[i]) - p
            l, dist = unit_and_length(to_light)
            den = attenuation_denominator(L.attenuation[i], dist)
            spot = 1.0
            if kind == "spot":
                spot = spot_factor(l, L.direction[i], L.cutoff[i], L.exponent[i],
                                   L.smooth[i])
        ln = dot(l, n)
        # The per-point factors of the diffuse and specular terms (spot, shadow and
        # attenuation included), divided by the attenuation's denominator here rather
        # than multiplied by its reciprocal per channel: XLA:CPU computes a division
        # with several users once per point, so each factor is evaluated once instead of
        # once per colour channel in the final loop (forward render and value-and-grad
        # 1.06-1.09x faster without shadows, 2026-12-18).
        diffuse = jnp.maximum(ln, 0.0) * spot
        spec = specular_lobe(opts.model, l, n, v, ln, alpha) * spot
        if opts.shadows:
            t_max = jnp.broadcast_to(dist - T_EPSILON, jnp.shape(ln))
            lit = (_lit_stored if stored else _lit)(p + n * SHADOW_OFFSET, l, t_max,
                                                    scene.spheres, scene.planes)
            diffuse, spec = diffuse * lit, spec * lit
        if den is not None:  # a directional light is not attenuated (spot = 1)
            diffuse, spec = diffuse / den, spec / den
            if opts.ambient_attenuation:
                ambient_term = ambient_term * (spot / den)
        return (out + ambient_term + kd * V3.of(L.diffuse[i]) * diffuse
                + ks * V3.of(L.specular[i]) * spec)

    if not any(_lights_looped(L.kind.count(k)) for k in L.kind):  # unrolled, file order
        for i, kind in enumerate(L.kind):
            out = add(out, i, kind)
        return out
    # The lights of a kind with more than UNROLL_OBJECTS of them are visited by a loop,
    # a kind at a time (the sum's order, not its terms, differs from the file's).
    shape = jnp.broadcast_shapes(*map(jnp.shape, (*out, *p, *n, *d)))
    dtype = jnp.result_type(*out, L.position, scene.materials.kd)

    def settled(o: V3) -> V3:  # a loop's carry keeps one shape and type
        return o.map(lambda c: jnp.broadcast_to(c, shape).astype(dtype))

    out = settled(out)
    for kind in dict.fromkeys(L.kind):
        which = [i for i, k in enumerate(L.kind) if k == kind]
        loop = _lights_looped(len(which))
        table = jnp.asarray(which, jnp.int32) if loop else which  # (unrolled: static i)
        out = each_object(len(which), out, lambda o, j, kind=kind, table=table: settled(
            add(o, table[j], kind)), loop=loop)
    return out


#: The lights of a kind are visited by a loop above this many of them (``None``: above
#: :data:`~diffphong._geometry.UNROLL_OBJECTS`, as objects are); ``python -m
#: benchmarks.objects_bench --lights`` lowers it to time the lights' loop alone.
UNROLL_LIGHTS: int | None = None


def _lights_looped(n: int) -> bool:
    return looped(n) if UNROLL_LIGHTS is None else n > UNROLL_LIGHTS


def shade(scene: Scene, hit: Hit, ray_dir, material_index):
    """Radiance ``(..., 3)`` at hit points given in the ``(..., 3)`` layout of
    :func:`diffphong.intersect`.

    ``ray_dir``: the unit ray direction ``(..., 3)``, from the eye towards the point (the
    shading's view vector is ``v = -ray_dir``); it is not normalised here (unlike
    :func:`diffphong.intersect` and :func:`diffphong.radiance`): pass unit vectors.
    ``material_index``: each point's index
    into ``scene.materials`` (a value out of range at a hit is a ``ValueError`` where it
    is not traced). The radiance is that of SPEC section 4 before the clamp: it is not clamped,
    and where ``hit`` is False it is not the background (:func:`diffphong.radiance`
    does both).
    """
    scene = checked_scene(scene)
    require_part(hit, Hit, "hit", "from diffphong.intersect")
    ray_dir = vectors(ray_dir, "ray_dir")
    try:
        idx = jnp.asarray(material_index)
    except TypeError:
        idx = None
    if idx is None or not jnp.issubdtype(idx.dtype, jnp.integer):
        raise TypeError(f"material_index = {str(material_index)[:60]}: must be integer "
                        f"indices into scene.materials (one per point)")
    if not any(isinstance(x, jax.core.Tracer) for x in (material_index, hit.hit)):
        n = len(scene.materials.names)
        i = np.broadcast_to(np.asarray(idx), np.shape(hit.hit))
        bad = i[np.asarray(hit.hit) & ((i < 0) | (i >= n))]
        if bad.size:  # (JAX's indexing had clamped them to the last material)
            raise ValueError(f"material_index = {int(bad.flat[0])}: out of range for the "
                             f"scene's {n} material(s)")
    h = Hit(t=hit.t, object_id=hit.object_id, hit=hit.hit, point=V3.from_last(hit.point),
            normal=V3.from_last(hit.normal))
    out = shade_v3(scene, h, V3.from_last(jnp.asarray(ray_dir)), idx)
    return jnp.broadcast_to(out.stack(), jnp.shape(hit.t) + (3,))
