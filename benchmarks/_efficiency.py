"""Sections 4 and 5, through :func:`fitting.fit_batch` itself.

4. Statistical efficiency: one problem (the demo scene), ``M`` independent Gaussian noise
   draws, each fitted (LM, known ``sigma``, so the reported covariance is ``(J^T J)^+``
   with weights ``1/sigma``). Per parameter: RMSE over the draws divided by its Cramér-Rao
   bound at the truth, and the coverage of the reported 95 % intervals
   (``|fitted - truth| <= 1.96 stderr``). Coverage is also given for intervals scaled by
   the residual variance (``s^2 = RSS / (n - p)``, the default when ``sigma`` is unknown).
5. Batch throughput: fits per second of ``fit_batch`` on the same problem against batch
   size, at most ``max_steps`` LM steps. Each batch size compiles once, in a first call
   on targets that the start already fits (so it stops at once), unless section 4
   compiled it already; the time is the median of up to ``repeats`` warm calls (fewer
   once ``budget_s`` is spent).
"""

from __future__ import annotations

import time

import numpy as np

import diffphong as dp
import fitting

from . import _problem as P

Z95 = 1.959963984540054


def _flat(result: fitting.FitResult, key: str) -> np.ndarray:
    values = getattr(result, key)
    return np.concatenate([np.ravel(values[n]) for n in result.names])


class Problem:
    """The demo scene at ``size``, its clean render, noise ``sigma`` and a start."""

    def __init__(self, size: int, level: float, spread: float, seed: int, max_steps: int):
        self.level, self.spread, self.max_steps = level, spread, max_steps
        self.compiled: set[int] = set()  # batch sizes fitted already
        self.truth = P.truth_scene(size)
        self.view = P.view_of(self.truth)
        self.theta = np.asarray(self.view.extract(self.truth), np.float64)
        self.clean = np.asarray(dp.render(self.truth))
        self.sigma = level * P.signal_level(self.clean)
        self.rng = np.random.default_rng(seed)
        self.start = P.inject(self.view, self.truth,
                              P.perturb(self.view, self.theta, spread, self.rng))
        self.start_image = np.asarray(dp.render(self.start))

    def targets(self, m: int) -> list[np.ndarray]:
        return [P.noisy(self.clean, self.sigma, self.rng) for _ in range(m)]

    def fit(self, targets) -> list[fitting.FitResult]:
        out = fitting.fit_batch(targets, self.start, list(P.FREE_NAMES), solver="lm",
                                sigma=self.sigma, scale_covariance=False,
                                max_steps=self.max_steps)
        self.compiled.add(len(targets))
        return out


def efficiency(problem: Problem, m: int, log=print) -> dict:
    t0 = time.perf_counter()
    results = problem.fit(problem.targets(m))
    wall = time.perf_counter() - t0
    fitted = np.stack([_flat(r, "value") for r in results])
    stderr = np.stack([_flat(r, "stderr") for r in results])
    # Residual-variance-scaled errors: the known-sigma covariance times s^2 = RSS / (n - p).
    s2 = np.array([r.loss / max(r.n_residuals - fitted.shape[1], 1) for r in results])
    stderr_scaled = stderr * np.sqrt(s2)[:, None]
    converged = np.array([r.success for r in results])
    ok = np.all(np.isfinite(fitted), axis=1)  # every finite fit counts, converged or not
    crb, names = P.cramer_rao(problem.truth, P.FREE_NAMES, problem.sigma)
    err = fitted[ok] - problem.theta
    rmse = np.sqrt(np.mean(err**2, axis=0))
    bias = np.mean(err, axis=0)
    cover = np.mean(np.abs(err) <= Z95 * stderr[ok], axis=0)
    cover_scaled = np.mean(np.abs(err) <= Z95 * stderr_scaled[ok], axis=0)
    params = [
        dict(name=n, truth=float(t), crb=float(c), rmse=float(r), bias=float(b),
             rmse_over_crb=float(r / c), mean_stderr_over_crb=float(np.mean(s[ok]) / c),
             coverage=float(v), coverage_scaled=float(vs))
        for n, t, c, r, b, s, v, vs in zip(names, problem.theta, crb, rmse, bias, stderr.T,
                                           cover, cover_scaled)
    ]
    ratio = np.array([p["rmse_over_crb"] for p in params])
    out = dict(
        size=problem.truth.camera.width, draws=m, fits_used=int(ok.sum()),
        fits_converged=int(converged.sum()),
        sigma=float(problem.sigma),
        noise=f"Gaussian, {problem.level:.0%} of the mean clean value over covered pixels",
        start=f"truth x U({1 - problem.spread:g}, {1 + problem.spread:g}) per component",
        solver="lm", max_steps=problem.max_steps, params=params,
        rmse_over_crb_max=float(ratio.max()), rmse_over_crb_median=float(np.median(ratio)),
        coverage_mean=float(np.mean(cover)), coverage_min=float(np.min(cover)),
        coverage_max=float(np.max(cover)),
        coverage_scaled_mean=float(np.mean(cover_scaled)), wall_s_incl_compile=wall,
    )
    log(f"  {m} draws ({int(converged.sum())} converged): RMSE/CRB median "
        f"{out['rmse_over_crb_median']:.2f}, max {out['rmse_over_crb_max']:.2f}; 95 % "
        f"coverage mean {out['coverage_mean']:.1%} (min {out['coverage_min']:.0%}, max "
        f"{out['coverage_max']:.0%})")
    return out


def throughput(problem: Problem, batches, repeats: int = 3, budget_s: float = 10.0,
               log=print) -> dict:
    rows = []
    for b in batches:
        targets = problem.targets(b)
        first = None
        if b not in problem.compiled:  # compile, on targets the start already fits
            t0 = time.perf_counter()
            problem.fit([problem.start_image] * b)
            first = time.perf_counter() - t0
        walls: list[float] = []
        while len(walls) < max(repeats, 1) and sum(walls) < budget_s:
            t0 = time.perf_counter()
            results = problem.fit(targets)
            walls.append(time.perf_counter() - t0)
        wall = float(np.median(walls))
        rows.append(dict(batch=b, wall_s=wall, fits_per_s=b / wall,
                         mean_iterations=float(np.mean([r.iterations for r in results])),
                         max_iterations=int(max(r.iterations for r in results)),
                         **({} if first is None else {"compile_s": first})))
        note = "" if first is None else f" (compiling call {first:.1f} s)"
        log(f"  batch {b:3d}: {b / wall:7.2f} fits/s{note}")
    out = dict(size=problem.truth.camera.width, solver="lm", max_steps=problem.max_steps,
               free=list(P.FREE_NAMES), rows=rows)
    if len(rows) >= 2:
        out["speedup_largest_vs_smallest"] = rows[-1]["fits_per_s"] / rows[0]["fits_per_s"]
    return out
