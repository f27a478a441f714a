"""Primary rays of the pinhole camera (SPEC section 1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._safe import TINY, V3, cross, dot, safe_normalize, unit_direction
from ._scene import Camera, _size, require_part


def _frame(camera: Camera) -> tuple[V3, V3, V3]:
    f = unit_direction(V3.of(camera.target) - V3.of(camera.eye))
    r = safe_normalize(cross(f, unit_direction(V3.of(camera.up))))
    u = cross(r, f)
    return f, r, u


def camera_frame(camera: Camera) -> tuple[Array, Array, Array]:
    """``(f, r, u)``: the camera's forward, right and up unit vectors, arrays ``(3,)``
    (SPEC section 1: ``f = normalize(target - eye)``, ``r = normalize(cross(f, up))``,
    ``u = cross(r, f)``). ``r`` and ``u`` are zero where ``up`` is parallel to ``f``."""
    _one_camera(camera)
    return tuple(jnp.stack(list(v)) for v in _frame(camera))


def _one_camera(camera) -> None:
    """Errors for what is not one :class:`Camera` (a scene, a stacked batch)."""
    require_part(camera, Camera, "camera")
    if jnp.ndim(camera.eye) != 1:  # (a stacked camera's rows had been taken for x, y, z)
        raise ValueError(f"camera.eye has shape {jnp.shape(camera.eye)}, not (3,): one "
                         f"camera, not a stacked batch of them (eqx.filter_vmap maps over one)")


def sample_offsets(samples: int, dtype) -> Float[Array, "k 2"]:
    """The ``s x s`` grid of sub-pixel offsets ``((a + 0.5)/s, (b + 0.5)/s)``;
    ``samples``: an integer >= 1 (1.5 had given offsets past the pixel, 0 no rays)."""
    samples = _size("samples", samples)
    g = (jnp.arange(samples, dtype=dtype) + 0.5) / samples
    sy, sx = jnp.meshgrid(g, g, indexing="ij")
    return jnp.stack([sx.ravel(), sy.ravel()], axis=-1)


def primary_rays(camera: Camera, samples: int = 1, row0=0, rows: int | None = None) -> V3:
    """Unit ray directions, each component of shape ``(s*s, H, W)`` (origin: the eye).

    ``row0``, ``rows``: only the image rows ``row0 .. row0 + rows - 1`` (shape
    ``(s*s, rows, W)``); ``row0`` may be traced. Rows past the image's last row continue
    the same formula.
    """
    dtype = camera.eye.dtype
    W, H = camera.width, camera.height
    f, r, u = _frame(camera)
    tan_half = jnp.tan(jnp.deg2rad(camera.fov_y) / 2)
    off = sample_offsets(samples, dtype)  # (k, 2)
    j = jnp.arange(W, dtype=dtype)[None, None, :] + off[:, 0, None, None]  # (k, 1, W)
    rows_i = jnp.arange(H if rows is None else rows, dtype=dtype)
    if rows is not None:
        rows_i = rows_i + jnp.asarray(row0).astype(dtype)  # integers: exact in float
    i = rows_i[None, :, None] + off[:, 1, None, None]  # (k, rows, 1)
    x = (2 * j / W - 1) * (tan_half * (W / H))  # (k, 1, W)
    y = (1 - 2 * i / H) * tan_half  # (k, rows, 1)
    # The frame is orthonormal (u = r x f; r and u are zero together for a degenerate
    # frame), so |x r + y u + f|^2 = x^2 |r|^2 + y^2 |u|^2 + |f|^2, a column term plus a
    # row term, and so is each component: a pixel costs one add, one rsqrt and three
    # multiply-adds instead of its own dot product and a double-where normalisation
    # (forward render 1.06-1.24x faster, value-and-grad 1.07-1.12x, 2026-12-18). The
    # floor (|f|^2 = 1 unless target == eye) keeps the degenerate frame finite, as
    # safe_normalize did.
    col = x * x * dot(r, r) + jnp.maximum(dot(f, f), TINY * TINY)
    inv = jax.lax.rsqrt(col + y * y * dot(u, u))  # (k, rows, W)
    return V3(*((x * rc + (y * uc + fc)) * inv for rc, uc, fc in zip(r, u, f)))


def generate_rays(camera: Camera, samples: int = 1) -> tuple[Array, Float[Array, "h w k 3"]]:
    """Ray origin ``(3,)`` and unit directions ``(H, W, s*s, 3)`` for every sub-pixel sample.

    Pixel (i, j), offset (sx, sy): ``x = (2 (j + sx) / W - 1) tan(fov/2) W/H``,
    ``y = (1 - 2 (i + sy) / H) tan(fov/2)``, direction ``normalize(x r + y u + f)``.
    """
    _one_camera(camera)
    d = primary_rays(camera, samples).stack()  # (k, H, W, 3)
    return camera.eye, jnp.moveaxis(d, 0, 2)
