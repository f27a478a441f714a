"""Least-squares recovery of scene parameters from images.

One calling convention (optimistix's): the solver sees ``fn(u, args)`` where ``u`` is the
unconstrained free-parameter vector and ``args`` carries everything fixed (base scenes,
targets, weights). Single fits, multi-start, several images with shared parameters and
batches of targets all go through the same jit-compiled, vmapped solve.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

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

from ._bounds import _forward as bound_forward
from ._bounds import check_initial, random_natural, to_natural, to_unconstrained
from ._params import FitError, ParamSpec, ParamView, available_params, resolve
from ._result import FitResult
from ._uncertainty import analyse

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")
NOISE_MODELS = ("gaussian", "poisson", "none")
SPACES = ("linear", "srgb")


def make_solver(name: str, rtol: float, atol: float, learning_rate: float = 0.05):
    """The optimistix solver for ``name`` (one of :data:`SOLVERS`)."""
    # The Gauss-Newton family solves its steps through the normal equations (p x p, with
    # p the handful of free parameters) instead of a QR of the tall (n + p) x p Jacobian:
    # an order of magnitude faster per step at image sizes. GN, undamped, uses an SVD so
    # that rank-deficient (unidentifiable) free sets still give a least-norm step.
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol,
                                       linear_solver=lx.Normal(lx.Cholesky()))
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.SVD()))
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "adam":
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=rtol, atol=atol)
    raise FitError(f"solver = {name!r}: must be one of {', '.join(SOLVERS)}")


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

    def _residual_of_scenes(self, scenes, args):
        _, targets, weights, saturated = args
        parts = []
        for scene, y, w, sat in zip(scenes, targets, weights, saturated):
            if self.saturation_aware:
                scene = scene.replace_options(clamp=False)
            pred = dp.render(scene)
            if self.space == "srgb":
                pred = srgb_encode_jax(jnp.clip(pred, 0.0, 1.0))
            r = pred - y
            if self.saturation_aware:
                r = jnp.where(sat, jnp.minimum(pred - self.clip, 0.0), r)
            parts.append((w * r).ravel())
        return jnp.concatenate(parts)

    def _from_unconstrained_parts(self, parts_u, args):
        parts = [bound_forward(s.bound, p) for s, p in zip(self.specs, parts_u)]
        return self._residual_of_scenes(self._scenes_from_parts(parts, args[0]), args)

    def __call__(self, u, args):
        return self._from_unconstrained_parts(self._split(u), args)

    def _jvp_blocks(self, parts, fn):
        r, blocks = None, []
        for k, part in enumerate(parts):
            def g(x, k=k):
                return fn(parts[:k] + [x] + parts[k + 1:])

            basis = jnp.eye(part.shape[0], dtype=part.dtype)
            r, jt = jax.vmap(lambda t, g=g, part=part: jax.jvp(g, (part,), (t,)),
                             out_axes=(None, 0))(basis)
            blocks.append(jt)
        return r, tuple(blocks)

    def value_and_jacobian(self, u, args):
        """Residuals ``(n,)`` and the Jacobian w.r.t. ``u`` as blocks: ``blocks[k]`` is
        ``(p_k, n)``, the rows of ``J^T`` belonging to free parameter k.

        One JVP per parameter (vmapped over its components) with the other parameters
        closed over as constants, so tangents only follow the operations each parameter
        reaches (kd's never enters the geometry), and XLA shares the identical primals.
        The blocks are not concatenated inside the program: on CPU, XLA fuses such a
        concatenate (or transpose) with the renders into a per-element branch that
        recomputes them (3x the cost of the blocks themselves at 128^2).
        """
        return self._jvp_blocks(self._split(u),
                                lambda ps: self._from_unconstrained_parts(ps, args))

    def natural_value_and_jacobian(self, theta, args):
        """:meth:`value_and_jacobian` with respect to the natural-unit values."""
        return self._jvp_blocks(
            self._split(theta),
            lambda ps: self._residual_of_scenes(self._scenes_from_parts(ps, args[0]), args))


class _FusedJacobian(eqx.Module):
    """The residual with a custom JVP that materialises the Jacobian once per point.

    optimistix's Gauss-Newton family linearises the residual and then materialises the
    linear map column by column; with this JVP rule the linearisation *is* the explicit
    Jacobian (one fused forward-mode pass), and every later product is a small matmul.
    """

    residual: Residual

    def __call__(self, u, args):
        return _fused(self.residual, u, args)


@eqx.filter_custom_jvp
def _fused(residual, u, args):
    return residual(u, args)


@_fused.def_jvp
def _fused_jvp(primals, tangents):
    residual, u, args = primals
    _, du, _ = tangents
    r, blocks = residual.value_and_jacobian(u, args)
    if du is None:
        return r, jnp.zeros_like(r)
    offs = residual.view.offsets
    dr = sum(du[int(a):int(b)] @ blk for blk, a, b in zip(blocks, offs[:-1], offs[1:]))
    return r, dr


@eqx.filter_jit
def _solve(residual: Residual, solver, u0, args, max_steps: int):
    """Solve from every start in ``u0`` ``(B, N, p)`` for every batch element of ``args``."""

    fn = residual if isinstance(solver, optx.AbstractMinimiser) else _FusedJacobian(residual)

    def one(u0_, args_):
        sol = optx.least_squares(fn, solver, u0_, args_, max_steps=max_steps, throw=False)
        r = residual(sol.value, args_)
        return sol.value, sol.result._value, sol.stats["num_steps"], jnp.sum(r * r)

    starts = jax.vmap(one, in_axes=(0, None))
    return jax.vmap(starts, in_axes=(0, 0))(u0, args)


@eqx.filter_jit
def _jacobian(residual: Residual, theta, args):
    """Residuals ``(B, n)`` and Jacobian blocks ``(B, p_k, n)`` at natural ``theta``."""
    return jax.vmap(residual.natural_value_and_jacobian)(theta, args)


def _result_message(code: int) -> tuple[str, str]:
    names = list(optx.RESULTS._name_to_item)
    name = names[code] if 0 <= code < len(names) else f"code {code}"
    item = optx.RESULTS._name_to_item.get(name)
    msg = optx.RESULTS[item] if item is not None else ""
    return name, (msg or "The solver converged.")


def _load_mask(mask, shape) -> np.ndarray:
    if mask is None:
        return np.ones(shape[:2], bool)
    if isinstance(mask, str):
        from diffphong._image_io import load_image

        m = load_image(mask).mean(axis=-1) > 0.5
    else:
        m = np.asarray(mask)
        if m.ndim == 3:
            m = m.mean(axis=-1)
        m = m > 0.5 if m.dtype != bool else m
    if m.shape != tuple(shape[:2]):
        raise FitError(f"mask shape {m.shape} does not match the target image {shape[:2]}")
    return m


def _prepare(target, scene: Scene, *, mask, weights, noise, sigma, saturation_aware, clip,
             space, nan_policy, poisson_floor):
    """Validate one target and build its (comparison-space target, weights, saturated)."""
    y = np.asarray(target, dtype=np.float64)
    cam = scene.camera
    want = (cam.height, cam.width, 3)
    if y.shape != want:
        raise FitError(f"target image has shape {y.shape}, but the scene's camera renders "
                       f"{want} (height, width, 3): use a scene with [camera] width = "
                       f"{y.shape[1] if y.ndim > 1 else '?'} and height = {y.shape[0]}, or "
                       f"resize the target")
    m = _load_mask(mask, y.shape)
    bad = ~np.isfinite(y).all(axis=-1)
    if bad.any():
        if nan_policy == "error":
            raise FitError(f"target image has {int(bad.sum())} pixels with NaN or inf "
                           f"values: mask them (nan_policy='mask', --nan mask) or fix the "
                           f"image")
        if nan_policy != "mask":
            raise FitError(f"nan_policy = {nan_policy!r}: must be 'error' or 'mask'")
        m = m & ~bad
        y = np.where(bad[..., None], 0.0, y)
    if noise not in NOISE_MODELS:
        raise FitError(f"noise = {noise!r}: must be one of {', '.join(NOISE_MODELS)}")
    if space not in SPACES:
        raise FitError(f"space = {space!r}: must be one of {', '.join(SPACES)}")
    w = np.ones_like(y)
    if noise == "gaussian" and sigma is not None:
        if not sigma > 0:
            raise FitError(f"sigma = {sigma}: must be > 0")
        w = w / sigma
    elif noise == "poisson":
        w = w / np.sqrt(np.maximum(y, poisson_floor))
    if weights is not None:
        wu = np.asarray(weights, dtype=np.float64)
        if wu.ndim == 2:
            wu = wu[..., None]
        try:
            w = w * np.broadcast_to(wu, y.shape)
        except ValueError:
            raise FitError(f"weights of shape {wu.shape} do not match the target "
                           f"{y.shape}") from None
        if not np.all(np.isfinite(wu) & (wu >= 0)):
            raise FitError("weights must be finite and >= 0")
    w = w * m[..., None]
    sat = y >= clip - 1e-6 if saturation_aware else np.zeros(y.shape, bool)
    if space == "srgb":
        y = srgb_encode(np.clip(y, 0.0, 1.0))
    dt = scene.camera.eye.dtype
    return jnp.asarray(y, dt), jnp.asarray(w, dt), jnp.asarray(sat), int((w > 0).sum())


def _has(scene: Scene, name: str) -> bool:
    return any(s.name == name or s.name.startswith(name + ".")
               for s in available_params(scene))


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


def _setup(targets, scenes, free, *, boxes=None, **prep) -> _Setup:
    if len(targets) != len(scenes):
        raise FitError(f"{len(targets)} targets but {len(scenes)} scenes: give one scene "
                       f"per target")
    if not targets:
        raise FitError("no target image given")
    names = [n.strip() for n in (free.split(",") if isinstance(free, str) else free)]
    names = [n for n in names if n]
    if not names:
        resolve(scenes[0], [])  # raises the empty-free-set error
    boxes = dict(boxes or {})
    specs: list[ParamSpec] = []
    per_scene: list[list[ParamSpec]] = []
    for sc in scenes:
        here = [n for n in names if _has(sc, n)]
        found = resolve(sc, here) if here else []
        mine = {k: v for k, v in boxes.items() if k in {s.name for s in found}}
        found = resolve(sc, here, boxes=mine) if here else []
        per_scene.append(found)
        for s in found:
            if s.name not in [t.name for t in specs]:
                specs.append(s)
    missing = [n for n in names if not any(_has(sc, n) for sc in scenes)]
    if missing:
        resolve(scenes[0], missing)  # raises with the list of valid names
    stray = set(boxes) - {s.name for s in specs}
    if stray:
        raise FitError(f"box given for parameters that are not free: {sorted(stray)}")
    view = ParamView(specs)
    offs = {s.name: (int(a), int(b)) for s, a, b in
            zip(specs, view.offsets[:-1], view.offsets[1:])}
    maps = tuple(tuple((s, *offs[s.name]) for s in found) for found in per_scene)
    theta0 = np.zeros(view.size)
    filled = set()
    for sc, found in zip(scenes, per_scene):
        for s in found:
            if s.name not in filled:
                a, b = offs[s.name]
                theta0[a:b] = np.asarray(s.get(sc), dtype=np.float64)
                filled.add(s.name)
    check_initial(view, theta0)
    ys, ws, sats, n_used = [], [], [], 0
    for t, sc in zip(targets, scenes):
        y, w, sat, n = _prepare(t, sc, **prep)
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
    return _Setup(residual, view, theta0, args, n_used)


def _finish(setup: _Setup, scenes, u_all, codes, steps, losses, res, jac, t_solve, solver,
            starts, scale_cov, rcond) -> FitResult:
    view = setup.view
    best = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf)))
    u_best = u_all[best]
    theta = np.asarray(to_natural(view, jnp.asarray(u_best)), dtype=np.float64)
    comp = view.component_names()
    bases = [s.name for s in view.specs for _ in range(s.size)]
    unc = analyse(jac, res, comp, bases, setup.n_used, rcond=rcond,
                  scale_by_residuals=scale_cov)
    name, msg = _result_message(int(codes[best]))
    fitted_scenes = setup.residual.scenes(jnp.asarray(theta, scenes[0].camera.eye.dtype),
                                          scenes)
    thetas = np.asarray(to_natural(view, jnp.asarray(u_all)), dtype=np.float64)
    spread = None
    if starts > 1:
        spread = {
            "losses": np.asarray(losses, dtype=float).tolist(),
            "best": best,
            "std": view.split(np.nanstd(thetas, axis=0)),
            "min": view.split(np.nanmin(thetas, axis=0)),
            "max": view.split(np.nanmax(thetas, axis=0)),
            "n_at_best": int(np.sum(np.abs(losses - losses[best])
                                    <= 1e-6 * max(abs(float(losses[best])), 1e-30) + 1e-12)),
        }
    loss = float(res @ res)
    return FitResult(
        names=view.names,
        component_names=comp,
        initial=view.split(setup.theta0),
        value=view.split(theta),
        stderr=view.split(unc.stderr),
        covariance=unc.covariance,
        correlation=unc.correlation,
        singular_values=unc.singular_values,
        warnings=unc.warnings,
        identifiable=unc.identifiable,
        status=name,
        message=msg,
        success=name == "successful",
        iterations=int(steps[best]),
        loss=loss,
        rms=float(np.sqrt(loss / max(setup.n_used, 1))),
        residual_variance=unc.residual_variance,
        time_s=t_solve,
        solver=solver,
        starts=spread,
        scenes=list(fitted_scenes),
        n_residuals=setup.n_used,
    )


def _run(targets_b, scenes_b, free, *, solver="lm", starts=1, seed=0, rtol=None, atol=None,
         max_steps=None, learning_rate=0.05, scale_covariance=True, rcond=1e-5, boxes=None,
         mask=None, weights=None, noise="gaussian", sigma=None, saturation_aware=False,
         clip=1.0, space="linear", nan_policy="error", poisson_floor=1e-3) -> list[FitResult]:
    """Shared driver: ``targets_b[k]`` and ``scenes_b[k]`` are the images of batch item k."""
    if solver not in SOLVERS:
        raise FitError(f"solver = {solver!r}: must be one of {', '.join(SOLVERS)}")
    if int(starts) < 1:
        raise FitError(f"starts = {starts}: must be >= 1")
    prep = dict(mask=mask, weights=weights, noise=noise, sigma=sigma,
                saturation_aware=saturation_aware, clip=clip, space=space,
                nan_policy=nan_policy, poisson_floor=poisson_floor)
    setups = [_setup(t, s, free, boxes=boxes, **prep) for t, s in zip(targets_b, scenes_b)]
    s0 = setups[0]
    for st in setups[1:]:
        if st.residual != s0.residual:
            raise FitError("every item of a batch must have the same scene structure and "
                           "free set")
    dtype = scenes_b[0][0].camera.eye.dtype
    d_rtol, d_atol = _default_tols(dtype)
    rtol = d_rtol if rtol is None else rtol
    atol = d_atol if atol is None else atol
    if max_steps is None:
        max_steps = 5000 if solver == "adam" else 256
    opt = make_solver(solver, rtol, atol, learning_rate)
    rng = np.random.default_rng(seed)
    u0 = []
    for st in setups:
        rows = [to_unconstrained(st.view, st.theta0)]
        rows += [to_unconstrained(st.view, random_natural(st.view, st.theta0, rng))
                 for _ in range(int(starts) - 1)]
        u0.append(np.stack(rows))
    u0 = jnp.asarray(np.stack(u0), dtype)
    b = len(setups)
    args = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs) if eqx.is_array(xs[0]) else xs[0],
                                  *[st.args for st in setups])
    t0 = time.perf_counter()
    u_all, codes, steps, losses = _solve(s0.residual, opt, u0, args, int(max_steps))
    jax.block_until_ready(losses)
    losses_np = np.asarray(losses, dtype=np.float64)
    best = np.argmin(np.where(np.isfinite(losses_np), losses_np, np.inf), axis=1)
    u_best = np.asarray(u_all)[np.arange(b), best]
    theta_best = to_natural(s0.view, jnp.asarray(u_best, dtype))
    res, blocks = _jacobian(s0.residual, theta_best, args)
    jac = np.swapaxes(np.concatenate([np.asarray(b) for b in blocks], axis=1), 1, 2)
    elapsed = (time.perf_counter() - t0) / b
    res = np.asarray(res)
    out = []
    for k, st in enumerate(setups):
        out.append(_finish(st, scenes_b[k], np.asarray(u_all[k]), np.asarray(codes[k]),
                           np.asarray(steps[k]), losses_np[k], res[k], jac[k], elapsed,
                           solver, int(starts), scale_covariance, rcond))
    return out


def fit(target, scene: Scene, free: Sequence[str] | str, **options) -> FitResult:
    """Fit the free parameters of ``scene`` so that it renders ``target``.

    ``free``: parameter names or prefixes (SPEC section 8), a list or a comma-separated
    string. Options: ``solver`` (lm | gn | dogleg | bfgs | adam), ``starts``, ``seed``,
    ``rtol``, ``atol``, ``max_steps``, ``learning_rate`` (adam), ``boxes`` ({name: (lo,
    hi)} for unbounded values), ``mask`` (bool (H, W) array or image path), ``weights``,
    ``noise`` (gaussian | poisson | none), ``sigma``, ``saturation_aware``, ``clip``,
    ``space`` (linear | srgb), ``nan_policy`` (error | mask), ``scale_covariance``,
    ``rcond``. Failures to converge come back in ``result.status``; bad input raises
    :class:`FitError`.
    """
    return _run([[target]], [[scene]], free, **options)[0]


def fit_multi(targets: Sequence, scenes: Sequence[Scene], free, **options) -> FitResult:
    """One fit over several images, each with its own scene; a free parameter name that
    appears in several scenes is one shared parameter."""
    return _run([list(targets)], [list(scenes)], free, **options)[0]


def fit_batch(targets, scene: Scene | Sequence[Scene], free, **options) -> list[FitResult]:
    """Independent fits of a batch of targets ``(B, H, W, 3)`` in one vmapped solve.

    ``scene`` is the initial scene of every item, or one scene per item (same structure).
    """
    targets = list(targets)
    scenes = list(scene) if isinstance(scene, list | tuple) else [scene] * len(targets)
    if len(scenes) != len(targets):
        raise FitError(f"{len(targets)} targets but {len(scenes)} scenes")
    return _run([[t] for t in targets], [[s] for s in scenes], free, **options)
