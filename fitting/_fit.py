"""Least-squares recovery of scene parameters from images.

One calling convention (optimistix's): the solver sees ``fn(u, args)`` where ``u`` is the
unconstrained free-parameter vector and ``args`` carries everything fixed (base scenes,
targets, weights). Single fits, multi-start, several images with shared parameters and
batches of targets all go through the same jit-compiled solve (vmapped, or lax.mapped on
CPU: see BATCH_MODES).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optax
import optimistix as optx

import diffphong as dp
from diffphong import Scene
from diffphong._colour import srgb_encode, srgb_encode_jax
from diffphong._compile import jit
from diffphong._render import primary_hits
from diffphong._scene import checked_scene, shown, stacked_size, structure_difference
from diffphong._scene_io import SceneError, check_loadable

from ._bounds import (
    NUDGE,
    check_initial,
    component_bounds,
    random_natural,
    to_natural,
    to_unconstrained,
)
from ._bounds import _forward as bound_forward
from ._params import FitError, ParamSpec, ParamView, available_params, resolve, split_component
from ._result import FitResult
from ._uncertainty import analyse_gram, scale_free_summary

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")
#: Parameter groups (first name component) whose values move the primary rays' hits.
GEOMETRY_GROUPS = ("camera", "spheres", "planes")
NOISE_MODELS = ("gaussian", "poisson", "none")
SPACES = ("linear", "srgb")
# How a batch of items (and the starts of one item) are solved inside the one compiled
# program: "vmap" solves them in lock step (each while-loop step advances every item, until
# the slowest has converged); "map" solves them one after another with lax.map. "auto"
# picks "vmap" on accelerators. On CPU, where vmap gains no arithmetic, it picks "map" for
# the Gauss-Newton family (few, expensive steps: 2-3x faster than vmap, whose steps run
# until the slowest item is done) and for a single item (vmap over one item made Adam and
# BFGS 2-3x slower), and "vmap" for the minimisers (BFGS, Adam) over several items: their
# hundreds of cheap steps are dominated by per-step overhead, which lock step shares (at
# 24^2, 8 Adam fits: 16 ms/fit vmapped against 108 ms/fit mapped).
BATCH_MODES = ("auto", "vmap", "map")


def resolve_batch_mode(batch: str, *, minimiser: bool = False, items: int = 1) -> str:
    """"vmap" or "map" for a :data:`BATCH_MODES` value on the default backend, for
    ``items`` solves (batch items x starts) with a minimiser (BFGS, Adam) or not."""
    if batch not in BATCH_MODES:
        raise FitError(f"batch = {shown(batch)}: must be one of {', '.join(BATCH_MODES)}")
    if batch != "auto":
        return batch
    if jax.default_backend() != "cpu":
        return "vmap"
    return "vmap" if minimiser and items > 1 else "map"


STALL_PATIENCE = 5
LM_TAU = 1e-3
"""LM's initial damping relative to J^T J (Madsen, Nielsen and Tingleff's tau): to its
largest diagonal entry (``lam * I``, the default), or to each one (Marquardt scaling)."""
MARQUARDT_FLOOR = 1e-9
"""Marquardt scaling floors the diagonal of J^T J at this fraction of its largest entry."""


def make_solver(name: str, rtol: float, atol: float, learning_rate: float = 0.05,
                patience: int = STALL_PATIENCE):
    """The optimistix solver for ``name`` (one of :data:`SOLVERS`), as the fits use it.

    The Gauss-Newton family (LM, GN, dogleg) also stops once the loss has not fallen for
    ``patience`` consecutive steps (see :class:`Patient`). LM's keeps its Jacobian and
    needs ``options={"jacobian": ...}`` (the residual's fused Jacobian, which the fits
    pass): with plain ``optx.least_squares`` use ``LevenbergMarquardt(rtol, atol)``.
    """
    # The Gauss-Newton family solves its steps through the normal equations (p x p, with
    # p the handful of free parameters) instead of a QR of the tall (n + p) x p Jacobian:
    # an order of magnitude faster per step at image sizes. GN and dogleg, undamped, use
    # an SVD so that rank-deficient (unidentifiable) free sets still give a least-norm
    # step (dogleg's Cholesky had given NaN for a free direction, whose length is a
    # gauge, and stopped at its start as "singular": a review).
    if name == "lm":
        return Patient(LevenbergMarquardt(rtol=rtol, atol=atol, keep_jacobian=True),
                       patience)
    if name == "gn":
        return Patient(optx.GaussNewton(rtol=rtol, atol=atol,
                                        linear_solver=lx.Normal(lx.SVD())), patience)
    if name == "dogleg":
        return Patient(optx.Dogleg(rtol=rtol, atol=atol,
                                   linear_solver=lx.Normal(lx.SVD())), patience)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "adam":
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=rtol, atol=atol)
    raise FitError(f"solver = {name!r}: must be one of {', '.join(SOLVERS)}")


class _LMState(eqx.Module):
    residual: tuple  # at the current (accepted) point y
    gram: jax.Array  # J^T J at y, (p, p) (stale: not yet computed for this y)
    grad: jax.Array  # J^T r at y, (p,)
    stale: jax.Array  # y changed since gram/grad were formed (keep_jacobian: y unevaluated)
    step_size: jax.Array  # trust-region size; the damping is 1 / step_size
    aux: object
    terminate: jax.Array  # converged
    blocks: object  # keep_jacobian: the natural-unit Jacobian blocks at y (else None)
    trials: jax.Array  # trial steps taken (keep_jacobian: not counting the first trip)


def _tree_sum_squares(tree):
    return sum(jnp.sum(x * x) for x in jax.tree_util.tree_leaves(tree))


def _cauchy_converged(rtol, atol, norm, y, y_diff, f, f_diff):
    """optimistix's Cauchy test: small changes in both ``y`` and the residuals."""
    y_scale = atol + rtol * jnp.abs(y)
    f_ok = norm(jax.tree_util.tree_map(lambda d, x: jnp.abs(d) / (atol + rtol * jnp.abs(x)),
                                       f_diff, f)) < 1
    return (norm(jnp.abs(y_diff) / y_scale) < 1) & f_ok


class LevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg-Marquardt with optimistix's classical trust region, evaluating the
    Jacobian only at accepted points, and only when a step is taken from them (or, with
    ``keep_jacobian``, as :func:`fit` uses it, at every trial point with its residuals).

    The iteration is that of ``optx.LevenbergMarquardt`` (damped Gauss-Newton steps
    ``(J^T J + I / s) dy = -J^T r`` with the trust-region size ``s`` updated by the rule
    of ``optx.ClassicalTrustRegion``: x3.5 after a very good step, x0.25 after a rejected
    one; the same Cauchy termination test on accepted steps), run by ``optx.least_squares``.
    What differs is the cost of a step: optimistix linearises the residual at every trial
    point, so a rejected trial costs a full Jacobian, and re-materialises ``J^T J``
    through lineax's composed operators at every step. Here (without ``keep_jacobian``,
    see below) a trial point costs one residual evaluation; the Jacobian, ``J^T J`` and
    ``J^T r`` are formed once per accepted point (inside a ``lax.cond``) at the start of
    the step that leaves it, so a solve that ends on an accepted step (converged, or at
    ``max_steps``) never pays for a Jacobian it would not use. The predicted reduction
    ``g.dy + dy^T (J^T J) dy / 2`` uses them. optimistix's first step only evaluates the
    start point; here ``init`` does (with ``keep_jacobian`` the first step, as
    optimistix), so step ``k`` here is optimistix's step ``k + 1``. For a flat (1-D)
    ``y``.

    The initial damping: optimistix starts at ``1 / s = 1`` in absolute units, so the
    first steps depend on the scale of the residuals (noise sigma, weights, number of
    pixels: at 64^2 unweighted that is ~5 % of the largest diagonal entry of ``J^T J``,
    with sigma = 0.01 at 128^2 ~1e-6). By default (``initial_damping=None``) it is
    ``tau * max diag(J^T J)`` at the start instead (Madsen, Nielsen and Tingleff, *Methods
    for non-linear least squares problems*, 2004, section 3.2, tau = 1e-3), and the
    iterates do not change when every residual is scaled by a constant.

    Scaling (``scaling``): ``"identity"`` (default) is optimistix's damping ``lam * I``,
    starting at ``lam = tau max diag(J^T J)``; with it, ``initial_damping=1.0`` gives
    optimistix's iteration. ``"marquardt"`` damps each parameter in proportion to its own
    curvature, ``(J^T J + lam D) dy = -J^T r`` with ``D = diag(J^T J)`` (Marquardt 1963;
    MINPACK's and Ceres' choice; entries floored at :data:`MARQUARDT_FLOOR` of the
    largest, so that a parameter the residuals do not reach still gets a finite step),
    starting at ``lam = tau``: the steps do not depend on the units of the free parameters
    (tested). It is not the default: on the fit benchmark's 8 starts at 128^2 it reached
    Adam's final error in 5.1 instead of 5.6 steps on average, but in the recovery
    benchmark (``diffphong bench --quick``, 8 problems from starts 30 % off) it lost one
    of LM's 8 successes at every noise level (with MINPACK's running maximum of the
    diagonal as well): a parameter with a small column takes correspondingly large steps.

    Termination: optimistix's Cauchy test, and, when ``options["loss_floor"]`` is given
    (:func:`least_squares` passes :func:`loss_floor`, the rounding level of the loss at
    zero residuals), a step (accepted or rejected) whose predicted reduction was below it,
    or a rejected one predicted below eps times the current loss: the loss cannot resolve
    what the next, smaller step could gain. The actual reduction is summed term by term,
    ``(r' - r)(r' + r)``, so that it resolves gains far below eps times the loss. In
    float32 a noise-free fit reaches that floor long before the Cauchy test passes (the
    parameters keep moving by rounding noise): the benchmark fits end after 6-12 steps
    instead of 11-23, at a rounding-level error. A noisy float32 fit whose last resolvable
    step does not pass the Cauchy test ends at the next, rejected one instead of trying
    ever smaller steps that rounding rejects (5 steps instead of 18 in a test).

    Trust region: optimistix's update (size x 3.5 after a step that gains more than
    ``high_cutoff`` of its predicted reduction, x 0.25 after a rejected one), with
    MINPACK's ``high_cutoff = 0.75`` instead of optimistix's 0.99. Toward a closed bound
    the reparameterisation is exponential (``ks = sigmoid(z)``, ``~e^z``), so a step
    gains a little less than its linear prediction: with 0.99 the trust region stopped
    growing once steps were a few per cent of ``ks``, and a fit whose least-squares ks
    lies below 0 crept toward it for all 256 steps (``nonlinear_max_steps_reached``, ks
    still 1e-6, every profile fit beside it likewise); with 0.75 the same fit ends
    successful after 52 steps at a lower loss.

    ``keep_jacobian`` (with ``options["jacobian"]``, as :func:`least_squares` passes it):
    every trial point is evaluated with its Jacobian, in one fused program (the residuals
    come with the forward-mode Jacobian), taken in natural units and scaled by the
    reparameterisation's derivative for the step. An accepted step then already has the
    Jacobian it leaves from, and the final point's is in ``state.blocks``: the covariance
    needs no Jacobian after the loop, so the compiled fit contains one copy of its program
    (one fewer: ~40 % of the compilation of an LM fit), and no separate residual program
    in the loop. The start is evaluated by the first loop trip, which takes no trial step
    (as optimistix's solvers do): the loop needs room for one trip more than
    ``max_steps``, and ``state.trials`` counts the trial steps. Cost per trial point: one
    Jacobian (at 128^2 ~2.9 forward renders), against one forward render plus a Jacobian
    at each accepted point without it: cheaper while fewer than ``forward / Jacobian``
    (~1/3) of the trial steps are rejected (the fit benchmark's first 6 steps are all
    accepted), and no ``lax.cond``, which vmap would turn into evaluating both branches.
    """

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    low_cutoff: float = 0.01
    #: a step that gains more than this share of its predicted reduction enlarges the
    #: trust region: MINPACK's 0.75 (Moré 1978); optimistix's 0.99 let a value creeping to a
    #: bound through the sigmoid stall at 2-4 % per step (its gains fall short of the linear
    #: prediction by just over 1 %), for hundreds of steps
    high_cutoff: float = 0.75
    high_constant: float = 3.5
    low_constant: float = 0.25
    initial_damping: float | None = None
    tau: float = LM_TAU
    scaling: str = eqx.field(static=True, default="identity")
    keep_jacobian: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.scaling not in ("marquardt", "identity"):
            raise ValueError(f"scaling = {shown(self.scaling)}: must be 'marquardt' or 'identity'")

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        p = y.shape[0]
        # step_size < 0: not set yet; the first step sets it from J^T J (relative damping).
        s0 = -1.0 if self.initial_damping is None else 1.0 / self.initial_damping
        blocks = None
        if self.keep_jacobian:  # the first loop trip evaluates the start
            zeros = lambda t: jax.tree_util.tree_map(  # noqa: E731
                lambda x: jnp.zeros(x.shape, x.dtype), t)
            jac = self._fused(options)
            r, blocks = zeros(jax.eval_shape(jac.residual.natural_value_and_jacobian, y,
                                             args))
            aux = zeros(jax.eval_shape(fn, y, args)[1])
        else:
            r, aux = fn(y, args)
        return _LMState(
            residual=r, gram=jnp.zeros((p, p), y.dtype), grad=jnp.zeros((p,), y.dtype),
            stale=jnp.array(True), step_size=jnp.array(s0, y.dtype), aux=aux,
            terminate=jnp.array(False), blocks=blocks, trials=jnp.array(0, jnp.int32))

    def _fused(self, options):
        jac = (options or {}).get("jacobian")
        if jac is None:
            raise ValueError("LevenbergMarquardt(keep_jacobian=True) needs "
                             "options['jacobian'] (see fitting._fit.least_squares)")
        return jac

    def _first_step_size(self, gram, step_size):
        """The trust-region size ``s`` (damping ``1 / s``) of this step: the current one,
        or, at the first step with relative damping, ``1 / tau`` (Marquardt scaling) or
        ``1 / (tau max diag(J^T J))``."""
        if self.initial_damping is not None:
            return step_size
        if self.scaling == "marquardt":
            return jnp.where(step_size < 0, 1.0 / self.tau, step_size).astype(step_size.dtype)
        scale = self.tau * jnp.max(jnp.diag(gram))
        ok = jnp.isfinite(scale) & (scale > 0)  # an all-zero Jacobian: damping 1
        s0 = 1.0 / jnp.where(ok, scale, 1.0)
        return jnp.where(step_size < 0, s0, step_size).astype(step_size.dtype)

    def _damping_matrix(self, gram):
        """``D``: ``diag(J^T J)`` (floored at :data:`MARQUARDT_FLOOR` of its largest entry;
        ``I`` for an all-zero Jacobian) or the identity."""
        eye = jnp.eye(gram.shape[0], dtype=gram.dtype)
        if self.scaling == "identity":
            return eye
        d = jnp.diag(gram)
        top = jnp.max(d)
        ok = jnp.isfinite(top) & (top > 0)
        return jnp.where(ok, jnp.diag(jnp.maximum(d, MARQUARDT_FLOOR * top)), eye)

    def _normal_equations(self, fn, y, args, options, r):
        """``J^T J`` and ``J^T r`` at ``y``, whose residuals are ``r``.

        With ``options["jacobian"]`` (a :class:`_FusedJacobian` of the residual) the
        Jacobian blocks are taken from it directly; otherwise the columns come from
        ``jax.linearize`` applied to the identity (for a fused residual that is the same
        Jacobian, copied once more through an identity matmul).
        """
        jac = (options or {}).get("jacobian")
        p = y.shape[0]
        res = jax.tree_util.tree_leaves(r)
        if jac is not None:
            _, blocks = _materialised(jac.gate, jac.residual.value_and_jacobian, y, args)
            return _gram_grad(jac.residual.jacobian_rows(blocks), res, p)
        _, lin, _ = jax.linearize(lambda v: fn(v, args), y, has_aux=True)
        cols = jax.tree_util.tree_leaves(jax.vmap(lin)(jnp.eye(p, dtype=y.dtype)))
        every = np.arange(p)
        return _gram_grad([(every, c.reshape(p, -1)) for c in cols], res, p)

    def _evaluate(self, y, args, options):
        """keep_jacobian: residuals, ``J^T J``, ``J^T r`` and the natural-unit Jacobian
        blocks at ``y``, from one fused evaluation. The step's ``J`` is the natural one
        times ``D = diag(d theta / d u)`` (the reparameterisation is elementwise), so its
        normal equations are ``D (J^T J) D`` and ``D J^T r``: scaled at p x p, not row by
        row."""
        jac = self._fused(options)
        view = jac.residual.view
        theta, dtheta = jax.jvp(lambda v: to_natural(view, v), (y,), (jnp.ones_like(y),))
        r, blocks = _materialised(jac.gate, jac.residual.natural_value_and_jacobian, theta,
                                  args)
        gram, grad = _gram_grad(jac.residual.jacobian_rows(blocks),
                                jax.tree_util.tree_leaves(r), y.shape[0])
        return r, dtheta[:, None] * gram * dtheta[None, :], dtheta * grad, blocks

    def _trial_step(self, gram, grad, step_size):
        """The damped Gauss-Newton step ``dy`` and the trust-region size it used."""
        size = self._first_step_size(gram, step_size)
        # The size is 1 / damping, in the units of 1 / J^T J: tiny where the weights are
        # large (sigma = 1e-5: J^T J ~ 3e10, a first size of 3.6e-8). Only a size whose
        # inverse overflows is no step at all (a test against eps had made every step of
        # such a fit 0: it crept for 256 steps, or stopped at once, as "stalled").
        ok = size > jnp.finfo(size.dtype).tiny
        lam = jnp.where(ok, 1.0 / jnp.where(ok, size, 1.0), jnp.finfo(size.dtype).max)
        factor = jax.scipy.linalg.cho_factor(gram + lam * self._damping_matrix(gram))
        # A (near-)singular damped system (an unidentifiable free set with little damping)
        # gives a non-finite step: its trial residuals are non-finite, the step is
        # rejected and the damping grows, as in optimistix's LM.
        return -jax.scipy.linalg.cho_solve(factor, grad), size

    def _judge(self, options, state, y_eval, dy, size, gram, grad, r_eval, hold):
        """Accept the trial step (never where ``hold``)? Returns ``(accept, converged,
        new trust-region size)``."""
        predicted = _dot(grad, dy) + 0.5 * _dot(dy, _dot(gram, dy))  # < 0 for descent
        # term by term, (a - b)(a + b): resolved far below eps times the loss, which the
        # difference of the two sums is not (a float32 fit of 2e6 residuals stopped with a
        # weakly measured value 10 standard errors off: every step's gain was rounding)
        actual = 0.5 * sum(jnp.sum((a - b) * (a + b)) for a, b in zip(
            jax.tree_util.tree_leaves(r_eval), jax.tree_util.tree_leaves(state.residual)))
        accept = (actual <= self.low_cutoff * predicted) & ~hold
        good = (actual < self.high_cutoff * predicted) & (predicted < 0)
        mul = jnp.where(accept, jnp.where(good, self.high_constant, 1.0), self.low_constant)
        step_size = jnp.where(hold, state.step_size, mul * size).astype(size.dtype)
        f_diff = jax.tree_util.tree_map(lambda a, b: a - b, r_eval, state.residual)
        done = accept & _cauchy_converged(self.rtol, self.atol, self.norm, y_eval, dy,
                                          r_eval, f_diff)
        floor = (options or {}).get("loss_floor")
        if floor is not None:
            # A step predicted to gain less than the loss can resolve: its rounding level at
            # zero residuals (``floor``; a noise-free fit is there), or, for a rejected step,
            # eps times the current loss (the renders' own rounding moves a noisy loss that
            # much). After a rejected step the trust region shrinks, so the next steps
            # predict less still; after an accepted one it may grow, and a heavily damped
            # step of a weakly measured value predicts little while real progress remains
            # (so eps times the loss does not end accepted steps). (Accepted steps only:
            # on an AVX-512 machine a noise-free float32 fit whose last resolvable step was
            # predicted just above the floor tried 20 ever smaller steps, each rejected by
            # rounding, until one predicted exactly 0, 26 steps against 6; a noisy one 18
            # against 5, each a Jacobian evaluation.)
            loss = 0.5 * _tree_sum_squares(state.residual)
            level = jnp.where(accept, floor,
                              jnp.maximum(floor, jnp.finfo(loss.dtype).eps * loss))
            done = done | (~hold & (-predicted < level))
        return accept, done, step_size

    def step(self, fn, y, args, options, state, tags):
        if self.keep_jacobian:
            return self._step_evaluating_jacobians(y, args, options, state)
        # J^T J and J^T r at y, formed only when y has moved (after an accepted step).
        gram, grad = jax.lax.cond(
            state.stale,
            lambda: self._normal_equations(fn, y, args, options, state.residual),
            lambda: (state.gram, state.grad))
        dy, size = self._trial_step(gram, grad, state.step_size)
        y_eval = y + dy
        r_eval, aux_eval = fn(y_eval, args)
        accept, done, step_size = self._judge(options, state, y_eval, dy, size, gram, grad,
                                              r_eval, jnp.array(False))
        pick = lambda a, b: jax.tree_util.tree_map(  # noqa: E731
            lambda x, z: jnp.where(accept, x, z), a, b)
        new = _LMState(residual=pick(r_eval, state.residual), gram=gram, grad=grad,
                       stale=accept, step_size=step_size, aux=pick(aux_eval, state.aux),
                       terminate=state.terminate | done, blocks=None,
                       trials=state.trials + 1)
        return jnp.where(accept, y_eval, y), new, new.aux

    def _step_evaluating_jacobians(self, y, args, options, state):
        """keep_jacobian: the trial point is evaluated with its Jacobian; the first trip
        evaluates the start (``state.stale``) and takes no step."""
        first = state.stale
        dy, size = self._trial_step(state.gram, state.grad, state.step_size)
        dy = jnp.where(first, jnp.zeros_like(dy), dy)
        y_eval = y + dy
        r_eval, gram, grad, blocks = self._evaluate(y_eval, args, options)
        accept, done, step_size = self._judge(options, state, y_eval, dy, size, state.gram,
                                              state.grad, r_eval, first)
        take = accept | first
        pick = lambda a, b: jax.tree_util.tree_map(  # noqa: E731
            lambda x, z: jnp.where(take, x, z), a, b)
        new = _LMState(residual=pick(r_eval, state.residual), gram=pick(gram, state.gram),
                       grad=pick(grad, state.grad), stale=jnp.array(False),
                       step_size=step_size, aux=state.aux,
                       terminate=state.terminate | done, blocks=pick(blocks, state.blocks),
                       trials=state.trials + (~first).astype(jnp.int32))
        return jnp.where(take, y_eval, y), new, new.aux

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def _dot(a, b):
    """``a @ b`` at full precision: a float32 product on a GPU may otherwise use TF32
    (10-bit mantissas), and the covariance trusts the solver's Gram only where its float32
    rounding cannot matter (:func:`solver_gram`). The same as ``@`` on a CPU."""
    return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _gram_grad(rows, res, p):
    """``J^T J`` and ``J^T r`` from :meth:`Residual.jacobian_rows` ``rows[j]`` (index,
    ``(m_j, n_j)`` rows of ``J^T``) of each residual part ``res[j]``."""
    gram = jnp.zeros((p, p), res[0].dtype)
    grad = jnp.zeros((p,), res[0].dtype)
    for part, x in zip(rows, res):
        if part is None:
            continue
        index, a = part
        gram = gram.at[index[:, None], index[None, :]].add(_dot(a, a.T))
        grad = grad.at[index].add(_dot(a, x.reshape(-1)))
    return gram, grad


def keeps_jacobian(solver) -> bool:
    """Whether ``solver`` (or the solver it wraps) is a :class:`LevenbergMarquardt` with
    ``keep_jacobian``: its final state holds the natural-unit Jacobian at the solution."""
    while solver is not None:
        if isinstance(solver, LevenbergMarquardt):
            return solver.keep_jacobian
        solver = getattr(solver, "inner", None)
    return False


def _lm_state(state):
    """The :class:`_LMState` inside the (nested) state of a wrapped solver, or ``None``."""
    if isinstance(state, _LMState):
        return state
    if isinstance(state, tuple):
        for x in state:
            found = _lm_state(x)
            if found is not None:
                return found
    return None


class _Wrapping:
    """Tolerances and norm of the wrapped solver ``self.inner`` (for solver wrappers)."""

    @property
    def rtol(self):
        return self.inner.rtol

    @property
    def atol(self):
        return self.inner.atol

    @property
    def norm(self):
        return self.inner.norm


class Patient(_Wrapping, optx.AbstractLeastSquaresSolver):
    """A Gauss-Newton-family solver that also stops when the loss has stopped falling.

    optimistix tests its (Cauchy) step and loss tolerances only on accepted steps. Once the
    loss is at its rounding floor (in float32, typically after 8-10 steps of a 13-parameter
    fit) LM and dogleg reject every trial step and shrink their trust region for another
    10-20 full Jacobian evaluations until a step small enough to pass the step test is
    accepted; undamped Gauss-Newton accepts every step and wanders at the floor until
    ``max_steps``. Neither changes the answer. This wrapper ends the solve once the loss at
    the current iterate has not reached a new minimum for ``patience`` consecutive steps,
    counted only after it has fallen at least once below its value at the start (so a
    trust region that must first shrink from a too-large initial step is not cut short).
    For LM that is ``patience`` rejections in a row: the trust region has shrunk by
    ``4**patience`` without lowering the loss. The iterate returned is the current one,
    which for LM and dogleg is the best point found; the status is the inner solver's
    (successful unless something else failed). Ceres' analogous limit on consecutive
    invalid steps is also 5.
    """

    inner: optx.AbstractLeastSquaresSolver
    patience: int = eqx.field(static=True)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        state = self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)
        dt = jnp.result_type(*jax.tree_util.tree_leaves(f_struct))
        if isinstance(state, _LMState) and not self.inner.keep_jacobian:
            # This LevenbergMarquardt evaluates the start in init; optimistix's solvers
            # (and LM with keep_jacobian) do so in their first step, which then counts as
            # the first "improvement" (from inf).
            return (state, _tree_sum_squares(state.residual).astype(dt), jnp.array(1),
                    jnp.array(0))
        return state, jnp.asarray(jnp.inf, dt), jnp.array(0), jnp.array(0)

    def _stalled(self, improvements, since):
        return (improvements >= 2) & (since >= self.patience)

    def step(self, fn, y, args, options, state, tags):
        inner, best, improvements, since = state
        y, inner, aux = self.inner.step(fn, y, args, options, inner, tags)
        # The residuals at the current iterate (optimistix's GN family keeps them in
        # f_info, LevenbergMarquardt above in residual).
        loss = _tree_sum_squares(inner.f_info.residual if hasattr(inner, "f_info")
                                 else inner.residual)
        better = loss < best
        return y, (inner, jnp.where(better, loss, best), improvements + better,
                   jnp.where(better, 0, since + 1)), aux

    def terminate(self, fn, y, args, options, state, tags):
        inner, _, improvements, since = state
        done, result = self.inner.terminate(fn, y, args, options, inner, tags)
        return done | self._stalled(improvements, since), result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)


def _step_capped(base):
    class StepCapped(_Wrapping, base):
        """``inner``, stopping also after ``cap`` steps (a traced value: a new cap reuses
        the compiled solve) with status ``nonlinear_max_steps_reached``."""

        inner: Any
        cap: jax.Array

        def init(self, fn, y, args, options, f_struct, aux_struct, tags):
            state = self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)
            return state, jnp.array(0)

        def step(self, fn, y, args, options, state, tags):
            inner, k = state
            y, inner, aux = self.inner.step(fn, y, args, options, inner, tags)
            return y, (inner, k + 1), aux

        def terminate(self, fn, y, args, options, state, tags):
            done, result = self.inner.terminate(fn, y, args, options, state[0], tags)
            # LevenbergMarquardt counts its trial steps (with keep_jacobian the first loop
            # trip only evaluates the start); other solvers take one per trip.
            lm = _lm_state(state[0])
            taken = state[1] if lm is None else lm.trials
            capped = (taken >= self.cap) & ~done
            result = optx.RESULTS.where(capped & (result == optx.RESULTS.successful),
                                        optx.RESULTS.nonlinear_max_steps_reached, result)
            return done | capped, result

        def postprocess(self, fn, y, aux, args, options, state, tags, result):
            return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)

    StepCapped.__name__ = StepCapped.__qualname__ = (
        f"StepCapped{base.__name__.removeprefix('Abstract')}")
    return StepCapped


_CappedLeastSquares = _step_capped(optx.AbstractLeastSquaresSolver)
_CappedMinimiser = _step_capped(optx.AbstractMinimiser)


def step_capped(solver, cap):
    """``solver`` limited to ``cap`` steps, where ``cap`` is an array (traced)."""
    cls = _CappedMinimiser if isinstance(solver, optx.AbstractMinimiser) else _CappedLeastSquares
    return cls(solver, np.asarray(cap, np.int32))


#: The most steps a solve may be given (its step counter is an int32) and the most starts
#: of a multi-start fit (each start is a fit of its own).
MAX_STEPS = 10**8
MAX_STARTS = 10**5


def default_max_steps(solver: str) -> int:
    """The step limit of :func:`fit` when none is given (also the compiled loop bound)."""
    return 5000 if solver == "adam" else 256


class Residual(eqx.Module):
    """Weighted residuals of all images, as a function of the free vector.

    ``maps[k]`` lists, for image ``k``, which free specs it has and where they sit in the
    shared vector (parameters of the same name are shared between images).
    """

    specs: tuple[ParamSpec, ...] = eqx.field(static=True)
    maps: tuple[tuple[tuple[ParamSpec, int, int], ...], ...] = eqx.field(static=True)
    saturation_aware: bool = eqx.field(static=True)
    space: str = eqx.field(static=True)
    clip: float = eqx.field(static=True)

    @property
    def censor_level(self) -> float:
        """The clip in the comparison space: a censored value's prediction costs below
        it. With ``space = "srgb"`` the encoded clip, as the prediction is encoded (it had
        been the linear clip: encoded predictions of a target clipped at 0.8 were held at
        or above 0.8 instead of 0.906, the encoding of 0.8)."""
        if self.space == "srgb":  # (a float: the residual's program holds a constant)
            return float(srgb_encode(np.float64(self.clip)))
        return float(self.clip)

    @property
    def view(self) -> ParamView:
        return ParamView(list(self.specs))

    def scenes(self, theta, base_scenes):
        """The base scenes with natural-unit values ``theta`` written in."""
        return self._scenes_from_parts(self._split(theta), base_scenes)

    def _split(self, v):
        return [v[a:b] for a, b in zip(self.view.offsets[:-1], self.view.offsets[1:])]

    def _scenes_from_parts(self, parts, base_scenes):
        index = {s.name: k for k, s in enumerate(self.specs)}
        out = []
        for scene, mapping in zip(base_scenes, self.maps):
            for spec, _, _ in mapping:
                scene = spec.set(scene, parts[index[spec.name]])
            out.append(scene)
        return out

    def _residual_of_scenes(self, scenes, args, hits=None):
        """The weighted residuals as a tuple of ``(H * W,)`` arrays, one per image and
        colour channel (image-major, then R, G, B): the least-squares problem does not
        care about the order, and keeping the channel planes apart lets XLA compute each
        without the per-element channel select of an interleaved ``(H, W, 3)`` image.
        ``hits``: per scene, its stored primary hits (:meth:`_hits`) or ``None``."""
        _, targets, weights, saturated = args
        parts = []
        hits = hits or [None] * len(scenes)
        for scene, y, w, sat, h in zip(scenes, targets, weights, saturated, hits):
            if self.saturation_aware:
                scene = scene.replace_options(clamp=False)
            for c, pred in enumerate(dp.render_planes(scene, hits=h)):
                if self.space == "srgb":
                    pred = srgb_encode_jax(jnp.clip(pred, 0.0, 1.0))
                r = pred - y[..., c]
                if self.saturation_aware:
                    r = jnp.where(sat[..., c], jnp.minimum(pred - self.censor_level, 0.0),
                                  r)
                parts.append((w[..., c] * r).ravel())
        return tuple(parts)

    def _from_unconstrained_parts(self, parts_u, args, hits=None):
        parts = [bound_forward(s.bound, p) for s, p in zip(self.specs, parts_u)]
        return self._residual_of_scenes(self._scenes_from_parts(parts, args[0]), args, hits)

    def __call__(self, u, args):
        return self._from_unconstrained_parts(self._split(u), args)

    def jacobian_layout(self) -> tuple[tuple[tuple[int, ...], ...], ...]:
        """``layout[k][j]``: the components of free parameter ``k`` whose Jacobian rows
        for residual part ``j`` are not identically zero (static).

        Part ``j`` is colour channel ``j % 3`` of image ``j // 3``. A parameter reaches no
        part of an image whose scene does not have it (``fit_multi``), and a colour
        parameter's red component reaches only red residuals (``ParamSpec.per_channel``:
        the Phong equation never mixes channels).
        """
        present = [{s.name for s, _, _ in m} for m in self.maps]
        out = []
        for spec in self.specs:
            ch = spec.channels()
            out.append(tuple(
                () if spec.name not in present[j // 3]
                else tuple(range(spec.size)) if ch is None
                else tuple(i for i, c in enumerate(ch) if c == j % 3)
                for j in range(3 * len(self.maps))))
        return tuple(out)

    def _jvp_blocks(self, parts, fn):
        r, blocks = None, []
        layout = self.jacobian_layout()
        for k, part in enumerate(parts):
            def g(x, k=k):
                return fn(parts[:k] + [x] + parts[k + 1:])

            eye = jnp.eye(part.shape[0], dtype=part.dtype)
            if self.specs[k].per_channel:
                # One JVP per component: the tangents of the other channels are never
                # formed (a vmap over the components would compute all three).
                tan = {}
                for i in sorted(set().union(*layout[k])):
                    r, tan[i] = jax.jvp(g, (part,), (eye[i],))
                blocks.append(tuple(
                    jnp.stack([tan[i][j] for i in comps]) if comps else None
                    for j, comps in enumerate(layout[k])))
                continue
            r, jt = jax.vmap(lambda t, g=g, part=part: jax.jvp(g, (part,), (t,)),
                             out_axes=(None, 0))(eye)
            blocks.append(tuple(b if comps else None for b, comps in zip(jt, layout[k])))
        return r, tuple(blocks)

    def jacobian_rows(self, blocks, dtype=None):
        """Per residual part ``j``: ``(index, rows)``, the ``(m_j, n_j)`` rows of ``J^T``
        that are not identically zero and their indices into the free vector, or ``None``
        for a part no parameter reaches; from :meth:`value_and_jacobian`'s blocks (host
        or traced arrays). ``dtype`` (host arrays): the rows' type, converted as they are
        copied together."""
        layout = self.jacobian_layout()
        offsets = self.view.offsets
        out = []
        for j in range(len(layout[0])):
            ks = [k for k in range(len(self.specs)) if layout[k][j]]
            if not ks:
                out.append(None)
                continue
            index = np.asarray([int(offsets[k]) + i for k in ks for i in layout[k][j]])
            mats = [blocks[k][j] for k in ks]
            if isinstance(mats[0], np.ndarray):
                rows = np.concatenate(mats, axis=0, dtype=dtype)
            else:
                rows = mats[0] if len(mats) == 1 else jnp.concatenate(mats, axis=0)
            out.append((index, rows))
        return out

    def value_and_jacobian(self, u, args):
        """Residuals (the tuple of :meth:`_residual_of_scenes`) and the Jacobian w.r.t.
        ``u`` as blocks: ``blocks[k][j]`` is ``(m_kj, n_j)``, the rows of ``J^T`` of the
        components ``jacobian_layout()[k][j]`` of free parameter k in residual part j,
        ``None`` where there are none (see :meth:`jacobian_rows`).

        One JVP per parameter (vmapped over its components; one per component for a
        colour parameter) with the other parameters closed over as constants, so tangents
        only follow the operations each parameter reaches (kd's never enters the
        geometry), and XLA shares the identical primals. The blocks are not concatenated
        inside the program: on CPU, XLA fuses such a concatenate (or transpose) with the
        renders into a per-element branch that recomputes them (3x the cost of the blocks
        themselves at 128^2). When the free set leaves the camera and the geometry fixed,
        the primary rays' hits are computed once, outside the JVPs, and shared by them
        (:meth:`_hits`).
        """
        hits = self._hits(args[0])
        return self._jvp_blocks(self._split(u),
                                lambda ps: self._from_unconstrained_parts(ps, args, hits))

    def natural_value_and_jacobian(self, theta, args):
        """:meth:`value_and_jacobian` with respect to the natural-unit values."""
        hits = self._hits(args[0])
        return self._jvp_blocks(
            self._split(theta),
            lambda ps: self._residual_of_scenes(self._scenes_from_parts(ps, args[0]), args,
                                                hits))

    def _hits(self, scenes):
        """Per base scene, its primary rays' stored hits (``primary_hits``) when no free
        parameter moves the camera or the geometry, else ``None``: the JVPs of the
        Jacobian (one per free parameter) then shade the same stored hits instead of
        each re-selecting the nearest object in all of its loops."""
        if any(s.name.split(".")[0] in GEOMETRY_GROUPS for s in self.specs):
            return None
        return [primary_hits(s) for s in scenes]


class _FusedJacobian(eqx.Module):
    """The residual with a custom JVP that materialises the Jacobian once per point.

    optimistix's Gauss-Newton family linearises the residual and then materialises the
    linear map column by column; with this JVP rule the linearisation *is* the explicit
    Jacobian (one fused forward-mode pass), and every later product is a small matmul.

    ``gate`` must be a traced ``True`` (an argument of the jitted caller, not a constant):
    the Jacobian is computed inside ``lax.cond(gate, ...)`` so that XLA materialises the
    blocks before they are concatenated and multiplied. Without that boundary XLA:CPU
    fuses the last operations of every tangent into the concatenate (and into the matmuls
    of the normal equations), where they run unvectorised: 2-3x the cost of the Jacobian
    itself per solver step at 128^2. A constant predicate would be folded away.
    """

    residual: Residual
    gate: jax.Array

    def __call__(self, u, args):
        return _fused(self.residual, self.gate, u, args)


@eqx.filter_custom_jvp
def _fused(residual, gate, u, args):
    return residual(u, args)


def _materialised(gate, fn, *xs):
    """``fn(*xs)`` behind a conditional that XLA cannot remove or fuse across."""
    shapes = jax.eval_shape(fn, *xs)
    return jax.lax.cond(gate, fn,
                        lambda *_: jax.tree_util.tree_map(
                            lambda s: jnp.zeros(s.shape, s.dtype), shapes), *xs)


@_fused.def_jvp
def _fused_jvp(primals, tangents):
    residual, gate, u, args = primals
    du = tangents[2]
    r, blocks = _materialised(gate, residual.value_and_jacobian, u, args)
    if du is None:
        return r, jax.tree_util.tree_map(jnp.zeros_like, r)
    return r, tuple(jnp.zeros_like(x) if part is None else _dot(du[part[0]], part[1])  # J du
                    for part, x in zip(residual.jacobian_rows(blocks), r))


def least_squares(residual: Residual, solver, u0, args, max_steps: int, gate):
    """``optx.least_squares`` of ``residual`` from ``u0``, with the fused Jacobian for the
    Gauss-Newton family (handed to :class:`LevenbergMarquardt` through ``options``)."""
    if isinstance(solver, optx.AbstractMinimiser):
        return optx.least_squares(residual, solver, u0, args, max_steps=max_steps,
                                  throw=False)
    fn = _FusedJacobian(residual, gate)
    if keeps_jacobian(solver):
        max_steps += 1  # room for LM's first trip, which only evaluates the start
    return optx.least_squares(fn, solver, u0, args,
                              options={"jacobian": fn, "loss_floor": loss_floor(args)},
                              max_steps=max_steps, throw=False)


#: Residuals within this many float epsilons of the target's values (in RMS) are at the
#: rounding level of the renders (two compiled programs of one scene differ by up to
#: ~1e-5 relative in float32 highlights): a noise-free target's.
ROUNDING_EPS = 64


def at_rounding(rss: float, args) -> bool:
    """Whether ``rss`` (``|r|^2``) is at the rounding level of the targets in ``args``:
    at most ``sum (ROUNDING_EPS eps w y)^2`` (see :func:`loss_floor`)."""
    return rss <= 2 * ROUNDING_EPS**2 * float(loss_floor(args))


def loss_floor(args):
    """``0.5 sum (eps w y)^2``: the rounding level of the loss ``0.5 |r|^2`` for targets
    ``y`` and weights ``w`` in ``args`` (a relative error ``eps`` on every prediction);
    traced arrays inside the solve, host (numpy) arrays for :func:`_assess`."""
    _, targets, weights, _ = args
    eps = np.finfo(targets[0].dtype).eps
    return 0.5 * sum(((eps * w * y) ** 2).sum() for y, w in zip(targets, weights))


#: ``cond * eps * sqrt(n)`` up to which the solve's own float32 ``J^T J`` serves the
#: covariance (see :func:`solver_gram`).
GRAM32_TOLERANCE = 1e-3


def solver_gram(gram, dtype, n: int) -> np.ndarray | None:
    """The solver's own ``J^T J`` ``(p, p)`` (natural units, accumulated in ``dtype``) as
    float64, where its rounding cannot matter; ``None`` where the float64 Gram of the
    Jacobian rows is needed (:func:`gram_and_rss`).

    A float32 dot over ``n`` residuals has entry errors of ~``eps sqrt(n)`` relative to
    the diagonal scale (rounding in a blocked sum), which the covariance amplifies by the
    condition number of the equilibrated Gram ``C = D^-1 J^T J D^-1``
    (``D = sqrt(diag)``). It is used when ``cond(C) eps sqrt(n) <= GRAM32_TOLERANCE``
    (float32, n = 16384: cond <= ~66; the fit benchmark's is ~23), so the covariance is
    within ~1e-3 relative of the float64 one. Near-degenerate free sets, whose
    identifiability test needs eigenvalue ratios near 1e-10, always take the float64
    Gram, as do float64 fits (for those the host costs little against the solve).
    """
    if np.dtype(dtype) != np.float32:
        return None
    g = np.asarray(gram, np.float64)
    if not np.all(np.isfinite(g)):
        return None
    d = np.sqrt(np.diag(g))
    if not np.all(d > 0):
        return None
    ev = np.linalg.eigvalsh(g / np.outer(d, d))
    if not ev[0] > 0:
        return None
    cond = ev[-1] / ev[0]
    if cond * np.finfo(np.float32).eps * np.sqrt(max(n, 1)) > GRAM32_TOLERANCE:
        return None
    return 0.5 * (g + g.T)


def gram_and_rss(residual: Residual, r, blocks, k: int) -> tuple[np.ndarray, float]:
    """``J^T J`` ``(p, p)`` and ``r^T r`` in float64 for batch item ``k`` of host arrays
    from :meth:`Residual.value_and_jacobian` with a leading batch axis."""
    p = residual.view.size
    gram = np.zeros((p, p))
    item = jax.tree_util.tree_map(lambda x: x[k], blocks)
    for part in residual.jacobian_rows(item, np.float64):
        if part is not None:
            index, a = part
            gram[np.ix_(index, index)] += a @ a.T
    x = np.concatenate([np.asarray(part[k], np.float64).ravel() for part in r])
    return gram, float(x @ x)


@jit
def _solve(residual: Residual, solver, u0, args, max_steps: int, gate, batch_mode: str):
    """Solve from every start in ``u0`` ``(B, N, p)`` for every batch element of ``args``,
    and evaluate each element at its best start, all in one compiled call.

    Returns ``(numbers, scenes)``. ``numbers``, with leading axis B: natural values
    ``(B, N, p)``, result codes, step counts and losses ``(B, N)``; then at the best start:
    the solver's own natural-unit ``J^T J`` ``(B, p, p)`` (LM with ``keep_jacobian``; NaN
    for other solvers), ``J^T r`` ``(B, p)``, residuals and Jacobian blocks w.r.t. the
    natural values (as :meth:`Residual.value_and_jacobian`). ``scenes``: the B fitted scenes.
    ``gate``: a ``True`` array (numpy or JAX), passed in so that it is traced (see
    _FusedJacobian).
    """

    starts = u0.shape[1]
    keep = keeps_jacobian(solver)

    def one(u0_, args_):
        sol = least_squares(residual, solver, u0_, args_, max_steps, gate)
        out = (to_natural(residual.view, sol.value), sol.result._value)
        if keep:  # the residuals and Jacobian at the solution come with the final state
            st = _lm_state(sol.state)
            # Its J^T J is D (J^T J)_natural D with D = diag(d theta / d u) (see
            # LevenbergMarquardt._evaluate): back to natural units (D = 0: not finite).
            _, d = jax.jvp(lambda v: to_natural(residual.view, v), (sol.value,),
                           (jnp.ones_like(sol.value),))
            gram = st.gram / (d[:, None] * d[None, :])
            return (*out, st.trials, _tree_sum_squares(st.residual), st.residual, st.blocks,
                    gram)
        # With one start there is no best to choose: its loss comes with the Jacobian.
        loss = (jnp.zeros((), u0_.dtype) if starts == 1 else
                sum(jnp.sum(r * r) for r in residual(sol.value, args_)))
        return (*out, sol.stats["num_steps"], loss)

    p = u0.shape[-1]

    def item(u0_b, args_):
        if starts == 1:  # no loop (a one-trip lax.map still copies its operands)
            outs = _unsqueezed(one(u0_b[0], args_))
        elif batch_mode == "vmap":
            outs = jax.vmap(one, in_axes=(0, None))(u0_b, args_)
        else:
            outs = jax.lax.map(lambda u: one(u, args_), u0_b)
        thetas, codes, steps, losses = outs[:4]
        best = jnp.argmin(jnp.where(jnp.isfinite(losses), losses, jnp.inf))
        theta = thetas[best]
        if keep:
            r, blocks, gram = jax.tree_util.tree_map(lambda x: x[best], outs[4:])
        else:
            r, blocks = residual.natural_value_and_jacobian(theta, args_)
            gram = jnp.full((p, p), jnp.nan, u0_b.dtype)  # none: the host forms it
            if starts == 1:
                losses = sum(jnp.sum(x * x) for x in r)[None]
        # J^T r at the best start, in natural units, for the host's stall test
        _, grad = _gram_grad(residual.jacobian_rows(blocks), r, p)
        return (thetas, codes, steps, losses, gram, grad, r, blocks,
                residual.scenes(theta, args_[0]))

    if u0.shape[0] == 1:
        out = _unsqueezed(item(u0[0], jax.tree_util.tree_map(lambda x: x[0], args)))
    elif batch_mode == "vmap":
        out = jax.vmap(item)(u0, args)
    else:
        out = jax.lax.map(lambda x: item(*x), (u0, args))
    # The fitted scenes one by one, sliced here rather than on the host, so that they stay
    # on the device and the host fetches only the numbers it needs.
    fitted = tuple(jax.tree_util.tree_map(lambda x, k=k: x[k], out[-1])
                   for k in range(u0.shape[0]))
    return out[:-1], fitted


#: A solve has stalled when a Gauss-Newton step from its solution, kept within the bounds,
#: would lower ``|r|^2`` by more than ``STALL_SIGMAS^2`` residual variances (and by more
#: than 1 % of it, and by more than 100 times its rounding level, where a noise-free
#: float32 fit stops): a sigmoid or exponential reparameterisation driven into saturation by
#: an overlong first step has a vanishing derivative there, and the solver stops where the
#: loss still falls steeply in natural units.
STALL_SIGMAS = 5.0

#: How often a stalled solve is resumed before the fit reports ``stalled``: every start
#: from where it ended, with values within ``RESUME_NUDGE`` of a bound moved that far
#: inside (1e-2 of a range: the sigmoid's derivative ~1e-2, not the 1e-4 of a start's
#: nudge, from which a stalled solve stalls again).
RESUMES = 2
RESUME_NUDGE = 1e-2


def stalled(view, theta, gram, grad, rss: float, n_used: int, absolute: bool,
            floor: float = 0.0, exact: float = 0.0):
    """``(decrease in residual variances, [component indices it moves most])`` if the
    solution is not a minimum (see :data:`STALL_SIGMAS`), else ``None``; ``gram``, ``grad``:
    ``J^T J`` and ``J^T r`` in natural units; ``absolute``: the residuals are in noise
    sigmas (variance 1) rather than scaled by ``rss / (n - p)``; ``floor``: the rounding
    level of ``|r|^2``, ``sum (eps w y)^2`` (see :func:`loss_floor`); ``exact``: an
    ``|r|^2`` at or below which the target is reproduced within the solver's tolerance,
    ``rtol^2 sum (w y)^2``, so that nothing is stalled (a noise-free target fitted by
    BFGS or Adam to 1e-12 had been reported stalled: its residual variance, the test's
    unit, is as small as the residuals, a review).

    The steps tried: Gauss-Newton over the components that their gradient does not hold at
    a bound, projected into the bounds, and the same along each component alone. A step's
    decrease is that of the linearised residuals, ``-(2 g.d + d^T H d)``.
    """
    lo, hi = component_bounds(view)
    h = np.asarray(gram, np.float64)
    g = np.asarray(grad, np.float64)
    theta = np.asarray(theta, np.float64)
    p = theta.size
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(g)) and np.isfinite(rss)):
        return None
    if rss <= exact:
        return None
    var = 1.0 if absolute else rss / max(n_used - p, 1)
    width = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    at_lo = theta <= lo + 1e-6 * width
    at_hi = theta >= hi - 1e-6 * width
    held = (at_lo & (g > 0)) | (at_hi & (g < 0))  # moving inward would raise the loss
    diag = np.diag(h)
    free = ~held & (diag > 0)

    if not free.any():
        return None
    joint = np.zeros(p)
    joint[free] = -np.linalg.lstsq(h[np.ix_(free, free)], g[free], rcond=1e-10)[0]
    joint = np.clip(theta + joint, lo, hi) - theta
    best, drop = joint, -(2.0 * g @ joint + joint @ h @ joint)
    # each component alone: d_i, with d^T H d = H_ii d_i^2
    alone = np.where(free, np.clip(theta - g / np.where(free, diag, 1.0), lo, hi) - theta, 0.0)
    drops = -(2.0 * g * alone + diag * alone * alone)
    i = int(np.argmax(drops))
    if drops[i] > drop:
        best, drop = np.where(np.arange(p) == i, alone, 0.0), float(drops[i])
    # A value left where a start's nudge put it, beside a closed bound, with the loss
    # falling inward: the reparameterisation's derivative there (~NUDGE) leaves its column
    # of the Jacobian ~NUDGE^2 of the others' in J^T J, so the damped step barely moves it
    # and the solve "converges" on the bound (a float32 fit of a spot's exponent started at
    # 0 stayed at 1e-4, 0.61 variances above the minimum at 0.084, and a profile fit
    # beside such a bound likewise, its interval ~20 % narrow): a drop of a tenth of a
    # variance along such a value is a stall (resumed from RESUME_NUDGE inside).
    near = (((theta - lo <= 2.0 * NUDGE * width) & (g < 0))
            | ((hi - theta <= 2.0 * NUDGE * width) & (g > 0))) & free
    inward = bool(near.any()) and float(np.max(np.where(near, drops, 0.0))) > 0.1 * var
    if not ((inward or (drop > STALL_SIGMAS**2 * var and drop > 1e-2 * rss))
            and drop > 100.0 * floor):
        return None
    share = -(g * best) - 0.5 * best * (h @ best)  # each component's part of drop / 2
    order = [int(i) for i in np.argsort(-share) if share[i] > 0.1 * share.max()]
    return drop / var, order[:4]


def _unsqueezed(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)


def _result_message(code: int) -> tuple[str, str]:
    names = list(optx.RESULTS._name_to_item)
    name = names[code] if 0 <= code < len(names) else f"code {code}"
    item = optx.RESULTS._name_to_item.get(name)
    msg = optx.RESULTS[item] if item is not None else ""
    return name, (msg or "The solver converged.")


def _load_mask(mask, shape) -> np.ndarray:
    if mask is None:
        return np.ones(shape[:2], bool)
    path = isinstance(mask, str | os.PathLike)  # (a Path had been a TypeError from `>`)
    if isinstance(mask, list | tuple) and mask and all(
            np.ndim(x) >= 2 or isinstance(x, str | os.PathLike) for x in mask):
        # (images or paths, one per target; a list of rows is one mask)
        # (a list of masks had been stacked into one array: "mask shape (3, 36) does not
        # match the target image (36, 48)", a review)
        raise FitError(f"mask: a list of {counted(len(mask), 'mask')}; one mask is shared "
                       f"by every target (per-target masks are not an option: give "
                       f"per-target weights, 0 where masked, which leave those pixels out "
                       f"of the fit)")
    if path:
        from diffphong._image_io import ImageIOError, load_image

        try:
            m = load_image(mask).mean(axis=-1) > 0.5
        except ImageIOError as e:  # (had been the image reader's error, naming no option)
            # "mask PATH: ...", as the shape error below (the reader's error names the
            # path: "mask = 'm.png': m.png: file does not exist" had named it twice)
            text, where = str(e), os.fspath(mask)
            raise FitError(f"mask {text}" if text.startswith(f"{where}: ")
                           else f"mask {where}: {text}") from None
    else:
        m = np.asarray(mask)
        if m.dtype != bool and not np.issubdtype(m.dtype, np.number):
            raise FitError(f"mask = {mask!r:.60}: must be a bool (H, W) array, an array of "
                           f"numbers (> 0.5 counts) or an image path")
        if m.ndim == 3:
            m = m.mean(axis=-1)
        m = m > 0.5 if m.dtype != bool else m
    if m.shape != tuple(shape[:2]):
        where = f"mask {os.fspath(mask)}: " if path else "mask "
        raise FitError(f"{where}shape {m.shape} does not match the target image {shape[:2]}")
    return m


def _prepare(target, scene: Scene, *, mask, weights, noise, sigma, saturation_aware, clip,
             space, nan_policy, poisson_floor, variance=None):
    """Validate one target and build its (comparison-space target, weights, saturated)."""
    if isinstance(target, str | bytes | os.PathLike):
        raise FitError(f"target image = {target!r}: must be an image array "
                       f"(diffphong.load_image reads an image file)")
    y = np.asarray(target)
    if not np.issubdtype(y.dtype, np.floating):
        # 8- or 16-bit codes (an image read by PIL or imageio) taken as linear values
        # would be fitted at 255x the render's scale without any error.
        raise FitError(f"target image has dtype {y.dtype}: fitting needs linear float "
                       f"values (diffphong.load_image decodes 8- and 16-bit files to them)")
    y = np.asarray(y, dtype=np.float64)
    cam = scene.camera
    want = (cam.height, cam.width, 3)
    if y.ndim != 3 or y.shape[2] != 3:
        raise FitError(f"target image has shape {y.shape}: it must be an (H, W, 3) array "
                       f"of linear RGB values")
    if y.shape != want:
        raise FitError(f"target image has shape {y.shape}, but the scene's camera renders "
                       f"{want} (height, width, 3): use a scene with [camera] width = "
                       f"{y.shape[1]} and height = {y.shape[0]}, or resize the target")
    m = _load_mask(mask, y.shape)
    # (the per-pixel test over the last axis costs ~0.7 ms at 128^2: only on bad images)
    bad = None if np.isfinite(y).all() else ~np.isfinite(y).all(axis=-1)
    if bad is not None:
        if nan_policy == "error":
            k = int(bad.sum())
            raise FitError(f"target image has {k} pixel{'s' * (k != 1)} with NaN or inf "
                           f"values: mask them (nan_policy='mask', --nan mask) or fix the "
                           f"image")
        m = m & ~bad  # nan_policy == "mask" (the options are checked by _check_options)
        y = np.where(bad[..., None], 0.0, y)
    if space not in SPACES:
        raise FitError(f"space = {shown(space)}: must be one of {', '.join(SPACES)}")
    w = np.ones_like(y)
    if noise == "gaussian" and sigma is not None:
        w = w / sigma
    elif noise == "poisson":
        negative = (y < 0) & m[..., None]
        if negative.any():
            raise FitError(f"target image has {int(negative.sum())} negative value(s) "
                           f"(the lowest {float(y[negative].min()):.4g}): Poisson noise has "
                           f"none; clip the image at 0 or use noise='gaussian' (--noise gaussian)")
        w = w / np.sqrt(np.maximum(y, poisson_floor))
    if weights is not None:
        try:
            wu = np.asarray(weights, dtype=np.float64)
        except (TypeError, ValueError):
            raise FitError(f"weights = {weights!r:.60}: must be an array of numbers (H, W) or "
                           f"(H, W, 3), or a list of them, one per target") from None
        given = wu.shape  # (the message had named the shape with an axis added)
        if wu.ndim == 2:
            wu = wu[..., None]
        try:
            w = w * np.broadcast_to(wu, y.shape)
        except ValueError:
            raise FitError(f"weights of shape {given} do not match the target "
                           f"{y.shape}") from None
        bad = ~(np.isfinite(wu) & (wu >= 0))
        if np.any(bad):
            raise FitError(f"weights must be finite and >= 0: {int(np.sum(bad))} of "
                           f"{wu.size} are not (the first: {float(wu.flat[np.argmax(bad)])!r})")
    if variance is not None:  # (its options are checked by _check_options)
        w = w / _variance_sigma(variance, y, m[..., None] & (w > 0))
    everywhere = bool(m.all())
    if not everywhere:
        w = w * m[..., None]
    if saturation_aware and space == "srgb" and clip > 1:
        raise FitError(f"clip = {shown(clip)} with space = 'srgb': the sRGB comparison clips "
                       f"values to [0, 1], so a clip above 1 cannot be seen there; use "
                       f"space = 'linear' (--space linear) or a clip <= 1")
    sat = y >= clip - 1e-6 if saturation_aware else np.zeros(y.shape, bool)
    if space == "srgb":
        y = srgb_encode(np.clip(y, 0.0, 1.0))
    dt = np.dtype(scene.camera.eye.dtype)  # host arrays: one transfer per batch, in _run
    _check_weighted_range(y, w, dt, sigma, weights is not None, variance is not None)
    # Gaussian weights are 1 or 1 / sigma (> 0): without a mask or user weights every
    # residual counts
    plain = everywhere and weights is None and noise != "poisson" and variance is None
    w = _flushed(w, dt)
    n_used = y.size if plain else int((w > 0).sum())
    return y.astype(dt), w, np.asarray(sat), n_used


def _flushed(w, dt) -> np.ndarray:
    """Weights ``w`` as ``dt``, those below its smallest normal number 0. XLA:CPU flushes
    them to 0 in the solve; kept in NumPy (which holds subnormals) they had counted as
    residuals: a float32 fit weighted 1e-40 outside a half had 2x the residuals of its
    masked twin, the same loss, and pooled standard errors 1.41x too small (an audit)."""
    w = np.asarray(w, dtype=dt)
    return np.where(w >= np.finfo(dt).tiny, w, np.zeros((), dt))


def _variance_sigma(variance, mean, used=True) -> np.ndarray:
    """``sqrt(variance(mean))`` (``mean``: linear values ``(H, W, 3)``, float64), 1 where
    not ``used`` (masked, weight 0: not looked at); a :class:`FitError` for a variance
    that is not one finite number > 0 per used value."""
    v = np.asarray(variance(mean), dtype=np.float64)
    if v.shape != mean.shape:
        raise FitError(f"variance returned an array of shape {v.shape} for values of shape "
                       f"{mean.shape}: it must give one variance per value")
    used = np.broadcast_to(used, mean.shape)
    bad = used & ~(np.isfinite(v) & (v > 0))
    if bad.any():
        raise FitError(f"variance returned {int(bad.sum())} value(s) that are not finite "
                       f"and > 0 (the first {float(v[bad][0])!r}, at the value "
                       f"{float(mean[bad][0]):.6g}): the weights are 1 / sqrt(variance)")
    return np.where(used, np.sqrt(np.where(used, v, 1.0)), 1.0)


def _check_weighted_range(y, w, dt, sigma, weighted=True, variance=False) -> None:
    """A :class:`FitError` where the weighted residuals cannot be held in ``dt``: weights
    that are all 0 there (``sigma`` so large that ``1 / sigma`` underflows) or so small
    that the residuals' squares underflow (the fit would see no data and report success),
    or residuals whose squares, summed, overflow it (a tiny ``sigma`` or huge target
    values: the loss would be inf from the first step). Single weights below the smallest
    normal number (the tail of a soft weight map) are 0 there, as if masked: allowed.
    A residual is taken as at most ``|y| + 1`` (predictions of the target's order).
    ``variance``: the weights come (also) from option ``variance``, which the message
    names then."""
    info = np.finfo(dt)
    used = w > 0
    if not used.any():
        return
    if sigma is not None:
        what, fix = f"sigma = {shown(sigma)} (weights 1 / sigma)", "a smaller sigma"
    elif variance:
        what = ("the weights 1 / sqrt(variance)" + (" times the given weights" if weighted
                                                    else ""))
        fix = "a smaller variance"
    else:
        what, fix = "the weights", "larger weights"
    if not np.any(w[used] >= info.tiny):
        raise FitError(f"{what}: every weight (at most {float(w[used].max()):.3g}) is 0 in "
                       f"{info.dtype} (below {float(info.tiny):.3g}): give {fix}, or targets "
                       f"in other units")
    scaled = (np.abs(y) + 1.0) * w
    top = float(scaled[used].max())
    if top * float(info.eps) < np.sqrt(float(info.tiny)):
        raise FitError(f"{what}: the weighted residuals are at most ~{top:.3g}, whose squares "
                       f"{info.dtype} cannot resolve (below {float(info.tiny):.3g}): the loss "
                       f"would be 0; give {fix}")
    with np.errstate(over="ignore"):  # (inf in float64 as well: refused below)
        total = float(np.sum(np.square(scaled[used])))
    if total > float(info.max) / 4:
        big = float(np.max(np.abs(y[used])))
        more = (", or give a larger sigma" if sigma is not None
                else ", or give a larger variance" if variance
                else ", or give smaller weights" if weighted else "")
        raise FitError(f"the weighted residuals (up to ~{top:.3g}: target values up to "
                       f"{big:.3g}, {what} up to {float(w[used].max()):.3g}) overflow "
                       f"{info.dtype} when squared and summed (~{total:.3g}): rescale the "
                       f"target{more}")


def _has(available: list[str], name: str) -> bool:
    """Whether ``name`` is one of ``available`` (parameter names), a prefix of one, or a
    component of one (``materials.red.kd[r]``)."""
    base = split_component(name)[0]
    return any(a in (name, base) or a.startswith(name + ".") for a in available)


def _default_tols(dtype):
    """Step tolerances (rtol, atol): float32 cannot resolve steps much below 1e-5 relative,
    so tighter tolerances only spend iterations at the rounding floor."""
    return (1e-5, 1e-7) if dtype == jnp.float32 else (1e-10, 1e-12)


@dataclasses.dataclass
class _Setup:
    residual: Residual
    view: ParamView
    theta0: np.ndarray
    args: tuple
    n_used: int
    notes: tuple[str, ...] = ()  # warnings about the set-up itself
    variances: tuple = ()  # per target: its variance function (option variance), or None


def counted(n: int, noun: str) -> str:
    """``"1 target"``, ``"2 targets"``: a count and its noun, plural unless one."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _each(value, n: int, of: str, per: str, *, variance: bool = False) -> list:
    """Option ``weights`` (or, with ``variance``, option ``variance``) for each of ``n``
    targets or batch items: a list (or tuple) of arrays (of functions) gives one each and
    must have ``n`` of them (a nested list of numbers is one weight map); anything else
    is shared. ``of``, ``per``: the error's words ("2 targets", "target")."""
    one_each = isinstance(value, list | tuple) and (
        variance or (value and all(hasattr(x, "shape") for x in value)))
    if not one_each:
        return [value] * n
    if len(value) != n:
        what, one = (("variance function", "function") if variance
                     else ("weight array", "array"))
        raise FitError(f"{counted(len(value), what)} for {of}: give one per {per}, or one "
                       f"{one} for all")
    return list(value)


def _narrower(a: ParamSpec, b: ParamSpec) -> ParamSpec:
    """The one of two scenes' specs of a shared parameter whose bound every scene allows:
    a spot's cutoff is bounded by its own fixed smooth band, [smooth, 90], and a cutoff
    shared by spots of different bands had taken the first scene's, so that a fit could
    end below another scene's smooth, a scene files refuse (a review)."""
    # (only a cutoff's bound differs between scenes: box [smooth, 90] or scaled (0, 90],
    # whose lo is 0)
    return a if a.bound.lo >= b.bound.lo else b


def free_specs(scenes, free, boxes=None):
    """The free parameters of ``free`` over ``scenes``: ``(specs, per_scene)``, every
    distinct one in order of first appearance, and each scene's own (a name in several
    scenes is one shared parameter)."""
    names = [n.strip() for n in (free.split(",") if isinstance(free, str) else free)]
    names = [n for n in names if n]
    if not names:
        resolve(scenes[0], [])  # raises the empty-free-set error
    if boxes is not None and not isinstance(boxes, dict):
        raise FitError(f"boxes = {boxes!r}: must be a dict {{parameter name: (lo, hi)}}")
    boxes = dict(boxes or {})
    specs: list[ParamSpec] = []
    per_scene: list[list[ParamSpec]] = []
    params = [available_params(sc) for sc in scenes]
    available = [[p.name for p in ps] for ps in params]
    for sc, ps, avail in zip(scenes, params, available):
        here = [n for n in names if _has(avail, n)]
        # The boxes of this scene's free parameters (a box names one parameter, or one
        # component free by itself, free where a free name is it or a prefix of it).
        mine = {k: v for k, v in boxes.items()
                if split_component(k)[0] in avail and any(_has([k], n) for n in here)}
        found = resolve(sc, here, boxes=mine, available=ps) if here else []
        per_scene.append(found)
        for s in found:
            k = next((j for j, t in enumerate(specs) if t.name == s.name), None)
            if k is None:
                specs.append(s)
            elif s.bound != specs[k].bound:
                specs[k] = _narrower(specs[k], s)
    missing = [n for n in names if not any(_has(avail, n) for avail in available)]
    if missing:
        resolve(scenes[0], missing)  # raises with the list of valid names
    stray = set(boxes) - {n for s in specs for n in (s.name, split_component(s.name)[0])}
    whole = {s.name for s in specs}
    parts = sorted(k for k in stray if split_component(k)[0] in whole)
    if parts:  # (it had read "not free", of a component of a value free as a whole)
        base = split_component(parts[0])[0]
        raise FitError(f"box given for {parts[0]}, a component of {base}, which is free as "
                       f"a whole: a component's box applies when it is free by itself "
                       f"(free {parts[0]}); or give {base} one box")
    if stray:
        raise FitError(f"box given for parameters that are not free: {sorted(stray)}")
    return specs, per_scene


#: True inside :func:`fitting.profile`'s fits (see :func:`trusted`).
TRUSTED: contextvars.ContextVar[bool] = contextvars.ContextVar("trusted", default=False)


@contextlib.contextmanager
def trusted():
    """Fits whose scenes need no :func:`loadable` check: a profile's, whose scenes are
    fits of scenes checked before, with values in their boxes (the check costs ~0.7-1 ms
    a scene, a tenth of a small profile point's fit)."""
    token = TRUSTED.set(True)
    try:
        yield
    finally:
        TRUSTED.reset(token)


def loadable(scenes) -> None:
    """A :class:`FitError` for the first value of ``scenes`` that :func:`load_scene` would
    refuse, fixed values too (a radius of -1 or alpha 0 had been fitted around silently;
    see :func:`diffphong._scene_io.check_loadable`)."""
    for k, sc in enumerate(scenes):
        try:
            check_loadable(sc, "the initial scene" if len(scenes) == 1 else f"scenes[{k}]")
        except SceneError as e:
            raise FitError(f"{e} (load_scene refuses such a scene)") from None


def _setup(targets, scenes, free, *, boxes=None, **prep) -> _Setup:
    if len(targets) != len(scenes):
        raise FitError(f"{len(targets)} targets but {len(scenes)} scenes: give one scene "
                       f"per target")
    if not targets:
        raise FitError("no target image given")
    checked = []
    for k, sc in enumerate(scenes):
        try:
            sc = checked_scene(sc, "the initial scene" if len(scenes) == 1 else f"scenes[{k}]",
                               stacked="fitting.fit_batch fits one target per scene of it",
                               camera=True)
        except (TypeError, ValueError) as e:
            raise FitError(str(e)) from None
        # one float type: a float64 value set into a float32 scene (under x64) had made
        # the solver's state change type in its loop, an error from inside optimistix
        types = {x.dtype for x in jax.tree_util.tree_leaves(sc)}
        if len(types) > 1:
            sc = sc.astype(np.result_type(*types))
        checked.append(sc)
    scenes = checked
    for sc in scenes:
        for path, leaf in jax.tree_util.tree_leaves_with_path(sc):
            if not np.all(np.isfinite(np.asarray(leaf))):
                raise FitError(f"the initial scene's {jax.tree_util.keystr(path)[1:]} = "
                               f"{np.asarray(leaf).tolist()} is not finite")
    specs, per_scene = free_specs(scenes, free, boxes)
    view = ParamView(specs)
    offs = {s.name: (int(a), int(b)) for s, a, b in
            zip(specs, view.offsets[:-1], view.offsets[1:])}
    maps = tuple(tuple((s, *offs[s.name]) for s in found) for found in per_scene)
    theta0 = np.zeros(view.size)
    filled, notes = set(), []
    for sc, found in zip(scenes, per_scene):
        for s in found:
            a, b = offs[s.name]
            value = np.asarray(s.leaf(sc), np.float64)[s.index].reshape(-1)
            if s.name not in filled:
                theta0[a:b] = value
                filled.add(s.name)
            elif not np.array_equal(value, theta0[a:b]) and s.name not in notes:
                notes.append(s.name)
    notes = [f"{n} is shared by the scenes but their initial values differ: the fit "
             f"started from the first scene's that has it" for n in notes]
    try:
        check_initial(view, theta0)
    except FitError as e:
        shared = [s.name for s in specs if s.name.endswith(".cutoff")
                  and sum(s.name in [t.name for t in f] for f in per_scene) > 1]
        if any(str(e).startswith(f"initial value of {n} ") for n in shared):
            raise FitError(f"{e} (a cutoff the scenes share: at least the widest smooth band "
                           f"among them)") from None
        raise
    if not TRUSTED.get():  # (after the free values' bounds, named as parameters)
        loadable(scenes)
    ys, ws, sats, n_used = [], [], [], 0
    of = counted(len(targets), "target")
    per_target = _each(prep.get("weights"), len(targets), of, "target")
    variances = _each(prep.get("variance"), len(targets), of, "target", variance=True)
    for i, (t, sc, wt, vt) in enumerate(zip(targets, scenes, per_target, variances)):
        try:
            y, w, sat, n = _prepare(t, sc, **{**prep, "weights": wt, "variance": vt})
        except FitError as e:
            if len(targets) == 1:
                raise
            raise FitError(f"targets[{i}]: {e}") from None
        ys.append(y)
        ws.append(w)
        sats.append(sat)
        n_used += n
    if n_used == 0:
        raise FitError("every pixel is masked out: nothing to fit")
    residual = Residual(specs=tuple(specs), maps=maps,
                        saturation_aware=prep["saturation_aware"], space=prep["space"],
                        clip=float(prep["clip"]))
    args = (tuple(scenes), tuple(ys), tuple(ws), tuple(sats))
    return _Setup(residual, view, theta0, args, n_used, tuple(notes), tuple(variances))


def _residuals_counted(setup: _Setup, scenes) -> int:
    """The number of residuals of ``setup`` at its fitted ``scenes``: those weighted, less
    the target values at the clip that a saturation-aware fit predicts at or above it:
    their residual ``min(pred - clip, 0)`` is 0 there whatever the values, so they are no
    residuals (an audit: counted, they made chi^2 / dof 0.69 at 31 % clipped, and the
    pooled standard errors 1.2x too small)."""
    res = setup.residual
    if not res.saturation_aware:
        return setup.n_used
    count = 0
    for scene, w, sat in zip(scenes, setup.args[2], setup.args[3]):
        pred = np.asarray(dp.render(scene.replace_options(clamp=False)), np.float64)
        if res.space == "srgb":
            pred = srgb_encode(np.clip(pred, 0.0, 1.0))
        count += int(np.sum(np.asarray(sat) & (np.asarray(w) > 0)
                            & (pred >= res.censor_level)))
    return max(setup.n_used - count, 1)


def _finish(setup: _Setup, fitted_scenes, thetas, codes, steps, losses, gram, rss, t_solve,
            solver, starts, absolute, rcond, stall=None, counted=None) -> FitResult:
    """The result of one batch item from host (numpy) arrays: ``thetas`` ``(starts, p)``
    natural values of every start, ``gram`` (J^T J) and ``rss`` at the best one (``None``:
    that start's loss); ``counted``: :func:`_residuals_counted` there, if the stall test
    has counted them already."""
    view = setup.view
    best = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf)))
    theta = thetas[best]
    rss = float(losses[best]) if rss is None else rss
    comp = view.component_names()
    bases = [s.name for s in view.specs for _ in range(s.size)]
    lo, hi = component_bounds(view)
    bounded = np.isfinite(hi - lo)
    name, msg = _result_message(int(codes[best]))
    # (a solve cut short is not at a minimum: its chi^2 says nothing about the noise)
    scale_free = [(s, sl) for s, sl in view.slices() if s.scale_free]
    gauges = []
    for _, sl in scale_free:
        g = np.zeros(theta.size)
        g[sl] = theta[sl]
        gauges.append(g)
    n_used = _residuals_counted(setup, fitted_scenes) if counted is None else counted
    unc = analyse_gram(gram, rss, comp, bases, n_used, rcond=rcond,
                       scale_by_residuals=not absolute,
                       spans=np.where(bounded, hi - lo, np.abs(theta) + 1.0),
                       check_chi2=name == "successful", gauges=gauges)
    warnings = list(setup.notes) + list(unc.warnings)
    if not absolute and n_used > theta.size and at_rounding(rss, setup.args):
        # (a noise-free target had been given standard errors of ~1e-10 without a word,
        # and its profile intervals, in units of that variance, excluded the estimate: a
        # fresh-user review)
        dtype = np.dtype(setup.args[1][0].dtype).name
        warnings.insert(0, f"the residuals are at the rounding level of the target's values "
                           f"(RMS {np.sqrt(rss / n_used):.3g}, within {ROUNDING_EPS} {dtype} "
                           f"epsilons of them): the target looks noise-free, and the "
                           f"standard errors, scaled by the residual variance, measure "
                           f"rounding, not noise; give sigma (the noise level) for errors "
                           f"in noise units")
    if setup.residual.saturation_aware and all(
            np.all(np.asarray(sat)[np.asarray(w) > 0])
            for w, sat in zip(setup.args[2], setup.args[3])):
        # (a target all at the clip had been fitted without a word: a light position
        # "measured" +- 7e-5, an edge-case review)
        warnings.insert(0, f"every one of the {setup.n_used} target values fitted is at "
                           f"the clip (censored): the fit knows only that each prediction "
                           f"is at least the clip, so its values and errors rest on no "
                           f"measured value")
    width = np.where(bounded, hi - lo, 1.0)
    finite = np.isfinite(unc.stderr)
    at = [i for i in range(theta.size)
          if finite[i] and (theta[i] - lo[i] <= NUDGE * width[i]
                            or hi[i] - theta[i] <= NUDGE * width[i])]
    near = [i for i in range(theta.size) if finite[i] and i not in at
            and min(theta[i] - lo[i], hi[i] - theta[i]) < 2.0 * unc.stderr[i]]
    if at:
        warnings.append(
            f"{', '.join(f'{comp[i]} = {theta[i]:.4g}' for i in at)} ended at a bound: "
            f"the uncertainty there is one-sided, which a standard error (symmetric, from "
            f"the curvature) does not describe (fitting.profile, --profile: an interval "
            f"that stops at the bound); values at bounds can also be a local minimum's "
            f"corner, which several starts (starts=8) tell from the best fit")
    if near:
        warnings.append(
            f"{', '.join(f'{comp[i]} = {theta[i]:.4g} +- {unc.stderr[i]:.3g}' for i in near)}"
            f": a bound lies within 2 standard errors, so the symmetric interval crosses it "
            f"(fitting.profile, --profile: an interval that stops at the bound)")
    if stall:
        drop, moved = stall
        where = ", ".join(f"{comp[i]} = {theta[i]:.4g}" for i in moved)
        name = "stalled"
        msg = (f"not a minimum: a step within the bounds, mostly along {where}, would "
               f"still lower the loss by ~{drop:.3g} residual variances (after {RESUMES} "
               f"resumes); the values and standard errors are not a fit's: try another "
               f"initial value or more starts")
        warnings.insert(0, f"stalled: {msg}")
    spread = None
    if starts > 1:
        # Starts at the best minimum: a loss within 1e-6 of the best or a tenth of one
        # residual variance (a chi^2 0.1 above the best: points within 0.32 standard errors
        # of it). In float32 the loss's rounding, ~1e-2 chi^2 units at sigma 1e-3, had left
        # out starts at the same minimum under 1e-6 alone (an audit).
        var = 1.0 if absolute else float(rss) / max(n_used - theta.size, 1)
        close = max(1e-6 * abs(float(losses[best])) + 1e-12, 0.1 * var)
        spread = {
            "losses": np.asarray(losses, dtype=float).tolist(),
            "best": best,
            "std": view.split(np.nanstd(thetas, axis=0)),
            "min": view.split(np.nanmin(thetas, axis=0)),
            "max": view.split(np.nanmax(thetas, axis=0)),
            "n_at_best": int(np.sum(np.abs(losses - losses[best]) <= close)),
        }
    loss = float(rss)
    return FitResult(
        names=view.names,
        component_names=comp,
        initial=view.split(setup.theta0),
        value=view.split(theta),
        stderr=view.split(unc.stderr),
        covariance=unc.covariance,
        correlation=unc.correlation,
        singular_values=unc.singular_values,
        warnings=warnings,
        identifiable=unc.identifiable,
        unconstrained=unc.unconstrained,
        status=name,
        message=msg,
        success=name == "successful",
        iterations=int(steps[best]),
        loss=loss,
        rms=float(np.sqrt(loss / max(n_used, 1))),
        residual_variance=unc.residual_variance,
        time_s=t_solve,
        solver=solver,
        starts=spread,
        scenes=list(fitted_scenes),
        n_residuals=n_used,
        dof=unc.dof,
        # (a free direction with no share on the value, by the rule that marks its
        # components' errors infinite, leaves it alone: a direction and an unused
        # material's kd free had leaked 1e-19 onto it and made its angle error infinite)
        scale_free={s.name: scale_free_summary(
            theta[sl], unc.estimable[sl, sl],
            [r[sl] for r, w in zip(unc.free_directions, unc.null_directions)
             if np.any(np.abs(w[sl]) > 1e-3)])
            for s, sl in scale_free},
    )


