"""Vectors as triples of arrays, and numerically safe primitives.

Inside the renderer a vector (or an RGB colour) is a :class:`V3`: three separate arrays
``x, y, z`` of the pixel shape, or three scalars for a scene constant. Dot products, norms
and broadcasting against scene constants are then plain elementwise arithmetic, which XLA
fuses and vectorises well on CPU, in the forward and in the backward pass (a stacked
``(..., 3)`` array would need reductions over a length-3 axis, or slices and pads).

The safe primitives use the double-``where`` trick: the unsafe operation is evaluated on a
substituted safe input where it would be singular, then the result is selected, so that
no NaN or inf appears in either the forward or the backward pass.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

TINY = 1e-12


class V3(NamedTuple):
    """A 3-vector (or RGB colour) of arrays or scalars; arithmetic is componentwise."""

    x: object
    y: object
    z: object

    @staticmethod
    def of(a) -> V3:
        """Split an array ``(3,)`` (or ``(3, ...)``) into a V3."""
        return V3(a[0], a[1], a[2])

    @staticmethod
    def from_last(a) -> V3:
        """Split an array ``(..., 3)`` along its last axis."""
        return V3(a[..., 0], a[..., 1], a[..., 2])

    def stack(self):
        """An array ``(..., 3)`` of the three components (see :func:`stack3`)."""
        return stack3(self.x, self.y, self.z)

    def map(self, f) -> V3:
        return V3(f(self.x), f(self.y), f(self.z))

    def __add__(self, o):
        o = o if isinstance(o, V3) else V3(o, o, o)
        return V3(self.x + o.x, self.y + o.y, self.z + o.z)

    __radd__ = __add__

    def __sub__(self, o):
        o = o if isinstance(o, V3) else V3(o, o, o)
        return V3(self.x - o.x, self.y - o.y, self.z - o.z)

    def __rsub__(self, o):
        return V3(o, o, o) - self

    def __mul__(self, o):
        if isinstance(o, V3):
            return V3(self.x * o.x, self.y * o.y, self.z * o.z)
        return V3(self.x * o, self.y * o, self.z * o)

    __rmul__ = __mul__

    def __truediv__(self, s):
        return V3(self.x / s, self.y / s, self.z / s)

    def __neg__(self):
        return V3(-self.x, -self.y, -self.z)


def dot(a: V3, b: V3):
    return a.x * b.x + a.y * b.y + a.z * b.z


def cross(a: V3, b: V3) -> V3:
    return V3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def where3(cond, a: V3, b: V3) -> V3:
    """Componentwise ``jnp.where`` for V3 values (scalars broadcast)."""
    a = a if isinstance(a, V3) else V3(a, a, a)
    b = b if isinstance(b, V3) else V3(b, b, b)
    return V3(jnp.where(cond, a.x, b.x), jnp.where(cond, a.y, b.y), jnp.where(cond, a.z, b.z))


def safe_sqrt(x):
    """``sqrt(x)`` for ``x > TINY**2``, else 0, with gradient 0 there (not inf)."""
    ok = x > TINY * TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(v: V3):
    """Euclidean norm with gradient 0 (not NaN) at the zero vector."""
    return safe_sqrt(dot(v, v))


def safe_inv_norm(v: V3):
    """``1 / |v|``, and 0 for the zero vector."""
    return inv_sqrt(dot(v, v))


@jax.custom_jvp
def inv_sqrt(sq):
    """``1 / sqrt(sq)`` for ``sq > TINY**2``, else 0 (with derivative 0).

    The derivative ``-y^3 / 2`` is written in the value ``y`` itself: multiplications
    only, where autodiff's chain through the square root and the reciprocal adds two
    divisions per point, each stored by XLA:CPU in a loop of its own (value-and-grad of
    every scene value 1.06-1.09x faster at 128^2, 1.02-1.03x at 512^2, 2026-12-18).
    """
    ok = sq > TINY * TINY
    return jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


@inv_sqrt.defjvp
def _inv_sqrt_jvp(primals, tangents):
    (sq,), (dsq,) = primals, tangents
    y = inv_sqrt(sq)
    return y, (-0.5 * (y * y * y)) * dsq


@jax.custom_jvp
def unit_and_length(v: V3):
    """``(v / |v|, |v|)``, and ``(0, 0)`` for ``|v| <= TINY``.

    Differentiated as ``dl = (dv - l (l . dv)) / |v|``, ``d|v| = l . dv``, not through
    ``1 / |v|``'s ``-|v|^-3 / 2``: for a point ~1e-12 from a light, the reverse pass
    multiplied by |v|^-3 = 1e36 and overflowed in float32 (a light 1.4e-12 from a
    visible point, diffuse 3e7: inf / NaN gradients where the true ones are ~1e27; a
    review). The value is the same computation as ``v * safe_inv_norm(v)``.
    """
    sq = dot(v, v)
    inv = inv_sqrt(sq)
    return v * inv, sq * inv


@unit_and_length.defjvp
def _unit_and_length_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    sq = dot(v, v)
    inv = inv_sqrt(sq)
    l = v * inv
    along = dot(l, dv)
    return (l, sq * inv), ((dv - l * along) * inv, along)


def safe_normalize(v: V3) -> V3:
    """``v / |v|``; the zero vector maps to the zero vector."""
    return v * safe_inv_norm(v)


@jax.custom_jvp
def scale_free(v, m):
    """``v / m`` (``v`` where ``m == 0``), for ``m`` the largest ``|component|`` of the
    vector or equation ``v`` belongs to, whose every use is invariant to its scale.

    Its derivative drops the scale's own term ``-v dm / m^2``: that term lies along ``v``,
    which the result's users do not see (a direction normalised, a plane equation), so the
    gradients they give are exact; and it would overflow for small ``m`` (``m^2`` below the
    float type's range: a light direction of length 1e-253 in float64 gave NaN). For ``m``
    below the smallest normal number (which scene files refuse) the derivative is 0.
    """
    return v / jnp.where(m > 0, m, 1.0)


@scale_free.defjvp
def _scale_free_jvp(primals, tangents):
    v, m = primals
    dv, _ = tangents
    s = jnp.where(m > 0, m, 1.0)
    normal = m >= jnp.finfo(jnp.result_type(m)).tiny
    return v / s, jnp.where(normal, dv / jnp.where(normal, s, 1.0), 0.0)


def unit_direction(v: V3) -> V3:
    """``v / |v|`` for a direction given in a scene (a light's, the camera's ``target - eye``
    and ``up``), of any length the float type holds; the zero vector maps to zero.

    ``v`` is divided by its largest ``|component|`` first (:func:`scale_free`):
    :func:`safe_normalize` alone squares it, which under- or overflows for lengths far
    from 1 (float32: below ~1e-12 it counted as zero, above ~1e19 as infinite). The
    derivative is that of the render: every user normalises, so nothing sees the
    direction's length.
    """
    m = jnp.maximum(jnp.maximum(jnp.abs(v.x), jnp.abs(v.y)), jnp.abs(v.z))
    return safe_normalize(v.map(lambda c: scale_free(c, m)))


def safe_pow(base, exponent, threshold=1e-10):
    """``base ** exponent`` for ``base > threshold``, else 0 (and 1 where exponent == 0).

    Used for the specular lobe ``max(r.v, 0)^alpha`` and the spot falloff: bases at or below
    ``threshold`` give 0 with zero gradient, so neither ``log(0)`` nor ``0^(alpha - 1)``
    reaches the backward pass.
    """
    ok = base > threshold
    b = jnp.where(ok, base, 1.0)
    # exp(e log b) rather than b ** e: XLA:CPU lowers a float ``power`` to a scalar libm
    # call per element, while exp and log are vectorised (the specular pow was 40 % of a
    # 512^2 render). The derivatives are the same expressions; the relative error is
    # ~eps |e log b|, ~1e-5 in float32 for the largest highlights' exponents.
    x = exponent * jnp.log(b)
    # Where exp(x) underflows to 0, its forward-mode tangent exp(x) (log b de + e db / b)
    # is 0 * inf for huge exponents (e db / b overflows: float32, alpha = 1e30, gave NaN
    # JVPs of an image that was finite): 0 there, with a zero derivative.
    live = x > float(np.log(jnp.finfo(jnp.result_type(b)).tiny))
    power = jnp.where(live, jnp.exp(jnp.where(live, x, 0.0)), 0.0)
    return jnp.where(ok, power, jnp.where(exponent == 0, 1.0, 0.0))


def safe_div(num, den, eps=TINY):
    """``num / den`` where ``|den| > eps``, else 0, with finite gradients."""
    ok = jnp.abs(den) > eps
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _one_hot_stack(x, y, z):
    x, y, z = jnp.broadcast_arrays(x, y, z)
    e = jnp.eye(3, dtype=jnp.result_type(x))
    return x[..., None] * e[0] + y[..., None] * e[1] + z[..., None] * e[2]


@jax.custom_jvp
def stack3(x, y, z):
    """``(..., 3)``: the three arrays (or scalars) along a new last axis.

    The value is ``x e0 + y e1 + z e2`` with one-hot ``e_i`` rather than ``jnp.stack``:
    XLA on CPU fuses a trailing-axis concatenate with its producers into a per-element
    branch that recomputes the whole shading for each channel and does not vectorise (a
    two-light render took ~100x longer); the one-hot sum fuses into one vectorised loop.

    The derivative is a concatenate of the three tangents, stored first
    (:func:`_stored_linear`), not the one-hot sum's own: reverse mode would transpose
    that into a sum over the length-3 axis of the cotangent times ``e_i`` per channel,
    which XLA:CPU hands to YNNPACK as reductions ~30x slower than slicing (1 ms for the
    three channels of a 128^2 image). The concatenate's transpose is three slices of the
    cotangent, stored once; its producers cannot fuse into it in forward mode, as they
    are stored. Losses with a cotangent that differs from pixel to pixel (a squared error
    against a target) paid this in every value-and-grad; ``mean(render)``'s constant
    cotangent was folded away.
    """
    return _one_hot_stack(x, y, z)


@stack3.defjvp
def _stack3_jvp(primals, tangents):
    out = _one_hot_stack(*primals)
    shape = jnp.shape(out)[:-1]
    ts = tuple(jnp.broadcast_to(t, shape) for t in tangents)
    return out, jnp.stack(_stored_linear(out, ts), axis=-1)


def _always(x):
    """A ``True`` that XLA cannot fold: the low bit of ``x``'s first value, set."""
    first = jnp.ravel(jax.lax.stop_gradient(x))[0]
    if jnp.issubdtype(first.dtype, jnp.floating):
        ints = {2: jnp.int16, 4: jnp.int32, 8: jnp.int64}[first.dtype.itemsize]
        first = jax.lax.bitcast_convert_type(first, ints)
    return (first | 1) != 0


def _stored_linear(primal, ts):
    """``ts`` unchanged, stored: a conditional (see :func:`materialise`) whose predicate is
    taken from ``primal``. Used on tangents, the map stays linear in them, and reverse mode
    transposes it into the same conditional on the cotangents."""
    return jax.lax.cond(_always(primal), lambda t: t,
                        lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), ts)


@jax.custom_jvp
def materialise(xs):
    """``xs`` (a tuple of arrays) unchanged, computed once into memory.

    XLA:CPU fuses cheap elementwise chains into every loop that consumes them, so a
    value read by several loops is recomputed in each (the nearest-hit selection: ~50
    operations per point in each of the shading loops). A conditional is a boundary
    XLA cannot fuse across, so its operands are stored once; its predicate is always
    true but depends on the data (the low bit of the first value, set), so it cannot be
    folded away. Tangents pass through unchanged (the primal only is stored).

    Where not to use it: under ``vmap`` the predicate is batched and the conditional
    becomes a select, no boundary and 1-5 % slower (batched renders leave it out); XLA
    does not merge identical conditionals, so in a program of several JVPs (the fitting
    Jacobian, one JVP per free parameter) each would get its own copy, and the primal
    values downstream would no longer be shared between them.
    """
    return _stored_linear(jax.tree_util.tree_leaves(xs)[0], xs)


@materialise.defjvp
def _materialise_jvp(primals, tangents):
    return materialise(primals[0]), tangents[0]
