"""Profile-likelihood intervals: how far a fitted value can move before the data rule it out.

For a free component ``theta_k`` the profile loss is the weighted sum of squares with
``theta_k`` held at ``v`` and every other free value fitted again,
``RSS_p(v) = min_{theta_-k} RSS(v, theta_-k)``. The interval at ``level`` is every ``v``
with

    (RSS_p(v) - RSS_min) / s^2 <= q ,

``s^2 = 1`` and ``q`` the chi^2_1 quantile when the weights are known inverse noise sigmas
(``sigma=`` or ``scale_covariance=False``: a likelihood-ratio interval), else ``s^2 =
RSS_min / (n - p)`` and ``q`` the F(1, n - p) quantile (the exact interval of a linear
model with unknown noise). For a model linear in its free values this is the Wald interval
``theta_k +- sqrt(q) stderr``; where it is not, and at a bound (ks fitted to 0, a
shininess at 1000), it is the one to believe: it follows the loss, not its curvature at
one point, and it stops at the bound instead of crossing it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy import stats

from diffphong import Scene
from diffphong._scene import shown

from ._bounds import component_bounds
from ._fit import (
    PREPARATION,
    ROUNDING_EPS,
    _each,
    _setup,
    absolute_weights,
    at_rounding,
    counted,
    fit,
    fit_multi,
    free_specs,
    loadable,
    loss_floor,
    preparation,
    trusted,
)
from ._params import FitError, ParamView, available_params, resolve, split_component
from ._result import FitResult, _jsonable

#: How many times a profile that finds a lower loss than the fit's is searched again
#: from that point.
RECENTRES = 3

#: The search steps in standard errors (without a finite one: a 20th of a bounded range,
#: else a 10th of ``|value| + 1``) and stops refining an end when a point's ``delta`` is
#: within ``TOLERANCE`` (relative) of the threshold or its bracket within ``TOLERANCE``
#: of a step; ``MAX_FITS``: the default limit of fits per side.
TOLERANCE = 0.02
MAX_FITS = 12


@dataclasses.dataclass
class Profile:
    """The profile of one free component. ``values`` and ``delta`` are the evaluated
    points, sorted: ``delta = (RSS_p(v) - RSS_min) / s^2``, to compare with
    ``threshold``. ``lower``/``upper`` are ``nan`` where the search ran out of fits (the
    profile stayed below the threshold: the data do not bound the value on that side);
    ``*_at_bound`` means the interval reaches the parameter's bound."""

    component: str
    level: float
    estimate: float
    stderr: float
    lower: float
    upper: float
    lower_at_bound: bool
    upper_at_bound: bool
    threshold: float
    values: np.ndarray
    delta: np.ndarray
    fits: int
    warnings: list[str]

    @property
    def wald(self) -> tuple[float, float]:
        """The symmetric interval ``estimate +- sqrt(threshold) stderr``."""
        half = math.sqrt(self.threshold) * self.stderr
        return self.estimate - half, self.estimate + half

    def to_dict(self) -> dict:
        """JSON-able (non-finite numbers as ``None``), without the component's name."""
        d = dataclasses.asdict(self)
        d.pop("component")
        return _jsonable({**d, "wald": list(self.wald)})


@eqx.filter_jit
def _rss(residual, scenes, args):
    return sum(jnp.sum(jnp.square(p)) for p in residual._residual_of_scenes(scenes, args))


def _with_value(scenes: Sequence[Scene], name: str, v: float) -> list[Scene]:
    """``scenes`` with free component ``name`` (a scalar parameter, or ``param[label]``)
    set to ``v`` in each scene that has it."""
    base = split_component(name)[0]
    out = []
    for sc in scenes:
        avail = available_params(sc)
        if any(s.name == base for s in avail):
            (spec,) = resolve(sc, [name], available=avail)
            sc = spec.set(sc, jnp.asarray([v]))
        out.append(sc)
    return out


