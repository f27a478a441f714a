"""``render``: camera rays -> nearest hits -> shading -> clamp -> box filter."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._camera import primary_rays
from ._compile import jit
from ._geometry import (
    _public,
    _split,
    gathered,
    live_distance,
    looped,
    nearest_distance,
    nearest_hit,
)
from ._safe import V3, materialise, unit_direction, where3
from ._scene import Scene, checked_scene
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
    if looped(len(scene.spheres)) or looped(len(scene.planes)):  # a table lookup; 0 where
        # nothing was hit, as below
        table = jnp.asarray(mats, jnp.int32)
        return jnp.where(object_id >= 0, gathered(table, object_id, len(mats)), 0)
    idx = jnp.zeros(jnp.shape(object_id), jnp.int32)
    for obj, m in enumerate(mats):
        if m:
            idx = jnp.where(object_id == obj, m, idx)
    return idx


def radiance_v3(scene: Scene, o: V3, d: V3, stored: bool = False, given=None):
    """Shaded (and, if enabled, clamped) radiance and the hits of rays ``o + t d``, ``d``
    unit vectors (``given``: see :func:`nearest_hit`; ``stored``: see :func:`nearest_hit`
    and :func:`shade_v3`)."""
    scene = _rescaled(scene)
    hit = nearest_hit(o, d, scene.spheres, scene.planes, stored, given)
    if len(scene.materials.names) == 0:
        colour = V3(0.0, 0.0, 0.0)
    else:
        colour = shade_v3(scene, hit, d, _material_index(scene, hit.object_id), stored)
    colour = where3(hit.hit, colour, V3.of(scene.options.background))
    if scene.options.clamp:
        colour = colour.map(lambda c: jnp.clip(c, 0.0, 1.0))
    return colour, hit


def _rescaled(scene: Scene) -> Scene:
    """The scene with its planes' equations rescaled (:meth:`Planes.rescaled`), as every
    intersection and shading step reads them."""
    return eqx.tree_at(lambda s: s.planes, scene, scene.planes.rescaled())


def radiance(scene: Scene, origin, direction):
    """Radiance ``(..., 3)`` and hits of arbitrary rays ``direction`` ``(..., 3)``.

    The directions need not be unit vectors: they are normalised (so the hits' ``t`` is
    the distance along the ray), as the shading's view vector ``v = -d`` must be one.
    """
    scene = checked_scene(scene)
    o, d = _split(origin, direction)
    d, sc = unit_direction(d), _rescaled(scene)
    colour, h = radiance_v3(scene, o, d, given=live_distance(o, d, sc.spheres, sc.planes))
    shape = jnp.broadcast_shapes(jnp.shape(origin)[:-1], jnp.shape(direction)[:-1])
    return jnp.broadcast_to(colour.stack(), shape + (3,)), _public(h)


TILE_RAYS = 1 << 16
"""Rays per block when an image is rendered in blocks of rows (see :func:`_image`)."""

FORWARD_TILE_RAYS = 1 << 19
"""Images of more rays are rendered in blocks even when not differentiated (from ~1024^2:
there the blocks' intermediate values stay in cache; below, one piece is faster)."""


def row_tiles(camera, samples: int) -> tuple[int, int]:
    """``(rows, n)``: the image as ``n`` blocks of ``rows`` rows (``n = 1``: one piece),
    each of at most :data:`TILE_RAYS` rays (at least one row)."""
    per_row = camera.width * samples * samples
    rows = max(1, TILE_RAYS // per_row)
    if rows >= camera.height:
        return camera.height, 1
    n = -(-camera.height // rows)
    return -(-camera.height // n), n  # balanced: the last block is not nearly empty


def _planes(scene: Scene, row0=0, rows=None, stored: bool = True, given=None):
    """The box-filtered colour as three ``(H, W)`` planes (with ``rows``: of the rows
    ``row0 ..`` only, ``(rows, W)``), and the hits of every sample (``stored``,
    ``given``: see :func:`radiance_v3`)."""
    s = scene.options.samples
    d = primary_rays(scene.camera, s, row0, rows)  # components (k, rows, W)
    colour, hit = radiance_v3(scene, V3.of(scene.camera.eye), d, stored=stored, given=given)
    shape = jnp.shape(d.x)
    return colour.map(lambda c: jnp.mean(jnp.broadcast_to(c, shape), axis=0)), hit


def _in_blocks(scene: Scene, stored: bool = True, per_block: bool = False):
    """The image ``(H, W, 3)`` rendered in :func:`row_tiles` blocks (``lax.map``), each
    rematerialised in reverse mode (``jax.checkpoint``): reverse mode keeps one block's
    intermediate values, not the whole image's. Same values as the one-piece render.

    ``per_block``: the scene's arrays enter the loop as one copy per block (``xs``), not
    as constants of its body, for loops that are differentiated. When JAX splits a
    differentiated loop into its primal and derivative loops, it moves every value
    computed from the body's constants alone out of the loop, and the block-sized
    broadcasts of scene values (a material's ``kd`` selected per point by ``where``, ~30
    of them) then become arrays that every block reads from memory instead of values
    computed in registers. Per block, nothing depends on the constants alone: the primal
    loop of a value-and-grad takes 1.0-1.2x the forward render instead of 2.0-2.4x, the
    value-and-grad is 1.12-1.34x faster (512^2 and 1024^2, shadows off and on,
    2026-12-18). A loop that is not differentiated is 1.02-1.10x faster with constants
    (the plain forward render from 2^19 rays).
    """
    rows, n = row_tiles(scene.camera, scene.options.samples)
    arrays, static = eqx.partition(scene, eqx.is_array)
    if per_block:
        arrays = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), arrays)

    @functools.partial(jax.checkpoint, prevent_cse=False)  # in a loop: no barrier needed
    def block(args):
        row0, values = args
        s = eqx.combine(values, static) if per_block else scene
        return _planes(s, row0, rows, stored)[0].stack()  # (rows, W, 3)

    starts = jnp.arange(n, dtype=jnp.int32) * rows
    blocks = jax.lax.map(block, (starts, arrays if per_block else None))  # (n, rows, W, 3)
    cam = scene.camera
    return blocks.reshape(n * rows, cam.width, 3)[:cam.height]


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _blocked_derivatives(scene: Scene, stored: bool = True):
    """The image, in one piece up to :data:`FORWARD_TILE_RAYS` rays and in blocks above;
    its derivatives (forward and reverse mode) are those of :func:`_in_blocks` with the
    scene as per-block data."""
    cam, s = scene.camera, scene.options.samples
    if cam.height * cam.width * s * s > FORWARD_TILE_RAYS:
        return _in_blocks(scene, stored)
    return _planes(scene, stored=stored)[0].stack()


@_blocked_derivatives.defjvp
def _blocked_derivatives_jvp(stored, primals, tangents):
    return jax.jvp(lambda s: _in_blocks(s, stored, per_block=True), primals, tangents)


def _image(scene: Scene, stored: bool = True):
    """The image ``(H, W, 3)``, or ``None`` for one of at most :data:`TILE_RAYS` rays.

    Derivatives of larger images go through blocks of rows: at 512^2 and more, XLA's
    reverse mode of the one-piece render streams ~80 image-sized intermediate arrays
    through memory; in blocks they stay in cache (value-and-grad ~1.5x faster at 512^2,
    ~1.7x at 1024^2, and a fraction of the memory). The plain forward render stays in one
    piece up to :data:`FORWARD_TILE_RAYS` rays, where that is faster.
    """
    if row_tiles(scene.camera, scene.options.samples)[1] == 1:
        return None
    return _blocked_derivatives(scene, stored)


def primary_hits(scene: Scene):
    """``(t, object index)`` of the nearest hit of every primary ray (the ``(s*s, H, W)``
    samples of :func:`render_planes`), stored once (:func:`materialise`); ``None`` for
    an image rendered in blocks of rows (over :data:`TILE_RAYS` rays).

    For :func:`render_planes` inside a program that renders scenes of one camera and
    geometry several times, differentiated only in other values: the fitting
    Jacobian's one JVP per free parameter then shades stored hits instead of
    re-selecting the nearest object in each of its loops (value and Jacobian 1.2-1.4x
    faster at 128^2, 2026-12-18). No derivative reaches the camera or the geometry
    through them.
    """
    if row_tiles(scene.camera, scene.options.samples)[1] > 1:
        return None
    d = primary_rays(scene.camera, scene.options.samples)
    return materialise(nearest_distance(V3.of(scene.camera.eye), d, scene.spheres,
                                        scene.planes.rescaled()))


def render_planes(scene: Scene, hits=None) -> tuple[Array, Array, Array]:
    """The red, green and blue planes ``(H, W)`` of :func:`render` (not jit-compiled).

    For losses inside a larger jitted program (the fitting residual): the planes are the
    same computation as ``render(scene)[..., c]`` (equal up to float32 rounding, which XLA
    fuses differently: ~1e-5 in highlights, through ``exp(alpha log b)``), but never
    interleaved into one ``(H, W, 3)``
    array, whose one-hot construction XLA fuses into every consumer (in forward-mode
    Jacobians that costs ~1.7x). The hits are not stored (see :func:`materialise`): the
    fitting Jacobian is one JVP per free parameter, and stored hits would keep them
    from sharing their primal values (value and Jacobian 1.2x slower at 128^2).
    ``hits``: the primary rays' hits, computed and stored once outside the JVPs; the
    fitting residual passes them (``diffphong._render.primary_hits``, an internal helper)
    when no free parameter moves the camera or the geometry. Leave it ``None``.
    """
    scene = checked_scene(scene, camera=True)
    image = _image(scene, stored=False)
    if image is not None:
        return image[..., 0], image[..., 1], image[..., 2]
    c, _ = _planes(scene, stored=False, given=hits)
    return c.x, c.y, c.z


def _render(scene: Scene, aux: bool, stored: bool = True):
    if not aux:
        image = _image(scene, stored)
        image = _planes(scene, stored=stored)[0].stack() if image is None else image
        # Stored too (``stored``): a loss over the image (a reduction) would otherwise
        # fuse the whole render into its loop, which XLA:CPU runs far slower than the
        # render itself (mean(render) took 1.7-2x the render at 128^2 and 512^2).
        return materialise((image,))[0] if stored else image
    colour, hit = _planes(scene)
    image = colour.stack()
    s = scene.options.samples
    if s % 2:
        k = s * s // 2
        c = _public(hit)
        depth, normal, oid, mask = c.t[k], c.normal[k], c.object_id[k], c.hit[k]
    else:
        centre = primary_rays(scene.camera, 1)
        c = _public(nearest_hit(V3.of(scene.camera.eye), centre, scene.spheres,
                                scene.planes.rescaled()))
        depth, normal, oid, mask = c.t[0], c.normal[0], c.object_id[0], c.hit[0]
    return RenderOutput(image=image, depth=depth, normal=normal, object_id=oid, hit=mask)


@jit(arrays_only=True)
def _render_jit(scene: Scene):
    return _render(scene, aux=False)


@jit(arrays_only=True)
def _render_aux_jit(scene: Scene):
    return _render(scene, aux=True)


def render(scene: Scene) -> Float[Array, "h w 3"]:
    """Render ``scene`` to a linear RGB image of shape ``(height, width, 3)`` (jit-compiled).

    Differentiable with respect to every float leaf of the scene.
    """
    # (not a JAX error about an "abstract array" from inside the jit)
    return _render_jit(checked_scene(scene, camera=True))


def render_aux(scene: Scene) -> RenderOutput:
    """Like :func:`render`, plus depth, normal, object id and hit-mask buffers."""
    return _render_aux_jit(checked_scene(scene, camera=True))


def render_nojit(scene: Scene, aux: bool = False):
    """The same computation as :func:`render` without ``jit`` (for checks and debugging);
    with ``aux=True`` that of :func:`render_aux` (a :class:`RenderOutput`)."""
    return _render(checked_scene(scene, camera=True), aux=aux)
