"""Uncertainty and identifiability from the weighted Jacobian at the solution.

``J`` is the Jacobian of the weighted residual vector with respect to the free parameters
in natural units (so the delta method is exact to first order: no transform Jacobian has
to be propagated afterwards). With ``s^2 = RSS / (n - p)`` the residual variance,

    Cov = s^2 (J^T J)^+ ,      stderr = sqrt(diag Cov)

(or ``(J^T J)^+`` unscaled when the weights are known inverse standard deviations).
Identifiability is judged on the column-scaled Jacobian ``J D^-1`` (``D`` = column norms),
whose singular values are unit-free: a singular value below ``rcond`` times the largest
is a direction the data do not constrain, reported in parameter names.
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

    @property
    def identifiable(self) -> bool:
        return not self.null_directions


def _describe_direction(v: np.ndarray, names: list[str], bases: list[str]) -> str:
    order = np.argsort(-np.abs(v))
    big = [i for i in order if abs(v[i]) > 0.1 * abs(v[order[0]])]
    involved = sorted({bases[i] for i in big}, key=lambda b: bases.index(b))
    terms = ", ".join(f"{v[i]:+.2f} {names[i]}" for i in big)
    if len(involved) == 1 and len(big) == 1:
        return (f"{names[big[0]]} is not identifiable from these data "
                f"(the images do not depend on it)")
    if len(involved) >= 2:
        who = " and ".join(involved)
        return (f"{who} are identifiable only in combination; the images stay the same "
                f"along the direction {terms}")
    return f"only a combination of {terms} is identifiable"


def analyse(jac: np.ndarray, residuals: np.ndarray, names: list[str], bases: list[str],
            n_used: int, rcond: float = 1e-5, scale_by_residuals: bool = True) -> Uncertainty:
    """Covariance, standard errors, correlations and unconstrained directions.

    ``jac``: ``(n, p)`` weighted Jacobian in natural units; ``residuals``: ``(n,)``;
    ``names``: component names (``materials.red.kd[r]``); ``bases``: the parameter name of
    each component (``materials.red.kd``); ``n_used``: residuals with non-zero weight.
    """
    J = np.asarray(jac, dtype=np.float64)
    r = np.asarray(residuals, dtype=np.float64)
    return analyse_gram(J.T @ J, float(r @ r), names, bases, n_used, rcond=rcond,
                        scale_by_residuals=scale_by_residuals)


def analyse_gram(gram: np.ndarray, rss: float, names: list[str], bases: list[str],
                 n_used: int, rcond: float = 1e-5,
                 scale_by_residuals: bool = True) -> Uncertainty:
    """:func:`analyse` from the Gram matrix ``J^T J`` ``(p, p)`` (float64) and the residual
    sum of squares: everything needed, without the tall Jacobian."""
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
    ev, vecs = np.linalg.eigh(Gs)
    order = np.argsort(ev)[::-1]
    sv = np.sqrt(np.maximum(ev[order], 0.0))
    vt = vecs[:, order].T
    smax = sv[0] if sv.size and sv[0] > 0 else 1.0
    null = [vt[k] for k in range(len(sv)) if sv[k] <= rcond * smax]
    for k in np.flatnonzero(dead):
        e = np.zeros(p)
        e[k] = 1.0
        if not any(abs(v[k]) > 0.99 for v in null):
            null.append(e)

    # Pseudo-inverse of J^T J in scaled coordinates, then unscaled: D^-1 (Js^T Js)^+ D^-1.
    inv_s2 = np.where(sv > rcond * smax, 1.0 / np.where(sv > 0, sv, 1.0) ** 2, 0.0)
    cov_s = (vt.T * inv_s2) @ vt
    cov = s2 * cov_s / np.outer(col_safe, col_safe)
    var = np.diag(cov).copy()
    unconstrained = np.zeros(p, bool)
    for v in null:
        unconstrained |= np.abs(v) > 1e-3
    var[unconstrained] = np.inf
    stderr = np.sqrt(np.maximum(var, 0.0))
    # Correlations do not depend on s^2 (which is 0 for a perfect fit): use the unscaled
    # covariance.
    cov_u = cov_s / np.outer(col_safe, col_safe)
    d = np.sqrt(np.where(np.diag(cov_u) > 0, np.diag(cov_u), 1.0))
    corr = cov_u / np.outer(d, d)
    corr[unconstrained, :] = np.nan
    corr[:, unconstrained] = np.nan

    warnings = []
    # With absolute weights chi^2 / dof is ~1 +- sqrt(2 / dof) when the noise model holds.
    if not scale_by_residuals and abs(variance - 1.0) > 5.0 * np.sqrt(2.0 / dof):
        warnings.append(
            f"chi^2 / dof = {variance:.3g} with the given noise sigmas, far from 1: the noise "
            f"level or the model is wrong, and the standard errors are "
            f"{'too small' if variance > 1 else 'too large'} by "
            f"~{max(np.sqrt(variance), 1 / np.sqrt(variance)):.3g}x "
            f"(leave sigma out to scale them by the residuals)")
    seen = set()
    for v in null:
        msg = _describe_direction(v, names, bases)
        key = msg.split(";")[0]
        if key not in seen:
            seen.add(key)
            warnings.append(msg)
    return Uncertainty(cov, stderr, corr, sv, variance, dof, null, warnings)
