"""Section 3, recovery accuracy: relative error of each parameter group over random
problems, per noise level and solver, and time-to-accuracy curves.

The problems are solved exactly as :func:`fitting.fit_batch` solves them (the same
:class:`fitting._fit.Residual`, the same optimistix solvers and tolerances, the fused
Jacobian for the Gauss-Newton family, one compiled ``optx.least_squares`` over the batch,
vmapped or lax.mapped as ``fit_batch`` chooses),
with one addition: the solver is wrapped so that it also stops after ``cap`` steps, where
``cap`` is an array. ``max_steps`` is a static argument of a compiled solve, so running
``fit_batch`` at several ``max_steps`` would compile once per value; with a dynamic cap
every solver compiles once and serves every noise level and every point of its
time-to-accuracy curve (``cap`` = 1, 2, 4, ... steps, each a fresh solve from the start).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import diffphong as dp
import fitting
from diffphong._compile import jit
from fitting._bounds import to_natural, to_unconstrained
from fitting._fit import (
    _default_tols,
    _lm_state,
    _setup,
    keeps_jacobian,
    least_squares,
    resolve_batch_mode,
    step_capped,
)

from . import _problem as P


@jit
def _solve(residual, solver, u0, args, max_steps: int, gate, batch_mode: str):
    """``u0`` ``(B, p)``, ``args`` batched: fitted ``u``, steps, converged flags.
    ``gate``: ``jnp.asarray(True)`` (see ``fitting._fit._FusedJacobian``)."""

    keep = keeps_jacobian(solver)

    def one(u, a):
        sol = least_squares(residual, solver, u, a, max_steps, gate)
        # LevenbergMarquardt's steps are its trials, as fitting reports them and as the cap
        # counts them: its first loop trip only evaluates the start, so num_steps is one
        # more (a cap of 1 step had been reported as 2 steps taken)
        steps = _lm_state(sol.state).trials if keep else sol.stats["num_steps"]
        return sol.value, steps, sol.result == optx.RESULTS.successful

    if batch_mode == "vmap":
        return jax.vmap(one)(u0, args)
    return jax.lax.map(lambda x: one(*x), (u0, args))


class Problems:
    """``n`` random problems of one structure: truths, starts, clean images, signals."""

    def __init__(self, size: int, n: int, seed: int, spread: float = 0.3):
        rng = np.random.default_rng(seed)
        self.base = P.truth_scene(size)
        self.view = P.view_of(self.base)
        self.truth = P.random_truths(self.view, n, rng)  # (n, p), natural units
        self.theta0 = P.perturb(self.view, self.truth, spread, rng)  # the starts
        self.clean = [np.asarray(dp.render(P.inject(self.view, self.base, t)))
                      for t in self.truth]
        self.signal = np.array([P.signal_level(c) for c in self.clean])
        self.start_scenes = [P.inject(self.view, self.base, t) for t in self.theta0]
        self.rng = rng

    def targets(self, level: float) -> list[np.ndarray]:
        return [P.noisy(c, level * s, self.rng) for c, s in zip(self.clean, self.signal)]

    def batch(self, targets) -> tuple:
        """The residual (one for all problems) and the stacked ``args`` of ``targets``."""
        prep = dict(mask=None, weights=None, noise="gaussian", sigma=None,
                    saturation_aware=False, clip=1.0, space="linear", nan_policy="error",
                    poisson_floor=1e-3)
        setups = [_setup([t], [s], list(P.FREE_NAMES), **prep)
                  for t, s in zip(targets, self.start_scenes)]
        args = jax.tree_util.tree_map(
            lambda *xs: jnp.stack(xs) if eqx.is_array(xs[0]) else xs[0],
            *[st.args for st in setups])
        return setups[0].residual, args


class Runner:
    """Compiled capped solves of ``problems`` for one solver (compiles on first use)."""

    def __init__(self, problems: Problems, solver: str, max_steps: int,
                 learning_rate: float = 0.05):
        self.problems, self.max_steps = problems, int(max_steps)
        dtype = problems.base.camera.eye.dtype
        self.solver = fitting.make_solver(solver, *_default_tols(dtype), learning_rate)
        self.u0 = jnp.asarray(to_unconstrained(problems.view, problems.theta0), dtype)
        self.batch_mode = resolve_batch_mode(
            "auto", minimiser=isinstance(self.solver, optx.AbstractMinimiser),
            items=int(self.u0.shape[0]))

    def solve(self, batch, cap: int | None = None, repeats: int = 1) -> dict:
        """Solve every problem of ``batch`` (:meth:`Problems.batch`) in at most ``cap``
        steps; errors, steps and wall time (the median of ``repeats`` solves)."""
        residual, args = batch
        cap = self.max_steps if cap is None else int(cap)
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            u, steps, conv = _solve(residual, step_capped(self.solver, cap), self.u0, args,
                                    self.max_steps, jnp.asarray(True),
                                    self.batch_mode)
            jax.block_until_ready(u)
            walls.append(time.perf_counter() - t0)
        theta = np.asarray(to_natural(self.problems.view, u), np.float64)
        finite = np.all(np.isfinite(theta), axis=1)
        errs = P.group_errors(self.problems.view, theta, self.problems.truth)
        return dict(errors=errs, steps=np.asarray(steps), converged=np.asarray(conv) & finite,
                    finite=finite, wall_s=float(np.median(walls)))

    def warm_up(self, batch) -> float:
        t0 = time.perf_counter()
        self.solve(batch, cap=1)
        return time.perf_counter() - t0


def _quantiles(x: np.ndarray) -> dict:
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def worst_group(errors: dict) -> np.ndarray:
    return np.max(np.stack(list(errors.values())), axis=0)


def summarise(out: dict, n: int, tolerance: float) -> dict:
    errs = out["errors"]
    ok = out["converged"] & (worst_group(errs) <= tolerance)
    return dict(
        groups={g: _quantiles(e) for g, e in errs.items()},
        worst_group=_quantiles(worst_group(errs)),
        success_rate=float(np.mean(ok)),
        converged_rate=float(np.mean(out["converged"])),
        finite_rate=float(np.mean(out["finite"])),
        mean_iterations=float(np.mean(out["steps"])),
        wall_s_batch=float(out["wall_s"]),
        wall_s_per_fit=float(out["wall_s"] / n),
    )


def geometric_caps(max_steps: int) -> list[int]:
    caps = [1]
    while caps[-1] * 2 < max_steps:
        caps.append(caps[-1] * 2)
    return caps + [max_steps]


def run(size: int, n: int, noise_levels, solvers, max_steps: dict, tta_level: float,
        seed: int = 0, tolerance: float = 0.1, log=print) -> dict:
    """Section 3. ``max_steps`` maps solver names to their step limits; the time-to-
    accuracy curves are measured at noise ``tta_level`` (which must be in
    ``noise_levels``)."""
    problems = Problems(size, n, seed)
    batches = {lvl: problems.batch(problems.targets(lvl)) for lvl in noise_levels}
    result = dict(size=size, n_problems=n, noise_levels=list(noise_levels),
                  noise_definition="sigma = level x mean clean value over covered pixels",
                  start="truth x U(0.7, 1.3) per component",
                  success_definition=f"solver converged and every group's relative error "
                  f"<= {tolerance:g}",
                  tta_noise=tta_level,
                  tta_error="median over problems of the worst group's relative error",
                  error_cap=P.ERROR_CAP,
                  free=list(P.FREE_NAMES), solvers={})
    for name in solvers:
        runner = Runner(problems, name, max_steps[name])
        compile_s = runner.warm_up(batches[noise_levels[0]])
        levels, curve = [], []
        for lvl in noise_levels:
            if lvl != tta_level:
                levels.append(dict(noise=lvl, **summarise(runner.solve(batches[lvl]), n,
                                                          tolerance)))
                continue
            for cap in geometric_caps(runner.max_steps):
                out = runner.solve(batches[lvl], cap, repeats=3 if cap <= 8 else 1)
                curve.append(dict(max_steps=cap, s_per_fit=out["wall_s"] / n,
                                  median_error=_quantiles(worst_group(out["errors"]))["median"],
                                  mean_steps=float(np.mean(out["steps"]))))
                if np.all(out["steps"] < cap):  # every solve stopped by itself: a larger cap
                    break  # gives the same result
            levels.append(dict(noise=lvl, **summarise(out, n, tolerance)))
        result["solvers"][name] = dict(max_steps=runner.max_steps, compile_s=compile_s,
                                       levels=levels, time_to_accuracy=curve)
        shown = next(lv for lv in levels if lv["noise"] == tta_level)
        log(f"  {name:5s} compile {compile_s:5.1f} s; at noise {tta_level:.0%}: median "
            f"worst-group error {shown['worst_group']['median']:.2e}, success "
            f"{shown['success_rate']:.0%}, {shown['mean_iterations']:.0f} its, "
            f"{shown['wall_s_per_fit'] * 1e3:.3g} ms/fit")
    return result
