"""Numerically safe primitives whose gradients are finite everywhere.

Each uses the double-``where`` trick: the unsafe operation is evaluated on a substituted
safe input where it would be singular, and the result is then selected, so that no NaN or
inf is produced in either the forward or the backward pass.
"""

from __future__ import annotations

import jax.numpy as jnp

TINY = 1e-12


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm with gradient 0 (not NaN) at the zero vector."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    ok = sq > TINY * TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_normalize(x, axis=-1):
    """``x / |x|`` along ``axis``; the zero vector maps to the zero vector."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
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


def dot(a, b):
    return jnp.sum(a * b, axis=-1)