def _components(names: list[str], comp: list[str], components, gauged=()) -> list[str]:
    """The free components to profile: ``components`` (component or parameter names, or
    ``None`` for all) among a fit's parameter ``names`` and component names ``comp``.
    ``gauged``: the scale-free parameters free as a whole, whose components have flat
    profiles (the others rescale to make up for one held): left out of ``None``, an error
    when asked for."""
    if components is None:
        return [c for c in comp if split_component(c)[0] not in gauged]
    if not isinstance(components, str | list | tuple):
        raise FitError(f"components = {shown(components)}: must be component or parameter names "
                       f"(a list, or a comma-separated string), or None for all")
    asked = components.split(",") if isinstance(components, str) else list(components)
    asked = [c.strip() for c in asked if isinstance(c, str) and c.strip()] or [components]
    out = []
    for c in asked:
        hits = [n for n in comp if n == c or split_component(n)[0] == c]
        if not hits:
            raise FitError(f"cannot profile {c!r}: not a free component of the fit (free: "
                           f"{', '.join(comp)})")
        flat = sorted({split_component(h)[0] for h in hits} & set(gauged))
        if flat:
            raise FitError(
                f"cannot profile {c!r}: {flat[0]} is free as a whole, and the images depend "
                f"on it only up to its length, so holding one component while the others "
                f"are fitted leaves the loss flat; its uncertainty is the fit's angle (the "
                f"table's '{flat[0]}: angle' row, the report's scale_free), or free single "
                f"components ({flat[0]}[...]) to profile them")
        out += [h for h in hits if h not in out]
    return out


def check(scenes, free, components=None, *, level=0.95, max_fits=MAX_FITS, **options):
    """The components :func:`profile` would profile, or the :class:`FitError` it would
    raise for its arguments, without fitting (the CLI checks before it fits)."""
    return _checked(scenes, free, components, level, max_fits, options)[1]


def _checked(scenes, free, components, level, max_fits, options):
    """:func:`check`'s work: ``(view of the free values, components to profile)``."""
    if not (isinstance(level, numbers.Real) and not isinstance(level, bool)
            and 0 < level < 1):
        raise FitError(f"level = {shown(level)}: must be a number in (0, 1)")
    if not (isinstance(max_fits, numbers.Integral) and not isinstance(max_fits, bool)
            and max_fits >= 2):
        raise FitError(f"max_fits = {shown(max_fits)}: must be an integer >= 2")
    if options.get("noise") == "poisson":
        raise FitError("noise = 'poisson' reweights the residuals from the model, so "
                       "profile losses at different values are not comparable: profile a "
                       "fit with fixed weights (weights = 1 / sigma per value)")
    view = ParamView(free_specs(list(scenes), free, options.get("boxes"))[0])
    gauged = [sp.name for sp in view.specs if sp.scale_free]
    return view, _components(view.names, view.component_names(), components, gauged)


def _held(targets, result: FitResult, options: dict) -> dict:
    """``options`` with option ``variance`` replaced by fixed weights, ``1 / sqrt(variance)``
    at ``result``'s predictions (times any user ``weights``): absolute errors, unless the
    fit's ``scale_covariance=True`` scales them by chi^2 / dof (it had been dropped, and
    such a profile's interval came out in absolute units, 2x too narrow at chi^2 / dof 4:
    a review)."""
    from diffphong import render

    n, of = len(targets), counted(len(targets), "target")
    fns = _each(options["variance"], n, of, "target", variance=True)
    users = _each(options.get("weights"), n, of, "target")
    held = []
    for f, sc, w in zip(fns, result.scenes, users):
        pred = np.asarray(render(sc), np.float64)
        v = np.asarray(f(pred), np.float64)
        h = 1.0 / np.sqrt(np.where(np.isfinite(v) & (v > 0), v, np.inf))
        if w is not None:
            wu = np.asarray(w, np.float64)
            h = h * (wu[..., None] if wu.ndim == 2 else wu)
        held.append(h)
    scaled = options.get("scale_covariance")
    return {**options, "variance": None, "weights": held if len(held) > 1 else held[0],
            "scale_covariance": False if scaled is None else scaled}


