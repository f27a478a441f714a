"""Many scenes of one structure rendered in one call: stacked pytrees and ``filter_vmap``."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from diffphong._compile import jit
from diffphong._render import render
from diffphong._scene import Scene

#: ``render`` over a leading batch axis of every leaf of a stacked scene (jit-compiled).
render_stacked = jit(eqx.filter_vmap(render))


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
    leaves0, treedef = jax.tree_util.tree_flatten(scenes[0])
    columns = [[leaf] for leaf in leaves0]
    for i, scene in enumerate(scenes[1:], start=1):
        leaves, td = jax.tree_util.tree_flatten(scene)
        shapes_ok = td == treedef and all(
            np.shape(a) == np.shape(b) and np.asarray(a).dtype == np.asarray(b).dtype
            for a, b in zip(leaves, leaves0)
        )
        if not shapes_ok:
            raise ValueError(
                f"stack_scenes: scene {i} has a different structure from scene 0 (image "
                "size, render switches, light kinds, materials and object counts must match)"
            )
        for column, leaf in zip(columns, leaves):
            column.append(leaf)
    stacked = [np.stack([np.asarray(x) for x in column]) for column in columns]
    return jax.tree_util.tree_unflatten(treedef, stacked)


def index_scene(stacked: Scene, i: int) -> Scene:
    """Scene ``i`` of a stacked scene."""
    return jax.tree_util.tree_map(lambda x: x[i], stacked)


def batch_size(stacked: Scene) -> int:
    """The length of the leading axis of a stacked scene."""
    return int(jax.tree_util.tree_leaves(stacked)[0].shape[0])


def render_batch(
    scenes: Sequence[Scene] | Scene,
    *,
    chunk: int = 64,
    progress: bool = False,
) -> np.ndarray:
    """Render many scenes of one structure; returns ``(n, H, W, 3)`` (NumPy).

    ``scenes`` is a list of scenes or an already stacked scene. They are rendered with
    ``render_stacked`` in chunks of ``chunk`` scenes (the last chunk is padded with copies
    of its last scene, so that one compiled program serves every chunk), with a tqdm
    progress bar when ``progress`` is true. Stacking, slicing and padding happen on the
    host, so no chunk costs more than one compiled call.
    """
    if chunk < 1:
        raise ValueError(f"chunk = {chunk}: must be >= 1")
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
    with tqdm(total=n, unit="img", disable=not progress, desc="render") as bar:
        for start in range(0, n, size):
            stop = min(start + size, n)
            part = get(start, stop)
            images = np.asarray(render_stacked(pad_batch(part, size)))[: stop - start]
            out.append(images)
            bar.update(stop - start)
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
