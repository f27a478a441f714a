"""Many scenes of one structure rendered together: stacked pytrees, rendered
:func:`lanes` at a time (vmapped) by one compiled program, one call after another."""

from __future__ import annotations

import operator
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from diffphong._compile import jit
from diffphong._render import _render
from diffphong._scene import Scene, _check_camera, shown, structure_difference

from ._errors import integer_at_least

#: Scenes rendered side by side (vmapped) in each call of a batch, on a CPU and on
#: accelerators. A fixed number: XLA fuses a vmapped render differently for each batch
#: size, so that one vmap over a whole batch gave images whose last float32 bits
#: depended on the batch size, and a dataset's bytes on ``--n`` and ``--chunk`` (at 24^2,
#: 306 of 1152 values of one image, up to 6.3e-6, between batches of 8 and 64).
LANES = {"cpu": 8}
ACCELERATOR_LANES = 64


def lanes() -> int:
    """:data:`LANES` for the default backend (``ACCELERATOR_LANES`` off the CPU)."""
    return LANES.get(jax.default_backend(), ACCELERATOR_LANES)


def _one(scene):
    # The hits are not stored (``diffphong._safe.materialise``): under ``vmap`` its
    # conditional becomes a select, which costs a batch 1-5 % instead of saving ~10 %.
    return _render(scene, aux=False, stored=False)


#: One vmapped render of :func:`lanes` scenes (jit-compiled; every leaf of a scene is an
#: array): the only program that renders batches, so that it is the same for every batch.
_render_lanes = jit(jax.vmap(_one), arrays_only=True)


