"""``render``: camera rays -> nearest hits -> shading -> clamp -> box filter."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._camera import generate_rays
from ._geometry import intersect
from ._scene import Scene
from ._shading import shade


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


def _object_materials(scene: Scene) -> np.ndarray:
    mats = scene.spheres.material + scene.planes.material
    return np.asarray(mats if mats else (0,), dtype=np.int32)


def radiance(scene: Scene, origin, direction):
    """Shaded, clamped (if enabled) radiance ``(..., 3)`` and the hits of the given rays."""
    hit = intersect(origin, direction, scene.spheres, scene.planes)
    obj_mat = jnp.asarray(_object_materials(scene))
    mat = obj_mat[jnp.clip(hit.object_id, 0, None)]
    if len(scene.materials.names) == 0:
        colour = jnp.zeros(direction.shape, direction.dtype)
    else:
        colour = shade(scene, hit, direction, mat)
    colour = jnp.where(hit.hit[..., None], colour, scene.options.background)
    if scene.options.clamp:
        colour = jnp.clip(colour, 0.0, 1.0)
    return colour, hit


def _render(scene: Scene, aux: bool):
    s = scene.options.samples
    origin, dirs = generate_rays(scene.camera, s)  # (H, W, k, 3)
    colour, hit = radiance(scene, origin, dirs)
    image = jnp.mean(colour, axis=2)
    if not aux:
        return image
    k = s * s // 2 if s % 2 else None
    if k is not None:
        depth, normal = hit.t[:, :, k], hit.normal[:, :, k]
        oid, mask = hit.object_id[:, :, k], hit.hit[:, :, k]
    else:
        _, centre = generate_rays(scene.camera, 1)
        c = intersect(origin, centre[:, :, 0], scene.spheres, scene.planes)
        depth, normal, oid, mask = c.t, c.normal, c.object_id, c.hit
    return RenderOutput(image=image, depth=depth, normal=normal, object_id=oid, hit=mask)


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
