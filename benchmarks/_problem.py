"""The fitting problem shared by the accuracy, efficiency and throughput sections.

One fixed scene structure (so every solver compiles once): the demo's red sphere over a
green floor under one point light, with the demo's 13 free parameters (``ka``, ``kd``,
``ks`` as RGB, the shininess ``alpha`` and the light position). Random problems draw the
true values of those parameters; the start of each fit is the truth perturbed by a
uniform factor in ``[1 - spread, 1 + spread]`` per component (the demo's "30 % off").

Noise is additive Gaussian with ``sigma = level * signal``, where ``signal`` is the mean
clean value over the pixels the objects cover (the background is black and carries no
signal; see :func:`signal_level`). Targets are left unclipped, so the noise model is
exactly Gaussian.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
import fitting
from diffphong._compile import jit
from diffphong._demo import FREE

#: The free parameters (SPEC section 8 names), the demo's.
FREE_NAMES: tuple[str, ...] = tuple(FREE)
#: Short group names, one per entry of ``FREE_NAMES``.
GROUPS: tuple[str, ...] = tuple(name.rsplit(".", 1)[-1] for name in FREE_NAMES)


def truth_scene(size: int, dtype=None) -> dp.Scene:
    """The demo scene (sphere over a plane, one point light) at ``size`` x ``size``."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    cam = dp.Camera([0, 1.5, 5], [0, 0.5, 0], [0, 1, 0], 45, size, size)
    mats = dp.Materials(
        ka=[[0.12, 0.1, 0.1], [0.1] * 3],
        kd=[[0.7, 0.2, 0.2], [0.3, 0.6, 0.3]],
        ks=[[0.5] * 3, [0.1] * 3],
        alpha=[32.0, 8.0],
        ke=0.0,
        names=("red", "floor"),
    )
    lights = dp.Lights(("point",), position=[[3.0, 4.0, 3.0]], ambient=0.1, diffuse=20.0,
                       specular=20.0)
    scene = dp.Scene(cam, mats, dp.Spheres([[0, 0.5, 0]], [1.0], [0]),
                     dp.Planes([[0, 1, 0, 0.5]], [1]), lights,
                     dp.RenderOptions(global_ambient=0.05))
    return scene.astype(dtype)


def view_of(scene: dp.Scene, free=FREE_NAMES) -> fitting.ParamView:
    return fitting.ParamView(fitting.resolve(scene, list(free)))


def random_truths(view: fitting.ParamView, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, p)`` random true parameter vectors (natural units) in plausible ranges."""
    parts = {
        "ka": lambda: rng.uniform(0.05, 0.2, (n, 3)),
        "kd": lambda: rng.uniform(0.2, 0.8, (n, 3)),
        "ks": lambda: rng.uniform(0.2, 0.6, (n, 3)),
        "alpha": lambda: np.exp(rng.uniform(np.log(8.0), np.log(64.0), (n, 1))),
        "position": lambda: np.array([3.0, 4.0, 3.0]) + rng.uniform(-1.0, 1.0, (n, 3)),
    }
    return np.concatenate([parts[s.name.rsplit(".", 1)[-1]]() for s in view.specs], axis=1)


def perturb(view: fitting.ParamView, theta: np.ndarray, spread: float,
            rng: np.random.Generator) -> np.ndarray:
    """``theta`` times a uniform factor in ``[1 - spread, 1 + spread]``, kept in bounds."""
    out = np.asarray(theta, np.float64) * rng.uniform(1 - spread, 1 + spread, np.shape(theta))
    for spec, sl in view.slices():
        if spec.bound.kind == "unit":
            out[..., sl] = np.clip(out[..., sl], 0.01, 0.99)
    return out


def inject(view: fitting.ParamView, scene: dp.Scene, theta) -> dp.Scene:
    return view.inject(scene, jnp.asarray(theta, scene.camera.eye.dtype))


def signal_level(clean: np.ndarray) -> float:
    """Mean clean value over the pixels the objects cover: those that are not black (the
    background is black, and every covered pixel gets ``ka * global_ambient > 0``)."""
    clean = np.asarray(clean)
    covered = np.any(clean > 0, axis=-1)
    return float(np.mean(clean[covered])) if covered.any() else 0.0


def noisy(clean: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    clean = np.asarray(clean, np.float64)
    return clean + rng.normal(0.0, sigma, clean.shape) if sigma > 0 else clean.copy()


#: Relative errors are capped here, so that diverged fits (inf, nan) stay in the statistics
#: as very large errors.
ERROR_CAP = 1e6


def group_errors(view: fitting.ParamView, fitted: np.ndarray, truth: np.ndarray) -> dict:
    """Relative error ``|fitted - truth| / |truth|`` (Euclidean over a group's components)
    of each parameter group, at most :data:`ERROR_CAP`; ``fitted`` and ``truth`` are
    ``(..., p)``."""
    fitted, truth = np.asarray(fitted, np.float64), np.asarray(truth, np.float64)
    out = {}
    with np.errstate(over="ignore", invalid="ignore"):
        for (spec, sl), group in zip(view.slices(), GROUPS):
            err = (np.linalg.norm(fitted[..., sl] - truth[..., sl], axis=-1)
                   / np.linalg.norm(truth[..., sl], axis=-1))
            out[group] = np.where(np.isfinite(err), np.minimum(err, ERROR_CAP), ERROR_CAP)
    return out


# ----------------------------------------------------------------------------- Cramér-Rao


def render_jacobian(scene: dp.Scene, free) -> tuple[np.ndarray, list[str]]:
    """Jacobian ``(n_pixels * 3, p)`` of the rendered image (the unweighted residual) with
    respect to the free parameters in natural units, at ``scene``; and component names."""
    view = fitting.ParamView(fitting.resolve(scene, list(free)))
    theta = view.extract(scene)
    jac = jit(jax.jacfwd(lambda t: dp.render(view.inject(scene, t)).ravel()))(theta)
    return np.asarray(jac, np.float64), view.component_names()


def crb_from_jacobian(jac: np.ndarray, sigma: float) -> np.ndarray:
    """Cramér-Rao bound of each parameter, ``sqrt(diag((J^T J / sigma^2)^-1))``, for
    i.i.d. Gaussian noise of standard deviation ``sigma`` on every residual."""
    jac = np.asarray(jac, np.float64)
    fisher = jac.T @ jac / sigma**2
    return np.sqrt(np.diag(np.linalg.inv(fisher)))


def cramer_rao(scene: dp.Scene, free, sigma: float) -> tuple[np.ndarray, list[str]]:
    """Cramér-Rao bounds of the ``free`` parameters of ``scene`` (at its values, the truth)
    under Gaussian noise ``sigma`` per pixel and channel; and the component names."""
    jac, names = render_jacobian(scene, free)
    return crb_from_jacobian(jac, sigma), names
