"""Section 2, gradient cost: for p = 1 .. 13 free scalars of the fitting problem, the time
of the residual's value-and-grad (reverse mode, of ``0.5 |r|^2``) and of fitting's
``Residual.value_and_jacobian`` (forward mode, p tangents through one render), each over
the time of the residual itself.

The p free scalars are the first p components of ``alpha, kd[r, g, b], ka[r, g, b],
ks[r, g, b], lights.0.position[x, y, z]`` (one component each, so every p from 1 to 13 can
be timed). The residual's cost does not depend on which values are free, so it is timed
once, with all 13 free.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
import fitting
from diffphong._compile import jit
from fitting._bounds import to_unconstrained
from fitting._fit import Residual

from . import _problem as P
from ._render_speed import time_ms

ORDER = ("materials.red.alpha", "materials.red.kd", "materials.red.ka", "materials.red.ks",
         "lights.0.position")


def component_specs(scene: dp.Scene) -> list[fitting.ParamSpec]:
    """The 13 free scalars, each as a one-component :class:`fitting.ParamSpec`."""
    out = []
    for spec in fitting.resolve(scene, list(ORDER)):
        if spec.size == 1:
            out.append(spec)
            continue
        for j, lab in enumerate(spec.labels):
            out.append(dataclasses.replace(spec, name=f"{spec.name}[{lab}]",
                                           index=spec.index + (j,), labels=(lab,)))
    order = {name: k for k, name in enumerate(ORDER)}
    return sorted(out, key=lambda s: order[s.name.split("[")[0]])


def _residual(specs, scene, target):
    res = Residual(specs=tuple(specs), maps=(tuple((s, k, k + 1) for k, s in enumerate(specs)),),
                   saturation_aware=False, space="linear", clip=1.0)
    y = jnp.asarray(target, scene.camera.eye.dtype)
    args = ((scene,), (y,), (jnp.ones_like(y),), (jnp.zeros(y.shape, bool),))
    view = fitting.ParamView(list(specs))
    u = jnp.asarray(to_unconstrained(view, np.asarray(view.extract(scene))), y.dtype)
    return res, u, args


@jit
def _forward(res, u, args):
    return res(u, args)


@jit
def _jacobian(res, u, args):
    return res.value_and_jacobian(u, args)


@jit
def _value_and_grad(res, u, args):
    return jax.value_and_grad(lambda v: 0.5 * sum(jnp.sum(r**2) for r in res(v, args)))(u)


def run(size: int, ps, vg_ps, repeats: int, log=print) -> dict:
    """Section 2 at ``size`` x ``size``: ``ps`` free-parameter counts for the Jacobian,
    ``vg_ps`` (a subset) for value-and-grad."""
    truth = P.truth_scene(size)
    target = np.asarray(dp.render(truth))
    view = P.view_of(truth)
    theta = P.perturb(view, np.asarray(view.extract(truth)), 0.1, np.random.default_rng(0))
    start = P.inject(view, truth, theta)  # a point near the optimum, as in a fit
    specs = component_specs(start)
    res, u, args = _residual(specs, start, target)
    fwd_ms = time_ms(lambda: _forward(res, u, args), repeats)
    rows = []
    for p in ps:
        res, u, args = _residual(specs[:p], start, target)
        jac_ms = time_ms(lambda: _jacobian(res, u, args), repeats)
        row = dict(p=p, jacobian_ms=jac_ms, jacobian_over_forward=jac_ms / fwd_ms,
                   jacobian_over_forward_per_param=jac_ms / fwd_ms / p)
        if p in vg_ps:
            vg_ms = time_ms(lambda: _value_and_grad(res, u, args), repeats)
            row.update(vg_ms=vg_ms, vg_over_forward=vg_ms / fwd_ms)
        rows.append(row)
        vg = f", v&g/fwd {row['vg_over_forward']:.1f}" if "vg_ms" in row else ""
        log(f"  p={p:2d}: Jacobian/fwd {row['jacobian_over_forward']:.1f}{vg}")
    out = dict(size=size, residuals=int(target.size), forward_ms=fwd_ms,
               free_order=[s.name for s in specs], rows=rows)
    if len(rows) >= 2:  # marginal cost of one more free parameter (least-squares slope)
        slope = float(np.polyfit([r["p"] for r in rows], [r["jacobian_ms"] for r in rows], 1)[0])
        out.update(jacobian_ms_per_param=slope, jacobian_per_param_over_forward=slope / fwd_ms)
    return out
