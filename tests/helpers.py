"""Shared test helpers: scene builders, a central finite-difference gradient, tree compare,
primitive counts of a jaxpr."""

from __future__ import annotations

import collections

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np

import diffphong as dp


def example_scene(width=48, height=36, shadows=False, model="phong", samples=1):
    """The scene of SPEC section 6, built through the Python API."""
    cam = dp.Camera([0, 1.5, 5], [0, 0.5, 0], [0, 1, 0], 45, width, height)
    mats = dp.Materials(
        ka=[[0.1] * 3, [0.1] * 3],
        kd=[[0.7, 0.2, 0.2], [0.3, 0.6, 0.3]],
        ks=[[0.5] * 3, [0.1] * 3],
        alpha=[32, 8],
        ke=0.0,
        names=("red", "floor"),
    )
    spheres = dp.Spheres([[0, 0.5, 0]], [1.0], [0])
    planes = dp.Planes([[0, 1, 0, 0.5]], [1])
    lights = dp.Lights(
        ("point", "directional"),
        position=[[3, 4, 3], [0, 0, 0]],
        direction=[[0, 0, 0], [-1, -1, -0.5]],
        ambient=[[0.1] * 3, [0] * 3],
        diffuse=[[20] * 3, [0.3, 0.3, 0.4]],
        specular=[[20] * 3, [0.2] * 3],
    )
    opts = dp.RenderOptions(
        global_ambient=[0.05] * 3, shadows=shadows, model=model, samples=samples
    )
    return dp.Scene(cam, mats, spheres, planes, lights, opts)


def central_difference(f, x, h=1e-6):
    """Central finite-difference gradient of scalar ``f`` at the array ``x`` (float64)."""
    x = np.asarray(x, dtype=np.float64)
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        g[idx] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * h)
    return g


def tree_allclose(a, b, rtol=1e-6, atol=1e-8):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb)
    )


def lights_from_rows(kinds, rows):
    """``dp.Lights`` from one dict per light (missing keys take the SPEC defaults)."""

    def col(key, default, size=3):
        return [np.broadcast_to(np.asarray(r.get(key, default), float), (size,)) for r in rows]

    return dp.Lights(
        tuple(kinds),
        position=col("position", 0.0),
        direction=col("direction", 0.0),
        ambient=col("ambient", 0.0),
        diffuse=col("diffuse", 0.0),
        specular=col("specular", 0.0),
        attenuation=col("attenuation", [0.0, 0.0, 1.0]),
        cutoff=[float(r.get("cutoff", 90.0)) for r in rows],
        exponent=[float(r.get("exponent", 0.0)) for r in rows],
        smooth=[float(r.get("smooth", 0.0)) for r in rows],
    )


def primitive_counts(jaxpr, counts=None) -> collections.Counter:
    """How often each primitive occurs in ``jaxpr``, nested programs included."""
    counts = collections.Counter() if counts is None else counts
    for e in jaxpr.eqns:
        counts[e.primitive.name] += 1
        for param in e.params.values():
            for sub in param if isinstance(param, (tuple, list)) else [param]:
                if isinstance(sub, jex.core.ClosedJaxpr):
                    primitive_counts(sub.jaxpr, counts)
                elif isinstance(sub, jex.core.Jaxpr):
                    primitive_counts(sub, counts)
    return counts