def profile(target, scene, free, components=None, *, result: FitResult | None = None,
            level: float = 0.95, max_fits: int = MAX_FITS, **options) -> dict[str, Profile]:
    """Profile-likelihood intervals of free components (module docstring).

    ``target``/``scene``: as for :func:`fitting.fit`, or lists of them as for
    :func:`fitting.fit_multi`; ``free`` and ``options``: the fit's. ``components``:
    component names (``materials.red.kd[r]``, ``materials.red.alpha``) or parameter names
    (all their components); ``None``: every free component except those of a light
    direction or plane equation free as a whole (their profiles are flat: their error is
    the fit's ``scale_free`` angle), so that a fit of only such values gives ``{}``;
    naming one of them is a :class:`FitError`. ``result``: the fit of these
    data, if done already (else it is fitted here). Each profile point is a fit of the
    other free values from the neighbouring point's, with the same options (one compiled
    program per profiled component).
    """
    # several targets: lists of scenes or of images (a nested list of one image's rows,
    # which fit takes, had been taken as many targets: "'Scene' object is not iterable")
    many = isinstance(scene, list | tuple) or (
        isinstance(target, list | tuple) and len(target) > 0 and np.ndim(target[0]) >= 3)
    targets = list(target) if many else [target]
    scenes = list(scene) if many else [scene]
    given = scenes  # (checked below: with variance, the fit's scenes replace them)
    if options.get("variance") is not None:
        # Weights from the model (option variance) change with every profile point, and
        # its losses would not be comparable: the weights are held at the fit's
        # predictions, and the fit of those fixed weights is profiled (the approximation
        # the standard errors make too). From the fit's scenes, its own minimum.
        if result is None:
            result = (fit_multi(targets, scenes, free, **options) if many
                      else fit(targets[0], scenes[0], free, **options))
        elif not isinstance(result, FitResult):
            raise FitError(f"result = {result!r}: must be the FitResult of a fit of these "
                           f"data")
        options = _held(targets, result, options)
        scenes, result = list(result.scenes), None
    view, chosen = _checked(scenes, free, components, level, max_fits, options)
    loadable(given)

    def run(scs, fr, **more):
        opts = {**options, **more}
        with trusted():  # (the scenes are checked once, here)
            return (fit_multi(targets, scs, fr, **opts) if many
                    else fit(targets[0], scs[0], fr, **opts))

    if result is None:
        result = run(scenes, free)
    elif not isinstance(result, FitResult):
        raise FitError(f"result = {result!r}: must be the FitResult of a fit of these data")
    prep = preparation(**{k: v for k, v in options.items() if k in PREPARATION})
    absolute = absolute_weights(options.get("scale_covariance"), prep["sigma"])
    if result.component_names != view.component_names():
        raise FitError(f"result is a fit of {', '.join(result.names)}, not of the free set "
                       f"{', '.join(view.names)}")
    # (a fit with other options had been taken as it was: its loss in other units, so
    # that with sigma left out an interval of alpha came out [1.58, 1000], not [30.9, 33.1];
    # the options are compared, not the loss recomputed: a float32 loss of the fit's
    # program and of another differ by the renders' rounding, ~1e-5 per value)
    given = {**prep, "scale_covariance": options.get("scale_covariance")}
    for key, theirs in result.preparation.items():
        if not _same(theirs, given.get(key)):
            raise FitError(f"result was fitted with other options than these: {key} = "
                           f"{_short(theirs)} in the fit, {_short(given.get(key))} here; "
                           f"pass profile the fit's options")
    rounding = _check_data(targets, result, free, options, prep)
    lo, hi = component_bounds(view)
    dof = result.dof
    if dof == 0 and not absolute:  # (F(1, 0) has no quantile: a zero-width interval)
        raise FitError(f"the fit has no degree of freedom left ({result.n_residuals} "
                       f"residuals for as many free values): intervals scaled by its "
                       f"residual variance are undefined; give sigma")
    if rounding and not absolute:
        # (its intervals, in units of a variance of rounding, had excluded the estimate:
        # ka = [0.0493, 0.0493] about a fit's 0.0993, a fresh-user review)
        raise FitError(f"the fit's residuals are at the rounding level of the target's "
                       f"values (loss {result.loss:.3g}; a noise-free target?): intervals "
                       f"scaled by its residual variance would measure rounding, not "
                       f"noise; give sigma (the noise level)")
    q = float(stats.chi2.ppf(level, 1) if absolute else stats.f.ppf(level, 1, dof))
    # (a noise-free fit's variance may be 0: every step then leaves the interval)
    scale = 1.0 if absolute else max(result.loss / dof, np.finfo(np.float64).tiny)
    comp = view.component_names()
    out = {}
    boxes = dict(options.pop("boxes", None) or {})
    for name in chosen:
        k = comp.index(name)
        base = split_component(name)[0]
        # every other free value: the other parameters, and the profiled one's other
        # components (a component named as a free value is itself one of the names)
        rest = [n for n in result.names if n not in (base, name)]
        rest = list(dict.fromkeys(rest + [c for c in comp if split_component(c)[0] == base
                                          and c != name]))

        def evaluate(v, start, name=name, rest=rest):
            scs = _with_value(start, name, v)
            if rest:  # from the neighbouring point's fit, with the boxes of what it frees
                r = run(scs, rest, starts=1, boxes=_boxes_of(boxes, rest))
                return float(r.loss), r.scenes, r.status
            with trusted():
                st = _setup(targets, scs, [name], boxes=_boxes_of(boxes, [name]), **prep)
            return float(_rss(st.residual, list(scs), st.args)), scs, "successful"

        spec = next(sp for sp, sl in view.slices() if sl.start <= k < sl.stop)
        closed = spec.bound.closed
        est = _component(result, name)
        probe = _Probe(evaluate, result.loss, scale)
        probe.seen[est] = (result.loss, result.scenes)
        se0 = _component(result, name, "stderr")
        prof = _search(name, est, se0, (float(lo[k]), float(hi[k])), closed, probe, q, level,
                       max_fits)
        for _ in range(RECENTRES):
            v, least = probe.least()
            if least >= probe.reference - 1e-3 * q * scale:
                break
            # The fit was not at the least loss along this component (at a bound, where
            # the reparameterisation reaches it only in the limit; or in another basin):
            # fit every free value again from the better point, and search from there,
            # relative to that fit's loss.
            again = run(probe.seen[v][1], free, starts=1, boxes=boxes)
            centre = _component(again, name)
            probe.seen[centre] = (float(again.loss), again.scenes)
            centre, probe.reference = probe.least()
            se = _component(again, name, "stderr")
            prof = _search(name, centre, se if math.isfinite(se) else se0,
                           (float(lo[k]), float(hi[k])), closed, probe, q, level, max_fits)
            prof.estimate = est
            prof.warnings.insert(0, f"{name} = {centre:.6g} fits better than the fit's "
                                    f"{est:.6g} (by {(result.loss - probe.reference) / scale:.3g}"
                                    f" variances; found refitting from {name} = {v:.6g}): "
                                    f"the interval is around it, relative to its loss")
        out[name] = prof
    return out


