"""Tests of the fitting package: recovery, uncertainties, identifiability, robust modes.

Every expectation here is derived, not recorded: noise-free targets must be recovered to
the solver tolerance, standard errors must match the spread of repeated noisy fits, and
degenerate free sets must be reported as such. Runtime is dominated by compilation (one
program per scene structure, free set, solver and option set), so the tests share one
scene structure (the SPEC section 6 scene at 32 x 32, ``scene_a``) and a few free sets.
"""

from __future__ import annotations

import functools
import json
import math
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
import fitting
from fitting import FitError
from tests import helpers

W = H = 32
MATERIAL = ["materials.red.ka", "materials.red.kd", "materials.red.ks", "materials.red.alpha"]
POSITION = ["lights.0.position"]
AMBIENT = ["lights.0.ambient"]
SPOT = ["lights.0.direction"]
KD = ["materials.red.kd"]
RECOVERY_RTOL = 1e-4


# ----------------------------------------------------------------------------- helpers


def render(scene) -> np.ndarray:
    return np.asarray(dp.render(scene))


def theta_of(scene, names) -> np.ndarray:
    return np.asarray(fitting.ParamView(fitting.resolve(scene, names)).extract(scene))


def perturbed(scene, names, seed=0, lo=0.2, hi=0.5, unit_max=0.95):
    """``scene`` with the free values ``names`` moved by 20-50 % (random sign, seeded).

    Values bounded in [0, 1] are moved downwards where an upward move would leave
    ``(0, unit_max]``.
    """
    specs = fitting.resolve(scene, names)
    view = fitting.ParamView(specs)
    theta = np.asarray(view.extract(scene), dtype=np.float64)
    rng = np.random.default_rng(seed)
    mag = rng.uniform(lo, hi, theta.size)
    sign = rng.choice([-1.0, 1.0], theta.size)
    for spec, sl in view.slices():
        if spec.bound.kind == "unit":
            up = theta[sl] * (1 + mag[sl]) > unit_max
            sign[sl] = np.where(up, -1.0, sign[sl])
    return view.inject(scene, jnp.asarray(theta * (1 + sign * mag)))


def flat(values: dict, names) -> np.ndarray:
    return np.concatenate([np.ravel(values[n]) for n in names])


def rel_err(result, truth_scene, names) -> float:
    truth = theta_of(truth_scene, names)
    got = flat(result.value, names)
    return float(np.max(np.abs(got - truth) / np.abs(truth)))


ROUNDING = ("the residuals are at the rounding level of the target's values (RMS {rms}, "
            "within 64 {dtype} epsilons of them): the target looks noise-free, and the "
            "standard errors, scaled by the residual variance, measure rounding, not noise; "
            "give sigma (the noise level) for errors in noise units")


def only_rounding(result, count: int = 1) -> bool:
    """Whether ``result``'s first of ``count`` warnings is the one a fit of a noise-free
    target gets (its RMS residual, from the loss here, within 64 epsilons of the target's
    values), and the only one with ``count = 1``."""
    rms = f"{math.sqrt(result.loss / result.n_residuals):.3g}"
    dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    return (len(result.warnings) == count
            and result.warnings[0] == ROUNDING.format(rms=rms, dtype=dtype))


def with_leaves(scene, **changes):
    """``scene`` with leaves replaced: ``with_leaves(s, **{"lights.position": arr})``."""
    for path, value in changes.items():
        a, b = path.split(".")

        def get(s, a=a, b=b):
            return getattr(getattr(s, a), b)

        old = get(scene)
        scene = eqx.tree_at(get, scene, jnp.asarray(value, old.dtype).reshape(old.shape))
    return scene


def light0(scene, field, value):
    """``scene`` with row 0 (light 0) of ``Lights.<field>`` set to ``value``."""
    old = getattr(scene.lights, field)
    return with_leaves(scene, **{f"lights.{field}": old.at[0].set(jnp.asarray(value))})


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scene_a():
    """The SPEC section 6 scene (red sphere, floor, point + directional light), 32 x 32."""
    return helpers.example_scene(width=W, height=H)


@pytest.fixture(scope="module")
def target_a(scene_a):
    return render(scene_a)


@pytest.fixture(scope="module")
def spot_scene():
    """Sphere over a floor lit by one spot light whose cone edge (smooth = 8 degrees) and
    falloff both fall inside the image, so that the spot direction has gradients."""
    cam = dp.Camera([0, 1.5, 5], [0, 0.5, 0], [0, 1, 0], 45, W, H)
    mats = dp.Materials(ka=0.1, kd=[[0.7, 0.2, 0.2], [0.3, 0.6, 0.3]], ks=[[0.5] * 3, [0.1] * 3],
                        alpha=[32, 8], ke=0.0, names=("red", "floor"))
    lights = dp.Lights(("spot",), position=[[0.5, 4.0, 2.0]], direction=[[-0.3, -1.0, -0.5]],
                       ambient=0.05, diffuse=25.0, specular=15.0, cutoff=[28.0],
                       exponent=[3.0], smooth=[8.0])
    return dp.Scene(cam, mats, dp.Spheres([[0, 0.5, 0]], [1.0], [0]),
                    dp.Planes([[0, 1, 0, 0.5]], [1]), lights,
                    dp.RenderOptions(global_ambient=0.05))


GROUPS = {
    "materials": MATERIAL,
    "point_position": POSITION,
    "light_ambient": AMBIENT,
    "spot_direction": SPOT,
}


@pytest.fixture(scope="module")
def material_fit(scene_a, target_a):
    """The reference LM fit of the red material (reused by several tests)."""
    return fitting.fit(target_a, perturbed(scene_a, MATERIAL), MATERIAL, solver="lm")


# ----------------------------------------------------------------------------- recovery


@pytest.mark.parametrize("solver", ["lm", "gn", "dogleg"])
@pytest.mark.parametrize("group", list(GROUPS))
def test_noise_free_recovery(group, solver, scene_a, target_a, spot_scene, material_fit):
    """Every Gauss-Newton-family solver (SOLVERS, --solver) recovers a noise-free truth to
    the solver tolerance, with a loss at rounding level and no warnings. (The spot
    direction's length is a gauge, so J^T J is singular: dogleg's Cholesky solve of the
    normal equations had given NaN and stopped the fit at its start, "singular"; it
    solves them by SVD now, as GN does.)"""
    names = GROUPS[group]
    truth = spot_scene if group == "spot_direction" else scene_a
    target = render(truth) if group == "spot_direction" else target_a
    if group == "materials" and solver == "lm":
        res = material_fit
    else:
        res = fitting.fit(target, perturbed(truth, names, seed=1), names, solver=solver)
    assert res.success, (res.status, res.message)
    assert res.loss < 1e-16
    if group == "spot_direction":
        # The spot factor sees only direction / |direction|: the length is a gauge, so
        # compare unit vectors; it is held in the uncertainty (no warning about it).
        got = res.value["lights.0.direction"]
        want = np.asarray(truth.lights.direction[0])
        assert np.allclose(got / np.linalg.norm(got), want / np.linalg.norm(want), atol=1e-6)
        assert np.allclose(res.scale_free["lights.0.direction"]["unit"],
                           want / np.linalg.norm(want), atol=1e-6)
        assert res.identifiable and only_rounding(res)
        assert np.all(np.isfinite(res.stderr["lights.0.direction"]))
    else:
        assert rel_err(res, truth, names) < RECOVERY_RTOL
        assert res.identifiable and only_rounding(res)
        assert all(np.all(np.isfinite(res.stderr[n])) for n in names)


@pytest.mark.parametrize("solver,tol", [("bfgs", 1e-6), ("adam", 1e-5)])
def test_minimisers_reach_the_least_squares_optimum(solver, tol, scene_a, target_a):
    # Noise-free target: the optimum is the truth, which LM and GN reach to ~1e-12 (above);
    # the minimisers work on the summed loss (no Jacobian), so a looser tolerance.
    res = fitting.fit(target_a, perturbed(scene_a, KD, seed=2), KD, solver=solver)
    assert rel_err(res, scene_a, KD) < tol
    assert res.loss < 1e-6


def test_recovery_from_an_independent_numpy_render():
    """Target computed here in numpy from SPEC sections 1 and 4, not by diffphong.render."""
    w, h, fov = 36, 28, 60.0
    eye, look, up = np.array([0.0, 3.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, -1.0])
    light_p = np.array([0.6, 2.0, 0.4])
    la, ld, ls = 0.1, np.array([3.0, 3.0, 2.5]), 3.0
    ga = 0.05
    ka, kd, ks, alpha = 0.1, np.array([0.6, 0.4, 0.2]), np.array([0.5, 0.45, 0.4]), 20.0

    # SPEC section 1: per-pixel primary rays.
    nrm = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    f = nrm(look - eye)
    r = nrm(np.cross(f, up))
    u = np.cross(r, f)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    tan_half = np.tan(np.deg2rad(fov) / 2)
    x = (2 * jj / w - 1) * tan_half * w / h
    y = (1 - 2 * ii / h) * tan_half
    d = nrm(x[..., None] * r + y[..., None] * u + f)
    # Plane y = 0 (equation [0, 1, 0, 0]); every ray looks down onto it.
    t = -eye[1] / d[..., 1]
    p = eye + t[..., None] * d
    n = np.broadcast_to([0.0, 1.0, 0.0], p.shape)  # already faces the viewer
    v = nrm(eye - p)
    to_l = light_p - p
    q = np.linalg.norm(to_l, axis=-1, keepdims=True)
    l = to_l / q
    att = 1.0 / q**2  # attenuation [0, 0, 1]
    ln = np.sum(l * n, axis=-1, keepdims=True)
    refl = 2 * ln * n - l
    rv = np.sum(refl * v, axis=-1, keepdims=True)
    spec = np.where(ln > 0, np.maximum(rv, 0.0) ** alpha, 0.0)
    img = ka * ga + ka * la + att * (kd * ld * np.maximum(ln, 0.0) + ks * ls * spec)
    assert img.max() < 1.0  # no clamping needed
    target = np.clip(img, 0.0, 1.0)

    truth = dp.Scene(
        dp.Camera(eye, look, up, fov, w, h),
        dp.Materials(ka=ka, kd=[kd], ks=[ks], alpha=[alpha], ke=0.0, names=("plane",)),
        dp.Spheres([], [], []),
        dp.Planes([[0, 1, 0, 0]], [0]),
        dp.Lights(("point",), position=[light_p], ambient=la, diffuse=[ld], specular=ls),
        dp.RenderOptions(global_ambient=ga),
    )
    names = ["materials.plane.kd", "materials.plane.ks", "materials.plane.alpha"]
    res = fitting.fit(target, perturbed(truth, names, seed=3), names)
    assert res.success, res.status
    want = np.concatenate([kd, ks, [alpha]])
    assert np.max(np.abs(flat(res.value, names) - want) / want) < RECOVERY_RTOL


# ----------------------------------------------------------------------------- noise


SIGMA = 0.01
N_DRAWS = 24


@pytest.fixture(scope="module")
def noise_study(scene_a, target_a):
    """``N_DRAWS`` Gaussian noise draws of known sigma on the same target, one batch fit."""
    rng = np.random.default_rng(12345)
    noisy = target_a[None] + SIGMA * rng.standard_normal((N_DRAWS,) + target_a.shape)
    start = perturbed(scene_a, MATERIAL)
    results = fitting.fit_batch(noisy, start, MATERIAL, sigma=SIGMA, scale_covariance=False)
    return noisy, start, results


def test_standard_errors_match_the_empirical_spread(noise_study, scene_a):
    _, _, results = noise_study
    assert len(results) == N_DRAWS and all(r.success for r in results)
    values = np.stack([flat(r.value, MATERIAL) for r in results])
    stderrs = np.stack([flat(r.stderr, MATERIAL) for r in results])
    truth = theta_of(scene_a, MATERIAL)
    # For n Gaussian draws the sample std has relative standard deviation ~ 1/sqrt(2(n-1)):
    # the ratio empirical std / reported stderr must lie within 3 of those of 1.
    ratio = values.std(axis=0, ddof=1) / stderrs.mean(axis=0)
    half_width = 3.0 / np.sqrt(2 * (N_DRAWS - 1))
    assert np.all(np.abs(ratio - 1.0) < half_width), ratio
    # Each fit lies within 4 of its own standard errors of the truth.
    z = (values - truth) / stderrs
    assert np.all(np.abs(z) < 4.0), np.abs(z).max()
    # With weights 1/sigma the residual variance is ~ 1 at the solution.
    assert all(abs(r.loss / (r.n_residuals - truth.size) - 1) < 0.1 for r in results)


def test_batch_fit_equals_individual_fits(noise_study):
    noisy, start, batch = noise_study
    for k in (0, 7):
        single = fitting.fit(noisy[k], start, MATERIAL, sigma=SIGMA, scale_covariance=False)
        a, b = flat(single.value, MATERIAL), flat(batch[k].value, MATERIAL)
        assert np.allclose(a, b, rtol=1e-6, atol=1e-9)
        sa, sb = flat(single.stderr, MATERIAL), flat(batch[k].stderr, MATERIAL)
        assert np.allclose(sa, sb, rtol=1e-5)


def test_batch_fit_takes_one_weight_array_per_item(noise_study):
    noisy, start, batch = noise_study
    # Item 1 weighted 3 / sigma: the same values, standard errors a third of item 0's.
    w = [np.full(noisy[0].shape, 1 / SIGMA), np.full(noisy[0].shape, 3 / SIGMA)]
    res = fitting.fit_batch(noisy[:2], start, MATERIAL, weights=w, scale_covariance=False)
    for k in (0, 1):
        assert np.allclose(flat(res[k].value, MATERIAL), flat(batch[k].value, MATERIAL),
                           rtol=1e-5, atol=1e-8)
        assert np.allclose(flat(res[k].stderr, MATERIAL) * (1 + 2 * k),
                           flat(batch[k].stderr, MATERIAL), rtol=1e-4)
    with pytest.raises(FitError, match="3 weight arrays for a batch of 2"):
        fitting.fit_batch(noisy[:2], start, MATERIAL, weights=w + w[:1])
    # an item that cannot be fitted is named (a review)
    with pytest.raises(FitError, match="^item 1 of the batch: every pixel is masked out"):
        fitting.fit_batch(noisy[:2], start, MATERIAL, weights=[w[0], 0 * w[1]])