def render_stacked(stacked: Scene) -> jax.Array:
    """``render`` of every scene of a stacked scene: ``(n, H, W, 3)``. Each image's bits
    depend neither on ``n`` nor on the scenes beside it: the scenes are rendered
    :func:`lanes` at a time by one compiled program of fixed shapes (the last group padded
    with copies of the last scene). A loop inside one program had not done this: a batch
    of one group was fused differently from a batch of several."""
    n = batch_size(stacked)
    if n == 0:
        raise ValueError("render_stacked: no scenes given (a leading axis of length 0)")
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(stacked)):
        return jax.vmap(_one)(stacked)  # inside jit / vmap / grad: one vmap, traced
    k = lanes()
    host = jax.tree_util.tree_map(np.asarray, stacked)  # (slices of host arrays are views)
    _check_cameras(host.camera)
    host = pad_batch(host, -(-n // k) * k)
    parts = [_render_lanes(jax.tree_util.tree_map(lambda x, a=a: x[a:a + k], host))
             for a in range(0, n, k)]  # dispatched asynchronously, one after another
    return (parts[0] if len(parts) == 1 else jnp.concatenate(parts))[:n]


def _check_cameras(cameras) -> None:
    """The check :func:`diffphong.render` makes of one camera, for each of a stacked
    batch's (host arrays): a target at the eye had rendered black. The exact check runs
    only for cameras not clearly valid (it costs ~36 us a camera, a third of a 16^2
    render of 256 scenes)."""
    eye, target, up, fov = (np.asarray(getattr(cameras, k), np.float64)
                            for k in ("eye", "target", "up", "fov_y"))
    f = target - eye
    with np.errstate(all="ignore"):
        lengths = np.linalg.norm(f, axis=-1) * np.linalg.norm(up, axis=-1)
        sine = np.linalg.norm(np.cross(f, up), axis=-1) / lengths
        clear = (np.linalg.norm(f, axis=-1) > 1e-3) & (sine > 1e-3) & (fov > 1e-3) & (
            fov < 179.0)
    for j in np.flatnonzero(~clear):
        _check_camera(jax.tree_util.tree_map(lambda x, j=j: x[j], cameras), f"scenes[{j}]")


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
    """One scene whose every array leaf has a leading axis of length ``len(scenes)``.

    All scenes must share one structure: the same static fields (image size, samples,
    render switches, light kinds, material names and assignments) and leaf shapes;
    otherwise a ``ValueError`` names the first scene that differs from scene 0.
    """
    return jax.tree_util.tree_map(jnp.asarray, stack_host(scenes))


def stack_host(scenes: Sequence[Scene]) -> Scene:
    """Like :func:`stack_scenes`, with NumPy leaves (no device work, no compilation)."""
    scenes = list(scenes)
    if not scenes:
        raise ValueError("stack_scenes: no scenes given")
    flat = [jax.tree_util.tree_flatten(s) for s in scenes]
    leaves0, treedef = flat[0]
    sig0 = [_signature(x) for x in leaves0]
    for i, (leaves, td) in enumerate(flat[1:], start=1):
        if td != treedef or [_signature(x) for x in leaves] != sig0:
            diff = (structure_difference(scenes[0], scenes[i])
                    if isinstance(scenes[0], Scene) and isinstance(scenes[i], Scene) else None)
            raise ValueError(
                f"stack_scenes: scene {i} has a different structure from scene 0 ("
                + (f"{diff})" if diff else "image size, render switches, light kinds, "
                   "materials and object counts must match)"))
    columns = zip(*(leaves for leaves, _ in flat))
    return jax.tree_util.tree_unflatten(treedef, [np.stack(c) for c in columns])


def _signature(x):
    if isinstance(x, np.ndarray | jax.Array):
        return x.shape, x.dtype
    return np.shape(x), np.asarray(x).dtype


def index_scene(stacked: Scene, i: int) -> Scene:
    """Scene ``i`` of a stacked scene (``-n <= i < n``; JAX arrays had clamped an index
    past the end to the last scene)."""
    n = batch_size(stacked)
    if not isinstance(i, jax.core.Tracer):  # (a traced index is JAX's to clamp)
        try:
            k = None if isinstance(i, bool | np.bool_) else operator.index(i)
        except TypeError:
            k = None
        if k is None or not -n <= k < n:
            raise IndexError(f"i = {shown(i)}: must be an integer in [-{n}, {n}) for a stacked "
                             f"scene of {n}")
    return jax.tree_util.tree_map(lambda x: x[i], stacked)


def batch_size(stacked) -> int:
    """The length of the leading axis of a stacked scene; a single scene is a
    ``ValueError`` (its first leaf's length, 3, had been taken for one)."""
    if isinstance(stacked, Scene):
        eye = stacked.camera.eye
        if np.ndim(eye) != 2:
            raise ValueError(f"a single scene, not a stacked one (its camera.eye has shape "
                             f"{np.shape(eye)}, not (n, 3)): pass a list of scenes, or "
                             f"stack_scenes(scenes)")
        return int(np.shape(eye)[0])
    return int(jax.tree_util.tree_leaves(stacked)[0].shape[0])


#: :func:`auto_chunk` aims at this many rays per chunk stacked on the host (each rendered
#: :func:`lanes` scenes per call; before 2026-12-21 a chunk was one vmapped call, and at
#: 128^2 chunks of 16 scenes rendered ~1.8x faster per image than chunks of 64).
RAYS_PER_CALL = 2**18


def auto_chunk(scene: Scene) -> int:
    """Scenes per chunk for scenes like ``scene``: ``RAYS_PER_CALL`` rays, 1-64."""
    cam, s = scene.camera, scene.options.samples
    return int(np.clip(RAYS_PER_CALL // (cam.width * cam.height * s * s), 1, 64))


def render_batch(
    scenes: Sequence[Scene] | Scene,
    *,
    chunk: int | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Render many scenes of one structure; returns ``(n, H, W, 3)`` (NumPy).

    ``scenes`` is a list of scenes or an already stacked scene. They are stacked on the
    host in chunks of ``chunk`` scenes (default :func:`auto_chunk`) and each chunk is
    rendered by :func:`render_stacked` (:func:`lanes` scenes per call of one compiled
    program), with a tqdm progress bar when ``progress`` is true. Stacking, slicing and
    padding happen on the host, and the next chunk is stacked while the previous one
    renders.
    """
    if not isinstance(scenes, Scene):
        scenes = list(scenes)
    if chunk is None:
        first = scenes if isinstance(scenes, Scene) else (scenes[0] if scenes else None)
        chunk = auto_chunk(first) if first is not None else 1
    chunk = integer_at_least("chunk", chunk, 1)
    if isinstance(scenes, Scene):
        host = jax.tree_util.tree_map(np.asarray, scenes)
        n = batch_size(host)
        get = lambda a, b: jax.tree_util.tree_map(lambda x: x[a:b], host)  # noqa: E731
    else:
        scenes = list(scenes)
        n = len(scenes)
        get = lambda a, b: stack_host(scenes[a:b])  # noqa: E731
    if n == 0:
        raise ValueError("render_batch: no scenes given")
    size = min(chunk, n)
    out = []
    pending = None  # (device images, count): chunk k renders while chunk k + 1 is stacked
    with tqdm(total=n, unit="img", disable=not progress, desc="render") as bar:
        for start in range(0, n + size, size):
            if start < n:
                stop = min(start + size, n)
                nxt = (render_stacked(get(start, stop)), stop - start)
            else:
                nxt = None
            if pending is not None:
                out.append(np.asarray(pending[0])[: pending[1]])
                bar.update(pending[1])
            pending = nxt
    return np.concatenate(out)


def pad_batch(stacked: Scene, size: int) -> Scene:
    """Pad a stacked scene to ``size`` with copies of its last scene (on the host)."""
    m = batch_size(stacked)
    if m == size:
        return stacked
    if m > size:
        raise ValueError(f"pad_batch: batch of {m} is larger than {size}")
    return jax.tree_util.tree_map(
        lambda x: np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[-1:], size - m, 0)]),
        stacked,
    )
