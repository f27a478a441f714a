"""The Phong / Blinn-Phong reflection equation of SPEC section 4, term by term.

    I = ke + ka G_a + sum_i [ ka La_i + f_i spot_i (kd Ld_i max(l.n, 0) + ks Ls_i S_i) ]

Each light is shaded by its own code path, chosen by its static ``kind``; the loop over
lights is unrolled at trace time. All quantities broadcast over leading (pixel) axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._geometry import T_EPSILON, Hit, occluded
from ._safe import dot, safe_div, safe_norm, safe_normalize, safe_pow
from ._scene import Scene

#: Shadow rays start this far off the surface, along the viewer-facing normal.
SHADOW_OFFSET = 1e-3
#: The attenuation denominator a + b q + c q^2 is floored here (a point exactly at the light).
ATTENUATION_FLOOR = 1e-8


def attenuation(coeffs, q):
    """``1 / (a + b q + c q^2)``; the denominator is floored at ``ATTENUATION_FLOOR``."""
    a, b, c = coeffs[0], coeffs[1], coeffs[2]
    den = a + b * q + c * q * q
    return 1.0 / jnp.maximum(den, ATTENUATION_FLOOR)


def smoothstep(e0, e1, x):
    """Hermite smoothstep from 0 at ``e0`` to 1 at ``e1`` (GLSL's), finite when e0 == e1."""
    t = jnp.clip(safe_div(x - e0, e1 - e0), 0.0, 1.0)
    t = jnp.where(e1 > e0, t, jnp.where(x >= e0, 1.0, 0.0))
    return t * t * (3.0 - 2.0 * t)


def spot_factor(l, axis, cutoff_deg, exponent, smooth_deg):
    """``max(-l.s, 0)^exponent`` inside the cone ``-l.s >= cos(cutoff)``, 0 outside.

    With ``smooth > 0`` the edge fades by a smoothstep in cosine from ``cos(cutoff)`` (0) to
    ``cos(cutoff - smooth)`` (1), as in GLSL spotlights, so that gradients reach the cone.
    """
    s = safe_normalize(axis)
    cos_t = -dot(l, s)
    cos_cut = jnp.cos(jnp.deg2rad(cutoff_deg))
    cos_in = jnp.cos(jnp.deg2rad(cutoff_deg - smooth_deg))
    falloff = safe_pow(cos_t, exponent)
    edge = smoothstep(cos_cut, cos_in, cos_t)
    hard = jnp.where(cos_t >= cos_cut, 1.0, 0.0)
    edge = jnp.where(smooth_deg > 0, edge, hard)
    return falloff * edge


def specular_lobe(model: str, l, n, v, ln, alpha):
    """``S``: Phong ``max(r.v, 0)^alpha`` or Blinn-Phong ``max(n.h, 0)^alpha``; 0 if l.n <= 0."""
    if model == "phong":
        r = 2.0 * ln[..., None] * n - l
        c = dot(r, v)
    else:
        h = safe_normalize(l + v)
        c = dot(n, h)
    c = jnp.where(ln > 0, c, 0.0)
    return safe_pow(c, alpha)


def shade(scene: Scene, hit: Hit, view_dir, material_index) -> jax.Array:
    """Radiance ``(..., 3)`` at the hit points; ``view_dir`` is the unit ray direction.

    ``material_index`` ``(...)`` selects each point's material. Misses are not handled here.
    """
    m = scene.materials
    opts = scene.options
    ka = m.ka[material_index]
    kd = m.kd[material_index]
    ks = m.ks[material_index]
    ke = m.ke[material_index]
    alpha = m.alpha[material_index]
    p, n = hit.point, hit.normal
    v = -view_dir

    out = ke + ka * opts.global_ambient
    L = scene.lights
    for i, kind in enumerate(L.kind):
        ambient_term = ka * L.ambient[i]
        if kind == "ambient":
            out = out + ambient_term
            continue
        if kind == "directional":
            l = jnp.broadcast_to(-safe_normalize(L.direction[i]), p.shape)
            f = jnp.ones(p.shape[:-1] + (1,), p.dtype)
            dist = jnp.full(p.shape[:-1], jnp.inf, p.dtype)
        else:
            to_light = L.position[i] - p
            dist = safe_norm(to_light)
            l = safe_normalize(to_light)
            f = attenuation(L.attenuation[i], dist)[..., None]
            if kind == "spot":
                f = f * spot_factor(
                    l, L.direction[i], L.cutoff[i], L.exponent[i], L.smooth[i]
                )[..., None]
        ln = dot(l, n)
        diffuse = kd * L.diffuse[i] * jnp.maximum(ln, 0.0)[..., None]
        spec = ks * L.specular[i] * specular_lobe(opts.model, l, n, v, ln, alpha)[
            ..., None
        ]
        direct = diffuse + spec
        if opts.shadows:
            origin = p + SHADOW_OFFSET * n
            blocked = occluded(
                origin, l, dist - T_EPSILON, scene.spheres, scene.planes
            )
            direct = jnp.where(jax.lax.stop_gradient(blocked)[..., None], 0.0, direct)
        if opts.ambient_attenuation:
            ambient_term = ambient_term * f
        out = out + ambient_term + f * direct
    return out