def test_batch_items_draw_the_starts_of_their_own_fits():
    """fit_batch's item k is fit(targets[k], scene, seed=seed) with several starts too:
    each item draws its random starts from its own generator of ``seed``. (One generator
    for the whole batch had drawn item 1's starts after item 0's, so that an item's
    starts, their spread and ``n_at_best``, and on a problem with several minima its fit,
    depended on where it stood in the batch.)"""
    scene = helpers.example_scene(width=12, height=12)
    rng = np.random.default_rng(3)
    clean = render(scene)
    ya, yb = (clean + 0.01 * rng.standard_normal(clean.shape) for _ in range(2))
    start = perturbed(scene, KD)
    # one step: the starts end apart, where they began shows
    kw = dict(starts=3, seed=5, max_steps=1)
    single = fitting.fit(yb, start, KD, **kw)
    for batch, k in ((fitting.fit_batch([ya, yb], start, KD, **kw), 1),
                     (fitting.fit_batch([yb, ya], start, KD, **kw), 0)):
        got = batch[k].starts
        # the same starts end at the same values, whatever the item's place
        assert got["max"]["materials.red.kd"][0] - got["min"]["materials.red.kd"][0] > 0.01
        for key in ("min", "max"):
            np.testing.assert_allclose(got[key]["materials.red.kd"],
                                       single.starts[key]["materials.red.kd"],
                                       rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(got["losses"], single.starts["losses"], rtol=1e-5)


def test_batch_fit_takes_a_stacked_scene(noise_study, scene_a):
    """A stacked batch (``Dataset.load_batch``'s scene) starts item i from its scene i; it
    had reached NumPy's broadcasting ("could not broadcast input array from shape (12,)
    into shape (3,)"), and ``dp.render`` and ``fitting.fit`` JAX's."""
    from data_synth import stack_scenes

    noisy, start, batch = noise_study
    other = perturbed(scene_a, MATERIAL, seed=1)
    kw = dict(sigma=SIGMA, scale_covariance=False)
    res = fitting.fit_batch(noisy[:2], stack_scenes([start, other]), MATERIAL, **kw)
    for r, s in zip(res, (start, other)):
        np.testing.assert_array_equal(flat(r.initial, MATERIAL), theta_of(s, MATERIAL))
    assert not np.array_equal(theta_of(start, MATERIAL), theta_of(other, MATERIAL))
    np.testing.assert_allclose(flat(res[0].value, MATERIAL), flat(batch[0].value, MATERIAL),
                               rtol=1e-6, atol=1e-9)
    assert res[1].success
    stacked = stack_scenes([start, other, start])
    said = ("is a stacked batch of 3 scenes (its camera.eye has shape (3, 3), not (3,)): take "
            "one with data_synth.index_scene(scene, i), or map over them with eqx.filter_vmap")
    with pytest.raises(ValueError, match=re.escape("scene " + said)):
        dp.render(stacked)
    with pytest.raises(FitError, match=re.escape(
            "the initial scene is a stacked batch of 3 scenes (its camera.eye has shape (3, 3), "
            "not (3,)): fitting.fit_batch fits one target per scene of it")):
        fitting.fit(noisy[0], stacked, MATERIAL)
    with pytest.raises(FitError, match="2 targets but 3 scenes"):
        fitting.fit_batch(noisy[:2], stacked, MATERIAL)


def shot_variance(mu):
    """Shot and read noise: variance ``mu / 300 + 0.002^2`` (a function of the model)."""
    return np.maximum(mu, 0.0) / 300.0 + 0.002**2


def test_variance_weights_come_from_the_model(scene_a, target_a):
    """Option ``variance``: the fit ends at its own fixed point, where the weights are
    ``1 / sqrt(variance)`` of its own prediction (the score equations of the Gaussian
    likelihood with the model's variance): a fit with those weights held fixed ends there
    too, with the same (absolute) standard errors. Weights from the noisy observations
    end elsewhere (ka 5 standard errors away here)."""
    rng = np.random.default_rng(7)
    noisy = target_a + np.sqrt(shot_variance(target_a)) * rng.standard_normal(target_a.shape)
    start = perturbed(scene_a, MATERIAL)
    res = fitting.fit(noisy, start, MATERIAL, variance=shot_variance)
    assert res.success
    w = 1.0 / np.sqrt(shot_variance(render(res.scene)))
    held = fitting.fit(noisy, start, MATERIAL, weights=w, scale_covariance=False)
    se = flat(held.stderr, MATERIAL)
    assert np.all(np.abs(flat(res.value, MATERIAL) - flat(held.value, MATERIAL)) < 1e-3 * se)
    np.testing.assert_allclose(flat(res.stderr, MATERIAL), se, rtol=1e-3)
    plug_in = fitting.fit(noisy, start, MATERIAL, weights=1 / np.sqrt(shot_variance(noisy)),
                          scale_covariance=False)
    assert np.max(np.abs(flat(plug_in.value, MATERIAL) - flat(held.value, MATERIAL)) / se) > 1
    # A profile holds the weights at the fit's predictions: the profile of ``held``.
    kd_g = "materials.red.kd[g]"
    got = fitting.profile(noisy, start, MATERIAL, [kd_g], result=res, variance=shot_variance)
    want = fitting.profile(noisy, start, MATERIAL, [kd_g], result=held, weights=w,
                           scale_covariance=False)
    np.testing.assert_allclose([got[kd_g].lower, got[kd_g].upper],
                               [want[kd_g].lower, want[kd_g].upper], rtol=1e-6)
    # Noise twice the variance's, errors scaled by chi^2 / dof (~4): the profile too (it
    # had been profiled in absolute units: an interval 2x too narrow, a review).
    loud = target_a + 2 * (noisy - target_a)
    res4 = fitting.fit(loud, start, MATERIAL, variance=shot_variance, scale_covariance=True)
    w4 = 1.0 / np.sqrt(shot_variance(render(res4.scene)))
    held4 = fitting.fit(loud, start, MATERIAL, weights=w4, scale_covariance=True)
    assert 3 < held4.residual_variance < 5
    got = fitting.profile(loud, start, MATERIAL, [kd_g], result=res4, variance=shot_variance,
                          scale_covariance=True)[kd_g]
    want = fitting.profile(loud, start, MATERIAL, [kd_g], result=held4, weights=w4,
                           scale_covariance=True)[kd_g]
    np.testing.assert_allclose([got.lower, got.upper, got.threshold],
                               [want.lower, want.upper, want.threshold], rtol=1e-6)
    assert got.threshold > 3.8414588206941  # F(1, dof)'s 95 % quantile, not chi^2_1's
    # A list gives one function per target (fit_multi, fit_batch), as weights do.
    both = fitting.fit_multi([noisy, noisy], [start, start], MATERIAL,
                             variance=[shot_variance, lambda mu: 4 * shot_variance(mu)])
    # (the second image's weights are half the first's: 1.25x the information of one)
    np.testing.assert_allclose(flat(both.value, MATERIAL), flat(res.value, MATERIAL),
                               rtol=1e-4)
    np.testing.assert_allclose(flat(both.stderr, MATERIAL) * np.sqrt(1.25),
                               flat(res.stderr, MATERIAL), rtol=0.01)


def test_variance_is_not_asked_where_nothing_is_fitted(scene_a, target_a):
    """Masked values (and values of weight 0) are not given to the variance's checks: a
    variance undefined below 0 had failed on masked negative values (a review)."""
    y = target_a + 0.01
    y[:, :4] = -1.0
    mask = np.ones(y.shape[:2], bool)
    mask[:, :4] = False
    w = np.ones(y.shape)
    w[:, 4:8] = 0.0
    y[:, 4:8] = -1.0
    res = fitting.fit(y, scene_a, KD, mask=mask, weights=w,
                      variance=lambda mu: np.where(mu >= 0, mu / 300 + 1e-6, np.nan))
    assert res.success and res.n_residuals == 32 * 24 * 3


def test_noise_free_starts_at_the_minimum_are_counted(scene_a, target_a):
    """Every start that reaches a noise-free fit's zero loss is at the best minimum (a
    review: with an absolute floor of 1e-30 only the best of losses 0 to 1.6e-29 was)."""
    res = fitting.fit(target_a, scene_a, KD + POSITION, starts=6, seed=1)
    losses = np.array(res.starts["losses"])
    assert res.starts["n_at_best"] == int(np.sum(losses < 1e-20)) >= 2, losses


def test_variance_option_errors(scene_a, target_a):
    cases = [
        (dict(variance=0.01), "variance = 0.01: must be a function of the predicted linear "
         "values (H, W, 3) giving their noise variance, or a list of them, one per target"),
        (dict(variance=shot_variance, sigma=0.1),
         "variance gives the noise model: it does not go with sigma = 0.1"),
        (dict(variance=shot_variance, noise="poisson"),
         "variance gives the noise model: it does not go with noise = 'poisson'"),
        (dict(variance=shot_variance, space="srgb"), "variance gives the noise of linear "
         "values: it does not go with space = 'srgb' (whose residuals are sRGB-encoded)"),
        # (an unknown space had been called sRGB-encoded)
        (dict(variance=shot_variance, space="log"), "space = 'log': must be one of linear, "
         "srgb"),
        (dict(variance=lambda mu: mu[..., 0]), "variance returned an array of shape (32, 32) "
         "for values of shape (32, 32, 3): it must give one variance per value"),
        (dict(variance=lambda mu: mu - mu), "variance returned 3072 value(s) that are not "
         "finite and > 0 (the first 0.0, at the value "),
        (dict(variance=[shot_variance] * 2), "2 variance functions for 1 target:"),
    ]
    # (the shape as given: it had been named (10, 10, 1))
    cases.append((dict(weights=np.ones((10, 10))),
                  "weights of shape (10, 10) do not match the target (32, 32, 3)"))
    for options, message in cases:
        with pytest.raises(FitError, match=re.escape(message)):
            fitting.fit(target_a, scene_a, KD, **options)


def test_subnormal_weights_are_masked_values(scene_a, target_a):
    """float32 weights below its smallest normal number are 0 in the solve (XLA:CPU
    flushes them): they are not residuals either. Weighted 1e-40 outside the left half,
    a fit had counted 3072 residuals where its masked twin counts 32 x 16 x 3 = 1536."""
    scene = scene_a.astype(jnp.float32)
    w = np.ones(target_a.shape)
    w[:, W // 2:] = 1e-40
    mask = np.zeros(target_a.shape[:2], bool)
    mask[:, : W // 2] = True
    noisy = target_a + 0.01 * np.random.default_rng(3).standard_normal(target_a.shape)
    weighted = fitting.fit(noisy.astype(np.float32), scene, KD, weights=w)
    masked = fitting.fit(noisy.astype(np.float32), scene, KD, mask=mask)
    assert weighted.n_residuals == masked.n_residuals == 32 * 16 * 3
    np.testing.assert_allclose(flat(weighted.stderr, KD), flat(masked.stderr, KD), rtol=1e-5)


def test_starts_at_the_best_loss_are_counted_alike_in_float32():
    """``starts["n_at_best"]`` counts the starts that reached the best minimum. In float32
    the loss carries rounding noise of ~1e-2 chi^2 units at sigma 1e-3, far above 1e-6 of
    the loss, and starts at the same minimum had not been counted (3 of float64's 4 in an
    audit's fit). Whatever the type, the count is float64's."""
    scene = helpers.example_scene(width=48, height=36)
    clean = render(scene)
    noisy = clean + 1e-3 * np.random.default_rng(0).standard_normal(clean.shape)
    free = KD + POSITION
    counts = [fitting.fit(noisy, scene.astype(dt), free, starts=8, seed=1, sigma=1e-3)
              .starts["n_at_best"] for dt in (jnp.float32, jnp.float64)]
    assert counts[0] == counts[1] >= 2, counts


def test_float32_report_values_in_short_decimals(scene_a, target_a, tmp_path):
    """A float32 fit's report and fitted scene file write its values as float32 numbers
    in their shortest decimal forms: kd's initial 0.2 had been 0.20000000298023224."""
    scene = scene_a.astype(jnp.float32)
    res = fitting.fit(target_a.astype(np.float32), scene, KD, max_steps=1)
    row = res.to_dict()["parameters"]["materials.red.kd"]
    assert row["initial"] == [0.7, 0.2, 0.2]  # the example scene's kd, as written in it
    assert np.float32(row["value"]).tobytes() == np.float32(res.value[KD[0]]).tobytes()
    assert all(len(repr(v)) <= 12 for v in row["value"])  # at most 9 digits, 0. and e-x
    res.save_scene(tmp_path / "fit.toml")
    assert "kd = [0.3, 0.6, 0.3]\n" in (tmp_path / "fit.toml").read_text()  # the floor's


def test_vmapped_batch_equals_mapped_batch(noise_study):
    # "map" (lax.map, the CPU default) and "vmap" (lock step) solve the same problems.
    noisy, start, mapped = noise_study
    kw = dict(sigma=SIGMA, scale_covariance=False)
    vmapped = fitting.fit_batch(noisy[:3], start, MATERIAL, batch="vmap", **kw)
    for a, b in zip(vmapped, mapped[:3]):
        assert a.success
        assert np.allclose(flat(a.value, MATERIAL), flat(b.value, MATERIAL), rtol=1e-6,
                           atol=1e-9)
    with pytest.raises(fitting.FitError, match="batch = 'lockstep'"):
        fitting.fit_batch(noisy[:2], start, MATERIAL, batch="lockstep", **kw)


def rosenbrock(y, args):
    """Rosenbrock's function as two residuals; least squares minimum at (1, 1)."""
    return (10.0 * (y[1] - y[0] ** 2), 1.0 - y[0])


@pytest.mark.parametrize("y0", [(-1.2, 1.0), (3.0, -2.0), (-4.0, 10.0)])
def test_levenberg_marquardt_takes_optimistix_lm_iterates(y0):
    # fitting's LM changes only where the Jacobian is evaluated (at accepted points) and
    # how the predicted reduction is computed, not the iteration: on Rosenbrock's function
    # as least squares, where trial steps are rejected, it must sit after every k steps
    # where optx.LevenbergMarquardt (normal-equation steps, same trust region) does after
    # k + 1 (optimistix's first step only evaluates the start; ours does that in init).
    import lineax as lx
    import optimistix as optx

    from fitting._fit import LevenbergMarquardt

    ref = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12, linear_solver=lx.Normal(lx.Cholesky()))
    # optimistix's start, its damping lam * I and its trust-region rule
    ours = LevenbergMarquardt(rtol=1e-10, atol=1e-12, initial_damping=1.0, scaling="identity",
                              high_cutoff=0.99)
    y0 = jnp.asarray(y0)
    rejected = 0
    for k in (3, 8, 20, 200):
        a = optx.least_squares(rosenbrock, ref, y0, None, max_steps=k + 1, throw=False)
        b = optx.least_squares(rosenbrock, ours, y0, None, max_steps=k, throw=False)
        rejected = int(a.state.num_steps - a.state.num_accepted_steps)
        assert np.allclose(np.asarray(b.value), np.asarray(a.value), rtol=1e-12, atol=1e-12)
    assert rejected >= 1  # the comparison covered rejected steps
    # ... and both reach the minimum at (1, 1).
    assert np.allclose(np.asarray(b.value), [1.0, 1.0], atol=1e-6)


def test_lm_iterates_do_not_depend_on_the_scale_of_the_residuals(scene_a, target_a):
    # With the initial damping relative to J^T J (the default), residuals scaled by c
    # (sigma 1 -> 1/c) scale J^T J, J^T r and the damping by c^2: the same steps. With
    # optimistix's absolute initial damping they differ (checked, so the test has teeth).
    # The step cap is traced: one compiled solve per LM configuration.
    import optimistix as optx

    from fitting._bounds import to_unconstrained
    from fitting._fit import LevenbergMarquardt, _setup, step_capped

    start = perturbed(scene_a, MATERIAL)

    @eqx.filter_jit
    def solve(residual, lm, u, args):
        return optx.least_squares(residual, lm, u, args, max_steps=8, throw=False).value

    def after(k, sigma, **kw):
        st = _setup([target_a], [start], MATERIAL, mask=None, weights=None,
                    noise="gaussian", sigma=sigma, saturation_aware=False, clip=1.0,
                    space="linear", nan_policy="error", poisson_floor=1e-3)
        u0 = jnp.asarray(to_unconstrained(st.view, st.theta0))
        lm = step_capped(LevenbergMarquardt(rtol=1e-10, atol=1e-12, **kw), k)
        return np.asarray(solve(st.residual, lm, u0, st.args)), np.asarray(u0)

    for k in (1, 3):
        a, u0 = after(k, 1.0)
        b, _ = after(k, 1e-3)
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
        assert not np.allclose(a, u0, rtol=1e-3)  # it moved
    a, _ = after(1, 1.0, initial_damping=1.0, scaling="identity")
    b, _ = after(1, 1e-3, initial_damping=1.0, scaling="identity")
    assert not np.allclose(a, b, rtol=1e-6)


def test_marquardt_scaled_lm_iterates_do_not_depend_on_parameter_units():
    # With D = diag(J^T J) (scaling="marquardt"), fitting z = y / c (parameters in other units)
    # scales J's columns by c, D by c^2 and the steps by 1 / c: after every k steps the
    # iterates are the same point. With D = I they are not (checked: the test has teeth).
    import optimistix as optx

    from fitting._fit import LevenbergMarquardt

    c = jnp.asarray([1e-2, 30.0])
    y0 = jnp.asarray([-1.2, 1.0])

    def after(k, scaling="marquardt"):
        lm = LevenbergMarquardt(rtol=1e-10, atol=1e-12, scaling=scaling)
        a = optx.least_squares(rosenbrock, lm, y0, None, max_steps=k, throw=False).value
        b = optx.least_squares(lambda z, args: rosenbrock(c * z, args), lm, y0 / c, None,
                               max_steps=k, throw=False).value
        return np.asarray(a), np.asarray(c * b)

    for k in (1, 4, 12):
        a, b = after(k)
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
    assert not np.allclose(a, np.asarray(y0))  # it moved
    a, _ = after(200)
    np.testing.assert_allclose(a, [1.0, 1.0], atol=1e-6)
    a, b = after(4, scaling="identity")
    assert not np.allclose(a, b, rtol=1e-3)


def test_lm_keeps_the_natural_jacobian_of_its_final_point(scene_a, target_a):
    # With keep_jacobian (fitting's LM) every trial point is evaluated with its Jacobian
    # (the first loop trip evaluates the start), so the final state holds the Jacobian at
    # the final point; its natural-unit blocks must equal a fresh natural_value_and_jacobian
    # there. Capped before convergence, the iterates and counted steps are the plain
    # solver's (which differentiates through the reparameterisation instead: equal up to
    # rounding); run to convergence both end successful at the same optimum (their last,
    # rounding-level steps may differ: accept decisions there compare ~1e-13 quantities).
    import jax
    import optimistix as optx

    from fitting._bounds import to_natural, to_unconstrained
    from fitting._fit import (
        LevenbergMarquardt,
        Patient,
        _CappedLeastSquares,
        _lm_state,
        _setup,
        least_squares,
    )

    noisy = target_a + np.random.default_rng(3).normal(0, 0.01, target_a.shape)
    st = _setup([noisy], [perturbed(scene_a, MATERIAL + POSITION)], MATERIAL + POSITION,
                mask=None, weights=None, noise="gaussian", sigma=0.01,
                saturation_aware=False, clip=1.0, space="linear", nan_policy="error",
                poisson_floor=1e-3)
    u0 = jnp.asarray(to_unconstrained(st.view, st.theta0))

    @functools.partial(jax.jit, static_argnums=0)
    def solve_(keep, cap):  # cap is traced: one program per keep
        lm = _CappedLeastSquares(Patient(LevenbergMarquardt(rtol=1e-6, atol=1e-8,
                                                            keep_jacobian=keep), 5), cap)
        return least_squares(st.residual, lm, u0, st.args, 64, jnp.asarray(True))

    def solve(keep, cap):
        return solve_(keep, jnp.asarray(cap, jnp.int32))

    fresh = jax.jit(lambda u: st.residual.natural_value_and_jacobian(to_natural(st.view, u),
                                                                     st.args))

    def check_fresh(sol):
        lm = _lm_state(sol.state)
        r, blocks = fresh(sol.value)
        for a, b in zip(jax.tree_util.tree_leaves((lm.residual, lm.blocks)),
                        jax.tree_util.tree_leaves((r, blocks))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
        trips = int(sol.stats["num_steps"])
        assert trips == int(lm.trials) + 1  # + the first trip, at the start
        return int(lm.trials)

    max_steps = int(optx.RESULTS.nonlinear_max_steps_reached._value)
    for cap in (3, 6):
        plain, kept = solve(False, cap), solve(True, cap)
        np.testing.assert_allclose(np.asarray(kept.value), np.asarray(plain.value),
                                   rtol=1e-10, atol=1e-12)
        assert check_fresh(kept) == int(plain.stats["num_steps"]) == cap
        assert int(kept.result._value) == int(plain.result._value) == max_steps
    plain, kept = solve(False, 64), solve(True, 64)
    assert int(kept.result._value) == int(plain.result._value) == int(
        optx.RESULTS.successful._value)
    assert check_fresh(kept) < 64
    np.testing.assert_allclose(np.asarray(kept.value), np.asarray(plain.value), rtol=1e-6,
                               atol=1e-8)


def test_jacobian_with_free_geometry_reaches_the_hits(scene_a):
    # With the camera and the geometry fixed the Jacobian shades stored primary hits
    # (shared by its JVPs); a free sphere centre moves the hits, so there it must not:
    # its columns include the change of each ray's hit (the silhouette aside), which
    # the dense jacfwd of the plain residual has.
    import jax

    from fitting._bounds import to_unconstrained
    from fitting._fit import _setup

    def setup(free):
        return _setup([render(scene_a)], [scene_a], free, mask=None, weights=None,
                      noise="gaussian", sigma=None, saturation_aware=False, clip=1.0,
                      space="linear", nan_policy="error", poisson_floor=1e-3)

    assert setup(["materials.red.kd"]).residual._hits([scene_a]) is not None
    st = setup(["spheres.0.center", "materials.red.kd"])
    res = st.residual
    assert res._hits([scene_a]) is None
    u = jnp.asarray(to_unconstrained(st.view, st.theta0))
    r, blocks = jax.jit(lambda v, a: res.value_and_jacobian(v, a))(u, st.args)
    dense = np.asarray(jax.jit(jax.jacfwd(lambda v, a: jnp.concatenate(res(v, a))))(
        u, st.args))
    rebuilt = np.zeros_like(dense)
    end = 0
    for part, x in zip(res.jacobian_rows(jax.device_get(blocks)), r):
        if part is not None:
            rebuilt[end:end + x.size, part[0]] = np.asarray(part[1]).T
        end += x.size
    assert np.abs(dense[:, :3]).max() > 1e-3  # the centre's columns are not zero
    np.testing.assert_allclose(rebuilt, dense, rtol=1e-10, atol=1e-13)


def test_jacobian_rows_are_the_nonzero_rows_of_the_dense_jacobian(scene_a, spot_scene):
    # The fit's Jacobian keeps only the rows of J^T that can be non-zero: a colour
    # component reaches its own channel alone, and a parameter no part of an image whose
    # scene lacks it (lights.1 exists only in scene_a). Against JAX's dense jacfwd.
    import jax

    from fitting._bounds import to_unconstrained
    from fitting._fit import _gram_grad, _setup, gram_and_rss

    free = ["materials.red.kd", "lights.0.position", "lights.1.diffuse",
            "render.global_ambient"]
    scenes = [scene_a, spot_scene]
    st = _setup([render(s) for s in scenes], scenes, free, mask=None, weights=None,
                noise="gaussian", sigma=None, saturation_aware=False, clip=1.0,
                space="linear", nan_policy="error", poisson_floor=1e-3)
    res = st.residual
    u = jnp.asarray(to_unconstrained(st.view, st.theta0))
    r, blocks = jax.jit(lambda v, a: res.value_and_jacobian(v, a))(u, st.args)
    dense = np.asarray(jax.jit(jax.jacfwd(lambda v, a: jnp.concatenate(res(v, a))))(
        u, st.args))
    rows = res.jacobian_rows(jax.device_get(blocks))
    widths = [x.size for x in r]
    ends = np.cumsum(widths)
    rebuilt = np.zeros_like(dense)
    kept = 0
    for part, end, w in zip(rows, ends, widths):
        if part is not None:
            rebuilt[end - w:end, part[0]] = np.asarray(part[1]).T
            kept += len(part[0])
    assert kept < dense.shape[1] * len(widths) / 2  # most rows were dropped ...
    np.testing.assert_allclose(rebuilt, dense, rtol=1e-10, atol=1e-13)  # ... all zero
    rvec = np.concatenate([np.asarray(x) for x in r])
    gram, grad = _gram_grad(res.jacobian_rows(blocks), r, dense.shape[1])
    np.testing.assert_allclose(gram, dense.T @ dense, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(grad, dense.T @ rvec, rtol=1e-10, atol=1e-12)
    batched = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], (r, blocks))
    g64, rss = gram_and_rss(res, *batched, 0)
    np.testing.assert_allclose(g64, dense.T @ dense, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(rss, rvec @ rvec, rtol=1e-12)


def test_lm_stops_at_the_float32_rounding_floor_of_the_loss(scene_a, target_a):
    # With options["loss_floor"] (as fitting passes it) LM also stops after a step
    # (accepted or rejected) predicted to gain less than the loss can resolve: its
    # rounding level at zero residuals, or eps times the current loss. A noise-free
    # float32 fit ends sooner at the same accuracy; a noisy one (loss ~1500: its float32
    # resolution ~2e-4) no later, at the same values (the steps it leaves out are
    # rejected). One compiled solve with and one without. (On an AVX-512 machine, with
    # accepted steps and the floor only, the noise-free solves both took 26 steps, the
    # last 20 rejected by rounding.)
    import optimistix as optx

    from fitting._bounds import to_natural, to_unconstrained
    from fitting._fit import LevenbergMarquardt, _FusedJacobian, _setup, loss_floor

    s32 = scene_a.astype(jnp.float32)
    start = perturbed(s32, MATERIAL)
    truth = theta_of(s32, MATERIAL)
    noisy = target_a + np.random.default_rng(5).normal(0.0, SIGMA, target_a.shape)
    lm = LevenbergMarquardt(rtol=1e-5, atol=1e-7)

    @eqx.filter_jit
    def run(residual, u, a, gate, with_floor):
        fn = _FusedJacobian(residual, gate)
        opts = {"jacobian": fn}
        if with_floor:
            opts["loss_floor"] = loss_floor(a)
        sol = optx.least_squares(fn, lm, u, a, options=opts, max_steps=60, throw=False)
        return sol.value, sol.stats["num_steps"]

    def solve(target, sigma, with_floor):
        st = _setup([np.asarray(target, np.float32)], [start], MATERIAL, mask=None,
                    weights=None, noise="gaussian", sigma=sigma, saturation_aware=False,
                    clip=1.0, space="linear", nan_policy="error", poisson_floor=1e-3)
        u0 = jnp.asarray(to_unconstrained(st.view, st.theta0), jnp.float32)
        u, steps = run(st.residual, u0, st.args, jnp.asarray(True), with_floor)
        return np.asarray(to_natural(st.view, u), np.float64), int(steps)

    theta_f, steps_f = solve(target_a, None, True)
    theta_n, steps_n = solve(target_a, None, False)
    assert steps_f < steps_n
    for theta in (theta_f, theta_n):
        assert np.max(np.abs(theta - truth) / np.abs(truth)) < 1e-4
    a, steps_a = solve(noisy, SIGMA, True)
    b, steps_b = solve(noisy, SIGMA, False)
    assert steps_a <= steps_b  # (fewer here; an AVX2 machine's Cauchy test ended both)
    np.testing.assert_allclose(a, b, rtol=1e-5)  # the solver's rtol


def test_lm_stops_below_eps_times_the_loss_only_after_a_rejected_step():
    """One parameter, residuals r = (30, 40) (loss 1250, eps x loss 1.5e-4 in float32),
    J^T J = 1, J^T r = 1e-3, a step dy = -1e-4 (by hand: predicted -1e-7 + 5e-9 ~ -9.5e-8,
    below eps x loss, above the floor 1e-12). Trial residuals 0.5 lower: accepted, not done
    (the trust region grows, real progress may remain); 0.5 higher: rejected, done (the
    next steps predict less still). Without the floor option neither is done."""
    from fitting._fit import LevenbergMarquardt, _LMState

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    lm = LevenbergMarquardt(rtol=1e-5, atol=1e-7)
    r = (f32([30.0, 40.0]),)
    state = _LMState(residual=r, gram=f32([[1.0]]), grad=f32([1e-3]), stale=jnp.array(False),
                     step_size=f32(1.0), aux=None, terminate=jnp.array(False), blocks=None,
                     trials=jnp.array(0, jnp.int32))
    dy, y_eval = f32([-1e-4]), f32([0.5])
    for shift, accepted in ((-0.5, True), (0.5, False)):
        r_eval = (r[0] + shift,)
        for opts, stops in (({"loss_floor": f32(1e-12)}, not accepted), ({}, False)):
            accept, done, _ = lm._judge(opts, state, y_eval, dy, f32(1.0), state.gram,
                                        state.grad, r_eval, jnp.array(False))
            assert bool(accept) == accepted and bool(done) == stops, (shift, opts)


@pytest.mark.parametrize("weak", [7e-4, 3e-4])
def test_lm_reaches_a_weakly_measured_value_of_a_large_float32_problem(weak):
    """A linear float32 least-squares problem of 2e6 noisy residuals (loss ~1e6), a
    strong column and one `weak` times as strong, started 50 and 8 standard errors off:
    LM ends within 0.05 standard errors of numpy's float64 optimum. (Review: stopping
    after an accepted step predicted below eps x loss ended it 8 standard errors off at
    step 2, and a float32 difference of the two losses, blind below eps x loss, 10 off.)"""
    import jax

    from fitting._fit import LevenbergMarquardt

    rng = np.random.default_rng(0)
    n = 2_000_000
    a = np.stack([rng.normal(size=n), rng.normal(size=n) * weak], axis=1)
    noise = rng.normal(size=n)
    h = a.T @ a
    best = -np.linalg.solve(h, a.T @ noise)  # float64 optimum of |a u + noise|^2
    sig = np.sqrt(np.diag(np.linalg.inv(h)))
    a32, n32 = jnp.asarray(a, jnp.float32), jnp.asarray(noise, jnp.float32)

    def fn(u, args):
        return (a32 @ u + n32,), None

    lm = LevenbergMarquardt(rtol=1e-5, atol=1e-7)
    opts = {"loss_floor": jnp.float32(0.0)}
    u = jnp.asarray(best + np.array([50.0, 8.0]) * sig, jnp.float32)
    state = lm.init(fn, u, None, opts, None, None, frozenset())
    step = jax.jit(lambda u, st: lm.step(fn, u, None, opts, st, frozenset()))
    for _ in range(60):
        u, state, _ = step(u, state)
        if bool(state.terminate):
            break
    assert bool(state.terminate)
    np.testing.assert_array_less(np.abs(np.asarray(u, np.float64) - best) / sig, 0.05)


def test_fused_jacobian_lm_takes_the_plain_lm_iterates(scene_a, target_a):
    # fitting.least_squares hands LM the fused Jacobian through options; optimistix's own
    # path linearises the plain residual (JAX's forward mode). Same iterates (float64).
    # The step cap is traced: one compiled program per path.
    import optimistix as optx

    from fitting._bounds import to_unconstrained
    from fitting._fit import LevenbergMarquardt, _setup, least_squares, step_capped

    st = _setup([target_a], [perturbed(scene_a, MATERIAL)], MATERIAL, mask=None,
                weights=None, noise="gaussian", sigma=None, saturation_aware=False, clip=1.0,
                space="linear", nan_policy="error", poisson_floor=1e-3)
    u0 = jnp.asarray(to_unconstrained(st.view, st.theta0), scene_a.camera.eye.dtype)
    lm = LevenbergMarquardt(rtol=1e-5, atol=1e-7)
    fused_solve = eqx.filter_jit(lambda solver, u, a: least_squares(
        st.residual, solver, u, a, 8, jnp.asarray(True)).value)
    for k in (2, 5):
        capped = step_capped(lm, k)
        fused = fused_solve(capped, u0, st.args)
        plain = optx.least_squares(st.residual, capped, u0, st.args, max_steps=8,
                                   throw=False)
        assert int(plain.stats["num_steps"]) == k
        assert np.allclose(np.asarray(fused), np.asarray(plain.value), rtol=1e-9, atol=1e-10)
        assert not np.allclose(np.asarray(fused), np.asarray(u0), rtol=1e-3)  # it moved


def test_max_steps_caps_the_solve_and_reuses_the_compiled_program(scene_a, target_a):
    import jax

    start = perturbed(scene_a, MATERIAL)
    full = fitting.fit(target_a, start, MATERIAL)
    assert full.success and full.iterations > 3
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, *a, **k: compiles.append(name)
        if name == "/jax/core/compile/backend_compile_duration" else None)
    for cap in (3, 2.0):  # (an integral float is an integer, as for starts)
        res = fitting.fit(target_a, start, MATERIAL, max_steps=cap)
        assert res.iterations == cap and res.status == "nonlinear_max_steps_reached"
        assert not res.success and res.loss > full.loss
    assert compiles == []  # the step limit is traced: no new program for a new cap
    for bad in (0, -3, 2.5, True):
        with pytest.raises(FitError, match=re.escape(f"max_steps = {bad!r}: must be an "
                                                     f"integer in [1, 100000000]")):
            fitting.fit(target_a, start, MATERIAL, max_steps=bad)


# ----------------------------------------------------------------------------- identifiability


def test_a_fit_without_a_degree_of_freedom_has_no_scaled_errors():
    """As many residuals as free values (a 1 x 1 image, kd free) are fitted exactly: the
    residual variance is undefined, so errors scaled by it are infinite, with a warning
    (they had been ~1e-7, dof 1, no warning: a review); with sigma they are absolute:
    sigma / (dI/dkd) per channel, the image being linear in kd without the clamp."""
    scene = helpers.example_scene(1, 1).replace_options(clamp=False)
    at = lambda kd: np.asarray(render(eqx.tree_at(  # noqa: E731
        lambda s: s.materials.kd, scene, scene.materials.kd.at[0].set(kd))), np.float64)
    slope = (at(1.0) - at(0.0))[0, 0]
    assert np.all(slope > 0)  # the pixel sees the sphere
    y = np.asarray(render(scene), np.float64) + 0.01 * np.random.default_rng(0).standard_normal(
        (1, 1, 3))
    res = fitting.fit(y, scene, KD)
    assert res.dof == 0 and np.all(np.isinf(res.stderr[KD[0]]))
    assert any("no degree of freedom is left" in w for w in res.warnings)
    # identifiable, its errors undefined (the table had said "unidentifiable")
    assert res.identifiable and res.unconstrained == []
    assert res.table().count("(undefined: 0 dof)") == 3 and "unidentifiable" not in res.table()
    with pytest.raises(FitError, match="no degree of freedom left"):
        fitting.profile(y, scene, KD, ["materials.red.kd[r]"], result=res)
    known = fitting.fit(y, scene, KD, sigma=0.01)
    np.testing.assert_allclose(known.stderr[KD[0]], 0.01 / slope, rtol=1e-6)
    assert not known.warnings


def test_a_directions_angle_error_ignores_a_parameter_the_images_do_not_see(scene_a):
    """A light direction free beside a material no object uses (and another value): the
    material's free directions had leaked ~1e-19 onto the direction through rounding, and
    its angle error became infinite (a review). It is the one without that material."""
    m = scene_a.materials
    mats = dp.Materials(ka=np.vstack([m.ka, [[0.1] * 3]]), kd=np.vstack([m.kd, [[0.5] * 3]]),
                        ks=np.vstack([m.ks, [[0.2] * 3]]), alpha=np.append(m.alpha, 4.0),
                        ke=0.0, names=(*m.names, "unused"))
    scene = dp.Scene(scene_a.camera, mats, scene_a.spheres, scene_a.planes, scene_a.lights,
                     scene_a.options)
    y = np.asarray(render(scene), np.float64) + 0.01 * np.random.default_rng(0).standard_normal(
        (H, W, 3))
    both = fitting.fit(y, scene, ["lights.1.direction", "materials.unused.kd",
                                  "materials.red.ks"], sigma=0.01)
    alone = fitting.fit(y, scene, ["lights.1.direction", "materials.red.ks"], sigma=0.01)
    assert np.all(np.isinf(both.stderr["materials.unused.kd"]))
    got = both.scale_free["lights.1.direction"]
    want = alone.scale_free["lights.1.direction"]
    assert np.isfinite(got["angle_stderr_deg"])
    assert got["angle_stderr_deg"] == pytest.approx(want["angle_stderr_deg"], rel=1e-4)
    np.testing.assert_allclose(got["unit_stderr"], want["unit_stderr"], rtol=1e-4)


def test_ambient_reflectance_and_light_ambient_are_degenerate(scene_a):
    # Light 0's ambient reaches only the sphere (floor ka = 0, no global ambient), where it
    # appears as the product ka_red * La_0.
    s = with_leaves(scene_a, **{"materials.ka": [[0.1] * 3, [0.0] * 3],
                                "options.global_ambient": [0.0] * 3})
    names = ["materials.red.ka", "lights.0.ambient"]
    res = fitting.fit(render(s), perturbed(s, names, seed=4), names)
    # The solve itself still ends well (the damping handles the singular J^T J) ...
    assert res.success and res.rms < 1e-8
    assert not res.identifiable
    joined = " ".join(res.warnings)
    assert "materials.red.ka" in joined and "lights.0.ambient" in joined
    assert any("materials.red.ka" in w and "lights.0.ambient" in w for w in res.warnings)
    assert np.all(np.isinf(res.stderr["materials.red.ka"]))
    assert np.all(np.isinf(res.stderr["lights.0.ambient"]))
    # The product itself is still recovered.
    prod = res.value["materials.red.ka"] * res.value["lights.0.ambient"]
    assert np.allclose(prod, 0.1 * 0.1, rtol=1e-4)


def test_diffuse_reflectance_and_light_diffuse_are_degenerate(scene_a):
    # Light 0 is the only diffuse light and the sphere the only diffuse surface.
    s = with_leaves(scene_a, **{"materials.kd": [[0.7, 0.2, 0.2], [0.0] * 3],
                                "lights.diffuse": [[20.0] * 3, [0.0] * 3]})
    names = ["materials.red.kd", "lights.0.diffuse"]
    res = fitting.fit(render(s), perturbed(s, names, seed=5), names)
    assert not res.identifiable
    assert any("materials.red.kd" in w and "lights.0.diffuse" in w for w in res.warnings)
    assert np.all(np.isinf(res.stderr["materials.red.kd"]))
    prod = res.value["materials.red.kd"] * res.value["lights.0.diffuse"]
    assert np.allclose(prod, [14.0, 4.0, 4.0], rtol=1e-4)
    # the directions themselves, by channel: the product kd_c D_c is what the images see,
    # so d(kd_c) D_c + kd_c d(D_c) = 0: along (kd_c, -D_c), scaled to a largest |.| of 1
    kd, d = res.value["materials.red.kd"], res.value["lights.0.diffuse"]
    assert len(res.unconstrained) == 3
    for c, label in enumerate("rgb"):
        (u,) = [u for u in res.unconstrained if f"materials.red.kd[{label}]" in u]
        assert set(u) == {f"materials.red.kd[{label}]", f"lights.0.diffuse[{label}]"}
        v = np.array([u[f"materials.red.kd[{label}]"], u[f"lights.0.diffuse[{label}]"]])
        want = np.array([kd[c], -d[c]]) / max(kd[c], d[c])
        np.testing.assert_allclose(v * np.sign(v[1] * want[1]), want, rtol=1e-6)
    assert json.loads(res.to_json())["unconstrained"] == res.unconstrained


def test_unconstrained_directions_do_not_depend_on_how_the_noise_is_given():
    """ka and ke of the sphere both free: the images see ka_c A + ke_c, A = 0.05 global +
    0.1 of the point light's ambient (unattenuated), so one direction per channel along
    (1, -A), ka first and positive, channels in order, whether sigma is given or not (the
    elimination's pivots fall on tied shares, and rounding had flipped signs and put the
    channels in another order between the two; a review)."""
    scene = helpers.example_scene(width=12, height=12)
    clean = np.asarray(render(scene), np.float64)
    y = clean + 0.01 * np.random.default_rng(11).standard_normal(clean.shape)
    names = ["materials.red.ka", "materials.red.ke"]
    want = [{f"materials.red.ka[{c}]": 1.0, f"materials.red.ke[{c}]": -0.15} for c in "rgb"]
    for kw in ({}, {"sigma": 0.01}):
        got = fitting.fit(y, scene, names, **kw).unconstrained
        assert [list(u) for u in got] == [list(u) for u in want], (kw, got)
        for g, w in zip(got, want):
            np.testing.assert_allclose(list(g.values()), list(w.values()), rtol=1e-5)


def test_float32_fit_uses_the_solvers_gram_only_where_rounding_cannot_matter(scene_a,
                                                                             monkeypatch):
    # A float32 LM fit takes J^T J from its own final state when the equilibrated Gram is
    # well conditioned (solver_gram); its covariance must then agree with the float64
    # Gram of the Jacobian rows (the path forced here) to the documented 1e-3. A
    # degenerate free set must not take it: float32 rounding (~1e-7 relative) would hide
    # the near-zero eigenvalue that the identifiability report needs.
    from fitting import _fit as F

    s32 = scene_a.astype(jnp.float32)
    noisy = np.asarray(render(s32)) + np.random.default_rng(8).normal(0, SIGMA, (H, W, 3))
    start = perturbed(s32, MATERIAL + POSITION, seed=2)
    used = []
    real = F.solver_gram

    def spy(*a):
        used.append(real(*a) is not None)
        return real(*a)

    monkeypatch.setattr(F, "solver_gram", spy)
    own = fitting.fit(noisy, start, MATERIAL + POSITION)
    monkeypatch.setattr(F, "solver_gram", lambda *a: None)
    rows = fitting.fit(noisy, start, MATERIAL + POSITION)
    assert used == [True]
    for n in MATERIAL + POSITION:
        np.testing.assert_allclose(own.stderr[n], rows.stderr[n], rtol=1e-3)
    np.testing.assert_allclose(own.loss, rows.loss, rtol=1e-5)

    monkeypatch.setattr(F, "solver_gram", spy)
    s = with_leaves(s32, **{"materials.ka": [[0.1] * 3, [0.0] * 3],
                            "options.global_ambient": [0.0] * 3}).astype(jnp.float32)
    names = ["materials.red.ka", "lights.0.ambient"]
    res = fitting.fit(np.asarray(render(s)), perturbed(s, names, seed=4), names)
    assert used == [True, False]
    assert not res.identifiable
    assert any("materials.red.ka" in w and "lights.0.ambient" in w for w in res.warnings)


def test_identifiable_fit_reports_no_warnings(material_fit):
    assert material_fit.identifiable and only_rounding(material_fit)
    assert material_fit.unconstrained == []
    assert np.all(np.isfinite(material_fit.covariance))
    assert np.allclose(np.diag(material_fit.correlation), 1.0)


# ----------------------------------------------------------------------------- saturation


@pytest.fixture(scope="module")
def saturation_setup(scene_a):
    # A bright, broad highlight on the sphere that clips at 1.0 in every channel.
    truth = with_leaves(light0(scene_a, "specular", [100.0] * 3),
                        **{"materials.alpha": [16.0, 8.0]})
    target = render(truth)  # clamp = true
    assert np.all((target >= 1.0).sum(axis=(0, 1)) >= 8)
    names = ["materials.red.ks", "materials.red.alpha"]
    start = perturbed(truth, names, seed=6).replace_options(clamp=False)  # an HDR model
    return truth, target, start, names


def test_plain_fit_of_a_clipped_highlight_is_biased(saturation_setup):
    truth, target, start, names = saturation_setup
    res = fitting.fit(target, start, names)
    assert rel_err(res, truth, names) > 0.1


def test_saturation_aware_fit_recovers_a_clipped_highlight(saturation_setup):
    truth, target, start, names = saturation_setup
    res = fitting.fit(target, start, names, saturation_aware=True)
    assert res.success, res.status
    assert rel_err(res, truth, names) < RECOVERY_RTOL


def test_saturation_aware_fit_does_not_count_censored_values(scene_a):
    """A clipped value the fit predicts at or above the clip has residual 0 whatever the
    values: it is no residual. Counted (an audit: 31 % of the values clipped), chi^2 / dof
    came out 0.69 with the true sigma, with a warning that the standard errors were 1.21x
    too large. By hand: with the true sigma chi^2 / dof is 1 +- sqrt(2 / dof) (~0.04 for
    ~1200 residuals), and the residuals counted are the values not censored, down to those
    whose prediction lies below the clip."""
    sigma = 0.02
    bright = light0(light0(scene_a, "diffuse", [300.0] * 3), "specular", [300.0] * 3)
    bright = bright.replace_options(clamp=False)
    clean = render(bright)
    rng = np.random.default_rng(0)
    target = np.minimum(np.asarray(clean) + sigma * rng.normal(size=clean.shape), 1.0)
    censored = target >= 1.0 - 1e-6
    assert 0.25 < censored.mean() < 0.5  # (counted, chi^2 / dof would be <= 0.75)
    res = fitting.fit(target, bright, ["materials.red.kd"], sigma=sigma, saturation_aware=True)
    assert res.success, res.status
    assert abs(res.residual_variance - 1.0) < 5 * np.sqrt(2 / res.dof)
    assert not any("chi^2" in w for w in res.warnings), res.warnings
    # the censored values the fitted render predicts at or above 1 are not counted
    fitted = np.asarray(render(res.scenes[0].replace_options(clamp=False)))
    assert res.n_residuals == target.size - int(np.sum(censored & (fitted >= 1.0)))
    assert not any("(censored)" in w for w in res.warnings)
    # a target all at the clip: nothing measured, which the fit says (a review: a light
    # position had come back +- 7e-5 without a word)
    res = fitting.fit(np.ones_like(target), bright, ["materials.red.kd"], sigma=sigma,
                      saturation_aware=True)
    assert res.warnings[0].startswith(f"every one of the {target.size} target values "
                                      f"fitted is at the clip (censored)")


def test_stall_test_counts_the_residuals_of_the_result(scene_a, monkeypatch):
    """The stall test's variance estimate, RSS / (n - p), takes the residuals the result
    counts: without the censored values predicted at or above the clip (it had taken
    every weighted value, a variance too small by the censored fraction)."""
    bright = light0(light0(scene_a, "diffuse", [300.0] * 3), "specular", [300.0] * 3)
    bright = bright.replace_options(clamp=False)
    target = np.minimum(render(bright), 1.0)
    seen = []

    def recording(view, theta, gram, grad, rss, n_used, absolute, floor=0.0, exact=0.0):
        seen.append(n_used)
        return stalled(view, theta, gram, grad, rss, n_used, absolute, floor, exact)

    stalled = fitting._fit.stalled
    monkeypatch.setattr(fitting._fit, "stalled", recording)
    res = fitting.fit(target, perturbed(bright, KD), KD, saturation_aware=True)
    assert res.success, res.status
    assert res.n_residuals < target.size - 0.2 * target.size  # > 20 % censored
    assert seen and seen[-1] == res.n_residuals


def test_srgb_saturation_aware_fit_holds_censored_values_at_the_clip(scene_a):
    """A censored value says only that the truth is at or above the clip, here 0.8 linear.
    A sphere lit by its emission alone (0.915, all of it clipped) from a start of 0.315:
    the fit must end with the sphere at or above 0.8, in the sRGB comparison as in the
    linear one. (The encoded prediction had been compared with the linear clip, 0.8, so
    the sRGB fit could stop anywhere from 0.604, whose encoding is 0.8: it stopped at
    0.64.)"""
    truth = with_leaves(scene_a, **{"materials.kd": [[0.0] * 3, [0.3, 0.6, 0.3]],
                                    "materials.ks": [[0.0] * 3, [0.1] * 3],
                                    "materials.ke": [[0.9] * 3, [0.0] * 3]})
    clean = render(truth.replace_options(clamp=False))
    sphere = clean[..., 0] > 0.85  # ke + ka (0.1) x the ambient (0.05 + 0.1) = 0.915
    assert sphere.sum() > 100 and np.allclose(clean[sphere], 0.915)
    start = with_leaves(truth, **{"materials.ke": [[0.3] * 3, [0.0] * 3]})
    for space in ("linear", "srgb"):
        res = fitting.fit(np.minimum(clean, 0.8), start, ["materials.red.ke"],
                          saturation_aware=True, clip=0.8, space=space)
        fitted = render(res.scenes[0].replace_options(clamp=False))
        assert fitted[sphere].min() >= 0.8 - 1e-4, (space, fitted[sphere].min())


def srgb_by_hand(linear):
    """The sRGB encoding of IEC 61966-2-1 (its inverse EOTF), written out here in numpy,
    of values clipped to [0, 1] as the sRGB comparison clips them (README)."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def scan_minimum(loss, lo=0.3, hi=0.95):
    """The minimiser of a 1-D ``loss`` on ``[lo, hi]`` (scipy's bounded Brent search)."""
    from scipy.optimize import minimize_scalar

    return float(minimize_scalar(loss, bounds=(lo, hi), method="bounded",
                                 options={"xatol": 1e-12}).x)


SRGB_SIGMA = 0.02
KD_R = ["materials.red.kd[r]"]


@pytest.fixture(scope="module")
def srgb_problem(scene_a):
    """A noisy target (sigma 0.02, seed 0) of ``scene_a`` with the red sphere's kd[r]
    the one free value, and the prediction as a function of it, by hand: with the clamp
    off the image is linear in kd, so ``r0 + v rd`` from two basis renders (then clipped
    to [0, 1], as both the render's clamp and the sRGB comparison do)."""
    assert round(255 * float(srgb_by_hand(0.5))) == 188  # the 8-bit code of mid-grey
    assert abs(float(srgb_by_hand(0.0031308)) - 0.04045) < 1e-5  # the segments meet

    def kd_r(scene, v):
        return eqx.tree_at(lambda s: s.materials.kd, scene,
                           scene.materials.kd.at[0, 0].set(v))

    hdr = scene_a.replace_options(clamp=False)
    r0 = render(kd_r(hdr, 0.0))
    rd = render(kd_r(hdr, 1.0)) - r0
    y = r0 + 0.7 * rd + SRGB_SIGMA * np.random.default_rng(0).standard_normal(r0.shape)

    def predict(v):
        return np.clip(r0 + v * rd, 0.0, 1.0)

    return y, kd_r(scene_a, 0.4), predict


def test_srgb_fit_minimises_the_encoded_residuals(srgb_problem):
    """``space = "srgb"`` compares the encoded render with the encoded target, in units of
    ``sigma`` (README): the loss is ``sum((enc(pred) - enc(y))^2) / sigma^2``, the estimate
    that loss's minimiser, and the standard error ``(J^T J)^-1/2`` of the encoded
    residuals, all computed here in numpy (hand-written encoding, a 1-D Brent search,
    central differences). A fit that compared linear values (its sRGB branches off) passed
    every earlier test; its estimate is the linear loss's minimiser, 0.9e-3 away here."""
    y, start, predict = srgb_problem

    def srgb_loss(v):
        return float(np.sum((srgb_by_hand(predict(v)) - srgb_by_hand(y)) ** 2)) / SRGB_SIGMA**2

    def linear_loss(v):
        return float(np.sum((predict(v) - y) ** 2)) / SRGB_SIGMA**2

    want, linear_want = scan_minimum(srgb_loss), scan_minimum(linear_loss)
    assert abs(want - linear_want) > 5e-4  # (the setting the test needs: they differ)
    res = fitting.fit(y, start, KD_R, sigma=SRGB_SIGMA, space="srgb")
    assert res.success, res.status
    got = float(res.value[KD_R[0]][0])
    assert abs(got - want) < 1e-6, (got, want, linear_want)
    assert res.loss == pytest.approx(srgb_loss(got), rel=1e-9)
    assert res.loss > 2 * linear_loss(got)  # (encoding stretches the dark residuals)
    assert res.n_residuals == y.size
    h = 1e-6
    jac = (srgb_by_hand(predict(got + h)) - srgb_by_hand(predict(got - h))) / (2 * h)
    se = 1.0 / np.sqrt(np.sum(jac**2)) * SRGB_SIGMA
    assert res.stderr[KD_R[0]][0] == pytest.approx(se, rel=1e-5)


def test_srgb_saturation_aware_fit_censors_at_the_encoded_clip(srgb_problem):
    """The saturation-aware sRGB comparison (README): a target value at the clip (0.5
    linear here) costs ``min(enc(pred) - enc(clip), 0)``, the others ``enc(pred) -
    enc(y)``, and a censored value whose encoded prediction is at or above the encoded
    clip (0.7354) is no residual. Loss, estimate (1-D Brent search) and residual count
    are computed here in numpy; the setting has censored values predicted between the
    clip and its encoding (linear), which a count comparing the linear prediction with
    the encoded clip would take for residuals."""
    y, start, predict = srgb_problem
    clip = 0.5
    target = np.minimum(y, clip)
    sat = target >= clip - 1e-6
    assert sat[..., 0].sum() > 40

    def residuals(v):
        p = srgb_by_hand(predict(v))
        return np.where(sat, np.minimum(p - srgb_by_hand(clip), 0.0),
                        p - srgb_by_hand(target)) / SRGB_SIGMA

    def loss(v):
        return float(np.sum(residuals(v) ** 2))

    want = scan_minimum(loss)
    res = fitting.fit(target, start.replace_options(clamp=False), KD_R, sigma=SRGB_SIGMA,
                      space="srgb", saturation_aware=True, clip=clip)
    assert res.success, res.status
    got = float(res.value[KD_R[0]][0])
    assert abs(got - want) < 1e-6, (got, want)
    assert res.loss == pytest.approx(loss(got), rel=1e-9)
    pred = predict(got)
    held = sat & (srgb_by_hand(pred) >= srgb_by_hand(clip))
    assert np.sum(sat & (pred >= clip) & (pred < srgb_by_hand(clip))) > 20  # (see above)
    assert res.n_residuals == y.size - int(held.sum())


# ----------------------------------------------------------------------------- multi-start


def test_multi_start_escapes_a_local_minimum(scene_a, monkeypatch):
    # The light's only effect is a specular highlight (no diffuse): from the wrong side
    # (x = -3 instead of +3) the highlights do not overlap, and descent pushes the light
    # away to dim the wrong highlight instead of moving it across, onto a plateau where
    # the solve stops. There the Gauss-Newton step still points back: the stall test
    # resumes the solve, which then finds the truth from one start too.
    truth = light0(light0(scene_a, "diffuse", [0.0] * 3), "specular", [30.0] * 3)
    truth = with_leaves(truth, **{"materials.alpha": [24.0, 8.0]})
    target = render(truth)
    start = light0(truth, "position", [-3.0, 4.0, 3.0])
    resumed = fitting.fit(target, start, POSITION)
    assert np.allclose(resumed.value["lights.0.position"], [3.0, 4.0, 3.0], rtol=1e-5)
    monkeypatch.setattr(fitting._fit, "RESUMES", 0)
    single = fitting.fit(target, start, POSITION)
    assert np.linalg.norm(single.value["lights.0.position"] - [3.0, 4.0, 3.0]) > 1.0
    assert single.status == "stalled"
    # seed 0 is typical: 10 of seeds 0..11 find the truth with 8 starts in this box.
    multi = fitting.fit(target, start, POSITION, starts=8, seed=0,
                        boxes={"lights.0.position": (-4.0, 5.0)})
    assert np.allclose(multi.value["lights.0.position"], [3.0, 4.0, 3.0], rtol=1e-5)
    assert single.loss > 1e3 * max(multi.loss, 1e-20) and single.loss > 1e-3
    assert multi.starts is not None and len(multi.starts["losses"]) == 8
    assert multi.starts["losses"][multi.starts["best"]] == min(multi.starts["losses"])
    assert np.all(multi.starts["min"]["lights.0.position"] >= -4.0)
    assert np.all(multi.starts["max"]["lights.0.position"] <= 5.0)


# ----------------------------------------------------------------------------- fit_multi


def test_fit_multi_shares_the_material_across_two_lightings(scene_a):
    truths = [scene_a, light0(scene_a, "position", [-3.0, 3.0, 2.0])]
    targets = [render(s) for s in truths]
    starts = [perturbed(s, MATERIAL, seed=7) for s in truths]
    res = fitting.fit_multi(targets, starts, MATERIAL)
    assert res.success, res.status
    assert rel_err(res, scene_a, MATERIAL) < RECOVERY_RTOL
    assert not any("initial values differ" in w for w in res.warnings)
    assert len(res.scenes) == 2
    assert np.allclose(np.asarray(res.scenes[1].lights.position[0]), [-3.0, 3.0, 2.0])
    for fitted, want in zip(res.scenes, targets):
        assert np.allclose(render(fitted), want, atol=1e-6)


def test_fit_multi_takes_one_weight_array_per_target(scene_a):
    truths = [scene_a, light0(scene_a, "position", [-3.0, 3.0, 2.0])]
    targets = [render(s) for s in truths]
    # the second scene's start differs: the first scene's is taken, and the fit says so
    starts = [perturbed(truths[0], MATERIAL, seed=7), perturbed(truths[1], MATERIAL, seed=8)]
    # Image 2 replaced by garbage and weighted 0: the fit is that of image 1 alone.
    junk = np.full_like(targets[1], 0.9)
    ones = np.ones_like(targets[0])
    res = fitting.fit_multi([targets[0], junk], starts, MATERIAL,
                            weights=[ones, np.zeros_like(ones)])
    assert res.success, res.status
    assert rel_err(res, scene_a, MATERIAL) < RECOVERY_RTOL
    assert [w for w in res.warnings if "initial values differ" in w] == [
        f"{n} is shared by the scenes but their initial values differ: the fit started from "
        f"the first scene's that has it" for n in MATERIAL]
    with pytest.raises(FitError, match="3 weight arrays for 2 targets"):
        fitting.fit_multi(targets, starts, MATERIAL, weights=[ones] * 3)
    with pytest.raises(FitError, match="1 weight array for 2 targets: give one per target"):
        fitting.fit_multi(targets, starts, MATERIAL, weights=[ones])


# ----------------------------------------------------------------------------- bad input


def test_target_shape_must_match_the_camera(scene_a, target_a):
    with pytest.raises(FitError, match=r"shape \(16, 32, 3\).*renders \(32, 32, 3\)"):
        fitting.fit(target_a[:16], scene_a, KD)


def test_integer_targets_are_an_error(scene_a, target_a):
    codes = np.round(np.clip(np.asarray(target_a), 0, 1) * 255).astype(np.uint8)
    with pytest.raises(FitError, match=r"dtype uint8: fitting needs linear float values"):
        fitting.fit(codes, scene_a, KD)
    with pytest.raises(FitError, match=r"dtype uint16"):
        fitting.fit_batch(np.stack([codes.astype(np.uint16)] * 2), scene_a, KD)


PHOTONS = 1000.0


@pytest.fixture(scope="module")
def poisson_draws(target_a):
    """Shot noise of unit gain at PHOTONS photons per unit: y = Poisson(PHOTONS mu) /
    PHOTONS, so var(y) = mu / PHOTONS; a quarter of the SPEC scene is background (0)."""
    rng = np.random.default_rng(7)
    clean = np.clip(np.asarray(target_a), 0.0, None)
    return np.stack([rng.poisson(clean * PHOTONS) / PHOTONS for _ in range(12)])


def poisson_study(draws, scene_a):
    free = KD + POSITION
    results = fitting.fit_batch(draws.astype(np.float32), perturbed(scene_a, free), free,
                                noise="poisson")
    truth = theta_of(scene_a, free)
    z = np.stack([(flat(r.value, free) - truth) / flat(r.stderr, free) for r in results])
    return results, z


def test_poisson_fits_weight_by_the_model_and_count_no_background(poisson_draws, scene_a,
                                                                  monkeypatch):
    """With weights 1 / sqrt(mu) the residual variance is 1 / PHOTONS (by construction),
    and each fit lies within its standard errors of the truth, without bias. Weights
    from the observations (POISSON_PASSES = 0) miss both."""
    assert float(np.mean(poisson_draws == 0)) > 0.2  # background
    results, z = poisson_study(poisson_draws, scene_a)
    assert all(r.success for r in results)
    s2 = np.mean([r.residual_variance for r in results])
    assert abs(s2 * PHOTONS - 1.0) < 0.1, s2 * PHOTONS
    n = len(results)
    assert np.all(np.abs(z.mean(axis=0)) < 3.0 / np.sqrt(n)), z.mean(axis=0)
    monkeypatch.setattr(fitting._fit, "POISSON_PASSES", 0)
    old, z_old = poisson_study(poisson_draws, scene_a)
    s2_old = np.mean([r.residual_variance for r in old])
    assert abs(s2_old * PHOTONS - 1.0) > 0.1 or np.any(np.abs(z_old.mean(axis=0))
                                                       > 3.0 / np.sqrt(n))


def test_negative_targets_are_an_error_under_poisson_noise(scene_a, target_a):
    dark = np.asarray(target_a) - 0.5  # a dark frame subtracted twice, say
    n = int((dark < 0).sum())
    with pytest.raises(FitError, match=rf"{n} negative value\(s\) \(the lowest "
                                       rf"{dark.min():.4g}\): Poisson noise has none"):
        fitting.fit(dark, scene_a, KD, noise="poisson")
    mask = np.ones(dark.shape[:2], bool)
    mask[(dark < 0).any(axis=-1)] = False  # masked pixels do not count
    if mask.any():
        fitting.fit(dark, scene_a, KD, noise="poisson", mask=mask, max_steps=1)


def test_a_noise_free_fit_says_its_errors_measure_rounding(scene_a, target_a):
    """A noise-free target (rendered by the model) fitted without sigma: the residual
    variance is rounding, so the scaled standard errors (~1e-10 in float32) measure
    rounding; the fit says so, and profile refuses intervals in units of that variance
    (they had excluded the estimate: ka[g] = [0.0493, 0.0493] about a fit's 0.0993).
    Noise 1e-3 (~1e4 epsilons of the values) gets no such warning; with sigma given the
    profile is in noise units and runs."""
    clean = fitting.fit(target_a, scene_a, KD)
    assert only_rounding(clean)
    with pytest.raises(FitError, match=r"^the fit's residuals are at the rounding level of "
                                       r"the target's values \(loss .*; a noise-free "
                                       r"target\?\): .*give sigma \(the noise level\)$"):
        fitting.profile(target_a, scene_a, KD, ["materials.red.kd[r]"], result=clean)
    noisy = target_a + 1e-3 * np.random.default_rng(3).standard_normal(target_a.shape)
    res = fitting.fit(noisy, scene_a, KD)
    assert not any("rounding level" in w for w in res.warnings), res.warnings
    given = fitting.fit(target_a, scene_a, KD, sigma=1e-3)
    assert not any("rounding level" in w for w in given.warnings), given.warnings
    p = fitting.profile(target_a, scene_a, KD, ["materials.red.kd[r]"], result=given,
                        sigma=1e-3)["materials.red.kd[r]"]
    assert p.lower < clean.value["materials.red.kd"][0] < p.upper


def test_nan_pixels_are_an_error_by_default(scene_a, target_a):
    bad = target_a.copy()
    bad[3, 5, 1] = np.nan
    bad[10, 10] = np.inf
    with pytest.raises(FitError, match=r"2 pixels with NaN or inf.*nan_policy='mask'"):
        fitting.fit(bad, scene_a, KD)
    with pytest.raises(FitError, match=r"nan_policy = 'drop'"):
        fitting.fit(bad, scene_a, KD, nan_policy="drop")
    one = target_a.copy()
    one[0, 0, 2] = -np.inf  # (had read "1 pixels")
    with pytest.raises(FitError, match=r"^target image has 1 pixel with NaN or inf values"):
        fitting.fit(one, scene_a, KD)


def test_nan_pixels_can_be_masked(scene_a, target_a):
    bad = target_a.copy()
    bad[14:18, 12:20] = np.nan  # on the sphere
    res = fitting.fit(bad, perturbed(scene_a, MATERIAL), MATERIAL, nan_policy="mask")
    assert res.success
    assert res.n_residuals == 3 * (W * H - 32)
    assert rel_err(res, scene_a, MATERIAL) < RECOVERY_RTOL


def test_a_mask_file_that_cannot_be_read_is_a_fit_error(scene_a, target_a, tmp_path):
    """A mask path that does not exist, or is not an image, is a FitError naming option
    mask (it had been the image reader's ImageIOError, which names no option)."""
    missing = tmp_path / "missing.png"
    # the path once (it had read "mask = '.../missing.png': .../missing.png: file does ...")
    with pytest.raises(FitError) as info:
        fitting.fit(target_a, scene_a, KD, mask=missing)
    assert str(info.value) == f"mask {missing}: file does not exist"
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    with pytest.raises(FitError) as info:
        fitting.fit(target_a, scene_a, KD, mask=str(junk))
    assert str(info.value).startswith(f"mask {junk}: ")
    assert str(info.value).count(str(junk)) == 1


def test_unknown_parameter_name_lists_valid_names(scene_a, target_a):
    with pytest.raises(FitError, match=r"unknown parameter name 'materials\.blue\.kd'"
                                       r".*Valid names: .*materials\.red\.kd.*lights\.0\."):
        fitting.fit(target_a, scene_a, ["materials.blue.kd"])
    with pytest.raises(FitError, match=r"Did you mean materials\.red\.kd"):
        fitting.fit(target_a, scene_a, "materials.red.kdd")


@pytest.mark.parametrize("free", [[], "", " , "])
def test_empty_free_set(scene_a, target_a, free):
    with pytest.raises(FitError, match="free set is empty"):
        fitting.fit(target_a, scene_a, free)


def test_initial_value_outside_its_bounds(scene_a, target_a):
    s = with_leaves(scene_a, **{"materials.ka": [[1.5] * 3, [0.1] * 3]})
    with pytest.raises(FitError, match=r"initial value of materials\.red\.ka = \[1\.5, 1\.5, "
                                       r"1\.5\] is outside its bounds \[0, 1\]"):
        fitting.fit(target_a, s, ["materials.red.ka"])
    with pytest.raises(FitError, match=r"lights\.0\.position .*outside its bounds \[-1, 1\]"):
        fitting.fit(target_a, scene_a, POSITION, boxes={"lights.0.position": (-1, 1)})
    # a radius is bounded above 1e-6, which every ray misses and scene files refuse (a fit
    # could have written a scene that does not load); small values are shown as they are
    s = with_leaves(scene_a, **{"spheres.radius": [5e-7]})
    with pytest.raises(FitError, match=re.escape("initial value of spheres.0.radius = [5e-07] "
                                                 "is outside its bounds (1e-06, inf)")):
        fitting.fit(target_a, s, ["spheres.0.radius"])


def test_other_bad_options(scene_a, target_a, tmp_path):
    # a pathlib.Path mask is a path (audit: a TypeError from `>`), read like a str
    small = tmp_path / "small.png"
    dp.save_image(small, np.ones((4, 4, 3), np.float32))
    with pytest.raises(FitError, match=re.escape(f"mask {small}: shape (4, 4) does not match")):
        fitting.fit(target_a, scene_a, KD, mask=small)
    with pytest.raises(FitError, match=re.escape("mask = array(['a', 'b'], dtype=object): must "
                                                 "be a bool (H, W) array")):
        fitting.fit(target_a, scene_a, KD, mask=np.array(["a", "b"], dtype=object))
    with pytest.raises(FitError, match="solver = 'newton'"):
        fitting.fit(target_a, scene_a, KD, solver="newton")
    with pytest.raises(FitError, match=r"box given for parameters that are not free"):
        fitting.fit(target_a, scene_a, KD, boxes={"lights.0.position": (0, 1)})
    # (a component's box, its vector free as a whole, had read "not free")
    with pytest.raises(FitError, match=re.escape(
            "box given for materials.red.kd[r], a component of materials.red.kd, which is "
            "free as a whole: a component's box applies when it is free by itself (free "
            "materials.red.kd[r]); or give materials.red.kd one box")):
        fitting.fit(target_a, scene_a, KD, boxes={"materials.red.kd[r]": (0.1, 0.9)})
    with pytest.raises(FitError, match=r"mask shape \(4, 4\)"):
        fitting.fit(target_a, scene_a, KD, mask=np.ones((4, 4), bool))
    # a list of masks (one per target, as weights may be) had been stacked into one array:
    # "mask shape (2, 32) does not match the target image (32, 32)"
    with pytest.raises(FitError, match=re.escape("mask: a list of 2 masks; one mask is shared "
                                                 "by every target")):
        fitting.fit_multi([target_a, target_a], [scene_a, scene_a], KD,
                          mask=[np.ones((H, W), bool)] * 2)
    # a list of rows is one mask, as before
    rows = np.ones((H, W), bool)
    rows[:, :3] = False
    assert fitting.fit(target_a, scene_a, KD, mask=list(rows)).n_residuals == H * (W - 3) * 3
    with pytest.raises(FitError, match="every pixel is masked out"):
        fitting.fit(target_a, scene_a, KD, mask=np.zeros((H, W), bool))
    with pytest.raises(FitError, match="sigma = -1"):
        fitting.fit(target_a, scene_a, KD, sigma=-1.0)
    with pytest.raises(FitError, match="2 targets but 1 scenes"):
        fitting.fit_multi([target_a, target_a], [scene_a], KD)


def test_scenes_and_options_set_by_hand_are_taken_as_meant(scene_a, target_a):
    """A review of the Python API: values set into a scene by hand, and options given as
    JAX scalars or nested lists, had failed deep inside the fit."""
    truth = np.asarray(scene_a.materials.kd[0], np.float64)
    f32 = scene_a.astype(jnp.float32)
    target = np.asarray(render(f32), np.float64)
    # a float64 value in a float32 scene (under x64): the state of the solve had changed
    # type in its loop, an error from inside optimistix; the scene is fitted in float64
    mixed = eqx.tree_at(lambda s: s.materials.kd, f32,
                        jnp.asarray([[0.6, 0.2, 0.2], [0.3, 0.6, 0.3]], jnp.float64))
    res = fitting.fit(target, mixed, KD)
    assert res.success and res.scene.camera.eye.dtype == jnp.float64
    np.testing.assert_allclose(res.value[KD[0]], truth, atol=1e-5)
    # a list (eqx.tree_at's edit) and a Python float had been "'float' object is not
    # subscriptable"
    listed = eqx.tree_at(lambda s: s.materials.kd, scene_a, [[0.6, 0.2, 0.2], [0.3, 0.6, 0.3]])
    np.testing.assert_allclose(fitting.fit(target_a, listed, KD).value[KD[0]], truth,
                               atol=1e-6)
    fov = eqx.tree_at(lambda s: s.camera.fov_y, scene_a, 44.0)
    res = fitting.fit(target_a, fov, ["camera.fov_y"])
    assert res.value["camera.fov_y"] == pytest.approx(float(scene_a.camera.fov_y), abs=1e-6)
    with pytest.raises(FitError, match=r"the initial scene's materials\.kd has dtype float16"):
        fitting.fit(target_a, eqx.tree_at(lambda s: s.materials.kd, scene_a,
                                          jnp.ones((2, 3), jnp.float16)), KD)
    # a JAX scalar sigma (jnp.std(...)) is a number, as numpy's is
    a = fitting.fit(target_a, scene_a, KD, sigma=jnp.float64(0.01))
    b = fitting.fit(target_a, scene_a, KD, sigma=0.01)
    np.testing.assert_array_equal(a.stderr[KD[0]], b.stderr[KD[0]])
    # one image given as a nested list is not a batch of its rows
    with pytest.raises(FitError, match=re.escape(f"targets of shape ({H}, {W}, 3): fit_batch "
                                                 f"needs a batch")):
        fitting.fit_batch(np.asarray(target_a).tolist(), scene_a, KD)
    w = np.ones((H, W))
    w[1, 2], w[3, 4] = np.inf, -1.0
    with pytest.raises(FitError, match=re.escape(f"weights must be finite and >= 0: 2 of "
                                                 f"{H * W} are not (the first: inf)")):
        fitting.fit(target_a, scene_a, KD, weights=w)


def test_fixed_values_a_scene_file_may_not_hold_are_refused(scene_a, target_a):
    """Values set by hand that load_scene refuses (SPEC sections 2-4: radius > 0, alpha >
    0, attenuation not all zero) had been fitted around silently where they were fixed
    (a sphere of radius -1 renders as one of radius 1, with inward normals)."""
    cases = [
        (lambda s: s.spheres.radius, -1.0, r"\[\[spheres\]\] #0 radius = -1(\.0)?: must be > 0"),
        (lambda s: s.materials.alpha, 0.0,
         r"\[materials\.red\] alpha = 0(\.0)?: must be > 0"),
        (lambda s: s.lights.attenuation, 0.0,
         r"\[\[lights\]\] #0 \(point\) attenuation = \[0\.0, 0\.0, 0\.0\]: must not be "
         r"all zero"),
    ]
    for where, value, message in cases:
        bad = eqx.tree_at(where, scene_a, jnp.full_like(where(scene_a), value))
        with pytest.raises(FitError, match=rf"^the initial scene: {message} \(load_scene "
                                           rf"refuses such a scene\)"):
            fitting.fit(target_a, bad, KD)
        with pytest.raises(FitError, match=rf"^scenes\[1\]: {message}"):
            fitting.fit_multi([target_a, target_a], [scene_a, bad], KD)
    with pytest.raises(FitError, match=r"the initial scene's camera\.fov_y = 0(\.0)?: must be "
                                       r"in \(0, 180\)"):
        fitting.fit(target_a, scene_a.replace_camera(fov_y=0.0), KD)


def test_option_values_the_fit_cannot_use_are_named(scene_a, target_a):
    scene_nan = with_leaves(scene_a, **{"materials.ks": jnp.asarray(scene_a.materials.ks)
                                        .at[0, 1].set(jnp.nan)})
    cases = [
        (dict(starts=2.5), "starts = 2.5: must be an integer in [1, 100000]"),
        (dict(starts="3"), "starts = '3': must be an integer in [1, 100000]"),
        # (1e9 starts ran silently for minutes; 1e10 steps overflowed the int32 counter)
        (dict(starts=10**9), "starts = 1000000000: must be an integer in [1, 100000]"),
        (dict(max_steps=10**10), "max_steps = 10000000000: must be an integer in [1, "
                                 "100000000]"),
        (dict(seed=-1), "seed = -1: must be an integer in [0, 2**32)"),
        # (a numpy scalar had read np.int64(0) once numpy's legacy printing was off)
        (dict(max_steps=np.int64(0)), "max_steps = 0: must be an integer in [1, 100000000]"),
        # (and those _check_options names: they had read np.int64(0) still)
        (dict(starts=np.int64(0)), "starts = 0: must be an integer in [1, 100000]"),
        (dict(seed=np.int64(-1)), "seed = -1: must be an integer in [0, 2**32)"),
        (dict(rcond=np.float32(2.0)), "rcond = 2.0: must be a number in (0, 1)"),
        (dict(rcond=2.0), "rcond = 2.0: must be a number in (0, 1)"),
        (dict(rtol=float("nan")), "rtol = nan: must be a finite number >= 0"),
        (dict(learning_rate=-0.1), "learning_rate = -0.1: must be a finite number > 0"),
        (dict(sigma=float("inf")), "sigma = inf: must be a finite number > 0"),
        (dict(sigma=np.full((H, W), 0.01)), "for per-pixel sigmas pass weights = 1 / sigma"),
        (dict(sigma=0.01, noise="poisson"), "it does not go with noise = 'poisson'"),
        (dict(noise="poisson", poisson_floor=0.0), "poisson_floor = 0.0: must be a finite"),
        # (the linear shot-noise weights had been put on sRGB-encoded residuals: standard
        # errors off by up to 2.4x, a 95 % interval covering 44 %; a review)
        (dict(noise="poisson", space="srgb"), "noise = 'poisson' weights by the shot noise "
         "of linear values: it does not go with space = 'srgb' (whose residuals are "
         "sRGB-encoded)"),
        # (an unknown space with poisson had been called sRGB-encoded)
        (dict(noise="poisson", space="log"), "space = 'log': must be one of linear, srgb"),
        (dict(nan_policy="drop"), "nan_policy = 'drop': must be 'error' or 'mask'"),
        # clip: "x" was a bare TypeError, nan censored nothing, 0 censored everything
        (dict(clip="x"), "clip = 'x': must be a finite number > 0"),
        (dict(clip=float("nan"), saturation_aware=True), "clip = nan: must be a finite"),
        (dict(clip=0.0, saturation_aware=True), "clip = 0.0: must be a finite number > 0"),
        # (was true: a string is truthy)
        (dict(saturation_aware="no"), "saturation_aware = 'no': must be True or False"),
        # the sRGB comparison clips to [0, 1]: censored values had been pulled up forever
        (dict(clip=2.0, saturation_aware=True, space="srgb"),
         "clip = 2.0 with space = 'srgb': the sRGB comparison clips values to [0, 1]"),
        (dict(boxes={"materials.red.kd": (0, 1, 2)}), "must be a pair (lo, hi) of numbers"),
        (dict(boxes={"materials.red.kd": (-5, 5)}), "(-5, 5): must lie within its bounds [0, 1]"),
        # (were a TypeError, numpy's ValueError, and accepted without a word)
        (dict(boxes=[1, 2]), "boxes = [1, 2]: must be a dict {parameter name: (lo, hi)}"),
        (dict(weights="w"), "weights = 'w': must be an array of numbers (H, W) or (H, W, 3)"),
        (dict(scale_covariance="yes"), "scale_covariance = 'yes': must be None (scale unless "
                                       "sigma is given), True or False"),
        # 0 had passed the check (0 == False) and then scaled the covariance (not `is False`)
        (dict(scale_covariance=0), "scale_covariance = 0: must be None"),
        (dict(scale_covariance=1), "scale_covariance = 1: must be None"),
    ]
    for options, message in cases:
        with pytest.raises(FitError, match=re.escape(message)):
            fitting.fit(target_a, scene_a, KD, **options)
    with pytest.raises(FitError, match=re.escape("free = None: must be parameter names")):
        fitting.fit(target_a, scene_a, None)
    with pytest.raises(FitError, match=re.escape("shape (): it must be an (H, W, 3) array")):
        fitting.fit(np.float32(0.5), scene_a, KD)
    with pytest.raises(FitError, match=re.escape("the initial scene's materials.ks = ")):
        fitting.fit(target_a, scene_nan, ["lights.0.position"])
    with pytest.raises(FitError, match=re.escape("fit_batch was given no targets")):
        fitting.fit_batch([], scene_a, KD)
    with pytest.raises(FitError, match=re.escape("fit_batch needs a batch (B, H, W, 3)")):
        fitting.fit_batch(target_a, scene_a, KD)
    # items of different render switches or sizes (audit: a pytree error from stacking)
    blinn = scene_a.replace_options(model="blinn-phong")
    with pytest.raises(FitError, match=re.escape(
            "item 1's scene differs from item 0's in options.model = 'phong' against "
            "'blinn-phong'")):
        fitting.fit_batch(np.stack([target_a] * 2), [scene_a, blinn], KD)
    twice = scene_a.replace_options(samples=2)
    with pytest.raises(FitError, match=re.escape("in options.samples = 1 against 2")):
        fitting.fit_batch(np.stack([target_a] * 2), [scene_a, twice], KD)
    # a path where an array or a scene belongs (audit: a numpy TypeError, AttributeError)
    with pytest.raises(FitError, match=re.escape(
            "the initial scene must be a diffphong.Scene, not str 'base.toml' "
            "(diffphong.load_scene reads a scene file)")):
        fitting.fit(target_a, "base.toml", KD)
    with pytest.raises(FitError, match=re.escape(
            "scenes must be a list of diffphong.Scene, one per target, not Scene (fitting.fit "
            "fits one image)")):
        fitting.fit_multi(target_a, scene_a, KD)
    with pytest.raises(FitError, match=re.escape("targets of shape (32, 32, 3): fit_multi "
                                                 "needs a list of (H, W, 3) images")):
        fitting.fit_multi(target_a, [scene_a], KD)
    with pytest.raises(FitError, match=re.escape("scenes[1] must be a diffphong.Scene, not "
                                                 "NoneType None")):
        fitting.fit_multi([target_a, target_a], [scene_a, None], KD)
    with pytest.raises(FitError, match=re.escape("target image = 't.exr': must be an image "
                                                 "array")):
        fitting.fit("t.exr", scene_a, KD)
    # which of several targets is wrong
    bad = np.asarray(target_a).copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(FitError, match=re.escape("targets[1]: target image has 1 pixel "
                                                 "with NaN")):
        fitting.fit_multi([target_a, bad], [scene_a, scene_a], KD)


def test_lm_fits_with_large_weights_in_float32(scene_a, target_a):
    """sigma = 1e-5 (weights 1e5): J^T J ~ 1e10, so the first trust-region size (1 / its
    damping) is ~1e-8, below float32's eps, which LM had taken for no step at all: every
    step was 0 and the fit ended 'stalled' at its start (re-audit). It recovers kd."""
    s32 = scene_a.astype(jnp.float32)
    res = fitting.fit(target_a, perturbed(s32, KD), KD, sigma=1e-5)
    assert res.success, res.status
    np.testing.assert_allclose(res.value["materials.red.kd"],
                               np.asarray(s32.materials.kd[0], np.float64), rtol=1e-5)


def test_weights_the_working_float_cannot_hold_are_an_error():
    """float32 (by hand): 1 / 1e300 = 1e-300 is 0 there (below 1.18e-38), and the fit saw
    no data and reported success; 1 / 1e20 makes residuals ~1.5e-20, whose squares (2e-40)
    underflow; sigma = 1e-30 makes them ~1.5e30, whose squares (2e60) overflow 3.4e38, as
    do target values of 1e30 at weight 1 (the loss was inf from the first step). Allowed:
    sigma = 0.01 over values up to 1 (~150^2 x 12); the tail of a soft weight map below
    1.18e-38 (0 in float32, as if masked: review); one HDR value of 1e16 among 3e6
    (its square 1e32 is the sum)."""
    from fitting._fit import _check_weighted_range

    y = np.full((2, 2, 3), 0.5)
    ones = np.ones_like(y)
    tiny = float(np.finfo(np.float32).tiny)
    cases = [
        (ones / 1e300, 1e300, f"sigma = 1e+300 (weights 1 / sigma): every weight (at most "
                              f"1e-300) is 0 in float32 (below {tiny:.3g})"),
        (ones / 1e20, 1e20, "sigma = 1e+20 (weights 1 / sigma): the weighted residuals are "
                            "at most ~1.5e-20, whose squares float32 cannot resolve"),
        (ones / 1e-30, 1e-30, "the weighted residuals (up to ~1.5e+30: target values up to "
                              "0.5, sigma = 1e-30 (weights 1 / sigma) up to 1e+30) overflow "
                              "float32 when squared and summed (~2.7e+61)"),
    ]
    for w, sigma, message in cases:
        with pytest.raises(FitError, match=re.escape(message)):
            _check_weighted_range(y, w, np.float32, sigma)
    huge = y.copy()
    huge[0, 0, 0] = 1e30
    with pytest.raises(FitError, match=re.escape("target values up to 1e+30, the weights up "
                                                 "to 1)")):
        _check_weighted_range(huge, ones, np.float32, None)
    # the advice names only what the caller gave (the CLI has no weights flag)
    for weighted, advice in [(True, "rescale the target, or give smaller weights"),
                             (False, "rescale the target")]:
        with pytest.raises(FitError) as info:
            _check_weighted_range(huge, ones, np.float32, None, weighted)
        assert str(info.value).endswith(f"(~1e+60): {advice}")
    # weights from option variance (1 / sqrt(1e40) = 1e-20, 1 / sqrt(1e-60) = 1e30): the
    # message names it and the advice is about it, not about weights the user did not give
    with pytest.raises(FitError, match=re.escape(
            "the weights 1 / sqrt(variance): the weighted residuals are at most ~1.5e-20, "
            "whose squares float32 cannot resolve (below 1.18e-38): the loss would be 0; "
            "give a smaller variance")):
        _check_weighted_range(y, ones / np.sqrt(1e40), np.float32, None, False, True)
    with pytest.raises(FitError) as info:
        _check_weighted_range(y, ones / np.sqrt(1e-60), np.float32, None, True, True)
    assert "the weights 1 / sqrt(variance) times the given weights up to 1e+30" in str(
        info.value)
    assert str(info.value).endswith("rescale the target, or give a larger variance")
    _check_weighted_range(y, ones / 0.01, np.float32, 0.01)
    _check_weighted_range(huge, ones, np.float64, None)  # 1e60: fine in float64
    _check_weighted_range(y, np.zeros_like(y), np.float32, None)  # all masked: elsewhere
    soft = np.exp(-np.linspace(0.0, 15.0, 64) ** 2)[:, None, None] * np.ones((64, 64, 3))
    assert soft.min() < tiny < soft.max()
    _check_weighted_range(np.full((64, 64, 3), 0.5), soft, np.float32, None)
    hdr = np.full((1000, 1000, 3), 0.5)
    hdr[0, 0, 0] = 1e16
    _check_weighted_range(hdr, np.ones_like(hdr), np.float32, None)


def test_a_known_sigma_gives_absolute_errors_and_checks_chi2(noise_study, scene_a):
    """With ``sigma`` the covariance is (J^T J)^-1 of residuals in sigmas: the standard
    errors scale with sigma (by hand: 5x for sigma 5x), and chi^2 / dof far from 1 is
    named; without it they are scaled by the residuals and do not depend on it."""
    noisy, _, _ = noise_study
    y, start = noisy[0], perturbed(scene_a, KD)  # only the fitted values are off
    right = fitting.fit(y, start, KD, sigma=SIGMA)
    wrong = fitting.fit(y, start, KD, sigma=5 * SIGMA)
    pooled = fitting.fit(y, start, KD)
    np.testing.assert_allclose(wrong.stderr[KD[0]], 5 * right.stderr[KD[0]], rtol=1e-3)
    np.testing.assert_allclose(pooled.stderr[KD[0]], right.stderr[KD[0]], rtol=0.1)
    dof = right.n_residuals - 3
    assert abs(right.residual_variance - 1) < 5 * np.sqrt(2 / dof)
    assert not any("chi^2" in w for w in right.warnings)
    assert wrong.residual_variance == pytest.approx(right.residual_variance / 25, rel=1e-3)
    factor = 1 / np.sqrt(wrong.residual_variance)  # ~5
    assert any(w.startswith("chi^2 / dof = 0.04") and f"too large by ~{factor:.3g}x" in w
               for w in wrong.warnings), wrong.warnings


def test_a_fit_in_a_local_minimum_is_pointed_to_several_starts():
    """A start on ks = 0 of the red sphere (ks, alpha, kd and the light free, 24 x 18, the
    review's case): the solve ends in the other corner (ks at 1, alpha ~2x the truth), a
    local minimum that no local test can see; its chi^2 / dof with the true sigma says so
    and names several starts, which find the fit from the truth."""
    scene = helpers.example_scene(24, 18)
    free = ["materials.red.kd", "materials.red.ks", "materials.red.alpha",
            "lights.0.position"]
    y = np.asarray(render(scene), np.float64) + SIGMA * np.random.default_rng(0) \
        .standard_normal((18, 24, 3))
    ks = jnp.asarray(scene.materials.ks)
    on_bound = with_leaves(scene, **{"materials.ks": ks.at[0].set(0.0)})
    corner = fitting.fit(y, on_bound, free, sigma=SIGMA)
    best = fitting.fit(y, scene, free, sigma=SIGMA)
    assert corner.loss > 1.5 * best.loss and np.all(corner.value["materials.red.ks"] > 0.9)
    assert any(w.startswith("chi^2 / dof") and "or the fit ended in a local minimum "
               "(several starts: starts=8)" in w for w in corner.warnings), corner.warnings
    # (without sigma there is no chi^2 to tell: the bounds' warning names several starts)
    assert any("ended at a bound" in w and "local minimum's corner, which several starts "
               "(starts=8) tell" in w for w in corner.warnings), corner.warnings
    assert not any(w.startswith("chi^2") for w in best.warnings)
    again = fitting.fit(y, on_bound, free, sigma=SIGMA, starts=8)
    assert again.loss == pytest.approx(best.loss, rel=1e-4)


def test_a_value_at_its_bound_is_named(scene_a):
    """A truth of ks = 0 (a matte sphere): the fit ends at the bound, where a symmetric
    standard error says nothing about the one-sided uncertainty."""
    ks = jnp.asarray(scene_a.materials.ks)
    truth = with_leaves(scene_a, **{"materials.ks": ks.at[0].set(0.0)})
    start = with_leaves(scene_a, **{"materials.ks": ks.at[0].set(0.3)})
    r = fitting.fit(render(truth), start, ["materials.red.ks"])
    assert np.all(flat(r.value, ["materials.red.ks"]) < 1e-4)
    assert any(w.startswith("materials.red.ks[r] = ") and "ended at a bound" in w
               for w in r.warnings), r.warnings


def test_stall_test_by_hand():
    """ks (three [0, 1] values) at its lower bound, loss |r|^2 with J^T J = I: a
    Gauss-Newton step within the bounds, d = min(-g, 1) per component, lowers the loss by
    -(2 g d + d^2) per component."""
    from fitting._fit import STALL_SIGMAS, stalled

    view = fitting.ParamView(fitting.resolve(helpers.example_scene(8, 8),
                                             ["materials.red.ks"]))
    assert view.size == 3 and STALL_SIGMAS**2 == 25
    theta, h = np.zeros(3), np.eye(3)
    # -g = 3: d = 1 (the bound), 2 * 3 - 1 = 5 per component, 15 in all: < 25 variances,
    # but the values sit on their bound with the loss falling inward (a drop of more than
    # 0.1 variances along one of them): stalled
    drop, moved = stalled(view, theta, h, np.full(3, -3.0), 1e3, 10**6, absolute=True)
    assert drop == pytest.approx(15.0) and sorted(moved) == [0, 1, 2]
    # inside the bounds (0.5), 15 variances are no stall; nor a drop of 0.1 at the bound
    assert stalled(view, np.full(3, 0.5), h, np.full(3, -3.0), 1e3, 10**6,
                   absolute=True) is None
    assert stalled(view, theta, h, np.full(3, -0.03), 1e3, 10**6, absolute=True) is None
    # -g = 20: 39 per component, 117 in all (> 1 % of rss = 10)
    drop, moved = stalled(view, theta, h, np.full(3, -20.0), 1e3, 10**6, absolute=True)
    assert drop == pytest.approx(117.0) and sorted(moved) == [0, 1, 2]
    # one component pulled inward, two pushed outward (held at the bound): 39
    drop, moved = stalled(view, theta, h, np.array([20.0, -20.0, 20.0]), 1e3, 10**6,
                          absolute=True)
    assert drop == pytest.approx(39.0) and moved == [1]
    assert stalled(view, theta, h, np.full(3, 20.0), 1e3, 10**6, absolute=True) is None
    # ... and 100 times the rounding level of rss must be below the drop
    assert stalled(view, theta, h, np.full(3, -20.0), 1e3, 10**6, absolute=True,
                   floor=2.0) is None
    # pooled variance rss / (n - p) = 1, but 117 is below 1 % of rss = 200 (at 0.5: the
    # values on their bound, pulled inward, are a stall whatever rss)
    assert stalled(view, np.full(3, 0.5), h, np.full(3, -20.0), 2e4, 2 * 10**4 + 3,
                   absolute=False) is None
    # a target reproduced within the solver's tolerance (rss at or below ``exact``) is
    # not stalled, however large the step's drop in units of its (tiny) variance
    assert stalled(view, theta, h, np.full(3, -20.0), 1e3, 10**6, absolute=True,
                   exact=1e3) is None


def test_noise_free_fits_of_first_order_solvers_are_not_stalled(scene_a, target_a):
    """BFGS on a noise-free target ends within its tolerance of the truth (loss ~1e-24 in
    float64), where the stall test's unit, the residual variance, is as small: it had
    reported 'stalled' (success False) with the right values (a review)."""
    free = KD + POSITION
    for solver in ("bfgs", "adam"):
        res = fitting.fit(target_a, perturbed(scene_a, free, lo=0.1, hi=0.2), free,
                          solver=solver)
        assert res.status == "successful" and res.success, (solver, res.warnings)
        assert rel_err(res, scene_a, free) < 1e-5, solver


def test_a_fit_driven_into_saturation_resumes_and_recovers(noise_study, scene_a,
                                                           monkeypatch):
    """kd started at 0.99: the first LM step jumps to kd ~ 0 (sigmoid saturation, where
    the derivative vanishes) and the solve stopped there, reporting success. It resumes
    from inside the bounds; without resumes the fit says it stalled."""
    noisy, _, _ = noise_study
    y = noisy[0]
    kd = jnp.asarray(scene_a.materials.kd)
    start = with_leaves(scene_a, **{"materials.kd": kd.at[0].set(0.99)})
    truth = theta_of(scene_a, KD)
    r = fitting.fit(y, start, KD, sigma=SIGMA)
    assert r.success and r.status == "successful"
    assert np.all(np.abs(flat(r.value, KD) - truth) < 4 * flat(r.stderr, KD))
    monkeypatch.setattr(fitting._fit, "RESUMES", 0)
    stuck = fitting.fit(y, start, KD, sigma=SIGMA)
    if np.all(np.abs(flat(stuck.value, KD) - truth) < 4 * flat(stuck.stderr, KD)):
        pytest.skip("this draw's first step did not saturate")
    assert not stuck.success and stuck.status == "stalled"
    assert stuck.warnings[0].startswith("stalled: not a minimum: a step within the bounds, "
                                        "mostly along materials.red.kd[")


# ----------------------------------------------------------------------------- result


def test_result_report(material_fit, scene_a, tmp_path):
    res = material_fit
    assert res.names == MATERIAL
    assert set(res.value) == set(res.initial) == set(res.stderr) == set(MATERIAL)
    assert res.value["materials.red.kd"].shape == (3,)
    assert res.value["materials.red.alpha"].shape == (1,)
    assert res.covariance.shape == (10, 10)
    assert res.iterations > 0 and res.time_s > 0
    # The fitted scene renders the target.
    assert np.allclose(render(res.scene), render(scene_a), atol=1e-7)
    table = res.table()
    assert "materials.red.kd[g]" in table and "materials.red.alpha" in table
    check_table(res, table)
    truth = {n: theta_of(scene_a, [n]) for n in MATERIAL}
    check_table(res, res.table(truth=truth), truth)
    with pytest.raises(TypeError, match="truth must be a dict"):
        res.table(truth="x")  # (was a KeyError)
    with pytest.raises(ValueError, match=re.escape("truth['materials.red.ka'] has 2 value(s); "
                                                   "the parameter has 3")):
        res.table(truth={n: [1.0, 2.0] for n in MATERIAL})  # (was an IndexError)
    # one number stands for every component, as a scene file's ks = 0.5 does (had been
    # refused: "has 1 value(s)")
    ones = {n: 0.25 for n in MATERIAL}
    check_table(res, res.table(truth=ones),
                {n: np.full(res.value[n].shape, 0.25) for n in MATERIAL})
    import json

    path = tmp_path / "report.json"
    res.to_json(path)
    rep = json.loads(path.read_text())
    assert rep["status"] == "successful" and rep["iterations"] == res.iterations
    assert rep["parameters"]["materials.red.alpha"]["value"] == pytest.approx(32.0, rel=1e-6)
    assert rep["parameters"]["materials.red.kd"]["initial"] == pytest.approx(
        res.initial["materials.red.kd"].tolist())


def check_table(res, table, truth=None):
    """``res.table()`` read back: a header, a rule, then one row per component, in the
    order of the free names and their components (r, g, b), whose numbers are the result's
    initial value and estimate (``.5g``), standard error (``.3g``) and, when given, the
    truth (``.5g``), each equal to them within half a unit in its last printed digit."""

    def near(printed, want, digits):
        tol = 0.5 * 10.0 ** (np.floor(np.log10(abs(printed))) - digits + 1) if printed else 0
        return abs(printed - want) <= tol * (1 + 1e-9) + 1e-300

    lines = table.splitlines()
    head = ["parameter"] + (["true"] if truth is not None else []) + [
        "initial", "fitted", "std.", "error"]
    assert lines[0].split() == head and set(lines[1]) == {"-"}
    labels = [n + c for n in res.names
              for c in (["[r]", "[g]", "[b]"] if res.value[n].size == 3 else [""])]
    rows = lines[2:]
    assert [r.split()[0] for r in rows] == labels
    columns = [(res.initial, 5), (res.value, 5)]
    if truth is not None:
        columns.insert(0, (truth, 5))
    for row, k in zip(rows, range(len(labels))):
        *numbers, pm, se = row.split()[1:]
        assert pm == "+-", row
        for printed, (source, digits) in zip(numbers, columns, strict=True):
            assert near(float(printed), flat(source, res.names)[k], digits), (row, source)
        assert near(float(se), flat(res.stderr, res.names)[k], 3), row


# ------------------------------------------------------ identifiability from Gram matrices
# Hand-made J^T J: the expectations are arithmetic on them, independent of any fit.


def test_a_gram_matrix_that_is_not_finite_is_a_fit_error():
    """A NaN or inf derivative (a renderer defect) had reached numpy's eigensolver, whose
    bare LinAlgError named nothing; the error names the values."""
    gram = np.array([[4.0, 1.0, 0.0], [1.0, np.nan, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(FitError, match=r"^the images' derivatives with respect to b\[r\] "
                                       r"are not finite"):
        fitting.analyse_gram(gram, 10.0, ["a", "b[r]", "c"], ["a", "b", "c"], 100)
    gram[1, 1], gram[2, 2] = 1.0, np.inf
    with pytest.raises(FitError, match=r"with respect to c are not finite"):
        fitting.analyse_gram(gram, 10.0, ["a", "b[r]", "c"], ["a", "b", "c"], 100)


def test_a_component_too_weak_to_measure_is_unidentifiable():
    """Column scaling hides a tiny column that is not collinear with the others (an audit:
    a highlight masked out left ks with a standard error of 4e9 and no warning)."""
    gram = np.diag([4.0, 1e-18, 0.0])
    u = fitting.analyse_gram(gram, 10.0, ["a", "b[r]", "c"], ["a", "b", "c"], 100)
    assert not u.identifiable
    assert u.stderr[0] == pytest.approx(np.sqrt(10.0 / 97 / 4.0))  # s^2 / G_aa
    assert np.isinf(u.stderr[1]) and np.isinf(u.stderr[2])
    assert np.isnan(u.covariance[1, 1]) and np.isnan(u.covariance[0, 2])
    assert u.warnings == [
        "b[r] is not identifiable from these data: across its range (bounds, or a box) it "
        "changes the images by at most 5e-10 of what the most influential value does "
        "(below rcond)",
        "c is not identifiable from these data: the images do not change with it at any "
        "pixel the fit weighs (also the case for a value that acts only through a hard "
        "edge, such as a spot's cutoff with smooth = 0)"]
    # the span decides: the same column over a 1e10 times wider range is measurable
    wide = fitting.analyse_gram(np.diag([4.0, 1e-18]), 10.0, ["a", "b"], ["a", "b"], 100,
                                spans=np.array([1.0, 1e10]))
    assert wide.identifiable and not wide.warnings


def test_a_scale_free_parameter_is_named_with_the_direction_it_cannot_tell():
    """A direction's length: the data constrain everything but the change along d itself
    (the warning had said that only that combination is identifiable)."""
    d = np.array([2.0, 2.0, 1.0]) / 3.0
    gram = np.eye(3) - np.outer(d, d)
    names = ["dir[x]", "dir[y]", "dir[z]"]
    u = fitting.analyse_gram(gram, 1.0, names, ["dir"] * 3, 50)
    assert u.warnings in (["dir is identifiable only up to a change along +1 dir[x], "
                           "+1 dir[y], +0.5 dir[z]"],
                          ["dir is identifiable only up to a change along -1 dir[x], "
                           "-1 dir[y], -0.5 dir[z]"])


def test_a_gauge_is_held_in_the_covariance_and_is_not_a_warning():
    """With the length direction given as a gauge: no warning, and the covariance is the
    Moore-Penrose pseudo-inverse (range perpendicular to d), whatever the columns' scales
    (numpy's pinv of a Gram matrix with null vector d, scales 1e-3 to 1e3), for the
    other parameter k as well."""
    d = np.array([2.0, -1.0, 0.5, 0.0])  # three components scale-free, the 4th another
    rng = np.random.default_rng(3)
    a = rng.standard_normal((4, 4)) * np.array([1e-3, 1.0, 1e3, 2.0])
    h = a @ a.T + np.diag([1e-6, 1.0, 1e6, 4.0])
    u = np.where(np.arange(4) < 3, d, 0.0) / np.linalg.norm(d)
    proj = np.eye(4) - np.outer(u, u)
    gram = proj @ h @ proj  # gram @ u = 0 exactly
    names = ["dir[x]", "dir[y]", "dir[z]", "k"]
    got = fitting.analyse_gram(gram, 1.0, names, ["dir"] * 3 + ["k"], 50,
                               scale_by_residuals=False, check_chi2=False,
                               gauges=[np.where(np.arange(4) < 3, d, 0.0)])
    assert got.identifiable and not got.warnings
    np.testing.assert_allclose(got.covariance, np.linalg.pinv(gram, rcond=1e-12),
                               rtol=1e-7, atol=1e-9 * np.abs(np.linalg.pinv(gram)).max())
    assert got.singular_values[-1] == 0.0 and np.all(got.singular_values[:-1] > 0)
    # without the gauge: the length is reported, and the three are unconstrained
    plain = fitting.analyse_gram(gram, 1.0, names, ["dir"] * 3 + ["k"], 50,
                                 scale_by_residuals=False, check_chi2=False)
    assert np.all(np.isinf(plain.stderr[:3])) and len(plain.warnings) == 1


SCALE_FREE_CASES = {
    # (true direction, true floor, start direction, start floor)
    "oblique": ([-1.0, -1.0, -0.5], [0.0, 1.0, 0.0, 0.5], [-0.8, -1.2, -0.3],
                [0.05, 1.1, -0.05, 0.6]),
    # along the axes: d[y] and the floor's b change only the lengths (zero columns)
    "axes": ([0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.1, -1.1, 0.05],
             [0.05, 1.1, -0.05, 0.1]),
}


@pytest.mark.parametrize("case", list(SCALE_FREE_CASES))
def test_angle_and_offset_errors_of_a_free_direction_and_plane(case, scene_a):
    """A directional light's direction and the floor's equation, free as a whole, with a
    known sigma: the angle's and the offset's standard errors, and the two values'
    covariance blocks, against a Gauss-Newton covariance computed independently, from
    central finite differences of renders in tangent coordinates (u = normalise(u0 + s e1 +
    t e2), so that the rms angle is sqrt(var s + var t) to first order) and the plane's
    offset h, mapped to the fitted values by finite differences of d(x) = |d| u(x) and
    e(x) = |e| (n(x), h(x)) / |(n(x), h(x))| (their lengths held). Also along the axes,
    where d[y] and the floor's b have zero columns (they had been reported unidentifiable)."""
    d_true, e_true, d_start, e_start = (np.array(v) for v in SCALE_FREE_CASES[case])
    sigma = 0.01
    free = ["lights.1.direction", "planes.0.equation"]
    truth = with_leaves(scene_a, **{"lights.direction": np.array([[0, 0, 0], d_true]),
                                    "planes.equation": e_true[None]})
    start = with_leaves(scene_a, **{"lights.direction": np.array([[0, 0, 0], d_start]),
                                    "planes.equation": e_start[None]})
    res = fitting.fit(render(truth), start, free, sigma=sigma)
    assert res.success and res.identifiable
    assert [w for w in res.warnings if not w.startswith("chi^2 / dof")] == []
    assert np.all(np.isfinite(res.stderr["lights.1.direction"]))
    assert res.dof == H * W * 3 - 7 + 2  # two lengths are not fitted

    def tangent(u0):
        e1 = np.cross(u0, [0.3, 0.5, 0.7])
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(u0, e1)])

    u0 = d_true / np.linalg.norm(d_true)
    n0, h0 = e_true[:3], e_true[3]
    e_dir, e_n = tangent(u0), tangent(n0)

    def values(x):
        u = u0 + x[:2] @ e_dir
        n = n0 + x[2:4] @ e_n
        n = n / np.linalg.norm(n)
        return u / np.linalg.norm(u), np.concatenate([n, [h0 + x[4]]])

    def image(x):
        u, e = values(x)
        return render(with_leaves(scene_a, **{"lights.direction": np.array([[0, 0, 0], u]),
                                              "planes.equation": e[None]})).ravel()

    eps = 1e-6
    steps = eps * np.eye(5)
    jac = np.stack([(image(e) - image(-e)) / (2 * eps) for e in steps], axis=1)
    cov = np.linalg.inv(jac.T @ jac / sigma**2)
    info = res.scale_free
    np.testing.assert_allclose(info["lights.1.direction"]["angle_stderr_deg"],
                               np.degrees(np.sqrt(cov[0, 0] + cov[1, 1])), rtol=1e-4)
    np.testing.assert_allclose(info["lights.1.direction"]["unit_stderr"],
                               np.sqrt(np.diag(e_dir.T @ cov[:2, :2] @ e_dir)), rtol=1e-4,
                               atol=1e-9)
    np.testing.assert_allclose(info["planes.0.equation"]["normal_angle_stderr_deg"],
                               np.degrees(np.sqrt(cov[2, 2] + cov[3, 3])), rtol=1e-4)
    np.testing.assert_allclose(info["planes.0.equation"]["offset_stderr"], np.sqrt(cov[4, 4]),
                               rtol=1e-4)
    np.testing.assert_allclose(info["planes.0.equation"]["offset"], h0, atol=1e-7)
    np.testing.assert_allclose(info["lights.1.direction"]["unit"], u0, atol=1e-7)
    # the covariance of the fitted values themselves, their lengths held
    d_len = np.linalg.norm(res.value["lights.1.direction"])
    e_len = np.linalg.norm(res.value["planes.0.equation"])

    def fitted_values(x):
        u, e = values(x)
        return np.concatenate([d_len * u, e_len * e / np.linalg.norm(e)])

    to_values = np.stack([(fitted_values(e) - fitted_values(-e)) / (2 * eps) for e in steps],
                         axis=1)
    want = to_values @ cov @ to_values.T
    np.testing.assert_allclose(res.covariance, want, rtol=1e-4, atol=1e-8 * np.abs(want).max())
    if case != "oblique":
        # d[y] and the floor's b hardly vary with the lengths held (to first order, not
        # at all on the axis itself)
        assert res.stderr["lights.1.direction"][1] < 1e-12
        assert res.stderr["planes.0.equation"][1] < 1e-12
        return
    assert np.allclose(np.diag(res.correlation), 1.0)
    # the table: angle rows (degrees from the fitted direction, the start's 13.3 by hand)
    # and the offset; the report holds the same numbers
    by_hand = np.degrees(np.arccos(d_start @ u0 / np.linalg.norm(d_start)))
    row = next(r for r in res.table().splitlines() if r.startswith("lights.1.direction: angle"))
    assert row.split()[2:5] == [f"{by_hand:.5g}", "0", "+-"]
    assert float(row.split()[5]) == pytest.approx(
        info["lights.1.direction"]["angle_stderr_deg"], rel=2e-3)
    off = next(r for r in res.table().splitlines() if r.startswith("planes.0.equation: offset"))
    assert off.split()[2:4] == [f"{0.6 / np.linalg.norm([0.05, 1.1, -0.05]):.5g}", "0.5"]
    report = res.to_dict()["scale_free"]
    assert report["planes.0.equation"]["offset_stderr"] == pytest.approx(np.sqrt(cov[4, 4]),
                                                                         rel=1e-4)


def test_a_direction_seen_only_through_a_lambertian_plane_is_named_with_its_free_rotation(
        scene_a):
    """A directional light over the floor alone (the sphere moved out of view, no
    specular): every floor pixel sees only n . u, so the rotation of u about the floor's
    normal n is free beyond the gauged length: the warning names that direction, n x d =
    (-0.5, 0, 1) for d = (-1, -1, -0.5) by hand, perpendicular to d; the angle's error is
    infinite."""
    s = with_leaves(scene_a, **{"spheres.center": np.array([[0.0, 50.0, -500.0]]),
                                "lights.diffuse": np.array([[0.0] * 3, [0.3, 0.3, 0.4]]),
                                "lights.specular": np.zeros((2, 3))})
    res = fitting.fit(render(s), s, ["lights.1.direction"])
    assert not res.identifiable
    assert only_rounding(res, 2)  # (a noise-free target)
    assert res.warnings[1:] in (
        ["lights.1.direction is identifiable only up to a change along +1 "
         "lights.1.direction[z], -0.5 lights.1.direction[x]"],
        ["lights.1.direction is identifiable only up to a change along -1 "
         "lights.1.direction[z], +0.5 lights.1.direction[x]"])
    assert res.scale_free["lights.1.direction"]["angle_stderr_deg"] == np.inf
    # the rotation does not move d[y] (nor the unit vector's y): those stay determined
    se, unit_se = res.stderr["lights.1.direction"], res.scale_free["lights.1.direction"]
    assert np.isinf(se[[0, 2]]).all() and np.isfinite(se[1])
    assert np.isinf(unit_se["unit_stderr"][[0, 2]]).all()
    assert np.isfinite(unit_se["unit_stderr"][1])


def test_a_direction_the_images_do_not_depend_on_is_left_to_the_dead_rule(scene_a):
    """The directional light's diffuse and specular at 0: its direction changes nothing.
    It is named as such, and the red kd free beside it keeps the standard errors of a
    fit of kd alone (the gauge must not take a direction out of kd's coordinates)."""
    s = with_leaves(scene_a, **{"lights.diffuse": np.array([[20.0] * 3, [0.0] * 3]),
                                "lights.specular": np.array([[20.0] * 3, [0.0] * 3])})
    y = render(s) + 0.01 * np.random.default_rng(4).standard_normal((H, W, 3))
    both = fitting.fit(y, s, ["materials.red.kd", "lights.1.direction"], sigma=0.01)
    alone = fitting.fit(y, s, ["materials.red.kd"], sigma=0.01)
    assert both.warnings[-1].startswith(
        "lights.1.direction[x], lights.1.direction[y], lights.1.direction[z] are not "
        "identifiable from these data: the images do not change with them at any pixel the "
        "fit weighs")
    np.testing.assert_allclose(both.stderr["materials.red.kd"],
                               alone.stderr["materials.red.kd"], rtol=1e-6)
    assert both.scale_free["lights.1.direction"]["angle_stderr_deg"] == np.inf


def test_one_component_of_a_direction_is_an_ordinary_value(scene_a, target_a):
    """lights.1.direction[x] free by itself changes the direction: no gauge, a finite
    standard error, no scale-free summary (it had crashed on the summary's shapes)."""
    res = fitting.fit(target_a, scene_a, ["lights.1.direction[x]"], sigma=0.01)
    assert res.scale_free == {} and np.isfinite(res.stderr["lights.1.direction[x]"]).all()
    assert res.identifiable


def test_gauges_count_against_the_parameters_in_the_degrees_of_freedom():
    """n = 40 residuals, p = 4 values of which one gauge: dof = 40 - 4 + 1 = 37, so
    s^2 = RSS / 37 (by hand), and the covariance scales with it."""
    d = np.array([1.0, 2.0, 2.0]) / 3.0
    proj = np.eye(3) - np.outer(d, d)
    gram = np.zeros((4, 4))
    gram[:3, :3] = proj
    gram[3, 3] = 2.0
    u = fitting.analyse_gram(gram, 7.4, ["d[x]", "d[y]", "d[z]", "k"], ["d"] * 3 + ["k"], 40,
                             gauges=[np.r_[d, 0.0]])
    assert u.dof == 37 and u.residual_variance == pytest.approx(7.4 / 37)
    assert u.stderr[3] == pytest.approx(np.sqrt(0.2 / 2.0))
    np.testing.assert_allclose(u.covariance[:3, :3], 0.2 * proj, atol=1e-15)
    # along an axis, d = (1, 0, 0): d[x]'s column is zero and it does not vary with the
    # length held (variance 0, no correlation), the others are measured
    along = fitting.analyse_gram(np.diag([0.0, 4.0, 1.0]), 1.0, ["d[x]", "d[y]", "d[z]"],
                                 ["d"] * 3, 40, scale_by_residuals=False, check_chi2=False,
                                 gauges=[np.array([2.0, 0.0, 0.0])])
    assert along.identifiable and not along.warnings
    np.testing.assert_allclose(along.stderr, [0.0, 0.5, 1.0])
    assert np.isnan(along.correlation[0]).all() and along.correlation[1, 1] == 1.0
    # a rotation measured 1e-7 as well as the other (below rcond, like a weak component)
    weak = fitting.analyse_gram(np.diag([1.0, 1e-14, 0.0, 1.0]), 1.0,
                                ["d[x]", "d[y]", "d[z]", "k"], ["d"] * 3 + ["k"], 40,
                                scale_by_residuals=False, check_chi2=False,
                                gauges=[np.array([0.0, 0.0, 1.0, 0.0])])
    assert weak.warnings == ["d is identifiable only up to a change along +1 d[y]"]
    np.testing.assert_allclose(weak.stderr, [1.0, np.inf, 0.0, 1.0])


def test_a_zero_direction_or_normal_has_no_summary_but_no_error():
    """A zero plane normal renders (it hits nothing); the summary is NaN and infinite
    instead of a division by zero."""
    got = fitting._uncertainty.scale_free_summary(np.array([0.0, 0.0, 0.0, 0.5]),
                                                  np.zeros((4, 4)))
    assert np.isnan(got["normal"]).all() and np.isnan(got["offset"])
    assert got["normal_angle_stderr_deg"] == np.inf and got["offset_stderr"] == np.inf
    got = fitting._uncertainty.scale_free_summary(np.zeros(3), np.zeros((3, 3)))
    assert np.isnan(got["unit"]).all() and got["angle_stderr_deg"] == np.inf
    # a free rotation (0, 1, 0.01) of d = (1, 0, 0) moves the unit vector's y and z (by
    # hand: (I - u u^T) r = r), not its x
    got = fitting._uncertainty.scale_free_summary(np.array([1.0, 0.0, 0.0]),
                                                  1e-4 * np.diag([0.0, 1.0, 1.0]),
                                                  [np.array([0.0, 1.0, 0.01])])
    assert got["unit_stderr"].tolist() == [0.0, np.inf, np.inf]


def test_a_value_collinear_with_one_rotation_is_unconstrained_whatever_the_other_axis():
    """d = e_z (a gauge) and k, with k's image column equal to d[y]'s up to a factor: the
    images stay the same along (0, c_k, 0, -c_y) (by hand), so d[y] and k both have
    infinite standard errors and one warning names both, whether d's other rotation (d[x])
    is measured far better or far worse than d[y]. (Audit M3: one scale per gauged value,
    its best-measured axis, made k's share 1e-3 and its standard error finite.)"""
    names, bases = ["d[x]", "d[y]", "d[z]", "k"], ["d"] * 3 + ["k"]
    for cx, cy, ck in ((1e3, 1.0, 1.0), (1e-2, 1.0, 1e3)):
        jac = np.zeros((3, 4))
        jac[0, 0] = cx
        jac[1, 1], jac[1, 3] = cy, ck
        u = fitting.analyse_gram(jac.T @ jac, 1.0, names, bases, 40,
                                 scale_by_residuals=False, check_chi2=False,
                                 gauges=[np.array([0.0, 0.0, 1.0, 0.0])])
        np.testing.assert_allclose(u.stderr, [1.0 / cx, np.inf, 0.0, np.inf])
        y, k = ck / max(cy, ck), -cy / max(cy, ck)  # cy dy + ck dk = 0, largest entry 1
        along = [f"{y:+.3g} d[y], {k:+.3g} k", f"{-y:+.3g} d[y], {-k:+.3g} k"]
        assert u.warnings in [[f"d and k are identifiable only in combination; the images "
                               f"stay the same along {a}"] for a in along]


def test_a_weak_rotation_is_found_whatever_its_axes_and_gauges_are_checked():
    """d = e_z with its rotations measured 1 and 1e-7 along axes at 1e-3 rad from x and y
    (audit: found at 0, 0.1 and pi / 4, missed at 1e-3, where the QR's axes left the weak
    one mixed); a gauge on two values or twice is an error."""
    c, s_ = np.cos(1e-3), np.sin(1e-3)
    rot = np.array([[c, -s_], [s_, c]])
    gram = np.zeros((3, 3))
    gram[:2, :2] = rot @ np.diag([1.0, 1e-14]) @ rot.T
    u = fitting.analyse_gram(gram, 1.0, ["d[x]", "d[y]", "d[z]"], ["d"] * 3, 40,
                             scale_by_residuals=False, check_chi2=False,
                             gauges=[np.array([0.0, 0.0, 1.0])])
    assert not u.identifiable and np.isinf(u.stderr[1]) and len(u.warnings) == 1
    # the same rotation over a value that may move 1e4 (its largest span): 1e-7 x 1e4 is
    # above rcond (1e-5) of the best measured, so it is measured, with a stderr of 1e7
    wide = fitting.analyse_gram(np.diag([1.0, 1e-14, 0.0, 1.0]), 1.0,
                                ["d[x]", "d[y]", "d[z]", "k"], ["d"] * 3 + ["k"], 40,
                                scale_by_residuals=False, check_chi2=False,
                                spans=np.array([1.0, 1.0, 1e4, 1.0]),
                                gauges=[np.array([0.0, 0.0, 1.0, 0.0])])
    assert wide.identifiable and not wide.warnings
    np.testing.assert_allclose(wide.stderr, [1.0, 1e7, 0.0, 1.0])
    names, bases = ["d[x]", "d[y]", "d[z]", "k"], ["d"] * 3 + ["k"]
    for gauges in ([np.array([1.0, 0, 0, 1.0])], [np.array([1.0, 0, 0, 0])] * 2):
        with pytest.raises(ValueError, match="gauges: each must lie on one value's"):
            fitting.analyse_gram(np.eye(4), 1.0, names, bases, 40, gauges=gauges)


def test_every_direction_of_a_per_channel_degeneracy_is_listed():
    """ka x light ambient per channel: three null directions, one warning listing all
    three (it had shown one channel); a component with a small share in a null direction
    is named too."""
    names = [f"ka[{c}]" for c in "rgb"] + [f"la[{c}]" for c in "rgb"]
    bases = ["ka"] * 3 + ["la"] * 3
    gram = np.zeros((6, 6))
    for c in range(3):  # columns ka_c and la_c equal: only their sum is measured
        gram[np.ix_([c, c + 3], [c, c + 3])] = 1.0
    u = fitting.analyse_gram(gram, 1.0, names, bases, 50)
    assert len(u.warnings) == 1
    w = u.warnings[0]
    assert w.startswith("ka and la are identifiable only in combination; the images stay "
                        "the same along")
    assert all(f"ka[{c}]" in w and f"la[{c}]" in w for c in "rgb")
    assert w.count(" and along ") == 2
    # one channel per direction, la_c = -ka_c (their columns are equal), when the measured
    # sums ka_c + la_c share pixels: the null space's singular vectors had mixed the
    # channels (an audit: kd and a light's diffuse)
    rows = np.random.default_rng(0).standard_normal((20, 3))
    jac = rows @ np.hstack([np.eye(3), np.eye(3)])
    w = fitting.analyse_gram(jac.T @ jac, 1.0, names, bases, 50).warnings[0]
    alongs = w.split("stay the same along ")[1].split(" and along ")
    channels = []
    for a in alongs:
        terms = dict(reversed(t.split(" ")) for t in a.split(", "))
        c = next(iter(terms))[-2]
        assert set(terms) == {f"ka[{c}]", f"la[{c}]"}, alongs
        assert sorted(float(v) for v in terms.values()) == [-1.0, 1.0], alongs
        channels.append(c)
    assert sorted(channels) == ["b", "g", "r"]
    # columns of different scales, b = a and c = 100 a: every printed direction is one
    # along which the images stay the same (a review: (+0.842 a, -1 b) had been printed,
    # from natural rows combined at scales other than the column-scaled rows')
    x, y = np.random.default_rng(0).standard_normal((2, 50))
    jac = np.stack([x, x, 100 * x, y], axis=1)
    names = ["p.a", "q.b", "r.c", "s.d"]
    warnings = fitting.analyse_gram(jac.T @ jac, 1.0, names, ["p", "q", "r", "s"],
                                    50).warnings
    printed = [a for w in warnings for a in w.split("stay the same along ")[1].split(
        " and along ")]
    assert len(printed) == 2
    for a in printed:
        d = np.zeros(4)
        for term in a.split(", "):
            value, name = term.split(" ")
            d[names.index(name)] = float(value)
        assert np.linalg.norm(jac @ d) < 1e-3 * np.linalg.norm(jac) * np.linalg.norm(d), a
    # a third parameter with a 5 % share in the null direction of a and b
    v = np.array([1.0, -1.0, 0.05]) / np.sqrt(2.0025)
    gram = np.eye(3) - np.outer(v, v)
    u = fitting.analyse_gram(gram, 1.0, ["a", "b", "s"], ["a", "b", "s"], 50)
    assert np.isinf(u.stderr[2])
    assert u.warnings[-1] == ("s: also in a direction the data do not constrain (with a small "
                              "share), so the standard error is infinite")


def test_standard_error_of_a_mean_by_hand():
    """y = theta + e at three points, residuals (1, -1, 0): dof = n - p = 2, s^2 = 2 / 2,
    and the standard error is that of a mean of three, sqrt(s^2 / 3)."""
    u = fitting.analyse(np.ones((3, 1)), np.array([1.0, -1.0, 0.0]), ["m"], ["m"], n_used=3)
    assert u.dof == 2 and u.residual_variance == pytest.approx(1.0)
    assert u.stderr[0] == pytest.approx(np.sqrt(1.0 / 3.0))
    # a straight line y = a + b x at x = 0..3: J^T J = [[4, 6], [6, 14]], so the estimates'
    # correlation is -6 / sqrt(4 * 14) (an audit: its sign had gone unchecked)
    x = np.arange(4.0)
    line = fitting.analyse(np.stack([np.ones(4), x], axis=1), np.array([1.0, -1, -1, 1]),
                           ["a", "b"], ["a", "b"], n_used=4)
    assert line.correlation[0, 1] == pytest.approx(-6 / np.sqrt(56), rel=1e-12)
    assert line.correlation[1, 0] == pytest.approx(-6 / np.sqrt(56), rel=1e-12)
    assert line.stderr[1] == pytest.approx(np.sqrt(4 / 20 * 4 / 2), rel=1e-12)  # s^2 = 4/2
    with pytest.raises(ValueError, match=r"jac \(3, 2\), residuals \(3,\), 1 names and 1 "
                                         r"bases: need jac \(n, p\)"):
        fitting.analyse(np.ones((3, 2)), np.zeros(3), ["m"], ["m"], n_used=3)


def _named_leaf(scene, name):
    """The scene array and index that a parameter name (SPEC section 8) denotes, read off
    the name itself: ``materials.<material>.<field>``, ``lights|spheres|planes.<i>.<field>``,
    ``camera.<field>``, ``render.<field>``."""
    parts = name.split(".")
    if parts[0] == "materials":
        return getattr(scene.materials, parts[2]), scene.materials.names.index(parts[1])
    if parts[0] in ("lights", "spheres", "planes"):
        return getattr(getattr(scene, parts[0]), parts[2]), int(parts[1])
    return getattr(scene.options if parts[0] == "render" else scene.camera, parts[1]), ()


def test_every_parameter_name_reaches_its_own_scene_value():
    """Each available name writes the value its name denotes and nothing else (an audit:
    lights.<i>.exponent writing the cutoff had gone unnoticed), over every light kind."""
    base = helpers.example_scene(8, 8)
    lights = helpers.lights_from_rows(
        ("ambient", "point", "directional", "spot"),
        [dict(ambient=0.1), dict(position=[1, 2, 3], diffuse=1), dict(direction=[0, -1, 0]),
         dict(position=[0, 3, 0], direction=[0, -1, 0], cutoff=30, exponent=2, smooth=5)])
    scene = dp.Scene(base.camera, base.materials, base.spheres, base.planes, lights,
                     base.options)
    specs = fitting.available_params(scene)
    names = {s.name for s in specs}
    assert {"lights.3.cutoff", "lights.3.exponent", "camera.target", "materials.floor.ke",
            "render.global_ambient", "planes.0.equation"} <= names
    old = [np.asarray(x) for x in jax.tree_util.tree_leaves(scene)]
    for spec in specs:
        marker = 7.25 + 0.5 * np.arange(spec.size)
        new = spec.set(scene, marker)
        changed = [k for k, x in enumerate(jax.tree_util.tree_leaves(new))
                   if not np.array_equal(np.asarray(x), old[k])]
        assert len(changed) == 1, spec.name
        leaf, i = _named_leaf(new, spec.name)
        np.testing.assert_array_equal(np.ravel(np.asarray(leaf)[i]), marker, err_msg=spec.name)
        before, _ = _named_leaf(scene, spec.name)
        rest = np.array(leaf)
        rest[i] = np.asarray(before)[i]
        np.testing.assert_array_equal(rest, np.asarray(before), err_msg=spec.name)
        np.testing.assert_array_equal(np.asarray(spec.get(new)), marker, err_msg=spec.name)


@pytest.mark.parametrize("names", [["materials.red.kd", "materials.red.alpha"],
                                   ["lights.0.attenuation", "lights.0.diffuse",
                                    "spheres.0.radius", "lights.0.position"]])
def test_bound_transforms_round_trip(names):
    """A fit starts from the initial value itself (a mirrored inverse had started kd at
    1 - kd, unnoticed by fits that converge anyway): natural -> unconstrained -> natural."""
    from fitting._bounds import to_natural, to_unconstrained

    view = fitting.ParamView(fitting.resolve(helpers.example_scene(8, 8), names))
    theta = np.linspace(0.05, 0.9, view.size)  # inside every bound
    back = np.asarray(to_natural(view, jnp.asarray(to_unconstrained(view, theta))))
    np.testing.assert_allclose(back, theta, rtol=1e-12)


def test_name_prefixes_end_at_a_dot_and_open_bounds_exclude_their_end():
    scene = helpers.example_scene(8, 8)
    with pytest.raises(FitError, match="unknown parameter name 'materials.red.k'"):
        fitting.resolve(scene, ["materials.red.k"])  # not ka, kd, ks
    assert {s.name for s in fitting.resolve(scene, "lights.0")} == {
        "lights.0.position", "lights.0.ambient", "lights.0.diffuse", "lights.0.specular",
        "lights.0.attenuation"}
    from fitting._bounds import check_initial

    for name, message in (("materials.red.alpha", r"\(0, 1000\]"),
                          ("spheres.0.radius", r"\(1e-06, inf\)")):
        view = fitting.ParamView(fitting.resolve(scene, [name]))
        with pytest.raises(FitError, match=rf"{re.escape(name)} = \[0\.0\] is outside its "
                                           rf"bounds {message}"):
            check_initial(view, np.zeros(1))


def test_a_value_collinear_with_one_too_weak_to_measure_keeps_its_error():
    """k and a with a's image column 1e-8 times k's (a light's ambient acting through ka =
    1e-8, beside ke; a review): a is below rcond, so it is taken as a value the images do
    not depend on, and k's standard error is that of k alone, 1 / |column| (by hand: the
    column (1, 2), |column| = sqrt(5)); column scaling had made the two columns equal and
    k's error infinite, "identifiable only up to a change" along a direction that in
    natural units moves k by 1e-8 of a's range."""
    jac = np.array([[1.0, 1e-8], [2.0, 2e-8], [0.0, 0.0]])
    u = fitting.analyse_gram(jac.T @ jac, 1.0, ["k", "a"], ["k", "a"], 40,
                             scale_by_residuals=False, check_chi2=False)
    np.testing.assert_allclose(u.stderr, [1.0 / np.sqrt(5.0), np.inf], rtol=1e-12)
    assert len(u.warnings) == 1 and u.warnings[0].startswith(
        "a is not identifiable from these data: across its range (bounds, or a box) it "
        "changes the images by at most 1e-08")
    # well-measured and exactly collinear (a's column 0.5 k's): both free, as before
    u = fitting.analyse_gram((jac * [1.0, 5e7]).T @ (jac * [1.0, 5e7]), 1.0, ["k", "a"],
                             ["k", "a"], 40, scale_by_residuals=False, check_chi2=False)
    assert np.all(np.isinf(u.stderr)) and "k and a are identifiable only in combination" \
        in u.warnings[0]
