"""Numerically safe primitives whose gradients are finite everywhere.

Each uses the double-``where`` trick: the unsafe operation is evaluated on a substituted
safe input where it would be singular, and the result is then selected, so that no NaN or
inf is produced in either the forward or the backward pass.

Vectors inside the renderer are *channel-first*: shape ``(3, ...)``, so that dot products
and norms are sums of three contiguous arrays (XLA vectorises these ~10x better on CPU
than reductions over a trailing axis of length 3).
"""

from __future__ import annotations

import jax.numpy as jnp

TINY = 1e-12


def dot(a, b):
    """Dot product of channel-first vectors ``(3, ...)``."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    """Cross product of channel-first vectors ``(3, ...)``."""
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def col(v, ndim):
    """A ``(3,)`` vector reshaped to ``(3, 1, ..., 1)`` to broadcast against ``(3, ...)``."""
    return jnp.reshape(v, (3,) + (1,) * ndim)


def safe_sqrt(x):
    """``sqrt(x)`` for ``x > TINY**2``, else 0, with gradient 0 there (not inf)."""
    ok = x > TINY * TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(x):
    """Euclidean norm of channel-first ``x`` with gradient 0 (not NaN) at the zero vector."""
    return safe_sqrt(dot(x, x))


def safe_normalize(x):
    """``x / |x|`` for channel-first ``x``; the zero vector maps to the zero vector."""
    sq = dot(x, x)
    ok = sq > TINY * TINY
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return x * inv


def safe_pow(base, exponent, threshold=1e-10):
    """``base ** exponent`` for ``base > threshold``, else 0 (and 1 where exponent == 0).

    Used for the specular lobe ``max(r.v, 0)^alpha`` and the spot falloff: bases at or below
    ``threshold`` give 0 with zero gradient, so neither ``log(0)`` nor ``0^(alpha - 1)``
    reaches the backward pass.
    """
    ok = base > threshold
    b = jnp.where(ok, base, 1.0)
    return jnp.where(ok, b**exponent, jnp.where(exponent == 0, 1.0, 0.0))


def safe_div(num, den, eps=TINY):
    """``num / den`` where ``|den| > eps``, else 0, with finite gradients."""
    ok = jnp.abs(den) > eps
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