def _check_data(targets, result: FitResult, free, options: dict, prep: dict) -> bool:
    """Whether ``result``'s loss is at the rounding level of these targets
    (:func:`~fitting._fit.at_rounding`); a ``FitError`` unless its loss is that of its
    scenes on these targets (a
    fit of other data, given as ``result``, had been profiled without a word: an interval
    7e-8 wide about the other data's estimate, a review). Up to the renders' rounding:
    the fit's program and this one differ by ~1e-5 relative per value in float32."""
    with trusted():  # (a fit's scenes: its free values may end where files refuse them,
        # a spot's cutoff below its fixed smooth)
        st = _setup(targets, list(result.scenes), free, boxes=options.get("boxes"), **prep)
    # (without its free set: one compiled loss for every profile with these options)
    residual = dataclasses.replace(st.residual, specs=(), maps=((),) * len(targets))
    rss = float(_rss(residual, list(result.scenes), st.args))
    # the loss's change, at most, from predictions off by 64 eps relative each: e2 =
    # sum (64 eps w y)^2, from the fit's rounding level 0.5 sum (eps w y)^2
    e2 = 2 * ROUNDING_EPS**2 * float(loss_floor(st.args))
    tol = 1e-3 * result.loss + 2.0 * math.sqrt(result.loss * e2) + e2
    if not abs(rss - result.loss) <= tol:
        raise FitError(f"result is not a fit of these data: its loss is {result.loss:.6g}, "
                       f"its scenes' loss on this target is {rss:.6g} (with these options); "
                       f"pass the FitResult of a fit of this target, or leave result out")
    return at_rounding(result.loss, st.args)


