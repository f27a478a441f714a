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
not a failure to measure it. With ``gauges`` each such value's components are first
rotated (in natural units) into its own direction and an orthonormal basis perpendicular
to it, and the length coordinate is left out: everything above is done on the reduced
problem, and the covariance comes back in the gauge that holds each length (changes
perpendicular to the value), from which :func:`scale_free_summary` gives the angle and
the plane offset. (Column-scaling first would not do: a value along an axis, ``d = (0,
-1, 0)``, has a zero or rounding-level column for ``d[y]``, which scaling blows up.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._params import FitError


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
    #: the scale-free values' length directions taken out (natural units, unit length);
    #: ``null_directions`` are in column-scaled units (unit length)
    gauges: list[np.ndarray] = dataclasses.field(default_factory=list)
    #: the covariance of what the data determine (finite everywhere: the pseudo-inverse,
    #: before unconstrained entries are set to NaN), and the unconstrained directions in
    #: natural units, in the gauge that holds the lengths (unit length): a function of the
    #: values is determined to first order where its gradient is orthogonal to them all
    estimable: np.ndarray | None = None
    free_directions: list[np.ndarray] = dataclasses.field(default_factory=list)
    #: the unconstrained directions as the warnings give them (:func:`directions`)
    unconstrained: list[dict[str, float]] = dataclasses.field(default_factory=list)

    @property
    def identifiable(self) -> bool:
        return not self.null_directions


def _main(n: np.ndarray, w: np.ndarray) -> tuple[list[int], np.ndarray]:
    """A direction's main components (share ``w``, in column-scaled units, above a tenth
    of the largest), largest share first, and the direction ``n`` in natural units scaled
    so that their largest coefficient is +-1."""
    order = np.argsort(-np.abs(w))
    big = [int(i) for i in order if abs(w[i]) > 0.1 * abs(w[order[0]])]
    return big, n / np.abs(n[big]).max()


def _describe_direction(n: np.ndarray, w: np.ndarray, names: list[str],
                        bases: list[str]) -> tuple[str, str, list[int]]:
    """``(what, along, big)``: which parameters a null direction ``n`` (natural units)
    involves (``big``: its components whose share ``w``, in column-scaled units, is above
    a tenth of the largest), as the start of a warning, and the direction in natural
    units."""
    big, natural = _main(n, w)
    involved = sorted({bases[i] for i in big}, key=lambda b: bases.index(b))
    terms = ", ".join(f"{natural[i]:+.3g} {names[i]}" for i in big if abs(natural[i]) >= 1e-3)
    if len(involved) >= 2:
        return (f"{' and '.join(involved)} are identifiable only in combination; the images "
                f"stay the same along", terms, big)
    return f"{involved[0]} is identifiable only up to a change along", terms, big


def directions(basis: tuple[list[np.ndarray], list[np.ndarray]],
               names: list[str]) -> list[dict[str, float]]:
    """The unconstrained directions of ``basis`` (:func:`_sparse_basis`'s) as
    ``{component name: coefficient}``, in natural units, scaled as the warnings print
    them (the largest coefficient of the components with a main share is +-1): every
    component whose share in column-scaled units is above 1e-3, those whose standard
    errors the direction makes infinite. Along each, the images do not change to first
    order."""
    out = []
    for n, w in zip(*basis):
        natural = _main(n, w)[1]
        out.append({names[i]: float(natural[i]) for i in np.flatnonzero(np.abs(w) > 1e-3)})
    return out


def _canonical(basis: tuple[list[np.ndarray], list[np.ndarray]]):
    """``basis`` with each direction's sign and the directions' order fixed: its first main
    component (share above a tenth of the largest, in parameter order) positive, the
    directions in the order of their main components. The elimination's pivots fall on
    exactly tied shares wherever columns are parallel, and rounding picks among them: the
    same degeneracy had come back with other signs and channels in another order from a
    fit of the same data with sigma given (a review)."""
    keyed = []
    for n, w in zip(*basis):
        big = tuple(sorted(_main(n, w)[0]))
        sign = -1.0 if n[big[0]] < 0 else 1.0
        keyed.append((big, sign * n, sign * w))
    keyed.sort(key=lambda t: t[0])
    return [n for _, n, _ in keyed], [w for _, _, w in keyed]


def _sparse_basis(naturals, scaled) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The same subspace as the null directions ``scaled`` (column-scaled units, rows of
    unit length) and ``naturals`` (the same directions in natural units, each scaled as
    its ``scaled`` row is, so that a combination of rows is a combination of the same
    directions in both; unit natural rows had printed directions that are none), in a
    basis for the warnings: reduced row-echelon form by complete pivoting on ``scaled`` (each
    direction has a largest share on a component that no other direction has; rows of
    unit length again), the natural ones transformed alike. Any basis of a space of
    degeneracies is one, and the singular vectors of one that is degenerate per colour
    channel mix the channels: kd and a light's diffuse both free had read "+1 diffuse[g],
    +0.383 diffuse[r], -0.012 kd[g], ..." (an audit); this basis gives one channel per
    direction."""
    if not scaled:
        return [], []
    W = np.array(scaled, dtype=np.float64)
    N = np.array(naturals, dtype=np.float64)
    k = len(W)
    left = list(range(k))
    order = []
    for _ in range(k):
        sub = np.abs(W[left])
        r, col = np.unravel_index(int(np.argmax(sub)), sub.shape)
        if not sub[r, col] > 1e-9:  # the rows left lie in the span of those chosen (a
            break  # one-pixel image's 13 directions)
        i = left.pop(int(r))
        piv = W[i, col]
        W[i], N[i] = W[i] / piv, N[i] / piv
        for j in range(k):
            if j != i:
                f = W[j, col]
                W[j], N[j] = W[j] - f * W[i], N[j] - f * N[i]
        order.append(i)
    if not (np.isfinite(W).all() and np.isfinite(N).all()):
        return ([n / max(np.linalg.norm(n), 1e-300) for n in naturals], list(scaled))
    out_n, out_w = [], []
    for i in order:
        norm = max(np.linalg.norm(W[i]), 1e-300)
        out_w.append(W[i] / norm)
        out_n.append(N[i] / max(np.linalg.norm(N[i]), 1e-300))
    return out_n, out_w


def _single(names: list[str], dead: bool, effect: float) -> str:
    """The warning for components unidentifiable each by itself (one parameter's)."""
    one = len(names) == 1
    who = f"{', '.join(names)} {'is' if one else 'are'}"
    if dead:
        # (at the weighted values: zero weights had read as the images not changing)
        return (f"{who} not identifiable from these data: the images do not change with "
                f"{'it' if one else 'them'} at any pixel the fit weighs (also the case for a "
                f"value that acts "
                f"only through a hard edge, such as a spot's cutoff with smooth = 0)")
    return (f"{who} not identifiable from these data: across {'its' if one else 'their'} "
            f"range (bounds, or a box) {'it' if one else 'each'} changes the images by at "
            f"most {effect:.2g} of what the most influential value does (below rcond)")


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
    if J.ndim != 2 or r.shape != (J.shape[0],) or len(names) != J.shape[1] \
            or len(bases) != J.shape[1]:  # (a names list too short had been misaligned)
        raise ValueError(f"jac {J.shape}, residuals {r.shape}, {len(names)} names and "
                         f"{len(bases)} bases: need jac (n, p), residuals (n,) and p of each")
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
    its components are judged together (the one along the value itself has a zero
    column), and one whose every component the images do not measurably depend on is left
    to the rules for those. ``dof`` is ``n_used - p`` plus the number of gauges kept."""
    G = np.asarray(gram, dtype=np.float64)
    p = G.shape[0]
    if not np.all(np.isfinite(G)):
        # (numpy's eigensolver had raised a bare LinAlgError: a tiny sphere's float32
        # normals had made derivatives inf, an adversarial review)
        bad = [names[k] for k in range(p) if not np.all(np.isfinite(G[k]))]
        raise FitError(f"the images' derivatives with respect to {', '.join(bad)} are not "
                       f"finite (J^T J holds NaN or inf): no standard errors can be "
                       f"computed; a scene that makes them so is a renderer defect worth "
                       f"reporting")
    col = np.sqrt(np.maximum(np.diag(G), 0.0))
    dead = col <= 1e-150
    span = np.ones(p) if spans is None else np.asarray(spans, np.float64)
    effect = col * span
    weak = ~dead & (effect < rcond * effect.max(initial=0.0))
    # A gauged value's components are judged together (one along the value itself has a
    # zero or rounding-level column: d[y] of d = (0, -1, 0)); a value whose every component
    # the images do not (measurably) depend on is left to the rules for single ones.
    kept, gauged, seen = [], np.zeros(p, bool), set()
    for g in gauges:
        g = np.asarray(g, np.float64)
        on = g != 0
        owners = {bases[k] for k in np.flatnonzero(on)}
        if len(owners) > 1 or owners & seen:
            raise ValueError(f"gauges: each must lie on one value's components, once "
                             f"(this one is on {', '.join(sorted(owners))})")
        seen |= owners
        block = np.isin(bases, list(owners))  # its value's components
        if on.any() and not np.all((dead | weak)[block]):
            kept.append((g / np.linalg.norm(g), block))
            gauged |= block
    dead, weak = dead & ~gauged, weak & ~gauged
    dof = max(n_used - p + len(kept), 0)  # the gauges are not values the data fit
    # chi^2 / dof when the residuals are in noise sigmas; undefined without a degree of
    # freedom (as many residuals as free values are fitted exactly: the variance had been
    # RSS / 1, ~0, and every scaled error ~0, without a word: a review)
    variance = float(rss) / dof if dof > 0 else float("nan")
    s2 = variance if scale_by_residuals else 1.0

    # Coordinates: the other components as they are, and for each gauged value an
    # orthonormal basis (natural units) perpendicular to it; its length is left out.
    axes, where = [], {}
    for k in np.flatnonzero(~gauged):
        where[int(k)] = len(axes)
        axes.append(np.eye(p)[k])
    tangents = []
    for g, block in kept:
        idx = np.flatnonzero(block)
        q = np.linalg.qr(g[idx][:, None], mode="complete")[0][:, 1:]
        # the perpendicular basis along the eigenvectors of its own Gram matrix, so that a
        # rotation too weak to measure is one of its axes whatever the QR's choice
        q = q @ np.linalg.eigh(q.T @ G[np.ix_(idx, idx)] @ q)[1]
        first = len(axes)
        for j in range(q.shape[1]):
            t = np.zeros(p)
            t[idx] = q[:, j]
            axes.append(t)
        tangents.append((block, slice(first, len(axes))))
    T = np.stack(axes, axis=1) if axes else np.zeros((p, 0))
    Gr = T.T @ G @ T

    # Everything below needs only this Gram matrix (in float64): its eigen-decomposition
    # gives the singular values and right singular vectors of the column-scaled Jacobian
    # (squared singular values are resolved to ~1e-16 relative, far below rcond**2), at a
    # fraction of the cost of an SVD of the tall n x p Jacobian.
    colr = np.sqrt(np.maximum(np.diag(Gr), 0.0))
    colr_safe = np.where(colr <= 1e-150, 1.0, colr)
    scaled = Gr / np.outer(colr_safe, colr_safe)
    # A component too weak to measure is taken as one the images do not depend on: its
    # column out of the decomposition, so that a well-measured value collinear with it
    # keeps its error (column scaling had made the two equal, and the well-measured one
    # "identifiable only up to a change" it does not make: ke beside a light's ambient
    # acting through ka = 1e-8, a review); it is free by itself below.
    for k in np.flatnonzero(weak):
        scaled[where[int(k)], :] = scaled[:, where[int(k)]] = 0.0
    ev, vecs = np.linalg.eigh(scaled)
    order = np.argsort(ev)[::-1]
    sv = np.sqrt(np.maximum(ev[order], 0.0))
    vt = vecs[:, order].T  # rows: right singular vectors, in scaled reduced coordinates
    smax = sv[0] if sv.size and sv[0] > 0 else 1.0
    null = [vt[k] for k in range(len(sv)) if sv[k] <= rcond * smax]

    def free_axis(j):
        """Reduced coordinate ``j`` is free by itself (unless a null direction is it)."""
        if not any(abs(v[j]) > 0.99 for v in null):
            null.append(np.eye(len(axes))[j])

    alone = {}  # components unidentifiable by themselves: whether their column is zero
    for k in np.flatnonzero(dead | weak):
        free_axis(where[int(k)])
        alone[int(k)] = bool(dead[k])
    # a rotation of a gauged value too weak to measure (by the same rule, with the value's
    # largest span) is a free direction, named as one
    for block, sl in tangents:
        for j in range(sl.start, sl.stop):
            if 0 < colr[j] * span[block].max() < rcond * effect.max(initial=0.0):
                free_axis(j)

    # Pseudo-inverse of the reduced Gram matrix in scaled coordinates, unscaled, and back
    # to the components: T D^-1 (Gs)^+ D^-1 T^T, each gauged value's length held.
    inv_s2 = np.where(sv > rcond * smax, 1.0 / np.where(sv > 0, sv, 1.0) ** 2, 0.0)
    cov_r = ((vt.T * inv_s2) @ vt) / np.outer(colr_safe, colr_safe)
    cov_u = T @ cov_r @ T.T  # unscaled by s^2
    cov = s2 * cov_u
    estimable = cov.copy()
    free_directions, null_directions = [], []
    described = []  # each natural direction at its w's scale, for _sparse_basis
    unconstrained = np.zeros(p, bool)
    for v in null:
        n = T @ (v / colr_safe)  # natural units, perpendicular to every gauge
        n_len = max(np.linalg.norm(n), 1e-300)
        n = n / n_len
        # its components' shares in column-scaled units: an ordinary component's scaled
        # coordinate, and for a gauged value the direction's own scaled size on the value's
        # rotation axes (Gram-orthogonal), spread over its components in natural units
        # (which they share); not one scale per value, which lets a well-measured axis
        # shrink a weak one's share (audit M3: k collinear with a weak rotation was finite)
        w = np.zeros(p)
        for k, j in where.items():
            w[k] = v[j]
        for block, sl in tangents:
            nb = np.linalg.norm(n[block])
            if nb > 0:
                w[block] = n[block] * (np.linalg.norm(v[sl]) / nb)
        w_len = max(np.linalg.norm(w), 1e-300)
        w = w / w_len
        if any(abs(w @ m) > 0.99 for m in null_directions):
            continue  # (a weak rotation that the singular values found as well)
        free_directions.append(n)
        null_directions.append(w)
        described.append(n * (n_len / w_len))  # (T v / colr) / |w|: linear in v, as w is
        unconstrained |= np.abs(w) > 1e-3
    var = np.diag(cov).copy()
    var[unconstrained | np.isnan(var)] = np.inf
    stderr = np.sqrt(np.maximum(var, 0.0))
    # (a covariance of unconstrained values is not one: NaN there, as their correlations)
    cov[unconstrained, :] = np.nan
    cov[:, unconstrained] = np.nan
    # Correlations do not depend on s^2 (which is 0 for a perfect fit): use the unscaled
    # covariance; none of a value that does not vary (a gauged component along its value).
    d = np.sqrt(np.where(np.diag(cov_u) > 0, np.diag(cov_u), 1.0))
    corr = cov_u / np.outer(d, d)
    undefined = unconstrained | (np.diag(cov_u) <= 0)
    corr[undefined, :] = np.nan
    corr[:, undefined] = np.nan

    warnings = []
    if dof == 0 and scale_by_residuals:
        warnings.append(f"{n_used} residual(s) for {p - len(kept)} free value(s): no degree "
                        f"of freedom is left to estimate the noise from (the fit reproduces "
                        f"the target exactly), so the standard errors, scaled by the "
                        f"residual variance, are undefined (infinite); give sigma, or "
                        f"weights in noise units with scale_covariance=False")
    # With absolute weights chi^2 / dof is ~1 +- sqrt(2 / dof) when the noise model holds.
    if check_chi2 and not scale_by_residuals and dof > 0 \
            and abs(variance - 1.0) > 5.0 * np.sqrt(2.0 / dof):
        off = (f"by ~{max(np.sqrt(variance), 1 / np.sqrt(variance)):.3g}x" if variance > 0
               else "without bound (the residuals are all 0: a noise-free target?)")
        # (a fit in a local minimum is one cause of a large chi^2: a start on ks = 0 had
        # ended at ks = 1, alpha 75 against 0.5, 32, chi^2 / dof 1.87; a review)
        basin = (", or the fit ended in a local minimum (several starts: starts=8)"
                 if variance > 1 else "")
        warnings.append(
            f"chi^2 / dof = {variance:.3g} with the given noise sigmas, far from 1: the noise "
            f"level or the model is wrong{basin}, and the standard errors are "
            f"{'too small' if variance > 1 else 'too large'} {off} "
            f"(leave sigma out to scale them by the residuals)")
    # one warning per set of parameters involved, listing every direction (per-channel
    # degeneracies give one per colour channel: _sparse_basis); components alone get
    # their own
    grouped: dict[str, list[str]] = {}
    named = set(alone)
    basis = _canonical(_sparse_basis(described, null_directions))
    for n, w in zip(*basis):
        k = int(np.argmax(np.abs(w)))
        if k in alone and abs(w[k]) > 0.99:
            continue
        what, along, big = _describe_direction(n, w, names, bases)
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
    sv = np.concatenate([sv, np.zeros(len(kept))])
    return Uncertainty(cov, stderr, corr, sv, variance, dof, null_directions, warnings,
                       [g for g, _ in kept], estimable, free_directions,
                       directions(basis, names))


def scale_free_summary(value: np.ndarray, cov: np.ndarray, free=()) -> dict:
    """What a scale-free value's covariance (``cov``, in the gauge holding its length: the
    estimable part, :attr:`Uncertainty.estimable`) says, to first order (the delta method;
    gauge-invariant functions only):

    - a direction ``d`` (3 values): ``unit = d / |d|``, its components' standard errors,
      and ``angle_stderr_deg``, the root mean square angle between the estimate and the
      truth, ``sqrt(trace Cov(unit))`` in degrees;
    - a plane equation ``[a, b, c, d]``: the unit ``normal``, its standard errors and
      ``normal_angle_stderr_deg`` likewise, and ``offset = d / |(a, b, c)|`` (the plane is
      ``normal . x + offset = 0``) with ``offset_stderr``.

    ``free``: the unconstrained directions' parts on this value's components
    (:attr:`Uncertainty.free_directions`); what changes along one of them has an infinite
    error (a rotation about the floor's normal leaves that component of the unit vector
    determined). A zero direction or normal gives NaN and infinite errors."""
    v = np.asarray(value, np.float64)
    n = v[:3]
    m = float(np.linalg.norm(n))
    if not m > 0:
        u, h = np.full(3, np.nan), np.nan
        var, angle = np.full(v.size, np.inf), np.inf
    else:
        u = n / m
        jac = np.zeros((v.size, v.size))
        jac[:3, :3] = (np.eye(3) - np.outer(u, u)) / m  # d unit / d n
        if v.size == 4:
            h = v[3] / m
            jac[3, :3] = -h * u / m
            jac[3, 3] = 1.0 / m
        var = np.maximum(np.diag(jac @ np.asarray(cov, np.float64) @ jac.T), 0.0)
        for r in free:
            moved = jac @ np.asarray(r, np.float64)
            var[np.abs(moved) > 1e-6 * np.linalg.norm(r) / m] = np.inf
        angle = float(np.degrees(np.sqrt(var[:3].sum())))
    if v.size == 3:
        return {"unit": u, "unit_stderr": np.sqrt(var), "angle_stderr_deg": angle}
    return {"normal": u, "normal_stderr": np.sqrt(var[:3]),
            "normal_angle_stderr_deg": angle, "offset": float(h),
            "offset_stderr": float(np.sqrt(var[3]))}