#: ``noise = "poisson"`` weights a value by ``1 / sqrt(model)``, the Poisson standard
#: deviation of unit gain; a first solve takes the observed values for the model, and up
#: to ``POISSON_PASSES`` more (from where the last ended, the compiled solve reused) take
#: the last solve's predictions, until no weight changes by more than
#: ``POISSON_TOLERANCE`` (relative). The fixed point is the Poisson maximum-likelihood
#: estimate (its score equations, ``sum (y - mu) / mu dmu/dtheta = 0``); weights from the
#: observations alone biased the fit by up to 1.8 standard errors in an audit.
POISSON_PASSES = 3
POISSON_TOLERANCE = 1e-3


def _assess(residual, setups, host, numbers, dtype, absolute: bool, fitted, rtol=0.0):
    """Per batch item of a solve: ``(J^T J, r^T r or None, stall, counted)`` at its best
    start (``None``: the solver's own r^T r, its loss; the stall test: :func:`stalled`;
    ``counted``: :func:`_residuals_counted`, where the stall test needed it), and the
    residuals and Jacobian blocks if they had to be fetched (else ``None``); ``fitted``:
    per item, the solve's scenes at its best start. ``host``: the
    first six of ``numbers`` (see :func:`_solve`) on the host; ``rtol``: the solver's
    relative tolerance (the stall test's ``exact``)."""
    thetas, codes, _, losses, grams, grads = host
    rows = max(y.size // 3 for y in setups[0].args[1])  # residuals per channel plane
    fetched, found = None, []
    for k, st in enumerate(setups):
        gram = solver_gram(grams[k], dtype, rows)
        if gram is None:
            if fetched is None:
                fetched = jax.device_get(numbers[6:])
            gram, rss = gram_and_rss(residual, *fetched, k)
        else:
            rss = None
        loss = np.asarray(losses[k], np.float64)
        best = int(np.nanargmin(np.where(np.isfinite(loss), loss, np.inf)))
        # only a solve that claims convergence (not one capped by max_steps)
        converged = _result_message(int(codes[k][best]))[0] == "successful"
        # (the variance estimate's count, as in _finish, which reuses it; only where it is
        # used)
        counted = None if absolute or not converged else _residuals_counted(st, fitted[k])
        floor = 2.0 * float(loss_floor(st.args))  # sum (eps w y)^2
        eps = float(np.finfo(st.args[1][0].dtype).eps)
        stall = stalled(st.view, thetas[k][best], gram, grads[k],
                        float(loss[best]) if rss is None else rss,
                        st.n_used if counted is None else counted, absolute, floor,
                        float(rtol) ** 2 * floor / eps**2) if converged else None
        found.append((gram, rss, stall, counted))
    return found, fetched


def _restart(setups, thetas, dtype, nudge: float) -> np.ndarray:
    """Unconstrained starts ``(B, N, p)`` from the natural values every start ended at."""
    return np.stack([to_unconstrained(st.view, np.asarray(thetas[k], np.float64), nudge)
                     for k, st in enumerate(setups)]).astype(np.dtype(dtype))


def _model_sigma(st, t: int, floor: float | None, mu, used) -> np.ndarray:
    """The model-dependent noise sigma of target ``t``'s weights (``1 / sigma``) at the
    values ``mu`` (float64), ``used`` where the weights are > 0: ``sqrt(max(mu, floor))``
    for Poisson noise (``floor`` given), else ``sqrt(variance(mu))`` of option
    ``variance`` (1 where not used)."""
    if floor is not None:
        return np.sqrt(np.maximum(mu, floor))
    return _variance_sigma(st.variances[t], mu, used)


def _reweight_base(st, floor: float | None) -> list[np.ndarray]:
    """Each target's weights without their model-dependent factor (:func:`_model_sigma`
    at the observed values): the user's weights times the mask."""
    out = []
    for t, (y, w) in enumerate(zip(st.args[1], st.args[2])):
        w64 = np.asarray(w, np.float64)
        out.append(w64 * _model_sigma(st, t, floor, np.asarray(y, np.float64), w64 > 0))
    return out


def _reweighted(setups, base, r, floor: float | None):
    """``setups`` with weights from the predictions ``y + r / w`` of the residual parts
    ``r`` (leading batch axis; part ``j``: channel ``j % 3`` of target ``j // 3``): Poisson
    weights (``floor`` given) or option ``variance``'s; and the largest relative change
    of a weight. Poisson values observed as 0 where the model predicts at most ``floor``
    (background) have no residual and no variance: they leave the count of residuals
    (else the pooled variance comes out low, by 25 % in an audit whose images were a
    quarter background)."""
    out, change = [], 0.0
    for k, st in enumerate(setups):
        scenes, ys, ws, sats = st.args
        new_ws, n_used = [], 0
        for t, (y, w, b) in enumerate(zip(ys, ws, base[k])):
            y64, w64 = np.asarray(y, np.float64), np.asarray(w, np.float64)
            res = np.stack([np.asarray(r[3 * t + c][k], np.float64).reshape(y.shape[:2])
                            for c in range(3)], axis=-1)
            pred = y64 + np.divide(res, w64, out=np.zeros_like(res), where=w64 > 0)
            nw = np.where(w64 > 0, b / _model_sigma(st, t, floor, pred, w64 > 0), 0.0)
            nw = _flushed(nw, np.asarray(w).dtype).astype(np.float64)
            silent = (y64 == 0) & (pred <= floor) if floor is not None else False
            n_used += int(np.sum((nw > 0) & ~silent))
            change = max(change, float(np.max(np.abs(nw - w64) / np.where(w64 > 0, w64, 1.0))))
            new_ws.append(nw.astype(np.asarray(w).dtype))  # (exact: flushed in its type)
        out.append(dataclasses.replace(st, args=(scenes, ys, tuple(new_ws), sats),
                                       n_used=max(n_used, 1)))
    return out, change


def _number(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _check_options(*, starts, seed, rtol, atol, rcond, learning_rate, sigma, noise,
                   poisson_floor, nan_policy, free, clip, saturation_aware=False,
                   variance=None, space="linear") -> None:
    """A :class:`FitError` naming the first option with a value the fit cannot use."""
    def bad(name, value, what):
        # (an image's worth of sigmas had been printed whole)
        text = (f"an array of shape {np.shape(value)}"
                if isinstance(value, np.ndarray | jax.Array) and np.ndim(value) > 0
                else shown(value))
        raise FitError(f"{name} = {text}: must be {what}")

    if not (_number(starts) and float(starts).is_integer() and 1 <= starts <= MAX_STARTS):
        bad("starts", starts, f"an integer in [1, {MAX_STARTS}]")
    if not (_number(seed) and float(seed).is_integer() and 0 <= seed < 2**32):
        bad("seed", seed, "an integer in [0, 2**32)")
    for name, v in (("rtol", rtol), ("atol", atol)):
        if v is not None and not (_number(v) and 0 <= v < np.inf):
            bad(name, v, "a finite number >= 0")
    if not (_number(rcond) and 0 < rcond < 1):
        bad("rcond", rcond, "a number in (0, 1)")
    if not (_number(learning_rate) and 0 < learning_rate < np.inf):
        bad("learning_rate", learning_rate, "a finite number > 0")
    if noise not in NOISE_MODELS:
        bad("noise", noise, f"one of {', '.join(NOISE_MODELS)}")
    if sigma is not None:
        if noise != "gaussian":
            raise FitError(f"sigma = {shown(sigma)} is the Gaussian noise level: it does not go "
                           f"with noise = {shown(noise)}")
        if not (_number(sigma) and 0 < sigma < np.inf):
            bad("sigma", sigma, "a finite number > 0 (for per-pixel sigmas pass weights = "
                "1 / sigma)")
    if not (_number(poisson_floor) and 0 < poisson_floor < np.inf):
        bad("poisson_floor", poisson_floor, "a finite number > 0")
    if noise == "poisson" and space == "srgb":  # (another space: _prepare names it)
        # (the linear values' shot-noise weights had been put on sRGB-encoded residuals,
        # whose noise the encoding's slope scales: the estimates' spread was 0.42-1.55x
        # their scaled standard errors, a 95 % interval of the light's x
        # covered 44 % of 200 draws, and the background's zero residuals counted; a review)
        raise FitError("noise = 'poisson' weights by the shot noise of linear values: it "
                       "does not go with space = 'srgb' (whose residuals are "
                       "sRGB-encoded); fit the linear values (space = 'linear')")
    if not (_number(clip) and 0 < clip < np.inf):
        bad("clip", clip, "a finite number > 0 (the value clipped targets saturate at)")
    if nan_policy not in ("error", "mask"):
        bad("nan_policy", nan_policy, "'error' or 'mask'")
    if not isinstance(saturation_aware, bool | np.bool_):  # ("no" had been true)
        bad("saturation_aware", saturation_aware, "True or False")
    if variance is not None:
        each = variance if isinstance(variance, list | tuple) else [variance]
        if not each or not all(callable(f) for f in each):
            bad("variance", variance, "a function of the predicted linear values (H, W, 3) "
                "giving their noise variance, or a list of them, one per target")
        if noise != "gaussian" or sigma is not None:
            given = f"sigma = {shown(sigma)}" if sigma is not None else f"noise = {shown(noise)}"
            raise FitError(f"variance gives the noise model: it does not go with {given}")
        if space == "srgb":  # (another space: _prepare names it, as for poisson)
            raise FitError("variance gives the noise of linear values: it does not go with "
                           "space = 'srgb' (whose residuals are sRGB-encoded)")
    names = [free] if isinstance(free, str) else free
    if not (isinstance(names, list | tuple) and all(isinstance(n, str) for n in names)):
        bad("free", free, "parameter names: a list of strings or a comma-separated string")


#: The options that say how targets become weighted residuals (:func:`_prepare`), with
#: their defaults; ``weights`` is one of them, given per target or per batch item.
PREPARATION = dict(mask=None, weights=None, noise="gaussian", sigma=None,
                   saturation_aware=False, clip=1.0, space="linear", nan_policy="error",
                   poisson_floor=1e-3, variance=None)


def preparation(**given) -> dict:
    """:data:`PREPARATION` with the options ``given``; a TypeError names any other."""
    unknown = sorted(set(given) - set(PREPARATION))
    if unknown:
        raise TypeError(f"unexpected fit option(s): {', '.join(unknown)}")
    return {**PREPARATION, **given}


def absolute_weights(scale_covariance, sigma, variance=None) -> bool:
    """Whether the weighted residuals are in noise sigmas (a known ``sigma`` or
    ``variance``, or ``scale_covariance=False``), so that covariances are not scaled by
    their variance.
    Anything but None, True and False is a :class:`FitError` (0 and 1 had passed a
    ``in (None, True, False)`` check, and 0 then scaled)."""
    if isinstance(scale_covariance, np.bool_):
        scale_covariance = bool(scale_covariance)
    if not (scale_covariance is None or isinstance(scale_covariance, bool)):
        raise FitError(f"scale_covariance = {shown(scale_covariance)}: must be None (scale unless "
                       f"sigma is given), True or False")
    known = sigma is not None or variance is not None
    return scale_covariance is False or (scale_covariance is None and known)


def _run(targets_b, scenes_b, free, *, solver="lm", starts=1, seed=0, rtol=None, atol=None,
         max_steps=None, learning_rate=0.05, scale_covariance=None, rcond=1e-5, boxes=None,
         batch="auto", **given) -> list[FitResult]:
    """Shared driver: ``targets_b[k]`` and ``scenes_b[k]`` are the images of batch item k;
    ``given``: options of :data:`PREPARATION`."""
    batch_mode = resolve_batch_mode(batch, minimiser=solver in ("bfgs", "adam"),
                                    items=len(targets_b) * int(starts))
    if solver not in SOLVERS:
        raise FitError(f"solver = {shown(solver)}: must be one of {', '.join(SOLVERS)}")
    prep = preparation(**given)
    if np.ndim(prep["sigma"]) == 0 and hasattr(prep["sigma"], "dtype") \
            and np.asarray(prep["sigma"]).dtype.kind in "iuf":
        prep["sigma"] = float(prep["sigma"])  # (jnp.std(...) had been refused as no number)
    weights = prep.pop("weights")
    noise, sigma, poisson_floor = prep["noise"], prep["sigma"], prep["poisson_floor"]
    _check_options(starts=starts, seed=seed, rtol=rtol, atol=atol, rcond=rcond,
                   learning_rate=learning_rate, sigma=sigma, noise=noise,
                   poisson_floor=poisson_floor, nan_policy=prep["nan_policy"], free=free,
                   clip=prep["clip"], saturation_aware=prep["saturation_aware"],
                   variance=prep["variance"], space=prep["space"])
    prep["saturation_aware"] = bool(prep["saturation_aware"])
    b = len(targets_b)
    # fit_batch: one weight array per item; a single item passes a list on to its targets
    item_weights = _each(weights, b, f"a batch of {b}", "item") if b > 1 else [weights]
    variance = prep.pop("variance")
    item_variances = (_each(variance, b, f"a batch of {b}", "item", variance=True) if b > 1
                      else [variance])
    setups = []
    for k, args in enumerate(zip(targets_b, scenes_b, item_weights, item_variances)):
        # (a batch's item had not been named: "every pixel is masked out", of which?)
        try:
            setups.append(_setup(args[0], args[1], free, boxes=boxes, weights=args[2],
                                 variance=args[3], **prep))
        except FitError as e:
            if b == 1:
                raise
            raise FitError(f"item {k} of the batch: {e}") from None
    scenes_b = [list(st.args[0]) for st in setups]  # (checked: arrays of one float type)
    s0 = setups[0]
    for k, item in enumerate(scenes_b[1:], 1):  # (had been a pytree error from stacking)
        for sa, sb in zip(scenes_b[0], item):
            if (diff := structure_difference(sa, sb)) is not None:
                raise FitError(f"every item of a batch must have one scene structure: item "
                               f"{k}'s scene differs from item 0's in {diff} (fit them in "
                               f"separate batches)")
    for k, st in enumerate(setups[1:], 1):
        if st.residual != s0.residual:
            # (a spot's cutoff bound by its own smooth band: two items' bands differed, and
            # the error had not said how the items differ)
            bounds = [(a.name, a.bound, b.bound) for a, b in zip(s0.residual.specs,
                                                                 st.residual.specs)
                      if a.name == b.name and a.bound != b.bound]
            if bounds:
                name, b0, bk = bounds[0]
                raise FitError(f"every item of a batch must bound its values alike: item {k}'s "
                               f"{name} is bounded {bk.describe()}, item 0's {b0.describe()} "
                               f"(a cutoff by its spot's smooth band); fit them in separate "
                               f"batches")
            raise FitError("every item of a batch must have the same scene structure and "
                           "free set")
    dtype = scenes_b[0][0].camera.eye.dtype
    d_rtol, d_atol = _default_tols(dtype)
    rtol = d_rtol if rtol is None else rtol
    atol = d_atol if atol is None else atol
    bound = default_max_steps(solver)
    if max_steps is None:
        max_steps = bound
    # (an integral float, 2.0, is an integer, as for starts: it had been refused)
    if not (_number(max_steps) and float(max_steps).is_integer()
            and 1 <= max_steps <= MAX_STEPS):
        raise FitError(f"max_steps = {shown(max_steps)}: must be an integer in [1, {MAX_STEPS}]")
    max_steps = int(max_steps)
    # The solve's loop bound is static (a new bound compiles a new program); the limit
    # itself is traced, so that any max_steps up to the default reuses one program.
    bound = max(bound, int(max_steps))
    opt = step_capped(make_solver(solver, rtol, atol, learning_rate), int(max_steps))
    u0 = []
    for st in setups:
        # Each item's starts from its own generator of ``seed``: those of fit(target_k,
        # scene_k, seed=seed). One generator for the batch had drawn item k's starts after
        # items 0..k-1's, so that an item's starts (its spread, n_at_best, and where the
        # problem has several minima its fit) depended on its position in the batch.
        rng = np.random.default_rng(seed)
        rows = [to_unconstrained(st.view, st.theta0)]
        rows += [to_unconstrained(st.view, random_natural(st.view, st.theta0, rng))
                 for _ in range(int(starts) - 1)]
        u0.append(np.stack(rows))
    u0 = np.stack(u0).astype(np.dtype(dtype))
    # Stacked on the host and handed to the compiled solve as numpy arrays (transferred in
    # its dispatch: eager jnp.stack costs a dispatch per leaf, device_put ~1 ms of Python).
    def stack(*xs):
        if not eqx.is_array(xs[0]):
            return xs[0]
        return np.asarray(xs[0])[None] if len(xs) == 1 else np.stack([np.asarray(x) for x in xs])

    args = jax.tree_util.tree_map(stack, *[st.args for st in setups])
    # A known sigma makes the residuals noise sigmas: absolute errors unless asked otherwise
    absolute = absolute_weights(scale_covariance, sigma, variance)
    t0 = time.perf_counter()
    total_steps = 0
    # Poisson or option variance's weights from the model, by iterative reweighting (see
    # POISSON_PASSES)
    floor = poisson_floor if variance is None else None
    reweight = ((variance is not None or noise == "poisson") and prep["space"] == "linear"
                and not prep["saturation_aware"])
    base = [_reweight_base(st, floor) for st in setups] if reweight else None
    for rpass in range(POISSON_PASSES + 1 if reweight else 1):
        for attempt in range(RESUMES + 1):
            numbers, fitted_all = _solve(s0.residual, opt, u0, args, bound, np.asarray(True),
                                         batch_mode)
            host = jax.device_get(numbers[:6])
            total_steps = total_steps + np.asarray(host[2])
            found, fetched = _assess(s0.residual, setups, host, numbers, dtype, absolute,
                                     fitted_all, rtol)
            if all(stall is None for _, _, stall, _ in found) or attempt == RESUMES:
                break
            # Resume every start from where it ended (inside the bounds, where the
            # reparameterisation's derivative is not vanishingly small).
            u0 = _restart(setups, host[0], dtype, RESUME_NUDGE)
        if not reweight or rpass == POISSON_PASSES:
            break
        r = jax.device_get(numbers[6]) if fetched is None else fetched[0]
        setups, change = _reweighted(setups, base, r, floor)
        if change < POISSON_TOLERANCE:
            break
        args = jax.tree_util.tree_map(stack, *[st.args for st in setups])
        u0 = _restart(setups, host[0], dtype, NUDGE)
    elapsed = (time.perf_counter() - t0) / b
    thetas, codes, _, losses = host[:4]
    out = []
    for k, (st, (gram, rss, stall, counted)) in enumerate(zip(setups, found)):
        out.append(_finish(st, fitted_all[k], np.asarray(thetas[k], np.float64), codes[k],
                           total_steps[k], np.asarray(losses[k], np.float64), gram, rss,
                           elapsed, solver, int(starts), absolute, rcond, stall, counted))
    for res, w, v in zip(out, item_weights, item_variances):  # (fitting.profile compares
        res.preparation = {**prep, "weights": w, "variance": v,  # them with its own)
                           "scale_covariance": scale_covariance}
    return out


def fit(target, scene: Scene, free: Sequence[str] | str, **options) -> FitResult:
    """Fit the free parameters of ``scene`` so that it renders ``target``.

    ``free``: parameter names or prefixes of whole name parts (``materials.red``,
    ``lights.0``; not ``materials.re``), or one component (``lights.0.position[y]``), a
    list or a comma-separated string. Options: ``solver`` (lm | gn | dogleg | bfgs |
    adam), ``starts``, ``seed``,
    ``rtol``, ``atol``, ``max_steps``, ``learning_rate`` (adam), ``boxes`` ({name: (lo,
    hi)}: a box within a parameter's bounds, which it replaces; extra starts are drawn
    uniformly in it), ``mask`` (bool (H, W) array or image path), ``weights``
    (multipliers of the residuals, ``1 / sigma`` per value, not ``1 / sigma^2``: (H, W)
    or (H, W, 3)), ``noise`` (gaussian: residuals ``pred - y``, times ``1 / sigma`` if
    ``sigma`` is given; poisson: times ``1 / sqrt(max(mu, poisson_floor))``, refitted
    from the model's ``mu``; none: as gaussian, without a sigma), ``sigma``,
    ``variance`` (a function of the predicted linear values ``(H, W, 3)`` giving their
    noise variance, e.g. a ``data_synth`` sample's ``sensor.target_variance``, or a list,
    one per target: residuals times ``1 / sqrt(variance)``, from the observed values first
    and refitted from the model's, as for poisson; absolute standard errors),
    ``poisson_floor`` (default 1e-3), ``saturation_aware``, ``clip``, ``space`` (linear
    | srgb), ``nan_policy`` (error | mask), ``scale_covariance`` (default None: the
    covariance is scaled by the residual variance ``loss / dof`` unless ``sigma`` or
    ``variance`` is given; so with ``weights`` or ``noise = "poisson"`` alone the errors
    are scaled, not absolute; True or False forces it), ``rcond``, ``batch``
    (auto | vmap | map: how several starts or batch items share the compiled solve, see
    :data:`BATCH_MODES`). Failures to converge come back in ``result.status``; bad
    values raise :class:`FitError`, an unknown option a ``TypeError``.
    """
    return _run([[target]], [[scene]], free, **options)[0]


def fit_multi(targets: Sequence, scenes: Sequence[Scene], free, **options) -> FitResult:
    """One fit over several images, each with its own scene; a free parameter name that
    appears in several scenes is one shared parameter. ``weights`` may be one array for
    every image or a list of arrays, one per image."""
    # (one image and one scene had been "TypeError: 'Scene' object is not iterable")
    if isinstance(scenes, Scene | str | bytes) or not hasattr(scenes, "__iter__"):
        raise FitError(f"scenes must be a list of diffphong.Scene, one per target, not "
                       f"{type(scenes).__name__} (fitting.fit fits one image)")
    if isinstance(targets, np.ndarray | jax.Array) and np.ndim(targets) != 4:
        raise FitError(f"targets of shape {np.shape(targets)}: fit_multi needs a list of "
                       f"(H, W, 3) images, one per scene (one image: fit)")
    return _run([list(targets)], [list(scenes)], free, **options)[0]


def fit_batch(targets, scene: Scene | Sequence[Scene], free, **options) -> list[FitResult]:
    """Independent fits of a batch of targets ``(B, H, W, 3)`` in one compiled solve
    (vmapped on accelerators; on CPU lax.mapped, except BFGS and Adam over several items,
    which are vmapped; option ``batch``).

    ``scene`` is the initial scene of every item, one scene per item (same structure), or
    a stacked batch of them (``data_synth.Dataset.load_batch``'s scene: item ``i`` starts
    from its scene ``i``); ``weights`` likewise one array for every item or a list of
    arrays, one per item, and ``variance`` one function or a list of them (for example
    each sample's ``data_synth`` ``sensor.target_variance``).
    """
    shape = None  # (a nested list of one image had been taken as a batch of its rows)
    if isinstance(targets, np.ndarray | jax.Array | list | tuple):
        try:
            shape = np.shape(targets)
        except ValueError:  # images of different sizes: each is checked by its fit
            pass
    if shape is not None and shape != (0,) and len(shape) != 4:
        raise FitError(f"targets of shape {shape}: fit_batch needs a batch "
                       f"(B, H, W, 3) or a list of (H, W, 3) images (one image: fit)")
    targets = list(targets)
    if not targets:
        raise FitError("fit_batch was given no targets")
    n_stacked = stacked_size(scene) if isinstance(scene, Scene) else None
    if n_stacked is not None:  # (its leaves had reached NumPy's broadcasting as they were)
        scenes = [jax.tree_util.tree_map(lambda x, i=i: x[i], scene) for i in range(n_stacked)]
    else:
        scenes = list(scene) if isinstance(scene, list | tuple) else [scene] * len(targets)
    if len(scenes) != len(targets):
        raise FitError(f"{len(targets)} targets but {len(scenes)} scenes")
    return _run([[t] for t in targets], [[s] for s in scenes], free, **options)