def _same(a, b) -> bool:
    """Whether two option values are the same: numbers, strings and paths by value,
    arrays element by element, lists of them item by item."""
    if a is b:
        return True
    if a is None or b is None:
        return False
    if isinstance(a, str | os.PathLike) or isinstance(b, str | os.PathLike):
        return (isinstance(a, str | os.PathLike) and isinstance(b, str | os.PathLike)
                and os.fspath(a) == os.fspath(b))
    if isinstance(a, list | tuple) or isinstance(b, list | tuple):
        if not (isinstance(a, list | tuple) and isinstance(b, list | tuple)
                and len(a) == len(b)):
            return False
        return all(_same(x, y) for x, y in zip(a, b))
    try:
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    except (TypeError, ValueError):
        return False


def _short(v) -> str:
    """An option value for a message: an array by its shape."""
    if isinstance(v, np.ndarray) or hasattr(v, "shape") and np.ndim(v) > 0:
        return f"an array of shape {np.shape(v)}"
    return f"{v!r:.60}"


def _component(result: FitResult, name: str, what: str = "value") -> float:
    """Component ``name``'s fitted value (or ``what = "stderr"``) in ``result``."""
    values = np.concatenate([np.ravel(getattr(result, what)[n]) for n in result.names])
    return float(values[result.component_names.index(name)])


def _boxes_of(boxes: dict, names: list[str]) -> dict:
    """The boxes of the parameters ``names`` free (a box of ``p`` serves ``p[x]`` too)."""
    keys = {n for name in names for n in (name, split_component(name)[0])}
    return {k: v for k, v in boxes.items() if k in keys}


class _Probe:
    """Profile evaluations: ``probe(v, start)`` fits at ``v`` from the scenes ``start``
    (once per value: later calls reuse it) and returns ``(delta, fitted scenes)``, with
    ``delta`` relative to the loss ``reference``."""

    def __init__(self, evaluate, reference: float, scale: float):
        self.evaluate, self.reference, self.scale = evaluate, reference, scale
        self.seen: dict[float, tuple[float, list]] = {}
        self.statuses: list[str] = []

    def __call__(self, v: float, start):
        if v not in self.seen:
            rss, scenes, status = self.evaluate(v, start)
            self.seen[v] = (rss, scenes)
            self.statuses.append(status)
        rss, scenes = self.seen[v]
        return (rss - self.reference) / self.scale, scenes

    def least(self) -> tuple[float, float]:
        """The value with the least loss, and that loss."""
        v = min(self.seen, key=lambda x: self.seen[x][0])
        return v, self.seen[v][0]


