"""``render``: camera rays -> nearest hits -> shading -> clamp -> box filter."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._camera import primary_rays
from ._compile import jit
from ._geometry import _public, _split, nearest_hit
from ._safe import V3, where3
from ._scene import Scene
from ._shading import shade_v3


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
    idx = jnp.zeros(jnp.shape(object_id), jnp.int32)
    for obj, m in enumerate(mats):
        if m:
            idx = jnp.where(object_id == obj, m, idx)
    return idx


def radiance_v3(scene: Scene, o: V3, d: V3, unit: bool = False):
    """Shaded (and, if enabled, clamped) radiance and the hits of rays ``o + t d``
    (``unit``: the directions are unit vectors, as primary rays are)."""
    hit = nearest_hit(o, d, scene.spheres, scene.planes, unit)
    if len(scene.materials.names) == 0:
        colour = V3(0.0, 0.0, 0.0)
    else:
        colour = shade_v3(scene, hit, d, _material_index(scene, hit.object_id))
    colour = where3(hit.hit, colour, V3.of(scene.options.background))
    if scene.options.clamp:
        colour = colour.map(lambda c: jnp.clip(c, 0.0, 1.0))
    return colour, hit


def radiance(scene: Scene, origin, direction):
    """Radiance ``(..., 3)`` and hits of arbitrary rays ``direction`` ``(..., 3)``."""
    o, d = _split(origin, direction)
    colour, h = radiance_v3(scene, o, d)
    shape = jnp.shape(direction)[:-1]
    return jnp.broadcast_to(colour.stack(), shape + (3,)), _public(h)


def _planes(scene: Scene):
    """The box-filtered colour as three ``(H, W)`` planes, and the hits of every sample."""
    s = scene.options.samples
    d = primary_rays(scene.camera, s)  # components (k, H, W)
    colour, hit = radiance_v3(scene, V3.of(scene.camera.eye), d, unit=True)
    shape = jnp.shape(d.x)
    return colour.map(lambda c: jnp.mean(jnp.broadcast_to(c, shape), axis=0)), hit


def render_planes(scene: Scene) -> tuple[Array, Array, Array]:
    """The red, green and blue planes ``(H, W)`` of :func:`render` (not jit-compiled).

    For losses inside a larger jitted program (the fitting residual): the planes are the
    same values as ``render(scene)[..., c]``, but never interleaved into one ``(H, W, 3)``
    array, whose one-hot construction XLA fuses into every consumer (in forward-mode
    Jacobians that costs ~1.7x).
    """
    c, _ = _planes(scene)
    return c.x, c.y, c.z


def _render(scene: Scene, aux: bool):
    colour, hit = _planes(scene)
    image = colour.stack()
    if not aux:
        return image
    s = scene.options.samples
    if s % 2:
        k = s * s // 2
        c = _public(hit)
        depth, normal, oid, mask = c.t[k], c.normal[k], c.object_id[k], c.hit[k]
    else:
        centre = primary_rays(scene.camera, 1)
        c = _public(nearest_hit(V3.of(scene.camera.eye), centre, scene.spheres, scene.planes))
        depth, normal, oid, mask = c.t[0], c.normal[0], c.object_id[0], c.hit[0]
    return RenderOutput(image=image, depth=depth, normal=normal, object_id=oid, hit=mask)


@jit(arrays_only=True)
def render(scene: Scene) -> Float[Array, "h w 3"]:
    """Render ``scene`` to a linear RGB image of shape ``(height, width, 3)`` (jit-compiled).

    Differentiable with respect to every float leaf of the scene.
    """
    return _render(scene, aux=False)


@jit(arrays_only=True)
def render_aux(scene: Scene) -> RenderOutput:
    """Like :func:`render`, plus depth, normal, object id and hit-mask buffers."""
    return _render(scene, aux=True)


def render_nojit(scene: Scene, aux: bool = False):
    """The same computation as :func:`render` without ``jit`` (for checks and debugging)."""
    return _render(scene, aux=aux)
