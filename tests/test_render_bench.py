"""The render benchmark's value-and-grad by groups of values (``--by-group``): what it
differentiates, checked against the gradient of the whole scene, and its table."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from benchmarks import render_bench as rb


def _float_leaves(tree):
    return jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_inexact_array))


def test_group_gradients_are_the_whole_gradient_restricted_to_the_group():
    # The gradient with respect to a subset of the values, the others held constant, is
    # the whole gradient's entries for that subset.
    scene = rb.make_scene(32, False)
    full = eqx.filter_grad(lambda s: jnp.mean(dp.render(s)))(scene)
    mean = float(np.mean(np.asarray(dp.render(scene), np.float64)))
    for name, select in rb.GROUPS.items():
        loss, grads = rb.group_value_and_grad(select)(scene)
        np.testing.assert_allclose(float(loss), mean, rtol=1e-5, err_msg=name)
        got, want = _float_leaves(grads), _float_leaves(select(full))
        assert len(got) == len(want) > 0, name
        for a, b in zip(got, want):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6,
                                       err_msg=name)


def test_vjp_halves_give_the_loss_and_the_whole_gradient():
    # The two separately compiled halves compute the value-and-grad: the forward half the
    # loss (the image's mean in float64), the backward half, from its residuals, the
    # gradient of every value (eqx.filter_grad of the same loss, one program).
    scene = rb.make_scene(32, True)
    full = eqx.filter_grad(lambda s: jnp.mean(dp.render(s)))(scene)
    loss, backward = rb._vjp_forward(scene)
    np.testing.assert_allclose(float(loss), np.mean(np.asarray(dp.render(scene), np.float64)),
                               rtol=1e-5)
    grads = rb._vjp_backward(backward, jnp.ones_like(loss))
    got, want = _float_leaves(grads), _float_leaves(full)
    assert len(got) == len(want) > 10
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    # The backward is linear in the loss's cotangent.
    twice = _float_leaves(rb._vjp_backward(backward, 2 * jnp.ones_like(loss)))
    for a, b in zip(twice, want):
        np.testing.assert_allclose(np.asarray(a), 2 * np.asarray(b), rtol=1e-4, atol=1e-6)


def test_group_table_counts_the_values_of_each_group():
    # Counted by hand from the benchmark scene: two materials of ka, kd, ks, ke (RGB) and
    # alpha = 26, one point light's ambient, diffuse, specular and attenuation = 12, the
    # background and the global ambient = 6: 44 shading values; the light position 3, the
    # sphere 4 and the plane 4, the camera's eye, target and up 9 and its fov 1; a light's
    # direction, cutoff, exponent and smooth 6 more make the scene's 71.
    rows = rb.run_groups(sizes=(32,), repeats=1)
    counts = {r["group"]: r["values"] for r in rows}
    assert counts == {"shading": 44, "+ light position": 47, "+ geometry": 55,
                      "+ camera": 65, "every value": 71, "camera only": 10,
                      "geometry only": 8, rb.JVP_ALL: 71, rb.VJP_FORWARD: 71,
                      rb.VJP_BACKWARD: 71}
    assert all(r["size"] == 32 and r["jax_vg_ms"] > 0 and r["jax_fwd_ms"] > 0 for r in rows)
    assert all(np.isclose(r["vg_over_fwd"], r["jax_vg_ms"] / r["jax_fwd_ms"]) for r in rows)
    table = rb.format_groups(rows)
    assert len(table.splitlines()) == 2 + len(rows) and "geometry only" in table


def test_squared_error_loss_and_its_gradient():
    # The benchmark's fitting loss is sum((render - target)^2) against a perturbed scene's
    # image: its value against numpy in float64, its gradient in the sphere's blue kd
    # against a central difference (the loss is quadratic in kd where no pixel clamps; the
    # red channel's highlight reaches 1 within the step, the blue one stays far below).
    scene = rb.make_scene(32, True)
    target = np.asarray(rb.loss_target(32, True), np.float64)
    img = np.asarray(dp.render(scene), np.float64)
    want = float(np.sum((img - target) ** 2))
    assert want > 1.0  # the target is another scene's image
    loss, grads = rb._squared_error_image(scene, target.astype(np.float32))
    np.testing.assert_allclose(float(loss), want, rtol=1e-4)

    def at(kd02):
        s = eqx.tree_at(lambda s: s.materials.kd, scene, scene.materials.kd.at[0, 2].set(kd02))
        return float(np.sum((np.asarray(dp.render(s), np.float64) - target) ** 2))

    h, kd = 0.02, float(scene.materials.kd[0, 2])
    fd = (at(kd + h) - at(kd - h)) / (2 * h)
    assert abs(fd) > 1.0
    np.testing.assert_allclose(float(grads.materials.kd[0, 2]), fd, rtol=1e-3)


def test_numpy_baseline_computes_in_float32_throughout(monkeypatch):
    # "Both sides work in float32": the baseline's colour, before its final cast, is float32
    # (an int64 sign in the sphere test had promoted every array downstream of it to
    # float64, a slower baseline and an inflated speed-up), and agrees with the render.
    seen = []
    clip = np.clip

    def spy(x, *args, **kwargs):
        seen.append(np.asarray(x).dtype)
        return clip(x, *args, **kwargs)

    monkeypatch.setattr(np, "clip", spy)
    for shadows in (False, True):
        ref = rb.numpy_render(32, shadows)
        monkeypatch.setattr(np, "clip", clip)
        img = np.asarray(dp.render(rb.make_scene(32, shadows)))
        monkeypatch.setattr(np, "clip", spy)
        assert np.abs(img - ref).max() < 1e-4
    assert seen == [np.float32, np.float32]
    o, d = np.zeros(3, np.float32), np.ones((4, 3), np.float32) / np.float32(3**0.5)
    c = np.array([0.0, 0.0, -3.0], np.float32)
    assert rb._sphere_t(o, d, c, np.float32(1)).dtype == np.float32
    assert rb._plane_t(o, d, rb.PLANE).dtype == np.float32
