"""Fitting benchmark: the 13 demo parameters of the SPEC section 6 scene, every solver.

    python -m benchmarks.fit_bench [--size 128] [--batch 64] [--repeats 3]

Free set: ``materials.red.ka, kd, ks, alpha`` and ``lights.0.position`` (3 + 3 + 3 + 1 + 3
= 13 scalars), fitted to a noise-free render of the true scene from a start 15-30 % off, in
float32. Reported, per solver: wall time of the first ``fitting.fit`` call (compilation
included) and the best of ``repeats`` warm calls (the whole call: input checks, solve,
Jacobian, covariance and result), iterations, and the largest relative error of the 13
values with respect to the truth.

- *LM vs Adam at equal error* (time to accuracy): Adam's error after its default run is
  the target ``E``. Each solver's time to ``E`` is the best warm time of the whole
  ``fitting.fit`` call with the fewest ``max_steps`` after which its error is <= ``E``
  (LM: 1, 2, 3, ... steps; Adam: 25, 50, 75, 90 and 100 % of its default run's steps). A
  step limit is a traced value, so the sweep reuses one compiled program per solver. The
  two chosen fits are then timed in interleaved rounds (best of ``2 * max(repeats, 5)``
  each); the ratio is Adam's time over LM's. For information, the same ratio of the
  compiled solves alone (``result.time_s``: without input checks, transfers and the
  host-side covariance) is printed too.
- *Batch*: ``fit_batch`` of ``batch`` targets at 64 x 64 (each rendered from its own
  random truth, within 15 % of the nominal scene), from the nominal scene; fits/s = batch /
  wall time of the best of ``repeats`` warm calls (the whole call, per-item checks and
  covariances included).
- *Jacobian / forward*: jitted ``fitting._fit.Residual.value_and_jacobian`` (residuals and
  the 13-column forward-mode Jacobian) against the jitted residual alone, at the benchmark
  size; best of 30 interleaved calls each (the machine may be shared).

``run(size, batch)`` returns everything as a dict. Targets: LM warm <= 0.5 s at 128^2;
LM >= 10x faster than Adam to equal error; >= 50 batch fits/s; Jacobian/forward <= 6 at
128^2 (the size-bound two are n/a at another ``--size``: :func:`verdicts`).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
import fitting
from diffphong._compile import jit
from fitting._bounds import to_unconstrained
from fitting._fit import _setup

FREE = ["materials.red.ka", "materials.red.kd", "materials.red.ks", "materials.red.alpha",
        "lights.0.position"]
SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")
BATCH_SIZE_PX = 64
TARGETS = dict(lm_warm_s=0.5, lm_vs_adam=10.0, batch_fits_per_s=50.0, jac_over_fwd=6.0)
# Multiplicative start offsets for the 13 values (ka rgb, kd rgb, ks rgb, alpha, xyz).
START_FACTORS = np.array([1.3, 1.25, 0.75, 0.8, 1.3, 1.25, 1.2, 0.8, 1.3, 0.75, 1.15, 0.85,
                          1.2])


def make_scene(size: int) -> dp.Scene:
    """The SPEC section 6 scene (sphere, floor, point + directional light), square, float32."""
    cam = dp.Camera([0, 1.5, 5], [0, 0.5, 0], [0, 1, 0], 45, size, size)
    mats = dp.Materials(
        ka=[[0.1] * 3, [0.1] * 3],
        kd=[[0.7, 0.2, 0.2], [0.3, 0.6, 0.3]],
        ks=[[0.5] * 3, [0.1] * 3],
        alpha=[32, 8],
        ke=0.0,
        names=("red", "floor"),
    )
    lights = dp.Lights(
        ("point", "directional"),
        position=[[3, 4, 3], [0, 0, 0]],
        direction=[[0, 0, 0], [-1, -1, -0.5]],
        ambient=[[0.1] * 3, [0] * 3],
        diffuse=[[20] * 3, [0.3, 0.3, 0.4]],
        specular=[[20] * 3, [0.2] * 3],
    )
    return dp.Scene(cam, mats, dp.Spheres([[0, 0.5, 0]], [1.0], [0]),
                    dp.Planes([[0, 1, 0, 0.5]], [1]), lights,
                    dp.RenderOptions(global_ambient=[0.05] * 3)).astype(jnp.float32)


def _view(scene):
    return fitting.ParamView(fitting.resolve(scene, FREE))


def _max_rel_err(result, truth_theta) -> float:
    got = np.concatenate([np.ravel(result.value[n]) for n in FREE])
    return float(np.max(np.abs(got - truth_theta) / np.abs(truth_theta)))


def _timed(fn, repeats: int):
    """(first-call seconds, best warm seconds of ``repeats``, last result).

    The best (minimum) rather than the median: the machine may be shared, and load from
    other processes only ever adds time."""
    t0 = time.perf_counter()
    out = fn()
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        warm.append(time.perf_counter() - t0)
    return cold, min(warm), out


def _interleaved_min(fns, repeats: int) -> list[float]:
    """Best-of-``repeats`` seconds of each jitted ``fn``, calls interleaved so that load
    from other processes hits all of them alike (the minimum is the least-disturbed run)."""
    for fn in fns:
        jax.block_until_ready(fn())
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def solver_table(size: int, repeats: int) -> tuple[list[dict], dict]:
    truth = make_scene(size)
    view = _view(truth)
    theta = np.asarray(view.extract(truth), np.float64)
    start = view.inject(truth, jnp.asarray(theta * START_FACTORS, jnp.float32))
    target = np.asarray(dp.render(truth))
    rows = []
    for solver in SOLVERS:
        cold, warm, res = _timed(lambda: fitting.fit(target, start, FREE, solver=solver),
                                 repeats)
        rows.append(dict(solver=solver, cold_s=cold, warm_s=warm, solve_s=res.time_s,
                         iterations=res.iterations, status=res.status,
                         max_rel_err=_max_rel_err(res, theta), loss=res.loss))
    return rows, dict(truth=truth, start=start, target=target, theta=theta)


def _first_to_error(ctx: dict, solver: str, caps, goal: float):
    """The fewest steps from ``caps`` after which ``solver`` is within ``goal`` of the
    truth: that cap, the steps taken and the error (``None`` if no cap reaches it). Not
    timed here: :func:`lm_vs_adam` times the chosen fits side by side."""
    for cap in caps:
        res = fitting.fit(ctx["target"], ctx["start"], FREE, solver=solver,
                          max_steps=int(cap))
        err = _max_rel_err(res, ctx["theta"])
        if err <= goal:
            return dict(max_steps=int(cap), iterations=res.iterations, max_rel_err=err)
    return None


def lm_vs_adam(rows: list[dict], ctx: dict, repeats: int) -> dict:
    adam = next(r for r in rows if r["solver"] == "adam")
    lm = next(r for r in rows if r["solver"] == "lm")
    goal = adam["max_rel_err"]
    repeats = max(repeats, 5)
    n = adam["iterations"]
    a = _first_to_error(ctx, "adam", sorted({max(1, round(f * n)) for f in
                                             (0.25, 0.5, 0.75, 0.9, 1.0)}), goal)
    a = a or dict(max_steps=n, iterations=n, max_rel_err=goal)
    b = _first_to_error(ctx, "lm", range(1, lm["iterations"] + 1), goal)
    b = b or dict(max_steps=lm["iterations"], iterations=lm["iterations"],
                  max_rel_err=lm["max_rel_err"])
    # The two chosen fits, timed in interleaved rounds so that both see the same machine.
    calls = [lambda s=s, c=c["max_steps"]: fitting.fit(ctx["target"], ctx["start"], FREE,
                                                       solver=s, max_steps=int(c))
             for s, c in (("adam", a), ("lm", b))]
    best, solve = [float("inf")] * 2, [float("inf")] * 2
    for _ in range(2 * repeats):
        for k, call in enumerate(calls):
            t0 = time.perf_counter()
            res = call()
            best[k] = min(best[k], time.perf_counter() - t0)
            solve[k] = min(solve[k], res.time_s)
    return dict(adam_err=goal, adam_warm_s=best[0], adam_iterations=a["iterations"],
                lm_err=b["max_rel_err"], lm_iterations=b["iterations"], lm_warm_s=best[1],
                ratio=best[0] / best[1], adam_solve_s=solve[0], lm_solve_s=solve[1],
                solve_ratio=solve[0] / solve[1])


def batch_fits(batch: int, repeats: int, seed: int = 0) -> dict:
    base = make_scene(BATCH_SIZE_PX)
    view = _view(base)
    theta = np.asarray(view.extract(base), np.float64)
    rng = np.random.default_rng(seed)
    truths = theta * rng.uniform(0.85, 1.15, (batch, theta.size))
    targets = np.stack([np.asarray(dp.render(view.inject(base, jnp.asarray(t, jnp.float32))))
                        for t in truths])
    start = base  # the nominal scene: every truth is within 15 % of it
    cold, warm, res = _timed(lambda: fitting.fit_batch(targets, start, FREE), repeats)
    errs = [float(np.max(np.abs(np.concatenate([np.ravel(r.value[n]) for n in FREE]) - t)
                         / np.abs(t))) for r, t in zip(res, truths)]
    return dict(batch=batch, size=BATCH_SIZE_PX, cold_s=cold, warm_s=warm,
                fits_per_s=batch / warm, solve_fits_per_s=1.0 / res[0].time_s,
                converged=sum(r.success for r in res), median_err=float(np.median(errs)),
                max_err=float(np.max(errs)))


def jacobian_ratio(size: int, repeats: int) -> dict:
    scene = make_scene(size)
    target = np.asarray(dp.render(scene))
    st = _setup([target], [scene], FREE, mask=None, weights=None, noise="gaussian",
                sigma=None, saturation_aware=False, clip=1.0, space="linear",
                nan_policy="error", poisson_floor=1e-3)
    u = jnp.asarray(to_unconstrained(st.view, st.theta0 * START_FACTORS), jnp.float32)
    residual, args = st.residual, st.args
    fwd = jit(lambda u_, a: residual(u_, a))
    jac = jit(lambda u_, a: residual.value_and_jacobian(u_, a))
    t_fwd, t_jac = _interleaved_min([lambda: fwd(u, args), lambda: jac(u, args)],
                                    max(10 * repeats, 20))
    return dict(size=size, params=int(u.shape[0]), fwd_ms=1e3 * t_fwd, jac_ms=1e3 * t_jac,
                ratio=t_jac / t_fwd)


def run(size: int = 128, batch: int = 64, repeats: int = 3) -> dict:
    rows, ctx = solver_table(size, repeats)
    return dict(device=str(jax.devices()[0]), size=size, solvers=rows,
                lm_vs_adam=lm_vs_adam(rows, ctx, repeats),
                batch=batch_fits(batch, repeats), jacobian=jacobian_ratio(size, repeats))


#: The image side at which the LM warm-time and Jacobian / forward targets are set (the
#: suite's "(13 parameters, 128^2)"); at another ``--size`` they are not judged.
TARGET_SIZE = 128


def verdicts(out: dict) -> dict:
    """Each target of :data:`TARGETS`: ``True`` (met), ``False`` or ``None`` (n/a: measured
    at another size than the target's; a 16^2 warm fit had been printed as meeting the
    128^2 target, a review)."""
    lm = next(r for r in out["solvers"] if r["solver"] == "lm")
    at = out["size"] == TARGET_SIZE
    return dict(
        lm_warm_s=(lm["warm_s"] <= TARGETS["lm_warm_s"]) if at else None,
        lm_vs_adam=out["lm_vs_adam"]["ratio"] >= TARGETS["lm_vs_adam"],
        batch_fits_per_s=out["batch"]["fits_per_s"] >= TARGETS["batch_fits_per_s"],
        jac_over_fwd=(out["jacobian"]["ratio"] <= TARGETS["jac_over_fwd"]) if at else None)


def _verdict(ok: bool | None) -> str:
    if ok is None:
        return f"n/a (the target is at {TARGET_SIZE}x{TARGET_SIZE})"
    return "meets target" if ok else "MISSES target"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128, help="image side for the solver table")
    ap.add_argument("--batch", type=int, default=64, help="number of 64x64 batch targets")
    ap.add_argument("--repeats", type=int, default=3, help="warm repetitions (best of)")
    a = ap.parse_args(argv)
    out = run(a.size, a.batch, a.repeats)
    ok = verdicts(out)
    print(f"device: {out['device']}   float32   {a.size}x{a.size}   13 free parameters")
    print(f"{'solver':<8}{'cold s':>9}{'warm s':>9}{'solve s':>9}{'iters':>7}"
          f"{'max rel err':>13}  status")
    for r in out["solvers"]:
        print(f"{r['solver']:<8}{r['cold_s']:>9.2f}{r['warm_s']:>9.3f}{r['solve_s']:>9.3f}"
              f"{r['iterations']:>7d}{r['max_rel_err']:>13.2e}  {r['status']}")
    lm = next(r for r in out["solvers"] if r["solver"] == "lm")
    print(f"LM warm {lm['warm_s']:.3f} s (target <= {TARGETS['lm_warm_s']} s): "
          f"{_verdict(ok['lm_warm_s'])}")
    c = out["lm_vs_adam"]
    print(f"LM vs Adam at equal error: Adam {c['adam_warm_s']:.3f} s ({c['adam_iterations']} "
          f"steps) to error {c['adam_err']:.2e}; LM {c['lm_warm_s']:.3f} s "
          f"({c['lm_iterations']} steps) to {c['lm_err']:.2e}; "
          f"ratio {c['ratio']:.1f}x (target >= {TARGETS['lm_vs_adam']:g}x): "
          f"{_verdict(ok['lm_vs_adam'])}; the compiled solves alone "
          f"(result.time_s): {c['adam_solve_s']:.3f} s vs {c['lm_solve_s']:.3f} s = "
          f"{c['solve_ratio']:.1f}x")
    b = out["batch"]
    print(f"batch: {b['batch']} fits at {b['size']}x{b['size']}: cold {b['cold_s']:.2f} s, "
          f"warm {b['warm_s']:.3f} s = {b['fits_per_s']:.1f} fits/s (solve alone "
          f"{b['solve_fits_per_s']:.1f} fits/s); {b['converged']}/{b['batch']} successful, "
          f"median err {b['median_err']:.1e}, max {b['max_err']:.1e} "
          f"(target >= {TARGETS['batch_fits_per_s']:g} fits/s): "
          f"{_verdict(ok['batch_fits_per_s'])}")
    j = out["jacobian"]
    print(f"Jacobian/forward at {j['size']}x{j['size']}, {j['params']} params: forward "
          f"{j['fwd_ms']:.2f} ms, value+Jacobian {j['jac_ms']:.2f} ms, ratio {j['ratio']:.2f} "
          f"(target <= {TARGETS['jac_over_fwd']:g}): "
          f"{_verdict(ok['jac_over_fwd'])}")
    return out


if __name__ == "__main__":
    main()
