"""Uncertainty and identifiability from the weighted Jacobian at the solution.

``J`` is the Jacobian of the weighted residual vector with respect to the free parameters
in natural units (so the delta method is exact to first order: no transform Jacobian has
to be propagated afterwards). With ``s^2 = RSS / (n - p)`` the residual variance,

    Cov = s^2 (J^T J)^+ ,      stderr = sqrt(diag Cov)

(or ``(J^T J)^+`` unscaled when the weights are known inverse standard deviations).
Identifiability is judged on the column-scaled Jacobian ``J D^-1`` (``D`` = column norms),
whose singular values are unit-free: a singular value below ``rcond`` times the largest
is a direction the data do not constrain, reported in parameter names.

A scale-free value (a light's direction, a plane equation: the images depend on it only
up to a positive factor) has an exact null direction, its own change in length: a gauge,
not a failure to measure it. With ``gauges`` the analysis is done in the complement of
those directions, and the covariance is given in the gauge that holds each such value's
length (changes perpendicular to it: ``Pi Cov Pi`` with ``Pi = I - g g^T``), from which
:func:`scale_free_summary` gives the angle and the plane offset.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Uncertainty:
    covariance: np.ndarray
    stderr: np.ndarray
    correlation: np.ndarray
    singular_values: np.ndarray
    residual_variance: float  # rss / dof (chi^2 / dof with absolute weights)
    dof: int
    null_directions: list[np.ndarray]
    warnings: list[str]
    #: the scale-free values' length directions taken out (natural units, unit length)
    gauges: list[np.ndarray] = dataclasses.field(default_factory=list)

    @property
    def identifiable(self) -> bool:
        return not self.null_directions


def _describe_direction(v: np.ndarray, col: np.ndarray, names: list[str],
                        bases: list[str], hold: np.ndarray) -> tuple[str, str, list[int]]:
    """``(what, along, big)``: which parameters a null direction ``v`` of the
    column-scaled problem involves (``big``: its components above a tenth of the largest,
    a unit-free measure), as the start of a warning, and the direction in natural units
    (column norms ``col``; ``hold``: the projection that holds gauged lengths, so that a
    direction's part is shown perpendicular to it)."""
    order = np.argsort(-np.abs(v))
    big = [i for i in order if abs(v[i]) > 0.1 * abs(v[order[0]])]
    involved = sorted({bases[i] for i in big}, key=lambda b: bases.index(b))
    natural = hold @ (v / col)
    natural = natural / np.abs(natural[big]).max()
    # (a share that the projection removes, along a gauged length, is not shown)
    terms = ", ".join(f"{natural[i]:+.3g} {names[i]}" for i in big if abs(natural[i]) >= 1e-3)
    if len(involved) >= 2:
        return (f"{' and '.join(involved)} are identifiable only in combination; the images "
                f"stay the same along", terms, big)
    return f"{involved[0]} is identifiable only up to a change along", terms, big


def _single(names: list[str], dead: bool, effect: float) -> str:
    """The warning for components unidentifiable each by itself (one parameter's)."""
    one = len(names) == 1
    who = f"{', '.join(names)} {'is' if one else 'are'}"
    if dead:
        return (f"{who} not identifiable from these data: the images do not change with "
                f"{'it' if one else 'them'} at any pixel (also the case for a value that acts "
                f"only through a hard edge, such as a spot's cutoff with smooth = 0)")
    return (f"{who} not identifiable from these data: across {'its' if one else 'their'} "
            f"range {'it' if one else 'each'} changes the images by at most {effect:.2g} of "
            f"what the most influential value does (below rcond)")


def analyse(jac: np.ndarray, residuals: np.ndarray, names: list[str], bases: list[str],
            n_used: int, rcond: float = 1e-5, scale_by_residuals: bool = True,
            spans: np.ndarray | None = None, gauges=()) -> Uncertainty:
    """Covariance, standard errors, correlations and unconstrained directions.

    ``jac``: ``(n, p)`` weighted Jacobian in natural units; ``residuals``: ``(n,)``;
    ``names``: component names (``materials.red.kd[r]``); ``bases``: the parameter name of
    each component (``materials.red.kd``); ``n_used``: residuals with non-zero weight.
    """
    J = np.asarray(jac, dtype=np.float64)
    r = np.asarray(residuals, dtype=np.float64)
    return analyse_gram(J.T @ J, float(r @ r), names, bases, n_used, rcond=rcond,
                        scale_by_residuals=scale_by_residuals, spans=spans, gauges=gauges)


def analyse_gram(gram: np.ndarray, rss: float, names: list[str], bases: list[str],
                 n_used: int, rcond: float = 1e-5, scale_by_residuals: bool = True,
                 spans: np.ndarray | None = None, check_chi2: bool = True,
                 gauges=()) -> Uncertainty:
    """:func:`analyse` from the Gram matrix ``J^T J`` ``(p, p)`` (float64) and the residual
    sum of squares: everything needed, without the tall Jacobian.

    ``spans``: how far each component can plausibly move (a bounded range's width, else
    its magnitude + 1); a component whose column norm times its span is below ``rcond``
    of the largest such product changes the images too little to be measured and is
    reported like one they do not depend on (column scaling alone hides it: a tiny column
    that is not collinear with the others keeps a scaled singular value near 1).
    ``check_chi2``: warn when chi^2 / dof of absolute weights is far from 1 (not for a
    solve that stopped short of a minimum). ``gauges``: natural-unit vectors ``(p,)``, each
    a scale-free value's own value on its components and 0 elsewhere (module docstring);
    one whose components the images do not depend on is left to the rule for those."""
    G = np.asarray(gram, dtype=np.float64)
    p = G.shape[0]
    dof = max(n_used - p, 1)
    variance = float(rss) / dof  # chi^2 / dof when the residuals are in noise sigmas
    s2 = variance if scale_by_residuals else 1.0

    # Everything below needs only the p x p Gram matrix (in float64): its eigen-
    # decomposition gives the singular values and right singular vectors of J D^-1
    # (squared singular values are resolved to ~1e-16 relative, far below rcond**2), at a
    # fraction of the cost of an SVD of the tall n x p Jacobian.
    col = np.sqrt(np.maximum(np.diag(G), 0.0))
    dead = col <= 1e-150
    col_safe = np.where(dead, 1.0, col)
    Gs = G / np.outer(col_safe, col_safe)
    gauges = [np.asarray(g, np.float64) / np.linalg.norm(g) for g in gauges
              if np.linalg.norm(g) > 0 and not np.any(dead[np.asarray(g) != 0])]
    # the complement of the gauges' directions in scaled coordinates (D g), orthonormal
    basis = np.eye(p)
    if gauges:
        q, _ = np.linalg.qr(np.stack([g * col for g in gauges], axis=1), mode="complete")
        basis = q[:, len(gauges):]
    ev, vecs = np.linalg.eigh(basis.T @ Gs @ basis)
    order = np.argsort(ev)[::-1]
    sv = np.sqrt(np.maximum(ev[order], 0.0))
    vt = (basis @ vecs[:, order]).T  # right singular vectors, in scaled coordinates
    smax = sv[0] if sv.size and sv[0] > 0 else 1.0
    null = [vt[k] for k in range(len(sv)) if sv[k] <= rcond * smax]
    effect = col * (np.ones(p) if spans is None else np.asarray(spans, np.float64))
    weak = ~dead & (effect < rcond * effect.max(initial=0.0))
    alone = {}  # components unidentifiable by themselves: whether their column is zero
    for k in np.flatnonzero(dead | weak):
        e = np.zeros(p)
        e[k] = 1.0
        if not any(abs(v[k]) > 0.99 for v in null):
            null.append(e)
        alone[int(k)] = bool(dead[k])

    # Pseudo-inverse of J^T J in scaled coordinates, then unscaled: D^-1 (Js^T Js)^+ D^-1.
    inv_s2 = np.where(sv > rcond * smax, 1.0 / np.where(sv > 0, sv, 1.0) ** 2, 0.0)
    cov_s = (vt.T * inv_s2) @ vt
    # in natural units, each gauged value's length held (a change perpendicular to it)
    hold = np.eye(p) - sum((np.outer(g, g) for g in gauges), np.zeros((p, p)))
    cov_s = hold @ (cov_s / np.outer(col_safe, col_safe)) @ hold
    cov = s2 * cov_s
    var = np.diag(cov).copy()
    unconstrained = np.zeros(p, bool)
    for v in null:
        unconstrained |= np.abs(v) > 1e-3
    var[unconstrained] = np.inf
    stderr = np.sqrt(np.maximum(var, 0.0))
    # (a covariance of unconstrained values is not one: NaN there, as their correlations)
    cov[unconstrained, :] = np.nan
    cov[:, unconstrained] = np.nan
    # Correlations do not depend on s^2 (which is 0 for a perfect fit): use the unscaled
    # covariance.
    d = np.sqrt(np.where(np.diag(cov_s) > 0, np.diag(cov_s), 1.0))
    corr = cov_s / np.outer(d, d)
    corr[unconstrained, :] = np.nan
    corr[:, unconstrained] = np.nan

    warnings = []
    # With absolute weights chi^2 / dof is ~1 +- sqrt(2 / dof) when the noise model holds.
    if check_chi2 and not scale_by_residuals and abs(variance - 1.0) > 5.0 * np.sqrt(2.0 / dof):
        warnings.append(
            f"chi^2 / dof = {variance:.3g} with the given noise sigmas, far from 1: the noise "
            f"level or the model is wrong, and the standard errors are "
            f"{'too small' if variance > 1 else 'too large'} by "
            f"~{max(np.sqrt(variance), 1 / np.sqrt(max(variance, 1e-300))):.3g}x "
            f"(leave sigma out to scale them by the residuals)")
    # one warning per set of parameters involved, listing every direction (per-channel
    # degeneracies give one per colour channel); components alone get their own
    grouped: dict[str, list[str]] = {}
    named = set(alone)
    for v in null:
        k = int(np.argmax(np.abs(v)))
        if k in alone and abs(v[k]) > 0.99:
            continue
        what, along, big = _describe_direction(v, col_safe, names, bases, hold)
        grouped.setdefault(what, []).append(along)
        named.update(big)
    warnings += [f"{what} {' and along '.join(alongs)}" for what, alongs in grouped.items()]
    singles: dict[tuple[str, bool], list[int]] = {}
    for k, is_dead in sorted(alone.items()):
        singles.setdefault((bases[k], is_dead), []).append(k)
    top = max(effect.max(initial=0.0), 1e-300)
    warnings += [_single([names[k] for k in ks], is_dead, max(effect[ks]) / top)
                 for (_, is_dead), ks in singles.items()]
    stray = [names[i] for i in np.flatnonzero(unconstrained) if i not in named]
    if stray:
        warnings.append(f"{', '.join(stray)}: also in a direction the data do not constrain "
                        f"(with a small share), so the standard error is infinite")
    # (the gauges' singular values are exact zeros: last)
    sv = np.concatenate([sv, np.zeros(len(gauges))])
    return Uncertainty(cov, stderr, corr, sv, variance, dof, null, warnings, gauges)


def scale_free_summary(value: np.ndarray, cov: np.ndarray) -> dict:
    """What a scale-free value's covariance (``cov``, in the gauge holding its length)
    says, to first order (the delta method; gauge-invariant functions only):

    - a direction ``d`` (3 values): ``unit = d / |d|``, its components' standard errors,
      and ``angle_stderr_deg``, the root mean square angle between the estimate and the
      truth, ``sqrt(trace Cov(unit))`` in degrees;
    - a plane equation ``[a, b, c, d]``: the unit ``normal``, its standard errors and
      ``normal_angle_stderr_deg`` likewise, and ``offset = d / |(a, b, c)|`` (the plane is
      ``normal . x + offset = 0``) with ``offset_stderr``.

    Non-finite where the data do not constrain the value beyond its length."""
    v = np.asarray(value, np.float64)
    C = np.asarray(cov, np.float64)
    n = v[:3]
    m = float(np.linalg.norm(n))
    u = n / m
    jac = np.zeros((v.size, v.size))
    jac[:3, :3] = (np.eye(3) - np.outer(u, u)) / m  # d unit / d n
    if v.size == 4:
        h = v[3] / m
        jac[3, :3] = -h * u / m
        jac[3, 3] = 1.0 / m
    if np.all(np.isfinite(C)):
        cu = jac @ C @ jac.T
        var = np.maximum(np.diag(cu), 0.0)
        angle = float(np.degrees(np.sqrt(max(np.trace(cu[:3, :3]), 0.0))))
    else:
        var, angle = np.full(v.size, np.inf), np.inf
    if v.size == 3:
        return {"unit": u, "unit_stderr": np.sqrt(var), "angle_stderr_deg": angle}
    return {"normal": u, "normal_stderr": np.sqrt(var[:3]),
            "normal_angle_stderr_deg": angle, "offset": float(h),
            "offset_stderr": float(np.sqrt(var[3]))}
