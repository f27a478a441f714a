"""``render``: camera rays -> nearest hits -> shading -> clamp -> box filter."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._camera import primary_rays
from ._geometry import Hit, nearest_hit
from ._safe import col
from ._scene import Scene
from ._shading import shade_cf


class RenderOutput(eqx.Module):
    """The image and inspection buffers of one render.

    ``image`` averages every sub-pixel sample; the other buffers come from the pixel-centre
    ray (the centre sample itself when ``samples`` is odd): ``depth`` is the distance along
    the ray (0 on background), ``normal`` the viewer-facing unit normal, ``object_id``
    counts spheres first, then planes (-1 on background), ``hit`` is the coverage mask.
    """

    image: Float[Array, "h w 3"]
    depth: Float[Array, "h w"]
    normal: Float[Array, "h w 3"]
    object_id: Int[Array, "h w"]
    hit: Bool[Array, "h w"]


def _material_index(scene: Scene, object_id):
    mats = scene.spheres.material + scene.planes.material
    idx = jnp.zeros(object_id.shape, jnp.int32)
    for obj, m in enumerate(mats):
        if m:
            idx = jnp.where(object_id == obj, m, idx)
    return idx


def radiance_cf(scene: Scene, o, d):
    """Channel-first shaded (and, if enabled, clamped) radiance and hits of rays ``d``."""
    hit = nearest_hit(o, d, scene.spheres, scene.planes)
    nd = d.ndim - 1
    if len(scene.materials.names) == 0:
        colour = jnp.zeros_like(d)
    else:
        colour = shade_cf(scene, hit, d, _material_index(scene, hit.object_id))
    colour = jnp.where(hit.hit, colour, col(scene.options.background, nd))
    if scene.options.clamp:
        colour = jnp.clip(colour, 0.0, 1.0)
    return colour, hit


def radiance(scene: Scene, origin, direction):
    """Radiance ``(..., 3)`` and hits of arbitrary rays ``direction`` ``(..., 3)``."""
    d = jnp.moveaxis(direction, -1, 0)
    o = jnp.moveaxis(jnp.asarray(origin), -1, 0)
    colour, h = radiance_cf(scene, o, d)
    mv = lambda x: jnp.moveaxis(x, 0, -1)  # noqa: E731
    return mv(colour), Hit(t=h.t, object_id=h.object_id, hit=h.hit, point=mv(h.point),
                           normal=mv(h.normal))


def _render(scene: Scene, aux: bool):
    s = scene.options.samples
    d = primary_rays(scene.camera, s)  # (3, H, W, k)
    colour, hit = radiance_cf(scene, scene.camera.eye, d)
    image = jnp.moveaxis(jnp.mean(colour, axis=-1), 0, -1)
    if not aux:
        return image
    if s % 2:
        k = s * s // 2
        depth, normal = hit.t[..., k], hit.normal[..., k]
        oid, mask = hit.object_id[..., k], hit.hit[..., k]
    else:
        c = nearest_hit(scene.camera.eye, primary_rays(scene.camera, 1)[..., 0],
                        scene.spheres, scene.planes)
        depth, normal, oid, mask = c.t, c.normal, c.object_id, c.hit
    return RenderOutput(image=image, depth=depth, normal=jnp.moveaxis(normal, 0, -1),
                        object_id=oid, hit=mask)


@eqx.filter_jit
def render(scene: Scene) -> Float[Array, "h w 3"]:
    """Render ``scene`` to a linear RGB image of shape ``(height, width, 3)`` (jit-compiled).

    Differentiable with respect to every float leaf of the scene.
    """
    return _render(scene, aux=False)


@eqx.filter_jit
def render_aux(scene: Scene) -> RenderOutput:
    """Like :func:`render`, plus depth, normal, object id and hit-mask buffers."""
    return _render(scene, aux=True)


def render_nojit(scene: Scene, aux: bool = False):
    """The same computation as :func:`render` without ``jit`` (for checks and debugging)."""
    return _render(scene, aux=aux)
