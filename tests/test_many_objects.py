"""Scenes of many objects: above ``UNROLL_OBJECTS`` spheres, planes, materials or lights
of one kind the renderer visits them in a loop and gathers the hit object's values
instead of unrolling one step per object. The looped path is checked against the
unrolled one (which the hand-computed tests check) by forcing it on small scenes, and on
a large scene against finite differences."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
from diffphong import _geometry as G
from tests import helpers
from tests.test_gradients import FAST_COMPILE

#: FAST_COMPILE without XLA:CPU's fusion emitters: at optimisation level 0 they compiled
#: the unrolled three-sphere program's JVP wrongly (jaxlib 0.10.2: three tangents up to
#: 0.006 off finite differences, which the default options, the looped program and this
#: one match to 6e-9; README, "A miscompiled forward-mode derivative")
EXACT_FAST = {**FAST_COMPILE, "xla_cpu_use_fusion_emitters": False}


def _lights(n_point=0):
    rows = [dict(position=[-1, 5, 2], direction=[0.2, -1, -0.4], cutoff=35, smooth=6,
                 exponent=2, diffuse=6, specular=4, ambient=0.05, attenuation=[0.5, 0.1, 0.4]),
            dict(direction=[-1, -1, -0.5], diffuse=0.3, specular=0.2),
            dict(ambient=[0.02, 0.03, 0.04]),
            dict(position=[2, 4, 1], direction=[-0.3, -1, -0.2], cutoff=25, diffuse=4,
                 specular=2),
            dict(ambient=0.01)]
    rows += [dict(position=[0.5 * i - 2, 3, 2], diffuse=0.5, specular=0.5)
             for i in range(n_point)]
    return helpers.lights_from_rows(
        ("spot", "directional", "ambient", "spot", "ambient") + ("point",) * n_point, rows)


def _scene(n_spheres, n_planes, shadows=True, samples=1, width=20, height=16, n_point=0):
    """Spheres in a row over a floor and two walls, five materials, two spot lights (one
    with a hard cone), a directional and two ambient lights (a point light is a spot light
    without the cone)."""
    k = 5
    rng = np.random.default_rng(7)
    mats = dp.Materials(ka=rng.uniform(0.05, 0.2, (k, 3)), kd=rng.uniform(0.2, 0.8, (k, 3)),
                        ks=rng.uniform(0.1, 0.5, (k, 3)), alpha=rng.uniform(4, 40, k),
                        ke=rng.uniform(0, 0.05, (k, 3)), names=tuple(f"m{i}" for i in range(k)))
    xs = np.linspace(-2.0, 2.0, max(n_spheres, 1))
    centres = [[x, 0.2 * (i % 3), -0.5 * (i % 2)] for i, x in enumerate(xs)][:n_spheres]
    spheres = dp.Spheres(centres, 0.35 + 0.05 * (np.arange(n_spheres) % 3),
                         [i % k for i in range(n_spheres)])
    eqs = [[0, 1, 0, 0.6], [1, 0, 0.1, 3.5], [0, 0, 1, 2.5], [-1, 0.05, 0, 4]][:n_planes]
    planes = dp.Planes(eqs, [(i + 1) % k for i in range(n_planes)])
    cam = dp.Camera([0.3, 1.6, 5], [0, 0.2, 0], [0, 1, 0], 50, width, height)
    opts = dp.RenderOptions(global_ambient=[0.03] * 3, shadows=shadows, samples=samples,
                            background=[0.1, 0.0, 0.2])
    return dp.Scene(cam, mats, spheres, planes, _lights(n_point), opts)


def _programs(scene, t, w):
    """Image, inspection buffers, value-and-grad, the fitting residual's JVP, and the
    public ray functions, traced afresh (the unroll threshold is read at trace time)."""
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    o = jnp.asarray([0.1, 1.0, 4.0])
    d = jnp.asarray(np.random.default_rng(5).normal(size=(3, 4, 3)) * [1, 1, 0.3] - [0, 0, 1])

    def run(p):
        s = eqx.combine(p, static)
        aux = dp.render_nojit(s, aux=True)
        vg = jax.value_and_grad(lambda q: jnp.sum(dp.render_nojit(eqx.combine(q, static)) * w))(p)
        tan = jax.jvp(lambda q: jnp.stack(dp.render_planes(eqx.combine(q, static)), -1),
                      (p,), (t,))[1]
        hit = dp.intersect(o, d, s.spheres, s.planes)
        return aux, vg, tan, hit, dp.radiance(s, o, d)[0]

    return jax.jit(run).lower(params).compile(compiler_options=EXACT_FAST)(params)


@pytest.mark.parametrize("n_spheres, n_planes, unroll, shadows, samples", [
    (3, 2, 1, True, 1),   # spheres, planes, materials and spot and ambient lights looped
    (3, 2, 2, False, 2),  # spheres and materials looped, planes unrolled
    (3, 0, 1, True, 1),   # spheres only
    (0, 3, 1, True, 1),   # planes only
])
def test_looped_objects_match_the_unrolled_render(monkeypatch, n_spheres, n_planes, unroll,
                                                  shadows, samples):
    scene = _scene(n_spheres, n_planes, shadows, samples)
    params = eqx.filter(scene, eqx.is_inexact_array)
    rng = np.random.default_rng(11)
    t = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape)), params)
    w = jnp.asarray(rng.normal(size=(16, 20, 3)))

    unrolled = _programs(scene, t, w)
    monkeypatch.setattr(G, "UNROLL_OBJECTS", unroll)
    looped = _programs(scene, t, w)
    (aux_u, (loss_u, grad_u), tan_u, hit_u, rad_u) = unrolled
    (aux_l, (loss_l, grad_l), tan_l, hit_l, rad_l) = looped

    np.testing.assert_array_equal(aux_l.object_id, aux_u.object_id)
    np.testing.assert_array_equal(aux_l.hit, aux_u.hit)
    seen = set(np.unique(np.asarray(aux_u.object_id)).tolist())
    assert set(range(n_spheres + n_planes)) <= seen  # every object on screen
    assert (-1 in seen) == (n_planes < 3)  # and the background, unless walled in
    for a, b in ((aux_l.image, aux_u.image), (aux_l.depth, aux_u.depth),
                 (aux_l.normal, aux_u.normal), (rad_l, rad_u), (hit_l.t, hit_u.t),
                 (hit_l.normal, hit_u.normal), (hit_l.point, hit_u.point)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(hit_l.object_id, hit_u.object_id)
    np.testing.assert_allclose(loss_l, loss_u, rtol=1e-12)
    np.testing.assert_allclose(tan_l, tan_u, rtol=1e-10, atol=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(grad_l), jax.tree_util.tree_leaves(grad_u)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    geometry = [g for g in (grad_u.spheres.center, grad_u.planes.equation) if g.size]
    assert all(np.any(np.asarray(g) != 0) for g in geometry)


def test_program_size_does_not_grow_with_the_number_of_looped_objects():
    # Unrolled, each sphere adds its intersection, normal and shadow steps to the program
    # (and to its compile time: a 50-sphere gradient took 22 s to compile); looped, 12
    # and 40 spheres give programs of the same size, as do 12 and 40 point lights.
    def size(n, n_point=0):
        f = eqx.filter_grad(lambda s: jnp.sum(dp.render_nojit(s)))
        jaxpr = jax.make_jaxpr(f)(_scene(n, 4, shadows=True, n_point=n_point)).jaxpr
        return sum(helpers.primitive_counts(jaxpr).values())

    assert G.looped(12) and not G.looped(G.UNROLL_OBJECTS)
    assert size(12) == size(40)
    assert size(12, n_point=12) == size(12, n_point=40)  # lights of one kind, too


def test_scenes_of_up_to_eight_objects_of_each_kind_keep_the_unrolled_program(monkeypatch):
    # 8 spheres and 4 planes (12 objects, each kind within the threshold): the program is
    # the one traced with nothing looped (the object-to-material lookup had counted
    # spheres and planes together and switched to a table above 8 objects)
    def text():
        f = eqx.filter_grad(lambda s: jnp.sum(dp.render_nojit(s)))
        return str(jax.make_jaxpr(f)(_scene(8, 4, shadows=True, n_point=8)))

    default = text()
    monkeypatch.setattr(G, "UNROLL_OBJECTS", 1 << 30)
    assert text() == default


def test_material_rows_out_of_range_are_the_first_as_unrolled():
    # (an index a traced caller of dp.shade got wrong: the unrolled chain gives row 0)
    from diffphong._shading import _select

    values = jnp.arange(30.0).reshape(10, 3)
    index = jnp.asarray([12, -1, 3, 9])
    looped = _select(values, index, 10)
    np.testing.assert_array_equal(np.stack(looped, -1), values[jnp.asarray([0, 0, 3, 9])])
    np.testing.assert_array_equal(_select(values[:, 0], index, 10), [0.0, 0.0, 9.0, 27.0])


def test_large_shadowed_scene_forward_derivative_matches_finite_differences():
    # 12 spheres and 10 planes, point, spot and directional lights with shadows. Unrolled,
    # XLA:CPU (jaxlib 0.10.2) compiled this forward-mode derivative wrongly: the tangent
    # of the second light's attenuation was off at a few pixels (up to 30 % at 64^2, 0.16 %
    # at 4 of these 32^2 pixels, against an atol of 1e-7 of the largest; the same
    # program evaluated op by op, or with the fusion emitters off, was right). Checked
    # against central differences of the render itself.
    n_s, n_p = 12, 10
    text = ["[camera]\neye = [0, 1.5, 8]\ntarget = [0, 0.5, 0]\nup = [0, 1, 0]\nfov_y = 45\n"
            "width = 32\nheight = 32\n[render]\nshadows = true\n"]
    text += [f"[materials.m{k}]\nka = 0.1\nkd = [0.{k + 1}, 0.5, 0.5]\nks = 0.3\nalpha = 20\n"
             for k in range(5)]
    text += [f"[[spheres]]\ncenter = [{i % 10 - 4.5}, {0.3 * (i // 10)}, {-(i // 10)}]\n"
             f'radius = 0.3\nmaterial = "m{i % 5}"\n' for i in range(n_s)]
    text += [f'[[planes]]\nequation = [0, 1, {0.01 * k}, {0.5 + k}]\nmaterial = "m{k % 5}"\n'
             for k in range(n_p)]
    text += [f'[[lights]]\ntype = "point"\nposition = [{i}, 4, 3]\ndiffuse = 5\nspecular = 5\n'
             for i in range(2)]
    text += ['[[lights]]\ntype = "spot"\nposition = [0, 5, 2]\ndirection = [0, -1, -0.3]\n'
             "cutoff = 40\nsmooth = 5\ndiffuse = 3\nspecular = 3\n",
             '[[lights]]\ntype = "directional"\ndirection = [-1, -1, -0.5]\ndiffuse = 0.3\n']
    scene = dp.loads_scene("\n".join(text))
    assert G.looped(n_s) and G.looped(n_p)

    params, static = eqx.partition(scene, eqx.is_inexact_array)
    e = jax.tree_util.tree_map(jnp.zeros_like, params)
    e = eqx.tree_at(lambda p: p.lights.attenuation, e, e.lights.attenuation.at[1, 2].set(1.0))

    def green(p):
        return dp.render_planes(eqx.combine(p, static))[1]

    # (scene and tangent as arguments, as the fitting Jacobian has them)
    tangent = jax.jit(lambda p, t: jax.jvp(green, (p,), (t,))[1])(params, e)
    h = 1e-6
    step = jax.tree_util.tree_map(lambda x: h * x, e)
    fd = (green(jax.tree_util.tree_map(jnp.add, params, step))
          - green(jax.tree_util.tree_map(jnp.subtract, params, step))) / (2 * h)
    assert np.max(np.abs(fd)) > 1e-3
    np.testing.assert_allclose(tangent, fd, rtol=0, atol=1e-7 * float(np.max(np.abs(fd))))
