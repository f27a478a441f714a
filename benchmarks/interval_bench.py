"""Interval benchmark: do the reported 95 % intervals contain the truth 95 % of the time?

    python -m benchmarks.interval_bench [--draws 24] [--size 48] [--level 0.95]

The SPEC section 6 scene (fit_bench's) at ``size`` x ``size * 3/4``, with the red sphere's
shininess at ``alpha`` (default 900, near its bound 1000: a narrow highlight of a few
pixels, where the loss is far from quadratic) and everything else as in the demo. Each
draw adds Gaussian noise of sigma 0.01 (seed 100 + draw), fits kd, ks and alpha with the
known sigma from alpha = 500, and computes two intervals for alpha and for kd's red
component: the symmetric (Wald) one, ``estimate +- z stderr``, and the profile-likelihood
one (``fitting.profile``). Printed: how often each contains the truth (with the binomial
standard error of that rate), their median widths, the spread of ``(estimate - truth) /
stderr`` (1 if the standard errors are right), and the time of a profile against a fit.

The baseline is the Wald interval measured in the same run; kd's red component, on which
the image depends almost linearly, is the control where both should be right.
"""

from __future__ import annotations

import argparse
import math
import time

import equinox as eqx
import numpy as np

import diffphong as dp
import fitting

from .fit_bench import make_scene

FREE = ["materials.red.kd", "materials.red.ks", "materials.red.alpha"]
COMPONENTS = ("materials.red.alpha", "materials.red.kd[r]")
SIGMA = 0.01


def _scene(size: int, alpha: float) -> dp.Scene:
    s = make_scene(size)
    s = eqx.tree_at(lambda t: t.camera, s, dp.Camera(s.camera.eye, s.camera.target,
                                                     s.camera.up, s.camera.fov_y, size,
                                                     size * 3 // 4))
    return eqx.tree_at(lambda t: t.materials.alpha, s, s.materials.alpha.at[0].set(alpha))


def run(draws: int = 24, size: int = 48, alpha: float = 900.0, level: float = 0.95,
        log=print) -> dict:
    truth = _scene(size, alpha)
    start = _scene(size, 500.0)
    true = {"materials.red.alpha": alpha,
            "materials.red.kd[r]": float(truth.materials.kd[0, 0])}
    clean = np.asarray(dp.render(truth))
    rows = {c: [] for c in COMPONENTS}
    fit_s, profile_s = [], []
    for k in range(draws):
        y = clean + SIGMA * np.random.default_rng(100 + k).standard_normal(clean.shape)
        t0 = time.perf_counter()
        result = fitting.fit(y, start, FREE, sigma=SIGMA)
        t1 = time.perf_counter()
        profiles = fitting.profile(y, start, FREE, list(COMPONENTS), result=result,
                                   sigma=SIGMA, level=level)
        t2 = time.perf_counter()
        if k:  # the first draw compiles
            fit_s.append(t1 - t0)
            profile_s.append((t2 - t1) / len(COMPONENTS))
        for c, p in profiles.items():
            lo, hi = p.wald
            upper = p.upper if math.isfinite(p.upper) else math.inf
            lower = p.lower if math.isfinite(p.lower) else -math.inf
            rows[c].append(dict(z=(p.estimate - true[c]) / p.stderr,
                                wald=lo <= true[c] <= hi, profile=lower <= true[c] <= upper,
                                wald_width=hi - lo, profile_width=upper - lower,
                                fits=p.fits))
        log(f"draw {k + 1}/{draws}: alpha {profiles[COMPONENTS[0]].estimate:.1f}, "
            f"profile [{profiles[COMPONENTS[0]].lower:.1f}, "
            f"{profiles[COMPONENTS[0]].upper:.1f}]")
    out = dict(draws=draws, size=size, alpha=alpha, level=level,
               fit_s=float(np.median(fit_s)) if fit_s else math.nan,
               profile_s=float(np.median(profile_s)) if profile_s else math.nan,
               components={})
    for c, r in rows.items():
        z = np.array([x["z"] for x in r])
        out["components"][c] = dict(
            truth=true[c],
            wald_coverage=float(np.mean([x["wald"] for x in r])),
            profile_coverage=float(np.mean([x["profile"] for x in r])),
            wald_width=float(np.median([x["wald_width"] for x in r])),
            profile_width=float(np.median([x["profile_width"] for x in r])),
            std_z=float(np.std(z[np.isfinite(z)])),
            median_fits=float(np.median([x["fits"] for x in r])))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=24, help="noise draws")
    ap.add_argument("--size", type=int, default=48, help="image width (height: 3/4 of it)")
    ap.add_argument("--alpha", type=float, default=900.0, help="the true shininess")
    ap.add_argument("--level", type=float, default=0.95, help="confidence level")
    a = ap.parse_args(argv)
    out = run(a.draws, a.size, a.alpha, a.level)
    n = out["draws"]
    se = math.sqrt(a.level * (1 - a.level) / n)
    print(f"{n} draws, {a.size}x{a.size * 3 // 4}, sigma {SIGMA}, true alpha {a.alpha:g}; "
          f"{a.level:.0%} intervals (a correct rate: {a.level:.0%} +- {se:.0%})")
    print(f"{'component':<22}{'Wald cover':>11}{'profile cover':>15}{'Wald width':>12}"
          f"{'profile width':>15}{'std z':>7}{'fits':>6}")
    for c, r in out["components"].items():
        print(f"{c:<22}{r['wald_coverage']:>11.0%}{r['profile_coverage']:>15.0%}"
              f"{r['wald_width']:>12.4g}{r['profile_width']:>15.4g}{r['std_z']:>7.2f}"
              f"{r['median_fits']:>6.0f}")
    print(f"one fit {out['fit_s']:.3f} s, one profile {out['profile_s']:.3f} s "
          f"({out['profile_s'] / out['fit_s']:.1f}x a fit; medians of warm draws)")
    return out


if __name__ == "__main__":
    main()
