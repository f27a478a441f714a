"""Angle benchmark: are the standard errors of a fitted direction's angle right?

    python -m benchmarks.angle_bench [--draws 240] [--size 48] [--level 0.95]

The SPEC section 6 scene (fit_bench's) at ``size`` x ``size * 3/4``. Each draw adds
Gaussian noise of sigma 0.01 (seed 200 + draw) to its render and fits, with the known
sigma, the directional light's direction, the floor's plane equation (both free as a
whole: their lengths are gauges) and the red sphere's kd, from a direction 13 degrees off
and a tilted, shifted floor. Compared with the truth, per draw:

- the angle between the fitted and the true direction (and floor normal), whose root mean
  square over the draws is what ``angle_stderr_deg`` (``normal_angle_stderr_deg``)
  predicts;
- the squared Mahalanobis distance of that error in the tangent plane, from the unit
  vector's covariance, which is chi^2 with 2 degrees of freedom if the covariance is
  right: the share of draws within the ``level`` quantile is the coverage of the
  ``level`` confidence region;
- the floor's offset error over ``offset_stderr`` (std 1 if it is right).

The baseline, measured in the same run, is the empirical spread itself: printed are the
ratios of the predicted to the empirical rms angle.
"""

from __future__ import annotations

import argparse
import math

import equinox as eqx
import numpy as np
from scipy import stats

import diffphong as dp
import fitting

from .interval_bench import _scene

FREE = ["lights.1.direction", "planes.0.equation", "materials.red.kd"]
SIGMA = 0.01


def _unit_covariance(value: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(unit vector, its 3 x 3 covariance)`` of the first three components of a
    scale-free value with covariance ``cov`` (first order)."""
    n = np.linalg.norm(value[:3])
    u = value[:3] / n
    jac = (np.eye(3) - np.outer(u, u)) / n
    return u, jac @ cov[:3, :3] @ jac.T


def _tangent_error(u_fit, cov_u, u_true) -> tuple[float, float]:
    """``(angle in degrees, squared Mahalanobis distance in the tangent plane)``."""
    e1 = np.cross(u_fit, [0.3, 0.5, 0.7])
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(u_fit, e1)])
    delta = basis @ (u_true - u_fit)
    m2 = float(delta @ np.linalg.solve(basis @ cov_u @ basis.T, delta))
    angle = math.degrees(math.acos(min(1.0, float(u_fit @ u_true))))
    return angle, m2


def run(draws: int = 240, size: int = 48, level: float = 0.95, log=print) -> dict:
    truth = _scene(size, 32.0)
    d, e = truth.lights.direction, truth.planes.equation
    start = eqx.tree_at(lambda s: (s.lights.direction, s.planes.equation), truth,
                        (d.at[1].set(np.array([-0.8, -1.2, -0.3], d.dtype)),
                         e.at[0].set(np.array([0.05, 1.1, -0.05, 0.6], e.dtype))))
    true_dir = np.asarray(truth.lights.direction[1], np.float64)
    true_eq = np.asarray(truth.planes.equation[0], np.float64)
    u_dir = true_dir / np.linalg.norm(true_dir)
    u_n = true_eq[:3] / np.linalg.norm(true_eq[:3])
    h_true = true_eq[3] / np.linalg.norm(true_eq[:3])
    clean = np.asarray(dp.render(truth))
    q = float(stats.chi2.ppf(level, 2))
    rows = []
    for k in range(draws):
        y = clean + SIGMA * np.random.default_rng(200 + k).standard_normal(clean.shape)
        r = fitting.fit(y, start, FREE, sigma=SIGMA)
        comp = r.component_names
        at = {n: [comp.index(c) for c in comp if c.startswith(n)] for n in FREE[:2]}
        d, e = r.value[FREE[0]], r.value[FREE[1]]
        cov_d = r.covariance[np.ix_(at[FREE[0]], at[FREE[0]])]
        cov_e = r.covariance[np.ix_(at[FREE[1]], at[FREE[1]])]
        ang_d, m2_d = _tangent_error(*_unit_covariance(d, cov_d), u_dir)
        ang_n, m2_n = _tangent_error(*_unit_covariance(e, cov_e), u_n)
        info_d, info_e = r.scale_free[FREE[0]], r.scale_free[FREE[1]]
        rows.append(dict(success=r.success, angle_d=ang_d, m2_d=m2_d,
                         pred_d=info_d["angle_stderr_deg"], angle_n=ang_n, m2_n=m2_n,
                         pred_n=info_e["normal_angle_stderr_deg"],
                         z_h=(info_e["offset"] - h_true) / info_e["offset_stderr"]))
        log(f"draw {k + 1}/{draws}: direction {ang_d:.3f} deg off "
            f"(+- {info_d['angle_stderr_deg']:.3f}), floor normal {ang_n:.3f} deg off "
            f"(+- {info_e['normal_angle_stderr_deg']:.3f})")

    def col(key):
        return np.array([x[key] for x in rows])

    out = dict(draws=draws, size=size, level=level,
               successes=int(sum(x["success"] for x in rows)), values={})
    for name, a, m2, pred in (("direction", "angle_d", "m2_d", "pred_d"),
                              ("floor normal", "angle_n", "m2_n", "pred_n")):
        rms = float(np.sqrt(np.mean(col(a) ** 2)))
        out["values"][name] = dict(rms_angle_deg=rms, predicted_deg=float(np.median(col(pred))),
                                   ratio=float(np.median(col(pred))) / rms,
                                   coverage=float(np.mean(col(m2) <= q)))
    out["offset_std_z"] = float(np.std(col("z_h")))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=240, help="noise draws")
    ap.add_argument("--size", type=int, default=48, help="image width (height: 3/4 of it)")
    ap.add_argument("--level", type=float, default=0.95, help="confidence level")
    a = ap.parse_args(argv)
    out = run(a.draws, a.size, a.level)
    n = out["draws"]
    se = math.sqrt(a.level * (1 - a.level) / n)
    print(f"{n} draws ({out['successes']} successful fits), {a.size}x{a.size * 3 // 4}, "
          f"sigma {SIGMA}; {a.level:.0%} regions (a correct rate: {a.level:.0%} +- {se:.0%}); "
          f"the rms of the true angle errors has a relative standard error of "
          f"~{1 / math.sqrt(4 * n):.0%}")
    print(f"{'value':<14}{'rms angle (deg)':>17}{'predicted':>11}{'predicted / rms':>17}"
          f"{'coverage':>10}")
    for name, r in out["values"].items():
        print(f"{name:<14}{r['rms_angle_deg']:>17.4f}{r['predicted_deg']:>11.4f}"
              f"{r['ratio']:>17.2f}{r['coverage']:>10.0%}")
    print(f"floor offset: std of (fit - truth) / stderr = {out['offset_std_z']:.2f}")
    return out


if __name__ == "__main__":
    main()
