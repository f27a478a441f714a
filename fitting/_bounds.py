"""Bounds by reparameterisation: the solver works on unconstrained ``u``, the renderer
sees natural values ``x = T(u)`` inside their bounds, so nothing is clamped in the renderer.

- ``unit`` [0, 1] and ``box`` [lo, hi]: ``x = lo + (hi - lo) sigmoid(u)``;
- ``scaled`` (0, hi]: ``x = hi sigmoid(u)`` (log-like near 0, so shininess is well scaled);
- ``positive`` (lo, inf), lo >= 0: ``x = lo + exp(u)``;  ``nonneg`` [0, inf):
  ``x = softplus(u)``;
- ``free``: ``x = u``.

An initial value exactly on a closed bound (ks = 0, say) starts ``NUDGE`` of the range
inside it, since the transform reaches the bound only in the limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._params import Bound, FitError, ParamView

NUDGE = 1e-4


def _forward(bound: Bound, u):
    k = bound.kind
    if k in ("unit", "box"):
        return bound.lo + (bound.hi - bound.lo) * jax.nn.sigmoid(u)
    if k == "scaled":
        return bound.hi * jax.nn.sigmoid(u)
    if k == "positive":
        return bound.lo + jnp.exp(u)  # (lo = 0 adds an exact 0)
    if k == "nonneg":
        return jax.nn.softplus(u)
    return u


def _inverse(bound: Bound, x: np.ndarray, nudge: float = NUDGE) -> np.ndarray:
    k = bound.kind
    x = np.asarray(x, dtype=np.float64)
    if k in ("unit", "box", "scaled"):
        lo = 0.0 if k == "scaled" else bound.lo
        w = bound.hi - lo
        z = np.clip((x - lo) / w, nudge, 1 - nudge)
        return np.log(z) - np.log1p(-z)
    if k == "positive":
        return np.log(x - bound.lo)
    if k == "nonneg":
        x = np.maximum(x, nudge)
        return x + np.log(-np.expm1(-x))  # inverse softplus, stable for large x
    return x


def check_initial(view: ParamView, theta0: np.ndarray) -> None:
    """Raise :class:`FitError` naming any initial value outside its bounds."""
    for spec, sl in view.slices():
        x = np.asarray(theta0[sl])
        if not spec.bound.contains(x):
            raise FitError(
                f"initial value of {spec.name} = {[float(f'{v:.6g}') for v in x.ravel()]} "
                f"is outside its "
                f"bounds {spec.bound.describe()}"
            )


def component_bounds(view: ParamView) -> tuple[np.ndarray, np.ndarray]:
    """The lower and upper bound of every component of the free vector (``-inf``/``inf``
    where there is none)."""
    lo = np.concatenate([np.full(s.size, s.bound.lo, float) for s in view.specs])
    hi = np.concatenate([np.full(s.size, s.bound.hi, float) for s in view.specs])
    return lo, hi


def to_natural(view: ParamView, u):
    """Unconstrained vector -> natural values (JAX, differentiable)."""
    parts = [_forward(spec.bound, u[..., sl]) for spec, sl in view.slices()]
    return jnp.concatenate(parts, axis=-1) if parts else u


def to_unconstrained(view: ParamView, theta: np.ndarray, nudge: float = NUDGE) -> np.ndarray:
    """Natural values -> unconstrained vector (numpy, on the host); values within
    ``nudge`` of a closed bound (a fraction of a bounded range; absolute for values >= 0)
    move that far inside it."""
    theta = np.asarray(theta, dtype=np.float64)
    return np.concatenate([_inverse(spec.bound, theta[..., sl], nudge)
                           for spec, sl in view.slices()], axis=-1)


def random_natural(view: ParamView, theta0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random start within bounds: uniform in bounded ranges (log-uniform for shininess in
    [1, hi]), and within +-(|x0| + 1) of the initial value for unbounded ones."""
    out = np.array(theta0, dtype=np.float64)
    for spec, sl in view.slices():
        b, x0 = spec.bound, out[sl]
        n = x0.shape
        if b.kind in ("unit", "box"):
            out[sl] = rng.uniform(b.lo, b.hi, n)
        elif b.kind == "scaled":
            out[sl] = np.exp(rng.uniform(0.0, np.log(b.hi), n))
        elif b.kind in ("positive", "nonneg"):
            x0 = x0 - b.lo  # (from the bound: a positive one's lo)
            out[sl] = b.lo + x0 * np.exp(rng.uniform(-1.0, 1.0, n)) \
                + (x0 == 0) * rng.uniform(0, 1, n)
        else:
            out[sl] = x0 + rng.uniform(-1.0, 1.0, n) * (np.abs(x0) + 1.0)
    return out
