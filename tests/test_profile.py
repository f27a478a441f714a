"""Profile-likelihood intervals (fitting.profile) and single components as free values.

The expectations come from closed forms: with the clamp off and the shininess fixed, the
image is linear in kd and ks, channel by channel, so ordinary least squares on basis
images (numpy, below) gives the unconstrained estimate and its standard error, and a
linear model's profile is the parabola ``(v - theta)^2 / se^2``.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
import fitting
from tests import helpers

SIGMA = 0.01
KD = (0.7, 0.2, 0.2)
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: chi^2_1(0.95) = Z95^2
FREE = ["materials.red.kd", "materials.red.ks"]


def with_red(scene, kd, ks):
    m = scene.materials
    return eqx.tree_at(lambda s: (s.materials.kd, s.materials.ks), scene,
                       (m.kd.at[0].set(np.asarray(kd, m.kd.dtype)),
                        m.ks.at[0].set(np.asarray(ks, m.ks.dtype))))


def half_last_digit(printed: float, digits: int) -> float:
    """Half a unit in the last place of ``printed``, a number written with ``digits``
    significant digits (``.4g``: 0.00769 is 0.007690, so 5e-7)."""
    return 0.5 * 10.0 ** (np.floor(np.log10(abs(printed))) - digits + 1)


@pytest.fixture(scope="module")
def linear_problem():
    """A noisy target of a sphere with ks = 0 (seed 0: the least-squares ks of the red
    channel is negative, outside the bound), and per channel the least-squares (kd, ks)
    and their covariance from basis images."""
    scene = helpers.example_scene(32, 32).replace_options(clamp=False)
    r0 = np.asarray(dp.render(with_red(scene, [0] * 3, [0] * 3)))
    rd = np.asarray(dp.render(with_red(scene, [1] * 3, [0] * 3))) - r0
    rs = np.asarray(dp.render(with_red(scene, [0] * 3, [1] * 3))) - r0
    clean = np.asarray(dp.render(with_red(scene, KD, [0] * 3)))
    y = clean + SIGMA * np.random.default_rng(0).standard_normal(clean.shape)
    ols = []
    for c in range(3):
        x = np.stack([rd[..., c].ravel(), rs[..., c].ravel()], axis=1) / SIGMA
        b = (y[..., c] - r0[..., c]).ravel() / SIGMA
        theta = np.linalg.solve(x.T @ x, x.T @ b)
        ols.append((theta, np.sqrt(np.diag(np.linalg.inv(x.T @ x)))))
    start = with_red(scene, [0.5] * 3, [0.3] * 3)
    result = fitting.fit(y, start, FREE, sigma=SIGMA)
    return y, start, result, ols


def test_the_least_squares_ks_of_red_is_outside_its_bound(linear_problem):
    _, _, result, ols = linear_problem
    assert ols[0][0][1] < -0.5 * ols[0][1][1]  # the setting the next test needs
    assert result.value["materials.red.ks"][0] < 1e-3
    assert any("ended at a bound" in w for w in result.warnings)
    # blue's ks by least squares (the fixture's ols): within 2 standard errors of 0, so
    # the warning names it with the value and error it prints (.4g and .3g), which are
    # those of least squares to their printed digits (the fit converges to them)
    (_, ks_b), (_, se_b) = ols[2]
    assert 0 < ks_b < 2 * se_b  # the setting of this warning
    near = [w for w in result.warnings if "a bound lies within 2 standard errors" in w]
    assert len(near) == 1, result.warnings
    m = re.match(r"materials\.red\.ks\[b\] = (\S+) \+- (\S+): ", near[0])
    assert m, near[0]
    value, stderr = float(m[1]), float(m[2])
    assert abs(value - ks_b) <= half_last_digit(value, 4) + 1e-9, (near[0], ks_b)
    assert abs(stderr - se_b) <= half_last_digit(stderr, 3) + 1e-9, (near[0], se_b)


def test_a_value_whose_least_squares_estimate_is_below_its_bound_converges_to_it(
        linear_problem):
    """The constrained optimum of the linear model (red's least-squares ks < 0): ks = 0 and
    kd the least squares with ks held at 0, from basis images. The fit had crept toward
    ks = 0 through the sigmoid for all 256 steps (ks still 1e-6, status
    nonlinear_max_steps_reached) under optimistix's trust-region rule."""
    y, start, result, _ = linear_problem
    scene = start
    r0 = np.asarray(dp.render(with_red(scene, [0] * 3, [0] * 3)))[..., 0].ravel()
    rd = np.asarray(dp.render(with_red(scene, [1] * 3, [0] * 3)))[..., 0].ravel() - r0
    kd_at_bound = rd @ (y[..., 0].ravel() - r0) / (rd @ rd)
    assert result.status == "successful" and result.iterations < 100
    assert result.value["materials.red.ks"][0] < 1e-9
    assert result.value["materials.red.kd"][0] == pytest.approx(kd_at_bound, rel=1e-9)


def test_a_solve_cut_short_does_not_blame_the_noise_model(linear_problem):
    """chi^2 / dof of a solve stopped by max_steps says nothing about the noise."""
    y, start, _, _ = linear_problem
    capped = fitting.fit(y, start, FREE, sigma=SIGMA, max_steps=1)
    assert capped.status != "successful"
    # far from 1 (the warning's threshold: 1 + 5 sqrt(2 / dof) = 1.13)
    assert capped.loss / (capped.n_residuals - 6) > 1.5
    assert not any(w.startswith("chi^2 / dof") for w in capped.warnings)


def test_profile_intervals_of_a_linear_model(linear_problem):
    y, start, result, ols = linear_problem
    prof = fitting.profile(y, start, FREE, ["materials.red.kd[b]", "materials.red.ks[r]"],
                           result=result, sigma=SIGMA)
    q = Z95**2
    # inside the bounds (the blue ks fitted with kd[b] held anywhere in its interval stays
    # positive: 0.003-0.012): the profile is the parabola, the interval the Wald one
    p = prof["materials.red.kd[b]"]
    (kd_b, _), (se_b, _) = ols[2]
    assert p.threshold == pytest.approx(q, rel=1e-12)
    assert p.lower == pytest.approx(kd_b - Z95 * se_b, abs=0.02 * se_b)
    assert p.upper == pytest.approx(kd_b + Z95 * se_b, abs=0.02 * se_b)
    assert not (p.lower_at_bound or p.upper_at_bound)
    assert np.allclose(p.delta, (p.values - kd_b) ** 2 / se_b**2, atol=1e-3)
    # ks of red: its least-squares value theta < 0, so the constrained minimum is at 0,
    # where the loss is theta^2 / se^2 above the parabola's; the interval is [0, u] with
    # (u - theta)^2 = theta^2 + q se^2
    p = prof["materials.red.ks[r]"]
    (_, theta), (_, se) = ols[0]
    assert p.lower == 0.0 and p.lower_at_bound
    assert p.upper == pytest.approx(theta + np.sqrt(theta**2 + q * se**2), abs=0.02 * se)
    assert not p.upper_at_bound
    wald_lo, _ = p.wald
    assert wald_lo < 0  # what the symmetric interval says instead
    report = p.to_dict()
    assert report["lower"] == 0.0 and report["lower_at_bound"] is True


def test_profiles_of_components_named_as_free_values(linear_problem):
    """Free values named by component (kd[r], kd[g], kd[b]): the profiled one must leave
    the refits' free set (it had stayed in it, and the profile came back flat, [0, 1])."""
    y, start, _, ols = linear_problem
    names = ["materials.red.kd[r]", "materials.red.kd[g]", "materials.red.kd[b]",
             "materials.red.ks"]
    split = fitting.fit(y, start, names, sigma=SIGMA)
    p = fitting.profile(y, start, names, ["materials.red.kd[b]"], result=split,
                        sigma=SIGMA)["materials.red.kd[b]"]
    (kd_b, _), (se_b, _) = ols[2]
    assert p.lower == pytest.approx(kd_b - Z95 * se_b, abs=0.02 * se_b)
    assert p.upper == pytest.approx(kd_b + Z95 * se_b, abs=0.02 * se_b)


def test_a_profile_of_a_fit_short_of_its_minimum_is_searched_from_the_better_point(
        linear_problem):
    """A solve cut short after one step: the profile finds lower losses, searches again
    from the least and, the model being linear, gives the least-squares interval, with a
    warning (its second search had started where the loss was already past the
    threshold, and its ends came out reversed and outside the bounds)."""
    y, start, _, ols = linear_problem
    capped = fitting.fit(y, start, FREE, sigma=SIGMA, max_steps=1)
    p = fitting.profile(y, start, FREE, ["materials.red.kd[b]"], result=capped,
                        sigma=SIGMA)["materials.red.kd[b]"]
    (kd_b, _), (se_b, _) = ols[2]
    assert p.lower == pytest.approx(kd_b - Z95 * se_b, abs=0.05 * se_b)
    assert p.upper == pytest.approx(kd_b + Z95 * se_b, abs=0.05 * se_b)
    assert "fits better than the fit's" in p.warnings[0]
    assert p.estimate == pytest.approx(capped.value["materials.red.kd"][2])


def test_a_boxed_parameter_is_profiled_within_its_box(linear_problem):
    """The refits of the other values had been given the profiled parameter's box too,
    which they do not free: a FitError."""
    y, start, _, _ = linear_problem
    free = ["materials.red.kd", "materials.red.alpha"]
    boxes = {"materials.red.alpha": (1.0, 100.0)}
    result = fitting.fit(y, start, free, sigma=SIGMA, boxes=boxes)
    p = fitting.profile(y, start, free, ["materials.red.alpha"], result=result, sigma=SIGMA,
                        boxes=boxes)["materials.red.alpha"]
    assert 1.0 <= p.lower < result.value["materials.red.alpha"][0]
    assert p.upper <= 100.0


def test_values_on_a_box_edge_in_float32_are_inside_it():
    """A box edge such as 0.7 or 0.65 is not a float32 number: a start on it (kd 0.7 read
    from a float32 scene as 0.699999988) had been refused as outside [0.7, 0.9], and a fit
    that ended on the upper edge (0.65000004) could not be profiled or refitted (a
    review)."""
    scene = helpers.example_scene(24, 24).astype(jnp.float32).replace_options(clamp=False)
    clean = np.asarray(dp.render(with_red(scene, KD, [0.3] * 3)), np.float64)
    y = clean + SIGMA * np.random.default_rng(3).standard_normal(clean.shape)
    on_edge = with_red(scene, [0.7, 0.5, 0.5], [0.3] * 3)
    assert float(on_edge.materials.kd[0, 0]) < 0.7  # float32 rounding: below the edge
    free = ["materials.red.kd[r]"]
    got = fitting.fit(y, on_edge, free, sigma=SIGMA, boxes={free[0]: (0.7, 0.9)})
    assert got.success and 0.7 - 1e-7 <= got.value[free[0]][0] <= 0.9
    # kd held below its least-squares value (~0.7): ends on the upper edge of (0.1, 0.65)
    boxes = {"materials.red.kd": (0.1, 0.65)}
    start = with_red(scene, [0.5, 0.25, 0.25], [0.3] * 3)
    result = fitting.fit(y, start, FREE, sigma=SIGMA, boxes=boxes)
    assert abs(result.value["materials.red.kd"][0] - 0.65) < 1e-6
    again = fitting.fit(y, result.scene, FREE, sigma=SIGMA, boxes=boxes)
    assert abs(again.value["materials.red.kd"][0] - 0.65) < 1e-6
    p = fitting.profile(y, start, FREE, ["materials.red.kd[g]"], result=result, sigma=SIGMA,
                        boxes=boxes, max_fits=6)["materials.red.kd[g]"]
    assert p.lower < result.value["materials.red.kd"][1] < p.upper
    # the component on the edge: its interval reaches the edge and holds the estimate,
    # which lies a float32 rounding beyond it (upper had been 0.65, 3.6e-8 below it)
    p = fitting.profile(y, start, FREE, ["materials.red.kd[r]"], result=result, sigma=SIGMA,
                        boxes=boxes, max_fits=6)["materials.red.kd[r]"]
    assert p.upper_at_bound and p.lower < p.estimate <= p.upper
    assert p.estimate == result.value["materials.red.kd"][0] > 0.65
    # an edge beyond float32's range has no float32 spacing (NaN): no tolerance there (a
    # box (-100, 1e39) had refused every start)
    from fitting._params import Bound

    assert Bound("box", -100.0, 1e39).contains(np.array([3.0, 4.0]))
    assert not Bound("box", -100.0, 1e39).contains(np.array([-100.001]))
    assert not Bound("box", 0.7, 0.9).contains(np.array([0.6999998]))  # beyond the rounding


def test_profile_of_a_single_free_value_follows_the_loss(linear_problem):
    """With nothing else free, each profile point is the loss itself: checked against the
    weighted sum of squares of the render, in numpy."""
    _, start, _, _ = linear_problem
    truth = with_red(start, KD, [0.5] * 3)  # alpha = 32
    clean = np.asarray(dp.render(truth))
    y = clean + SIGMA * np.random.default_rng(1).standard_normal(clean.shape)
    m = truth.materials
    scene = eqx.tree_at(lambda t: t.materials.alpha, truth, m.alpha.at[0].set(20.0))
    free = ["materials.red.alpha"]
    result = fitting.fit(y, scene, free, sigma=SIGMA)
    p = fitting.profile(y, scene, free, result=result, sigma=SIGMA)["materials.red.alpha"]

    def loss(alpha):
        m = scene.materials
        s = eqx.tree_at(lambda t: t.materials.alpha, scene, m.alpha.at[0].set(alpha))
        return float(np.sum(((np.asarray(dp.render(s)) - y) / SIGMA) ** 2))

    least = min(result.loss, min(loss(v) for v in p.values))
    for v, d in zip(p.values, p.delta):
        assert d == pytest.approx(loss(v) - least, abs=1e-6 * least)
    assert not (p.lower_at_bound or p.upper_at_bound)
    assert loss(p.lower) - least == pytest.approx(p.threshold, rel=0.03)
    assert loss(p.upper) - least == pytest.approx(p.threshold, rel=0.03)
    assert p.lower < result.value["materials.red.alpha"][0] < p.upper


def test_single_components_are_free_values_of_their_own(linear_problem):
    y, start, result, _ = linear_problem
    names = ["materials.red.kd[r]", "materials.red.kd[g]", "materials.red.kd[b]",
             "materials.red.ks"]
    split = fitting.fit(y, start, names, sigma=SIGMA)
    assert split.component_names == result.component_names
    for n, comp in zip(("materials.red.kd", "materials.red.ks"), ((0, 3), (3, 6))):
        whole = np.concatenate([np.ravel(split.value[x]) for x in split.names])[slice(*comp)]
        assert np.allclose(whole, result.value[n], atol=1e-8)
    one = fitting.fit(y, start, ["materials.red.kd[g]"], sigma=SIGMA)
    kd = np.asarray(one.scene.materials.kd[0])
    assert kd[0] == kd[2] == 0.5  # the other components stay where the scene had them
    assert kd[1] != 0.5


def test_boxes_apply_to_a_component_free_by_itself():
    """A box keyed by the component, or by its parameter (a box keyed by a component had
    been dropped without a word, and the fit left it)."""
    from fitting._fit import free_specs

    scene = helpers.example_scene(8, 8)
    for key in ("lights.0.position[x]", "lights.0.position"):
        (spec,), _ = free_specs([scene], ["lights.0.position[x]"], {key: (2.0, 2.8)})
        assert (spec.bound.kind, spec.bound.lo, spec.bound.hi) == ("box", 2.0, 2.8)
    with pytest.raises(fitting.FitError, match=re.escape(
            "box given for lights.0.position[x], a component of lights.0.position, which is "
            "free as a whole")):
        free_specs([scene], ["lights.0.position"], {"lights.0.position[x]": (2.0, 2.8)})


@pytest.mark.parametrize("names, message", [
    (["materials.red.kd[q]"], "unknown component 'materials.red.kd[q]': materials.red.kd "
                              "has the components r, g, b"),
    (["materials.red.alpha[x]"], "materials.red.alpha has one value"),
    (["materials.red.kd", "materials.red.kd[r]"], "materials.red.kd[r] is a component of "
                                                  "materials.red.kd, which is free already"),
])
def test_bad_component_names_are_named(names, message):
    scene = helpers.example_scene(8, 8)
    with pytest.raises(fitting.FitError, match=message.replace("[", r"\[").replace("]", r"\]")):
        fitting.resolve(scene, names)


def test_profile_options_are_checked(linear_problem):
    y, start, result, _ = linear_problem
    for kwargs, message in (({"level": 1.5}, "level = 1.5: must be a number in"),
                            ({"max_fits": 1}, "max_fits = 1: must be an integer >= 2"),
                            ({"level": np.float64(1.5)}, "level = 1.5: must be a number in"),
                            ({"noise": "poisson"}, "noise = 'poisson' reweights")):
        with pytest.raises(fitting.FitError, match=message):
            fitting.profile(y, start, FREE, result=result, **kwargs)
    with pytest.raises(fitting.FitError, match="cannot profile 'lights.0.position'"):
        fitting.profile(y, start, FREE, ["lights.0.position"], result=result)
    with pytest.raises(fitting.FitError, match="result = 5: must be the FitResult"):
        fitting.profile(y, start, FREE, result=5)
    with pytest.raises(fitting.FitError, match=r"components = 5: must be component or "
                                               r"parameter names"):  # (was a TypeError)
        fitting.profile(y, start, FREE, 5, result=result)
    # numpy numbers are numbers, and a comma-separated string names several
    assert fitting._profile.check([start], FREE, "materials.red.kd[r], materials.red.ks[g]",
                                  level=np.float32(0.9), max_fits=np.int64(3)) == [
        "materials.red.kd[r]", "materials.red.ks[g]"]


def test_a_scene_load_scene_refuses_is_refused_with_a_result_given(linear_problem):
    """The profile's own fits are not checked again (their scenes are fits of checked
    ones), so the given scene is checked once, here, also when its fit is given."""
    y, start, result, _ = linear_problem
    bad = eqx.tree_at(lambda s: s.spheres.radius, start, -start.spheres.radius)
    with pytest.raises(fitting.FitError, match=r"^the initial scene: \[\[spheres\]\] #0 "
                                               r"radius = -1(\.0)?: must be > 0"):
        fitting.profile(y, bad, FREE, ["materials.red.kd[b]"], result=result, sigma=SIGMA)


def test_a_result_fitted_with_other_options_is_refused(linear_problem):
    """The fit was weighted by 1 / sigma; a profile without sigma had taken its loss, in
    sigmas, as unweighted (an audit: alpha's interval [1.58, 1000] instead of [30.9,
    33.1]). The options are compared, and the first that differs is named."""
    y, start, result, _ = linear_problem
    with pytest.raises(fitting.FitError, match=re.escape(
            "result was fitted with other options than these: sigma = 0.01 in the fit, None "
            "here; pass profile the fit's options")):
        fitting.profile(y, start, FREE, ["materials.red.kd[b]"], result=result)
    with pytest.raises(fitting.FitError, match=re.escape(
            "mask = None in the fit, an array of shape (32, 32) here")):
        fitting.profile(y, start, FREE, ["materials.red.kd[b]"], result=result, sigma=SIGMA,
                        mask=np.arange(32 * 32).reshape(32, 32) % 2 == 0)
    with pytest.raises(fitting.FitError, match=re.escape(
            "scale_covariance = None in the fit, False here")):
        fitting.profile(y, start, FREE, ["materials.red.kd[b]"], result=result, sigma=SIGMA,
                        scale_covariance=False)


def test_a_float32_fit_is_profiled_with_its_own_options():
    """The same options are accepted whatever the float type (a check of the fit's loss
    recomputed by another program had refused float32 fits: the two renders' rounding,
    ~1e-5 per value, is O(1) in sigmas of a noise-free target)."""
    scene = helpers.example_scene(16, 16).astype(jnp.float32)
    y = np.asarray(dp.render(scene))
    start = with_red(scene, [0.5, 0.3, 0.1], [0.5] * 3)
    free = ["materials.red.kd"]
    weights = np.full((16, 16), 2.0)
    result = fitting.fit(y, start, free, sigma=SIGMA, weights=weights)
    p = fitting.profile(y, start, free, ["materials.red.kd[g]"], result=result, sigma=SIGMA,
                        weights=weights.copy(), max_fits=4)["materials.red.kd[g]"]
    assert p.lower <= 0.2 <= p.upper


def test_a_direction_free_as_a_whole_is_not_profiled_by_component():
    """Holding one component of a free direction while the others are fitted leaves the
    loss flat (the others rescale): asked for, it is an error that says where its
    uncertainty is; 'all' leaves it out. A component freed by itself is profiled."""
    scene = helpers.example_scene(8, 8)
    free = ["materials.red.kd", "lights.1.direction"]
    with pytest.raises(fitting.FitError,
                       match=r"cannot profile 'lights.1.direction\[y\]': lights.1.direction is "
                             r"free as a whole.*'lights.1.direction: angle' row"):
        fitting._profile.check([scene], free, ["lights.1.direction[y]"])
    with pytest.raises(fitting.FitError, match="cannot profile 'lights.1.direction'"):
        fitting._profile.check([scene], free, "lights.1.direction")
    assert fitting._profile.check([scene], free) == [f"materials.red.kd[{c}]" for c in "rgb"]
    assert fitting._profile.check([scene], ["lights.1.direction[y]"]) == [
        "lights.1.direction[y]"]


def test_a_result_of_other_data_is_refused_and_a_nested_list_is_one_target(linear_problem):
    """A review: a fit of one target, given as ``result`` with another, had been profiled
    without a word (an interval 7e-8 wide about the first target's estimate); a nested
    list, which fit takes as one image, had been taken as many targets."""
    y, start, result, ols = linear_problem
    other = y.copy()
    other[..., 0] += 0.05  # another target: its red channel 5 sigma brighter
    with pytest.raises(fitting.FitError, match=r"result is not a fit of these data: its "
                                               r"loss is [\d.]+, its scenes' loss on this "
                                               r"target is [\d.]+"):
        fitting.profile(other, start, FREE, ["materials.red.kd[b]"], result=result,
                        sigma=SIGMA)
    by_list = fitting.profile(y.tolist(), start, FREE, ["materials.red.kd[b]"],
                              result=result, sigma=SIGMA)["materials.red.kd[b]"]
    # a linear model's interval: the least-squares estimate +- z se (module docstring)
    (theta, se) = ols[2]  # (blue: its ks stays inside its bound, as above)
    assert by_list.lower == pytest.approx(theta[0] - Z95 * se[0], abs=0.02 * se[0])
    assert by_list.upper == pytest.approx(theta[0] + Z95 * se[0], abs=0.02 * se[0])


SPOT = """
[camera]
eye = [0, 4, 0.01]
target = [0, 0, 0]
up = [0, 0, -1]
fov_y = 60
width = 16
height = 16
[materials.floor]
ka = 0.0
kd = 0.8
ks = 0.0
alpha = 8
[[planes]]
equation = [0, 1, 0, 0]
material = "floor"
[[lights]]
type = "spot"
position = [0, 3, 0]
direction = [0, -1, 0]
diffuse = 5
specular = 0
cutoff = %s
smooth = %s
"""


def test_a_spots_cutoff_is_fitted_down_to_its_fixed_smooth_and_profiled(tmp_path):
    """cutoff's bound is [smooth, 90] for a spot with a smooth band (smooth is no
    parameter; files refuse smooth > cutoff): a fit from cutoff 30, smooth 20 of a spot of
    cutoff 12 had ended at 12.2, a scene that could not be saved, fitted again or, given
    as the result, profiled. It ends at the bound, 20, and says so; its scene is a scene
    file; its profile stops at the bound (also with variance, which starts from its own
    fit)."""
    target = dp.render(dp.loads_scene(SPOT % (12, 2)))
    start = dp.loads_scene(SPOT % (30, 20))
    result = fitting.fit(target, start, ["lights.0.cutoff"])
    assert result.value["lights.0.cutoff"][0] == pytest.approx(20.0, abs=1e-6)
    assert any("lights.0.cutoff = 20 ended at a bound" in w for w in result.warnings)
    result.save_scene(tmp_path / "fit.toml")
    assert float(dp.load_scene(tmp_path / "fit.toml").lights.cutoff[0]) >= 20.0
    p = fitting.profile(target, start, ["lights.0.cutoff"], result=result, max_fits=8)
    assert p["lights.0.cutoff"].lower_at_bound and p["lights.0.cutoff"].lower == 20.0
    p = fitting.profile(target, start, ["lights.0.cutoff"], max_fits=8,
                        variance=lambda m: 1e-4 + 0.01 * m)
    assert p["lights.0.cutoff"].lower == 20.0 < p["lights.0.cutoff"].upper < 21.0

def test_a_cutoff_shared_by_spots_of_different_smooth_bands_keeps_above_both(tmp_path):
    """A cutoff shared by two scenes' spots (fit_multi) is bounded by the wider smooth
    band, [20, 90]: it had taken the first scene's, [10, 90], and ended at 14.2, below
    the second scene's smooth 20, a scene files refuse. In either order of the scenes."""
    target = dp.render(dp.loads_scene(SPOT % (12, 2)))
    narrow, wide = dp.loads_scene(SPOT % (30, 10)), dp.loads_scene(SPOT % (30, 20))
    for scenes in ([narrow, wide], [wide, narrow]):
        result = fitting.fit_multi([target, target], scenes, ["lights.0.cutoff"])
        assert result.value["lights.0.cutoff"][0] == pytest.approx(20.0, abs=1e-6)
        assert any("lights.0.cutoff = 20 ended at a bound" in w for w in result.warnings)
        for k in range(2):
            result.save_scene(tmp_path / f"fit{k}.toml", overwrite=True, index=k)
            assert float(dp.load_scene(tmp_path / f"fit{k}.toml").lights.cutoff[0]) >= 20.0
    # a batch's items are separate fits of one program: bands that differ are named
    with pytest.raises(fitting.FitError, match=re.escape(
            "every item of a batch must bound its values alike: item 1's lights.0.cutoff "
            "is bounded [20, 90], item 0's [10, 90] (a cutoff by its spot's smooth band)")):
        fitting.fit_batch([target, target], [narrow, wide], ["lights.0.cutoff"])
    # a start below the wider band is refused, saying why the bound is not its own scene's
    low = dp.loads_scene(SPOT % (15, 10))
    with pytest.raises(fitting.FitError, match=re.escape(
            "initial value of lights.0.cutoff = [15.0] is outside its bounds [20, 90] (a "
            "cutoff the scenes share: at least the widest smooth band among them)")):
        fitting.fit_multi([target, target], [low, wide], ["lights.0.cutoff"])


FLAT = """
[camera]
eye = [0, 4, 0]
target = [0, 0, 0]
up = [0, 0, -1]
fov_y = 170
width = 8
height = 8
[materials.floor]
ka = 0.0
kd = 0.5
ks = 0.0
alpha = 8
[[planes]]
equation = [0, 1, 0, 0]
material = "floor"
[[lights]]
type = "directional"
direction = [0, -1, 0]
diffuse = 1
specular = 0
"""


def test_a_profile_of_fov_y_stops_short_of_180():
    """fov_y = 180 is no camera (render refuses it); the profile of a fov_y the data do not
    bind had evaluated the bound itself and failed there with a FitError."""
    s = dp.loads_scene(FLAT)  # (every pixel the same plane, lit the same way)
    y = np.asarray(dp.render(s))
    y = y + np.random.default_rng(1).normal(0.0, 0.01, y.shape)
    p = fitting.profile(y, s, ["camera.fov_y", "materials.floor.kd"], ["camera.fov_y"],
                        max_fits=12)
    assert p["camera.fov_y"].upper_at_bound


def test_a_value_started_on_its_bound_leaves_it_when_the_loss_falls_inward():
    """A spot's exponent started at 0 (its SPEC default) and free: softplus's derivative at
    the start's nudge (1e-4) left its Jacobian column ~1e-8 of kd's in J^T J, the damped
    steps did not move it, and the fit ended 'successful' at 1e-4, 0.61 variances above
    the minimum at 0.084 (found here independently: kd by linear least squares per
    channel, the clamp off, and a bounded scalar search over the exponent). The stall
    test, at 25 variances, had let it pass; a profile fit that starts beside such a bound
    (its neighbour's fit) ends the same way and narrows the interval."""
    from scipy.optimize import minimize_scalar

    def spot(exponent, kd=0.8):
        text = SPOT.replace("specular = 0", f"specular = 0\nexponent = {exponent}")
        return dp.loads_scene(text.replace("kd = 0.8", f"kd = {kd}") % (25, 8)) \
            .replace_options(clamp=False).astype(jnp.float32)  # (the library's default)

    clean = np.asarray(dp.render(spot(0.1)))
    y = (clean + SIGMA * np.random.default_rng(2).standard_normal(clean.shape)).astype(np.float32)

    def loss(e):
        one = np.asarray(dp.render(spot(float(e), 1.0)), np.float64)
        zero = np.asarray(dp.render(spot(float(e), 0.0)), np.float64)
        total = 0.0
        for c in range(3):
            x, r = (one - zero)[..., c].ravel(), (y - zero)[..., c].ravel()
            total += np.sum((r - (x @ r) / (x @ x) * x) ** 2)
        return total / SIGMA**2

    best = minimize_scalar(loss, bounds=(0.0, 1.0), method="bounded",
                           options=dict(xatol=1e-5))
    assert 0.05 < best.x < 0.12 and loss(0.0) - best.fun > 0.3  # (inside, and it matters)
    res = fitting.fit(y, spot(0.0), ["lights.0.exponent", "materials.floor.kd"],
                      sigma=SIGMA)
    assert res.success, res.status
    assert res.value["lights.0.exponent"][0] == pytest.approx(best.x, abs=2e-3)
    assert res.loss <= best.fun + 0.02