def _search(name, est, se, bounds, closed, probe, q, level, max_fits) -> Profile:
    """Both ends of the interval: steps outward from ``est`` (each up to 4x the last,
    aimed at the crossing of a quadratic profile) until ``delta >= q`` or the bound, then
    :func:`_refine`; at most ``max_fits`` fits per side."""
    lo, hi = bounds
    width = hi - lo
    if math.isfinite(se) and se > 0:
        h0 = se
    else:
        h0 = 0.05 * width if math.isfinite(width) else 0.1 * (abs(est) + 1.0)
    ends, at_bound = [], []
    for side, bound, shut in ((-1.0, lo, closed[0]), (1.0, hi, closed[1])):
        # the last value toward the bound: the bound itself when it is attainable (ks =
        # 0), else a thousandth of the way from it (a radius of 0 does not render)
        edge = (side * math.inf if not math.isfinite(bound)
                else bound if shut else bound + 1e-3 * (est - bound))
        v_in, (d_in, start) = est, probe(est, None)
        h, end, reached, fits = h0, math.nan, False, 0
        while fits < max_fits:
            v = est + side * h
            last = (v - edge) * side >= 0
            v = edge if last else v
            d, fitted = probe(v, start)
            fits += 1
            if d >= q:
                end = _refine(v_in, d_in, v, d, q, h0, start, probe, max_fits - fits)
                break
            v_in, d_in, start = v, d, fitted
            if last:
                # (a float32 estimate on the edge, such as 0.65000004 on a box's 0.65, may
                # lie a rounding beyond it: the interval still holds the estimate)
                end, reached = (min(bound, est) if side < 0 else max(bound, est)), True
                break
            grow = math.sqrt(q / d) if d > 0 else 4.0
            h = abs(v - est) * min(max(1.1 * grow, 1.5), 4.0)
        ends.append(end)
        at_bound.append(reached)
    values = np.array(sorted(probe.seen))
    delta = np.array([probe(v, None)[0] for v in values])
    warnings = []
    bad = [s for s in probe.statuses if s != "successful"]
    if bad:
        warnings.append(f"{len(bad)} of {len(probe.statuses)} profile fits ended {bad[0]!r} "
                        f"(typically a value creeping toward its bound, which the "
                        f"reparameterisation reaches only in the limit): a loss not at its "
                        f"minimum is an upper bound of the profile's, so that end of the "
                        f"interval may be slightly narrow")
    for side, e in zip(("lower", "upper"), ends):
        if math.isnan(e):
            warnings.append(f"the {side} end of {name}'s interval was not reached within "
                            f"{max_fits} fits: the data hardly bound it on that side")
    return Profile(component=name, level=float(level), estimate=est, stderr=se,
                   lower=ends[0], upper=ends[1], lower_at_bound=at_bound[0],
                   upper_at_bound=at_bound[1], threshold=q, values=values, delta=delta,
                   fits=len(probe.statuses), warnings=warnings)


def _refine(a, da, b, db, q, h0, start, probe, budget) -> float:
    """The crossing of ``delta = q`` between ``a`` (below) and ``b`` (above): interpolation
    on ``sqrt(delta)``, which is linear in the value for a quadratic profile; each new
    point is fitted from ``a``'s solution."""
    def fraction(da, db):
        ra, rb = math.sqrt(max(da, 0.0)), math.sqrt(db)
        return (math.sqrt(q) - ra) / (rb - ra) if rb > ra else 0.5

    for _ in range(max(budget, 0)):
        if abs(b - a) <= TOLERANCE * h0:
            break
        # kept off the bracket's ends, so that the bracket shrinks
        v = a + min(max(fraction(da, db), 0.05), 0.95) * (b - a)
        d, fitted = probe(v, start)
        if abs(d - q) <= TOLERANCE * q:
            return v
        if d >= q:
            b, db = v, d
        else:
            a, da, start = v, d, fitted
    return a + min(max(fraction(da, db), 0.0), 1.0) * (b - a)
